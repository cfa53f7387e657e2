//! The kernel-3, stride-1, padding-1 convolution by Winograd's minimal filtering F(2×2×2, 3×3×3)
//! on the CPU: 64 multiplications per 2×2×2 output tile and channel pair instead of 216, i.e.
//! 3.4× fewer FLOPs than [`super::implicit`], traded for three cheap transforms.
//!
//! One dimension, F(2, 3) (correlation, as a CNN's convolution is): for inputs `d₀..d₃` and taps
//! `g₀..g₂`, `y₀ = g₀d₀ + g₁d₁ + g₂d₂`, `y₁ = g₀d₁ + g₁d₂ + g₂d₃` are
//! `y = Aᵀ[(G·g) ⊙ (Bᵀ·d)]` with
//!
//! ```text
//! Bᵀ·d = (d₀ − d₂,  d₁ + d₂,  d₂ − d₁,  d₁ − d₃)
//! G·g  = (g₀,  (g₀ + g₁ + g₂)/2,  (g₀ − g₁ + g₂)/2,  g₂)
//! Aᵀ·m = (m₀ + m₁ + m₂,  m₁ − m₂ − m₃)
//! ```
//!
//! In 3D the transforms apply along each axis (`ξ = 16·ξd + 4·ξh + ξw`, 64 positions), and the
//! sum over input channels is, for every `ξ`, a GEMM: with `T` tiles,
//!
//! `V[t, ξ, ci] = (Bᵀ⊗Bᵀ⊗Bᵀ)·x_tile`, `U[ci, ξ, co] = (G⊗G⊗G)·w[co, ci]`,
//! `M[ξ][t, co] = Σ_ci V[t, ξ, ci]·U[ci, ξ, co]`, `y_tile[co] = (Aᵀ⊗Aᵀ⊗Aᵀ)·M[·][t, co] + b[co]`.
//!
//! Tile `t = (td, th, tw)` covers outputs `2·t .. 2·t + 2` and reads padded inputs `2·t .. 2·t + 4`
//! (the input is zero-padded to `2·⌈D/2⌉ + 2` per axis, so odd sizes work; outputs past the
//! end are dropped). Tiles are taken in slabs ([`slab_tiles`]) so that `V` and `M` stay
//! bounded (`64·slab·(Ci + Co)` floats); within a slab the three phases each split over the
//! thread pool (tiles, then the 64 GEMMs, then tiles).
//!
//! [`applies`] chooses it for `Ci, Co ≥` [`MIN_CHANNELS`]: below that the transforms, which are
//! memory-bound, cost as much as the FLOPs they save (32 → 32 channels at 64³: ~180 ms either
//! way). In a one-off instrumented run (not committed) on a 2-core AMD EPYC host, the SS
//! decoder's 512 → 512 convolutions at 16³ went from ~430 to ~205 ms and its 128 → 128 ones at
//! 32³ from ~215 to ~135 ms; the committed measure is `contactgen bench model --backend cpu
//! --skip flow,dinov2` with and without the switch below; `CONTACTGEN_NO_WINOGRAD=1` turns it
//! off (for same-binary comparisons). The error against the direct sum is a few f32 ulps of
//! the inputs' magnitudes (the transforms only add, subtract and halve), checked against an
//! f64 reference in `tests/ops_cpu_conv3d.rs`.

// the transforms index three axes of small arrays at once; explicit indices read as the formula
#![allow(clippy::needless_range_loop)]

use super::super::matmul::gemm::{gemm_packed, Packed, KC, NR};
use super::super::par_chunks_mut;
use rayon::prelude::*;

/// V's pointer shared by the input-transform tasks, each writing its own tile's rows.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: the tasks write disjoint elements, and the buffer outlives the parallel loop.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer (a method, so that closures capture the whole `Send` wrapper).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Smallest input and output channel counts for which [`applies`] picks Winograd.
pub const MIN_CHANNELS: usize = 64;
/// Tiles per slab at most (bounds the transformed input and output held at once).
const SLAB: usize = 1024;

