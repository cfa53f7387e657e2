//! The CPU backend's GEMM engine: `C (+)= A·B` in f32, Goto-style.
//!
//! - B is packed per K-block of [`KC`] rows into [`NR`]-wide column panels (`[panel][p][NR]`,
//!   zero padded), from a row-major B or from Bᵀ (a PyTorch Linear weight `[out, in]` is Bᵀ, so
//!   no transposed copy of the weight is ever made). Callers that reuse one B many times (the
//!   attention tiles) pack it once with [`pack_b`] / [`pack_bt`] and call [`gemm_packed`].
//! - A is packed per [`MC`]-row block into strips of [`MR`] rows, `[strip][p][MR]` (rows past the
//!   end repeat the last one), so the micro-kernel reads one contiguous stream; the block is
//!   packed once and reused by every panel.
//! - The micro-kernel keeps an `MR × NR` = 6 × 16 tile of C in twelve 8-lane registers (AVX2 +
//!   FMA, detected at run time) and adds it into C; a portable kernel of the same shape is the
//!   fallback (and what the tests compare the SIMD one against). Where the CPU has AVX-512F, two
//!   neighbouring panels and two strips are done at once: a 12 × 32 tile in 24 of the 32 16-lane
//!   registers (two B loads and twelve broadcasts per 24 FMAs); a lone last strip takes a 6 × 32
//!   tile and the ragged panel edges the AVX2 one. On a 2-core Intel AVX-512 host a 1374 × 1024 ×
//!   4096 product went from ~70 (6 × 32) to ~96 GFLOP/s on one thread, ~104 to ~157 on two
//!   (MKL's sgemm there: 111 and 210), timed by a one-off scratch program, not a committed
//!   benchmark; `contactgen profile bench model --backend cpu` shows the models' linears.
//! - [`gemm`] packs B once and splits C over the thread pool by row blocks, or by column panels
//!   when C has too few rows to share out.
//! - On the AVX2 path, a call over at most [`DIRECT_PANELS`] panels does not pack A: the
//!   micro-kernel broadcasts straight from A's rows ([`direct_block`]). [`gemm`]'s jobs then go
//!   through C in chunks of that many panels, outermost, so every chunk takes that path and a
//!   job's C band stays in cache over the K-blocks.
//! - On the AVX-512 path the same holds for calls over at most [`DIRECT_PANELS`] panels
//!   ([`direct_block_512`], a 6 × 32 tile on A's rows in place), but [`gemm`]'s jobs keep the
//!   whole width, so only narrow products take it: the convolutions' GEMMs (a 32-channel
//!   layer at 64³ is two panels, so packing A cost about as much as its FMAs). On a 2-core AMD
//!   EPYC Zen 5 host the SS decoder's four 32 → 32 convolutions at 64³ went from ~575 to ~350
//!   ms (`contactgen profile bench model --backend cpu --skip flow,dinov2 --trace`, twice each,
//!   alternated).

use super::super::{num_threads, vmath};
use rayon::prelude::*;

/// Rows of the register tile.
pub const MR: usize = 6;
/// Columns of the register tile (= width of a packed B panel).
pub const NR: usize = 16;
/// Depth of one packed K-block.
pub const KC: usize = 256;
/// On the AVX2 path, calls over at most this many panels read A in place instead of packing
/// it ([`direct_block`]). Packing costs about 1.7 cycles per element (scalar strided stores),
/// i.e. about 1.4 panels' worth of FMAs, so with few panels it is not amortised. Timed by a
/// one-off scratch program (not committed) on a 2-core AMD EPYC, conv3d K3P1 before Winograd,
/// same binary, interleaved runs: 128 → 128 channels at 32³
/// (8 panels) ~120 → ~135 GFLOP/s, 32 → 32 at 64³ (2 panels) ~63 → ~82, 512 → 512 at 16³
/// (32 panels) the same within noise, so packing stays beyond 16 panels.
const DIRECT_PANELS: usize = 16;
/// Rows of A per L2 block (a multiple of [`MR`]).
pub const MC: usize = 120;

/// Where B comes from.
#[derive(Clone, Copy, Debug)]
pub enum BSource<'a> {
    /// `B [k, n]` row-major with row stride `ld`.
    Rows(&'a [f32], usize),
    /// `Bᵀ [n, k]` row-major with row stride `ld` (B's column j is row j).
    Transposed(&'a [f32], usize),
}

/// How the rows of A are found in the slice handed to the kernel.
#[derive(Clone, Copy, Debug)]
enum ARows<'a> {
    /// row `i` at `i · lda`
    Strided(usize),
    /// row `i` at `offsets[i]` (an indirection table: the implicit convolution's voxels)
    Offsets(&'a [usize]),
}

impl ARows<'_> {
    #[inline(always)]
    fn at(&self, i: usize) -> usize {
        match self {
            ARows::Strided(lda) => i * lda,
            ARows::Offsets(o) => o[i],
        }
    }
}

