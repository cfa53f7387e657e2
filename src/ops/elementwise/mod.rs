//! CPU reference and backward of the `elementwise` family (see gpu.rs for the WGSL dispatch).
//!
//! Plain functions on slices; shapes are checked by the caller ([`crate::ops::CpuBackend`]).

pub mod gpu;

use super::{par_chunks_mut, vmath};
use crate::backend::Act;

/// `a + b` where `b.len()` divides `a.len()` (b's shape is a suffix of a's: broadcast over the
/// leading dims): `y[i] = a[i] + b[i mod len(b)]`.
pub fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    if b.is_empty() {
        return a.to_vec();
    }
    let mut y = a.to_vec();
    for ch in y.chunks_mut(b.len()) {
        for (v, bv) in ch.iter_mut().zip(b) {
            *v += bv;
        }
    }
    y
}

/// `α·a + β·b` (same lengths).
pub fn axpby(alpha: f32, a: &[f32], beta: f32, b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| alpha * x + beta * y).collect()
}

/// `a ⊙ b` (same lengths).
pub fn mul(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x * y).collect()
}

/// `s·x`.
pub fn scale(x: &[f32], s: f32) -> Vec<f32> {
    x.iter().map(|v| v * s).collect()
}

use vmath::{GELU_C, SQRT_2_OVER_PI};

/// `σ(x) = 1/(1+e^(−x))`, computed without overflow for large |x|.
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// One activation value (see [`Act`]).
pub fn act_value(act: Act, x: f32) -> f32 {
    match act {
        Act::Silu => x * sigmoid(x),
        Act::Sigmoid => sigmoid(x),
        Act::GeluTanh => {
            let u = SQRT_2_OVER_PI * (x + GELU_C * x * x * x);
            0.5 * x * (1.0 + u.tanh())
        }
        Act::GeluErf => {
            // 0.5·x·(1 + erf(x/√2)) = 0.5·x·erfc(−x/√2): accurate for negative x too
            (0.5 * x as f64 * erfc(-(x as f64) * std::f64::consts::FRAC_1_SQRT_2)) as f32
        }
    }
}

/// `act'(x)`.
pub fn act_derivative(act: Act, x: f32) -> f32 {
    match act {
        Act::Silu => {
            let s = sigmoid(x);
            s * (1.0 + x * (1.0 - s))
        }
        Act::Sigmoid => {
            let s = sigmoid(x);
            s * (1.0 - s)
        }
        Act::GeluTanh => {
            let u = SQRT_2_OVER_PI * (x + GELU_C * x * x * x);
            let t = u.tanh();
            0.5 * (1.0 + t)
                + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * x * x)
        }
        Act::GeluErf => {
            // Φ(x) + x·φ(x)
            let xd = x as f64;
            let cdf = 0.5 * erfc(-xd * std::f64::consts::FRAC_1_SQRT_2);
            let pdf = (-0.5 * xd * xd).exp() / (2.0 * std::f64::consts::PI).sqrt();
            (cdf + xd * pdf) as f32
        }
    }
}

/// `act(x)` elementwise: the vectorised f32 forms of [`vmath`] (within a few 1e-7 of
/// [`act_value`], the exact reference), split over the thread pool.
pub fn act(act: Act, x: &[f32]) -> Vec<f32> {
    let mut y = x.to_vec();
    act_inplace(act, &mut y);
    y
}

/// [`act`] in place: `y ← act(y)`, split over the thread pool.
pub fn act_inplace(act: Act, y: &mut [f32]) {
    let n = y.len();
    par_chunks_mut(y, PAR_CHUNK, n * 16, |_, c| act_serial(act, c));
}

/// [`act_inplace`] on the calling thread alone (the CPU backend's `linear_act` runs it as the
/// GEMM's epilogue, on each piece of the output as soon as it is finished): the same values.
pub fn act_serial(act: Act, c: &mut [f32]) {
    let va = match act {
        Act::Silu => vmath::VAct::Silu,
        Act::Sigmoid => vmath::VAct::Sigmoid,
        Act::GeluTanh => vmath::VAct::GeluTanh,
        Act::GeluErf => vmath::VAct::GeluErf,
    };
    if act != Act::GeluErf {
        vmath::map_act_inplace(va, c);
        return;
    }
    // the far negative tail, Φ(x) < 2e-8, from the exact f64 form: blocks holding such a
    // value (rare) keep their inputs before the vectorised map overwrites them
    for blk in c.chunks_mut(TAIL_BLOCK) {
        if vmath::min(blk) >= vmath::GELU_ERF_TAIL {
            vmath::map_act_inplace(va, blk);
            continue;
        }
        let mut keep = [0f32; TAIL_BLOCK];
        keep[..blk.len()].copy_from_slice(blk);
        vmath::map_act_inplace(va, blk);
        for (y, &v) in blk.iter_mut().zip(&keep) {
            if v < vmath::GELU_ERF_TAIL {
                *y = act_value(Act::GeluErf, v);
            }
        }
    }
}

/// Elements per block of the GELU tail check in [`act_serial`].
const TAIL_BLOCK: usize = 256;

/// Elements per parallel chunk of the elementwise ops.
const PAR_CHUNK: usize = 1 << 15;

