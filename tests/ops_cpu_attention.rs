//! CPU reference of attention: values against a naive dense softmax, backward against finite
//! differences, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::ops::attention::{self, AttnDims};
use contactgen::ops::CpuBackend;
use contactgen::{Backend, Error};
use ops_cpu_support::*;

/// Dense f64 attention for reference.
fn naive(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dm: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dm;
    let c = heads * d;
    let mut y = vec![0f32; b * lq * c];
    for bi in 0..b {
        for h in 0..heads {
            for i in 0..lq {
                let mut s: Vec<f64> = (0..lk)
                    .map(|j| {
                        let mut t = 0f64;
                        for e in 0..d {
                            t += q[(bi * lq + i) * c + h * d + e] as f64
                                * k[(bi * lk + j) * c + h * d + e] as f64;
                        }
                        t * scale as f64 + bias.map_or(0.0, |bs| bs[bi * lk + j] as f64)
                    })
                    .collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s
                    .iter_mut()
                    .map(|x| {
                        *x = (*x - m).exp();
                        *x
                    })
                    .sum();
                for e in 0..d {
                    let o: f64 = (0..lk)
                        .map(|j| s[j] / z * v[(bi * lk + j) * c + h * d + e] as f64)
                        .sum();
                    y[(bi * lq + i) * c + h * d + e] = o as f32;
                }
            }
        }
    }
    y
}

#[test]
fn attention_matches_naive_and_backward_matches_fd() {
    let cpu = CpuBackend;
    let dm = AttnDims {
        b: 2,
        lq: 7,
        lk: 11,
        heads: 5,
        d: 3,
    };
    let c = 15;
    let scale = 1.0 / 3f32.sqrt();
    let q = rand_t(1, &[2, 7, c]);
    let k = rand_t(2, &[2, 11, c]);
    let v = rand_t(3, &[2, 11, c]);
    let bias_v: Vec<f32> = rand_vec(4, 22).iter().map(|x| x * 3.0).collect();
    let bias = up(&[2, 11], &bias_v);
    for bopt in [None, Some(&bias)] {
        let y = cpu.attention(&q, &k, &v, 5, bopt, scale).unwrap();
        let want = naive(
            &q.data,
            &k.data,
            &v.data,
            dm,
            bopt.map(|t| &t.data[..]),
            scale,
        );
        let e = y
            .data
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(e < 1e-5, "attention vs naive: {e:e}");

        let seed = rand_vec(5, 2 * 7 * c);
        let dy = up(&[2, 7, c], &seed);
        let (dq, dk, dv) = cpu
            .attention_backward(&q, &k, &v, 5, bopt, scale, &dy)
            .unwrap();
        let bb = bopt.map(|t| t.data.to_vec());
        let (qd, kd, vd) = (q.data.to_vec(), k.data.to_vec(), v.data.to_vec());
        let f = |a: &[f32], b: &[f32], cc: &[f32]| {
            weighted(
                &seed,
                &attention::attention(a, b, cc, dm, bb.as_deref(), scale),
            )
        };
        check_grad("attention dq", &qd, &dq.data, 1e-2, 80, 2e-3, |x| {
            f(x, &kd, &vd)
        });
        check_grad("attention dk", &kd, &dk.data, 1e-2, 80, 2e-3, |x| {
            f(&qd, x, &vd)
        });
        check_grad("attention dv", &vd, &dv.data, 1e-2, 80, 2e-3, |x| {
            f(&qd, &kd, x)
        });
    }
}

#[test]
fn attention_threaded_long_sequence_matches_naive() {
    // enough work for the threaded path; 2 heads of 16, Lq 40, Lk 300
    let dm = AttnDims {
        b: 1,
        lq: 40,
        lk: 300,
        heads: 2,
        d: 16,
    };
    let q = rand_vec(10, 40 * 32);
    let k = rand_vec(11, 300 * 32);
    let v = rand_vec(12, 300 * 32);
    let y = attention::attention(&q, &k, &v, dm, None, 0.25);
    let want = naive(&q, &k, &v, dm, None, 0.25);
    let e = y
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-5, "{e:e}");
}

#[test]
fn attention_shape_errors() {
    let cpu = CpuBackend;
    let q = rand_t(20, &[1, 4, 6]);
    let k = rand_t(21, &[1, 5, 6]);
    let v = rand_t(22, &[1, 5, 8]);
    assert!(matches!(
        cpu.attention(&q, &k, &v, 2, None, 1.0),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        cpu.attention(&q, &k, &k, 4, None, 1.0),
        Err(Error::Shape { .. })
    ));
    let bias = rand_t(23, &[1, 4]);
    let e = cpu.attention(&q, &k, &k, 2, Some(&bias), 1.0).unwrap_err();
    assert!(e.to_string().contains("attention"), "{e}");
}