/// Packed panels of B: panel `j` holds B's columns `j·NR..` as `[p][NR]` for the block's K rows,
/// starting at `data[j · panel_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct Packed<'a> {
    pub data: &'a [f32],
    pub panel_stride: usize,
}

/// Pack rows `0..k` and columns `0..n` of row-major `b` (stride `ldb`) into `out` as panels of
/// stride `panel_stride ≥ k·NR` (the padding columns of the last panel are zeroed).
pub fn pack_b(b: &[f32], ldb: usize, k: usize, n: usize, out: &mut [f32], panel_stride: usize) {
    for pj in 0..n.div_ceil(NR) {
        let j0 = pj * NR;
        let nr = NR.min(n - j0);
        let dst = &mut out[pj * panel_stride..pj * panel_stride + k * NR];
        for p in 0..k {
            let src = &b[p * ldb + j0..p * ldb + j0 + nr];
            dst[p * NR..p * NR + nr].copy_from_slice(src);
            dst[p * NR + nr..(p + 1) * NR].fill(0.0);
        }
    }
}

/// [`pack_b`] from `bt = Bᵀ [n, k]` (stride `ldbt`): column j of B is row j of `bt`.
pub fn pack_bt(bt: &[f32], ldbt: usize, k: usize, n: usize, out: &mut [f32], panel_stride: usize) {
    for pj in 0..n.div_ceil(NR) {
        let j0 = pj * NR;
        let nr = NR.min(n - j0);
        let dst = &mut out[pj * panel_stride..pj * panel_stride + k * NR];
        if nr < NR {
            dst.fill(0.0);
        }
        for jj in 0..nr {
            let src = &bt[(j0 + jj) * ldbt..(j0 + jj) * ldbt + k];
            for (p, &v) in src.iter().enumerate() {
                dst[p * NR + jj] = v;
            }
        }
    }
}

fn pack_block(src: BSource<'_>, k0: usize, kc: usize, n: usize, out: &mut [f32], stride: usize) {
    match src {
        BSource::Rows(b, ld) => pack_b(&b[k0 * ld..], ld, kc, n, out, stride),
        BSource::Transposed(bt, ld) => pack_bt(&bt[k0..], ld, kc, n, out, stride),
    }
}

thread_local! {
    /// Each thread's packed-A block for [`kernel_body`].
    static APACK: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Each thread's packed-B buffer for [`gemm_serial`] (no allocation per call: the
    /// convolution and attention tiles call it thousands of times per op).
    static PACK: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Single-threaded `C (+)= A·B`: `A [m, k]` (stride `lda`), B from `b`, `C [m, n]` (stride
/// `ldc`); `accumulate = false` overwrites C.
#[allow(clippy::too_many_arguments)]
pub fn gemm_serial_src(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: BSource<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if !accumulate {
        zero_rows(c, m, n, ldc);
    }
    if k == 0 {
        return;
    }
    let stride = KC.min(k) * NR;
    let need = n.div_ceil(NR) * stride;
    PACK.with(|buf| {
        let mut buf = buf.borrow_mut();
        if buf.len() < need {
            buf.resize(need, 0.0);
        }
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            pack_block(b, k0, kc, n, &mut buf[..need], stride);
            let p = Packed {
                data: &buf[..need],
                panel_stride: stride,
            };
            kernel(
                m,
                0..n.div_ceil(NR),
                n,
                kc,
                &a[k0..],
                ARows::Strided(lda),
                p,
                c,
                ldc,
            );
        }
    });
}

/// `C (+)= A·B` with B already packed (`k` rows, `n` columns; any `k`).
#[allow(clippy::too_many_arguments)]
pub fn gemm_packed(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    packed_product(m, n, k, a, ARows::Strided(lda), b, c, ldc, accumulate);
}

/// [`gemm_packed`] with A's row `i` at `a[offsets[i]..offsets[i] + k]` (an indirection table,
/// `m = offsets.len()`).
#[allow(clippy::too_many_arguments)]
pub fn gemm_packed_rows(
    n: usize,
    k: usize,
    a: &[f32],
    offsets: &[usize],
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let m = offsets.len();
    packed_product(m, n, k, a, ARows::Offsets(offsets), b, c, ldc, accumulate);
}

/// The body of [`gemm_packed`] and [`gemm_packed_rows`].
#[allow(clippy::too_many_arguments)]
fn packed_product(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    rows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if !accumulate {
        zero_rows(c, m, n, ldc);
    }
    if k > 0 {
        kernel(m, 0..n.div_ceil(NR), n, k, a, rows, b, c, ldc);
    }
}

fn zero_rows(c: &mut [f32], m: usize, n: usize, ldc: usize) {
    for i in 0..m {
        c[i * ldc..i * ldc + n].fill(0.0);
    }
}

/// C pointer shared by the workers of [`gemm`]: each writes a disjoint block of rows × panels.
#[derive(Clone, Copy)]
struct CPtr(*mut f32);
// SAFETY: the jobs of `gemm` write disjoint elements of C, and the pointer outlives them (the
// parallel iterator is joined before `gemm` returns).
unsafe impl Send for CPtr {}
unsafe impl Sync for CPtr {}

impl CPtr {
    /// The pointer (a method, so that closures capture the whole `Send` wrapper).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// What C starts from in [`gemm_init`].
#[derive(Clone, Copy, Debug)]
pub enum Init<'a> {
    /// `C += A·B`.
    Accumulate,
    /// `C = A·B`.
    Zero,
    /// `C[i][j] = bias[j] + (A·B)[i][j]` (`bias` has at least `n` values).
    Bias(&'a [f32]),
}

impl Init<'_> {
    /// Set rows `rows` × columns `cols` of C (row stride `ldc`) to the start value.
    fn apply(
        self,
        c: &mut [f32],
        ldc: usize,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
    ) {
        let start = match self {
            Init::Accumulate => return,
            Init::Zero => None,
            Init::Bias(b) => Some(&b[cols.clone()]),
        };
        for i in rows {
            let row = &mut c[i * ldc + cols.start..i * ldc + cols.end];
            match start {
                None => row.fill(0.0),
                Some(b) => row.copy_from_slice(b),
            }
        }
    }
}

/// The packed B of the last large [`gemm`] call, kept for the next one: a fresh buffer of that
/// size costs a page fault per 4 KiB on first touch (16 MiB for a 4096 × 1024 weight).
static BSTORE: std::sync::Mutex<Vec<f32>> = std::sync::Mutex::new(Vec::new());

/// Multithreaded `C (+)= A·B` (see the module doc). Slices must hold `(rows−1)·ld + cols`
/// elements.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: BSource<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let init = if accumulate {
        Init::Accumulate
    } else {
        Init::Zero
    };
    gemm_init(m, n, k, a, lda, b, c, ldc, init);
}

