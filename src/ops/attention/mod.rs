//! CPU reference and backward of the `attention` family (see gpu.rs for the WGSL dispatch).
//!
//! Flash-style multi-head softmax attention: no `Lq×Lk` score matrix is built. Per (batch, head)
//! the queries are taken in blocks of [`BQ`] rows and the keys in blocks of [`BK`]; each tile's
//! scores `S = (q·scale)·Kᵀ` and its `P·V` are register-tiled GEMMs ([`gemm_serial`]), and the
//! softmax is kept online (running row max `m` and sum `l`, `O ← O·e^(m_old − m_new) + P·V`,
//! `O / l` at the end). The backward recomputes `P = e^(S + bias − lse)` per tile from the
//! forward's log-sum-exp and accumulates `dV += Pᵀ·dY`, `dS = P⊙(dY·Vᵀ − D)` with
//! `D_i = ⟨dY_i, O_i⟩`, `dQ += scale·dS·K`, `dK += scale·dSᵀ·Q` (FlashAttention-2's recurrence).
//! Work is split over (batch, head, query block) units (forward) or (batch, head) units (backward)
//! on the CPU backend's thread pool.

pub mod gpu;

use super::matmul::gemm::{self, gemm_packed, Packed, NR};
use super::matmul::gemm_serial;
use super::{par_chunks_mut, vmath};

/// Query rows per tile.
pub const BQ: usize = 72;
/// Keys per tile (a multiple of the GEMM panel width).
pub const BK: usize = 256;
const _: () = assert!(BK.is_multiple_of(NR));

/// Dimensions of one attention call: `q [b, lq, heads·d]`, `k`, `v [b, lk, heads·d]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnDims {
    pub b: usize,
    pub lq: usize,
    pub lk: usize,
    pub heads: usize,
    pub d: usize,
}

/// GEMM panels of one head's `x [l, d]` rows (`x` at the head's first element, row stride `ld`)
/// as the B operand of a product over keys: `transposed = true` packs `xᵀ [d, l]` (B's columns
/// are the l rows: the scores `Q·Kᵀ`), `false` packs `x [l, d]` (B's columns are the d channels:
/// `P·V`). Key blocks of a multiple of [`NR`] keys are then sub-views ([`key_block`]).
fn pack_head(x: &[f32], ld: usize, l: usize, d: usize, transposed: bool) -> Vec<f32> {
    if transposed {
        let stride = d * NR;
        let mut out = vec![0f32; l.div_ceil(NR) * stride];
        gemm::pack_bt(x, ld, d, l, &mut out, stride);
        out
    } else {
        let stride = l * NR;
        let mut out = vec![0f32; d.div_ceil(NR) * stride];
        gemm::pack_b(x, ld, l, d, &mut out, stride);
        out
    }
}

/// The keys `k0..` of a head packed by [`pack_head`] (`k0` a multiple of [`NR`]).
fn key_block(p: &[f32], l: usize, d: usize, k0: usize, transposed: bool) -> Packed<'_> {
    if transposed {
        Packed {
            data: &p[(k0 / NR) * d * NR..],
            panel_stride: d * NR,
        }
    } else {
        Packed {
            data: &p[k0 * NR..],
            panel_stride: l * NR,
        }
    }
}

/// [`pack_head`] for every (batch, head) of `x [b, l, heads·d]` (rows `ld ≥ heads·d` apart):
/// `[b·heads][packed]`.
fn pack_heads(
    x: &[f32],
    ld: usize,
    b: usize,
    l: usize,
    heads: usize,
    d: usize,
    transposed: bool,
) -> Vec<Vec<f32>> {
    use rayon::prelude::*;
    (0..b * heads)
        .into_par_iter()
        .map(|bh| {
            let (bi, h) = (bh / heads, bh % heads);
            pack_head(&x[bi * l * ld + h * d..], ld, l, d, transposed)
        })
        .collect()
}

/// `a [r, c]` (row stride `lda`) → `aᵀ [c, r]` into `out`.
fn transpose_into(a: &[f32], r: usize, c: usize, lda: usize, out: &mut [f32]) {
    for i in 0..r {
        for j in 0..c {
            out[j * r + i] = a[i * lda + j];
        }
    }
}

