//! Deeper resumes: a state resumed under a config with more blocks (the flow's `num_blocks`, the
//! image encoder's `depth`) gains the new blocks' tensors fresh ([`TrainState::add_missing`]);
//! [`identity_new_blocks`] then zeroes the tensors that make each new block the identity, so the
//! resumed model computes what the shallower one did and training goes on from there instead of
//! from a model disturbed by random blocks.
//!
//! Appended blocks sit after the old ones and before the final norm + output layer, and the
//! residual forms (`src/models/flow.rs`, `src/models/dinov2.rs`) make a block the identity when
//! every branch adds zero:
//! - flow block (TRELLIS `ModulatedTransformerCrossBlock`, Amodal3R's with the mask branch):
//!   `h += gate_msa ⊙ SA(…)`, `h += cross_to_out(CA(…))`, `h += mask_to_out(MA(…))`,
//!   `h += gate_mlp ⊙ MLP(…)`. Zero `adaLN_modulation.1.{weight,bias}` (so all six modulation
//!   vectors, the gates among them, are 0: upstream's own adaLN-zero start) and both cross-attention
//!   `to_out.{weight,bias}`;
//! - DINOv2 block: `x += ls1 ⊙ attn(…)`, `x += ls2 ⊙ mlp(…)`. Zero `ls1.gamma` and `ls2.gamma`.
//!
//! Every zeroed tensor still gets a gradient (a gate's is `Σ dh ⊙ branch`, an output layer's
//! `dhᵀ·input`), so the new blocks start learning at once; their other tensors keep their random
//! start, as upstream's initialisation. The EMA of a zeroed tensor starts at zero as well.

use super::optim::TrainState;
use super::run::{FLOW, IMAGE_ENCODER};

/// The block-local tensor names zeroed in a new block of each model, and the same in words for
/// the resume message.
fn identity_tensors(model: &str) -> (&'static [&'static str], &'static str) {
    match model {
        FLOW => (
            &[
                "adaLN_modulation.1.weight",
                "adaLN_modulation.1.bias",
                "cross_attn.to_out.weight",
                "cross_attn.to_out.bias",
                "cross_attn_mask.to_out.weight",
                "cross_attn_mask.to_out.bias",
            ],
            "zero adaLN modulation and cross-attention outputs",
        ),
        IMAGE_ENCODER => (&["ls1.gamma", "ls2.gamma"], "zero layer scales"),
        _ => (&[], ""),
    }
}

/// `("ss_flow", 5, "adaLN_modulation.1.weight")` from `ss_flow/blocks.5.adaLN_modulation.1.weight`.
fn split_block_key(key: &str) -> Option<(&str, usize, &str)> {
    let (model, rest) = key.split_once('/')?;
    let rest = rest.strip_prefix("blocks.")?;
    let (i, name) = rest.split_once('.')?;
    Some((model, i.parse().ok()?, name))
}

/// Make the blocks that `added` (the keys [`TrainState::add_missing`] just added) brings to a
/// model which already had blocks the identity, as the module doc says. A model whose blocks
/// are all new (none before) is left as drawn. Returns `"<model> blocks lo..=hi (what was
/// zeroed)"` for each model grown, for the resume message.
pub fn identity_new_blocks(state: &mut TrainState, added: &[String]) -> Vec<String> {
    let mut grown = Vec::new();
    for model in [FLOW, IMAGE_ENCODER] {
        let had_blocks =
            state.params.params.keys().any(|k| {
                !added.contains(k) && split_block_key(k).is_some_and(|(m, _, _)| m == model)
            });
        if !had_blocks {
            continue;
        }
        let (zeroed, words) = identity_tensors(model);
        // the lowest and highest new block index, for the message
        let mut span: Option<(usize, usize)> = None;
        for k in added {
            let Some((m, i, name)) = split_block_key(k) else {
                continue;
            };
            if m != model {
                continue;
            }
            span = Some(span.map_or((i, i), |(lo, hi)| (lo.min(i), hi.max(i))));
            if zeroed.contains(&name) {
                if let Some(p) = state.params.params.get_mut(k) {
                    p.data.fill(0.0);
                }
                if let Some(e) = state.ema.get_mut(k) {
                    e.fill(0.0);
                }
            }
        }
        if let Some((lo, hi)) = span {
            grown.push(format!("{model} blocks {lo}..={hi} ({words})"));
        }
    }
    grown
}

/// The keys in `keys` as a short list for a message: the tensors of one block as
/// `"<model>/blocks.N.* (count)"`, other keys as they are, in their first order.
pub fn summarise_keys(keys: &[String]) -> String {
    let mut parts: Vec<(String, usize)> = Vec::new();
    for k in keys {
        let name = match split_block_key(k) {
            Some((m, i, _)) => format!("{m}/blocks.{i}.*"),
            None => k.clone(),
        };
        match parts.iter_mut().find(|(n, _)| *n == name) {
            Some((_, c)) => *c += 1,
            None => parts.push((name, 1)),
        }
    }
    parts
        .iter()
        .map(|(n, c)| {
            if n.ends_with('*') {
                format!("{n} ({c})")
            } else {
                n.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}
