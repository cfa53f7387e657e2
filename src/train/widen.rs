//! A wider image encoder for a flow training state (`contactgen train widen-encoder`): the
//! encoder's width `C` (DINOv2 `embed_dim`) becomes `2C` with twice the heads (the same head
//! size), and the flow's condition width (`cond_channels`) follows, so that the widened model
//! computes exactly what the narrow one did and training goes on from there.
//!
//! **The map.** Every activation of the encoder becomes two copies side by side, channel
//! `a·C + c` of the wide model = channel `c` of the narrow one (copy `a` ∈ {0, 1}):
//! - per-channel tensors (`patch_embed.proj` rows and bias, `cls_token`, `register_tokens`,
//!   `mask_token`, `pos_embed`, the LayerNorms' weights and biases, `ls1` / `ls2`, the output
//!   biases) are repeated: `t' = [t, t]` along the channel axis. A LayerNorm over `[x, x]` has the
//!   mean and variance of `x`, so it gives `[LN x, LN x]`; so does the condition's non-affine
//!   LayerNorm of `x_prenorm`, and the Amodal3R mask tokens (one ratio repeated over every
//!   channel) are copies at any width;
//! - a linear `y = W·x + b` whose input is such a pair (`qkv`, `proj`, `fc1`, `fc2`, the aux
//!   head's weight, and the flow's `cross_attn.to_kv` / `cross_attn_mask.to_kv`, which read the
//!   condition) takes `W'_{a,b} = W/2 + (−1)^b·E_a` for output copy `a` and input copy `b`: on
//!   `[x, x]` the two halves sum to `W·x` whatever `E_a`, so the map is exact, while `E_0 ≠ E_1`
//!   makes the copies' gradients differ and the two halves learn apart (with `E = 0` they would
//!   stay equal forever). `E_a` is normal with std `noise · std(W)`;
//! - `qkv`'s output is `[q | k | v]`, each section repeated on its own (`q' = [q, q]`), so with
//!   `2H` heads of the same size head `h + a·H` of the wide model is head `h` of the narrow one,
//!   and the attention output is the pair `[o, o]` that `proj` reads;
//! - `fc1`'s hidden units are repeated (`4C → 8C`) and `fc2` reads them as a pair; GELU acts per
//!   unit. Outputs that are not encoder channels (the aux head's 3 values, the flow's keys and
//!   values) are not repeated.
//!
//! The EMA weights take the same map with `E = 0` (exactly the narrow EMA model). The widened
//! tensors start fresh Adam moments, their bias correction counting from the present step
//! ([`TrainState::born`]); every other tensor keeps its moments.

use super::optim::TrainState;
use super::run::{FLOW, IMAGE_ENCODER};
use crate::flow::rng::Rng;
use crate::{Error, Result};

/// How one tensor widens (module docs): `sections` output sections each repeated (0 = the
/// output is not repeated), `split` = the input (last axis) is a pair read with `W/2 ± E`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    /// `[.., C] → [.., 2C]`: repeat along the last axis.
    RepeatLast,
    /// `[S·C, ..] → [2·S·C, ..]`: the first axis in `S` sections, each repeated (`S = 1`: the
    /// patch-embed weight, 1-D vectors; 3: qkv's bias).
    Repeat(usize),
    /// A 2-D weight `[out, in]`: output sections repeated (0 = not), input split.
    Linear { sections: usize },
}

/// The rule of an image-encoder tensor (name after `image_encoder/`), of the aux head's, or of a
/// flow tensor that reads the condition; `None` = not touched.
fn rule(model: &str, name: &str) -> Option<Rule> {
    let block = name
        .strip_prefix("blocks.")
        .and_then(|r| r.split_once('.'))
        .map(|(_, n)| n);
    match model {
        IMAGE_ENCODER => Some(match (block, name) {
            (
                None,
                "patch_embed.proj.weight" | "patch_embed.proj.bias" | "norm.weight" | "norm.bias",
            ) => Rule::Repeat(1),
            (None, "cls_token" | "register_tokens" | "mask_token" | "pos_embed") => {
                Rule::RepeatLast
            }
            (Some("attn.qkv.weight"), _) => Rule::Linear { sections: 3 },
            (Some("attn.qkv.bias"), _) => Rule::Repeat(3),
            (Some("attn.proj.weight" | "mlp.fc1.weight" | "mlp.fc2.weight"), _) => {
                Rule::Linear { sections: 1 }
            }
            (
                Some(
                    "attn.proj.bias" | "mlp.fc1.bias" | "mlp.fc2.bias" | "ls1.gamma" | "ls2.gamma"
                    | "norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias",
                ),
                _,
            ) => Rule::Repeat(1),
            // an unknown encoder tensor: refused by the caller, never left narrow
            _ => return None,
        }),
        "aux_head" if name == "weight" => Some(Rule::Linear { sections: 0 }),
        FLOW if matches!(
            block,
            Some("cross_attn.to_kv.weight" | "cross_attn_mask.to_kv.weight")
        ) =>
        {
            Some(Rule::Linear { sections: 0 })
        }
        _ => None,
    }
}