/// [`gemm`] from a chosen start value of C ([`Init`]). On the thread pool each job sets its own
/// band of C just before it accumulates into it (in parallel, and while the band is in cache),
/// instead of a serial pass over the whole output first.
#[allow(clippy::too_many_arguments)]
pub fn gemm_init(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: BSource<'_>,
    c: &mut [f32],
    ldc: usize,
    init: Init<'_>,
) {
    gemm_init_then(m, n, k, a, lda, b, c, ldc, init, None);
}

/// What [`gemm_init_then`] runs on each finished piece of C: `epi(i, j0, seg)` gets row `i`'s
/// columns `j0..j0 + seg.len()` once every K-block has been added into them, so that an
/// elementwise map (an activation, a gated residual) runs while the piece is still in cache
/// instead of in a second pass over the whole output. Every element of C is handed over exactly
/// once.
pub type Epilogue<'a> = &'a (dyn Fn(usize, usize, &mut [f32]) + Sync);

/// [`gemm_init`], then `epi` ([`Epilogue`]) over C's rows `0..m`, columns `0..n`, piece by
/// piece as each job finishes it.
#[allow(clippy::too_many_arguments)]
pub fn gemm_init_then(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: BSource<'_>,
    c: &mut [f32],
    ldc: usize,
    init: Init<'_>,
    epi: Option<Epilogue<'_>>,
) {
    if m == 0 || n == 0 {
        return;
    }
    let finish = |c: &mut [f32], rows: std::ops::Range<usize>, cols: std::ops::Range<usize>| {
        if let Some(epi) = epi {
            for i in rows {
                epi(
                    i,
                    cols.start,
                    &mut c[i * ldc + cols.start..i * ldc + cols.end],
                );
            }
        }
    };
    if let Init::Bias(bias) = init {
        assert!(
            bias.len() >= n,
            "gemm bias: {} values for {n} columns",
            bias.len()
        );
    }
    let threads = num_threads();
    let work = m * n * k.max(1);
    if threads <= 1 || work < 1 << 18 || k == 0 {
        init.apply(c, ldc, 0..m, 0..n);
        gemm_serial_src(m, n, k, a, lda, b, c, ldc, true);
        finish(c, 0..m, 0..n);
        return;
    }
    let c = &mut c[..(m - 1) * ldc + n];
    let panels = n.div_ceil(NR);
    let kblocks = k.div_ceil(KC);
    // every K-block packed once, side by side: block q's panels start at q·panels·KC·NR
    let stride = KC.min(k) * NR;
    // 64-byte aligned, so that every 16-wide panel row is one cache line; the buffer of the last
    // call is reused (another call running at the same time finds it taken and allocates)
    let need = kblocks * panels * stride + 16;
    let mut store = std::mem::take(&mut *BSTORE.lock().unwrap_or_else(|e| e.into_inner()));
    if store.len() < need {
        store = vec![0f32; need];
    }
    let off = store.as_ptr().align_offset(64).min(16);
    let packed = &mut store[off..off + kblocks * panels * stride];
    packed
        .par_chunks_mut(panels * stride)
        .enumerate()
        .for_each(|(q, out)| {
            let k0 = q * KC;
            pack_block(b, k0, KC.min(k - k0), n, out, stride);
        });
    // jobs: row blocks when there are enough rows, else column-panel ranges
    let row_jobs = m.div_ceil(MR);
    let jobs: Vec<(std::ops::Range<usize>, std::ops::Range<usize>)> =
        if row_jobs >= 4 * threads || panels < 2 * threads {
            let per = row_jobs.div_ceil(4 * threads).max(1) * MR;
            (0..m)
                .step_by(per)
                .map(|r0| (r0..(r0 + per).min(m), 0..panels))
                .collect()
        } else {
            let per = panels.div_ceil(4 * threads).max(1);
            (0..panels)
                .step_by(per)
                .map(|p0| (0..m, p0..(p0 + per).min(panels)))
                .collect()
        };
    let cp = CPtr(c.as_mut_ptr());
    let clen = c.len();
    let chunk = column_chunk();
    jobs.into_par_iter().for_each(|(rows, pans)| {
        // SAFETY: this job's elements (rows × columns of its panels) are disjoint from every
        // other job's, within the `clen` elements of C.
        let c = unsafe { std::slice::from_raw_parts_mut(cp.get(), clen) };
        // column chunks outermost: the job's C rows × chunk stay in cache over all K-blocks
        for cols in column_chunks(pans.clone(), chunk) {
            init.apply(
                c,
                ldc,
                rows.clone(),
                cols.start * NR..(cols.end * NR).min(n),
            );
            for q in 0..kblocks {
                let k0 = q * KC;
                let kc = KC.min(k - k0);
                let p = Packed {
                    data: &packed[q * panels * stride..(q + 1) * panels * stride],
                    panel_stride: stride,
                };
                kernel(
                    rows.len(),
                    cols.clone(),
                    n,
                    kc,
                    &a[rows.start * lda + k0..],
                    ARows::Strided(lda),
                    p,
                    &mut c[rows.start * ldc..],
                    ldc,
                );
            }
            finish(c, rows.clone(), cols.start * NR..(cols.end * NR).min(n));
        }
    });
    // keep the larger of this buffer and one a concurrent call may have put back
    let mut slot = BSTORE.lock().unwrap_or_else(|e| e.into_inner());
    if slot.len() < store.len() {
        *slot = store;
    }
}

