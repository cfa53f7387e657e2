//! A wider image encoder (`contactgen::train::widen`): a tiny Amodal3R flow state trained with a
//! 16-wide, 2-head encoder and widened to 32 channels and 4 heads computes the same loss (flow and
//! aux head) on the same batch and noise under the wide config, with the split noise on; its two
//! channel copies get different gradients (so they learn apart); its EMA is the exact map of the
//! narrow EMA; a state that is not 16 wide is refused.

mod common;

use contactgen::flow::rng::Rng;
use contactgen::models::random::write_random_checkpoint;
use contactgen::ops::CpuBackend;
use contactgen::train::optim::TrainState;
use contactgen::train::run::{make_task, state_stem, train, Kind, Task, TrainConfig};
use contactgen::train::widen::widen_image_encoder;
use contactgen::train::{Dataset, ShapesDataset};
use serde_json::{json, Value};
use std::path::Path;

fn config(vae_dir: &Path, width: usize, heads: usize) -> Value {
    json!({
        "flow": {"name": "SparseStructureFlowModelMaskAsCondWeighted",
            "args": {"resolution": 4, "in_channels": 8, "out_channels": 8,
            "model_channels": 32, "cond_channels": width, "num_blocks": 2, "num_heads": 2,
            "mlp_ratio": 4, "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": true, "use_fp16": true}},
        "image_encoder": {"embed_dim": width, "depth": 2, "num_heads": heads, "mlp_ratio": 2,
            "patch_size": 14, "num_register_tokens": 4, "img_size": 518},
        "aux_head": {"weight": 1.0, "patch_bias": true},
        "vae_dir": vae_dir.to_str().unwrap(), "batch_size": 1, "lr": 2e-3, "steps": 2,
        "checkpoint_every": 1, "ema_rate": 0.9, "p_uncond": 0.0
    })
}

fn task_of(v: &Value) -> (TrainConfig, Task) {
    let cfg = TrainConfig::from_json(Kind::Flow, v, Path::new("cfg.json")).unwrap();
    let task = make_task(&cfg).unwrap();
    (cfg, task)
}

fn data() -> ShapesDataset {
    ShapesDataset {
        resolution: 8,
        image_size: 518,
        amodal: true,
    }
}

#[test]
fn a_widened_encoder_computes_what_the_narrow_one_did() {
    let d = common::scratch_dir("train_widen");
    let enc = json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1, "latent_channels": 8,
        "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [4, 8], "use_fp16": true}});
    let dec = json!({"name": "SparseStructureDecoder", "args": {"out_channels": 1, "latent_channels": 8,
        "num_res_blocks": 1, "num_res_blocks_middle": 1, "channels": [8, 4], "use_fp16": true}});
    write_random_checkpoint(&d.join("ckpts/ss_enc"), &enc, 4).unwrap();
    write_random_checkpoint(&d.join("ckpts/ss_dec"), &dec, 5).unwrap();
    let out = d.join("run");
    let (ncfg, ntask) = task_of(&config(&d, 16, 2));
    let (_wcfg, wtask) = task_of(&config(&d, 32, 4));
    train(&CpuBackend, &ncfg, &ntask, &mut data(), &out, false, 2).unwrap();
    let narrow = TrainState::load(&state_stem(&out)).unwrap();

    let mut wide = narrow.clone();
    let keys = widen_image_encoder(&mut wide, 16, 0.1, 7).unwrap();
    assert!(keys.contains(&"aux_head/weight".to_string()));
    assert!(keys.contains(&"ss_flow/blocks.1.cross_attn_mask.to_kv.weight".to_string()));
    assert_eq!(
        wide.params.params["image_encoder/blocks.1.attn.qkv.weight"].shape,
        vec![96, 32]
    );
    assert_eq!(wide.params.params["image_encoder/pos_embed"].shape[2], 32);
    for k in &keys {
        assert_eq!(wide.born.get(k), Some(&2), "{k}: born");
        assert!(wide.m[k].iter().all(|&x| x == 0.0), "{k}: moments kept");
        assert_eq!(wide.params.params[k].data.len(), wide.ema[k].len(), "{k}");
    }
    // untouched tensors keep their values and moments
    let k = "ss_flow/blocks.0.self_attn.to_qkv.weight";
    assert_eq!(wide.params.params[k], narrow.params.params[k]);
    assert_eq!(wide.m[k], narrow.m[k]);

    // the same loss on the same batch and noise, narrow and wide (the split noise cancels)
    let batch = data().sample(&mut Rng::new(11), 1).unwrap();
    let ln = ntask
        .step(&CpuBackend, &narrow.params, &batch, &mut Rng::new(12))
        .unwrap();
    let lw = wtask
        .step(&CpuBackend, &wide.params, &batch, &mut Rng::new(12))
        .unwrap();
    assert!(
        (ln.loss - lw.loss).abs() <= 1e-5 * ln.loss,
        "narrow {} vs wide {}",
        ln.loss,
        lw.loss
    );
    // the EMA model too (exact map, no noise)
    let le_n = ntask
        .step(&CpuBackend, &narrow.ema_store(), &batch, &mut Rng::new(12))
        .unwrap();
    let le_w = wtask
        .step(&CpuBackend, &wide.ema_store(), &batch, &mut Rng::new(12))
        .unwrap();
    assert!(
        (le_n.loss - le_w.loss).abs() <= 1e-5 * le_n.loss,
        "EMA narrow {} vs wide {}",
        le_n.loss,
        le_w.loss
    );
    // the two copies of the encoder's channels learn apart: the first block's fc2 rows of copy 0
    // (output channels 0..16) and copy 1 (16..32) get different gradients
    let g = &lw.grads["image_encoder/blocks.0.mlp.fc2.weight"];
    let cols = g.len() / 32;
    let (c0, c1) = g.split_at(16 * cols);
    let diff: f32 = c0.iter().zip(c1).map(|(a, b)| (a - b).abs()).sum();
    let size: f32 = c0.iter().map(|a| a.abs()).sum();
    assert!(
        diff > 1e-3 * size,
        "copies' gradients equal: {diff} vs {size}"
    );

    // refused: a state of another width (the widened one again), before changing anything
    let before = wide.clone();
    let e = widen_image_encoder(&mut wide, 16, 0.1, 7).unwrap_err();
    assert!(
        e.to_string().contains("expected a 16-channel encoder"),
        "{e}"
    );
    assert_eq!(wide, before);
}
