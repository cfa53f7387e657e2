// Activation functions shared by the elementwise family (act, act_backward) and the matmul
// family's fused epilogues: no entry points. The host prepends this file to both sources.

// erf(x), Abramowitz & Stegun 7.1.26 refined: max abs error ~1.2e-7 (f32 level).
fn erf_f(x: f32) -> f32 {
    // Numerical Recipes erfc Chebyshev fit (fractional error < 1.2e-7).
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277)))))))));
    let e = 1.0 - r;
    return select(-e, e, x >= 0.0);
}

fn tanh_f(u: f32) -> f32 {
    let a = abs(u);
    var t: f32;
    if (a < 0.125) {
        // odd Taylor series, accurate near 0 where 1 - 2/(e^2u + 1) cancels
        let u2 = u * u;
        t = u * (1.0 + u2 * (-0.33333333 + u2 * (0.13333333 + u2 * (-0.053968254))));
    } else {
        t = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
        t = select(-t, t, u >= 0.0);
    }
    return t;
}

fn sigmoid_f(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// act: 0 Silu, 1 GeluTanh, 2 GeluErf, 3 Sigmoid
fn act_f(a: u32, x: f32) -> f32 {
    switch a {
        case 0u: { return x * sigmoid_f(x); }
        case 1u: {
            let u = 0.7978845608028654 * (x + 0.044715 * x * x * x);
            return 0.5 * x * (1.0 + tanh_f(u));
        }
        case 2u: { return 0.5 * x * (1.0 + erf_f(x * 0.7071067811865476)); }
        default: { return sigmoid_f(x); }
    }
}

fn act_d(a: u32, x: f32) -> f32 {
    switch a {
        case 0u: {
            let s = sigmoid_f(x);
            return s * (1.0 + x * (1.0 - s));
        }
        case 1u: {
            let c = 0.7978845608028654;
            let u = c * (x + 0.044715 * x * x * x);
            let t = tanh_f(u);
            return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044715 * x * x);
        }
        case 2u: {
            let cdf = 0.5 * (1.0 + erf_f(x * 0.7071067811865476));
            return cdf + x * exp(-0.5 * x * x) * 0.3989422804014327;
        }
        default: {
            let s = sigmoid_f(x);
            return s * (1.0 - s);
        }
    }
}
