//! CPU reference and backward of the `matmul` family (see gpu.rs for the WGSL dispatch).
//!
//! All functions take row-major slices with the shapes passed explicitly and accumulate in f32.
//! The core is [`gemm`], a cache-blocked, register-tiled `C = A·B` that runs its row blocks on
//! scoped threads (and uses AVX2/FMA when the CPU has them).

pub mod gpu;

use super::par_chunks_mut;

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
    let wt = transpose(w, out, inp);
    let mut y = vec![0f32; rows * out];
    if let Some(b) = b {
        for row in y.chunks_mut(out.max(1)) {
            row.copy_from_slice(&b[..out]);
        }
    }
    gemm(rows, out, inp, x, inp, &wt, out, &mut y, out, b.is_some());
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

/// `a [r, c]` → `aᵀ [c, r]` (blocked copy).
pub fn transpose(a: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut t = vec![0f32; r * c];
    const BS: usize = 32;
    for i0 in (0..r).step_by(BS) {
        for j0 in (0..c).step_by(BS) {
            for i in i0..(i0 + BS).min(r) {
                for j in j0..(j0 + BS).min(c) {
                    t[j * r + i] = a[i * c + j];
                }
            }
        }
    }
    t
}

const MR: usize = 4;
const NR: usize = 16;
const KC: usize = 256;
const MC: usize = 64;

/// `C (+)= A·B` with `A [m, k]` (row stride `lda`), `B [k, n]` (row stride `ldb`),
/// `C [m, n]` (row stride `ldc`); `accumulate = false` overwrites C. Row blocks of C run on
/// scoped threads. Slices must hold `(rows−1)·ld + cols` elements.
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
    if m == 0 || n == 0 {
        return;
    }
    let work = m * n * k.max(1);
    let threads = super::num_threads();
    // Rows per block: enough blocks to balance, a multiple of MR.
    let per = m.div_ceil(threads * 4).max(MR).div_ceil(MR) * MR;
    let c = &mut c[..(m - 1) * ldc + n];
    par_chunks_mut(c, per * ldc, work, |bi, cblk| {
        let r0 = bi * per;
        let rows = per.min(m - r0);
        gemm_serial(
            rows,
            n,
            k,
            &a[r0 * lda..],
            lda,
            b,
            ldb,
            cblk,
            ldc,
            accumulate,
        );
    });
}

/// Single-threaded [`gemm`].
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
    if m == 0 || n == 0 {
        return;
    }
    if !accumulate {
        for i in 0..m {
            c[i * ldc..i * ldc + n].fill(0.0);
        }
    }
    if k == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { gemm_avx2(m, n, k, a, lda, b, ldb, c, ldc) };
            return;
        }
    }
    gemm_body::<false>(m, n, k, a, lda, b, ldb, c, ldc);
}

/// [`gemm_serial`] without the SIMD kernel (the path CPUs without AVX2/FMA take; for tests).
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
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    gemm_body::<false>(m, n, k, a, lda, b, ldb, c, ldc);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2(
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
    gemm_body::<true>(m, n, k, a, lda, b, ldb, c, ldc);
}