/// `dy ⊙ act'(x)` (vectorised like [`act`]; [`act_derivative`] is the exact reference).
pub fn act_backward(act: Act, x: &[f32], dy: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    par_chunks_mut(&mut out, PAR_CHUNK, x.len() * 24, |i, o| {
        let r = i * PAR_CHUNK..i * PAR_CHUNK + o.len();
        let (x, dy) = (&x[r.clone()], &dy[r]);
        match act {
            Act::Silu => vmath::zip_into(o, x, dy, |v, g| {
                let s = vmath::sigmoid(v);
                g * s * (1.0 + v * (1.0 - s))
            }),
            Act::Sigmoid => vmath::zip_into(o, x, dy, |v, g| {
                let s = vmath::sigmoid(v);
                g * s * (1.0 - s)
            }),
            Act::GeluTanh => vmath::zip_into(o, x, dy, |v, g| {
                let u = SQRT_2_OVER_PI * (v + GELU_C * v * v * v);
                let t = vmath::tanh(u);
                g * (0.5 * (1.0 + t)
                    + 0.5 * v * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_C * v * v))
            }),
            Act::GeluErf => vmath::zip_into(o, x, dy, |v, g| {
                // Φ(x) + x·φ(x); for x below the tail Φ and φ underflow together: Φ from
                // gelu_erf's marker is replaced by 0 (|x·φ(x)| < 1e-6 there as well)
                let cdf = if v < vmath::GELU_ERF_TAIL {
                    0.0
                } else if v == 0.0 {
                    0.5
                } else {
                    vmath::gelu_erf(v) / v
                };
                let pdf = vmath::exp(-0.5 * v * v) * 0.398_942_3;
                g * (cdf + v * pdf)
            }),
        }
    });
    out
}

/// The error function, f64, absolute error below ~1e-14 (series for |z| < 2.5, `1 − erfc`
/// from the continued fraction beyond).
pub fn erf(z: f64) -> f64 {
    if z.abs() < 2.5 {
        erf_series(z)
    } else {
        z.signum() * (1.0 - erfc_cf(z.abs()))
    }
}

/// The complementary error function `1 − erf(z)`, f64, accurate in relative terms for large
/// positive z (relative error ≲ 1e-12 for z ≥ 2.5 from the continued fraction).
pub fn erfc(z: f64) -> f64 {
    if z < 0.0 {
        2.0 - erfc(-z)
    } else if z < 2.5 {
        1.0 - erf_series(z)
    } else {
        erfc_cf(z)
    }
}

/// Maclaurin series `erf(z) = 2/√π · Σ_n (−1)^n z^(2n+1) / (n!·(2n+1))`, summed until the terms
/// no longer matter (|z| < 2.5 keeps the cancellation below ~3 digits of f64).
fn erf_series(z: f64) -> f64 {
    let z2 = z * z;
    let mut term = z; // (−1)^n z^(2n+1) / n!
    let mut sum = z;
    let mut n = 0f64;
    loop {
        n += 1.0;
        term *= -z2 / n;
        let add = term / (2.0 * n + 1.0);
        sum += add;
        if add.abs() < 1e-17 * sum.abs() || n > 200.0 {
            break;
        }
    }
    sum * std::f64::consts::FRAC_2_SQRT_PI
}

/// Continued fraction `erfc(z) = e^(−z²)/√π · 1/(z + (1/2)/(z + 1/(z + (3/2)/(z + …))))`,
/// evaluated bottom-up with 80 levels (z ≥ 2.5).
fn erfc_cf(z: f64) -> f64 {
    let mut f = z;
    for k in (1..=80).rev() {
        f = z + (k as f64 * 0.5) / f;
    }
    (-z * z).exp() / (std::f64::consts::PI.sqrt() * f)
}

/// adaLN modulate: `x [B, L, C]`, `shift`, `scale [B, C]` → `x·(1 + scale) + shift`.
pub fn modulate(
    x: &[f32],
    bsz: usize,
    l: usize,
    c: usize,
    shift: &[f32],
    scale: &[f32],
) -> Vec<f32> {
    let mut y = vec![0f32; bsz * l * c];
    for b in 0..bsz {
        let (sh, sc) = (&shift[b * c..(b + 1) * c], &scale[b * c..(b + 1) * c]);
        for t in 0..l {
            let o = (b * l + t) * c;
            for j in 0..c {
                y[o + j] = x[o + j] * (1.0 + sc[j]) + sh[j];
            }
        }
    }
    y
}

/// `dy [B, L, C] · (1 + scale [B, C])` — the gradient of [`modulate`] w.r.t. x.
pub fn modulate_backward(dy: &[f32], bsz: usize, l: usize, c: usize, scale: &[f32]) -> Vec<f32> {
    let zero = vec![0f32; bsz * c];
    modulate(dy, bsz, l, c, &zero, scale)
}

/// `x [B, L, C] + gate [B, C] ⊙ h [B, L, C]`.
pub fn gated_residual(
    x: &[f32],
    bsz: usize,
    l: usize,
    c: usize,
    gate: &[f32],
    h: &[f32],
) -> Vec<f32> {
    let mut y = x.to_vec();
    for b in 0..bsz {
        let g = &gate[b * c..(b + 1) * c];
        for t in 0..l {
            let o = (b * l + t) * c;
            for j in 0..c {
                y[o + j] += g[j] * h[o + j];
            }
        }
    }
    y
}

/// `gate [B, C] ⊙ dy [B, L, C]`.
pub fn gate_backward(dy: &[f32], bsz: usize, l: usize, c: usize, gate: &[f32]) -> Vec<f32> {
    let zero = vec![0f32; dy.len()];
    gated_residual(&zero, bsz, l, c, gate, dy)
}

/// `Σ a ⊙ b`, accumulated in f64.
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}
