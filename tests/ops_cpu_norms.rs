//! CPU reference of the norms family: values, backward against finite differences, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::ops::{norms, CpuBackend};
use contactgen::{Backend, Error};
use ops_cpu_support::*;

#[test]
fn layer_norm_values_and_backward() {
    let cpu = CpuBackend;
    let (rows, c, eps) = (7, 13, 1e-6f32);
    let x = rand_t(1, &[rows, c]);
    let w = rand_t(2, &[c]);
    let b = rand_t(3, &[c]);
    let y = cpu.layer_norm(&x, Some(&w), Some(&b), eps).unwrap();
    // row 3 by hand in f64
    let xr: Vec<f64> = x.data[3 * c..4 * c].iter().map(|&v| v as f64).collect();
    let m = xr.iter().sum::<f64>() / c as f64;
    let var = xr.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / c as f64;
    for j in 0..c {
        let want = (xr[j] - m) / (var + eps as f64).sqrt() * w.data[j] as f64 + b.data[j] as f64;
        assert!((y.data[3 * c + j] as f64 - want).abs() < 1e-5);
    }
    let seed = rand_vec(4, rows * c);
    let dy = up(&[rows, c], &seed);
    let (xd, wd, bd) = (x.data.to_vec(), w.data.to_vec(), b.data.to_vec());
    for affine in [true, false] {
        let wopt = affine.then_some(&w);
        let dx = cpu.layer_norm_backward(&x, wopt, &dy, eps).unwrap();
        check_grad("layer_norm dx", &xd, &dx.data, 1e-2, 100, 2e-3, |v| {
            let wa = affine.then_some(&wd[..]);
            let ba = affine.then_some(&bd[..]);
            weighted(&seed, &norms::layer_norm(v, rows, c, wa, ba, eps))
        });
    }
    let (dw, db) = cpu.layer_norm_backward_weight(&x, &dy, eps).unwrap();
    check_grad("layer_norm dw", &wd, &dw.data, 1e-2, 100, 1e-3, |v| {
        weighted(
            &seed,
            &norms::layer_norm(&xd, rows, c, Some(v), Some(&bd), eps),
        )
    });
    check_grad("layer_norm db", &bd, &db.data, 1e-2, 100, 1e-3, |v| {
        weighted(
            &seed,
            &norms::layer_norm(&xd, rows, c, Some(&wd), Some(v), eps),
        )
    });
}

#[test]
fn channel_layer_norm_values_and_backward() {
    let cpu = CpuBackend;
    let shape = [2, 5, 3, 2, 4];
    let (bsz, c, n, eps) = (2, 5, 24, 1e-6f32);
    let x = rand_t(10, &shape);
    let w = rand_t(11, &[c]);
    let b = rand_t(12, &[c]);
    let y = cpu.channel_layer_norm(&x, &w, &b, eps).unwrap();
    // channel LN == layer norm of the transposed volume
    let mut xt = vec![0f32; x.data.len()];
    for bi in 0..bsz {
        for ch in 0..c {
            for p in 0..n {
                xt[(bi * n + p) * c + ch] = x.data[(bi * c + ch) * n + p];
            }
        }
    }
    let yt = norms::layer_norm(&xt, bsz * n, c, Some(&w.data), Some(&b.data), eps);
    for bi in 0..bsz {
        for ch in 0..c {
            for p in 0..n {
                let (a, e) = (y.data[(bi * c + ch) * n + p], yt[(bi * n + p) * c + ch]);
                assert!((a - e).abs() < 1e-5, "{a} vs {e}");
            }
        }
    }
    let seed = rand_vec(13, x.data.len());
    let dy = up(&shape, &seed);
    let (xd, wd, bd) = (x.data.to_vec(), w.data.to_vec(), b.data.to_vec());
    let dx = cpu.channel_layer_norm_backward(&x, &w, &dy, eps).unwrap();
    check_grad(
        "channel_layer_norm dx",
        &xd,
        &dx.data,
        1e-2,
        120,
        2e-3,
        |v| {
            weighted(
                &seed,
                &norms::channel_layer_norm(v, bsz, c, n, &wd, &bd, eps),
            )
        },
    );
    let (dw, db) = cpu
        .channel_layer_norm_backward_weight(&x, &dy, eps)
        .unwrap();
    check_grad(
        "channel_layer_norm dw",
        &wd,
        &dw.data,
        1e-2,
        100,
        1e-3,
        |v| {
            weighted(
                &seed,
                &norms::channel_layer_norm(&xd, bsz, c, n, v, &bd, eps),
            )
        },
    );
    check_grad(
        "channel_layer_norm db",
        &bd,
        &db.data,
        1e-2,
        100,
        1e-3,
        |v| {
            weighted(
                &seed,
                &norms::channel_layer_norm(&xd, bsz, c, n, &wd, v, eps),
            )
        },
    );
}

