//! Vectorisable f32 math for the CPU backend's hot loops: `exp`, `tanh`, `erf` and the
//! activations built on them, written with arithmetic, selects and bit casts only so that LLVM
//! turns a loop over a slice into SIMD code, plus the runtime AVX2+FMA dispatch of those loops.
//!
//! Accuracy (checked against f64 in `tests/ops_cpu_vmath.rs`):
//! - [`exp`]: ≤ 2 ulp on [−87.3, 88.7]; 0 below (−∞ included), +∞ above.
//! - [`tanh`]: ≤ 3e-7 absolute.
//! - [`erf`]: ≤ 3e-7 absolute.
//!
//! `exp` is the classic Cody–Waite reduction `x = n·ln 2 + r` (ln 2 split in two constants) with
//! a degree-6 polynomial of `e^r` on |r| ≤ ln2/2 (Cephes' `expf` coefficients) and `2^n` from the
//! exponent bits. `erf` uses two polynomials fitted for this module (least squares on Chebyshev
//! nodes in f64): `x·P(x²)` for |x| < 1 and `1 − exp(−x²)·Q(|x|)`-style `1 − exp(R(|x|))` for
//! 1 ≤ |x| < 4; erf is ±1 in f32 beyond.
//!
//! Where LLVM leaves a loop scalar anyway (the softmax's fused exp and sum, [`exp_sub_sum`]), the
//! AVX2 path spells it in intrinsics (module `avx2`), the same operations per lane as the scalar
//! form, so that the results agree bit for bit.

/// ln 2 split so that `n·LN2_HI` is exact for |n| < 2^9.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// 1.5·2^23: adding and subtracting it rounds an f32 of magnitude < 2^22 to the nearest integer.
const ROUND: f32 = 12_582_912.0;
/// Below this `e^x` is under f32's smallest normal: the result is 0.
const EXP_LO: f32 = -87.336_54;
/// Above this `e^x` overflows.
const EXP_HI: f32 = 88.722_83;

/// `e^x` (see the module doc for the accuracy).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    exp_impl::<false>(x)
}

/// [`exp`], with fused multiply-adds when `FMA` (see [`fma`]).
#[inline(always)]
fn exp_impl<const FMA: bool>(x: f32) -> f32 {
    // selects rather than clamp / saturating casts, so that loops over it vectorise
    let lo = if x < EXP_LO { EXP_LO } else { x };
    let xc = if lo > EXP_HI { EXP_HI } else { lo };
    let (y, ni) = exp_reduced::<FMA>(xc);
    // 2^n for n in [−126, 128] as 2^h·2^(n−h), h = ⌊n/2⌋: both factors are normal f32
    let h = ni >> 1;
    let s1 = f32::from_bits(((h + 127) as u32) << 23);
    let s2 = f32::from_bits(((ni - h + 127) as u32) << 23);
    let v = y * s1 * s2;
    if x < EXP_LO {
        0.0
    } else if x > EXP_HI {
        f32::INFINITY
    } else {
        v
    }
}

/// The polynomial of [`exp_reduced`], highest degree first: `e^r ≈ 1 + r + r²·P(r)`.
const EXP_POLY: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    1.666_666_5e-1,
    0.5,
];

/// The core of [`exp`] for `xc` in [EXP_LO, EXP_HI]: `(e^r, n)` with `xc = n·ln 2 + r`,
/// |r| ≤ ln2/2 (Cody–Waite, ln 2 in two parts) and `e^r` from the degree-6 polynomial, so that
/// `e^xc = e^r·2^n`.
#[inline(always)]
fn exp_reduced<const FMA: bool>(xc: f32) -> (f32, i32) {
    // t's low mantissa bits hold n = round(xc·log2 e) as an integer offset from ROUND's bits
    let t = fma::<FMA>(xc, LOG2E, ROUND);
    let n = t - ROUND;
    let ni = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = fma::<FMA>(-n, LN2_LO, fma::<FMA>(-n, LN2_HI, xc));
    let r2 = r * r;
    let mut p = EXP_POLY[0];
    for &c in &EXP_POLY[1..] {
        p = fma::<FMA>(p, r, c);
    }
    (fma::<FMA>(p, r2, r) + 1.0, ni)
}

