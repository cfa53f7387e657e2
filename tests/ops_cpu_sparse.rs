//! The sparse-tensor CPU reference (stage 2, issue 17): the submanifold conv against the dense
//! conv3d read at the active sites, its backward against the adjoint identities and finite
//! differences, downsample/upsample/subdivide orders, the spconv 1×1 quirk, per-sample GroupNorm,
//! and upstream parity of TRELLIS's `SparseResBlock3d` (plain and downsampling) on the
//! `tiny_slat_flow` fixture's taps.

mod common;

use contactgen::backend::Conv3dKind;
use contactgen::flow::rng::Rng;
use contactgen::ops::conv3d::conv3d;
use contactgen::ops::embeddings::timestep_embedding;
use contactgen::ops::matmul::linear;
use contactgen::ops::norms::layer_norm;
use contactgen::ops::sparse::{
    group_norm, spconv_1x1, subdivide, subm_conv3, subm_conv3_backward, Downsample, Neighbours,
    SparseCoords,
};
use contactgen::weights::safetensors::SafeTensors;

/// Random sites of two samples in a `side³` grid (density ~`p`), batch-contiguous, sorted.
fn random_sites(side: i32, p: f64, seed: u64) -> SparseCoords {
    let mut rng = Rng::new(seed);
    let mut c = Vec::new();
    for b in 0..2 {
        for x in 0..side {
            for y in 0..side {
                for z in 0..side {
                    if rng.uniform() < p {
                        c.push([b, x, y, z]);
                    }
                }
            }
        }
    }
    SparseCoords::new(c, "sites").unwrap()
}

