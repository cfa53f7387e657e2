//! The stage-1 models, written once against [`crate::Backend`]: the flow DiTs (TRELLIS and
//! Amodal3R, [`flow`]), the sparse-structure VAE encoder and decoder ([`vae`]).
//!
//! [`run_forward`] is the library side of `contactgen forward`: it runs any stage-1 checkpoint on
//! named inputs and returns named outputs, including input gradients for `grad_seed.<name>`
//! inputs (the contract is in the module doc of [`run_forward`]).

pub mod dinov2;
pub mod flow;
pub mod random;
pub mod slat_flow;
pub mod slat_mesh_decoder;
pub mod vae;

use crate::backend::{Backend, TensorInfo};
use crate::weights::config::ModelConfig;
use crate::weights::Checkpoint;
use crate::{Error, Result};
use std::collections::BTreeMap;

pub use flow::FlowModel;
pub use vae::{Decoder, Encoder};

/// Parameter gradients under their checkpoint keys (f32 tensors of the parameter's shape).
pub type ParamGrads<B> = BTreeMap<String, <B as Backend>::Tensor>;

/// Add `g` to the gradient stored under `name` (reshaped to the existing one's shape when both
/// hold the same number of elements), or store it.
pub fn accumulate<B: Backend>(
    be: &B,
    grads: &mut ParamGrads<B>,
    name: &str,
    g: B::Tensor,
) -> Result<()> {
    match grads.remove(name) {
        Some(old) => {
            let g = if g.shape() == old.shape() {
                g
            } else {
                be.reshape(&g, old.shape())?
            };
            let sum = be.add(&old, &g)?;
            grads.insert(name.to_string(), sum);
        }
        None => {
            grads.insert(name.to_string(), g);
        }
    }
    Ok(())
}

/// A named host tensor (f32), as read from or written to a safetensors file.
#[derive(Clone, Debug, PartialEq)]
pub struct Named {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Which block outputs `forward` returns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Taps {
    None,
    All,
    Blocks(Vec<usize>),
}

impl Taps {
    /// Parse `all` or a comma-separated list of block indices.
    pub fn parse(s: &str) -> Result<Taps> {
        if s == "all" {
            return Ok(Taps::All);
        }
        let mut v = Vec::new();
        for p in s.split(',').filter(|p| !p.trim().is_empty()) {
            v.push(p.trim().parse::<usize>().map_err(|_| {
                Error::usage(format!(
                    "--taps: {p:?} is not a block index (use all or I,J,..)"
                ))
            })?);
        }
        Ok(Taps::Blocks(v))
    }
}

impl Taps {
    /// The tapped block indices of a model with `blocks` blocks (an index beyond them is an error).
    pub fn indices(&self, blocks: usize) -> Result<Vec<usize>> {
        let v: Vec<usize> = match self {
            Taps::None => vec![],
            Taps::All => (0..blocks).collect(),
            Taps::Blocks(v) => v.clone(),
        };
        if let Some(b) = v.iter().find(|&&b| b >= blocks) {
            return Err(Error::usage(format!(
                "--taps: block {b} does not exist (the model has {blocks})"
            )));
        }
        Ok(v)
    }
}

/// The named input `name`, or an error naming it and the inputs that are there.
pub(crate) fn take<'a>(
    inputs: &BTreeMap<&str, &'a Named>,
    name: &str,
    ctx: &str,
) -> Result<&'a Named> {
    inputs.get(name).copied().ok_or_else(|| {
        Error::invalid(format!(
            "{ctx}: input `{name}` is missing (have: {})",
            inputs.keys().copied().collect::<Vec<_>>().join(", ")
        ))
    })
}

