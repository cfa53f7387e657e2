//! CPU reference and backward of the `norms` family (see gpu.rs for the WGSL dispatch).
//!
//! Statistics are accumulated in f64 per row (cheap next to the rest of a model) and the outputs
//! rounded to f32.

pub mod gpu;

use super::par_chunks_mut;

/// Rows per parallel chunk for a row-wise op.
fn rows_per_chunk(rows: usize) -> usize {
    rows.div_ceil(super::num_threads() * 4).max(1)
}

/// `Σ f(x_i)` in f64 over eight partial sums (independent chains, so that it vectorises).
#[inline(always)]
fn lanes_sum(x: &[f32], f: impl Fn(f32) -> f64) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] += f(c[l]);
        }
    }
    rest.iter().map(|&v| f(v)).sum::<f64>() + acc.iter().sum::<f64>()
}

/// `Σ f(a_i, b_i)` like [`lanes_sum`] (`a`, `b` of one length).
#[inline(always)]
fn lanes_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f64) -> f64 {
    assert_eq!(a.len(), b.len());
    let mut acc = [0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| f(x, y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += f(x[l], y[l]);
        }
    }
    rest + acc.iter().sum::<f64>()
}

/// Mean and `1/√(var + eps)` (biased variance, two passes) of one row.
fn stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len().max(1) as f64;
    let mean = lanes_sum(x, |v| v as f64) / n;
    let var = lanes_sum(x, |v| {
        let d = v as f64 - mean;
        d * d
    }) / n;
    (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
}

/// LayerNorm over the last dim: `x [rows, c]` → `y = (x − μ)/√(σ² + eps)·w + b` (biased σ²;
/// `w`, `b` `[c]` optional, each defaulting to 1 / 0).
pub fn layer_norm(
    x: &[f32],
    rows: usize,
    c: usize,
    w: Option<&[f32]>,
    b: Option<&[f32]>,
    eps: f32,
) -> Vec<f32> {
    let mut y = vec![0f32; rows * c];
    let per = rows_per_chunk(rows);
    par_chunks_mut(&mut y, per * c, rows * c * 8, |ci, yc| {
        for (ri, yr) in yc.chunks_mut(c.max(1)).enumerate() {
            let r = ci * per + ri;
            let xr = &x[r * c..(r + 1) * c];
            let (mean, rstd) = stats(xr, eps);
            let xh = xr.iter().map(|&v| (v - mean) * rstd);
            // one loop per affine case, so that each vectorises
            match (w, b) {
                (Some(w), Some(b)) => {
                    for ((y, v), (&w, &b)) in yr.iter_mut().zip(xh).zip(w.iter().zip(b)) {
                        *y = v * w + b;
                    }
                }
                (Some(w), None) => {
                    for ((y, v), &w) in yr.iter_mut().zip(xh).zip(w) {
                        *y = v * w;
                    }
                }
                (None, Some(b)) => {
                    for ((y, v), &b) in yr.iter_mut().zip(xh).zip(b) {
                        *y = v + b;
                    }
                }
                (None, None) => {
                    for (y, v) in yr.iter_mut().zip(xh) {
                        *y = v;
                    }
                }
            }
        }
    });
    y
}

/// Gradient of [`layer_norm`] w.r.t. x: with `x̂ = (x − μ)·rstd`, `g = dy·w`,
/// `dx = rstd·(g − mean(g) − x̂·mean(g·x̂))` per row.
pub fn layer_norm_backward(
    x: &[f32],
    rows: usize,
    c: usize,
    w: Option<&[f32]>,
    dy: &[f32],
    eps: f32,
) -> Vec<f32> {
    let mut dx = vec![0f32; rows * c];
    let per = rows_per_chunk(rows);
    par_chunks_mut(&mut dx, per * c, rows * c * 12, |ci, dc| {
        let mut g = vec![0f32; c];
        for (ri, dr) in dc.chunks_mut(c.max(1)).enumerate() {
            let r = ci * per + ri;
            let xr = &x[r * c..(r + 1) * c];
            let dyr = &dy[r * c..(r + 1) * c];
            let (mean, rstd) = stats(xr, eps);
            match w {
                Some(w) => {
                    for ((g, &d), &w) in g.iter_mut().zip(dyr).zip(w) {
                        *g = d * w;
                    }
                }
                None => g.copy_from_slice(dyr),
            }
            let sg = lanes_sum(&g, |v| v as f64);
            let sgx = lanes_sum2(&g, xr, |g, x| (g * (x - mean) * rstd) as f64);
            let mg = (sg / c as f64) as f32;
            let mgx = (sgx / c as f64) as f32;
            for j in 0..c {
                let xh = (xr[j] - mean) * rstd;
                dr[j] = rstd * (g[j] - mg - xh * mgx);
            }
        }
    });
    dx
}

