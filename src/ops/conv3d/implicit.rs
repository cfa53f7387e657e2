//! The kernel-3, stride-1, padding-1 convolution as an implicit GEMM over a channels-last,
//! zero-padded copy of the input (no patch matrix is built).
//!
//! With `xp [(D+2)·(H+2)·(W+2), Ci]` the padded input (voxel rows, channels last) and output
//! voxel `(d, h, w)` at padded row `r = d·P + h·(W+2) + w` (`P = (H+2)·(W+2)`), the input of tap
//! `(kd, kh, kw)` is row `r + kd·P + kh·(W+2) + kw`. The three `kw` taps of one `(kd, kh)` are
//! three consecutive rows, i.e. `3·Ci` consecutive floats: so for each of the 9 `(kd, kh)` groups
//!
//! `C[r, co] += Σ_{j < 3·Ci} xp[(r + kd·P + kh·(W+2))·Ci + j] · Wg[j, co]`,
//! `Wg[kw·Ci + ci, co] = w[co, ci, kd, kh, kw]`,
//!
//! a GEMM whose A rows are read in place (consecutive rows overlap) through an indirection table
//! holding `r·Ci` for each output voxel, so that only real outputs are computed. C `[D·H·W, Co]`
//! is split into row blocks over the thread pool; each block accumulates all 9 groups while it
//! is in cache, against the weights packed once per call.

use super::super::matmul::gemm::{gemm_packed_rows, pack_b, Packed, KC, NR};
use super::super::par_chunks_mut;

/// Output rows per parallel block, at most (a multiple of the GEMM's 6-row tile); see
/// [`block_rows`].
const ROWS: usize = 480;
/// Output channels per column group (a multiple of the GEMM panel width). Each group repacks
/// (or re-reads) the block's A rows, so wider groups amortise that better; the C tile of a
/// micro-kernel call is small against its FLOPs, so C need not stay in L2. 128 → 512 took the
/// 512 → 512 channel 16³ convolution from ~118 to ~140 GFLOP/s (2-core AMD EPYC).
const NC: usize = 512;
const _: () = assert!(NC.is_multiple_of(NR) && ROWS.is_multiple_of(6));

/// The weights of one call as packed GEMM operands: group `g = kd·3 + kh`, K-chunk `q` (rows
/// `q·KC..` of `Wg`) at `data[(g·chunks + q)·panels·KC·NR]`.
struct PackedWeights {
    data: Vec<f32>,
    k: usize,
    n: usize,
    chunks: usize,
}

impl PackedWeights {
    /// `w [Co, Ci, 3, 3, 3]`.
    fn new(w: &[f32], co: usize, ci: usize) -> Self {
        let k = 3 * ci;
        let chunks = k.div_ceil(KC);
        let panels = co.div_ceil(NR);
        let stride = KC * NR;
        let mut data = vec![0f32; 9 * chunks * panels * stride];
        // one group per task: gather Wg, then pack its K-chunks
        par_chunks_mut(
            &mut data,
            chunks * panels * stride,
            9 * k * co * 8,
            |g, out| {
                let (kd, kh) = (g / 3, g % 3);
                let mut wg = vec![0f32; k * co];
                for o in 0..co {
                    let wo = &w[o * ci * 27..(o + 1) * ci * 27];
                    for c in 0..ci {
                        for kw in 0..3 {
                            wg[(kw * ci + c) * co + o] = wo[c * 27 + (kd * 3 + kh) * 3 + kw];
                        }
                    }
                }
                for q in 0..chunks {
                    let k0 = q * KC;
                    let kc = KC.min(k - k0);
                    pack_b(
                        &wg[k0 * co..],
                        co,
                        kc,
                        co,
                        &mut out[q * panels * stride..],
                        stride,
                    );
                }
            },
        );
        PackedWeights {
            data,
            k,
            n: co,
            chunks,
        }
    }

    fn block(&self, g: usize, q: usize) -> Packed<'_> {
        let panels = self.n.div_ceil(NR);
        let stride = KC * NR;
        Packed {
            data: &self.data[(g * self.chunks + q) * panels * stride..],
            panel_stride: stride,
        }
    }
}

/// Output rows per parallel block: about [`ROWS`], in a multiple of the thread count of
/// blocks of equal size (a multiple of 6), so that no worker is left with one block more than
/// the others (at 16³ = 4096 voxels, 480-row blocks gave 9 blocks to 2 workers).
fn block_rows(vol: usize) -> usize {
    let t = super::super::num_threads().max(1);
    let blocks = vol.div_ceil(ROWS * t).max(1) * t;
    vol.div_ceil(blocks).div_ceil(6).max(1) * 6
}