/// Apply `rule` to `data` of `shape`; `noise` = `Some((rng, rel))` for the split's `E`.
fn widen_tensor(
    data: &[f32],
    shape: &[usize],
    rule: Rule,
    noise: Option<(&mut Rng, f32)>,
) -> (Vec<f32>, Vec<usize>) {
    match rule {
        Rule::RepeatLast => {
            let c = *shape.last().expect("non-scalar");
            let mut out = Vec::with_capacity(2 * data.len());
            for row in data.chunks(c) {
                out.extend_from_slice(row);
                out.extend_from_slice(row);
            }
            let mut s = shape.to_vec();
            *s.last_mut().expect("non-scalar") *= 2;
            (out, s)
        }
        Rule::Repeat(k) => {
            let mut out = Vec::with_capacity(2 * data.len());
            for sec in data.chunks(data.len() / k) {
                out.extend_from_slice(sec);
                out.extend_from_slice(sec);
            }
            let mut s = shape.to_vec();
            s[0] *= 2;
            (out, s)
        }
        Rule::Linear { sections } => {
            let (rows, cols) = (shape[0], shape[1]);
            let std = {
                let n = data.len() as f64;
                let mean = data.iter().map(|&x| x as f64).sum::<f64>() / n;
                (data.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n).sqrt()
            };
            let copies = if sections == 0 { 1 } else { 2 };
            let per = rows.checked_div(sections).unwrap_or(rows);
            let mut noise = noise;
            let mut out = Vec::with_capacity(2 * copies * data.len());
            for sec in 0..sections.max(1) {
                for _a in 0..copies {
                    for r in sec * per..(sec + 1) * per {
                        let w = &data[r * cols..(r + 1) * cols];
                        let e: Vec<f32> = match noise.as_mut() {
                            Some((rng, rel)) => (0..cols)
                                .map(|_| (rng.normal() * std) as f32 * *rel)
                                .collect(),
                            None => vec![0.0; cols],
                        };
                        out.extend(w.iter().zip(&e).map(|(&x, &e)| 0.5 * x + e));
                        out.extend(w.iter().zip(&e).map(|(&x, &e)| 0.5 * x - e));
                    }
                }
            }
            (out, vec![copies * rows, 2 * cols])
        }
    }
}

/// Widen the image encoder of `state` from `width` to `2·width` channels (module docs), `noise`
/// the relative std of the split's `E`, `seed` its RNG. Errors (before changing anything) when
/// the state's encoder is not `width` wide or holds a tensor the map does not know. Returns the
/// widened keys.
pub fn widen_image_encoder(
    state: &mut TrainState,
    width: usize,
    noise: f32,
    seed: u64,
) -> Result<Vec<String>> {
    let mut plan = Vec::new();
    for (k, p) in &state.params.params {
        let Some((model, name)) = k.split_once('/') else {
            continue;
        };
        let r = rule(model, name);
        if model == IMAGE_ENCODER && r.is_none() {
            return Err(Error::invalid(format!(
                "widen-encoder: no rule for the encoder tensor {k} {:?}",
                p.shape
            )));
        }
        let Some(r) = r else { continue };
        // the encoder's width shows in its final norm; what reads the condition must match
        let ok = if model == IMAGE_ENCODER {
            name != "norm.weight" || p.shape == [width]
        } else {
            p.shape.len() == 2 && p.shape[1] == width
        };
        if !ok {
            return Err(Error::invalid(format!(
                "widen-encoder: {k} has shape {:?}, expected a {width}-channel encoder's \
                 (already widened, or another width?)",
                p.shape
            )));
        }
        plan.push((k.clone(), r));
    }
    if !state
        .params
        .params
        .contains_key(&format!("{IMAGE_ENCODER}/norm.weight"))
    {
        return Err(Error::invalid(
            "widen-encoder: the state has no image encoder (no image_encoder/norm.weight)",
        ));
    }
    let mut rng = Rng::new(seed);
    let mut keys = Vec::new();
    for (k, r) in plan {
        let p = state.params.params.get_mut(&k).expect("planned");
        let (d, s) = widen_tensor(&p.data, &p.shape, r, Some((&mut rng, noise)));
        if let Some(e) = state.ema.get_mut(&k) {
            *e = widen_tensor(e, &p.shape, r, None).0;
        }
        p.data = d;
        p.shape = s;
        let n = p.data.len();
        if p.trainable {
            state.m.insert(k.clone(), vec![0.0; n]);
            state.v.insert(k.clone(), vec![0.0; n]);
            if state.step > 0 {
                state.born.insert(k.clone(), state.step);
            }
        }
        keys.push(k);
    }
    Ok(keys)
}