static FORCE_PORTABLE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// For tests: from now on every GEMM of this process takes the portable micro-kernel and the
/// job layout of a CPU without AVX2 + FMA (whole-width column chunks, A packed), as an aarch64
/// robot's CPU backend does, whatever this CPU has. Process-wide, so a test binary that sets
/// it should hold only such tests.
pub fn force_portable(on: bool) {
    FORCE_PORTABLE.store(on, std::sync::atomic::Ordering::Relaxed);
}

fn portable_forced() -> bool {
    FORCE_PORTABLE.load(std::sync::atomic::Ordering::Relaxed)
}

/// `pans` cut into consecutive ranges of at most `chunk` panels (`chunk` = `usize::MAX`: the
/// whole range at once, wherever it starts). [`gemm`]'s jobs walk their panels in these.
pub fn column_chunks(
    pans: std::ops::Range<usize>,
    chunk: usize,
) -> impl Iterator<Item = std::ops::Range<usize>> {
    let chunk = chunk.max(1);
    let end = pans.end;
    pans.step_by(chunk)
        .map(move |p0| p0..p0.saturating_add(chunk).min(end))
}

/// Panels per column chunk of [`gemm`]'s jobs: on the AVX2 path [`DIRECT_PANELS`], so that a
/// chunk reads A in place (nothing to pack per chunk) and the job's C band × chunk stays in
/// cache across K-blocks; the AVX-512 path packs A, so it keeps the whole width per K-block.
fn column_chunk() -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if !portable_forced() && !vmath::has_avx512f() && vmath::has_avx2_fma() {
            return DIRECT_PANELS;
        }
    }
    usize::MAX
}