/// `x [Ci, D, H, W]` (one batch item) → channels-last `xp [Dp·Hp·Wp, Ci]` with voxel
/// `(z, y, x)` at padded `(z + 1, y + 1, x + 1)` and zeros elsewhere (`padded = [Dp, Hp, Wp]`,
/// each at least the size + 2; [`super::winograd`] pads further, to whole tiles).
pub(super) fn pad_channels_last(
    x: &[f32],
    ci: usize,
    [d, h, w]: [usize; 3],
    [dp, hp, wp]: [usize; 3],
) -> Vec<f32> {
    debug_assert!(dp >= d + 2 && hp >= h + 2 && wp >= w + 2);
    let plane = hp * wp * ci;
    let mut xp = vec![0f32; dp * plane];
    par_chunks_mut(&mut xp, plane, dp * plane, |pd, out| {
        if pd == 0 || pd > d {
            return;
        }
        let z = pd - 1;
        for c in 0..ci {
            for y in 0..h {
                let src = &x[((c * d + z) * h + y) * w..][..w];
                let row = ((y + 1) * wp + 1) * ci + c;
                for (xx, &v) in src.iter().enumerate() {
                    out[row + xx * ci] = v;
                }
            }
        }
    });
    xp
}

/// Output channels at most for [`conv3d_k3p1_narrow`]: below one GEMM panel's width the GEMM
/// would compute [`NR`] columns for each real one (the SS decoder's last convolution, 32 → 1 at
/// 64³, took ~130 ms through it on a 2-core AMD EPYC Zen 5 host, against ~40 for upstream).
pub const NARROW_CO: usize = 4;

/// `Σ_g Σ_{j<k} x[offs[g] + j]·w[g·k + j]` over the 9 `(kd, kh)` groups, in 8 partial sums.
#[inline(always)]
fn dot9(x: &[f32], offs: &[usize; 9], w: &[f32], k: usize) -> f32 {
    let mut acc = [0f32; 8];
    let mut tail = 0f32;
    for (g, &o) in offs.iter().enumerate() {
        let xs = &x[o..o + k];
        let ws = &w[g * k..(g + 1) * k];
        let (xc, wc) = (xs.chunks_exact(8), ws.chunks_exact(8));
        for (a, b) in xc.remainder().iter().zip(wc.remainder()) {
            tail = a.mul_add(*b, tail);
        }
        for (a, b) in xc.zip(wc) {
            for l in 0..8 {
                acc[l] = a[l].mul_add(b[l], acc[l]);
            }
        }
    }
    tail + acc.iter().sum::<f32>()
}

