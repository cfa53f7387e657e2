//! CPU reference and backward of the `conv3d` family (see gpu.rs for the WGSL dispatch).
//!
//! PyTorch Conv3d semantics (cross-correlation, zero padding, weight `[Co, Ci, k, k, k]`).
//! K3P1 (the decoder's, and the backward of every K3P1) runs as a channels-last implicit GEMM
//! ([`implicit`]); K2S2 builds the patch matrix `col [Ci·8, Ho·Wo]` of each output depth slice
//! and multiplies it by the weight matrix `[Co, Ci·8]`. Work is split over the thread pool.

pub mod gpu;
pub mod implicit;
pub mod winograd;

use super::matmul::{gemm_serial, transpose};
use super::{par_chunks_mut, par_ranges};
use crate::backend::Conv3dKind;

/// Geometry of one conv: input `[Ci, D, H, W]` per batch item, kernel k, stride s, padding p.
#[derive(Clone, Copy, Debug)]
struct Geo {
    ci: usize,
    d: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    od: usize,
    oh: usize,
    ow: usize,
}

impl Geo {
    fn new(kind: Conv3dKind, ci: usize, d: usize, h: usize, w: usize) -> Geo {
        let (k, s, p) = match kind {
            Conv3dKind::K3P1 => (3, 1, 1),
            Conv3dKind::K2S2 => (2, 2, 0),
        };
        let (od, oh, ow) = match kind {
            Conv3dKind::K3P1 => (d, h, w),
            Conv3dKind::K2S2 => (d / 2, h / 2, w / 2),
        };
        Geo {
            ci,
            d,
            h,
            w,
            k,
            s,
            p,
            od,
            oh,
            ow,
        }
    }
    fn kk(&self) -> usize {
        self.ci * self.k * self.k * self.k
    }
    fn ohw(&self) -> usize {
        self.oh * self.ow
    }
}

/// Output spatial dims of `kind` on an input `(d, h, w)`.
pub fn out_dims(kind: Conv3dKind, d: usize, h: usize, w: usize) -> (usize, usize, usize) {
    match kind {
        Conv3dKind::K3P1 => (d, h, w),
        Conv3dKind::K2S2 => (d / 2, h / 2, w / 2),
    }
}

/// Patch matrix of output depth slice `od` of one batch item `x [Ci, D, H, W]`:
/// `col[(ci·k + kd)·k² + kh·k + kw, oh·Wo + ow] = x[ci, od·s+kd−p, oh·s+kh−p, ow·s+kw−p]` (0 outside).
fn im2col(x: &[f32], g: &Geo, od: usize, col: &mut [f32]) {
    let ohw = g.ohw();
    let k = g.k;
    for ci in 0..g.ci {
        for kd in 0..k {
            let id = (od * g.s + kd) as isize - g.p as isize;
            for kh in 0..k {
                for kw in 0..k {
                    let row = ((ci * k + kd) * k + kh) * k + kw;
                    let dst = &mut col[row * ohw..(row + 1) * ohw];
                    if id < 0 || id >= g.d as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    for oh in 0..g.oh {
                        let ih = (oh * g.s + kh) as isize - g.p as isize;
                        let drow = &mut dst[oh * g.ow..(oh + 1) * g.ow];
                        if ih < 0 || ih >= g.h as isize {
                            drow.fill(0.0);
                            continue;
                        }
                        let src = &x[((ci * g.d + id as usize) * g.h + ih as usize) * g.w..][..g.w];
                        for (ow, dv) in drow.iter_mut().enumerate() {
                            let iw = (ow * g.s + kw) as isize - g.p as isize;
                            *dv = if iw < 0 || iw >= g.w as isize {
                                0.0
                            } else {
                                src[iw as usize]
                            };
                        }
                    }
                }
            }
        }
    }
}

