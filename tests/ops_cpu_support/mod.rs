//! Helpers for the `ops_cpu_*` tests: a seeded RNG and central finite-difference checks.
#![allow(dead_code)]

use contactgen::ops::attention::AttnDims;
use contactgen::ops::{CpuBackend, CpuTensor};
use contactgen::Backend;

/// splitmix64 stream mapped to uniform f32 in [−1, 1).
pub fn rand_vec(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0x1234_5678);
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

pub fn up(shape: &[usize], data: &[f32]) -> CpuTensor {
    CpuBackend.upload(shape, data).unwrap()
}

pub fn rand_t(seed: u64, shape: &[usize]) -> CpuTensor {
    let n = shape.iter().product();
    up(shape, &rand_vec(seed, n))
}

/// `Σ seed·y` in f64.
pub fn weighted(seed: &[f32], y: &[f32]) -> f64 {
    assert_eq!(seed.len(), y.len());
    seed.iter().zip(y).map(|(&a, &b)| a as f64 * b as f64).sum()
}

/// Checks an analytic gradient `grad` of `loss(x)` against central differences with step `h` at
/// up to `samples` indices (all when the input is small). Asserts the worst error, normalised by
/// the largest |gradient| checked, is ≤ tol, and returns it.
pub fn check_grad(
    what: &str,
    x: &[f32],
    grad: &[f32],
    h: f32,
    samples: usize,
    tol: f64,
    mut loss: impl FnMut(&[f32]) -> f64,
) -> f64 {
    assert_eq!(x.len(), grad.len(), "{what}: gradient length");
    let idx: Vec<usize> = if x.len() <= samples {
        (0..x.len()).collect()
    } else {
        let r = rand_vec(x.len() as u64 + 77, samples);
        r.iter()
            .map(|v| (((v + 1.0) * 0.5 * x.len() as f32) as usize).min(x.len() - 1))
            .collect()
    };
    let mut xp = x.to_vec();
    let mut worst = 0f64;
    let mut scale = 1e-30f64;
    let mut pairs = Vec::new();
    for &i in &idx {
        let orig = xp[i];
        xp[i] = orig + h;
        let lp = loss(&xp);
        xp[i] = orig - h;
        let lm = loss(&xp);
        xp[i] = orig;
        // the actual step in f32
        let step = ((orig + h) as f64) - ((orig - h) as f64);
        let fd = (lp - lm) / step;
        pairs.push((i, fd, grad[i] as f64));
        scale = scale.max(fd.abs()).max((grad[i] as f64).abs());
    }
    let mut at = (0, 0.0, 0.0);
    for &(i, fd, g) in &pairs {
        let e = (fd - g).abs() / scale;
        if e > worst {
            worst = e;
            at = (i, fd, g);
        }
    }
    assert!(
        worst <= tol,
        "{what}: finite-difference error {worst:.3e} > {tol:.1e} at index {}: fd {} analytic {}",
        at.0,
        at.1,
        at.2
    );
    worst
}

/// `x·Wᵀ + b` in f64 (`x [rows, inp]`, `w [out, inp]`).
pub fn naive_linear(
    x: &[f32],
    rows: usize,
    inp: usize,
    w: &[f32],
    out: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    let mut y = vec![0f32; rows * out];
    for r in 0..rows {
        for o in 0..out {
            let mut s = b.map_or(0.0, |b| b[o] as f64);
            for i in 0..inp {
                s += x[r * inp + i] as f64 * w[o * inp + i] as f64;
            }
            y[r * out + o] = s as f32;
        }
    }
    y
}

/// Largest absolute difference over the largest magnitude of `b`.
pub fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(1e-30f32, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
        / scale
}

/// The f64 softmax probabilities of attention, the direct form: `probs(bi, h, i)` = row `i` of
/// head `h` in batch `bi`, `softmax_j(scale·q_i·k_j + bias[bi, j])` over the `lk` keys (`q [b, lq,
/// heads·d]`, `k [b, lk, heads·d]`, `bias [b, lk]`).
pub fn naive_probs<'a>(
    q: &'a [f32],
    k: &'a [f32],
    dm: AttnDims,
    bias: Option<&'a [f32]>,
    scale: f32,
) -> impl Fn(usize, usize, usize) -> Vec<f64> + 'a {
    let AttnDims {
        lq, lk, heads, d, ..
    } = dm;
    let c = heads * d;
    move |bi, h, i| {
        let s: Vec<f64> = (0..lk)
            .map(|j| {
                let t: f64 = (0..d)
                    .map(|e| {
                        q[(bi * lq + i) * c + h * d + e] as f64
                            * k[(bi * lk + j) * c + h * d + e] as f64
                    })
                    .sum();
                t * scale as f64 + bias.map_or(0.0, |bs| bs[bi * lk + j] as f64)
            })
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
        s.iter().map(|x| (x - m).exp() / z).collect()
    }
}

/// Softmax attention in f64, the direct form: `q [b, lq, heads·d]`, `k`, `v [b, lk, heads·d]`,
/// `bias [b, lk]` → `[b, lq, heads·d]`.
pub fn naive_attention(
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
    let probs = naive_probs(q, k, dm, bias, scale);
    let mut y = vec![0f32; b * lq * c];
    for bi in 0..b {
        for h in 0..heads {
            for i in 0..lq {
                let p = probs(bi, h, i);
                for e in 0..d {
                    let o: f64 = (0..lk)
                        .map(|j| p[j] * v[(bi * lk + j) * c + h * d + e] as f64)
                        .sum();
                    y[(bi * lq + i) * c + h * d + e] = o as f32;
                }
            }
        }
    }
    y
}