/// One output plane `z` of [`conv3d_k3p1_narrow`]: `out [Co, H·W]` of that plane.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn narrow_plane(
    xp: &[f32],
    wn: &[f32],
    b: Option<&[f32]>,
    ci: usize,
    [h, w]: [usize; 2],
    z: usize,
    co: usize,
    out: &mut [f32],
) {
    let (hp, wp) = (h + 2, w + 2);
    let k = 3 * ci;
    let hw = h * w;
    for yy in 0..h {
        for xx in 0..w {
            let mut offs = [0usize; 9];
            for (g, o) in offs.iter_mut().enumerate() {
                let (kd, kh) = (g / 3, g % 3);
                *o = (((z + kd) * hp + yy + kh) * wp + xx) * ci;
            }
            for o in 0..co {
                let v = dot9(xp, &offs, &wn[o * 9 * k..(o + 1) * 9 * k], k);
                out[o * hw + yy * w + xx] = b.map_or(0.0, |b| b[o]) + v;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn narrow_plane_avx2(
    xp: &[f32],
    wn: &[f32],
    b: Option<&[f32]>,
    ci: usize,
    hw: [usize; 2],
    z: usize,
    co: usize,
    out: &mut [f32],
) {
    narrow_plane(xp, wn, b, ci, hw, z, co, out)
}

/// K3P1 convolution with at most [`NARROW_CO`] output channels, voxel by voxel: each output is
/// `b[o] + Σ_{kd,kh} Σ_{j<3·Ci} xp[(r + kd·P + kh·(W+2))·Ci + j]·Wn[o, kd, kh, j]` with
/// `Wn[o, kd, kh, kw·Ci + ci] = w[o, ci, kd, kh, kw]` (the module doc's groups, as dot
/// products). Shapes as [`conv3d_k3p1`].
#[allow(clippy::too_many_arguments)]
pub fn conv3d_k3p1_narrow(
    x: &[f32],
    bsz: usize,
    ci: usize,
    d: usize,
    h: usize,
    w: usize,
    wt: &[f32],
    co: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    let k = 3 * ci;
    let mut wn = vec![0f32; co * 9 * k];
    for o in 0..co {
        for c in 0..ci {
            for t in 0..27 {
                let (g, kw) = (t / 3, t % 3);
                wn[(o * 9 + g) * k + kw * ci + c] = wt[(o * ci + c) * 27 + t];
            }
        }
    }
    let (vol, hw) = (d * h * w, h * w);
    let mut y = vec![0f32; bsz * co * vol];
    let mut plane = vec![0f32; co * hw];
    for bi in 0..bsz {
        let xp = pad_channels_last(
            &x[bi * ci * vol..(bi + 1) * ci * vol],
            ci,
            [d, h, w],
            [d + 2, h + 2, w + 2],
        );
        // planes [D][Co][H·W], then spread to [Co][D][H·W]
        let mut planes = std::mem::take(&mut plane);
        planes.resize(d * co * hw, 0.0);
        par_chunks_mut(&mut planes, co * hw, vol * co * 27 * ci, |z, out| {
            #[cfg(target_arch = "x86_64")]
            if super::super::vmath::has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA.
                unsafe { narrow_plane_avx2(&xp, &wn, b, ci, [h, w], z, co, out) };
                return;
            }
            narrow_plane(&xp, &wn, b, ci, [h, w], z, co, out);
        });
        let yb = &mut y[bi * co * vol..(bi + 1) * co * vol];
        for z in 0..d {
            for o in 0..co {
                yb[o * vol + z * hw..][..hw].copy_from_slice(&planes[(z * co + o) * hw..][..hw]);
            }
        }
        plane = planes;
    }
    y
}

/// K3P1 convolution (see the module doc): `x [B, Ci, D, H, W]`, `w [Co, Ci, 3, 3, 3]`, `b [Co]`
/// → `y [B, Co, D, H, W]`.
#[allow(clippy::too_many_arguments)]
pub fn conv3d_k3p1(
    x: &[f32],
    bsz: usize,
    ci: usize,
    d: usize,
    h: usize,
    w: usize,
    wt: &[f32],
    co: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    if co <= NARROW_CO {
        return conv3d_k3p1_narrow(x, bsz, ci, d, h, w, wt, co, b);
    }
    let pw = PackedWeights::new(wt, co, ci);
    let (hp, wp) = (h + 2, w + 2);
    let plane = hp * wp;
    let vol = d * h * w;
    // the padded row of each output voxel, times Ci
    let offsets: Vec<usize> = (0..vol)
        .map(|v| {
            let (z, yy, xx) = (v / (h * w), (v / w) % h, v % w);
            (z * plane + yy * wp + xx) * ci
        })
        .collect();
    let rows_per = block_rows(vol);
    let mut y = vec![0f32; bsz * co * vol];
    for bi in 0..bsz {
        let xb = &x[bi * ci * vol..(bi + 1) * ci * vol];
        let xp = pad_channels_last(xb, ci, [d, h, w], [d + 2, h + 2, w + 2]);
        let mut c = vec![0f32; vol * co];
        par_chunks_mut(&mut c, rows_per * co, vol * co * 54 * ci, |blk, cb| {
            let r0 = blk * rows_per;
            let rows = cb.len() / co;
            let offs = &offsets[r0..r0 + rows];
            // column groups of NC channels: the weights of one group stream once per block
            for j0 in (0..co).step_by(NC) {
                let nc = NC.min(co - j0);
                for g in 0..9 {
                    let (kd, kh) = (g / 3, g % 3);
                    let a0 = (kd * plane + kh * wp) * ci;
                    for q in 0..pw.chunks {
                        let k0 = q * KC;
                        let kc = KC.min(pw.k - k0);
                        let bw = pw.block(g, q);
                        let b = Packed {
                            data: &bw.data[(j0 / NR) * bw.panel_stride..],
                            panel_stride: bw.panel_stride,
                        };
                        let a = &xp[a0 + k0..];
                        gemm_packed_rows(nc, kc, a, offs, b, &mut cb[j0..], co, true);
                    }
                }
            }
        });
        // C [D·H·W, Co] → y [Co, D, H, W] + bias
        let yb = &mut y[bi * co * vol..(bi + 1) * co * vol];
        // blocks of 16 channels × 64 voxels, so that reads and writes both stay in cache lines
        par_chunks_mut(yb, 16 * vol, co * vol, |ob, yo| {
            let o0 = ob * 16;
            let no = yo.len() / vol;
            for v0 in (0..vol).step_by(64) {
                let nv = 64.min(vol - v0);
                for j in 0..no {
                    let bias = b.map_or(0.0, |b| b[o0 + j]);
                    let dst = &mut yo[j * vol + v0..j * vol + v0 + nv];
                    for (t, dv) in dst.iter_mut().enumerate() {
                        *dv = c[(v0 + t) * co + o0 + j] + bias;
                    }
                }
            }
        });
    }
    y
}
