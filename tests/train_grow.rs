//! Deeper resumes (`contactgen::train::grow`): a tiny Amodal3R flow state trained with 2 flow
//! blocks and a 1-block image encoder, resumed through `train` under a config with 3 and 2,
//! computes the same loss on the same batch and noise as before (the new blocks are the
//! identity), while the zeroed tensors still get gradients; grown without the identity start,
//! the loss differs.

mod common;

use contactgen::ops::CpuBackend;
use contactgen::train::grow::{identity_new_blocks, summarise_keys};
use contactgen::train::optim::TrainState;
use contactgen::train::run::{state_stem, train};
use serde_json::json;
use std::path::Path;

fn config(vae_dir: &Path, flow_blocks: usize, encoder_depth: usize) -> serde_json::Value {
    common::tiny_flow_config(vae_dir, flow_blocks, encoder_depth, 16, 2)
}

#[test]
fn a_deeper_resume_starts_its_new_blocks_as_the_identity() {
    let d = common::scratch_dir("train_grow");
    common::write_tiny_vae(&d);
    let out = d.join("run");
    let shallow = config(&d, 2, 1);
    let deep = config(&d, 3, 2);
    let (scfg, stask) = common::flow_task(&shallow);
    let (dcfg, dtask) = common::flow_task(&deep);
    train(
        &CpuBackend,
        &scfg,
        &stask,
        &mut common::tiny_flow_data(),
        &out,
        false,
        2,
    )
    .unwrap();
    let before = TrainState::load(&state_stem(&out)).unwrap();
    // resumed under the deeper config with no steps left: the state gains the blocks and is saved
    train(
        &CpuBackend,
        &dcfg,
        &dtask,
        &mut common::tiny_flow_data(),
        &out,
        true,
        2,
    )
    .unwrap();
    let after = TrainState::load(&state_stem(&out)).unwrap();
    assert_eq!(after.step, 2);
    for k in before.params.params.keys() {
        assert_eq!(
            before.params.params[k], after.params.params[k],
            "{k} changed"
        );
    }
    let zeroed = [
        "ss_flow/blocks.2.adaLN_modulation.1.weight",
        "ss_flow/blocks.2.adaLN_modulation.1.bias",
        "ss_flow/blocks.2.cross_attn.to_out.weight",
        "ss_flow/blocks.2.cross_attn.to_out.bias",
        "ss_flow/blocks.2.cross_attn_mask.to_out.weight",
        "ss_flow/blocks.2.cross_attn_mask.to_out.bias",
        "image_encoder/blocks.1.ls1.gamma",
        "image_encoder/blocks.1.ls2.gamma",
    ];
    for k in zeroed {
        let p = &after.params.params[k];
        assert!(p.data.iter().all(|&x| x == 0.0), "{k} not zero");
        assert!(
            after.ema[k].iter().all(|&x| x == 0.0),
            "EMA of {k} not zero"
        );
    }
    // every new tensor's Adam bias correction counts from the step it joined at (2), the old
    // ones' from 0, and that is in the saved state
    for k in after.params.params.keys() {
        let want = (!before.params.params.contains_key(k)).then_some(&2);
        assert_eq!(after.born.get(k), want, "{k}: born");
    }
    // the new blocks' other tensors keep a random start
    let qkv = &after.params.params["ss_flow/blocks.2.self_attn.to_qkv.weight"].data;
    assert!(qkv.iter().any(|&x| x != 0.0));

    // the same loss on the same batch and noise, shallow and grown
    let (ls, ld) = common::same_batch_steps(&stask, &before.params, &dtask, &after.params);
    assert!(
        (ls.loss - ld.loss).abs() <= 1e-6 * ls.loss,
        "shallow {} vs grown {}",
        ls.loss,
        ld.loss
    );
    // the zeroed tensors learn: each has a nonzero gradient
    for k in zeroed {
        let g = ld.grads.get(k).unwrap_or_else(|| panic!("no gradient {k}"));
        assert!(g.iter().any(|&x| x != 0.0), "{k}: zero gradient");
    }

    // grown without the identity start (random new blocks), the model computes something else
    let mut plain = before.clone();
    let added = plain.add_missing(&dtask.init_params(dcfg.seed).unwrap());
    assert_eq!(
        added.len(),
        after.params.params.len() - before.params.params.len()
    );
    let (_, lp) = common::same_batch_steps(&stask, &before.params, &dtask, &plain.params);
    assert!(
        (lp.loss - ls.loss).abs() > 1e-3 * ls.loss,
        "random blocks kept the loss: {} vs {}",
        lp.loss,
        ls.loss
    );
    // and the identity start is what makes the difference
    let grown = identity_new_blocks(&mut plain, &added);
    assert_eq!(
        grown,
        vec![
            "ss_flow blocks 2..=2 (zero adaLN modulation and cross-attention outputs)",
            "image_encoder blocks 1..=1 (zero layer scales)"
        ]
    );
    assert_eq!(plain.params, after.params);
    // the resume message names each new block once, with its tensor count
    let flow_block = added
        .iter()
        .filter(|k| k.starts_with("ss_flow/blocks.2."))
        .count();
    let summary = summarise_keys(&added);
    assert!(
        summary.contains(&format!("ss_flow/blocks.2.* ({flow_block})"))
            && summary.contains("image_encoder/blocks.1.* (")
            && !summary.contains("to_qkv"),
        "{summary}"
    );
    assert_eq!(
        summarise_keys(&["aux_head/bias".into(), "aux_head/weight".into()]),
        "aux_head/bias, aux_head/weight"
    );
    // a state whose model had no blocks before is left as drawn
    let mut fresh = TrainState::new(Default::default(), 1, json!({}));
    let added = fresh.add_missing(&dtask.init_params(dcfg.seed).unwrap());
    assert!(identity_new_blocks(&mut fresh, &added).is_empty());
    assert!(
        fresh.params.params["ss_flow/blocks.2.adaLN_modulation.1.weight"]
            .data
            .iter()
            .any(|&x| x != 0.0)
    );
}
