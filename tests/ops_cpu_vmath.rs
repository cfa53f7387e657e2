//! The CPU backend's vectorised math (`ops::vmath`) against f64, and the fast activations of
//! `elementwise::act` / `act_backward` against the exact scalar references.

mod ops_cpu_support;

use contactgen::backend::Act;
use contactgen::ops::{elementwise, vmath};
use ops_cpu_support::*;

/// Distance in units in the last place between two finite f32 of the same sign.
fn ulps(a: f32, b: f32) -> u32 {
    (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
}

#[test]
fn exp_is_within_two_ulp_and_saturates() {
    let mut worst = 0;
    let n = 200_000;
    for i in 0..=n {
        let x = -87.3 + (88.7 + 87.3) * i as f32 / n as f32;
        let want = (x as f64).exp() as f32;
        worst = worst.max(ulps(vmath::exp(x), want));
    }
    assert!(worst <= 2, "exp: {worst} ulp");
    assert_eq!(vmath::exp(f32::NEG_INFINITY), 0.0);
    assert_eq!(vmath::exp(-100.0), 0.0);
    assert_eq!(vmath::exp(100.0), f32::INFINITY);
    assert_eq!(vmath::exp(0.0), 1.0);
    // the slice form a softmax row uses
    let mut row: Vec<f32> = rand_vec(1, 37).iter().map(|v| v * 20.0).collect();
    let orig = row.clone();
    let m = vmath::max(&row);
    assert_eq!(m, orig.iter().cloned().fold(f32::NEG_INFINITY, f32::max));
    let s = vmath::exp_sub_sum(&mut row, m);
    let want: f64 = orig.iter().map(|&v| ((v - m) as f64).exp()).sum();
    assert!(((s as f64 - want) / want).abs() < 1e-6, "{s} vs {want}");
    // its non-positive exp over the whole range (subnormal results included) and −∞: within
    // 2 ulp of f64's, and the returned sum is the sum of what it wrote
    let mut row: Vec<f32> = (0..=n).map(|i| -100.0 * i as f32 / n as f32).collect();
    row.push(f32::NEG_INFINITY);
    let orig = row.clone();
    let s = vmath::exp_sub_sum(&mut row, 0.0);
    let mut worst = 0;
    for (&x, &e) in orig.iter().zip(&row) {
        let want = if x < -87.336_54 {
            0.0
        } else {
            (x as f64).exp() as f32
        };
        worst = worst.max(ulps(e, want));
    }
    assert!(worst <= 2, "exp_sub_sum: {worst} ulp");
    // (f32 partial sums over 200k terms: ~6e-6 relative rounding observed)
    let written: f64 = row.iter().map(|&v| v as f64).sum();
    assert!(
        ((s as f64 - written) / written).abs() < 5e-5,
        "{s} vs {written}"
    );
}

#[test]
fn exp_affine_is_within_two_ulp_with_and_without_bias() {
    // `e^(x·scale + bias − sub)` in place (the backward's probabilities from the log-sum-exp):
    // ragged lengths (the 8-lane body and the scalar tail), saturation on both sides, −∞ → 0;
    // scale 1 and sub 0 keep the argument exact in f32, so f64's exp of it is the reference
    for len in [1usize, 13, 37, 1000] {
        let mut x: Vec<f32> = rand_vec(7, len).iter().map(|v| v * 60.0).collect();
        let bias: Vec<f32> = rand_vec(8, len).iter().map(|v| v * 60.0).collect();
        if len > 3 {
            x[0] = f32::NEG_INFINITY;
            x[1] = 200.0;
            x[2] = -200.0;
        }
        for b in [None, Some(&bias[..])] {
            let mut y = x.clone();
            vmath::exp_affine(&mut y, 1.0, b, 0.0);
            for (j, (&xi, &yi)) in x.iter().zip(&y).enumerate() {
                let arg = xi + b.map_or(0.0, |b| b[j]);
                let want = if arg < -87.336_54 {
                    0.0
                } else if arg > 88.722_83 {
                    f32::INFINITY
                } else {
                    (arg as f64).exp() as f32
                };
                assert!(
                    yi == want || ulps(yi, want) <= 2,
                    "exp_affine len {len} bias {} at {j}: e^{arg} = {yi}, want {want}",
                    b.is_some()
                );
            }
        }
    }
}

#[test]
fn tanh_and_erf_absolute_error() {
    let (mut et, mut ee) = (0f64, 0f64);
    for i in 0..=100_000 {
        let x = -9.0 + 18.0 * i as f32 / 100_000.0;
        et = et.max((vmath::tanh(x) as f64 - (x as f64).tanh()).abs());
        ee = ee.max((vmath::erf(x) as f64 - elementwise::erf(x as f64)).abs());
    }
    assert!(et < 3e-7, "tanh: {et:e}");
    assert!(ee < 3e-7, "erf: {ee:e}");
    // odd symmetry and the limits
    assert_eq!(vmath::tanh(-0.3), -vmath::tanh(0.3));
    assert_eq!(vmath::erf(-2.2), -vmath::erf(2.2));
    assert_eq!(vmath::tanh(30.0), 1.0);
    assert_eq!(vmath::erf(-30.0), -1.0);
}

#[test]
fn fast_activations_match_the_exact_references() {
    // a dense sweep including the tails (GELU-erf's far negative side keeps relative accuracy)
    let x: Vec<f32> = (0..40_001).map(|i| -20.0 + i as f32 * 1e-3).collect();
    for act in [Act::Silu, Act::Sigmoid, Act::GeluTanh, Act::GeluErf] {
        let y = elementwise::act(act, &x);
        let mut worst = 0f64;
        for (&xv, &yv) in x.iter().zip(&y) {
            let want = elementwise::act_value(act, xv) as f64;
            let e = (yv as f64 - want).abs() / want.abs().max(1.0);
            worst = worst.max(e);
        }
        assert!(worst < 1e-6, "{act:?}: {worst:e}");
        let dy = rand_vec(3, x.len());
        let g = elementwise::act_backward(act, &x, &dy);
        let mut worst = 0f64;
        for ((&xv, &gv), &d) in x.iter().zip(&g).zip(&dy) {
            let want = d as f64 * elementwise::act_derivative(act, xv) as f64;
            worst = worst.max((gv as f64 - want).abs() / want.abs().max(1.0));
        }
        assert!(worst < 2e-6, "{act:?}': {worst:e}");
    }
    // GELU-erf far in the negative tail: relative accuracy of x·Φ(x)
    for xv in [-3.0f32, -5.0, -6.0, -9.0] {
        let got = elementwise::act(Act::GeluErf, &[xv])[0] as f64;
        let want = xv as f64 * 0.5 * elementwise::erfc(-(xv as f64) / 2f64.sqrt());
        assert!(
            ((got - want) / want).abs() < 2e-6,
            "gelu({xv}) = {got} vs {want}"
        );
    }
}
