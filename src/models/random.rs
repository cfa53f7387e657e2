//! Random checkpoints in the released layout, for benchmarks (the full-size L configuration built
//! in memory) and tests (tiny model folders on disk). Values: Linear/Conv weights
//! N(0, 1)/√fan_in, biases 0.02·N(0, 1), norm weights and RMS gammas 1 + 0.1·N(0, 1), norm biases
//! 0.1·N(0, 1), `pos_emb` the real absolute position embedding; dtypes as the layout says (F16
//! for Linear/Conv in blocks when `use_fp16`).

use crate::backend::HostData;
use crate::flow::rng::Rng;
use crate::weights::config::ModelConfig;
use crate::weights::layout::expected_layout;
use crate::weights::safetensors::{to_bytes, FileDType, SafeTensors};
use crate::weights::Checkpoint;
use crate::{Error, Result};
use serde_json::{json, Value};
use std::path::Path;

/// The tensors of a random checkpoint for `config_json` (`{"name", "args"}`).
fn random_tensors(
    config: &ModelConfig,
    seed: u64,
    constants: &[(&str, f32)],
) -> Vec<(String, Vec<usize>, FileDType, Vec<f32>)> {
    random_tensors_for(expected_layout(config), seed, constants)
}

/// Random values for the tensors of a layout.
fn random_tensors_for(
    layout: Vec<crate::weights::layout::Expected>,
    seed: u64,
    constants: &[(&str, f32)],
) -> Vec<(String, Vec<usize>, FileDType, Vec<f32>)> {
    let mut rng = Rng::new(seed);
    layout
        .into_iter()
        .map(|e| {
            let n = e.numel();
            let k = e.key.as_str();
            let data: Vec<f32> = if let Some((_, c)) = constants.iter().find(|(name, _)| *name == k)
            {
                vec![*c; n]
            } else if k == "pos_emb" {
                let (res, c) = (e.shape[0], e.shape[1]);
                let r = (res as f64).cbrt().round() as usize;
                crate::ops::embeddings::abs_pos_embedding(r, c)
            } else if k.ends_with("gamma") || (k.contains("norm") && k.ends_with("weight")) {
                (0..n).map(|_| 1.0 + 0.1 * rng.normal() as f32).collect()
            } else if k.contains("norm") && k.ends_with("bias") {
                (0..n).map(|_| 0.1 * rng.normal() as f32).collect()
            } else if k.ends_with("bias") {
                (0..n).map(|_| 0.02 * rng.normal() as f32).collect()
            } else {
                let fan_in: usize = e.shape[1..].iter().product::<usize>().max(1);
                let s = 1.0 / (fan_in as f64).sqrt();
                (0..n).map(|_| (s * rng.normal()) as f32).collect()
            };
            (e.key, e.shape, e.dtype, data)
        })
        .collect()
}

