//! CPU reference of conv3d: values against a direct loop, backward against finite differences,
//! pixel (un)shuffle exact values, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::backend::Conv3dKind;
use contactgen::ops::{conv3d, CpuBackend};
use contactgen::{Backend, Error};
use ops_cpu_support::*;

/// Direct PyTorch Conv3d loop (f64 accumulation).
#[allow(clippy::too_many_arguments)]
fn naive(
    kind: Conv3dKind,
    x: &[f32],
    s: [usize; 5],
    w: &[f32],
    co: usize,
    b: Option<&[f32]>,
) -> Vec<f32> {
    let [bsz, ci, d, h, ww] = s;
    let (k, st, p) = match kind {
        Conv3dKind::K3P1 => (3, 1, 1isize),
        Conv3dKind::K2S2 => (2, 2, 0),
    };
    let (od, oh, ow) = conv3d::out_dims(kind, d, h, ww);
    let mut y = vec![0f32; bsz * co * od * oh * ow];
    for bi in 0..bsz {
        for o in 0..co {
            for z in 0..od {
                for yy in 0..oh {
                    for xx in 0..ow {
                        let mut acc = b.map_or(0.0, |b| b[o] as f64);
                        for c in 0..ci {
                            for a in 0..k {
                                for bb in 0..k {
                                    for cc in 0..k {
                                        let iz = (z * st + a) as isize - p;
                                        let iy = (yy * st + bb) as isize - p;
                                        let ix = (xx * st + cc) as isize - p;
                                        if iz < 0
                                            || iy < 0
                                            || ix < 0
                                            || iz >= d as isize
                                            || iy >= h as isize
                                            || ix >= ww as isize
                                        {
                                            continue;
                                        }
                                        let xi = (((bi * ci + c) * d + iz as usize) * h
                                            + iy as usize)
                                            * ww
                                            + ix as usize;
                                        let wi = (((o * ci + c) * k + a) * k + bb) * k + cc;
                                        acc += x[xi] as f64 * w[wi] as f64;
                                    }
                                }
                            }
                        }
                        y[(((bi * co + o) * od + z) * oh + yy) * ow + xx] = acc as f32;
                    }
                }
            }
        }
    }
    y
}

fn check_kind(kind: Conv3dKind, s: [usize; 5], co: usize) {
    let cpu = CpuBackend;
    let k = kind.kernel();
    let x = rand_t(1, &s);
    let w = rand_t(2, &[co, s[1], k, k, k]);
    let b = rand_t(3, &[co]);
    let y = cpu.conv3d(kind, &x, &w, Some(&b)).unwrap();
    let want = naive(kind, &x.data, s, &w.data, co, Some(&b.data));
    let (od, oh, ow) = conv3d::out_dims(kind, s[2], s[3], s[4]);
    assert_eq!(y.shape, vec![s[0], co, od, oh, ow]);
    let e = y
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-5, "{kind:?} forward vs direct loop: {e:e}");

    let seed = rand_vec(4, y.data.len());
    let dy = up(&y.shape, &seed);
    let dx = cpu.conv3d_backward(kind, &dy, &w, &s).unwrap();
    let (dw, db) = cpu.conv3d_backward_weight(kind, &dy, &x).unwrap();
    assert_eq!(dw.shape, w.shape);
    let (xd, wd, bd) = (x.data.to_vec(), w.data.to_vec(), b.data.to_vec());
    let f = |xv: &[f32], wv: &[f32], bv: &[f32]| {
        weighted(
            &seed,
            &conv3d::conv3d(kind, xv, s[0], s[1], s[2], s[3], s[4], wv, co, Some(bv)),
        )
    };
    check_grad(
        &format!("{kind:?} dx"),
        &xd,
        &dx.data,
        1e-2,
        120,
        1e-3,
        |v| f(v, &wd, &bd),
    );
    check_grad(
        &format!("{kind:?} dw"),
        &wd,
        &dw.data,
        1e-2,
        120,
        1e-3,
        |v| f(&xd, v, &bd),
    );
    check_grad(
        &format!("{kind:?} db"),
        &bd,
        &db.data,
        1e-2,
        10,
        1e-3,
        |v| f(&xd, &wd, v),
    );
}

#[test]
fn conv3d_k3p1_values_and_backward() {
    check_kind(Conv3dKind::K3P1, [1, 3, 5, 6, 4], 4);
    check_kind(Conv3dKind::K3P1, [2, 2, 3, 1, 2], 3);
}

#[test]
fn conv3d_k2s2_values_and_backward() {
    check_kind(Conv3dKind::K2S2, [1, 3, 6, 4, 8], 4);
    check_kind(Conv3dKind::K2S2, [2, 2, 2, 2, 4], 5);
}