/// Run one checkpoint on named inputs (the `contactgen forward` contract):
/// - flow models: `x [B,Cin,R,R,R]`, `t [B]` (already ×1000), `cond [B,N,C]` → `v`, and
///   `block_out.{i}` `[B,R³,C]` for the tapped blocks;
/// - decoder: `z` → `logits`; encoder: `occupancy [B,1,R,R,R]` → `mean`, `logvar`;
/// - every input `grad_seed.<name>` (`<name>` an output or a tap) adds `grad.x` / `grad.z` =
///   ∂/∂input of Σ ⟨grad_seed.<name>, <name>⟩ (flow models and the decoder).
///
/// Unknown input names are an error (a typo must not be silently ignored).
pub fn run_forward<B: Backend>(
    be: &B,
    ck: &Checkpoint,
    inputs: &[Named],
    taps: &Taps,
) -> Result<Vec<Named>> {
    let map: BTreeMap<&str, &Named> = inputs.iter().map(|n| (n.name.as_str(), n)).collect();
    let seeds: Vec<(&str, &Named)> = map
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("grad_seed.").map(|n| (n, *v)))
        .collect();
    let up = |n: &Named| be.upload(&n.shape, &n.data);
    let mut out = Vec::new();
    let mut push = |name: String, t: &B::Tensor| -> Result<()> {
        out.push(Named {
            name,
            shape: t.shape().to_vec(),
            data: be.download(t)?,
        });
        Ok(())
    };
    let allowed: &[&str] = match &ck.config {
        ModelConfig::Flow(_) => &["x", "t", "cond"],
        ModelConfig::Decoder(_) => &["z"],
        ModelConfig::Encoder(_) => &["occupancy"],
    };
    for k in map.keys() {
        if !k.starts_with("grad_seed.") && !allowed.contains(k) {
            return Err(Error::invalid(format!(
                "unexpected input tensor {k:?} (this model reads {})",
                allowed.join(", ")
            )));
        }
    }
    match &ck.config {
        ModelConfig::Flow(cfg) => {
            let m = FlowModel::load(be, ck)?;
            let x = take(&map, "x", "flow forward")?;
            let t = take(&map, "t", "flow forward")?;
            let cond = take(&map, "cond", "flow forward")?;
            let pc = m.prepare_cond(be, &cond.data, &cond.shape)?;
            let mut tap_list = taps.indices(cfg.num_blocks)?;
            let mut grad_v = None;
            let mut grad_blocks = Vec::new();
            for (name, seed) in &seeds {
                if *name == "v" {
                    grad_v = Some(up(seed)?);
                } else if let Some(i) = name
                    .strip_prefix("block_out.")
                    .and_then(|i| i.parse::<usize>().ok())
                {
                    if !tap_list.contains(&i) && i < cfg.num_blocks {
                        tap_list.push(i);
                    }
                    grad_blocks.push((i, up(seed)?));
                } else {
                    return Err(Error::invalid(format!(
                        "grad_seed.{name}: flow models have outputs v and block_out.<i>"
                    )));
                }
            }
            let record = !seeds.is_empty();
            let xt = up(x)?;
            let o = m.forward(be, &xt, &t.data, &pc, &tap_list, record)?;
            push("v".into(), &o.v)?;
            for (i, b) in o.block_out.iter().enumerate() {
                if let Some(b) = b {
                    let explicit = match taps {
                        Taps::All => true,
                        Taps::Blocks(v) => v.contains(&i),
                        Taps::None => false,
                    };
                    if explicit {
                        push(format!("block_out.{i}"), b)?;
                    }
                }
            }
            if let Some(tape) = &o.tape {
                let g = m.backward_input(be, tape, &pc, grad_v.as_ref(), &grad_blocks)?;
                push("grad.x".into(), &g)?;
            }
        }
        ModelConfig::Decoder(_) => {
            let m = Decoder::load(be, ck)?;
            let z = up(take(&map, "z", "decoder forward")?)?;
            let y = m.forward(be, &z)?;
            push("logits".into(), &y)?;
            for (name, seed) in &seeds {
                if *name != "logits" {
                    return Err(Error::invalid(format!(
                        "grad_seed.{name}: the decoder has one output, logits"
                    )));
                }
                let g = m.backward_input(be, &z, &up(seed)?)?;
                push("grad.z".into(), &g)?;
            }
        }
        ModelConfig::Encoder(_) => {
            if let Some((name, _)) = seeds.first() {
                return Err(Error::invalid(format!(
                    "grad_seed.{name}: the encoder has no backward (forward only)"
                )));
            }
            let m = Encoder::load(be, ck)?;
            let x = up(take(&map, "occupancy", "encoder forward")?)?;
            let (mean, logvar) = m.forward(be, &x)?;
            push("mean".into(), &mean)?;
            push("logvar".into(), &logvar)?;
        }
    }
    Ok(out)
}