fn serialise(t: &[(String, Vec<usize>, FileDType, Vec<f32>)]) -> Result<Vec<u8>> {
    let halves: Vec<Option<Vec<half::f16>>> = t
        .iter()
        .map(|(_, _, d, v)| {
            (*d == FileDType::F16).then(|| v.iter().map(|&x| half::f16::from_f32(x)).collect())
        })
        .collect();
    let views: Vec<(&str, &[usize], HostData<'_>)> = t
        .iter()
        .zip(&halves)
        .map(|((k, s, _, v), h)| {
            (
                k.as_str(),
                s.as_slice(),
                match h {
                    Some(h) => HostData::F16(h),
                    None => HostData::F32(v),
                },
            )
        })
        .collect();
    to_bytes(&views)
}

/// A random checkpoint held in memory (`name` is used in messages).
pub fn random_checkpoint(config_json: &Value, seed: u64, name: &str) -> Result<Checkpoint> {
    random_checkpoint_with(config_json, seed, name, &[])
}

/// [`random_checkpoint`] with some tensors set to constants (e.g. a decoder's output bias, so
/// that a benchmark's random reference shape is not empty).
pub fn random_checkpoint_with(
    config_json: &Value,
    seed: u64,
    name: &str,
    constants: &[(&str, f32)],
) -> Result<Checkpoint> {
    let path = Path::new(name);
    let config = ModelConfig::from_json(path, config_json)?;
    let t = random_tensors(&config, seed, constants);
    let st = SafeTensors::from_bytes(&path.with_extension("safetensors"), serialise(&t)?)?;
    Ok(Checkpoint {
        json_path: path.with_extension("json"),
        st,
        config,
        raw_args: config_json.clone(),
    })
}

/// Write `<ckpt>.json` + `<ckpt>.safetensors` with random weights.
pub fn write_random_checkpoint(ckpt: &Path, config_json: &Value, seed: u64) -> Result<()> {
    write_random_checkpoint_with(ckpt, config_json, seed, &[])
}

/// [`write_random_checkpoint`] with some tensors set to constants (as
/// [`random_checkpoint_with`]).
pub fn write_random_checkpoint_with(
    ckpt: &Path,
    config_json: &Value,
    seed: u64,
    constants: &[(&str, f32)],
) -> Result<()> {
    let config = ModelConfig::from_json(ckpt, config_json)?;
    let t = random_tensors(&config, seed, constants);
    if let Some(d) = ckpt.parent() {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let j = ckpt.with_extension("json");
    std::fs::write(&j, serde_json::to_string_pretty(config_json).expect("json"))
        .map_err(|e| Error::io(&j, e))?;
    let s = ckpt.with_extension("safetensors");
    std::fs::write(&s, serialise(&t)?).map_err(|e| Error::io(&s, e))?;
    Ok(())
}

/// Write a random stage-2 checkpoint (`SLatFlowModel`, `SLatFlowModelMaskAsCondWeighted` or
/// `SLatMeshDecoder`, chosen by the config's name) in the released layout.
pub fn write_random_stage2_checkpoint(ckpt: &Path, config_json: &Value, seed: u64) -> Result<()> {
    use crate::models::slat_flow::{SLatFlowConfig, AMODAL_SLAT_FLOW_CLASS, SLAT_FLOW_CLASS};
    use crate::models::slat_mesh_decoder::{MeshDecoderConfig, MESH_DECODER_CLASS};
    let name = config_json
        .get("name")
        .and_then(|n| n.as_str())
        .unwrap_or("");
    let layout = match name {
        SLAT_FLOW_CLASS | AMODAL_SLAT_FLOW_CLASS => {
            SLatFlowConfig::from_json(ckpt, config_json)?.expected()
        }
        MESH_DECODER_CLASS => MeshDecoderConfig::from_json(ckpt, config_json)?.expected(),
        o => {
            return Err(Error::invalid(format!(
                "random stage-2 checkpoint: unknown class {o:?}"
            )))
        }
    };
    let t = random_tensors_for(layout, seed, &[]);
    if let Some(d) = ckpt.parent() {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let j = ckpt.with_extension("json");
    std::fs::write(&j, serde_json::to_string_pretty(config_json).expect("json"))
        .map_err(|e| Error::io(&j, e))?;
    let s = ckpt.with_extension("safetensors");
    std::fs::write(&s, serialise(&t)?).map_err(|e| Error::io(&s, e))?;
    Ok(())
}

/// JSON of a SLat flow config (TRELLIS `SLatFlowModel` unless `amodal`), patch 2, two IO
/// ResBlocks per level at `io_channels`.
pub fn slat_flow_json(
    amodal: bool,
    resolution: usize,
    model: usize,
    cond: usize,
    blocks: usize,
    heads: usize,
    io_channels: usize,
) -> Value {
    json!({
        "name": if amodal { "SLatFlowModelMaskAsCondWeighted" } else { "SLatFlowModel" },
        "args": {
            "resolution": resolution, "in_channels": 8, "out_channels": 8,
            "model_channels": model, "cond_channels": cond, "num_blocks": blocks,
            "num_heads": heads, "mlp_ratio": 4, "patch_size": 2, "num_io_res_blocks": 2,
            "io_block_channels": [io_channels], "pe_mode": "ape", "qk_rms_norm": true,
            "use_fp16": true
        }
    })
}

/// JSON of a `SLatMeshDecoder` config (swin windows of 8, colour; `model` ≥ 256 so that both
/// upsampling widths `model/4`, `model/8` split into 32 norm groups).
pub fn mesh_decoder_json(resolution: usize, model: usize, blocks: usize, heads: usize) -> Value {
    json!({
        "name": "SLatMeshDecoder",
        "args": {
            "resolution": resolution, "model_channels": model, "latent_channels": 8,
            "num_blocks": blocks, "num_heads": heads, "mlp_ratio": 4, "attn_mode": "swin",
            "window_size": 8, "use_fp16": true, "representation_config": {"use_color": true}
        }
    })
}

/// The released TRELLIS / Amodal3R stage-2 configurations (fixture README §4.4).
pub fn full_slat_flow_json(amodal: bool) -> Value {
    slat_flow_json(amodal, 64, 1024, 1024, 24, 16, 128)
}
pub fn full_mesh_decoder_json() -> Value {
    mesh_decoder_json(64, 768, 12, 12)
}

/// Add a random stage 2 to a tiny model folder written by [`write_tiny_model_dir`]: a SLat flow
/// and a mesh decoder at `resolution` (= the folder's occupancy resolution) reading condition
/// channels `cond`, and pipeline.json's `slat_sampler` / `slat_normalization` entries.
pub fn add_tiny_stage2(
    dir: &Path,
    amodal: bool,
    resolution: usize,
    cond: usize,
    seed: u64,
) -> Result<()> {
    let ck = dir.join("ckpts");
    write_random_stage2_checkpoint(
        &ck.join("slat_flow"),
        &slat_flow_json(amodal, resolution, 32, cond, 2, 2, 16),
        seed,
    )?;
    write_random_stage2_checkpoint(
        &ck.join("slat_dec_mesh"),
        &mesh_decoder_json(resolution, 256, 1, 4),
        seed + 1,
    )?;
    let pj = dir.join("pipeline.json");
    let text = std::fs::read_to_string(&pj).map_err(|e| Error::io(&pj, e))?;
    let mut p: Value = serde_json::from_str(&text)
        .map_err(|e| Error::format(&pj, format!("not valid JSON: {e}")))?;
    let args = &mut p["args"];
    args["models"]["slat_flow_model"] = json!("ckpts/slat_flow");
    args["models"]["slat_decoder_mesh"] = json!("ckpts/slat_dec_mesh");
    args["slat_sampler"] = json!({
        "name": "FlowEulerGuidanceIntervalSampler",
        "args": {"sigma_min": 1e-5},
        "params": {"steps": 12, "cfg_strength": 3.0, "cfg_interval": [0.5, 1.0], "rescale_t": 3.0}
    });
    args["slat_normalization"] = json!({
        "mean": crate::flow::slat::SLAT_MEAN.to_vec(),
        "std": crate::flow::slat::SLAT_STD.to_vec()
    });
    std::fs::write(&pj, serde_json::to_string_pretty(&p).expect("json"))
        .map_err(|e| Error::io(&pj, e))?;
    Ok(())
}

/// JSON of a flow model config (TRELLIS class unless `amodal`).
#[allow(clippy::too_many_arguments)]
pub fn flow_json(
    amodal: bool,
    resolution: usize,
    model: usize,
    cond: usize,
    blocks: usize,
    heads: usize,
) -> Value {
    json!({
        "name": if amodal { "SparseStructureFlowModelMaskAsCondWeighted" } else { "SparseStructureFlowModel" },
        "args": {
            "resolution": resolution, "in_channels": 8, "out_channels": 8,
            "model_channels": model, "cond_channels": cond, "num_blocks": blocks,
            "num_heads": heads, "mlp_ratio": 4, "patch_size": 1, "pe_mode": "ape",
            "qk_rms_norm": true, "use_fp16": true
        }
    })
}

/// JSON of a VAE decoder / encoder config.
pub fn vae_json(decoder: bool, channels: &[usize]) -> Value {
    if decoder {
        json!({"name": "SparseStructureDecoder", "args": {"out_channels": 1, "latent_channels": 8,
            "num_res_blocks": 2, "num_res_blocks_middle": 2, "channels": channels, "use_fp16": true}})
    } else {
        json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1, "latent_channels": 8,
            "num_res_blocks": 2, "num_res_blocks_middle": 2, "channels": channels, "use_fp16": true}})
    }
}

