//! The training machinery: AdamW / clipping / warm-up / EMA against hand-computed values,
//! checkpoint + resume reproducing an uninterrupted run, a few optimiser steps on a fixed batch
//! lowering the loss of tiny VAE and flow models, and the `train` CLI writing checkpoints that
//! the loaders open.

mod common;

use contactgen::flow::rng::Rng;
use contactgen::models::random::write_random_checkpoint;
use contactgen::ops::CpuBackend;
use contactgen::pipeline::ModelDir;
use contactgen::train::optim::{AdamWConfig, TrainState};
use contactgen::train::run::{make_task, train, Kind, Task, TrainConfig};
use contactgen::train::{Dataset, Param, ParamStore, ShapesDataset};
use contactgen::weights::{Checkpoint, FileDType};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

fn vae_config(extra: Value) -> Value {
    let mut v = json!({
        "encoder": {"name": "SparseStructureEncoder", "args": {"in_channels": 1, "latent_channels": 8,
            "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [4, 8], "use_fp16": true}},
        "decoder": {"name": "SparseStructureDecoder", "args": {"out_channels": 1, "latent_channels": 8,
            "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [8, 4], "use_fp16": true}},
        "resolution": 8, "batch_size": 2, "lr": 3e-3, "steps": 4, "checkpoint_every": 2,
        "ema_rate": 0.9, "warmup_steps": 2, "weight_decay": 0.01
    });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    v
}

fn flow_config(amodal: bool, vae_dir: &Path) -> Value {
    json!({
        "flow": {"name": if amodal { "SparseStructureFlowModelMaskAsCondWeighted" } else { "SparseStructureFlowModel" },
            "args": {"resolution": 4, "in_channels": 8, "out_channels": 8,
            "model_channels": 32, "cond_channels": 16, "num_blocks": 2, "num_heads": 2, "mlp_ratio": 4,
            "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": true, "use_fp16": true}},
        "image_encoder": {"embed_dim": 16, "depth": 1, "num_heads": 2, "mlp_ratio": 2, "patch_size": 14,
            "num_register_tokens": 4, "img_size": if amodal { 518 } else { 28 }},
        "vae_dir": vae_dir.to_str().unwrap(), "batch_size": 2, "lr": 2e-3, "steps": 3,
        "checkpoint_every": 2, "ema_rate": 0.9, "p_uncond": 0.0
    })
}

#[test]
fn adamw_step_matches_hand_computation() {
    let mut s = ParamStore::default();
    for (k, decay) in [("m/w", true), ("m/b", false)] {
        s.params.insert(
            k.into(),
            Param {
                shape: vec![2],
                data: vec![1.0, -2.0],
                dtype: FileDType::F32,
                trainable: true,
                decay,
            },
        );
    }
    let opt = AdamWConfig {
        lr: 0.1,
        weight_decay: 0.5,
        warmup_steps: 4,
        grad_clip: Some(1.0),
        ema_rate: 0.9,
        ..AdamWConfig::default()
    };
    let mut st = TrainState::new(s, 0, json!({}));
    let mut g: BTreeMap<String, Vec<f32>> = [
        ("m/w".into(), vec![3.0, 0.0]),
        ("m/b".into(), vec![0.0, 4.0]),
    ]
    .into();
    let norm = st.apply(&opt, &mut g).unwrap();
    assert!((norm - 5.0).abs() < 1e-9);
    // clipped to norm 1: g = (0.6, 0), (0, 0.8); lr at step 0 = 0.1·1/4
    let lr = 0.025f64;
    let adam = |p: f64, g: f64, decay: bool| -> f64 {
        let p = if decay { p * (1.0 - lr * 0.5) } else { p };
        let (m, v) = (0.1 * g, 0.001 * g * g);
        let (mh, vh) = (m / 0.1, v / 0.001);
        p - lr * mh / (vh.sqrt() + 1e-8)
    };
    let w = &st.params.params["m/w"].data;
    let b = &st.params.params["m/b"].data;
    let want_w = [
        adam(1.0, 0.6 * (5.0 / (5.0 + 1e-6)), true),
        adam(-2.0, 0.0, true),
    ];
    let want_b = [adam(1.0, 0.0, false), adam(-2.0, 0.8, false)];
    for (got, want) in w.iter().chain(b).zip(want_w.iter().chain(&want_b)) {
        assert!((*got as f64 - want).abs() < 1e-6, "{got} vs {want}");
    }
    // EMA = 0.9·initial + 0.1·new
    let e = &st.ema["m/w"];
    assert!((e[0] as f64 - (0.9 + 0.1 * w[0] as f64)).abs() < 1e-6);
    assert_eq!(st.step, 1);
    assert!((opt.lr_at(1) - 0.05).abs() < 1e-12 && (opt.lr_at(10) - 0.1).abs() < 1e-12);
    // a gradient for an unknown key is an error, not ignored
    let mut bad: BTreeMap<String, Vec<f32>> = [("m/x".into(), vec![1.0])].into();
    assert!(st.apply(&opt, &mut bad).is_err());
}

/// A tensor added to a resumed state counts its bias correction from the step it joined at:
/// its first update is `lr·g/(|g| + ε)` (one lr per element, as in a fresh run), where the
/// global count (step 24,000: `1 − β^24001 ≈ 1`) would give `lr·0.1·g/√(0.001·g²) ≈ 3.2·lr`; the
/// old tensor keeps the global count; the birth step survives save + load, and a birth after the
/// state's step is refused.
#[test]
fn added_tensors_count_adam_bias_correction_from_their_birth() {
    let param = |v: f32| Param {
        shape: vec![1],
        data: vec![v],
        dtype: FileDType::F32,
        trainable: true,
        decay: false,
    };
    let mut s = ParamStore::default();
    s.params.insert("m/old".into(), param(0.0));
    let mut st = TrainState::new(s, 0, json!({}));
    st.step = 24_000;
    let mut fresh = ParamStore::default();
    fresh.params.insert("m/old".into(), param(5.0));
    fresh.params.insert("m/new".into(), param(0.0));
    assert_eq!(st.add_missing(&fresh), vec!["m/new".to_string()]);
    assert_eq!(st.born.get("m/new"), Some(&24_000));
    assert!(!st.born.contains_key("m/old"));
    let opt = AdamWConfig {
        lr: 0.01,
        grad_clip: None,
        ..AdamWConfig::default()
    };
    let mut g: BTreeMap<String, Vec<f32>> =
        [("m/old".into(), vec![0.5]), ("m/new".into(), vec![0.5])].into();
    st.apply(&opt, &mut g).unwrap();
    let new = st.params.params["m/new"].data[0] as f64;
    assert!(
        (new + 0.01).abs() < 1e-7,
        "new tensor moved {new}, want -0.01"
    );
    // the old tensor: m = 0.05, v = 0.00025, bias corrections 1 − β^24001 (both ≈ 1)
    let (bc1, bc2) = (1.0 - 0.9f64.powi(24_001), 1.0 - 0.999f64.powi(24_001));
    let want_old = -0.01 * (0.05 / bc1) / ((0.00025f64 / bc2).sqrt() + 1e-8);
    let old = st.params.params["m/old"].data[0] as f64;
    // (relative 1e-4: the step runs in f32, where 1 − 0.999 is 1.00005e-3)
    assert!(
        (old - want_old).abs() < 1e-4 * want_old.abs(),
        "{old} vs {want_old}"
    );
    // the same gradient moves the old tensor (global count) about 3.2 times as far as the new one
    assert!(
        old < 3.0 * new,
        "the global count's first step is ~3x lr: old {old}, new {new}"
    );

    let stem = common::scratch_dir("adam_born").join("train_state");
    st.save(&stem).unwrap();
    let back = TrainState::load(&stem).unwrap();
    assert_eq!(back, st);
    // a birth later than the state's step is a clear error naming the tensor
    let jp = stem.with_extension("json");
    let text = std::fs::read_to_string(&jp).unwrap();
    let mut j: Value = serde_json::from_str(&text).unwrap();
    j["params"]["m/new"]["born"] = json!(30_000);
    std::fs::write(&jp, serde_json::to_string(&j).unwrap()).unwrap();
    let err = TrainState::load(&stem).unwrap_err().to_string();
    assert!(err.contains("m/new") && err.contains("born"), "{err}");
}

fn run_vae(dir: &Path, steps: u64, resume: bool) {
    let cfgp = dir.join("cfg.json");
    let v = vae_config(json!({}));
    let cfg = TrainConfig::from_json(Kind::Vae, &v, &cfgp).unwrap();
    let task = make_task(&cfg).unwrap();
    let mut data = ShapesDataset {
        resolution: 8,
        image_size: 0,
        amodal: false,
    };
    train(&CpuBackend, &cfg, &task, &mut data, dir, resume, steps).unwrap();
}

#[test]
fn resumed_run_reproduces_uninterrupted_run() {
    let a = common::scratch_dir("train_resume_a");
    let b = common::scratch_dir("train_resume_b");
    run_vae(&a, 4, false);
    run_vae(&b, 2, false);
    let mid = TrainState::load(&b.join("train_state")).unwrap();
    assert_eq!(mid.step, 2);
    run_vae(&b, 4, true);
    let sa = TrainState::load(&a.join("train_state")).unwrap();
    let sb = TrainState::load(&b.join("train_state")).unwrap();
    assert_eq!(sa.step, 4);
    assert_ne!(mid.params, sa.params, "training changed nothing");
    for (k, p) in &sa.params.params {
        let q = &sb.params.params[k];
        common::assert_close(&format!("param {k}"), &q.data, &p.data, 1e-6);
        common::assert_close(&format!("ema {k}"), &sb.ema[k], &sa.ema[k], 1e-6);
        common::assert_close(&format!("adam_v {k}"), &sb.v[k], &sa.v[k], 1e-6);
    }
    let la = std::fs::read_to_string(a.join("log.jsonl")).unwrap();
    let lb = std::fs::read_to_string(b.join("log.jsonl")).unwrap();
    let losses = |t: &str| -> Vec<f64> {
        t.lines()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()["loss"]
                    .as_f64()
                    .unwrap()
            })
            .collect()
    };
    assert_eq!(losses(&la).len(), 4);
    assert_eq!(losses(&la), losses(&lb));
}

/// Loss on a fixed batch with fixed noise, before and after `n` optimiser steps on it.
fn fixed_batch_losses(
    task: &Task,
    batch_res: usize,
    image: usize,
    amodal: bool,
    n: usize,
    lr: f64,
) -> (f64, f64) {
    let be = CpuBackend;
    let mut data = ShapesDataset {
        resolution: batch_res,
        image_size: image,
        amodal,
    };
    let batch = data.sample(&mut Rng::new(3), 2).unwrap();
    let mut st = TrainState::new(task.init_params(1).unwrap(), 1, json!({}));
    let opt = AdamWConfig {
        lr,
        ema_rate: 0.0,
        ..AdamWConfig::default()
    };
    let first = task
        .step(&be, &st.params, &batch, &mut Rng::new(9))
        .unwrap()
        .loss;
    for _ in 0..n {
        let mut so = task
            .step(&be, &st.params, &batch, &mut Rng::new(9))
            .unwrap();
        st.apply(&opt, &mut so.grads).unwrap();
    }
    let last = task
        .step(&be, &st.params, &batch, &mut Rng::new(9))
        .unwrap()
        .loss;
    (first, last)
}

#[test]
fn optimiser_steps_reduce_the_vae_loss() {
    let v = vae_config(json!({}));
    let cfg = TrainConfig::from_json(Kind::Vae, &v, Path::new("cfg.json")).unwrap();
    let task = make_task(&cfg).unwrap();
    let (first, last) = fixed_batch_losses(&task, 8, 0, false, 8, 1e-2);
    eprintln!("vae fixed-batch loss {first} → {last}");
    assert!(last < 0.9 * first, "vae loss {first} → {last}");
}

fn tiny_vae_dir(name: &str) -> std::path::PathBuf {
    let d = common::scratch_dir(name);
    let v = vae_config(json!({}));
    write_random_checkpoint(&d.join("ckpts/ss_enc"), &v["encoder"], 4).unwrap();
    write_random_checkpoint(&d.join("ckpts/ss_dec"), &v["decoder"], 5).unwrap();
    d
}

#[test]
fn optimiser_steps_reduce_the_flow_loss() {
    let d = tiny_vae_dir("train_flow_decrease");
    let v = flow_config(false, &d);
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let task = make_task(&cfg).unwrap();
    let (first, last) = fixed_batch_losses(&task, 8, 28, false, 8, 3e-3);
    eprintln!("flow fixed-batch loss {first} → {last}");
    assert!(last < 0.9 * first, "flow loss {first} → {last}");
}

/// A tiny Amodal3R flow task on a VAE of its own (`name` names the scratch folder) and a batch
/// of `n` shapes drawn with `seed`.
fn amodal_task_and_batch(name: &str, seed: u64, n: usize) -> (Task, contactgen::train::Batch) {
    let d = tiny_vae_dir(name);
    let v = flow_config(true, &d);
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let task = make_task(&cfg).unwrap();
    let mut data = ShapesDataset {
        resolution: 8,
        image_size: 518,
        amodal: true,
    };
    (task, data.sample(&mut Rng::new(seed), n).unwrap())
}

#[test]
fn amodal_flow_step_trains_the_image_encoder() {
    let (task, batch) = amodal_task_and_batch("train_amodal_step", 3, 1);
    assert_eq!(batch.vis_ratio.len(), 1369);
    assert!(batch.vis_ratio.iter().any(|&r| r > 0.0) && batch.occ_ratio.iter().any(|&r| r > 0.0));
    let params = task.init_params(2).unwrap();
    let so = task
        .step(&CpuBackend, &params, &batch, &mut Rng::new(4))
        .unwrap();
    assert!(so.loss.is_finite() && so.loss > 0.0);
    for k in [
        "ss_flow/blocks.0.cross_attn_mask.to_kv.weight",
        "image_encoder/blocks.0.attn.qkv.weight",
        "image_encoder/patch_embed.proj.weight",
    ] {
        let g = so.grads.get(k).unwrap_or_else(|| panic!("no gradient {k}"));
        assert!(g.iter().any(|&x| x != 0.0), "{k}: all zero");
    }
}

#[test]
fn flow_validation_reports_the_loss_with_and_without_the_condition() {
    let (task, batch) = amodal_task_and_batch("train_amodal_val", 5, 2);
    let params = task.init_params(2).unwrap();
    let m = task.validate(&CpuBackend, &params, &batch, 9).unwrap();
    let get = |k: &str| {
        m.iter()
            .find(|(n, _)| n == k)
            .unwrap_or_else(|| panic!("no {k} in {m:?}"))
            .1
    };
    let (with, without) = (get("val_mse"), get("val_mse_uncond"));
    assert!(with.is_finite() && with > 0.0 && without.is_finite() && without > 0.0);
    // a random model's cross-attention reads the image tokens, so dropping them moves the loss
    assert!(
        with != without,
        "the condition made no difference: {with} vs {without}"
    );
    // per time of the grid, each mean is the mean of its per-t values
    for (mean, prefix) in [(with, "val_mse_t"), (without, "val_mse_uncond_t")] {
        let per: Vec<f64> = m
            .iter()
            .filter(|(n, _)| {
                n.strip_prefix(prefix)
                    .is_some_and(|t| t.parse::<f64>().is_ok())
            })
            .map(|(_, v)| *v)
            .collect();
        assert_eq!(per.len(), 5, "{prefix}: {m:?}");
        let avg = per.iter().sum::<f64>() / per.len() as f64;
        assert!(
            (avg - mean).abs() <= 1e-9 * mean,
            "{prefix}: {avg} vs {mean}"
        );
    }
    // fixed noise: the same numbers again
    assert_eq!(task.validate(&CpuBackend, &params, &batch, 9).unwrap(), m);
}

#[test]
fn train_cli_writes_loadable_checkpoints() {
    let d = common::scratch_dir("train_cli");
    let vc = d.join("vae.json");
    std::fs::write(&vc, vae_config(json!({"steps": 3})).to_string()).unwrap();
    let fc = d.join("flow.json");
    std::fs::write(&fc, flow_config(false, Path::new("vae_out")).to_string()).unwrap();
    let bin = env!("CARGO_BIN_EXE_contactgen");
    let run = |args: &[&str]| {
        let o = std::process::Command::new(bin).args(args).output().unwrap();
        assert!(
            o.status.success(),
            "contactgen {args:?} failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (vo, fo) = (d.join("vae_out"), d.join("flow_out"));
    run(&["train", "vae", "--config", &s(&vc), "--out", &s(&vo)]);
    for m in ["ss_enc", "ss_dec"] {
        Checkpoint::open(&vo.join("ckpts").join(m)).unwrap();
    }
    run(&[
        "train",
        "flow",
        "--config",
        &s(&fc),
        "--out",
        &s(&fo),
        "--steps",
        "2",
    ]);
    let log = std::fs::read_to_string(fo.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    // an occluder colour or a generator frame on data that never make one is refused, naming
    // the file and the key (the export would otherwise claim it in pipeline.json)
    for (key, value) in [
        ("data_occluder_fill", json!([128, 128, 128])),
        ("data_frame", json!("view")),
    ] {
        let mut bad = flow_config(false, Path::new("vae_out"));
        bad[key] = value;
        let bc = d.join(format!("flow_{key}.json"));
        std::fs::write(&bc, bad.to_string()).unwrap();
        let o = std::process::Command::new(bin)
            .args([
                "train",
                "flow",
                "--config",
                &s(&bc),
                "--out",
                &s(&d.join("bad_out")),
            ])
            .args(["--steps", "1"])
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{e}");
        assert!(
            e.contains(&format!("flow_{key}.json")) && e.contains(key) && e.contains("household"),
            "{e}"
        );
        assert!(
            !d.join("bad_out").join("log.jsonl").exists(),
            "{key}: trained anyway"
        );
    }
    run(&[
        "train",
        "flow",
        "--config",
        &s(&fc),
        "--out",
        &s(&fo),
        "--resume",
        "--steps",
        "3",
        "--backend",
        "cpu",
    ]);
    let log = std::fs::read_to_string(fo.join("log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3);
    // the resumed flow run equals an uninterrupted one
    let fo2 = d.join("flow_out2");
    run(&[
        "train",
        "flow",
        "--config",
        &s(&fc),
        "--out",
        &s(&fo2),
        "--steps",
        "3",
    ]);
    let (sa, sb) = (
        TrainState::load(&fo.join("train_state")).unwrap(),
        TrainState::load(&fo2.join("train_state")).unwrap(),
    );
    for (k, p) in &sa.params.params {
        common::assert_close(
            &format!("flow param {k}"),
            &p.data,
            &sb.params.params[k].data,
            1e-6,
        );
    }
    let md = ModelDir::open(&fo).unwrap();
    assert_eq!(md.image_cond_model.as_deref(), Some("image_encoder"));
    assert!(md.encoder.is_some());
    // no "data_frame": the object frame, as in the released pipelines; "frame" is read back
    // and a bad one is refused naming the file
    assert_eq!(md.frame, contactgen::pipeline::GeneratorFrame::Object);
    let pj = fo.join("pipeline.json");
    let orig = std::fs::read_to_string(&pj).unwrap();
    let mut p: serde_json::Value = serde_json::from_str(&orig).unwrap();
    p["args"]["frame"] = json!("view");
    std::fs::write(&pj, p.to_string()).unwrap();
    assert_eq!(
        ModelDir::open(&fo).unwrap().frame,
        contactgen::pipeline::GeneratorFrame::View
    );
    p["args"]["frame"] = json!("sideways");
    std::fs::write(&pj, p.to_string()).unwrap();
    let e = ModelDir::open(&fo)
        .err()
        .expect("a bad frame is refused")
        .to_string();
    assert!(e.contains("pipeline.json") && e.contains("sideways"), "{e}");
    // no "data_occluder_fill": occluded pixels black, as upstream; "occluder_fill" is read
    // back and a bad one is refused naming the file
    assert_eq!(md.occluder_fill, None);
    p["args"]["frame"] = json!("view");
    p["args"]["occluder_fill"] = json!([128, 128, 128]);
    std::fs::write(&pj, p.to_string()).unwrap();
    assert_eq!(ModelDir::open(&fo).unwrap().occluder_fill, Some([128; 3]));
    p["args"]["occluder_fill"] = json!([128, 300, 128]);
    std::fs::write(&pj, p.to_string()).unwrap();
    let e = ModelDir::open(&fo)
        .err()
        .expect("a bad occluder_fill is refused")
        .to_string();
    assert!(
        e.contains("pipeline.json") && e.contains("occluder_fill") && e.contains("300"),
        "{e}"
    );
    std::fs::write(&pj, orig).unwrap();
    let w = contactgen::models::dinov2::Dinov2Weights::open(&fo.join("image_encoder.safetensors"))
        .unwrap();
    assert_eq!(w.config.embed_dim, 16);
    assert!(image::open(fo.join("loss.png")).is_ok());
    // bad usage is an error, not a panic
    let o = std::process::Command::new(bin)
        .args(["train", "vae", "--out", &s(&d.join("x"))])
        .output()
        .unwrap();
    assert!(!o.status.success());
}

#[test]
fn bad_train_configs_are_errors_naming_the_problem() {
    let p = Path::new("cfg.json");
    let e = TrainConfig::from_json(Kind::Vae, &vae_config(json!({"lr_typo": 1})), p).unwrap_err();
    assert!(e.to_string().contains("lr_typo"), "{e}");
    let e = TrainConfig::from_json(Kind::Flow, &vae_config(json!({})), p).unwrap_err();
    assert!(e.to_string().contains("flow"), "{e}");
    let mut v = flow_config(false, Path::new("x"));
    v["image_encoder"]["num_heads"] = json!(0);
    let e = TrainConfig::from_json(Kind::Flow, &v, p).unwrap_err();
    assert!(e.to_string().contains("num_heads"), "{e}");
    let e =
        TrainConfig::from_json(Kind::Vae, &vae_config(json!({"loss_type": "l2"})), p).unwrap_err();
    assert!(e.to_string().contains("loss_type"), "{e}");
    let mut v = flow_config(false, Path::new("x"));
    v["image_pos_init"] = json!("diagonal");
    let e = TrainConfig::from_json(Kind::Flow, &v, p).unwrap_err();
    assert!(e.to_string().contains("image_pos_init"), "{e}");
    for bad in [
        json!({"start": 10, "end": 10}),
        json!({"start": 10}),
        json!({"start": 0, "end": 5, "final": 2.0}),
        json!(3),
    ] {
        let e = TrainConfig::from_json(Kind::Vae, &vae_config(json!({"lr_decay": bad})), p)
            .unwrap_err();
        assert!(e.to_string().contains("lr_decay"), "{bad}: {e}");
    }
}

/// `"lr_decay"`: the rate is the warmed-up one up to `start`, falls linearly to `final` × it at
/// `end` and stays there.
#[test]
fn lr_decay_is_linear_between_its_steps() {
    let p = Path::new("cfg.json");
    let cfg = vae_config(json!({"lr": 0.01, "warmup_steps": 4,
        "lr_decay": {"start": 100, "end": 300, "final": 0.1}}));
    let opt = TrainConfig::from_json(Kind::Vae, &cfg, p).unwrap().opt;
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    assert!(close(opt.lr_at(0), 0.0025), "warm-up still applies");
    assert!(close(opt.lr_at(50), 0.01));
    assert!(close(opt.lr_at(100), 0.01));
    assert!(close(opt.lr_at(200), 0.01 * 0.55));
    assert!(close(opt.lr_at(300), 0.001));
    assert!(close(opt.lr_at(5000), 0.001));
    // without the key: constant after warm-up
    let opt = TrainConfig::from_json(Kind::Vae, &vae_config(json!({"lr": 0.01})), p)
        .unwrap()
        .opt;
    assert!(close(opt.lr_at(100_000), 0.01));
}

/// The view frame's reference camera (TRELLIS camera at yaw −90°, pitch 0, radius 2, fov 40°:
/// the identity view rotation) on a `side × side` grid.
fn reference_camera(side: usize) -> contactgen::render::camera::Camera {
    use contactgen::render::camera::{Camera, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
    Camera::trellis(
        -std::f32::consts::FRAC_PI_2,
        0.0,
        TRELLIS_RADIUS,
        TRELLIS_FOV_DEG,
        side,
        side,
    )
    .unwrap()
}

/// `"image_pos_init": "view"`: the encoder's patch position codes start as the flow's own
/// sinusoidal code of the voxel column each patch sees, so that the code of every voxel column
/// `(i, k)` of the flow grid is most similar to the patch its centre projects into (the reference
/// view of the view frame); the class token keeps its random start and every other weight is the
/// random one. Needs the encoder as wide as the flow.
#[test]
fn view_pos_init_points_each_voxel_column_at_its_patch() {
    let d = tiny_vae_dir("train_pos_init");
    let mut v = flow_config(true, &d);
    v["image_encoder"]["embed_dim"] = json!(32);
    v["flow"]["args"]["cond_channels"] = json!(32);
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let random = make_task(&cfg).unwrap().init_params(7).unwrap();
    v["image_pos_init"] = json!("view");
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let view = make_task(&cfg).unwrap().init_params(7).unwrap();
    let (c, g, res) = (32usize, 37usize, 4usize);
    for (k, p) in &view.params {
        let q = &random.params[k];
        if k == "image_encoder/pos_embed" {
            assert_eq!(p.data[..c], q.data[..c], "class token row");
            assert_ne!(p.data[c..], q.data[c..]);
        } else {
            assert_eq!(p.data, q.data, "{k} differs");
        }
    }
    let pe = &view.params["image_encoder/pos_embed"].data;
    let ape = contactgen::ops::embeddings::abs_pos_embedding(res, c);
    let cam = reference_camera(g);
    for i in 0..res {
        for k in 0..res {
            // voxel (i, 1, k): its centre on the y = 0 plane projects into patch (row, col)
            let centre = |n: usize| (n as f32 + 0.5) / res as f32 - 0.5;
            let px = cam
                .project(glam::Vec3::new(centre(i), 0.0, centre(k)))
                .unwrap();
            let (col, row) = (px.x.floor() as usize, px.y.floor() as usize);
            let q = &ape[(i * res * res + res + k) * c..][..c];
            let best = (0..g * g)
                .max_by(|&a, &b| {
                    let dot = |t: usize| -> f32 {
                        pe[(1 + t) * c..(2 + t) * c]
                            .iter()
                            .zip(q)
                            .map(|(x, y)| x * y)
                            .sum()
                    };
                    dot(a).total_cmp(&dot(b))
                })
                .unwrap();
            let (br, bc) = (best / g, best % g);
            assert!(
                br.abs_diff(row) <= 1 && bc.abs_diff(col) <= 1,
                "voxel column ({i}, {k}) → patch ({br}, {bc}), projects into ({row}, {col})"
            );
        }
    }
    // an encoder narrower than the flow is refused, naming the key
    v["image_encoder"]["embed_dim"] = json!(16);
    v["flow"]["args"]["cond_channels"] = json!(16);
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let Err(e) = make_task(&cfg).unwrap().init_params(7) else {
        panic!("an encoder narrower than the flow must be refused")
    };
    assert!(e.to_string().contains("image_pos_init"), "{e}");
}

/// `"cross_attn_init": "view"`: head 0 of every block's image cross-attention starts with
/// `to_q` and the key rows of `to_kv` selecting the x and z position channels (scaled by
/// `CROSS_ATTN_INIT_SCALE`), so that its logits between a voxel's position code and the patches'
/// view-aligned codes (both layer-normed, as the block and the encoder's final norm see them)
/// peak at the patch the voxel's column projects into; nothing else differs from the
/// `"image_pos_init": "view"` start. Without the view-aligned position codes it is refused.
#[test]
fn view_cross_attn_init_makes_head_0_read_each_voxel_column() {
    use contactgen::train::pos_init::CROSS_ATTN_INIT_SCALE;
    let d = tiny_vae_dir("train_cross_init");
    let mut v = flow_config(true, &d);
    v["image_encoder"]["embed_dim"] = json!(32);
    v["flow"]["args"]["cond_channels"] = json!(32);
    v["image_pos_init"] = json!("view");
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let base = make_task(&cfg).unwrap().init_params(7).unwrap();
    v["cross_attn_init"] = json!("view");
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let init = make_task(&cfg).unwrap().init_params(7).unwrap();
    // model_channels 32, 2 heads: head dim 16, rows 0..16 of to_q and of to_kv (its keys)
    let (c, hd, g, res) = (32usize, 16usize, 37usize, 4usize);
    let mut changed = 0;
    for (k, p) in &init.params {
        let q = &base.params[k];
        let xattn = k.contains(".cross_attn.to_q.") || k.contains(".cross_attn.to_kv.");
        if !xattn {
            assert_eq!(p.data, q.data, "{k} differs");
            continue;
        }
        let width = if k.ends_with("weight") { c } else { 1 };
        assert_eq!(
            p.data[hd * width..],
            q.data[hd * width..],
            "{k}: rows past head 0"
        );
        changed += 1;
    }
    assert_eq!(
        changed,
        2 * 2 * 2,
        "2 blocks × (to_q, to_kv) × (weight, bias)"
    );
    let layer_norm = |x: &[f32]| -> Vec<f32> {
        let n = x.len() as f32;
        let m = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|a| (a - m) * (a - m)).sum::<f32>() / n;
        x.iter().map(|a| (a - m) / (var + 1e-6).sqrt()).collect()
    };
    let proj = |w: &[f32], b: &[f32], x: &[f32]| -> Vec<f32> {
        (0..hd)
            .map(|o| b[o] + (0..c).map(|i| w[o * c + i] * x[i]).sum::<f32>())
            .collect()
    };
    let pe = &init.params["image_encoder/pos_embed"].data;
    let ape = contactgen::ops::embeddings::abs_pos_embedding(res, c);
    let cam = reference_camera(g);
    for blk in 0..2 {
        let get = |n: &str| &init.params[&format!("ss_flow/blocks.{blk}.cross_attn.{n}")].data;
        let keys: Vec<Vec<f32>> = (0..g * g)
            .map(|t| {
                let e = layer_norm(&pe[(1 + t) * c..(2 + t) * c]);
                proj(get("to_kv.weight"), get("to_kv.bias"), &e)
            })
            .collect();
        for i in 0..res {
            for k in 0..res {
                let centre = |n: usize| (n as f32 + 0.5) / res as f32 - 0.5;
                let px = cam
                    .project(glam::Vec3::new(centre(i), 0.0, centre(k)))
                    .unwrap();
                let (col, row) = (px.x.floor() as usize, px.y.floor() as usize);
                let h = layer_norm(&ape[(i * res * res + res + k) * c..][..c]);
                let q = proj(get("to_q.weight"), get("to_q.bias"), &h);
                let logit = |t: usize| -> f32 { keys[t].iter().zip(&q).map(|(a, b)| a * b).sum() };
                let best = (0..g * g)
                    .max_by(|&a, &b| logit(a).total_cmp(&logit(b)))
                    .unwrap();
                let (br, bc) = (best / g, best % g);
                // the best patch's centre lies in this column's cell: nearer to its projected
                // centre than to any other column's (LayerNorm's per-token mean and scale move
                // the peak by up to half a voxel, so ±1 patch as for the raw codes is too tight)
                let at = |i: usize, k: usize| {
                    cam.project(glam::Vec3::new(centre(i), 0.0, centre(k)))
                        .unwrap()
                };
                let d2 = |i: usize, k: usize| {
                    let p = at(i, k);
                    (p.x - bc as f32 - 0.5).powi(2) + (p.y - br as f32 - 0.5).powi(2)
                };
                let nearest = (0..res * res)
                    .min_by(|&a, &b| d2(a / res, a % res).total_cmp(&d2(b / res, b % res)))
                    .unwrap();
                assert_eq!(
                    (nearest / res, nearest % res),
                    (i, k),
                    "block {blk}: voxel column ({i}, {k}) → patch ({br}, {bc}); it projects \
                     into ({row}, {col})"
                );
                // sharp: the best patch's logit (÷ √head dim, as attention scales it) stands
                // well above a patch of the opposite corner
                let far =
                    (if br < g / 2 { g - 1 } else { 0 }) * g + if bc < g / 2 { g - 1 } else { 0 };
                let gap = (logit(best) - logit(far)) / (hd as f32).sqrt();
                assert!(
                    gap > 4.0 * CROSS_ATTN_INIT_SCALE,
                    "block {blk}, column ({i}, {k}): logit gap {gap}"
                );
            }
        }
    }
    // without the view-aligned position codes, and a bad value: errors naming the key
    v["image_pos_init"] = json!("random");
    let cfg = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap();
    let Err(e) = make_task(&cfg).unwrap().init_params(7) else {
        panic!("cross_attn_init without image_pos_init view must be refused")
    };
    assert!(e.to_string().contains("image_pos_init"), "{e}");
    v["cross_attn_init"] = json!("diagonal");
    let e = TrainConfig::from_json(Kind::Flow, &v, Path::new("cfg.json")).unwrap_err();
    assert!(e.to_string().contains("cross_attn_init"), "{e}");
}

/// `train rescale-vae --scale S`: the rewritten VAE files encode every grid to the old
/// posterior scaled by `1/S` (mean / S, logvar − 2 ln S) and decode `z / S` to the old logits of
/// `z`; with S = 4 (a power of two) exactly as far as fp16 storage goes. A missing input is an
/// error naming the file, a bad scale one naming the scale.
#[test]
fn rescaled_vae_is_the_same_vae_with_its_latent_scaled() {
    use contactgen::backend::Backend;
    use contactgen::cli::train_tools::rescale_vae_dir;
    use contactgen::models::{Decoder, Encoder};
    let d = tiny_vae_dir("train_rescale_vae");
    let be = CpuBackend;
    let x: Vec<f32> = (0..2 * 512)
        .map(|i| ((i * 7 + i / 13) % 3 == 0) as u8 as f32)
        .collect();
    let z = Rng::new(3).normals(2 * 8 * 64);
    // the posterior of x and the logits of z / s
    let run = |dir: &Path, s: f32| {
        let enc =
            Encoder::load(&be, &Checkpoint::open(&dir.join("ckpts/ss_enc")).unwrap()).unwrap();
        let dec =
            Decoder::load(&be, &Checkpoint::open(&dir.join("ckpts/ss_dec")).unwrap()).unwrap();
        let (m, lv) = enc
            .forward(&be, &be.upload(&[2, 1, 8, 8, 8], &x).unwrap())
            .unwrap();
        let zs: Vec<f32> = z.iter().map(|a| a / s).collect();
        let zt = be.upload(&[2, 8, 4, 4, 4], &zs).unwrap();
        let logits = be.download(&dec.forward(&be, &zt).unwrap()).unwrap();
        (be.download(&m).unwrap(), be.download(&lv).unwrap(), logits)
    };
    let (m0, lv0, want) = run(&d, 1.0);
    for s in [4.0f32, 3.0] {
        let out = d.join(format!("rescaled-{s}"));
        rescale_vae_dir(&d, s, &out).unwrap();
        let (m1, lv1, got) = run(&out, s);
        // fp16 weights: a scale of 4 is exact, 3 rounds each weight once (2⁻¹¹ relative)
        let tol = if s == 4.0 { 1e-6 } else { 2e-3 };
        let close = |a: f32, b: f32| (a - b).abs() <= tol * (1.0 + b.abs());
        for (a, b) in m1.iter().zip(&m0) {
            assert!(close(*a, b / s), "scale {s}: mean {a} vs {}", b / s);
        }
        for (a, b) in lv1.iter().zip(&lv0) {
            assert!(close(*a, b - 2.0 * s.ln()), "scale {s}: logvar {a} vs {b}");
        }
        for (a, b) in got.iter().zip(&want) {
            assert!(close(*a, *b), "scale {s}: logit {a} vs {b}");
        }
    }
    let e = rescale_vae_dir(&d.join("nowhere"), 4.0, &d.join("x")).unwrap_err();
    assert!(e.to_string().contains("nowhere"), "{e}");
    let e = rescale_vae_dir(&d, -1.0, &d.join("x")).unwrap_err();
    assert!(e.to_string().contains("scale"), "{e}");
}

/// A fresh machine resumes from the committed state files alone: a tiny household-data VAE run
/// stopped after 2 steps, its `train_state.*`, `log.jsonl` and `val.jsonl` copied into an
/// empty folder and resumed there to 4 steps through the CLI, ends with the weights, moments,
/// losses and validation lines of an uninterrupted 4-step run.
#[test]
fn household_run_resumes_from_its_state_files_alone() {
    let bin = env!("CARGO_BIN_EXE_contactgen");
    let root = common::scratch_dir("train_resume_files");
    let mut v = vae_config(json!({"data": "household", "val_every": 2, "val_samples": 2}));
    v["steps"] = json!(4);
    let cfg = root.join("cfg.json");
    std::fs::write(&cfg, v.to_string()).unwrap();
    let run = |out: &Path, steps: u64, resume: bool| {
        let mut c = std::process::Command::new(bin);
        c.args(["train", "vae", "--config", cfg.to_str().unwrap(), "--out"])
            .arg(out)
            .args(["--steps", &steps.to_string()]);
        if resume {
            c.arg("--resume");
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (a, b, c) = (root.join("a"), root.join("b"), root.join("c"));
    run(&a, 4, false);
    run(&b, 2, false);
    std::fs::create_dir_all(&c).unwrap();
    for f in [
        "train_state.json",
        "train_state.safetensors",
        "log.jsonl",
        "val.jsonl",
    ] {
        std::fs::copy(b.join(f), c.join(f)).unwrap();
    }
    run(&c, 4, true);
    let sa = TrainState::load(&a.join("train_state")).unwrap();
    let sc = TrainState::load(&c.join("train_state")).unwrap();
    assert_eq!((sa.step, sc.step), (4, 4));
    for (k, p) in &sa.params.params {
        common::assert_close(
            &format!("param {k}"),
            &sc.params.params[k].data,
            &p.data,
            1e-6,
        );
        common::assert_close(&format!("adam_m {k}"), &sc.m[k], &sa.m[k], 1e-6);
    }
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    let keep = |t: String, key: &str| -> Vec<f64> {
        t.lines()
            .map(|l| {
                serde_json::from_str::<Value>(l).unwrap()[key]
                    .as_f64()
                    .unwrap()
            })
            .collect()
    };
    assert_eq!(
        keep(read(&a, "log.jsonl"), "loss"),
        keep(read(&c, "log.jsonl"), "loss")
    );
    let (va, vc) = (
        keep(read(&a, "val.jsonl"), "val_iou"),
        keep(read(&c, "val.jsonl"), "val_iou"),
    );
    assert_eq!(va.len(), 2, "validation after steps 2 and 4");
    assert_eq!(va, vc);
}

/// `train ship`: the flow run's folder (weights, image encoder, its pipeline.json) replaces the
/// shipped one, but what was tuned for the shipped folder stays: its `contact_guidance` block
/// and its sampler's `params` (a training run writes the released cfg 7.5), and its
/// `background_carving` block when the new model is a view-frame one. A VAE that is not
/// the one the flow was trained on is refused, naming both files, before anything is copied.
#[test]
fn ship_keeps_the_tuned_sampler_and_guidance_settings() {
    use contactgen::cli::train_tools::ship;
    let d = common::scratch_dir("train_ship");
    let (vae, flow, out) = (d.join("vae"), d.join("flow"), d.join("out"));
    for dir in [&vae, &flow, &out] {
        std::fs::create_dir_all(dir.join("ckpts")).unwrap();
    }
    let put = |p: std::path::PathBuf, text: &str| std::fs::write(p, text).unwrap();
    for m in ["ss_flow", "ss_enc", "ss_dec"] {
        for e in ["json", "safetensors"] {
            put(flow.join(format!("ckpts/{m}.{e}")), &format!("new {m}.{e}"));
            put(out.join(format!("ckpts/{m}.{e}")), &format!("old {m}.{e}"));
        }
    }
    for e in ["json", "safetensors"] {
        put(flow.join(format!("image_encoder.{e}")), "new encoder");
    }
    let pipeline = |cfg: f64, frame: &str, extra: Value| {
        let mut p = json!({"name": "Amodal3RImageTo3DPipeline", "args": {
            "frame": frame,
            "sparse_structure_sampler": {"name": "FlowEulerGuidanceIntervalSampler",
                "args": {"sigma_min": 1e-5},
                "params": {"steps": 12, "cfg_strength": cfg, "cfg_interval": [0.5, 1.0],
                           "rescale_t": 3.0}}}});
        if let Value::Object(m) = extra {
            for (k, v) in m {
                p["args"][k] = v;
            }
        }
        p.to_string()
    };
    put(
        flow.join("pipeline.json"),
        &pipeline(7.5, "view", json!({"occluder_fill": [128, 128, 128]})),
    );
    let guidance = json!({"fine_radius": 5, "lambda": {"feature": [300.0, 300.0, 300.0]}});
    put(
        out.join("pipeline.json"),
        &pipeline(
            1.0,
            "unit",
            json!({"contact_guidance": guidance, "background_carving": {"margin": 1}}),
        ),
    );
    // a VAE the flow was not trained on: refused, nothing copied
    put(vae.join("ckpts/ss_enc.safetensors"), "other encoder");
    let e = ship(&vae, &flow, &out).unwrap_err().to_string();
    let names = |p: std::path::PathBuf| e.contains(&p.display().to_string());
    assert!(
        names(vae.join("ckpts/ss_enc.safetensors")) && names(flow.join("ckpts/ss_enc.safetensors")),
        "{e}"
    );
    let read = |p: std::path::PathBuf| std::fs::read_to_string(p).unwrap();
    assert_eq!(
        read(out.join("ckpts/ss_flow.safetensors")),
        "old ss_flow.safetensors"
    );
    put(
        vae.join("ckpts/ss_enc.safetensors"),
        "new ss_enc.safetensors",
    );
    ship(&vae, &flow, &out).unwrap();
    for m in ["ss_flow", "ss_enc", "ss_dec"] {
        assert_eq!(
            read(out.join(format!("ckpts/{m}.json"))),
            format!("new {m}.json")
        );
    }
    assert_eq!(read(out.join("image_encoder.safetensors")), "new encoder");
    let p: Value = serde_json::from_str(&read(out.join("pipeline.json"))).unwrap();
    let params = &p["args"]["sparse_structure_sampler"]["params"];
    assert_eq!(params["cfg_strength"], 1.0, "{p}");
    assert_eq!(p["args"]["contact_guidance"], guidance, "{p}");
    // everything else is the flow run's: its frame and the colour of its occluded pixels
    assert_eq!(p["args"]["frame"], "view", "{p}");
    assert_eq!(p["args"]["occluder_fill"], json!([128, 128, 128]), "{p}");
    assert_eq!(p["args"]["background_carving"], json!({"margin": 1}), "{p}");
    // an object-frame model does not take it (carving needs the view frame)
    put(
        flow.join("pipeline.json"),
        &pipeline(7.5, "object", json!({})),
    );
    ship(&vae, &flow, &out).unwrap();
    let p: Value = serde_json::from_str(&read(out.join("pipeline.json"))).unwrap();
    assert!(p["args"].get("background_carving").is_none(), "{p}");
}

#[test]
fn recon_summary_averages_the_unguided_rows_and_names_the_cfg() {
    let d = common::scratch_dir("recon_summary");
    let p = d.join("results.json");
    let row = |method: &str, cd: Value| {
        json!({"method": method, "condition": "visible", "cd_l1": cd, "f_005": 0.5,
               "contact_mean": 0.1})
    };
    let results = json!({
        "protocol": {"cfg_strength": 0.0},
        "rows": [row("none", json!(0.1)), row("none", json!(0.3)), row("feature", json!(9.0)),
                 row("none", Value::Null)],
    });
    std::fs::write(&p, results.to_string()).unwrap();
    let s = contactgen::cli::train_tools::recon_summary(&p, 750).unwrap();
    assert_eq!(s["step"], 750);
    assert_eq!(s["cfg"], 0.0);
    assert!((s["cd_l1"].as_f64().unwrap() - 0.2).abs() < 1e-12, "{s}");
    assert_eq!(
        (s["scored"].as_u64(), s["failed"].as_u64()),
        (Some(2), Some(1))
    );
    // results that do not say their CFG strength give null, not a made-up number
    std::fs::write(&p, json!({"rows": []}).to_string()).unwrap();
    let s = contactgen::cli::train_tools::recon_summary(&p, 1).unwrap();
    assert!(s["cfg"].is_null() && s["cd_l1"].is_null(), "{s}");
}