/// Tiles per slab for a `ci → co` convolution: each slab streams all of `U` (`64·ci·co`
/// floats) once and `V`, `M` (`64·slab·(ci + co)`) once, so a slab of about
/// `ci·co / (ci + co)` tiles keeps `U`'s share of the traffic at most that of `V` and `M`,
/// while small channel counts get small slabs whose `V` and `M` stay in cache between the
/// phases (at 32³ × 128 → 128, 1024-tile slabs left the transforms memory-bound: 64 tiles
/// took that convolution from ~230–290 ms to ~125–150 ms on a 2-core AMD EPYC, in a one-off
/// instrumented run).
fn slab_tiles(ci: usize, co: usize) -> usize {
    (ci * co / (ci + co)).next_multiple_of(8).clamp(64, SLAB)
}
/// Channel block of the transforms (a full-width SIMD vector of f32 on AVX2).
const CB: usize = 8;

/// Whether [`super::implicit::conv3d_k3p1`] hands a `ci → co` convolution to
/// [`conv3d_k3p1_winograd`].
pub fn applies(ci: usize, co: usize) -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let off = *OFF.get_or_init(|| {
        std::env::var("CONTACTGEN_NO_WINOGRAD").is_ok_and(|v| !v.is_empty() && v != "0")
    });
    !off && ci >= MIN_CHANNELS && co >= MIN_CHANNELS
}

/// `U` packed as the GEMMs' B operands, panel-major so that each output-channel panel is built
/// by one task: panel `j` (output channels `16·j..`) of position `ξ`, K-chunk `q` (input
/// channels `q·KC..`) at `data[((j·64 + ξ)·chunks + q)·KC·NR]`, i.e. block `(ξ, q)` starts at
/// `(ξ·chunks + q)·KC·NR` with a panel stride of `64·chunks·KC·NR`.
struct PackedU {
    data: Vec<f32>,
    chunks: usize,
}

impl PackedU {
    /// `w [Co, Ci, 3, 3, 3]` → `U = (G⊗G⊗G)·w`, transformed 8 output channels at a time and
    /// written straight into the packed panels (zero past `co` and past the last K row).
    fn new(w: &[f32], co: usize, ci: usize) -> Self {
        let chunks = ci.div_ceil(KC);
        let panels = co.div_ceil(NR);
        let per_panel = 64 * chunks * KC * NR;
        let mut data = vec![0f32; panels * per_panel];
        par_chunks_mut(&mut data, per_panel, ci * co * 600, |j, out| {
            for c in 0..ci {
                let (q, p) = (c / KC, c % KC);
                for half in 0..NR / CB {
                    let o0 = j * NR + half * CB;
                    if o0 >= co {
                        break;
                    }
                    let mut g = [[0f32; CB]; 27];
                    for l in 0..CB.min(co - o0) {
                        let src = &w[((o0 + l) * ci + c) * 27..][..27];
                        for (t, &v) in src.iter().enumerate() {
                            g[t][l] = v;
                        }
                    }
                    let u = transform_weight(&g);
                    for (xi, ux) in u.iter().enumerate() {
                        let at = (xi * chunks + q) * KC * NR + p * NR + half * CB;
                        out[at..at + CB].copy_from_slice(ux);
                    }
                }
            }
        });
        PackedU { data, chunks }
    }

    fn block(&self, xi: usize, q: usize) -> Packed<'_> {
        Packed {
            data: &self.data[(xi * self.chunks + q) * KC * NR..],
            panel_stride: 64 * self.chunks * KC * NR,
        }
    }
}

