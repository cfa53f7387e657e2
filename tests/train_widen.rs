//! A wider image encoder (`contactgen::train::widen`): a tiny Amodal3R flow state trained with a
//! 16-wide, 2-head encoder and widened to 32 channels and 4 heads computes the same loss (flow and
//! aux head) on the same batch and noise under the wide config, with the split noise on; its two
//! channel copies get different gradients (so they learn apart); its EMA is the exact map of the
//! narrow EMA; a state that is not 16 wide is refused.

mod common;

use contactgen::ops::CpuBackend;
use contactgen::train::optim::TrainState;
use contactgen::train::run::{state_stem, train};
use contactgen::train::widen::widen_image_encoder;
use serde_json::{json, Value};
use std::path::Path;

fn config(vae_dir: &Path, width: usize, heads: usize) -> Value {
    let mut v = common::tiny_flow_config(vae_dir, 2, 2, width, heads);
    v["aux_head"] = json!({"weight": 1.0, "patch_bias": true});
    v
}

#[test]
fn a_widened_encoder_computes_what_the_narrow_one_did() {
    let d = common::scratch_dir("train_widen");
    common::write_tiny_vae(&d);
    let out = d.join("run");
    let (ncfg, ntask) = common::flow_task(&config(&d, 16, 2));
    let (_wcfg, wtask) = common::flow_task(&config(&d, 32, 4));
    train(
        &CpuBackend,
        &ncfg,
        &ntask,
        &mut common::tiny_flow_data(),
        &out,
        false,
        2,
    )
    .unwrap();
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
    let (ln, lw) = common::same_batch_steps(&ntask, &narrow.params, &wtask, &wide.params);
    assert!(
        (ln.loss - lw.loss).abs() <= 1e-5 * ln.loss,
        "narrow {} vs wide {}",
        ln.loss,
        lw.loss
    );
    // the EMA model too (exact map, no noise)
    let (le_n, le_w) =
        common::same_batch_steps(&ntask, &narrow.ema_store(), &wtask, &wide.ema_store());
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