/// One query block of one head: `qs [nq, d]` (already scaled), `kp` / `vp` this head's keys
/// and values packed by [`pack_head`] (transposed / not), `bias [lk]` → `o [nq, d]` (normalised)
/// and the rows' log-sum-exp `lse [nq]` (−∞ for a row whose every score is −∞, whose output is
/// then 0).
#[allow(clippy::too_many_arguments)]
fn flash_block(
    qs: &[f32],
    nq: usize,
    d: usize,
    kp: &[f32],
    vp: &[f32],
    lk: usize,
    bias: Option<&[f32]>,
    o: &mut [f32],
    lse: &mut [f32],
) {
    let mut s = vec![0f32; nq * BK.min(lk)];
    let mut m = vec![f32::NEG_INFINITY; nq];
    let mut l = vec![0f32; nq];
    o[..nq * d].fill(0.0);
    for k0 in (0..lk).step_by(BK) {
        let nk = BK.min(lk - k0);
        let s = &mut s[..nq * nk];
        gemm_packed(
            nq,
            nk,
            d,
            qs,
            d,
            key_block(kp, lk, d, k0, true),
            s,
            nk,
            false,
        );
        for i in 0..nq {
            let row = &mut s[i * nk..(i + 1) * nk];
            if let Some(bias) = bias {
                for (x, &b) in row.iter_mut().zip(&bias[k0..k0 + nk]) {
                    *x += b;
                }
            }
            let mnew = m[i].max(vmath::max(row));
            if mnew == f32::NEG_INFINITY {
                // every score so far is −∞: nothing to add
                row.fill(0.0);
                continue;
            }
            let sum = vmath::exp_sub_sum(row, mnew);
            let alpha = if m[i] == f32::NEG_INFINITY {
                0.0
            } else {
                vmath::exp(m[i] - mnew)
            };
            if alpha != 1.0 {
                for x in &mut o[i * d..(i + 1) * d] {
                    *x *= alpha;
                }
            }
            l[i] = l[i] * alpha + sum;
            m[i] = mnew;
        }
        gemm_packed(
            nq,
            d,
            nk,
            s,
            nk,
            key_block(vp, lk, d, k0, false),
            o,
            d,
            true,
        );
    }
    for i in 0..nq {
        let inv = if l[i] > 0.0 { 1.0 / l[i] } else { 0.0 };
        for x in &mut o[i * d..(i + 1) * d] {
            *x *= inv;
        }
        lse[i] = if l[i] > 0.0 {
            m[i] + l[i].ln()
        } else {
            f32::NEG_INFINITY
        };
    }
}

/// Forward with the per-row log-sum-exp: `(out [b, lq, heads·d], lse [b·heads, lq])` (`lse` is
/// −∞ for a query whose every score is −∞).
pub fn attention_lse(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
) -> (Vec<f32>, Vec<f32>) {
    let c = dims.heads * dims.d;
    attention_strided([(q, c), (k, c), (v, c)], dims, bias, scale)
}

/// [`attention_lse`] with q, k and v given as `(slice, row stride)`: token `t` of q at
/// `q[t·ldq..][..heads·d]` (likewise k, v), so that they can be read straight out of one fused
/// `qkv [b, l, 3·heads·d]` (`(&qkv[0..], 3c)`, `(&qkv[c..], 3c)`, `(&qkv[2c..], 3c)`) without
/// copying them apart.
pub fn attention_strided(
    [(q, ldq), (k, ldk), (v, ldv)]: [(&[f32], usize); 3],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
) -> (Vec<f32>, Vec<f32>) {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dims;
    let c = heads * d;
    assert!(
        ldq >= c && ldk >= c && ldv >= c,
        "attention: row strides below {c}"
    );
    let last = |l: usize, ld: usize| if b * l == 0 { 0 } else { (b * l - 1) * ld + c };
    assert!(
        q.len() >= last(lq, ldq) && k.len() >= last(lk, ldk) && v.len() >= last(lk, ldv),
        "attention: q, k or v shorter than its rows"
    );
    let nqb = lq.div_ceil(BQ);
    let kp = pack_heads(k, ldk, b, lk, heads, d, true);
    let vp = pack_heads(v, ldv, b, lk, heads, d, false);
    // one chunk per (batch, head, query block): [o (BQ·d) | lse (BQ)], padded to BQ rows
    let per = BQ * (d + 1);
    let mut parts = vec![0f32; b * heads * nqb * per];
    par_chunks_mut(&mut parts, per, b * heads * lq * lk * d * 4, |u, pc| {
        let (bh, qb) = (u / nqb, u % nqb);
        let (bi, h) = (bh / heads, bh % heads);
        let q0 = qb * BQ;
        let nq = BQ.min(lq - q0);
        let mut qs = vec![0f32; nq * d];
        for i in 0..nq {
            let src = &q[(bi * lq + q0 + i) * ldq + h * d..][..d];
            for (x, &y) in qs[i * d..(i + 1) * d].iter_mut().zip(src) {
                *x = y * scale;
            }
        }
        let (o, lse) = pc.split_at_mut(BQ * d);
        flash_block(
            &qs,
            nq,
            d,
            &kp[bh],
            &vp[bh],
            lk,
            bias.map(|bs| &bs[bi * lk..(bi + 1) * lk]),
            o,
            lse,
        );
    });
    let mut lse = vec![0f32; b * heads * lq];
    let out = merge_tiles(&parts, per, dims, |bh, q0, pc| {
        let nq = BQ.min(lq - q0);
        lse[bh * lq + q0..bh * lq + q0 + nq].copy_from_slice(&pc[BQ * d..BQ * d + nq]);
    });
    (out, lse)
}