/// `G⊗G⊗G` of `W` 3×3×3 kernels at once (`g[kd·9 + kh·3 + kw][lane]`) → 64 positions
/// `ξ = 16·ξd + 4·ξh + ξw`.
fn transform_weight<const W: usize>(g: &[[f32; W]; 27]) -> [[f32; W]; 64] {
    #[inline(always)]
    fn g1<const W: usize>(a: [f32; W], b: [f32; W], c: [f32; W]) -> [[f32; W]; 4] {
        let mut o = [[0f32; W]; 4];
        for l in 0..W {
            o[0][l] = a[l];
            o[1][l] = 0.5 * (a[l] + b[l] + c[l]);
            o[2][l] = 0.5 * (a[l] - b[l] + c[l]);
            o[3][l] = c[l];
        }
        o
    }
    // along w: [kd][kh][ξw]
    let mut a = [[[[0f32; W]; 4]; 3]; 3];
    for (i, ai) in a.iter_mut().enumerate() {
        for (j, aij) in ai.iter_mut().enumerate() {
            let r = i * 9 + j * 3;
            *aij = g1(g[r], g[r + 1], g[r + 2]);
        }
    }
    // along h: [kd][ξh][ξw]
    let mut b = [[[[0f32; W]; 4]; 4]; 3];
    for i in 0..3 {
        for k in 0..4 {
            let t = g1(a[i][0][k], a[i][1][k], a[i][2][k]);
            for (j, v) in t.into_iter().enumerate() {
                b[i][j][k] = v;
            }
        }
    }
    // along d
    let mut u = [[0f32; W]; 64];
    for j in 0..4 {
        for k in 0..4 {
            let t = g1(b[0][j][k], b[1][j][k], b[2][j][k]);
            for (i, v) in t.into_iter().enumerate() {
                u[i * 16 + j * 4 + k] = v;
            }
        }
    }
    u
}

/// `Bᵀ` on four vectors.
#[inline(always)]
fn bt<const W: usize>(d: [[f32; W]; 4]) -> [[f32; W]; 4] {
    let mut o = [[0f32; W]; 4];
    for l in 0..W {
        o[0][l] = d[0][l] - d[2][l];
        o[1][l] = d[1][l] + d[2][l];
        o[2][l] = d[2][l] - d[1][l];
        o[3][l] = d[1][l] - d[3][l];
    }
    o
}

/// `Aᵀ` on four vectors.
#[inline(always)]
fn at<const W: usize>(m: [[f32; W]; 4]) -> [[f32; W]; 2] {
    let mut o = [[0f32; W]; 2];
    for l in 0..W {
        o[0][l] = m[0][l] + m[1][l] + m[2][l];
        o[1][l] = m[1][l] - m[2][l] - m[3][l];
    }
    o
}

/// `V[ξ, c0..c0 + W]` of one tile, written at `out[ξ·ld + c0..]` (`out` at the tile's row of
/// `V [64][ts][ci]`, `ld = ts·ci`), the tile's padded input rows at `xp[row(i, j, k)·ci + c]`,
/// `row(i, j, k) = base + i·plane + j·wp + k`.
///
/// # Safety
/// `out` must be valid for writes at `ξ·ld + c0 .. ξ·ld + c0 + W` for every `ξ < 64`, and no
/// other thread may write those elements meanwhile.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn input_tile<const W: usize>(
    xp: &[f32],
    base: usize,
    plane: usize,
    wp: usize,
    ci: usize,
    c0: usize,
    out: *mut f32,
    ld: usize,
) {
    let load = |i: usize, j: usize, k: usize| -> [f32; W] {
        let at = (base + i * plane + j * wp + k) * ci + c0;
        xp[at..at + W].try_into().expect("W floats")
    };
    // along w, then h, then d
    let mut t1 = [[[[0f32; W]; 4]; 4]; 4]; // [i][j][ξw]
    for (i, ti) in t1.iter_mut().enumerate() {
        for (j, tij) in ti.iter_mut().enumerate() {
            *tij = bt([load(i, j, 0), load(i, j, 1), load(i, j, 2), load(i, j, 3)]);
        }
    }
    let mut t2 = [[[[0f32; W]; 4]; 4]; 4]; // [i][ξh][ξw]
    for i in 0..4 {
        for k in 0..4 {
            let r = bt([t1[i][0][k], t1[i][1][k], t1[i][2][k], t1[i][3][k]]);
            for (j, v) in r.into_iter().enumerate() {
                t2[i][j][k] = v;
            }
        }
    }
    for j in 0..4 {
        for k in 0..4 {
            let r = bt([t2[0][j][k], t2[1][j][k], t2[2][j][k], t2[3][j][k]]);
            for (i, v) in r.into_iter().enumerate() {
                let xi = i * 16 + j * 4 + k;
                std::ptr::copy_nonoverlapping(v.as_ptr(), out.add(xi * ld + c0), W);
            }
        }
    }
}