/// `C += A·B` for rows `0..m` and the panels in `pans` (`n` = B's full width, for the last
/// panel's width), B packed with `kc` rows per panel.
#[allow(clippy::too_many_arguments)]
fn kernel(
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    rows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
) {
    match rows {
        ARows::Strided(lda) => assert!(m == 0 || a.len() >= (m - 1) * lda + kc),
        ARows::Offsets(o) => assert!(o.len() >= m && o[..m].iter().all(|&r| r + kc <= a.len())),
    }
    assert!(pans.end == 0 || b.data.len() >= (pans.end - 1) * b.panel_stride + kc * NR);
    assert!(m == 0 || c.len() >= (m - 1) * ldc + n.min(pans.end * NR));
    #[cfg(target_arch = "x86_64")]
    if !portable_forced() {
        if vmath::has_avx512f() && vmath::has_avx2_fma() {
            // SAFETY: the CPU has AVX-512F, AVX2 and FMA; the bounds are asserted above.
            unsafe { kernel_avx512(m, pans, n, kc, a, rows, b, c, ldc) };
            return;
        }
        if vmath::has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA; the bounds are asserted above.
            unsafe { kernel_avx2(m, pans, n, kc, a, rows, b, c, ldc) };
            return;
        }
    }
    kernel_body::<0>(m, pans, n, kc, a, rows, b, c, ldc);
}

/// Which micro-kernel [`gemm_forced`] runs, whatever the CPU would pick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ForcedKernel {
    /// The portable 6 × 16 tile (what CPUs without AVX2 + FMA run).
    Portable,
    /// The AVX2 6 × 16 tile, also on CPUs with AVX-512.
    Avx2,
    /// The AVX-512 tiles (12 × 32 packed, 6 × 32 direct, AVX2 at the edges).
    Avx512,
}