/// Gather per-(batch, head, query tile) parts (`part_len` floats each, the tile's `[BQ, d]` rows
/// first) into `[b, lq, heads·d]`; `extra(bh, q0, part)` sees each part too.
fn merge_tiles(
    parts: &[f32],
    part_len: usize,
    dims: AttnDims,
    mut extra: impl FnMut(usize, usize, &[f32]),
) -> Vec<f32> {
    let AttnDims {
        b, lq, heads, d, ..
    } = dims;
    let c = heads * d;
    let nqb = lq.div_ceil(BQ);
    let mut out = vec![0f32; b * lq * c];
    for bh in 0..b * heads {
        let (bi, h) = (bh / heads, bh % heads);
        for qb in 0..nqb {
            let pc = &parts[(bh * nqb + qb) * part_len..(bh * nqb + qb + 1) * part_len];
            let q0 = qb * BQ;
            for i in 0..BQ.min(lq - q0) {
                out[(bi * lq + q0 + i) * c + h * d..][..d].copy_from_slice(&pc[i * d..(i + 1) * d]);
            }
            extra(bh, q0, pc);
        }
    }
    out
}

/// `softmax(q·kᵀ·scale + bias)·v` per head: `q [b, lq, heads·d]`, `k`, `v [b, lk, heads·d]`,
/// `bias [b, lk]` (added to every head's and query's scores) → `[b, lq, heads·d]`. A query whose
/// every score is −∞ gets 0.
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    attention_lse(q, k, v, dims, bias, scale).0
}

/// `(dq, dk, dv)` of [`attention`] for the output gradient `dy [b, lq, heads·d]` (see the module
/// doc for the recurrence). Rows whose every score is −∞ contribute nothing.
pub fn attention_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    attention_backward_saved(q, k, v, dims, bias, scale, dy, None)
}

/// The forward's output and log-sum-exp ([`attention_lse`]): the ones handed in, or recomputed.
fn forward_stats<'a>(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    saved: Option<(&'a [f32], &'a [f32])>,
) -> (std::borrow::Cow<'a, [f32]>, std::borrow::Cow<'a, [f32]>) {
    use std::borrow::Cow;
    match saved {
        Some((o, lse)) => (Cow::Borrowed(o), Cow::Borrowed(lse)),
        None => {
            let (o, lse) = attention_lse(q, k, v, dims, bias, scale);
            (Cow::Owned(o), Cow::Owned(lse))
        }
    }
}