/// `a·b + c`: fused (`mul_add`) when `FMA` — only in code compiled for FMA (the AVX2+FMA loops
/// of this module), where it is one instruction — else a multiply and an add.
#[inline(always)]
fn fma<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `tanh(x)` as `1 − 2/(e^(2x) + 1)` (exact sign and ±1 limits), with `x − x³/3` near 0 where the
/// subtraction would lose digits.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    tanh_impl::<false>(x)
}

/// [`tanh`], with fused multiply-adds when `FMA` (see [`fma`]).
#[inline(always)]
fn tanh_impl<const FMA: bool>(x: f32) -> f32 {
    let a = x.abs();
    let e = exp_impl::<FMA>(2.0 * a);
    let big = 1.0 - 2.0 / (e + 1.0);
    let x2 = a * a;
    // Taylor to x^7 for |x| < 0.0625 (error < 1e-11)
    let p = fma::<FMA>(x2, -17.0 / 315.0, 2.0 / 15.0);
    let p = fma::<FMA>(x2, p, -1.0 / 3.0);
    let small = a * fma::<FMA>(x2, p, 1.0);
    let t = if a < 0.0625 { small } else { big };
    if x < 0.0 {
        -t
    } else {
        t
    }
}

/// `erf(x)/x` on |x| < 1 (`x·P(x²)` form).
#[inline(always)]
fn erf_small<const FMA: bool>(a: f32) -> f32 {
    let z = a * a;
    let mut p = ERF_SMALL[ERF_SMALL.len() - 1];
    for &c in ERF_SMALL.iter().rev().skip(1) {
        p = fma::<FMA>(p, z, c);
    }
    a * p
}

/// `erfc(a) = e^(R(a))` for 1 ≤ a < 4 (relative error ~1e-6).
#[inline(always)]
fn erfc_mid<const FMA: bool>(a: f32) -> f32 {
    let t = a - 2.5;
    let mut r = ERF_LARGE[ERF_LARGE.len() - 1];
    for &c in ERF_LARGE.iter().rev().skip(1) {
        r = fma::<FMA>(r, t, c);
    }
    exp_impl::<FMA>(r)
}

/// `erf(x)` (see the module doc).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let v = if a < 1.0 {
        erf_small::<false>(a)
    } else if a < 4.0 {
        1.0 - erfc_mid::<false>(a)
    } else {
        1.0
    };
    if x < 0.0 {
        -v
    } else {
        v
    }
}

/// Below this, [`gelu_erf`] returns NaN as a marker: `Φ(x) < 2e-8` needs more range than its
/// polynomials have (callers finish those elements with an exact f64 `erfc`).
pub const GELU_ERF_TAIL: f32 = -5.656_854; // −4·√2

/// `0.5·x·(1 + erf(x/√2)) = x·Φ(x)`, with `Φ` from `erfc` on the negative side so that the result
/// keeps its relative accuracy as Φ(x) → 0; NaN (a marker, see [`GELU_ERF_TAIL`]) below the tail.
#[inline(always)]
pub fn gelu_erf(x: f32) -> f32 {
    gelu_erf_impl::<false>(x)
}

/// [`gelu_erf`], with fused multiply-adds when `FMA` (see [`fma`]).
#[inline(always)]
fn gelu_erf_impl<const FMA: bool>(x: f32) -> f32 {
    let z = x * std::f32::consts::FRAC_1_SQRT_2;
    let a = z.abs();
    // 1 + erf(z)
    let one_plus = if a < 1.0 {
        let e = erf_small::<FMA>(a);
        1.0 + if z < 0.0 { -e } else { e }
    } else if a < 4.0 {
        let ec = erfc_mid::<FMA>(a);
        if z < 0.0 {
            ec
        } else {
            2.0 - ec
        }
    } else if z > 0.0 {
        2.0
    } else {
        f32::NAN
    };
    0.5 * x * one_plus
}

/// `erf(x)/x` on |x| < 1 as a polynomial in x² (ascending powers).
const ERF_SMALL: [f32; 7] = [
    std::f32::consts::FRAC_2_SQRT_PI,
    -0.376_126_3,
    0.112_836_26,
    -0.026_855_4,
    0.005_191_218_6,
    -8.034_846_4e-4,
    7.933_494e-5,
];

