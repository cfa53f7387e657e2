//! CPU reference of the matmul family: values against a naive f64 product, backward against
//! finite differences, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::ops::{matmul, CpuBackend};
use contactgen::{Backend, Error, HostData};
use ops_cpu_support::*;

#[test]
fn linear_matches_naive_on_awkward_sizes() {
    // sizes straddling the 4×16 register tile and the 256-deep K block
    for &(rows, inp, out) in &[
        (7, 13, 5),
        (1, 1, 1),
        (33, 300, 17),
        (130, 257, 70),
        (4, 16, 16),
    ] {
        let x = rand_vec(1, rows * inp);
        let w = rand_vec(2, out * inp);
        let b = rand_vec(3, out);
        let y = matmul::linear(&x, rows, inp, &w, out, Some(&b));
        let e = max_rel(&y, &naive_linear(&x, rows, inp, &w, out, Some(&b)));
        assert!(e < 1e-5, "linear {rows}x{inp}x{out}: error {e:e}");
        let y0 = matmul::linear(&x, rows, inp, &w, out, None);
        let e0 = max_rel(&y0, &naive_linear(&x, rows, inp, &w, out, None));
        assert!(e0 < 1e-5, "linear no bias {rows}x{inp}x{out}: error {e0:e}");
    }
}

#[test]
fn linear_large_multithreaded_matches_naive_rows() {
    // big enough to go through the threaded path; check a few rows against f64 dots
    let (rows, inp, out) = (300, 512, 384);
    let x = rand_vec(4, rows * inp);
    let w = rand_vec(5, out * inp);
    let y = matmul::linear(&x, rows, inp, &w, out, None);
    for r in [0, 1, 77, 150, 299] {
        let xr = &x[r * inp..(r + 1) * inp];
        let want = naive_linear(xr, 1, inp, &w, out, None);
        let e = max_rel(&y[r * out..(r + 1) * out], &want);
        assert!(e < 1e-5, "row {r}: error {e:e}");
    }
}