/// [`attention_backward`] with the forward's `(o, lse)` from [`attention_lse`] when the caller
/// kept them (`None`: recomputed).
#[allow(clippy::too_many_arguments)]
pub fn attention_backward_saved(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    dy: &[f32],
    saved: Option<(&[f32], &[f32])>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dims;
    let c = heads * d;
    let (o, lse) = forward_stats(q, k, v, dims, bias, scale, saved);
    // One chunk per (batch, head): [dq (lq·d) | dk (lk·d) | dv (lk·d)].
    let per = (lq + 2 * lk) * d;
    let mut grads = vec![0f32; b * heads * per];
    par_chunks_mut(&mut grads, per, b * heads * lq * lk * d * 10, |bh, gc| {
        let (bi, h) = (bh / heads, bh % heads);
        // this head's K and V as GEMM panels: Kᵀ for S, K for dQ, Vᵀ for dP
        let kh = &k[bi * lk * c + h * d..];
        let ktp = pack_head(kh, c, lk, d, true);
        let kp = pack_head(kh, c, lk, d, false);
        let vtp = pack_head(&v[bi * lk * c + h * d..], c, lk, d, true);
        let bias_b = bias.map(|bs| &bs[bi * lk..(bi + 1) * lk]);
        let lse = &lse[bh * lq..(bh + 1) * lq];
        let (dq, rest) = gc.split_at_mut(lq * d);
        let (dk, dv) = rest.split_at_mut(lk * d);
        let bk = BK.min(lk);
        let mut p = vec![0f32; BQ * bk];
        let mut dp = vec![0f32; BQ * bk];
        let mut t = vec![0f32; BQ * bk];
        for q0 in (0..lq).step_by(BQ) {
            let nq = BQ.min(lq - q0);
            let rows = QueryRows::gather(q, dy, &o, (bi * lq + q0) * c + h * d, c, nq, d);
            for k0 in (0..lk).step_by(BK) {
                let nk = BK.min(lk - k0);
                let (p, dp, t) = (&mut p[..nq * nk], &mut dp[..nq * nk], &mut t[..nq * nk]);
                let heads_k = (&ktp[..], &kp[..], &vtp[..]);
                let bias_k = bias_b.map(|bs| &bs[k0..k0 + nk]);
                let tile = (k0, nk, lk, scale);
                dq_tile(
                    &rows,
                    &lse[q0..],
                    heads_k,
                    bias_k,
                    tile,
                    p,
                    dp,
                    &mut dq[q0 * d..],
                );
                let (qs, gs) = (&rows.q[..], &rows.dy[..]);
                // dV[k0..] += Pᵀ·dY;  dK[k0..] += dSᵀ·Q
                transpose_into(p, nq, nk, nk, t);
                gemm_serial(nk, d, nq, t, nq, gs, d, &mut dv[k0 * d..], d, true);
                transpose_into(dp, nq, nk, nk, t);
                gemm_serial(nk, d, nq, t, nq, qs, d, &mut dk[k0 * d..], d, true);
            }
        }
    });
    let mut dq = vec![0f32; b * lq * c];
    let mut dk = vec![0f32; b * lk * c];
    let mut dv = vec![0f32; b * lk * c];
    for bh in 0..b * heads {
        let (bi, h) = (bh / heads, bh % heads);
        let g = &grads[bh * per..(bh + 1) * per];
        for i in 0..lq {
            dq[(bi * lq + i) * c + h * d..][..d].copy_from_slice(&g[i * d..(i + 1) * d]);
        }
        for j in 0..lk {
            let dst = (bi * lk + j) * c + h * d;
            dk[dst..dst + d].copy_from_slice(&g[(lq + j) * d..(lq + j + 1) * d]);
            dv[dst..dst + d].copy_from_slice(&g[(lq + lk + j) * d..(lq + lk + j + 1) * d]);
        }
    }
    (dq, dk, dv)
}

/// `dq` alone of [`attention_backward_saved`] (keys and values constant): the same recurrence
/// without `dK`, `dV`, split over (batch, head, query block) units.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward_q(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: AttnDims,
    bias: Option<&[f32]>,
    scale: f32,
    dy: &[f32],
    saved: Option<(&[f32], &[f32])>,
) -> Vec<f32> {
    let AttnDims {
        b,
        lq,
        lk,
        heads,
        d,
    } = dims;
    let c = heads * d;
    let (o, lse) = forward_stats(q, k, v, dims, bias, scale, saved);
    let ktp = pack_heads(k, c, b, lk, heads, d, true);
    let kp = pack_heads(k, c, b, lk, heads, d, false);
    let vtp = pack_heads(v, c, b, lk, heads, d, true);
    let nqb = lq.div_ceil(BQ);
    let mut parts = vec![0f32; b * heads * nqb * BQ * d];
    par_chunks_mut(&mut parts, BQ * d, b * heads * lq * lk * d * 6, |u, dq| {
        let (bh, qb) = (u / nqb, u % nqb);
        let (bi, h) = (bh / heads, bh % heads);
        let bias_b = bias.map(|bs| &bs[bi * lk..(bi + 1) * lk]);
        let q0 = qb * BQ;
        let nq = BQ.min(lq - q0);
        let lse = &lse[bh * lq + q0..bh * lq + q0 + nq];
        let bk = BK.min(lk);
        let rows = QueryRows::gather(q, dy, &o, (bi * lq + q0) * c + h * d, c, nq, d);
        let mut p = vec![0f32; nq * bk];
        let mut dp = vec![0f32; nq * bk];
        for k0 in (0..lk).step_by(BK) {
            let nk = BK.min(lk - k0);
            let (p, dp) = (&mut p[..nq * nk], &mut dp[..nq * nk]);
            let heads_k = (&ktp[bh][..], &kp[bh][..], &vtp[bh][..]);
            let bias_k = bias_b.map(|bs| &bs[k0..k0 + nk]);
            dq_tile(&rows, lse, heads_k, bias_k, (k0, nk, lk, scale), p, dp, dq);
        }
    });
    merge_tiles(&parts, BQ * d, dims, |_, _, _| {})
}