/// `y_tile[8, c0..c0 + W] = (Aᵀ⊗Aᵀ⊗Aᵀ)·M[·][t, c0..]` (`m` = M of the slab, `[64][ts][co]`,
/// `tl` the tile's index in the slab), into `out` = the tile's `[8, co]` rows
/// (`8 = 4·od + 2·oh + ow`).
#[inline(always)]
fn output_tile<const W: usize>(
    m: &[f32],
    ts: usize,
    tl: usize,
    co: usize,
    c0: usize,
    out: &mut [f32],
) {
    let ld = |xi: usize| -> [f32; W] {
        let at = (xi * ts + tl) * co + c0;
        m[at..at + W].try_into().expect("W floats")
    };
    let mut p1 = [[[[0f32; W]; 2]; 4]; 4]; // [ξd][ξh][ow]
    for (i, pi) in p1.iter_mut().enumerate() {
        for (j, pij) in pi.iter_mut().enumerate() {
            let b = i * 16 + j * 4;
            *pij = at([ld(b), ld(b + 1), ld(b + 2), ld(b + 3)]);
        }
    }
    let mut p2 = [[[[0f32; W]; 2]; 2]; 4]; // [ξd][oh][ow]
    for i in 0..4 {
        for k in 0..2 {
            let r = at([p1[i][0][k], p1[i][1][k], p1[i][2][k], p1[i][3][k]]);
            for (j, v) in r.into_iter().enumerate() {
                p2[i][j][k] = v;
            }
        }
    }
    for j in 0..2 {
        for k in 0..2 {
            let r = at([p2[0][j][k], p2[1][j][k], p2[2][j][k], p2[3][j][k]]);
            for (i, v) in r.into_iter().enumerate() {
                let s = i * 4 + j * 2 + k;
                out[s * co + c0..s * co + c0 + W].copy_from_slice(&v);
            }
        }
    }
}