/// 3D convolution: `x [B, Ci, D, H, W]`, `w [Co, Ci, k, k, k]`, `b [Co]` →
/// `y [B, Co, Do, Ho, Wo]`, `y[co, o] = b[co] + Σ_{ci,kd,kh,kw} w[co,ci,kd,kh,kw]·x[ci, o·s + kd − p, …]`.
#[allow(clippy::too_many_arguments)]
pub fn conv3d(
    kind: Conv3dKind,
    x: &[f32],
    bsz: usize,
    ci: usize,
    d: usize,
    h: usize,
    w_: usize,
    w: &[f32],
    co: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    if kind == Conv3dKind::K3P1 {
        if winograd::applies(ci, co) {
            return winograd::conv3d_k3p1_winograd(x, bsz, ci, d, h, w_, w, co, b);
        }
        return implicit::conv3d_k3p1(x, bsz, ci, d, h, w_, w, co, b);
    }
    let g = Geo::new(kind, ci, d, h, w_);
    let (kk, ohw) = (g.kk(), g.ohw());
    let in_vol = ci * d * h * w_;
    // slices ordered [B][Do][Co][Ho·Wo]
    let mut tmp = vec![0f32; bsz * g.od * co * ohw];
    par_chunks_mut(&mut tmp, co * ohw, bsz * g.od * co * kk * ohw, |si, out| {
        let (bi, od) = (si / g.od, si % g.od);
        let mut col = vec![0f32; kk * ohw];
        im2col(&x[bi * in_vol..(bi + 1) * in_vol], &g, od, &mut col);
        gemm_serial(co, ohw, kk, w, kk, &col, ohw, out, ohw, false);
    });
    let mut y = vec![0f32; tmp.len()];
    let ovol = g.od * ohw;
    for bi in 0..bsz {
        for od in 0..g.od {
            for c in 0..co {
                let src = &tmp[((bi * g.od + od) * co + c) * ohw..][..ohw];
                let dst = &mut y[(bi * co + c) * ovol + od * ohw..][..ohw];
                let bias = b.map_or(0.0, |b| b[c]);
                for (dv, sv) in dst.iter_mut().zip(src) {
                    *dv = sv + bias;
                }
            }
        }
    }
    y
}

/// Gradient w.r.t. x of [`conv3d`]: `dy [B, Co, Do, Ho, Wo]`, `w [Co, Ci, k, k, k]`, input dims
/// `(ci, d, h, w)` → `dx [B, Ci, D, H, W]`. K3P1: a K3P1 conv of dy with the flipped, transposed
/// kernel `w'[ci, co, a, b, c] = w[co, ci, 2−a, 2−b, 2−c]`. K2S2: `dx[ci, 2·o + (a,b,c)] =
/// Σ_co w[co, ci, a, b, c]·dy[co, o]` (non-overlapping patches).
#[allow(clippy::too_many_arguments)]
pub fn conv3d_backward_input(
    kind: Conv3dKind,
    dy: &[f32],
    bsz: usize,
    co: usize,
    w: &[f32],
    ci: usize,
    d: usize,
    h: usize,
    w_: usize,
) -> Vec<f32> {
    match kind {
        Conv3dKind::K3P1 => {
            let mut wf = vec![0f32; ci * co * 27];
            for o in 0..co {
                for i in 0..ci {
                    for t in 0..27 {
                        wf[(i * co + o) * 27 + t] = w[(o * ci + i) * 27 + 26 - t];
                    }
                }
            }
            conv3d(Conv3dKind::K3P1, dy, bsz, co, d, h, w_, &wf, ci, None)
        }
        Conv3dKind::K2S2 => {
            let g = Geo::new(kind, ci, d, h, w_);
            let (kk, ohw) = (g.kk(), g.ohw());
            let wt = transpose(w, co, kk); // [Ci·8, Co]
            let ovol = g.od * ohw;
            let mut tmp = vec![0f32; bsz * g.od * kk * ohw];
            par_chunks_mut(&mut tmp, kk * ohw, bsz * g.od * co * kk * ohw, |si, out| {
                let (bi, od) = (si / g.od, si % g.od);
                // dy slice [Co, Ho·Wo] with row stride Do·Ho·Wo
                let dys = &dy[bi * co * ovol + od * ohw..];
                gemm_serial(kk, ohw, co, &wt, co, dys, ovol, out, ohw, false);
            });
            let mut dx = vec![0f32; bsz * ci * d * h * w_];
            for bi in 0..bsz {
                for od in 0..g.od {
                    let colg = &tmp[(bi * g.od + od) * kk * ohw..][..kk * ohw];
                    for c in 0..ci {
                        for t in 0..8 {
                            let (a, bb, cc) = (t / 4, (t / 2) % 2, t % 2);
                            let row = &colg[(c * 8 + t) * ohw..][..ohw];
                            for oh in 0..g.oh {
                                let base =
                                    (((bi * ci + c) * d + 2 * od + a) * h + 2 * oh + bb) * w_;
                                for ow in 0..g.ow {
                                    dx[base + 2 * ow + cc] = row[oh * g.ow + ow];
                                }
                            }
                        }
                    }
                }
            }
            dx
        }
    }
}