/// `ln(1 − erf(x))` on 1 ≤ x < 4 as a polynomial in `x − 2.5` (ascending powers).
const ERF_LARGE: [f32; 10] = [
    -7.806_815,
    -5.352_680_7,
    -0.943_893_6,
    -0.010_858_165,
    0.002_165_160_4,
    -4.207_069_3e-4,
    7.739_443e-5,
    -1.297_613_3e-5,
    1.614_061_6e-6,
    -6.582_859e-8,
];

/// `σ(x) = 1/(1 + e^(−x))`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// The activations of [`map_act_inplace`], each in its [`fma`] form on the AVX2+FMA path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VAct {
    /// `x·σ(x)`
    Silu,
    /// `σ(x)`
    Sigmoid,
    /// `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`
    GeluTanh,
    /// [`gelu_erf`] (NaN below [`GELU_ERF_TAIL`])
    GeluErf,
}

/// `√(2/π)` of the tanh-form GELU.
pub const SQRT_2_OVER_PI: f32 = 0.797_884_6;
/// The cubic coefficient of the tanh-form GELU.
pub const GELU_C: f32 = 0.044715;

#[inline(always)]
fn vact<const FMA: bool>(act: VAct, v: f32) -> f32 {
    match act {
        VAct::Silu => v / (1.0 + exp_impl::<FMA>(-v)),
        VAct::Sigmoid => 1.0 / (1.0 + exp_impl::<FMA>(-v)),
        VAct::GeluTanh => {
            let u = SQRT_2_OVER_PI * fma::<FMA>(GELU_C * v, v * v, v);
            0.5 * v * (1.0 + tanh_impl::<FMA>(u))
        }
        VAct::GeluErf => gelu_erf_impl::<FMA>(v),
    }
}

#[inline(always)]
fn map_act_body<const FMA: bool>(act: VAct, x: &mut [f32]) {
    // one loop per activation, so that each vectorises on its own
    match act {
        VAct::Silu => x.iter_mut().for_each(|v| *v = vact::<FMA>(VAct::Silu, *v)),
        VAct::Sigmoid => x
            .iter_mut()
            .for_each(|v| *v = vact::<FMA>(VAct::Sigmoid, *v)),
        VAct::GeluTanh => x
            .iter_mut()
            .for_each(|v| *v = vact::<FMA>(VAct::GeluTanh, *v)),
        VAct::GeluErf => x
            .iter_mut()
            .for_each(|v| *v = vact::<FMA>(VAct::GeluErf, *v)),
    }
}

/// `x ← act(x)` elementwise: on the AVX2+FMA path (where the CPU has it) the polynomials and
/// [`exp`] use fused multiply-adds (about half the instructions of the separate multiply and add
/// LLVM must otherwise keep); elsewhere the plain forms ([`gelu_erf`], [`tanh`], [`sigmoid`]).
pub fn map_act_inplace(act: VAct, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { map_act_avx2(act, x) };
            return;
        }
    }
    map_act_body::<false>(act, x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn map_act_avx2(act: VAct, x: &mut [f32]) {
    map_act_body::<true>(act, x)
}

/// Apply `f` to every element of `x` in place, on the AVX2+FMA code path where the CPU has it.
#[inline(always)]
pub fn map_inplace(x: &mut [f32], f: impl Fn(f32) -> f32 + Copy) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU supports the features the function is compiled for.
            unsafe { map_avx2(x, f) };
            return;
        }
    }
    for v in x.iter_mut() {
        *v = f(*v);
    }
}

/// `out[i] = f(a[i], b[i])`, vectorised like [`map_inplace`].
#[inline(always)]
pub fn zip_into(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Copy) {
    assert!(out.len() == a.len() && a.len() == b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as in map_inplace; the lengths are checked above.
            unsafe { zip_avx2(out, a, b, f) };
            return;
        }
    }
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = f(x, y);
    }
}

/// `x[i] = e^(x[i] − m)` for every element, returning their sum (a softmax row; `m` must be at
/// least every `x[i]`, e.g. the row's maximum: see [`exp_nonpos`]).
#[inline]
pub fn exp_sub_sum(x: &mut [f32], m: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as in map_inplace.
            return unsafe { exp_sub_sum_avx2(x, m) };
        }
    }
    exp_sub_sum_body::<false>(x, m)
}