/// `C += A·B` (B row-major) through [`kernel`]'s blocked loops on one chosen micro-kernel, single
/// threaded, B packed whole; for tests comparing the tiles. `false` (nothing done) when the CPU
/// cannot run the chosen one.
#[allow(clippy::too_many_arguments)]
pub fn gemm_forced(
    which: ForcedKernel,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    let (avx2, avx512) = (vmath::has_avx2_fma(), vmath::has_avx512f());
    #[cfg(not(target_arch = "x86_64"))]
    let (avx2, avx512) = (false, false);
    if (which == ForcedKernel::Avx2 && !avx2)
        || (which == ForcedKernel::Avx512 && !(avx2 && avx512))
    {
        return false;
    }
    if m == 0 || n == 0 || k == 0 {
        return true;
    }
    let stride = k * NR;
    let mut buf = vec![0f32; n.div_ceil(NR) * stride];
    pack_b(b, ldb, k, n, &mut buf, stride);
    let p = Packed {
        data: &buf,
        panel_stride: stride,
    };
    let (pans, rows) = (0..n.div_ceil(NR), ARows::Strided(lda));
    match which {
        ForcedKernel::Portable => kernel_body::<0>(m, pans, n, k, a, rows, p, c, ldc),
        // SAFETY: the CPU has AVX2 and FMA (checked above); the shapes are consistent by
        // construction.
        #[cfg(target_arch = "x86_64")]
        ForcedKernel::Avx2 => unsafe { kernel_avx2(m, pans, n, k, a, rows, p, c, ldc) },
        // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked above).
        #[cfg(target_arch = "x86_64")]
        ForcedKernel::Avx512 => unsafe { kernel_avx512(m, pans, n, k, a, rows, p, c, ldc) },
        #[cfg(not(target_arch = "x86_64"))]
        ForcedKernel::Avx2 | ForcedKernel::Avx512 => {
            unreachable!("no AVX2 off x86_64 (returned above)")
        }
    }
    true
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_avx2(
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    rows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
) {
    kernel_body::<1>(m, pans, n, kc, a, rows, b, c, ldc);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_avx512(
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    rows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
) {
    kernel_body::<2>(m, pans, n, kc, a, rows, b, c, ldc);
}

/// The blocked loops over row blocks, panels and row strips; `SIMD` = 0 portable, 1 AVX2 + FMA,
/// 2 AVX-512F (panel pairs, AVX2 at the edges).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn kernel_body<const SIMD: u8>(
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    arows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
) {
    APACK.with(|buf| {
        let mut buf = buf.borrow_mut();
        let need = MC.min(m).div_ceil(MR) * MR * kc;
        if buf.len() < need {
            buf.resize(need, 0.0);
        }
        kernel_blocks::<SIMD>(m, pans, n, kc, a, arows, b, c, ldc, &mut buf);
    });
}

/// [`kernel_body`] with its packed-A buffer.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn kernel_blocks<const SIMD: u8>(
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    arows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    apack: &mut [f32],
) {
    let mut tmp = [[0f32; NR]; MR];
    let step = if SIMD == 2 { 2 } else { 1 };
    for i0b in (0..m).step_by(MC) {
        let mc = MC.min(m - i0b);
        if SIMD == 2 && pans.len() <= DIRECT_PANELS {
            // AVX-512 over few panels: the same, with 6 × 32 tiles over panel pairs
            direct_block_512(
                i0b,
                mc,
                m,
                pans.clone(),
                n,
                kc,
                a,
                arows,
                b,
                c,
                ldc,
                &mut tmp,
            );
            continue;
        }
        if SIMD == 1 && pans.len() <= DIRECT_PANELS {
            // AVX2 over few panels: the micro-kernel broadcasts A straight from its rows
            direct_block(
                i0b,
                mc,
                m,
                pans.clone(),
                n,
                kc,
                a,
                arows,
                b,
                c,
                ldc,
                &mut tmp,
            );
            continue;
        }
        // pack the block's rows: strip s, depth p, row r at (s·kc + p)·MR + r
        for (s, strip) in apack[..mc.div_ceil(MR) * MR * kc]
            .chunks_exact_mut(MR * kc)
            .enumerate()
        {
            for r in 0..MR {
                let i = (i0b + s * MR + r).min(m - 1);
                let row = &a[arows.at(i)..arows.at(i) + kc];
                for (p, &v) in row.iter().enumerate() {
                    strip[p * MR + r] = v;
                }
            }
        }
        for pj0 in pans.clone().step_by(step) {
            let pair = SIMD == 2 && pj0 + 1 < pans.end && (pj0 + 2) * NR <= n;
            let mut done = false; // the previous strip did this one too (a 12 × 32 tile)
            for i0 in (i0b..i0b + mc).step_by(MR) {
                if std::mem::take(&mut done) {
                    continue;
                }
                let mr = MR.min(m - i0);
                if pair && i0 + 2 * MR <= i0b + mc {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as for the 6 × 32 tile below, over two whole strips.
                    unsafe {
                        let a0 = apack[(i0 - i0b) / MR * MR * kc..].as_ptr();
                        let p0 = b.data[pj0 * b.panel_stride..].as_ptr();
                        let p1 = b.data[(pj0 + 1) * b.panel_stride..].as_ptr();
                        micro_avx512::<2>(
                            kc,
                            [a0, a0.add(MR * kc)],
                            p0,
                            p1,
                            c[i0 * ldc + pj0 * NR..].as_mut_ptr(),
                            ldc,
                        );
                    }
                    done = true;
                    continue;
                }
                let ap = &apack[(i0 - i0b) / MR * MR * kc..][..MR * kc];
                if pair && mr == MR {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: SIMD == 2 only on the AVX-512F path; both panels hold kc·NR
                    // values (asserted in `kernel`), the strip MR·kc, and the 6 × 32 tile lies
                    // inside C.
                    unsafe {
                        let p0 = b.data[pj0 * b.panel_stride..].as_ptr();
                        let p1 = b.data[(pj0 + 1) * b.panel_stride..].as_ptr();
                        micro_avx512::<1>(
                            kc,
                            [ap.as_ptr()],
                            p0,
                            p1,
                            c[i0 * ldc + pj0 * NR..].as_mut_ptr(),
                            ldc,
                        );
                    }
                    continue;
                }
                for pj in pj0..(pj0 + step).min(pans.end) {
                    let j0 = pj * NR;
                    let nr = NR.min(n - j0);
                    let panel = &b.data[pj * b.panel_stride..pj * b.panel_stride + kc * NR];
                    let cblk = &mut c[i0 * ldc + j0..];
                    let full = mr == MR && nr == NR;
                    if SIMD > 0 {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: SIMD > 0 only on the AVX2+FMA paths; the strip holds MR·kc
                        // values and the panel kc·NR (asserted in `kernel`); C's tile is
                        // written directly only when it is whole (rows × NR inside C).
                        unsafe {
                            if full {
                                micro_avx2(kc, ap.as_ptr(), panel.as_ptr(), cblk.as_mut_ptr(), ldc);
                            } else {
                                tmp = [[0f32; NR]; MR];
                                micro_avx2(
                                    kc,
                                    ap.as_ptr(),
                                    panel.as_ptr(),
                                    tmp.as_mut_ptr().cast(),
                                    NR,
                                );
                            }
                        }
                    } else {
                        tmp = [[0f32; NR]; MR];
                        micro_generic(kc, ap, panel, &mut tmp);
                    }
                    if !(SIMD > 0 && full) {
                        add_tile(cblk, ldc, &tmp, mr, nr);
                    }
                }
            }
        }
    }
}