/// One query tile's rows for the backward: `q`, `dy` (`[nq, d]`, contiguous) and
/// `D_i = ⟨dy_i, o_i⟩`.
struct QueryRows {
    q: Vec<f32>,
    dy: Vec<f32>,
    dd: Vec<f32>,
    nq: usize,
    d: usize,
}

impl QueryRows {
    /// Rows `0..nq` of one head, the first at `row0` of `q`, `dy`, `o` (row stride `c`).
    fn gather(
        q: &[f32],
        dy: &[f32],
        o: &[f32],
        row0: usize,
        c: usize,
        nq: usize,
        d: usize,
    ) -> Self {
        let mut r = QueryRows {
            q: vec![0f32; nq * d],
            dy: vec![0f32; nq * d],
            dd: vec![0f32; nq],
            nq,
            d,
        };
        for i in 0..nq {
            let at = row0 + i * c;
            r.q[i * d..(i + 1) * d].copy_from_slice(&q[at..at + d]);
            r.dy[i * d..(i + 1) * d].copy_from_slice(&dy[at..at + d]);
            r.dd[i] = o[at..at + d]
                .iter()
                .zip(&dy[at..at + d])
                .map(|(a, b)| a * b)
                .sum();
        }
        r
    }
}

/// One (query tile, key tile) step of the backward: `p = P` (from the rows' `lse`), `dp = dS =
/// P ⊙ (dY·Vᵀ − D)·scale`, and `dq += dS·K`. `heads = (Kᵀ, K, Vᵀ)` packed by [`pack_head`];
/// `tile = (k0, nk, lk, scale)`; `bias` the tile's keys'. `p` and `dp` are left for the caller's
/// `dV` / `dK` products.
#[allow(clippy::too_many_arguments)]
fn dq_tile(
    rows: &QueryRows,
    lse: &[f32],
    heads: (&[f32], &[f32], &[f32]),
    bias: Option<&[f32]>,
    tile: (usize, usize, usize, f32),
    p: &mut [f32],
    dp: &mut [f32],
    dq: &mut [f32],
) {
    let (ktp, kp, vtp) = heads;
    let (k0, nk, lk, scale) = tile;
    let (nq, d) = (rows.nq, rows.d);
    gemm_packed(
        nq,
        nk,
        d,
        &rows.q,
        d,
        key_block(ktp, lk, d, k0, true),
        p,
        nk,
        false,
    );
    probs_from_lse(p, nq, nk, scale, bias, lse);
    gemm_packed(
        nq,
        nk,
        d,
        &rows.dy,
        d,
        key_block(vtp, lk, d, k0, true),
        dp,
        nk,
        false,
    );
    for i in 0..nq {
        let di = rows.dd[i];
        for (x, &pj) in dp[i * nk..(i + 1) * nk]
            .iter_mut()
            .zip(&p[i * nk..(i + 1) * nk])
        {
            *x = pj * (*x - di) * scale;
        }
    }
    gemm_packed(
        nq,
        d,
        nk,
        dp,
        nk,
        key_block(kp, lk, d, k0, false),
        dq,
        d,
        true,
    );
}

/// Scores `s [nq, nk]` (unscaled `q·kᵀ`) → probabilities `e^(s·scale + bias − lse)` in place;
/// rows with `lse = −∞` (every score −∞) become 0.
fn probs_from_lse(
    s: &mut [f32],
    nq: usize,
    nk: usize,
    scale: f32,
    bias: Option<&[f32]>,
    lse: &[f32],
) {
    for i in 0..nq {
        let row = &mut s[i * nk..(i + 1) * nk];
        let li = lse[i];
        if li == f32::NEG_INFINITY {
            row.fill(0.0);
            continue;
        }
        vmath::exp_affine(row, scale, bias, li);
    }
}