#[inline(always)]
fn exp_sub_sum_body<const FMA: bool>(x: &mut [f32], m: f32) -> f32 {
    // the sum in eight lanes of the same pass (the values are still in registers)
    let mut acc = [0f32; 8];
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        for l in 0..8 {
            let e = exp_nonpos::<FMA>(c[l] - m);
            c[l] = e;
            acc[l] += e;
        }
    }
    let mut rest = 0f32;
    for v in chunks.into_remainder() {
        *v = exp_nonpos::<FMA>(*v - m);
        rest += *v;
    }
    rest + acc.iter().sum::<f32>()
}

/// [`exp`] for `x ≤ 0` (a softmax row less its maximum), the same reduction and polynomial
/// (so the same ≤ 2 ulp) without the overflow side: `2^n` for n in [−126, 0] is one normal f32,
/// so one scale factor instead of two. Positive `x` is outside its contract (it is not clamped).
#[inline(always)]
fn exp_nonpos<const FMA: bool>(x: f32) -> f32 {
    let xc = if x < EXP_LO { EXP_LO } else { x };
    let (y, ni) = exp_reduced::<FMA>(xc);
    let v = y * f32::from_bits(((ni + 127) as u32) << 23);
    if x < EXP_LO {
        0.0
    } else {
        v
    }
}

/// `x[j] = e^(x[j]·scale + bias[j] − sub)` (no bias: 0), vectorised like [`exp_sub_sum`]: the
/// probabilities of a softmax row from its log-sum-exp.
#[inline]
pub fn exp_affine(x: &mut [f32], scale: f32, bias: Option<&[f32]>, sub: f32) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: as in map_inplace.
            unsafe { exp_affine_avx2(x, scale, bias, sub) };
            return;
        }
    }
    exp_affine_body::<false>(x, scale, bias, sub)
}

#[inline(always)]
fn exp_affine_body<const FMA: bool>(x: &mut [f32], scale: f32, bias: Option<&[f32]>, sub: f32) {
    match bias {
        Some(b) => {
            for (v, &bj) in x.iter_mut().zip(b) {
                *v = exp_impl::<FMA>(fma::<FMA>(*v, scale, bj - sub));
            }
        }
        None => {
            for v in x.iter_mut() {
                *v = exp_impl::<FMA>(fma::<FMA>(*v, scale, -sub));
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_affine_avx2(x: &mut [f32], scale: f32, bias: Option<&[f32]>, sub: f32) {
    // LLVM vectorises this one as it is (its range checks stay selects)
    exp_affine_body::<true>(x, scale, bias, sub)
}

/// `Σ x` with 8 partial sums (vectorises).
#[inline(always)]
pub fn sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] += c[l];
        }
    }
    rest.iter().sum::<f32>() + acc.iter().sum::<f32>()
}

/// The smallest element (+∞ for an empty slice; NaNs are skipped).
#[inline]
pub fn min(x: &[f32]) -> f32 {
    let mut acc = [f32::INFINITY; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] = if c[l] < acc[l] { c[l] } else { acc[l] };
        }
    }
    let mut m = f32::INFINITY;
    for &v in rest.iter().chain(acc.iter()) {
        m = if v < m { v } else { m };
    }
    m
}

/// The largest element (−∞ for an empty slice; NaN-free input assumed).
#[inline]
pub fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    let mut m = f32::NEG_INFINITY;
    for &v in rest.iter().chain(acc.iter()) {
        m = if v > m { v } else { m };
    }
    m
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn map_avx2(x: &mut [f32], f: impl Fn(f32) -> f32 + Copy) {
    for v in x.iter_mut() {
        *v = f(*v);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn zip_avx2(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Copy) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = f(x, y);
    }
}

/// [`exp_sub_sum_body`]`::<true>` with explicit 8-lane intrinsics, bit for bit (the same
/// operations per lane, the same order of the final sum; tested in this module). LLVM kept the
/// generic body scalar (its selects became branches). It is the softmax of every attention
/// forward tile: DINOv2's attention went from 2.56 to 1.67 s per forward with it (`contactgen
/// profile bench model --backend cpu --skip flow,decoder`, 2-core AMD EPYC host).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_sub_sum_avx2(x: &mut [f32], m: f32) -> f32 {
    use std::arch::x86_64::*;
    let mv = _mm256_set1_ps(m);
    let mut acc = _mm256_setzero_ps();
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        let p = c.as_mut_ptr();
        let e = avx2::exp_nonpos(_mm256_sub_ps(_mm256_loadu_ps(p), mv));
        _mm256_storeu_ps(p, e);
        acc = _mm256_add_ps(acc, e);
    }
    let mut rest = 0f32;
    for v in chunks.into_remainder() {
        *v = exp_nonpos::<true>(*v - m);
        rest += *v;
    }
    let mut lanes = [0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), acc);
    rest + lanes.iter().sum::<f32>()
}

