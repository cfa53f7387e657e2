//! CPU reference and backward of the `matmul` family (see gpu.rs for the WGSL dispatch).
//!
//! All functions take row-major slices with the shapes passed explicitly and accumulate in f32.
//! The core is [`gemm::gemm`], a packed, cache-blocked, register-tiled `C = A·B` on the CPU
//! backend's thread pool (AVX2/FMA micro-kernel when the CPU has them).

pub mod gemm;
pub mod gpu;

use gemm::BSource;

/// `y = x·Wᵀ + b`: `x [rows, inp]`, `w [out, inp]` (PyTorch Linear layout), `b [out]` →
/// `y [rows, out]`, `y[r,o] = Σ_i x[r,i]·w[o,i] + b[o]`.
pub fn linear(
    x: &[f32],
    rows: usize,
    inp: usize,
    w: &[f32],
    out: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    linear_then(x, rows, inp, w, out, b, None)
}

/// [`linear`] with an elementwise map fused into the GEMM ([`gemm::Epilogue`]: `epi(r, o0,
/// seg)` gets row `r`'s finished outputs `o0..o0 + seg.len()` once, while they are in cache).
pub fn linear_then(
    x: &[f32],
    rows: usize,
    inp: usize,
    w: &[f32],
    out: usize,
    b: Option<&[f32]>,
    epi: Option<gemm::Epilogue<'_>>,
) -> Vec<f32> {
    let mut y = vec![0f32; rows * out];
    // the bias rows are written by the GEMM's jobs, each just before it adds into its band
    let init = match b {
        Some(b) => gemm::Init::Bias(&b[..out]),
        None => gemm::Init::Zero,
    };
    // w [out, inp] is Bᵀ: packed straight from the weight, no transposed copy
    gemm::gemm_init_then(
        rows,
        out,
        inp,
        x,
        inp,
        BSource::Transposed(w, inp),
        &mut y,
        out,
        init,
        epi,
    );
    y
}

/// `dX = dY·W`: `dy [rows, out]`, `w [out, inp]` → `dx [rows, inp]`.
pub fn linear_backward_input(
    dy: &[f32],
    rows: usize,
    out: usize,
    w: &[f32],
    inp: usize,
) -> Vec<f32> {
    let mut dx = vec![0f32; rows * inp];
    gemm(rows, inp, out, dy, out, w, inp, &mut dx, inp, false);
    dx
}

/// `(dW = dYᵀ·X, db = Σ_rows dY)`: `dy [rows, out]`, `x [rows, inp]` → `dw [out, inp]`, `db [out]`.
pub fn linear_backward_weight(
    dy: &[f32],
    x: &[f32],
    rows: usize,
    out: usize,
    inp: usize,
) -> (Vec<f32>, Vec<f32>) {
    let dyt = transpose(dy, rows, out);
    let mut dw = vec![0f32; out * inp];
    gemm(out, inp, rows, &dyt, rows, x, inp, &mut dw, inp, false);
    let mut db = vec![0f32; out];
    for r in dyt.chunks(rows.max(1)).zip(db.iter_mut()) {
        *r.1 = r.0.iter().sum();
    }
    (dw, db)
}

/// `a [r, c]` → `aᵀ [c, r]` (blocked copy), split over the CPU backend's thread pool by blocks
/// of output rows (a's columns).
pub fn transpose(a: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut t = vec![0f32; r * c];
    const BS: usize = 32;
    if r == 0 || c == 0 {
        return t;
    }
    // a job writes BS whole rows of t: a's BS columns j0.., read row by row
    super::par_chunks_mut(&mut t, BS * r, r * c * 2, |jb, tb| {
        let j0 = jb * BS;
        let nj = tb.len() / r;
        for i in 0..r {
            for (j, &v) in a[i * c + j0..i * c + j0 + nj].iter().enumerate() {
                tb[j * r + i] = v;
            }
        }
    });
    t
}

/// `C (+)= A·B` with `A [m, k]` (row stride `lda`), `B [k, n]` (row stride `ldb`),
/// `C [m, n]` (row stride `ldc`); `accumulate = false` overwrites C. Split over the CPU
/// backend's thread pool ([`gemm::gemm`]). Slices must hold `(rows−1)·ld + cols` elements.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    gemm::gemm(m, n, k, a, lda, BSource::Rows(b, ldb), c, ldc, accumulate);
}

/// Single-threaded [`gemm`] (for callers that already split their work over the pool).
#[allow(clippy::too_many_arguments)]
pub fn gemm_serial(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    gemm::gemm_serial_src(m, n, k, a, lda, BSource::Rows(b, ldb), c, ldc, accumulate);
}

/// `C += A·B` on the portable micro-kernel, whatever the CPU (the path CPUs without AVX2/FMA
/// take; for tests).
#[allow(clippy::too_many_arguments)]
pub fn gemm_serial_portable(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
) {
    gemm::gemm_forced(
        gemm::ForcedKernel::Portable,
        m,
        n,
        k,
        a,
        lda,
        b,
        ldb,
        c,
        ldc,
    );
}

/// `C += A·B` on the AVX2 micro-kernel even where the CPU has AVX-512 (for tests comparing the
/// two tiles); `false` (nothing done) on CPUs without AVX2 + FMA.
#[allow(clippy::too_many_arguments)]
pub fn gemm_serial_avx2_only(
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
    gemm::gemm_forced(gemm::ForcedKernel::Avx2, m, n, k, a, lda, b, ldb, c, ldc)
}

/// `C += A·B` on the AVX-512 tiles (single threaded, B packed whole: the direct 6 × 32 tile
/// over at most 16 panels, the packed 12 × 32 one beyond), for tests that must reach them
/// whatever the shape; `false` (nothing done) on CPUs without AVX-512F.
#[allow(clippy::too_many_arguments)]
pub fn gemm_serial_avx512_only(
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
    gemm::gemm_forced(gemm::ForcedKernel::Avx512, m, n, k, a, lda, b, ldb, c, ldc)
}
