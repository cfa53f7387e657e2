//! The training-only patch-geometry head (`contactgen::train::aux_head`): its hand-written
//! gradients against finite differences, its targets on a box whose silhouette and depths are
//! known, and its wiring into the flow step (the step's loss moves by its gradient along a
//! direction in the head's and the image encoder's parameters; a resumed state gains the head).

mod common;

use contactgen::flow::rng::Rng;
use contactgen::models::random::write_random_checkpoint;
use contactgen::ops::CpuBackend;
use contactgen::train::aux_head::{loss_and_grads, patch_targets, AUX_OUT, MARCH_STEPS};
use contactgen::train::optim::TrainState;
use contactgen::train::run::{make_task, Kind, TrainConfig};
use contactgen::train::{Dataset, ShapesDataset};
use serde_json::json;
use std::path::Path;

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// Central difference of `f` at `x` along `u` against the analytic `dot(grad, u)`.
fn check_dir(what: &str, f: impl Fn(&[f32]) -> f64, x: &[f32], u: &[f32], analytic: f64, h: f32) {
    let shift = |s: f32| -> Vec<f32> { x.iter().zip(u).map(|(&a, &d)| a + s * d).collect() };
    let fd = (f(&shift(h)) - f(&shift(-h))) / (2.0 * h as f64);
    assert!(analytic.abs() > 1e-8, "{what}: zero gradient");
    assert!(
        (fd - analytic).abs() <= 2e-3 * analytic.abs().max(1e-3),
        "{what}: finite difference {fd} vs analytic {analytic}"
    );
}

#[test]
fn aux_head_gradients_match_finite_differences() {
    let (p, c) = (23, 8);
    let mut rng = Rng::new(1);
    let tokens = rng.normals(p * c);
    let weight: Vec<f32> = rng.normals(AUX_OUT * c).iter().map(|x| 0.3 * x).collect();
    let bias = vec![0.1, -0.2, 0.3];
    // coverage 0, fractional and 1, depths in [0, 1]
    let mut targets = vec![0f32; p * AUX_OUT];
    for i in 0..p {
        let a = [0.0, 1.0 / 3.0, 1.0][i % 3];
        targets[i * AUX_OUT] = a;
        if a > 0.0 {
            targets[i * AUX_OUT + 1] = rng.uniform() as f32;
            targets[i * AUX_OUT + 2] = rng.uniform() as f32;
        }
    }
    let pbias: Vec<f32> = rng.normals(p * AUX_OUT).iter().map(|x| 0.1 * x).collect();
    let (l, g) = loss_and_grads(&tokens, &weight, &bias, Some(&pbias), &targets).unwrap();
    assert!(l > 0.0);
    // without the per-patch bias: the same formula with d = 0
    let zero = vec![0f32; p * AUX_OUT];
    let (l0, g0) = loss_and_grads(&tokens, &weight, &bias, None, &targets).unwrap();
    let (lz, gz) = loss_and_grads(&tokens, &weight, &bias, Some(&zero), &targets).unwrap();
    assert_eq!(l0, lz);
    assert_eq!((&g0.tokens, &g0.weight), (&gz.tokens, &gz.weight));
    assert!(g0.patch_bias.is_empty());
    // the loss by hand at one point: two patches, one channel, ŷ = (x, 0.5, 0.25) + d; patch 0
    // covered (a = 1, f = b = 0.5), patch 1 not: coverage (0² + 2²)/2 = 2, depth
    // 1·(0² + 0.25²)/1 = 0.0625; the per-patch bias adds 0.1 to patch 1's coverage
    let exact = |d: Option<&[f32]>| -> f64 {
        let y = [1.0, 0.5, 0.5, 0.0, 0.0, 0.0];
        loss_and_grads(&[1.0, 2.0], &[1.0, 0.0, 0.0], &[0.0, 0.5, 0.25], d, &y)
            .unwrap()
            .0
    };
    assert!((exact(None) - 2.0625).abs() < 1e-12, "{}", exact(None));
    let d = [0.0, 0.0, 0.0, 0.1, 0.0, 0.0];
    assert!((exact(Some(&d)) - (2.1f64.powi(2) / 2.0 + 0.0625)).abs() < 1e-6);
    for seed in 0..3u64 {
        let mut r = Rng::new(10 + seed);
        let ut = r.normals(tokens.len());
        let uw = r.normals(weight.len());
        let ub = r.normals(3);
        let ud = r.normals(pbias.len());
        let h = 1e-2;
        check_dir(
            "tokens",
            |x| {
                loss_and_grads(x, &weight, &bias, Some(&pbias), &targets)
                    .unwrap()
                    .0
            },
            &tokens,
            &ut,
            dot(&g.tokens, &ut),
            h,
        );
        check_dir(
            "weight",
            |w| {
                loss_and_grads(&tokens, w, &bias, Some(&pbias), &targets)
                    .unwrap()
                    .0
            },
            &weight,
            &uw,
            dot(&g.weight, &uw),
            h,
        );
        check_dir(
            "bias",
            |b| {
                loss_and_grads(&tokens, &weight, b, Some(&pbias), &targets)
                    .unwrap()
                    .0
            },
            &bias,
            &ub,
            dot(&g.bias, &ub),
            h,
        );
        check_dir(
            "patch bias",
            |d| {
                loss_and_grads(&tokens, &weight, &bias, Some(d), &targets)
                    .unwrap()
                    .0
            },
            &pbias,
            &ud,
            dot(&g.patch_bias, &ud),
            h,
        );
    }
    // shapes that do not fit are errors, not panics
    assert!(loss_and_grads(&tokens[1..], &weight, &bias, None, &targets).is_err());
    assert!(loss_and_grads(&tokens, &weight, &bias[1..], None, &targets).is_err());
    assert!(loss_and_grads(&tokens, &weight, &bias, Some(&pbias[1..]), &targets).is_err());
}

