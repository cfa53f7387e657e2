//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared` beside the clone (or `$CONTACTGEN_SHARED`): upstream fixtures and real meshes.
/// Panics with the fix when it is missing: a test that needs it must not pass silently.
pub fn shared_dir() -> PathBuf {
    let p = match std::env::var_os("CONTACTGEN_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"),
    };
    assert!(
        p.join("fixtures/upstream").is_dir(),
        "shared data not found at {} (set CONTACTGEN_SHARED to the shared/ folder)",
        p.display()
    );
    p
}

pub fn fixture(name: &str) -> PathBuf {
    shared_dir().join("fixtures/upstream").join(name)
}

/// A fresh empty directory under the target dir for a test's outputs.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Normalised error max|a−b| / max|b| and the worst index.
pub fn norm_err(a: &[f32], b: &[f32]) -> (f32, usize) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    let mut worst = (0f32, 0usize);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let d = (x - y).abs();
        if d > worst.0 || d.is_nan() {
            worst = (d, i);
        }
    }
    (worst.0 / scale, worst.1)
}

/// Assert normalised error ≤ tol, printing what, the worst index and both values.
pub fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    let (e, i) = norm_err(a, b);
    assert!(
        e <= tol,
        "{what}: normalised error {e:.3e} > {tol:.1e} at index {i}: got {} expected {}",
        a[i],
        b[i]
    );
}

/// A random 16-wide, 1-block DINOv2-with-registers at 518² saved in the torch-hub layout as
/// `<dir>/dinov2_vitl14_reg.{safetensors,json}` (the image encoder of tiny test model folders).
pub fn write_tiny_dinov2(dir: &std::path::Path, seed: u64) {
    use contactgen::models::dinov2::{Dinov2Config, Dinov2Weights};
    let cfg = Dinov2Config {
        embed_dim: 16,
        depth: 1,
        num_heads: 2,
        mlp_hidden: 32,
        ..Dinov2Config::vitl14_reg()
    };
    Dinov2Weights::random(cfg, seed)
        .save_hub(&dir.join("dinov2_vitl14_reg"))
        .unwrap();
}

/// Every tensor of a safetensors file as a [`contactgen::models::Named`] (f32).
pub fn read(path: &std::path::Path) -> Vec<contactgen::models::Named> {
    let st = contactgen::weights::safetensors::SafeTensors::open(path).unwrap();
    let names: Vec<String> = st.names().map(|s| s.to_string()).collect();
    names
        .into_iter()
        .map(|n| {
            let v = st.tensor(&n).unwrap();
            contactgen::models::Named {
                shape: v.shape.to_vec(),
                data: v.to_f32(),
                name: n,
            }
        })
        .collect()
}

/// Upstream parity of one fixture case: `run_forward` of the checkpoint `model` on
/// `<case>.in.safetensors` against every tensor of `<case>.expected.safetensors` (but `info.*`),
/// within normalised error `tol` (`gtol` for `grad.*`); at least two tensors compared.
pub fn check_case<B: contactgen::Backend>(
    be: &B,
    model: &str,
    case: &str,
    taps: contactgen::models::Taps,
    tol: f32,
    gtol: f32,
) {
    let ck = contactgen::weights::Checkpoint::open(&fixture(model)).unwrap();
    let inputs = read(&fixture(&format!("{case}.in.safetensors")));
    let expected = read(&fixture(&format!("{case}.expected.safetensors")));
    let out = contactgen::models::run_forward(be, &ck, &inputs, &taps).unwrap();
    let mut checked = 0;
    for e in expected.iter().filter(|e| !e.name.starts_with("info.")) {
        let got = out
            .iter()
            .find(|o| o.name == e.name)
            .unwrap_or_else(|| panic!("{case}: output {} missing", e.name));
        assert_eq!(got.shape, e.shape, "{case}: {} shape", e.name);
        let t = if e.name.starts_with("grad.") {
            gtol
        } else {
            tol
        };
        assert_close(
            &format!("{case} [{}] {}", be.name(), e.name),
            &got.data,
            &e.data,
            t,
        );
        checked += 1;
    }
    assert!(checked >= 2, "{case}: compared only {checked} tensors");
}