/// Eight-lane forms of this module's `exp` pieces (AVX2 + FMA), each the same operations per
/// lane as its scalar twin with `FMA = true`, so that the two agree bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{EXP_LO, EXP_POLY, LN2_HI, LN2_LO, LOG2E, ROUND};
    use std::arch::x86_64::*;

    /// [`super::exp_reduced`]: `(e^r, n)` with `xc = n·ln 2 + r`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub unsafe fn exp_reduced(xc: __m256) -> (__m256, __m256i) {
        let round = _mm256_set1_ps(ROUND);
        let t = _mm256_fmadd_ps(xc, _mm256_set1_ps(LOG2E), round);
        let n = _mm256_sub_ps(t, round);
        let ni = _mm256_sub_epi32(
            _mm256_castps_si256(t),
            _mm256_set1_epi32(ROUND.to_bits() as i32),
        );
        // fma(−n, c, x) = x − n·c exactly: fnmadd
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), xc);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let r2 = _mm256_mul_ps(r, r);
        let mut p = _mm256_set1_ps(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, r2, r), _mm256_set1_ps(1.0));
        (y, ni)
    }

    /// `2^e` for integer lanes `e` in [−126, 127]: the exponent bits.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn pow2(e: __m256i) -> __m256 {
        _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
            e,
            _mm256_set1_epi32(127),
        )))
    }

    /// [`super::exp_nonpos`] (`x ≤ 0`; 0 below `EXP_LO`).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub unsafe fn exp_nonpos(x: __m256) -> __m256 {
        let lo = _mm256_set1_ps(EXP_LO);
        let under = _mm256_cmp_ps::<_CMP_LT_OQ>(x, lo);
        let (y, ni) = exp_reduced(_mm256_blendv_ps(x, lo, under));
        let v = _mm256_mul_ps(y, pow2(ni));
        _mm256_blendv_ps(v, _mm256_setzero_ps(), under)
    }
}

/// Whether the CPU has AVX-512F (cached by std's feature detection; `CONTACTGEN_NO_AVX512=1`
/// turns the AVX-512 paths off, to compare with the AVX2 ones on one machine).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub fn has_avx512f() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    !*OFF.get_or_init(|| std::env::var_os("CONTACTGEN_NO_AVX512").is_some_and(|v| v == "1"))
        && std::arch::is_x86_feature_detected!("avx512f")
}

/// Whether the CPU has AVX2 and FMA (cached by std's feature detection).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(test)]
mod tests {
    /// The AVX2 intrinsics form of the softmax's exp and sum is its scalar FMA form bit for bit
    /// (written values and returned sum): ragged lengths for the 8-lane body and the scalar
    /// tail, arguments across the whole non-positive range, below `EXP_LO` and −∞.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn exp_sub_sum_avx2_is_the_scalar_fma_form_bit_for_bit() {
        if !super::has_avx2_fma() {
            eprintln!("no AVX2+FMA on this CPU: nothing to compare");
            return;
        }
        for len in [1usize, 7, 8, 13, 64, 1001] {
            let mut row: Vec<f32> = (0..len)
                .map(|i| -110.0 * ((i * 7919) % len) as f32 / len as f32 + 3.0)
                .collect();
            row[0] = f32::NEG_INFINITY;
            let m = 3.0;
            let (mut a, mut b) = (row.clone(), row.clone());
            // SAFETY: AVX2 and FMA were detected above.
            let sa = unsafe { super::exp_sub_sum_avx2(&mut a, m) };
            let sb = super::exp_sub_sum_body::<true>(&mut b, m);
            assert_eq!(sa.to_bits(), sb.to_bits(), "len {len}: sum {sa} vs {sb}");
            for (j, (x, y)) in a.iter().zip(&b).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "len {len} at {j}: {x} vs {y}");
            }
        }
    }
}