#[test]
fn aux_targets_of_a_box_are_its_silhouette_and_depths() {
    let res = 32;
    // voxels i, k in 8..24 (x, z in [−0.25, 0.25)), depth j in 12..24 (y in [−0.125, 0.25))
    let mut occ = vec![0f32; res * res * res];
    for i in 8..24 {
        for j in 12..24 {
            for k in 8..24 {
                occ[(i * res + j) * res + k] = 1.0;
            }
        }
    }
    let g = 37;
    let y = patch_targets(&occ, res, g).unwrap();
    assert_eq!(y.len(), g * g * AUX_OUT);
    let (z0, span) = (2.0 - 3f32.sqrt() / 2.0, 3f32.sqrt());
    let step = 1.0 / MARCH_STEPS as f32;
    // the central patch looks straight through the box: the front face at view depth
    // 2 − 0.125, the back face at 2 + 0.25 (the last sample inside is within a step of it)
    let centre = &y[(18 * g + 18) * AUX_OUT..][..AUX_OUT];
    let front = (2.0 - 0.125 - z0) / span;
    let back = (2.0 + 0.25 - z0) / span;
    assert_eq!(centre[0], 1.0, "{centre:?}");
    assert!(
        centre[1] >= front && centre[1] <= front + step,
        "front {centre:?} vs {front}"
    );
    assert!(
        centre[2] <= back && centre[2] >= back - step,
        "back {centre:?} vs {back}"
    );
    // a corner patch sees past the box
    assert_eq!(&y[..AUX_OUT], &[0.0; 3]);
    // the silhouette: covered patches are those whose centre ray meets the box's front face
    // (x, z within ±0.25 at depth 1.875, scaled by 1.875 / 2 at the image plane of the origin)
    // or its sides; it is symmetric left-right and up-down, and holds about the box's
    // projected area in patches
    let cov: Vec<f32> = (0..g * g).map(|t| y[t * AUX_OUT]).collect();
    for r in 0..g {
        for c in 0..g {
            let (a, b) = (cov[r * g + c], cov[r * g + (g - 1 - c)]);
            assert!((a - b).abs() < 1e-6, "left-right ({r}, {c}): {a} vs {b}");
            let b = cov[(g - 1 - r) * g + c];
            assert!((a - b).abs() < 1e-6, "up-down ({r}, {c}): {a} vs {b}");
        }
    }
    // the image plane at depth 2 spans 2·2·tan 20° = 1.456 over 37 patches; the front face
    // (0.5 wide at depth 1.875) projects to 0.5·2/1.875 = 0.533, i.e. 13.6 patches a side
    let side = 0.5 * 2.0 / 1.875 / (2.0 * 2.0 * 20f32.to_radians().tan()) * g as f32;
    let area: f32 = cov.iter().sum();
    assert!(
        (area - side * side).abs() < 0.1 * side * side,
        "covered area {area} patches vs {side}²"
    );
    assert!(patch_targets(&occ[1..], res, g).is_err());
}

/// A tiny Amodal3R flow config with the head (and its per-patch bias) on a VAE of its own.
fn aux_config(name: &str, weight: Option<f64>) -> serde_json::Value {
    let d = common::scratch_dir(name);
    let enc = json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1, "latent_channels": 8,
        "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [4, 8], "use_fp16": true}});
    write_random_checkpoint(&d.join("ckpts/ss_enc"), &enc, 4).unwrap();
    let mut v = json!({
        "flow": {"name": "SparseStructureFlowModelMaskAsCondWeighted",
            "args": {"resolution": 4, "in_channels": 8, "out_channels": 8,
            "model_channels": 32, "cond_channels": 16, "num_blocks": 2, "num_heads": 2, "mlp_ratio": 4,
            "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": true, "use_fp16": true}},
        "image_encoder": {"embed_dim": 16, "depth": 1, "num_heads": 2, "mlp_ratio": 2, "patch_size": 14,
            "num_register_tokens": 4, "img_size": 518},
        "vae_dir": d.to_str().unwrap(), "batch_size": 1, "p_uncond": 0.0
    });
    if let Some(w) = weight {
        v["aux_head"] = json!({ "weight": w, "patch_bias": true });
    }
    v
}