/// `(dw, db)` of the affine [`layer_norm`]: `dw = Σ_rows dy·x̂`, `db = Σ_rows dy`, both `[c]`.
pub fn layer_norm_backward_weight(
    x: &[f32],
    rows: usize,
    c: usize,
    dy: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let parts = super::par_ranges(rows, rows * c * 6, |_, range| {
        let mut dw = vec![0f64; c];
        let mut db = vec![0f64; c];
        for r in range {
            let xr = &x[r * c..(r + 1) * c];
            let (mean, rstd) = stats(xr, eps);
            for j in 0..c {
                let g = dy[r * c + j] as f64;
                dw[j] += g * ((xr[j] - mean) * rstd) as f64;
                db[j] += g;
            }
        }
        (dw, db)
    });
    sum_parts(parts, c)
}

fn sum_parts(parts: Vec<(Vec<f64>, Vec<f64>)>, c: usize) -> (Vec<f32>, Vec<f32>) {
    let mut dw = vec![0f64; c];
    let mut db = vec![0f64; c];
    for (pw, pb) in parts {
        for j in 0..c {
            dw[j] += pw[j];
            db[j] += pb[j];
        }
    }
    (
        dw.iter().map(|&v| v as f32).collect(),
        db.iter().map(|&v| v as f32).collect(),
    )
}

/// Per-voxel statistics of a `[C, N]` block: mean and rstd per voxel, `[N]` each.
fn channel_stats(x: &[f32], c: usize, n: usize, eps: f32) -> (Vec<f32>, Vec<f32>) {
    let mut s = vec![0f64; n];
    for ch in 0..c {
        for (acc, &v) in s.iter_mut().zip(&x[ch * n..(ch + 1) * n]) {
            *acc += v as f64;
        }
    }
    let mean: Vec<f64> = s.iter().map(|v| v / c as f64).collect();
    let mut q = vec![0f64; n];
    for ch in 0..c {
        for ((acc, &v), m) in q.iter_mut().zip(&x[ch * n..(ch + 1) * n]).zip(&mean) {
            let d = v as f64 - m;
            *acc += d * d;
        }
    }
    let rstd = q
        .iter()
        .map(|v| (1.0 / (v / c as f64 + eps as f64).sqrt()) as f32)
        .collect();
    (mean.iter().map(|&v| v as f32).collect(), rstd)
}

/// Channel LayerNorm of a volume `x [B, C, N]` (N = D·H·W): normalise over C per voxel,
/// `y[b,c,p] = (x − μ_p)·rstd_p·w[c] + b[c]`.
pub fn channel_layer_norm(
    x: &[f32],
    bsz: usize,
    c: usize,
    n: usize,
    w: &[f32],
    b: &[f32],
    eps: f32,
) -> Vec<f32> {
    channel_layer_norm_then(x, bsz, c, n, w, b, eps, |_| {})
}

/// [`channel_layer_norm`], then `then` on each channel's `n` outputs as soon as they are
/// written (while in cache; the CPU backend's `channel_layer_norm_act` passes the activation).
#[allow(clippy::too_many_arguments)]
pub fn channel_layer_norm_then(
    x: &[f32],
    bsz: usize,
    c: usize,
    n: usize,
    w: &[f32],
    b: &[f32],
    eps: f32,
    then: impl Fn(&mut [f32]) + Sync,
) -> Vec<f32> {
    let mut y = vec![0f32; bsz * c * n];
    for bi in 0..bsz {
        let xb = &x[bi * c * n..(bi + 1) * c * n];
        let (mean, rstd) = channel_stats(xb, c, n, eps);
        let yb = &mut y[bi * c * n..(bi + 1) * c * n];
        par_chunks_mut(yb, n, c * n * 4, |ch, yc| {
            let xc = &xb[ch * n..(ch + 1) * n];
            for p in 0..n {
                yc[p] = (xc[p] - mean[p]) * rstd[p] * w[ch] + b[ch];
            }
            then(yc);
        });
    }
    y
}

/// Gradient w.r.t. x of [`channel_layer_norm`]: per voxel, `g = dy·w[c]`,
/// `dx = rstd·(g − mean_c(g) − x̂·mean_c(g·x̂))`.
pub fn channel_layer_norm_backward(
    x: &[f32],
    bsz: usize,
    c: usize,
    n: usize,
    w: &[f32],
    dy: &[f32],
    eps: f32,
) -> Vec<f32> {
    let mut dx = vec![0f32; bsz * c * n];
    for bi in 0..bsz {
        let off = bi * c * n;
        let xb = &x[off..off + c * n];
        let db = &dy[off..off + c * n];
        let (mean, rstd) = channel_stats(xb, c, n, eps);
        let mut sg = vec![0f64; n];
        let mut sgx = vec![0f64; n];
        for ch in 0..c {
            for p in 0..n {
                let g = db[ch * n + p] * w[ch];
                sg[p] += g as f64;
                sgx[p] += (g * (xb[ch * n + p] - mean[p]) * rstd[p]) as f64;
            }
        }
        let mg: Vec<f32> = sg.iter().map(|v| (v / c as f64) as f32).collect();
        let mgx: Vec<f32> = sgx.iter().map(|v| (v / c as f64) as f32).collect();
        par_chunks_mut(&mut dx[off..off + c * n], n, c * n * 6, |ch, dc| {
            for p in 0..n {
                let xh = (xb[ch * n + p] - mean[p]) * rstd[p];
                let g = db[ch * n + p] * w[ch];
                dc[p] = rstd[p] * (g - mg[p] - xh * mgx[p]);
            }
        });
    }
    dx
}