/// The CPU backend's `channel_layer_norm_act` (the activation on each channel right after it is
/// normalised) gives bit for bit what `act(channel_layer_norm(..))` gives, threaded (16 × 8³ per
/// batch item, two items) and inline (a small volume), and names itself in a shape error.
#[test]
fn channel_layer_norm_act_matches_separate_ops_bit_for_bit() {
    use contactgen::backend::Act;
    let cpu = CpuBackend;
    for (seed, shape) in [(40, [2usize, 16, 8, 8, 8]), (43, [1, 3, 2, 3, 2])] {
        let c = shape[1];
        let x = cpu.scale(&rand_t(seed, &shape), 3.0).unwrap();
        let w = rand_t(seed + 1, &[c]);
        let b = rand_t(seed + 2, &[c]);
        for act in [Act::Silu, Act::GeluErf] {
            let y = cpu.channel_layer_norm(&x, &w, &b, 1e-6).unwrap();
            let want = cpu.download(&cpu.act(act, &y).unwrap()).unwrap();
            let got = cpu
                .download(&cpu.channel_layer_norm_act(&x, &w, &b, 1e-6, act).unwrap())
                .unwrap();
            assert_eq!(got, want, "{act:?} {shape:?}");
        }
    }
    let e = cpu
        .channel_layer_norm_act(
            &rand_t(1, &[1, 4, 2, 2, 2]),
            &rand_t(2, &[3]),
            &rand_t(3, &[4]),
            1e-6,
            Act::Silu,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("channel_layer_norm_act"), "{e}");
}

#[test]
fn head_l2_norm_values_and_backward() {
    let cpu = CpuBackend;
    let (rows, h, d) = (7, 5, 3);
    let x = rand_t(20, &[rows, h * d]);
    let g = rand_t(21, &[h, d]);
    let y = cpu.head_l2_norm(&x, &g).unwrap();
    // row 2, head 4 by hand
    let xs: Vec<f64> = x.data[2 * 15 + 12..2 * 15 + 15]
        .iter()
        .map(|&v| v as f64)
        .collect();
    let nrm = xs.iter().map(|v| v * v).sum::<f64>().sqrt();
    for j in 0..3 {
        let want = xs[j] / nrm * g.data[12 + j] as f64 * 3f64.sqrt();
        assert!((y.data[2 * 15 + 12 + j] as f64 - want).abs() < 1e-5);
    }
    let seed = rand_vec(22, rows * h * d);
    let dy = up(&[rows, h * d], &seed);
    let dx = cpu.head_l2_norm_backward(&x, &g, &dy).unwrap();
    let (xd, gd) = (x.data.to_vec(), g.data.to_vec());
    check_grad("head_l2_norm dx", &xd, &dx.data, 1e-3, 105, 2e-3, |v| {
        weighted(&seed, &norms::head_l2_norm(v, rows, h, d, &gd))
    });
    // a zero head stays finite
    let z = up(&[1, 6], &[0.0, 0.0, 0.0, 1.0, 2.0, 2.0]);
    let g2 = up(&[2, 3], &[1.0; 6]);
    let y = cpu.head_l2_norm(&z, &g2).unwrap();
    assert_eq!(&y.data[..3], &[0.0, 0.0, 0.0]);
    assert!((y.data[4] - 2.0 / 3.0 * 3f32.sqrt()).abs() < 1e-6);
}

#[test]
fn norm_shape_errors() {
    let cpu = CpuBackend;
    let x = rand_t(30, &[4, 6]);
    let w = rand_t(31, &[5]);
    assert!(matches!(
        cpu.layer_norm(&x, Some(&w), None, 1e-6),
        Err(Error::Shape { .. })
    ));
    let g = rand_t(32, &[2, 2]);
    assert!(matches!(cpu.head_l2_norm(&x, &g), Err(Error::Shape { .. })));
    let w6 = rand_t(33, &[6]);
    assert!(matches!(
        cpu.channel_layer_norm(&x, &w6, &w6, 1e-6),
        Err(Error::Shape { .. })
    ));
}