#[test]
fn flow_step_with_the_aux_head_follows_its_gradient() {
    let cfg = TrainConfig::from_json(
        Kind::Flow,
        &aux_config("aux_step", Some(0.5)),
        Path::new("c.json"),
    )
    .unwrap();
    let task = make_task(&cfg).unwrap();
    let mut data = ShapesDataset {
        resolution: 8,
        image_size: 518,
        amodal: true,
    };
    let batch = data.sample(&mut Rng::new(3), 1).unwrap();
    let params = task.init_params(2).unwrap();
    let so = task
        .step(&CpuBackend, &params, &batch, &mut Rng::new(4))
        .unwrap();
    let term = |k: &str| so.terms.iter().find(|(n, _)| n == k).unwrap().1;
    let (mse, aux) = (term("mse"), term("aux"));
    assert!(aux > 0.0, "aux loss {aux}");
    assert!((so.loss - (mse + 0.5 * aux)).abs() < 1e-9 * so.loss);
    // the step's loss (same batch and noise) along a direction in a parameter tensor moves by
    // the gradient the step returns: the head's own, and the image encoder's (flow + head)
    for key in [
        "aux_head/weight",
        "aux_head/bias",
        "aux_head/patch_bias",
        "image_encoder/blocks.0.mlp.fc2.weight",
    ] {
        let x = params.params[key].data.clone();
        let u = Rng::new(7).normals(x.len());
        let f = |v: &[f32]| {
            let mut p = params.clone();
            p.params.get_mut(key).unwrap().data = v.to_vec();
            task.step(&CpuBackend, &p, &batch, &mut Rng::new(4))
                .unwrap()
                .loss
        };
        check_dir(key, f, &x, &u, dot(&so.grads[key], &u), 1e-2);
    }
    // without the head, the image encoder's gradient is the flow's alone: it differs
    let plain = TrainConfig::from_json(
        Kind::Flow,
        &aux_config("aux_step_plain", None),
        Path::new("c.json"),
    )
    .unwrap();
    let plain_task = make_task(&plain).unwrap();
    let mut p0 = params.clone();
    p0.params.retain(|k, _| !k.starts_with("aux_head/"));
    let s0 = plain_task
        .step(&CpuBackend, &p0, &batch, &mut Rng::new(4))
        .unwrap();
    assert!(!s0.grads.contains_key("aux_head/weight"));
    assert_eq!(s0.terms.len(), 1);
    assert!((s0.loss - mse).abs() < 1e-9 * mse, "{} vs {mse}", s0.loss);
    let k = "image_encoder/blocks.0.mlp.fc2.weight";
    assert_ne!(s0.grads[k], so.grads[k]);
    // a state trained without the head gains it fresh on resume; nothing else changes
    let mut state = TrainState::new(p0.clone(), 2, json!({}));
    let added = state.add_missing(&params);
    assert_eq!(
        added,
        vec!["aux_head/bias", "aux_head/patch_bias", "aux_head/weight"]
    );
    assert_eq!(
        params.params["aux_head/patch_bias"].shape,
        vec![1369, AUX_OUT]
    );
    assert_eq!(state.params, params);
    assert!(state.m["aux_head/weight"].iter().all(|&m| m == 0.0));
    assert_eq!(
        state.ema["aux_head/weight"],
        params.params["aux_head/weight"].data
    );
    assert!(state.add_missing(&params).is_empty());
    // validation reports the head's loss
    let m = task.validate(&CpuBackend, &params, &batch, 9).unwrap();
    let va = m.iter().find(|(n, _)| n == "val_aux").unwrap().1;
    assert!(va > 0.0 && va.is_finite(), "{m:?}");
}

#[test]
fn bad_aux_head_configs_are_errors_naming_the_key() {
    for bad in [
        json!({"weight": 0.0}),
        json!({"weight": 1.0, "w": 2}),
        json!({"weight": 1.0, "patch_bias": 1}),
        json!(1.0),
    ] {
        let mut v = aux_config("aux_bad", None);
        v["aux_head"] = bad.clone();
        let e = TrainConfig::from_json(Kind::Flow, &v, Path::new("c.json"))
            .expect_err(&format!("{bad} accepted"))
            .to_string();
        assert!(e.contains("aux_head") && e.contains("c.json"), "{e}");
    }
}