/// `(dw [Co, Ci, k, k, k], db [Co])` of [`conv3d`]: `dw[co, r] = Σ_{b,o} dy[co, o]·col[r, o]`
/// (col = the patch matrix of the forward), `db[co] = Σ_{b,o} dy[co, o]`.
#[allow(clippy::too_many_arguments)]
pub fn conv3d_backward_weight(
    kind: Conv3dKind,
    dy: &[f32],
    co: usize,
    x: &[f32],
    bsz: usize,
    ci: usize,
    d: usize,
    h: usize,
    w_: usize,
) -> (Vec<f32>, Vec<f32>) {
    let g = Geo::new(kind, ci, d, h, w_);
    let (kk, ohw) = (g.kk(), g.ohw());
    let in_vol = ci * d * h * w_;
    let ovol = g.od * ohw;
    let slices = bsz * g.od;
    let parts = par_ranges(slices, slices * co * kk * ohw, |_, range| {
        let mut dw = vec![0f32; co * kk];
        let mut col = vec![0f32; kk * ohw];
        for si in range {
            let (bi, od) = (si / g.od, si % g.od);
            im2col(&x[bi * in_vol..(bi + 1) * in_vol], &g, od, &mut col);
            let colt = transpose(&col, kk, ohw); // [Ho·Wo, Ci·k³]
            let dys = &dy[bi * co * ovol + od * ohw..];
            gemm_serial(co, kk, ohw, dys, ovol, &colt, kk, &mut dw, kk, true);
        }
        dw
    });
    let mut dw = vec![0f32; co * kk];
    for p in parts {
        for (a, b) in dw.iter_mut().zip(p) {
            *a += b;
        }
    }
    let mut db = vec![0f32; co];
    for bi in 0..bsz {
        for (c, dbc) in db.iter_mut().enumerate() {
            let s: f64 = dy[(bi * co + c) * ovol..(bi * co + c + 1) * ovol]
                .iter()
                .map(|&v| v as f64)
                .sum();
            *dbc += s as f32;
        }
    }
    (dw, db)
}

/// 3D pixel shuffle, factor 2: `x [B, C·8, D, H, W] → y [B, C, 2D, 2H, 2W]`,
/// `y[b, c, 2d+sx, 2h+sy, 2w+sz] = x[b, c·8 + sx·4 + sy·2 + sz, d, h, w]`.
pub fn pixel_shuffle3d(x: &[f32], bsz: usize, c: usize, d: usize, h: usize, w: usize) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    shuffle_map(bsz, c, d, h, w, |src, dst| y[dst] = x[src]);
    y
}

/// Inverse of [`pixel_shuffle3d`] (and its backward): `y [B, C, 2D, 2H, 2W] → x [B, C·8, D, H, W]`;
/// `(d, h, w)` are the dims of the small volume.
pub fn pixel_unshuffle3d(
    y: &[f32],
    bsz: usize,
    c: usize,
    d: usize,
    h: usize,
    w: usize,
) -> Vec<f32> {
    let mut x = vec![0f32; y.len()];
    shuffle_map(bsz, c, d, h, w, |src, dst| x[src] = y[dst]);
    x
}

/// Calls `f(index in the [B, C·8, D, H, W] tensor, index in the [B, C, 2D, 2H, 2W] tensor)`.
fn shuffle_map(
    bsz: usize,
    c: usize,
    d: usize,
    h: usize,
    w: usize,
    mut f: impl FnMut(usize, usize),
) {
    let (d2, h2, w2) = (2 * d, 2 * h, 2 * w);
    for b in 0..bsz {
        for ch in 0..c {
            for s in 0..8 {
                let (sx, sy, sz) = (s / 4, (s / 2) % 2, s % 2);
                let src_base = (b * c * 8 + ch * 8 + s) * d * h * w;
                for di in 0..d {
                    for hi in 0..h {
                        for wi in 0..w {
                            let src = src_base + (di * h + hi) * w + wi;
                            let dst = (((b * c + ch) * d2 + 2 * di + sx) * h2 + 2 * hi + sy) * w2
                                + 2 * wi
                                + sz;
                            f(src, dst);
                        }
                    }
                }
            }
        }
    }
}
