//! CPU reference and backward of the `attention` family (see gpu.rs for the WGSL dispatch).
//!
//! Multi-head softmax attention computed one query row at a time (the `Lk` scores of one row are
//! the largest temporary: no `Lq×Lk` matrix is ever built). Work is split over (batch, head) pairs
//! on scoped threads.

pub mod gpu;

use super::par_chunks_mut;

/// Dimensions of one attention call: `q [b, lq, heads·d]`, `k`, `v [b, lk, heads·d]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnDims {
    pub b: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub d: usize,
}

/// `x [b, l, heads·d]` → `[b, heads, l, d]`.
fn split_heads(x: &[f32], b: usize, l: usize, heads: usize, d: usize) -> Vec<f32> {
    let mut y = vec![0f32; b * heads * l * d];
    for bi in 0..b {
        for t in 0..l {
            for h in 0..heads {
                let src = ((bi * l + t) * heads + h) * d;
                let dst = ((bi * heads + h) * l + t) * d;
                y[dst..dst + d].copy_from_slice(&x[src..src + d]);
            }
        }
    }
    y
}

/// `[b, heads, l, d]` → `x [b, l, heads·d]`.
fn merge_heads(x: &[f32], b: usize, l: usize, heads: usize, d: usize) -> Vec<f32> {
    let mut y = vec![0f32; b * heads * l * d];
    for bi in 0..b {
        for h in 0..heads {
            for t in 0..l {
                let src = ((bi * heads + h) * l + t) * d;
                let dst = ((bi * l + t) * heads + h) * d;
                y[dst..dst + d].copy_from_slice(&x[src..src + d]);
            }
        }
    }
    y
}

/// `Σ a⊙b` in f32 with 8 independent partial sums (vectorises).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

#[inline]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (v, &xv) in y.iter_mut().zip(x) {
        *v += a * xv;
    }
}

/// Softmax probabilities of one query row against all keys of one head:
/// `p_j = softmax_j(⟨q, k_j⟩·scale + bias_j)`, written to `p [lk]`.
fn row_probs(q: &[f32], kh: &[f32], d: usize, bias: Option<&[f32]>, scale: f32, p: &mut [f32]) {
    let mut m = f32::NEG_INFINITY;
    for (j, pj) in p.iter_mut().enumerate() {
        let mut s = dot(q, &kh[j * d..(j + 1) * d]) * scale;
        if let Some(bias) = bias {
            s += bias[j];
        }
        *pj = s;
        m = m.max(s);
    }
    if m == f32::NEG_INFINITY {
        p.fill(0.0);
        return;
    }
    let mut sum = 0f32;
    for pj in p.iter_mut() {
        *pj = (*pj - m).exp();
        sum += *pj;
    }
    let inv = 1.0 / sum;
    for pj in p.iter_mut() {
        *pj *= inv;
    }
}

/// `softmax(q·kᵀ·scale + bias)·v` per head: `q [b, lq, heads·d]`, `k`, `v [b, lk, heads·d]`,
/// `bias [b, lk]` (added to every head's and query's scores) → `[b, lq, heads·d]`.
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dims;
    let qh = split_heads(q, b, lq, heads, d);
    let kh = split_heads(k, b, lk, heads, d);
    let vh = split_heads(v, b, lk, heads, d);
    let mut out = vec![0f32; b * heads * lq * d];
    par_chunks_mut(&mut out, lq * d, b * heads * lq * lk * d * 4, |bh, oc| {
        let bi = bh / heads;
        let kb = &kh[bh * lk * d..(bh + 1) * lk * d];
        let vb = &vh[bh * lk * d..(bh + 1) * lk * d];
        let bias_b = bias.map(|bs| &bs[bi * lk..(bi + 1) * lk]);
        let mut p = vec![0f32; lk];
        for i in 0..lq {
            let qi = &qh[(bh * lq + i) * d..(bh * lq + i + 1) * d];
            row_probs(qi, kb, d, bias_b, scale, &mut p);
            let o = &mut oc[i * d..(i + 1) * d];
            for (j, &pj) in p.iter().enumerate() {
                axpy(o, pj, &vb[j * d..(j + 1) * d]);
            }
        }
    });
    merge_heads(&out, b, lq, heads, d)
}

/// `(dq, dk, dv)` of [`attention`] for the output gradient `dy [b, lq, heads·d]`. Per query row
/// the probabilities P are recomputed; `dP_j = ⟨dy_i, v_j⟩`, `dS = P⊙(dP − Σ_j P_j dP_j)`,
/// `dq_i = scale·Σ_j dS_j k_j`, `dk_j += scale·dS_j q_i`, `dv_j += P_j dy_i`.
pub fn attention_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dims;
    let qh = split_heads(q, b, lq, heads, d);
    let kh = split_heads(k, b, lk, heads, d);
    let vh = split_heads(v, b, lk, heads, d);
    let dyh = split_heads(dy, b, lq, heads, d);
    // One chunk per (batch, head): [dq (lq·d) | dk (lk·d) | dv (lk·d)].
    let per = (lq + 2 * lk) * d;
    let mut grads = vec![0f32; b * heads * per];
    par_chunks_mut(&mut grads, per, b * heads * lq * lk * d * 8, |bh, gc| {
        let bi = bh / heads;
        let kb = &kh[bh * lk * d..(bh + 1) * lk * d];
        let vb = &vh[bh * lk * d..(bh + 1) * lk * d];
        let bias_b = bias.map(|bs| &bs[bi * lk..(bi + 1) * lk]);
        let (dq, rest) = gc.split_at_mut(lq * d);
        let (dk, dv) = rest.split_at_mut(lk * d);
        let mut p = vec![0f32; lk];
        let mut ds = vec![0f32; lk];
        for i in 0..lq {
            let qi = &qh[(bh * lq + i) * d..(bh * lq + i + 1) * d];
            let gi = &dyh[(bh * lq + i) * d..(bh * lq + i + 1) * d];
            row_probs(qi, kb, d, bias_b, scale, &mut p);
            let mut delta = 0f32;
            for j in 0..lk {
                ds[j] = dot(gi, &vb[j * d..(j + 1) * d]);
                delta += p[j] * ds[j];
            }
            let dqi = &mut dq[i * d..(i + 1) * d];
            for j in 0..lk {
                let s = p[j] * (ds[j] - delta) * scale;
                axpy(dqi, s, &kb[j * d..(j + 1) * d]);
                axpy(&mut dk[j * d..(j + 1) * d], s, qi);
                axpy(&mut dv[j * d..(j + 1) * d], p[j], gi);
            }
        }
    });
    let mut dqh = vec![0f32; b * heads * lq * d];
    let mut dkh = vec![0f32; b * heads * lk * d];
    let mut dvh = vec![0f32; b * heads * lk * d];
    for bh in 0..b * heads {
        let g = &grads[bh * per..(bh + 1) * per];
        dqh[bh * lq * d..(bh + 1) * lq * d].copy_from_slice(&g[..lq * d]);
        dkh[bh * lk * d..(bh + 1) * lk * d].copy_from_slice(&g[lq * d..(lq + lk) * d]);
        dvh[bh * lk * d..(bh + 1) * lk * d].copy_from_slice(&g[(lq + lk) * d..]);
    }
    (
        merge_heads(&dqh, b, lq, heads, d),
        merge_heads(&dkh, b, lk, heads, d),
        merge_heads(&dvh, b, lk, heads, d),
    )
}
