//! CPU reference of attention: values against a naive dense softmax, backward against finite
//! differences, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::ops::attention::{self, AttnDims};
use contactgen::ops::CpuBackend;
use contactgen::{Backend, Error};
use ops_cpu_support::*;

/// Dense f64 attention for reference.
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
        let want = naive_attention(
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
    let want = naive_attention(&q, &k, &v, dm, None, 0.25);
    let e = y
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-5, "{e:e}");
}

#[test]
fn fused_qkv_attention_reads_the_three_in_place() {
    // two batches, 3 heads of 8, 150 tokens (ragged query and key tiles): the strided read out of
    // one qkv tensor must give exactly the sliced-apart attention, and the naive one within 1e-5
    let (b, l, heads, d) = (2, 150, 3, 8);
    let c = heads * d;
    let cpu = CpuBackend;
    let qkv = rand_t(30, &[b, l, 3 * c]);
    let y = cpu.attention_qkv(&qkv, heads, 0.3).unwrap();
    assert_eq!(y.shape, vec![b, l, c]);
    let q = cpu.slice_last(&qkv, 0, c).unwrap();
    let k = cpu.slice_last(&qkv, c, c).unwrap();
    let v = cpu.slice_last(&qkv, 2 * c, c).unwrap();
    let want = cpu.attention(&q, &k, &v, heads, None, 0.3).unwrap();
    assert_eq!(y.data[..], want.data[..]);
    let dm = AttnDims {
        b,
        lq: l,
        lk: l,
        heads,
        d,
    };
    let dense = naive_attention(&q.data, &k.data, &v.data, dm, None, 0.3);
    let e = y
        .data
        .iter()
        .zip(&dense)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-5, "{e:e}");
    // a last dim that is not 3·heads·d is refused
    let bad = rand_t(31, &[1, 4, 3 * c + 1]);
    let e = cpu.attention_qkv(&bad, heads, 1.0).unwrap_err();
    assert!(e.to_string().contains("attention_qkv"), "{e}");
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

/// Dense f64 backward of attention: `(dq, dk, dv)`.
fn naive_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dm: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    dy: &[f32],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dm;
    let c = heads * d;
    let (mut dq, mut dk, mut dv) = (
        vec![0f64; b * lq * c],
        vec![0f64; b * lk * c],
        vec![0f64; b * lk * c],
    );
    let sc = scale as f64;
    let probs = naive_probs(q, k, dm, bias, scale);
    for bi in 0..b {
        for h in 0..heads {
            let at =
                |x: &[f32], l: usize, t: usize, e: usize| x[(bi * l + t) * c + h * d + e] as f64;
            for i in 0..lq {
                let p = probs(bi, h, i);
                let dp: Vec<f64> = (0..lk)
                    .map(|j| (0..d).map(|e| at(dy, lq, i, e) * at(v, lk, j, e)).sum())
                    .collect();
                let delta: f64 = (0..lk).map(|j| p[j] * dp[j]).sum();
                for j in 0..lk {
                    let ds = p[j] * (dp[j] - delta) * sc;
                    for e in 0..d {
                        dq[(bi * lq + i) * c + h * d + e] += ds * at(k, lk, j, e);
                        dk[(bi * lk + j) * c + h * d + e] += ds * at(q, lq, i, e);
                        dv[(bi * lk + j) * c + h * d + e] += p[j] * at(dy, lq, i, e);
                    }
                }
            }
        }
    }
    (dq, dk, dv)
}

#[test]
fn flash_tiles_across_block_edges_match_dense() {
    // Lq and Lk straddle the 64-query and 256-key tiles; d = 20 leaves partial 16-wide panels;
    // a bias with −∞ entries (masked keys) and one batch whose keys are all masked but one
    let dm = AttnDims {
        b: 2,
        lq: 70,
        lk: 300,
        heads: 2,
        d: 20,
    };
    let c = 40;
    let q: Vec<f32> = rand_vec(30, 2 * 70 * c).iter().map(|x| x * 2.0).collect();
    let k: Vec<f32> = rand_vec(31, 2 * 300 * c).iter().map(|x| x * 2.0).collect();
    let v = rand_vec(32, 2 * 300 * c);
    let dy = rand_vec(33, 2 * 70 * c);
    let mut bias: Vec<f32> = rand_vec(34, 600).iter().map(|x| x * 4.0).collect();
    for j in (0..300).step_by(7) {
        bias[j] = f32::NEG_INFINITY;
    }
    for j in 300..600 {
        if j != 555 {
            bias[j] = f32::NEG_INFINITY;
        }
    }
    for bopt in [None, Some(&bias[..])] {
        let y = attention::attention(&q, &k, &v, dm, bopt, 0.3);
        let want = naive_attention(&q, &k, &v, dm, bopt, 0.3);
        let e = y
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(e < 2e-5, "forward: {e:e}");
        let (dq, dk, dv) = attention::attention_backward(&q, &k, &v, dm, bopt, 0.3, &dy);
        let (wq, wk, wv) = naive_backward(&q, &k, &v, dm, bopt, 0.3, &dy);
        // the dq-only backward (constant keys and values) gives the same dq
        let dq_only = attention::attention_backward_q(&q, &k, &v, dm, bopt, 0.3, &dy, None);
        let e = dq_only
            .iter()
            .zip(&dq)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(e < 1e-6, "dq-only vs full backward: {e:e}");
        // handing the forward's output and log-sum-exp in gives the same gradients
        let (o, lse) = attention::attention_lse(&q, &k, &v, dm, bopt, 0.3);
        assert_eq!(o, y);
        let saved = Some((&o[..], &lse[..]));
        let (sq, sk, sv) =
            attention::attention_backward_saved(&q, &k, &v, dm, bopt, 0.3, &dy, saved);
        assert_eq!((&sq, &sk, &sv), (&dq, &dk, &dv));
        assert_eq!(
            attention::attention_backward_q(&q, &k, &v, dm, bopt, 0.3, &dy, saved),
            dq_only
        );
        for (name, got, want) in [("dq", &dq, &wq), ("dk", &dk, &wk), ("dv", &dv, &wv)] {
            let scale = want.iter().fold(1e-9f64, |m, x| m.max(x.abs()));
            let e = got
                .iter()
                .zip(want.iter())
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0f64, f64::max);
            assert!(
                e / scale < 2e-5,
                "{name} (bias {}): {:e}",
                bopt.is_some(),
                e / scale
            );
        }
    }
}