/// A tiny random stage-1 VAE (8 latent channels) under `<dir>/ckpts/ss_{enc,dec}`, the
/// `"vae_dir"` of [`tiny_flow_config`].
pub fn write_tiny_vae(dir: &std::path::Path) {
    use contactgen::models::random::write_random_checkpoint;
    use serde_json::json;
    let enc = json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1, "latent_channels": 8,
        "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [4, 8], "use_fp16": true}});
    let dec = json!({"name": "SparseStructureDecoder", "args": {"out_channels": 1, "latent_channels": 8,
        "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [8, 4], "use_fp16": true}});
    write_random_checkpoint(&dir.join("ckpts/ss_enc"), &enc, 4).unwrap();
    write_random_checkpoint(&dir.join("ckpts/ss_dec"), &dec, 5).unwrap();
}

/// A tiny Amodal3R flow training config on the VAE of [`write_tiny_vae`]: a 32-wide flow of
/// `flow_blocks` blocks, an image encoder `width` wide with `heads` heads and `depth` blocks
/// (the flow's `cond_channels` = `width`), batch 1, 2 steps, a checkpoint every step.
pub fn tiny_flow_config(
    vae_dir: &std::path::Path,
    flow_blocks: usize,
    depth: usize,
    width: usize,
    heads: usize,
) -> serde_json::Value {
    serde_json::json!({
        "flow": {"name": "SparseStructureFlowModelMaskAsCondWeighted",
            "args": {"resolution": 4, "in_channels": 8, "out_channels": 8,
            "model_channels": 32, "cond_channels": width, "num_blocks": flow_blocks, "num_heads": 2,
            "mlp_ratio": 4, "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": true, "use_fp16": true}},
        "image_encoder": {"embed_dim": width, "depth": depth, "num_heads": heads, "mlp_ratio": 2,
            "patch_size": 14, "num_register_tokens": 4, "img_size": 518},
        "vae_dir": vae_dir.to_str().unwrap(), "batch_size": 1, "lr": 2e-3, "steps": 2,
        "checkpoint_every": 1, "ema_rate": 0.9, "p_uncond": 0.0
    })
}

/// The flow config and task of a config JSON.
pub fn flow_task(
    v: &serde_json::Value,
) -> (contactgen::train::TrainConfig, contactgen::train::run::Task) {
    use contactgen::train::run::{make_task, Kind};
    let cfg =
        contactgen::train::TrainConfig::from_json(Kind::Flow, v, std::path::Path::new("cfg.json"))
            .unwrap();
    let task = make_task(&cfg).unwrap();
    (cfg, task)
}

/// The built-in shapes at 8³ with 518² Amodal3R images (the tiny flow configs' data).
pub fn tiny_flow_data() -> contactgen::train::ShapesDataset {
    contactgen::train::ShapesDataset {
        resolution: 8,
        image_size: 518,
        amodal: true,
    }
}

/// One step of two flow tasks on the same batch of [`tiny_flow_data`] (draw seed 11) with the
/// same noise (seed 12): `(a on pa, b on pb)`, for checks that a reshaped model computes what
/// the original did.
pub fn same_batch_steps(
    a: &contactgen::train::run::Task,
    pa: &contactgen::train::ParamStore,
    b: &contactgen::train::run::Task,
    pb: &contactgen::train::ParamStore,
) -> (
    contactgen::train::run::StepOut,
    contactgen::train::run::StepOut,
) {
    use contactgen::flow::rng::Rng;
    use contactgen::ops::CpuBackend;
    use contactgen::train::Dataset;
    let batch = tiny_flow_data().sample(&mut Rng::new(11), 1).unwrap();
    let la = a.step(&CpuBackend, pa, &batch, &mut Rng::new(12)).unwrap();
    let lb = b.step(&CpuBackend, pb, &batch, &mut Rng::new(12)).unwrap();
    (la, lb)
}