/// [`input_tile`] over all `ci` channels of one tile, [`CB`] at a time (8-lane AVX2 code where
/// the CPU has it: the crate's baseline is SSE2's 4 lanes).
///
/// # Safety
/// As [`input_tile`], for every channel.
unsafe fn input_tiles(
    xp: &[f32],
    base: usize,
    plane: usize,
    wp: usize,
    ci: usize,
    out: *mut f32,
    ld: usize,
) {
    #[inline(always)]
    unsafe fn body(
        xp: &[f32],
        base: usize,
        plane: usize,
        wp: usize,
        ci: usize,
        out: *mut f32,
        ld: usize,
    ) {
        let full = ci / CB * CB;
        for c0 in (0..full).step_by(CB) {
            unsafe { input_tile::<CB>(xp, base, plane, wp, ci, c0, out, ld) };
        }
        for c0 in full..ci {
            unsafe { input_tile::<1>(xp, base, plane, wp, ci, c0, out, ld) };
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2(
        xp: &[f32],
        base: usize,
        plane: usize,
        wp: usize,
        ci: usize,
        out: *mut f32,
        ld: usize,
    ) {
        unsafe { body(xp, base, plane, wp, ci, out, ld) }
    }
    #[cfg(target_arch = "x86_64")]
    if super::super::vmath::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA; the rest is the caller's contract.
        return unsafe { avx2(xp, base, plane, wp, ci, out, ld) };
    }
    unsafe { body(xp, base, plane, wp, ci, out, ld) }
}

/// [`output_tile`] over all `co` channels of tile `tl`, [`CB`] at a time (AVX2 where present).
fn output_tiles(m: &[f32], ts: usize, tl: usize, co: usize, out: &mut [f32]) {
    #[inline(always)]
    fn body(m: &[f32], ts: usize, tl: usize, co: usize, out: &mut [f32]) {
        let full = co / CB * CB;
        for c0 in (0..full).step_by(CB) {
            output_tile::<CB>(m, ts, tl, co, c0, out);
        }
        for c0 in full..co {
            output_tile::<1>(m, ts, tl, co, c0, out);
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2(m: &[f32], ts: usize, tl: usize, co: usize, out: &mut [f32]) {
        body(m, ts, tl, co, out)
    }
    #[cfg(target_arch = "x86_64")]
    if super::super::vmath::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA.
        return unsafe { avx2(m, ts, tl, co, out) };
    }
    body(m, ts, tl, co, out)
}

/// K3P1 convolution by Winograd F(2×2×2, 3×3×3) (see the module doc): `x [B, Ci, D, H, W]`,
/// `w [Co, Ci, 3, 3, 3]`, `b [Co]` → `y [B, Co, D, H, W]`.
#[allow(clippy::too_many_arguments)]
pub fn conv3d_k3p1_winograd(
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
    let u = PackedU::new(wt, co, ci);
    let tiles = [d.div_ceil(2), h.div_ceil(2), w.div_ceil(2)];
    let nt = tiles[0] * tiles[1] * tiles[2];
    let (hp, wp) = (2 * tiles[1] + 2, 2 * tiles[2] + 2);
    let plane = hp * wp;
    let vol = d * h * w;
    let mut y = vec![0f32; bsz * co * vol];
    for bi in 0..bsz {
        // zero-padded to whole tiles: 2·tiles + 2 per axis
        let xp = super::implicit::pad_channels_last(
            &x[bi * ci * vol..(bi + 1) * ci * vol],
            ci,
            [d, h, w],
            [2 * tiles[0] + 2, hp, wp],
        );
        // the output tiles' values, tile-major: [nt][8][co]
        let mut yt = vec![0f32; nt * 8 * co];
        let slab = slab_tiles(ci, co).min(nt);
        let mut v = vec![0f32; 64 * slab * ci];
        let mut m = vec![0f32; 64 * slab * co];
        for t0 in (0..nt).step_by(slab) {
            let ts = slab.min(nt - t0);
            // 1. input transform: V [64][ts][ci] (each GEMM's A contiguous), by tiles
            let v = &mut v[..64 * ts * ci];
            let vp = SendPtr(v.as_mut_ptr());
            let ld = ts * ci;
            (0..ts).into_par_iter().with_min_len(8).for_each(|tl| {
                let t = t0 + tl;
                let (td, th, tw) = (
                    t / (tiles[1] * tiles[2]),
                    (t / tiles[2]) % tiles[1],
                    t % tiles[2],
                );
                let base = 2 * td * plane + 2 * th * wp + 2 * tw;
                // SAFETY: tile tl writes only row tl of each V[ξ] (ci floats at ξ·ld + tl·ci),
                // inside the 64·ts·ci elements of v, and no other tile writes them.
                unsafe { input_tiles(&xp, base, plane, wp, ci, vp.get().add(tl * ci), ld) };
            });
            // 2. one GEMM per position: M[ξ] [ts, co] = V[:, ξ, :]·U[ξ]
            let m = &mut m[..64 * ts * co];
            par_chunks_mut(m, ts * co, 64 * ts * ci * co * 2, |xi, mx| {
                for q in 0..u.chunks {
                    let k0 = q * KC;
                    let kc = KC.min(ci - k0);
                    gemm_packed(
                        ts,
                        co,
                        kc,
                        &v[xi * ts * ci + k0..],
                        ci,
                        u.block(xi, q),
                        mx,
                        co,
                        q > 0,
                    );
                }
            });
            // 3. output transform into the slab's tiles
            let ys = &mut yt[t0 * 8 * co..(t0 + ts) * 8 * co];
            par_chunks_mut(ys, 8 * co, ts * 64 * co * 8, |tl, out| {
                output_tiles(m, ts, tl, co, out)
            });
        }
        // [nt][8][co] → y [Co, D, H, W] + bias, dropping the outputs past odd ends
        let yb = &mut y[bi * co * vol..(bi + 1) * co * vol];
        par_chunks_mut(yb, 16 * vol, co * vol * 2, |ob, yo| {
            let o0 = ob * 16;
            let no = yo.len() / vol;
            for z in 0..d {
                for yy in 0..h {
                    for xx in 0..w {
                        let t = ((z / 2) * tiles[1] + yy / 2) * tiles[2] + xx / 2;
                        let s = (z % 2) * 4 + (yy % 2) * 2 + xx % 2;
                        let src = &yt[(t * 8 + s) * co + o0..][..no];
                        let vox = (z * h + yy) * w + xx;
                        for (j, &val) in src.iter().enumerate() {
                            yo[j * vol + vox] = val + b.map_or(0.0, |b| b[o0 + j]);
                        }
                    }
                }
            }
        });
    }
    y
}