fn randn(n: usize, seed: u64) -> Vec<f32> {
    Rng::new(seed).normals(n)
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

#[test]
fn subm_conv_equals_the_dense_conv_at_the_active_sites() {
    let side = 6;
    let s = random_sites(side, 0.35, 1);
    let nb = Neighbours::new(&s);
    let (ci, co) = (5, 7);
    let x = randn(s.len() * ci, 2);
    let w = randn(co * 27 * ci, 3);
    let bias = randn(co, 4);
    let got = subm_conv3(&x, ci, &w, Some(&bias), co, &nb).unwrap();
    // dense: per sample a [Ci, X, Y, Z] grid, weight permuted [Co, kx, ky, kz, Ci] → [Co, Ci, kx, ky, kz]
    let sd = side as usize;
    let vol = sd * sd * sd;
    let mut wd = vec![0f32; co * ci * 27];
    for o in 0..co {
        for k in 0..27 {
            for i in 0..ci {
                wd[(o * ci + i) * 27 + k] = w[(o * 27 + k) * ci + i];
            }
        }
    }
    let mut dense = vec![0f32; 2 * ci * vol];
    for (r, c) in s.coords.iter().enumerate() {
        let v = (c[1] as usize * sd + c[2] as usize) * sd + c[3] as usize;
        for i in 0..ci {
            dense[(c[0] as usize * ci + i) * vol + v] = x[r * ci + i];
        }
    }
    let y = conv3d(
        Conv3dKind::K3P1,
        &dense,
        2,
        ci,
        sd,
        sd,
        sd,
        &wd,
        co,
        Some(&bias),
    );
    let mut want = vec![0f32; s.len() * co];
    for (r, c) in s.coords.iter().enumerate() {
        let v = (c[1] as usize * sd + c[2] as usize) * sd + c[3] as usize;
        for o in 0..co {
            want[r * co + o] = y[(c[0] as usize * co + o) * vol + v];
        }
    }
    common::assert_close("subm conv vs dense", &got, &want, 1e-5);
}

#[test]
fn subm_conv_backward_is_the_adjoint_and_matches_finite_differences() {
    let s = random_sites(5, 0.4, 5);
    let nb = Neighbours::new(&s);
    let (ci, co) = (3, 4);
    let x = randn(s.len() * ci, 6);
    let w = randn(co * 27 * ci, 7);
    let dy = randn(s.len() * co, 8);
    let y = subm_conv3(&x, ci, &w, None, co, &nb).unwrap();
    let (dx, dw, db) = subm_conv3_backward(&dy, &x, ci, &w, co, &nb).unwrap();
    // the conv is bilinear: <dy, y> = <dx, x> = <dw, w>
    let l = dot(&dy, &y);
    assert!(
        (dot(&dx, &x) - l).abs() < 1e-3 * l.abs().max(1.0),
        "{} vs {l}",
        dot(&dx, &x)
    );
    assert!(
        (dot(&dw, &w) - l).abs() < 1e-3 * l.abs().max(1.0),
        "{} vs {l}",
        dot(&dw, &w)
    );
    let sum_dy: Vec<f32> = (0..co)
        .map(|o| dy.iter().skip(o).step_by(co).sum())
        .collect();
    common::assert_close("db", &db, &sum_dy, 1e-5);
    // central differences in f64 on a few entries
    let loss = |x: &[f32], w: &[f32]| dot(&dy, &subm_conv3(x, ci, w, None, co, &nb).unwrap());
    let h = 1e-2f32;
    for &i in &[0usize, 7, x.len() / 2, x.len() - 1] {
        let (mut a, mut b) = (x.clone(), x.clone());
        a[i] += h;
        b[i] -= h;
        let fd = (loss(&a, &w) - loss(&b, &w)) / (2.0 * h as f64);
        assert!(
            (fd - dx[i] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "dx[{i}] {} vs fd {fd}",
            dx[i]
        );
    }
    for &i in &[0usize, 13, w.len() / 2, w.len() - 1] {
        let (mut a, mut b) = (w.clone(), w.clone());
        a[i] += h;
        b[i] -= h;
        let fd = (loss(&x, &a) - loss(&x, &b)) / (2.0 * h as f64);
        assert!(
            (fd - dw[i] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "dw[{i}] {} vs fd {fd}",
            dw[i]
        );
    }
}

#[test]
fn downsample_sorts_the_coarse_sites_and_means_upsample_is_its_adjoint_sum() {
    let fine = SparseCoords::new(
        vec![
            [0, 3, 1, 0],
            [0, 0, 0, 1],
            [0, 1, 1, 1],
            [0, 2, 0, 0],
            [1, 0, 0, 0],
        ],
        "fine",
    )
    .unwrap();
    let ds = Downsample::new(&fine, 2).unwrap();
    assert_eq!(
        ds.coarse.coords,
        vec![[0, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0]]
    );
    assert_eq!(ds.parent, vec![1, 0, 0, 1, 2]);
    assert_eq!(ds.counts, vec![2, 2, 1]);
    let x: Vec<f32> = (0..5).map(|v| v as f32).collect();
    // upstream's scatter_reduce "mean" includes the zero it starts from: Σ / (count + 1)
    assert_eq!(ds.mean(&x, 1).unwrap(), vec![1.0, 1.0, 2.0]);
    assert_eq!(
        ds.upsample(&[10.0, 20.0, 30.0], 1).unwrap(),
        vec![20.0, 10.0, 10.0, 20.0, 30.0]
    );
    let dy = [1.0, 2.0, 3.0];
    let dx = ds.mean_backward(&dy, 1).unwrap();
    assert!((dot(&dx, &x) - dot(&dy, &ds.mean(&x, 1).unwrap())).abs() < 1e-6);
    let up_dy = [1.0f32, 2.0, 3.0, 4.0, 5.0];
    assert_eq!(
        ds.upsample_backward(&up_dy, 1).unwrap(),
        vec![5.0, 5.0, 5.0]
    );
}

#[test]
fn subdivision_is_parent_major_with_dz_fastest() {
    let c = SparseCoords::new(vec![[0, 1, 2, 3]], "c").unwrap();
    let (s, f) = subdivide(&c, &[7.0, 8.0], 2).unwrap();
    assert_eq!(s.coords[0], [0, 2, 4, 6]);
    assert_eq!(s.coords[1], [0, 2, 4, 7]);
    assert_eq!(s.coords[2], [0, 2, 5, 6]);
    assert_eq!(s.coords[4], [0, 3, 4, 6]);
    assert_eq!(s.coords[7], [0, 3, 5, 7]);
    assert_eq!(f.len(), 16);
    assert!(f.chunks(2).all(|r| r == [7.0, 8.0]));
}

#[test]
fn spconv_1x1_reads_the_weight_memory_as_ci_by_co() {
    // W [Co=2, 1, 1, 1, Ci=3] memory [0..6) read as M [3, 2]
    let w: Vec<f32> = (0..6).map(|v| v as f32).collect();
    let y = spconv_1x1(&[1.0, 10.0, 100.0], 3, &w, Some(&[0.5, 0.25]), 2).unwrap();
    // x·M = [1·0 + 10·2 + 100·4, 1·1 + 10·3 + 100·5]
    assert_eq!(y, vec![420.5, 531.25]);
}

#[test]
fn group_norm_statistics_are_per_sample() {
    let s = SparseCoords::new(
        vec![[0, 0, 0, 0], [0, 0, 0, 1], [1, 0, 0, 0], [1, 1, 0, 0]],
        "s",
    )
    .unwrap();
    let x = [1.0, 2.0, 3.0, 4.0, 100.0, 102.0, 104.0, 106.0];
    let y = group_norm(&x, 2, &s, 1, None, None, 0.0).unwrap();
    // each sample normalised on its own: values 1..4 and 100..106 both map to the same z-scores
    common::assert_close("per-sample", &y[..4], &y[4..], 1e-5);
    let m: f32 = y[..4].iter().sum::<f32>() / 4.0;
    assert!(m.abs() < 1e-6);
    assert!(SparseCoords::new(vec![[1, 0, 0, 0], [0, 0, 0, 0]], "bad").is_err());
    assert!(SparseCoords::new(vec![[0, 0, 0, 0], [0, 0, 0, 0]], "dup").is_err());
}

fn silu(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x /= 1.0 + (-*x).exp());
}

/// TRELLIS `SparseResBlock3d` (fixture README §4.1): resample, LN₁ (affine, 1e-6), SiLU, conv1,
/// LN₂ (no affine, 1e-6), `·(1 + scale) + shift` (scale first), SiLU, conv2, + skip(resampled x).
#[allow(clippy::too_many_arguments)]
fn res_block(
    w: &SafeTensors,
    p: &str,
    x: &[f32],
    ci: usize,
    co: usize,
    temb: &[f32],
    coords: &SparseCoords,
    nb: &Neighbours,
) -> Vec<f32> {
    let f = |k: &str| w.tensor(&format!("{p}.{k}")).unwrap().to_f32();
    let n = coords.len();
    let mut e = temb.to_vec();
    silu(&mut e);
    let emb = linear(
        &e,
        1,
        temb.len(),
        &f("emb_layers.1.weight"),
        2 * co,
        Some(&f("emb_layers.1.bias")),
    );
    let (scale, shift) = emb.split_at(co);
    let mut h = layer_norm(
        x,
        n,
        ci,
        Some(&f("norm1.weight")),
        Some(&f("norm1.bias")),
        1e-6,
    );
    silu(&mut h);
    let h = subm_conv3(
        &h,
        ci,
        &f("conv1.conv.weight"),
        Some(&f("conv1.conv.bias")),
        co,
        nb,
    )
    .unwrap();
    let mut h = layer_norm(&h, n, co, None, None, 1e-6);
    for r in h.chunks_mut(co) {
        for (o, v) in r.iter_mut().enumerate() {
            *v = *v * (1.0 + scale[o]) + shift[o];
        }
    }
    silu(&mut h);
    let mut h = subm_conv3(
        &h,
        co,
        &f("conv2.conv.weight"),
        Some(&f("conv2.conv.bias")),
        co,
        nb,
    )
    .unwrap();
    let skip = if ci == co {
        x.to_vec()
    } else {
        linear(
            x,
            n,
            ci,
            &f("skip_connection.weight"),
            co,
            Some(&f("skip_connection.bias")),
        )
    };
    h.iter_mut().zip(&skip).for_each(|(a, b)| *a += b);
    h
}

#[test]
fn sparse_res_blocks_match_upstream_slat_flow_taps() {
    let dir = common::fixture("stage2");
    let w = SafeTensors::open(&dir.join("tiny_slat_flow.safetensors")).unwrap();
    let inp = SafeTensors::open(&dir.join("tiny_slat_flow_b1.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_slat_flow_b1.expected.safetensors")).unwrap();
    let flat: Vec<i32> = inp
        .to_f64("coords")
        .unwrap()
        .iter()
        .map(|&v| v as i32)
        .collect();
    let fine = SparseCoords::from_flat(&flat, "coords").unwrap();
    let x = inp.tensor("x").unwrap().to_f32();
    let t = inp.tensor("t").unwrap().to_f32();
    let f = |k: &str| w.tensor(k).unwrap().to_f32();
    // t embedding: 256 frequencies → 64 → SiLU → 64
    let te = timestep_embedding(&t, 256);
    let mut h1 = linear(
        &te,
        1,
        256,
        &f("t_embedder.mlp.0.weight"),
        64,
        Some(&f("t_embedder.mlp.0.bias")),
    );
    silu(&mut h1);
    let temb = linear(
        &h1,
        1,
        64,
        &f("t_embedder.mlp.2.weight"),
        64,
        Some(&f("t_embedder.mlp.2.bias")),
    );
    let n = fine.len();
    let h = linear(
        &x,
        n,
        8,
        &f("input_layer.weight"),
        16,
        Some(&f("input_layer.bias")),
    );
    let nb = Neighbours::new(&fine);
    let h0 = res_block(&w, "input_blocks.0", &h, 16, 16, &temb, &fine, &nb);
    let want0 = exp.tensor("info.h.input_blocks.0").unwrap().to_f32();
    common::assert_close("input_blocks.0", &h0, &want0, 1e-4);
    // the downsampling block: x pooled to the coarse sites first (Σ / (count + 1), as upstream)
    let ds = Downsample::new(&fine, 2).unwrap();
    let want_coarse: Vec<i32> = exp
        .to_f64("info.coords_coarse")
        .unwrap()
        .iter()
        .map(|&v| v as i32)
        .collect();
    assert_eq!(
        ds.coarse
            .coords
            .iter()
            .flatten()
            .copied()
            .collect::<Vec<i32>>(),
        want_coarse
    );
    let xc = ds.mean(&h0, 16).unwrap();
    let nbc = Neighbours::new(&ds.coarse);
    let h1 = res_block(&w, "input_blocks.1", &xc, 16, 64, &temb, &ds.coarse, &nbc);
    let want1 = exp.tensor("info.h.input_blocks.1").unwrap().to_f32();
    common::assert_close("input_blocks.1", &h1, &want1, 1e-4);
}