#[test]
fn narrow_k3p1_conv_matches_direct_loop() {
    // at most 4 output channels take the dot-product path (the SS decoder's last layer is
    // 32 → 1): threaded over planes, odd sizes, with and without bias, two batch items
    use contactgen::ops::conv3d::implicit::{conv3d_k3p1_narrow, NARROW_CO};
    assert_eq!(NARROW_CO, 4);
    for (s, co, bias) in [
        ([1, 32, 16, 16, 16], 1, true),
        ([2, 5, 7, 3, 9], 4, false),
        ([1, 3, 1, 1, 1], 2, true),
    ] {
        let x = rand_t(21, &s);
        let w = rand_t(22, &[co, s[1], 3, 3, 3]);
        let b = rand_t(23, &[co]);
        let bo = bias.then_some(&b.data[..]);
        let y = conv3d_k3p1_narrow(&x.data, s[0], s[1], s[2], s[3], s[4], &w.data, co, bo);
        let want = naive(Conv3dKind::K3P1, &x.data, s, &w.data, co, bo);
        let e = norm_err(&y, &want);
        assert!(e < 2e-6, "narrow {s:?} → {co}: normalised error {e:e}");
    }
}

#[test]
fn conv3d_threaded_size_matches_direct_loop() {
    // 16³ × 8 → 8: goes through the threaded path
    let cpu = CpuBackend;
    let s = [1, 8, 16, 16, 16];
    let x = rand_t(5, &s);
    let w = rand_t(6, &[8, 8, 3, 3, 3]);
    let y = cpu.conv3d(Conv3dKind::K3P1, &x, &w, None).unwrap();
    let want = naive(Conv3dKind::K3P1, &x.data, s, &w.data, 8, None);
    let e = y
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-4, "{e:e}");
}

#[test]
fn pixel_shuffle_on_index_volume() {
    let cpu = CpuBackend;
    // [1, 16, 2, 3, 2]: C = 2 output channels
    let (d, h, w) = (2, 3, 2);
    let n = 16 * d * h * w;
    let idx: Vec<f32> = (0..n).map(|i| i as f32).collect();
    let x = up(&[1, 16, d, h, w], &idx);
    let y = cpu.pixel_shuffle3d(&x).unwrap();
    assert_eq!(y.shape, vec![1, 2, 4, 6, 4]);
    for c in 0..2 {
        for z in 0..4 {
            for yy in 0..6 {
                for xx in 0..4 {
                    let (sx, sy, sz) = (z % 2, yy % 2, xx % 2);
                    let ch = c * 8 + sx * 4 + sy * 2 + sz;
                    let src = ((ch * d + z / 2) * h + yy / 2) * w + xx / 2;
                    let got = y.data[((c * 4 + z) * 6 + yy) * 4 + xx];
                    assert_eq!(got, src as f32, "c {c} voxel ({z},{yy},{xx})");
                }
            }
        }
    }
    // unshuffle ∘ shuffle = identity and shuffle ∘ unshuffle = identity
    let back = cpu.pixel_unshuffle3d(&y).unwrap();
    assert_eq!(back.shape, x.shape);
    assert_eq!(&back.data[..], &x.data[..]);
    let big = rand_t(7, &[2, 3, 4, 2, 6]);
    let again = cpu
        .pixel_shuffle3d(&cpu.pixel_unshuffle3d(&big).unwrap())
        .unwrap();
    assert_eq!(&again.data[..], &big.data[..]);
}

#[test]
fn conv3d_shape_errors() {
    let cpu = CpuBackend;
    let x = rand_t(8, &[1, 3, 4, 4, 4]);
    let w = rand_t(9, &[4, 2, 3, 3, 3]);
    let e = cpu.conv3d(Conv3dKind::K3P1, &x, &w, None).unwrap_err();
    assert!(
        matches!(e, Error::Shape { .. }) && e.to_string().contains("conv3d"),
        "{e}"
    );
    let w2 = rand_t(10, &[4, 3, 3, 3, 3]);
    assert!(matches!(
        cpu.conv3d(Conv3dKind::K2S2, &x, &w2, None),
        Err(Error::Shape { .. })
    ));
    let odd = rand_t(11, &[1, 3, 5, 4, 4]);
    let w3 = rand_t(12, &[4, 3, 2, 2, 2]);
    assert!(matches!(
        cpu.conv3d(Conv3dKind::K2S2, &odd, &w3, None),
        Err(Error::Shape { .. })
    ));
    let dy = rand_t(13, &[1, 4, 4, 4, 3]);
    assert!(matches!(
        cpu.conv3d_backward(Conv3dKind::K3P1, &dy, &w2, &[1, 3, 4, 4, 4]),
        Err(Error::Shape { .. })
    ));
    let x7 = rand_t(14, &[1, 7, 2, 2, 2]);
    assert!(matches!(cpu.pixel_shuffle3d(&x7), Err(Error::Shape { .. })));
}