/// `(dw, db)` of [`channel_layer_norm`]: `dw[c] = Σ_{b,p} dy·x̂`, `db[c] = Σ_{b,p} dy`.
pub fn channel_layer_norm_backward_weight(
    x: &[f32],
    bsz: usize,
    c: usize,
    n: usize,
    dy: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<f32>) {
    let mut dw = vec![0f64; c];
    let mut dbias = vec![0f64; c];
    for bi in 0..bsz {
        let off = bi * c * n;
        let xb = &x[off..off + c * n];
        let (mean, rstd) = channel_stats(xb, c, n, eps);
        for ch in 0..c {
            let (mut sw, mut sb) = (0f64, 0f64);
            for p in 0..n {
                let g = dy[off + ch * n + p] as f64;
                sw += g * ((xb[ch * n + p] - mean[p]) * rstd[p]) as f64;
                sb += g;
            }
            dw[ch] += sw;
            dbias[ch] += sb;
        }
    }
    (
        dw.iter().map(|&v| v as f32).collect(),
        dbias.iter().map(|&v| v as f32).collect(),
    )
}

/// Floor of the per-head norm (F.normalize's eps).
pub const HEAD_NORM_EPS: f32 = 1e-12;

/// Per-head L2 norm: `x [rows, H·D]`, `gamma [H, D]`:
/// `y = x_h / max(‖x_h‖₂, 1e-12) · gamma[h] · √D` for each head slice `x_h`.
pub fn head_l2_norm(x: &[f32], rows: usize, heads: usize, d: usize, gamma: &[f32]) -> Vec<f32> {
    let c = heads * d;
    let sd = (d as f32).sqrt();
    let mut y = vec![0f32; rows * c];
    let per = rows_per_chunk(rows);
    par_chunks_mut(&mut y, per * c, rows * c * 4, |ci, yc| {
        for (ri, yr) in yc.chunks_mut(c.max(1)).enumerate() {
            let r = ci * per + ri;
            for h in 0..heads {
                let xs = &x[r * c + h * d..r * c + (h + 1) * d];
                let nrm = (xs
                    .iter()
                    .map(|&v| (v as f64) * (v as f64))
                    .sum::<f64>()
                    .sqrt() as f32)
                    .max(HEAD_NORM_EPS);
                for j in 0..d {
                    yr[h * d + j] = xs[j] / nrm * gamma[h * d + j] * sd;
                }
            }
        }
    });
    y
}

/// Gradient w.r.t. x of [`head_l2_norm`]: with `n = ‖x_h‖`, `u = x_h/n`, `g = dy·gamma·√D`:
/// `dx = (g − u·⟨u, g⟩)/n` when `n > 1e-12`, else `g/1e-12`.
pub fn head_l2_norm_backward(
    x: &[f32],
    rows: usize,
    heads: usize,
    d: usize,
    gamma: &[f32],
    dy: &[f32],
) -> Vec<f32> {
    let c = heads * d;
    let sd = (d as f32).sqrt();
    let mut dx = vec![0f32; rows * c];
    let per = rows_per_chunk(rows);
    par_chunks_mut(&mut dx, per * c, rows * c * 6, |ci, dc| {
        let mut g = vec![0f32; d];
        for (ri, dr) in dc.chunks_mut(c.max(1)).enumerate() {
            let r = ci * per + ri;
            for h in 0..heads {
                let o = r * c + h * d;
                let xs = &x[o..o + d];
                let nrm = xs
                    .iter()
                    .map(|&v| (v as f64) * (v as f64))
                    .sum::<f64>()
                    .sqrt() as f32;
                for j in 0..d {
                    g[j] = dy[o + j] * gamma[h * d + j] * sd;
                }
                if nrm > HEAD_NORM_EPS {
                    let ug: f64 = (0..d).map(|j| (xs[j] / nrm * g[j]) as f64).sum();
                    let ug = ug as f32;
                    for j in 0..d {
                        dr[h * d + j] = (g[j] - xs[j] / nrm * ug) / nrm;
                    }
                } else {
                    for j in 0..d {
                        dr[h * d + j] = g[j] / HEAD_NORM_EPS;
                    }
                }
            }
        }
    });
    dx
}