/// One `mc`-row block of [`kernel_blocks`] on the AVX2 path, A read in place: for each panel,
/// each strip of [`MR`] rows takes [`micro_avx2_rows`] on the rows' own addresses (a ragged last
/// strip repeats its last row and keeps only its real rows, through `tmp`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn direct_block(
    i0b: usize,
    mc: usize,
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    arows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    tmp: &mut [[f32; NR]; MR],
) {
    for pj in pans {
        let j0 = pj * NR;
        let nr = NR.min(n - j0);
        let panel = &b.data[pj * b.panel_stride..pj * b.panel_stride + kc * NR];
        for i0 in (i0b..i0b + mc).step_by(MR) {
            let mr = MR.min(m - i0);
            let mut rows = [std::ptr::null::<f32>(); MR];
            for (r, p) in rows.iter_mut().enumerate() {
                // in bounds: `kernel` asserted every row's kc values lie inside `a`
                *p = a[arows.at((i0 + r).min(m - 1))..].as_ptr();
            }
            let cblk = &mut c[i0 * ldc + j0..];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only reached on the AVX2 + FMA path (SIMD == 1); each row pointer has kc
            // values after it and the panel kc·NR (asserted in `kernel`); C's tile is written
            // directly only when it is whole (MR rows × NR inside C), else through `tmp`.
            unsafe {
                if mr == MR && nr == NR {
                    micro_avx2_rows::<1>(kc, rows, panel.as_ptr(), cblk.as_mut_ptr(), ldc);
                    continue;
                }
                *tmp = [[0f32; NR]; MR];
                micro_avx2_rows::<1>(kc, rows, panel.as_ptr(), tmp.as_mut_ptr().cast(), NR);
            }
            add_tile(cblk, ldc, tmp, mr, nr);
        }
    }
}

/// [`direct_block`] on the AVX-512 path: panel pairs take [`micro_avx512_rows`]'s 6 × 32 tile on
/// A's rows in place (a ragged last strip through a 6 × 32 scratch tile), a lone or ragged last
/// panel the AVX2 [`direct_block`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn direct_block_512(
    i0b: usize,
    mc: usize,
    m: usize,
    pans: std::ops::Range<usize>,
    n: usize,
    kc: usize,
    a: &[f32],
    arows: ARows<'_>,
    b: Packed<'_>,
    c: &mut [f32],
    ldc: usize,
    tmp: &mut [[f32; NR]; MR],
) {
    let mut pj = pans.start;
    while pj < pans.end {
        if !(pj + 1 < pans.end && (pj + 2) * NR <= n) {
            direct_block(i0b, mc, m, pj..pj + 1, n, kc, a, arows, b, c, ldc, tmp);
            pj += 1;
            continue;
        }
        let p0 = b.data[pj * b.panel_stride..].as_ptr();
        let p1 = b.data[(pj + 1) * b.panel_stride..].as_ptr();
        for i0 in (i0b..i0b + mc).step_by(MR) {
            let mr = MR.min(m - i0);
            let mut rows = [std::ptr::null::<f32>(); MR];
            for (r, p) in rows.iter_mut().enumerate() {
                // in bounds: `kernel` asserted every row's kc values lie inside `a`
                *p = a[arows.at((i0 + r).min(m - 1))..].as_ptr();
            }
            let j0 = pj * NR;
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only reached on the AVX-512F path (SIMD == 2); each row pointer has kc
            // values after it and both panels kc·NR (asserted in `kernel`); the pair lies inside
            // C's width (checked above), and a ragged strip goes through `t2`.
            unsafe {
                if mr == MR {
                    micro_avx512_rows(kc, rows, p0, p1, c[i0 * ldc + j0..].as_mut_ptr(), ldc);
                    continue;
                }
                let mut t2 = [[0f32; 2 * NR]; MR];
                micro_avx512_rows(kc, rows, p0, p1, t2.as_mut_ptr().cast(), 2 * NR);
                for (r, t) in t2.iter().enumerate().take(mr) {
                    let row = &mut c[(i0 + r) * ldc + j0..][..2 * NR];
                    for (x, &v) in row.iter_mut().zip(t) {
                        *x += v;
                    }
                }
            }
        }
        pj += 2;
    }
}

/// `C[r][j] += tmp[r][j]` for the `mr × nr` corner of a ragged tile computed into `tmp`.
#[inline(always)]
fn add_tile(cblk: &mut [f32], ldc: usize, tmp: &[[f32; NR]; MR], mr: usize, nr: usize) {
    for (r, t) in tmp.iter().enumerate().take(mr) {
        for (x, &v) in cblk[r * ldc..r * ldc + nr].iter_mut().zip(&t[..nr]) {
            *x += v;
        }
    }
}

/// `acc[r][j] += Σ_p ap[p·MR + r]·panel[p·NR + j]` (portable; `ap` a packed A strip).
#[inline(always)]
fn micro_generic(kc: usize, ap: &[f32], panel: &[f32], acc: &mut [[f32; NR]; MR]) {
    for p in 0..kc {
        let bp: &[f32; NR] = panel[p * NR..(p + 1) * NR].try_into().unwrap();
        let av: &[f32; MR] = ap[p * MR..(p + 1) * MR].try_into().unwrap();
        for r in 0..MR {
            for j in 0..NR {
                acc[r][j] += av[r] * bp[j];
            }
        }
    }
}