/// The released L configurations.
pub fn full_flow_json(amodal: bool) -> Value {
    flow_json(amodal, 16, 1024, 1024, 24, 16)
}

/// Write a complete tiny model folder (`pipeline.json` + flow, decoder and encoder checkpoints)
/// for tests: flow at `resolution` (latent R³×8), decoder/encoder with `vae_channels`
/// (decoder order, e.g. [32, 16, 8]; 3 levels = ×4 up-sampling).
pub fn write_tiny_model_dir(
    dir: &Path,
    amodal: bool,
    resolution: usize,
    model: usize,
    cond: usize,
    vae_channels: &[usize],
    seed: u64,
) -> Result<()> {
    let ck = dir.join("ckpts");
    write_random_checkpoint(
        &ck.join("ss_flow"),
        &flow_json(amodal, resolution, model, cond, 2, 2),
        seed,
    )?;
    write_random_checkpoint(&ck.join("ss_dec"), &vae_json(true, vae_channels), seed + 1)?;
    let mut enc: Vec<usize> = vae_channels.to_vec();
    enc.reverse();
    write_random_checkpoint(&ck.join("ss_enc"), &vae_json(false, &enc), seed + 2)?;
    let p = json!({
        "name": if amodal { "Amodal3RImageTo3DPipeline" } else { "TrellisImageTo3DPipeline" },
        "args": {
            "models": {
                "sparse_structure_flow_model": "ckpts/ss_flow",
                "sparse_structure_decoder": "ckpts/ss_dec",
                "sparse_structure_encoder": "ckpts/ss_enc"
            },
            "sparse_structure_sampler": {
                "name": "FlowEulerGuidanceIntervalSampler",
                "args": {"sigma_min": 1e-5},
                "params": {"steps": 12, "cfg_strength": 7.5, "cfg_interval": [0.5, 1.0], "rescale_t": 3.0}
            },
            "image_cond_model": "dinov2_vitl14_reg"
        }
    });
    let pj = dir.join("pipeline.json");
    std::fs::write(&pj, serde_json::to_string_pretty(&p).expect("json"))
        .map_err(|e| Error::io(&pj, e))?;
    Ok(())
}