/// Blocked `C += A·B`: B is packed per K-block into NR-wide panels, A read in MR-row strips.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gemm_body<const FMA: bool>(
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
    let panels = n.div_ceil(NR);
    let mut packed = vec![0f32; KC.min(k) * panels * NR];
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        // pack B[k0..k0+kc, :] as panels [panel][p][NR], zero padded
        for pj in 0..panels {
            let j0 = pj * NR;
            let nr = NR.min(n - j0);
            let dst = &mut packed[pj * kc * NR..(pj + 1) * kc * NR];
            for p in 0..kc {
                let src = &b[(k0 + p) * ldb + j0..(k0 + p) * ldb + j0 + nr];
                dst[p * NR..p * NR + nr].copy_from_slice(src);
                dst[p * NR + nr..(p + 1) * NR].fill(0.0);
            }
        }
        for i0b in (0..m).step_by(MC) {
            let mc = MC.min(m - i0b);
            for pj in 0..panels {
                let j0 = pj * NR;
                let nr = NR.min(n - j0);
                let panel = &packed[pj * kc * NR..(pj + 1) * kc * NR];
                for i0 in (i0b..i0b + mc).step_by(MR) {
                    let mr = MR.min(m - i0);
                    let rows: [&[f32]; MR] = std::array::from_fn(|r| {
                        let i = i0 + r.min(mr - 1);
                        &a[i * lda + k0..i * lda + k0 + kc]
                    });
                    let mut acc = [[0f32; NR]; MR];
                    if FMA {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: FMA = true only on the AVX2+FMA path (checked at run time); the
                        // rows hold kc elements and the panel kc·NR.
                        unsafe {
                            micro_avx2(kc, &rows, panel, &mut acc)
                        };
                    } else {
                        micro_generic(kc, &rows, panel, &mut acc);
                    }
                    for r in 0..mr {
                        let crow = &mut c[(i0 + r) * ldc + j0..(i0 + r) * ldc + j0 + nr];
                        for j in 0..nr {
                            crow[j] += acc[r][j];
                        }
                    }
                }
            }
        }
    }
}

/// `acc[r][j] = Σ_p rows[r][p]·panel[p·NR + j]` (portable).
#[inline(always)]
fn micro_generic(kc: usize, rows: &[&[f32]; MR], panel: &[f32], acc: &mut [[f32; NR]; MR]) {
    for p in 0..kc {
        let bp: &[f32; NR] = panel[p * NR..(p + 1) * NR].try_into().unwrap();
        for r in 0..MR {
            let av = rows[r][p];
            for j in 0..NR {
                acc[r][j] += av * bp[j];
            }
        }
    }
}

/// [`micro_generic`] with AVX2 FMA: 4 rows × 16 columns in eight 8-lane registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn micro_avx2(kc: usize, rows: &[&[f32]; MR], panel: &[f32], acc: &mut [[f32; NR]; MR]) {
    use std::arch::x86_64::*;
    assert!(panel.len() >= kc * NR && rows.iter().all(|r| r.len() >= kc));
    let bp = panel.as_ptr();
    let (r0, r1, r2, r3) = (
        rows[0].as_ptr(),
        rows[1].as_ptr(),
        rows[2].as_ptr(),
        rows[3].as_ptr(),
    );
    let mut c00 = _mm256_setzero_ps();
    let mut c01 = _mm256_setzero_ps();
    let mut c10 = _mm256_setzero_ps();
    let mut c11 = _mm256_setzero_ps();
    let mut c20 = _mm256_setzero_ps();
    let mut c21 = _mm256_setzero_ps();
    let mut c30 = _mm256_setzero_ps();
    let mut c31 = _mm256_setzero_ps();
    for p in 0..kc {
        let b0 = _mm256_loadu_ps(bp.add(p * NR));
        let b1 = _mm256_loadu_ps(bp.add(p * NR + 8));
        let a = _mm256_set1_ps(*r0.add(p));
        c00 = _mm256_fmadd_ps(a, b0, c00);
        c01 = _mm256_fmadd_ps(a, b1, c01);
        let a = _mm256_set1_ps(*r1.add(p));
        c10 = _mm256_fmadd_ps(a, b0, c10);
        c11 = _mm256_fmadd_ps(a, b1, c11);
        let a = _mm256_set1_ps(*r2.add(p));
        c20 = _mm256_fmadd_ps(a, b0, c20);
        c21 = _mm256_fmadd_ps(a, b1, c21);
        let a = _mm256_set1_ps(*r3.add(p));
        c30 = _mm256_fmadd_ps(a, b0, c30);
        c31 = _mm256_fmadd_ps(a, b1, c31);
    }
    let out = [[c00, c01], [c10, c11], [c20, c21], [c30, c31]];
    for r in 0..MR {
        _mm256_storeu_ps(acc[r].as_mut_ptr(), out[r][0]);
        _mm256_storeu_ps(acc[r].as_mut_ptr().add(8), out[r][1]);
    }
}
