//! `contactgen forward` on the stage-2 checkpoints (issue 17), with the upstream fixtures' tensor
//! names as the contract (`shared/fixtures/upstream/stage2/README.md` §5):
//! - `SLatFlowModel` / `SLatFlowModelMaskAsCondWeighted`: inputs `coords [N, 4]` (batch, x, y, z;
//!   any dtype, read as integers), `x [N, in]`, `t [B]` (×1000), `cond [B, L, C]`, optional
//!   `grad_seed.v [N, out]`; outputs `v`, `block_out.{i}` (with `--taps`, one row per coarse
//!   token), `info.coords_coarse`, and `grad.x` = ∂/∂x Σ grad_seed.v ⊙ v when the seed is given.
//! - `SLatMeshDecoder`: inputs `coords`, `x [N, latent]`; outputs `out_feats [64·N, 101]`,
//!   `out_coords [64·N, 4]`, `block_out.{i}` with `--taps`.
//!
//! Integer outputs are written as F32 (exact for coordinates below 2²⁴).

use crate::backend::Backend;
use crate::models::slat_flow::{SLatFlowModel, AMODAL_SLAT_FLOW_CLASS, SLAT_FLOW_CLASS};
use crate::models::slat_mesh_decoder::{SLatMeshDecoder, MESH_DECODER_CLASS};
use crate::models::{take, Named, Taps};
use crate::ops::sparse::SparseCoords;
use crate::weights::checkpoint_paths;
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// The stage-2 class a checkpoint's JSON names, if it is one.
pub fn stage2_class(ckpt: &Path) -> Option<String> {
    let (_, j, _) = checkpoint_paths(ckpt);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(j).ok()?).ok()?;
    let name = v.get("name")?.as_str()?;
    [SLAT_FLOW_CLASS, AMODAL_SLAT_FLOW_CLASS, MESH_DECODER_CLASS]
        .contains(&name)
        .then(|| name.to_string())
}

fn named(name: &str, shape: Vec<usize>, data: Vec<f32>) -> Named {
    Named {
        name: name.to_string(),
        shape,
        data,
    }
}

/// Run a stage-2 checkpoint on named inputs (see the module docs).
pub fn run_forward_stage2<B: Backend>(
    be: &B,
    ckpt: &Path,
    class: &str,
    inputs: &[Named],
    taps: &Taps,
) -> Result<Vec<Named>> {
    let by: BTreeMap<&str, &Named> = inputs.iter().map(|n| (n.name.as_str(), n)).collect();
    let ctx = format!("forward {class}");
    let get = |k: &str| take(&by, k, &ctx);
    let c = get("coords")?;
    let flat: Vec<i32> = c.data.iter().map(|&v| v as i32).collect();
    if c.shape.len() != 2 || c.shape[1] != 4 {
        return Err(Error::shape(
            "forward coords",
            format!("{:?}, expected [N, 4] (batch, x, y, z)", c.shape),
        ));
    }
    let coords = SparseCoords::from_flat(&flat, "coords")?;
    // a typo must not be silently ignored
    let known: &[&str] = if class == MESH_DECODER_CLASS {
        &["coords", "x"]
    } else {
        &["coords", "x", "t", "cond", "grad_seed.v"]
    };
    if let Some(k) = by.keys().find(|k| !known.contains(k)) {
        return Err(Error::invalid(format!(
            "{ctx}: unknown input `{k}` (expected {})",
            known.join(", ")
        )));
    }
    let x = get("x")?;
    let rows =
        |v: &SparseCoords| -> Vec<f32> { v.coords.iter().flatten().map(|&i| i as f32).collect() };
    if class == MESH_DECODER_CLASS {
        let m = SLatMeshDecoder::open(be, ckpt)?;
        let taps = taps.indices(m.cfg.num_blocks)?;
        let out = m.forward(be, &coords, &x.data)?;
        let n = out.coords.len();
        let mut res = vec![
            named("out_feats", vec![n, out.feats.len() / n.max(1)], out.feats),
            named("out_coords", vec![n, 4], rows(&out.coords)),
        ];
        let c = m.cfg.model_channels;
        for i in taps {
            res.push(named(
                &format!("block_out.{i}"),
                vec![coords.len(), c],
                out.block_out[i].clone(),
            ));
        }
        return Ok(res);
    }
    let m = SLatFlowModel::open(be, ckpt)?;
    let t = get("t")?;
    let cond = get("cond")?;
    let tl = taps.indices(m.cfg.blocks.num_blocks)?;
    let out = m.forward(be, &coords, &x.data, &t.data, &cond.data, &cond.shape, &tl)?;
    let n = coords.len();
    let oc = m.cfg.blocks.out_channels;
    let mc = m.cfg.blocks.model_channels;
    let mut res = vec![
        named("v", vec![n, oc], out.v),
        named(
            "info.coords_coarse",
            vec![out.coarse.len(), 4],
            rows(&out.coarse),
        ),
    ];
    for i in tl {
        if let Some(b) = &out.block_out[i] {
            res.push(named(
                &format!("block_out.{i}"),
                vec![b.len() / mc, mc],
                b.clone(),
            ));
        }
    }
    if let Some(g) = by.get("grad_seed.v") {
        let dx = m.backward_input(
            be,
            &coords,
            &x.data,
            &t.data,
            &cond.data,
            &cond.shape,
            &g.data,
        )?;
        res.push(named("grad.x", vec![n, x.data.len() / n.max(1)], dx));
    }
    Ok(res)
}