#[test]
fn conv3d_implicit_gemm_blocks_match_direct_loop() {
    // the implicit GEMM's edges: 3·Ci = 300 > one 256-deep K chunk, 136 output channels = two
    // 128-wide column groups (the second a partial panel), 9·8·10 = 720 voxels > one 480-row
    // block, batch 2, and the backward (a K3P1 of the flipped kernel with Ci and Co swapped)
    let cpu = CpuBackend;
    let s = [2, 100, 9, 8, 10];
    let co = 136;
    let x = rand_t(7, &s);
    let w = rand_t(8, &[co, 100, 3, 3, 3]);
    let b = rand_t(9, &[co]);
    let y = cpu.conv3d(Conv3dKind::K3P1, &x, &w, Some(&b)).unwrap();
    let want = naive(Conv3dKind::K3P1, &x.data, s, &w.data, co, Some(&b.data));
    let e = y
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e < 1e-4, "forward: {e:e}");
    // backward input against the adjoint identity ⟨dy, conv(x)⟩ = ⟨conv_backward(dy), x⟩
    let dy = rand_t(10, &y.shape);
    let dx = cpu.conv3d_backward(Conv3dKind::K3P1, &dy, &w, &s).unwrap();
    let y0 = cpu.conv3d(Conv3dKind::K3P1, &x, &w, None).unwrap();
    let lhs = weighted(&dy.data, &y0.data);
    let rhs = weighted(&dx.data, &x.data);
    assert!(
        (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
        "adjoint: {lhs} vs {rhs}"
    );
}

/// Max |a − b| over max |b|.
fn norm_err(a: &[f32], b: &[f32]) -> f32 {
    let m = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
        / m
}

#[test]
fn winograd_k3p1_matches_direct_loop_on_ragged_sizes() {
    // odd and even sizes (tiles past the end), channel counts off the 8-wide blocks and the
    // 256-deep K chunks, batch 2, with and without bias
    for (s, co, bias) in [
        ([2, 5, 5, 3, 6], 7, true),
        ([1, 70, 4, 5, 3], 19, false),
        ([1, 9, 1, 2, 1], 3, true),
        ([1, 300, 3, 2, 4], 11, true),
    ] {
        let x = rand_t(11, &s);
        let w = rand_t(12, &[co, s[1], 3, 3, 3]);
        let b = rand_t(13, &[co]);
        let bo = bias.then_some(&b.data[..]);
        let got = conv3d::winograd::conv3d_k3p1_winograd(
            &x.data, s[0], s[1], s[2], s[3], s[4], &w.data, co, bo,
        );
        let want = naive(Conv3dKind::K3P1, &x.data, s, &w.data, co, bo);
        let e = norm_err(&got, &want);
        assert!(e < 2e-6, "winograd {s:?} → {co}: normalised error {e:e}");
    }
}

#[test]
fn winograd_is_what_the_backend_runs_for_wide_convs_and_its_backward_checks() {
    // 64 → 64 channels: the backend takes the Winograd path (forward and backward w.r.t. x)
    assert!(
        conv3d::winograd::applies(64, 64) || std::env::var_os("CONTACTGEN_NO_WINOGRAD").is_some()
    );
    let cpu = CpuBackend;
    let s = [1, 64, 4, 3, 5];
    let x = rand_t(14, &s);
    let w = rand_t(15, &[64, 64, 3, 3, 3]);
    let b = rand_t(16, &[64]);
    let y = cpu.conv3d(Conv3dKind::K3P1, &x, &w, Some(&b)).unwrap();
    let want = naive(Conv3dKind::K3P1, &x.data, s, &w.data, 64, Some(&b.data));
    let e = norm_err(&y.data, &want);
    assert!(e < 2e-6, "backend 64 → 64: normalised error {e:e}");
    // dx of Σ y·r is the transposed convolution of r: compare with the direct loop's adjoint
    let r = rand_t(17, &[1, 64, 4, 3, 5]);
    let dx = cpu
        .conv3d_backward(Conv3dKind::K3P1, &r, &w, &[1, 64, 4, 3, 5])
        .unwrap();
    // ⟨dx, x⟩ = ⟨r, conv(x) without bias⟩ (adjointness), in f64
    let y0 = naive(Conv3dKind::K3P1, &x.data, s, &w.data, 64, None);
    let lhs: f64 = dx
        .data
        .iter()
        .zip(x.data.iter())
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum();
    let rhs: f64 = r
        .data
        .iter()
        .zip(&y0)
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum();
    assert!(
        (lhs - rhs).abs() <= 1e-5 * rhs.abs().max(1.0),
        "adjointness: ⟨dx, x⟩ {lhs} vs ⟨r, conv x⟩ {rhs}"
    );
}