#[test]
fn linear_threaded_ragged_every_row_matches_naive() {
    // the threaded path with ragged row strips and panels: on AVX2 hosts C is done in column
    // chunks of 16 panels whose A rows are read in place (403 columns: 25 panels + 3)
    // (301 × 403): row jobs, 403 columns = 25 panels + 3; (10 × 1003): few rows, many panels,
    // so the jobs split C by column panels, each setting its own bias columns (62 panels + 11)
    for (seed, (rows, inp, out)) in [(6, (301, 300, 403)), (9, (10, 300, 1003))] {
        let x = rand_vec(seed, rows * inp);
        let w = rand_vec(seed + 1, out * inp);
        let b = rand_vec(seed + 2, out);
        let y = matmul::linear(&x, rows, inp, &w, out, Some(&b));
        let e = max_rel(&y, &naive_linear(&x, rows, inp, &w, out, Some(&b)));
        assert!(e < 1e-5, "linear {rows}x{inp}x{out}: error {e:e}");
    }
    // accumulate into a strided C on the threaded path: C keeps what it had
    let (m, k, n, ldc) = (150, 200, 300, 310);
    let a = rand_vec(12, m * k);
    let bm = rand_vec(13, k * n);
    let c0 = rand_vec(14, m * ldc);
    let mut c = c0.clone();
    matmul::gemm(m, n, k, &a, k, &bm, n, &mut c, ldc, true);
    for i in 0..m {
        for j in [0, 17, n - 1] {
            let want: f64 = c0[i * ldc + j] as f64
                + (0..k)
                    .map(|p| a[i * k + p] as f64 * bm[p * n + j] as f64)
                    .sum::<f64>();
            let got = c[i * ldc + j] as f64;
            assert!(
                (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                "C[{i}][{j}] {got} vs {want}"
            );
        }
        // the padding columns between n and ldc are untouched
        assert_eq!(
            c[i * ldc + n..i * ldc + ldc],
            c0[i * ldc + n..i * ldc + ldc]
        );
    }
}

/// The CPU backend's fused `linear_act` and `linear_gated_residual` (the elementwise map in the
/// GEMM's epilogue, piece by piece) give bit for bit what the separate ops give, on the serial
/// path (small), the threaded row-job path with column chunks (301 × 300 × 403) and the
/// column-panel path (10 × 1003), with a batch of two whose gates differ (so a row's batch is
/// read right), and refuse a residual whose shape is not the linear's output.
#[test]
fn fused_linear_epilogues_match_separate_ops_bit_for_bit() {
    use contactgen::backend::Act;
    let be = CpuBackend;
    for (seed, (bsz, l, inp, out)) in [
        (20, (1, 5, 7, 9)),
        (23, (2, 150, 300, 403)),
        (26, (1, 301, 300, 403)),
        (29, (2, 5, 300, 1003)),
    ] {
        let x = rand_t(seed, &[bsz, l, inp]);
        let w = rand_t(seed + 1, &[out, inp]);
        let b = rand_t(seed + 2, &[out]);
        let y = be.linear(&x, &w, Some(&b)).unwrap();
        for act in [Act::GeluErf, Act::GeluTanh, Act::Silu, Act::Sigmoid] {
            // scaled so that GELU's far negative tail (its exact f64 branch) is reached too
            let xs = be.scale(&x, 8.0).unwrap();
            let ys = be.linear(&xs, &w, Some(&b)).unwrap();
            let want = be.download(&be.act(act, &ys).unwrap()).unwrap();
            let got = be
                .download(&be.linear_act(&xs, &w, Some(&b), act).unwrap())
                .unwrap();
            assert_eq!(got, want, "linear_act {act:?} {bsz}x{l}x{inp}x{out}");
        }
        let res = rand_t(seed + 3, &[bsz, l, out]);
        let gate = rand_t(seed + 4, &[bsz, out]);
        let want = be
            .download(&be.gated_residual(&res, &gate, &y).unwrap())
            .unwrap();
        let got = be
            .download(
                &be.linear_gated_residual(&res, &gate, &x, &w, Some(&b))
                    .unwrap(),
            )
            .unwrap();
        assert_eq!(got, want, "linear_gated_residual {bsz}x{l}x{inp}x{out}");
        // without a bias too
        let y0 = be.linear(&x, &w, None).unwrap();
        let want = be
            .download(&be.gated_residual(&res, &gate, &y0).unwrap())
            .unwrap();
        let got = be
            .download(&be.linear_gated_residual(&res, &gate, &x, &w, None).unwrap())
            .unwrap();
        assert_eq!(got, want, "linear_gated_residual, no bias");
    }
    // a residual of the wrong width, and one of the wrong token count, are refused by name
    let x = rand_t(1, &[1, 4, 6]);
    let w = rand_t(2, &[5, 6]);
    for (res, gate) in [
        (rand_t(3, &[1, 4, 6]), rand_t(4, &[1, 6])),
        (rand_t(3, &[1, 3, 5]), rand_t(4, &[1, 5])),
        (rand_t(3, &[1, 4, 5]), rand_t(4, &[1, 4])),
    ] {
        let e = be
            .linear_gated_residual(&res, &gate, &x, &w, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("linear_gated_residual"), "{e}");
    }
}

/// `matmul::transpose` element by element, on the threaded path (blocks of 32 output rows over
/// the pool, ragged in both dimensions) and inline (small), and empty shapes.
#[test]
fn transpose_every_element_threaded_and_ragged() {
    for (r, c) in [
        (301usize, 403usize),
        (5496, 70),
        (3, 5),
        (1, 33),
        (0, 4),
        (4, 0),
    ] {
        let a = rand_vec(50, r * c);
        let t = matmul::transpose(&a, r, c);
        assert_eq!(t.len(), r * c);
        for i in 0..r {
            for j in 0..c {
                assert_eq!(t[j * r + i], a[i * c + j], "{r}x{c} at ({i}, {j})");
            }
        }
    }
}

/// The column chunks a GEMM job walks: whole chunks then a ragged one, and with the AVX-512 /
/// portable paths' unbounded chunk (`usize::MAX`) one range however far along the job's panels
/// start. (That case once computed `p0 + usize::MAX`, which wraps in release builds to a
/// reversed range: a column-split job that did not start at panel 0 panicked, or skipped its
/// columns when accumulating, on every CPU but the AVX2-only ones, whose chunks are 16 panels.)
#[test]
fn gemm_column_chunks_cover_each_jobs_panels_once() {
    use matmul::gemm::column_chunks;
    let got: Vec<_> = column_chunks(8..45, 16).collect();
    assert_eq!(got, vec![8..24, 24..40, 40..45]);
    for start in [0, 1, 8, 62] {
        let got: Vec<_> = column_chunks(start..63, usize::MAX).collect();
        assert_eq!(got, vec![start..63], "from panel {start}");
    }
    assert_eq!(column_chunks(5..5, 16).count(), 0);
}

#[test]
fn linear_backward_matches_finite_differences() {
    let (rows, inp, out) = (7, 13, 5);
    let cpu = CpuBackend;
    let x = rand_t(10, &[rows, inp]);
    let w = rand_t(11, &[out, inp]);
    let b = rand_t(12, &[out]);
    let seed = rand_vec(13, rows * out);
    let dy = up(&[rows, out], &seed);
    let dx = cpu
        .download(&cpu.linear_backward(&dy, &w).unwrap())
        .unwrap();
    let (dw, db) = cpu.linear_backward_weight(&dy, &x).unwrap();
    assert_eq!(dw.shape, vec![out, inp]);
    assert_eq!(db.shape, vec![out]);
    let f = |xv: &[f32], wv: &[f32], bv: &[f32]| {
        weighted(&seed, &matmul::linear(xv, rows, inp, wv, out, Some(bv)))
    };
    let (xd, wd, bd) = (x.data.to_vec(), w.data.to_vec(), b.data.to_vec());
    check_grad("linear dx", &xd, &dx, 1e-2, 200, 1e-3, |v| f(v, &wd, &bd));
    check_grad("linear dw", &wd, &dw.data, 1e-2, 200, 1e-3, |v| {
        f(&xd, v, &bd)
    });
    check_grad("linear db", &bd, &db.data, 1e-2, 200, 1e-3, |v| {
        f(&xd, &wd, v)
    });
}

#[test]
fn linear_leading_dims_and_f16_weights() {
    let cpu = CpuBackend;
    let x = rand_t(20, &[2, 3, 6]);
    let wv = rand_vec(21, 4 * 6);
    let wh: Vec<half::f16> = wv.iter().map(|&v| half::f16::from_f32(v)).collect();
    let w = cpu.upload_weight(&[4, 6], HostData::F16(&wh)).unwrap();
    assert_eq!(w.stored, contactgen::DType::F16);
    let widened: Vec<f32> = wh.iter().map(|v| v.to_f32()).collect();
    assert_eq!(&w.data[..], &widened[..]);
    let y = cpu.linear(&x, &w, None).unwrap();
    assert_eq!(y.shape, vec![2, 3, 4]);
    let want = naive_linear(&x.data, 6, 6, &widened, 4, None);
    assert!(max_rel(&y.data, &want) < 1e-6);
}

#[test]
fn linear_shape_errors_name_op_and_shapes() {
    let cpu = CpuBackend;
    let x = rand_t(30, &[7, 13]);
    let w = rand_t(31, &[5, 12]);
    match cpu.linear(&x, &w, None) {
        Err(e @ Error::Shape { .. }) => {
            let m = e.to_string();
            assert!(m.contains("linear"), "{m}");
            assert!(m.contains("[7, 13]") && m.contains("[5, 12]"), "{m}");
        }
        other => panic!("expected a shape error, got {other:?}"),
    }
    let w = rand_t(32, &[5, 13]);
    let b = rand_t(33, &[4]);
    assert!(matches!(
        cpu.linear(&x, &w, Some(&b)),
        Err(Error::Shape { .. })
    ));
    let dy = rand_t(34, &[7, 4]);
    assert!(matches!(
        cpu.linear_backward(&dy, &w),
        Err(Error::Shape { .. })
    ));
    let x6 = rand_t(35, &[6, 13]);
    assert!(matches!(
        cpu.linear_backward_weight(&dy, &x6),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        cpu.upload(&[2, 3], &[0.0; 5]),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(cpu.reshape(&x, &[90]), Err(Error::Shape { .. })));
    assert_eq!(cpu.reshape(&x, &[91]).unwrap().shape, vec![91]);
}

/// Every micro-kernel the CPU has (portable, AVX2 6×16, and the AVX-512 panel pairs, 12×32 on
/// packed A and 6×32 on A's rows in place, with their AVX2 edges, where present) against an
/// f64 product, on shapes with partial row strips, an odd panel count, a partial last panel and
/// several K blocks.
#[test]
fn every_gemm_micro_kernel_matches_naive() {
    // (14 × 300 → 300: 19 panels, past the direct paths' 16, with a ragged strip and panel)
    for (m, k, n) in [
        (13, 300, 40),
        (12, 70, 64),
        (7, 513, 33),
        (25, 16, 96),
        (14, 300, 300),
    ] {
        let (lda, ldb, ldc) = (k + 3, n + 5, n + 2);
        let a = rand_vec(50 + m as u64, m * lda);
        let b = rand_vec(60 + n as u64, k * ldb);
        let want = |i: usize, j: usize| -> f64 {
            0.5 + (0..k)
                .map(|p| a[i * lda + p] as f64 * b[p * ldb + j] as f64)
                .sum::<f64>()
        };
        for path in ["auto", "avx2", "avx512", "portable"] {
            let mut c = vec![0.5f32; m * ldc];
            match path {
                "auto" => matmul::gemm(m, n, k, &a, lda, &b, ldb, &mut c, ldc, true),
                "avx2" => {
                    if !matmul::gemm_serial_avx2_only(m, n, k, &a, lda, &b, ldb, &mut c, ldc) {
                        continue;
                    }
                }
                "avx512" => {
                    if !matmul::gemm_serial_avx512_only(m, n, k, &a, lda, &b, ldb, &mut c, ldc) {
                        continue;
                    }
                }
                _ => matmul::gemm_serial_portable(m, n, k, &a, lda, &b, ldb, &mut c, ldc),
            }
            for i in 0..m {
                for j in 0..ldc {
                    let w = if j < n { want(i, j) } else { 0.5 };
                    let tol = 1e-5 * (1.0 + w.abs()) * (k as f64).sqrt();
                    assert!(
                        (c[i * ldc + j] as f64 - w).abs() < tol,
                        "{path} {m}×{k}×{n} ({i},{j}): {} vs {w}",
                        c[i * ldc + j]
                    );
                }
            }
        }
    }
}

#[test]
fn portable_gemm_kernel_matches_naive() {
    // C (+)= A·B with leading dims larger than the widths: A [9, 20] in a 24-wide buffer,
    // B [20, 19] in a 21-wide buffer, C [9, 19] in a 22-wide buffer accumulated onto ones
    let (m, k, n, lda, ldb, ldc) = (9, 20, 19, 24, 21, 22);
    let a = rand_vec(40, m * lda);
    let b = rand_vec(41, k * ldb);
    for portable in [true, false] {
        let mut c = vec![1f32; m * ldc];
        if portable {
            matmul::gemm_serial_portable(m, n, k, &a, lda, &b, ldb, &mut c, ldc);
        } else {
            matmul::gemm(m, n, k, &a, lda, &b, ldb, &mut c, ldc, true);
        }
        for i in 0..m {
            for j in 0..ldc {
                let want = if j < n {
                    1.0 + (0..k)
                        .map(|p| a[i * lda + p] as f64 * b[p * ldb + j] as f64)
                        .sum::<f64>()
                } else {
                    1.0
                };
                assert!(
                    (c[i * ldc + j] as f64 - want).abs() < 1e-5,
                    "portable {portable} ({i},{j})"
                );
            }
        }
    }
}

#[test]
fn packed_gemm_paths_match_naive() {
    // row-split and column-split threaded paths, B given as rows or transposed, partial 6x16
    // tiles, several K blocks, accumulate and overwrite
    use contactgen::ops::matmul::gemm::{self, BSource};
    for &(m, n, k) in &[
        (700, 50, 300),
        (5, 1000, 520),
        (13, 17, 1),
        (6, 16, 256),
        (61, 33, 700),
    ] {
        let a = rand_vec(60, m * k);
        let b = rand_vec(61, k * n);
        let bt = matmul::transpose(&b, k, n);
        for (label, src) in [
            ("rows", BSource::Rows(&b, n)),
            ("transposed", BSource::Transposed(&bt, k)),
        ] {
            for accumulate in [false, true] {
                let mut c = vec![0.5f32; m * n];
                gemm::gemm(m, n, k, &a, k, src, &mut c, n, accumulate);
                let mut cs = vec![0.5f32; m * n];
                gemm::gemm_serial_src(m, n, k, &a, k, src, &mut cs, n, accumulate);
                for i in 0..m {
                    for j in 0..n {
                        let want = if accumulate { 0.5 } else { 0.0 }
                            + (0..k)
                                .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                                .sum::<f64>();
                        let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                        assert!(
                            (c[i * n + j] as f64 - want).abs() < tol,
                            "{m}x{n}x{k} {label} acc {accumulate} ({i},{j}): {} vs {want}",
                            c[i * n + j]
                        );
                        assert_eq!(c[i * n + j], cs[i * n + j], "threaded vs serial ({i},{j})");
                    }
                }
            }
        }
    }
}