/// `C[r][j] += Σ_p ap[p·MR + r]·panel[p·NR + j]` (`ap` a packed A strip) for a 6 × 16 tile of C
/// at `c` (row stride `ldc`), twelve accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn micro_avx2(kc: usize, ap: *const f32, panel: *const f32, c: *mut f32, ldc: usize) {
    let rows = [ap, ap.add(1), ap.add(2), ap.add(3), ap.add(4), ap.add(5)];
    micro_avx2_rows::<MR>(kc, rows, panel, c, ldc);
}

/// The 6 × 16 tile over any layout of A: row `r`'s depth `p` at `rows[r] + p·STEP` (`STEP` =
/// [`MR`] for a packed strip, whose rows interleave, or 1 for A's rows read in place).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn micro_avx2_rows<const STEP: usize>(
    kc: usize,
    rows: [*const f32; MR],
    panel: *const f32,
    c: *mut f32,
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_ps(); 12];
    let mut bp = panel;
    for p in 0..kc {
        let b0 = _mm256_loadu_ps(bp);
        let b1 = _mm256_loadu_ps(bp.add(8));
        bp = bp.add(NR);
        for r in 0..MR {
            let a = _mm256_broadcast_ss(&*rows[r].add(p * STEP));
            acc[2 * r] = _mm256_fmadd_ps(a, b0, acc[2 * r]);
            acc[2 * r + 1] = _mm256_fmadd_ps(a, b1, acc[2 * r + 1]);
        }
    }
    for r in 0..MR {
        let cr = c.add(r * ldc);
        _mm256_storeu_ps(cr, _mm256_add_ps(_mm256_loadu_ps(cr), acc[2 * r]));
        _mm256_storeu_ps(
            cr.add(8),
            _mm256_add_ps(_mm256_loadu_ps(cr.add(8)), acc[2 * r + 1]),
        );
    }
}

/// `C[r][j] += Σ_p rows[r][p]·B[p][j]` for a 6 × 32 tile of C at `c` (row stride `ldc`), A's
/// six rows read in place, B's columns 0..16 in panel `p0` and 16..32 in `p1`: twelve 16-lane
/// accumulators, two B loads and six broadcasts per 12 FMAs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn micro_avx512_rows(
    kc: usize,
    rows: [*const f32; MR],
    p0: *const f32,
    p1: *const f32,
    c: *mut f32,
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    for p in 0..kc {
        let b0 = _mm512_loadu_ps(p0.add(p * NR));
        let b1 = _mm512_loadu_ps(p1.add(p * NR));
        for (r, acc) in acc.iter_mut().enumerate() {
            let a = _mm512_set1_ps(*rows[r].add(p));
            acc[0] = _mm512_fmadd_ps(a, b0, acc[0]);
            acc[1] = _mm512_fmadd_ps(a, b1, acc[1]);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let cr = c.add(r * ldc);
        _mm512_storeu_ps(cr, _mm512_add_ps(_mm512_loadu_ps(cr), a[0]));
        _mm512_storeu_ps(cr.add(16), _mm512_add_ps(_mm512_loadu_ps(cr.add(16)), a[1]));
    }
}

/// `C[s·MR + r][j] += Σ_p strips[s][p·MR + r]·B[p][j]` for an `S·MR` × 32 tile of C at `c` (row
/// stride `ldc`): `S` packed A strips (1: a 6 × 32 tile, 2: 12 × 32), B's columns 0..16 in panel
/// `p0` and 16..32 in panel `p1`; `2·MR·S` 16-lane accumulators (24 of the 32 registers at S = 2:
/// two B loads and twelve broadcasts per 24 FMAs).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn micro_avx512<const S: usize>(
    kc: usize,
    strips: [*const f32; S],
    p0: *const f32,
    p1: *const f32,
    c: *mut f32,
    ldc: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[[_mm512_setzero_ps(); 2]; MR]; S];
    for p in 0..kc {
        let b0 = _mm512_loadu_ps(p0.add(p * NR));
        let b1 = _mm512_loadu_ps(p1.add(p * NR));
        for (st, acc) in strips.iter().zip(acc.iter_mut()) {
            let x = st.add(p * MR);
            for (r, acc) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_ps(*x.add(r));
                acc[0] = _mm512_fmadd_ps(a, b0, acc[0]);
                acc[1] = _mm512_fmadd_ps(a, b1, acc[1]);
            }
        }
    }
    for (si, acc) in acc.iter().enumerate() {
        for (r, a) in acc.iter().enumerate() {
            let cr = c.add((si * MR + r) * ldc);
            _mm512_storeu_ps(cr, _mm512_add_ps(_mm512_loadu_ps(cr), a[0]));
            _mm512_storeu_ps(cr.add(16), _mm512_add_ps(_mm512_loadu_ps(cr.add(16)), a[1]));
        }
    }
}
