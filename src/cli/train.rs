//! `contactgen train vae|flow --config FILE.json --out DIR [--resume] [--steps N]
//! [--backend auto|gpu|cpu] [--vae DIR]`: train the SS VAE or the flow DiT + image encoder on the
//! built-in procedural shapes dataset (see [`crate::train`]).
//!
//! Config keys (all optional unless noted): `encoder`, `decoder` (vae, required) / `flow`,
//! `image_encoder` (flow, required: `embed_dim, depth, num_heads, mlp_ratio, patch_size,
//! num_register_tokens, img_size`), `vae_dir` (flow; relative to the config file),
//! `batch_size` 4, `steps` 1000, `lr` 1e-4, `weight_decay` 0, `warmup_steps` 0, `grad_clip` 1
//! (0 = off), `ema_rate` 0.999, `log_every` 1, `checkpoint_every` 100, `seed` 0, `loss_type`
//! dice|bce, `lambda_kl` 1e-3, `p_uncond` 0.1, `t_schedule {mean 1, std 1}`, `sigma_min` 1e-5,
//! `resolution` 64 (vae grid side).

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendRequest};
use crate::train::run::{data_resolution, make_task, train};
use crate::train::{Kind, ShapesDataset, TrainConfig};
use crate::{Error, Result};
use std::path::PathBuf;

pub const HELP: &str = "\
usage: contactgen train vae|flow --config FILE.json --out DIR [--resume] [--steps N]
                        [--backend auto|gpu|cpu] [--vae DIR]
  trains on procedural shapes; logs DIR/log.jsonl, checkpoints DIR/train_state.*, writes the EMA
  weights as released checkpoints under DIR/ckpts/ (flow: also DIR/pipeline.json and the image
  encoder, a model folder) and DIR/loss.png. --backend defaults to cpu (fastest for tiny models);
  auto picks the GPU on a hardware adapter, the CPU backend on a software one or with none.
";

pub fn run(rest: &[String]) -> Result<i32> {
    let a = Args::parse(rest, &["resume", "help"])?;
    if a.flag("help") {
        print!("{HELP}");
        return Ok(0);
    }
    let kind = match a.positional.first().map(|s| s.as_str()) {
        Some("vae") => Kind::Vae,
        Some("flow") => Kind::Flow,
        _ => return Err(Error::usage(format!("train needs vae or flow\n{HELP}"))),
    };
    let cfg_path = PathBuf::from(a.require("config")?);
    let out = PathBuf::from(a.require("out")?);
    let resume = a.flag("resume");
    let steps: Option<u64> = a.parse_opt("steps")?;
    let backend_given = a.get("backend").is_some();
    let request = BackendRequest::parse(a.get("backend").unwrap_or("cpu"))?;
    let vae = a.get("vae").map(PathBuf::from);
    a.finish()?;
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| Error::io(&cfg_path, e))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::format(&cfg_path, format!("not valid JSON: {e}")))?;
    let mut cfg = TrainConfig::from_json(kind, &v, &cfg_path)?;
    if vae.is_some() {
        cfg.vae_dir = vae;
    }
    let task = make_task(&cfg)?;
    let res = data_resolution(&cfg, &task)?;
    let amodal = matches!(&task, crate::train::Task::Flow { flow_json, .. }
            if flow_json["name"] == "SparseStructureFlowModelMaskAsCondWeighted");
    let image_size =
        cfg.image_encoder.as_ref().map_or(0, |c| c.img_size) * (kind == Kind::Flow) as usize;
    // "data": "simple" (built-in spheres/boxes) or "procedural" (household shapes rendered at
    // TRELLIS views with random occluders: crate::dataset), with "data_samples" rendered
    // samples for flow training (default 512) and "data_surface" (default true: TRELLIS's
    // surface-voxel occupancy)
    let source = v.get("data").and_then(|d| d.as_str()).unwrap_or("simple");
    let mut data: Box<dyn crate::train::Dataset> = match source {
        "simple" => Box::new(ShapesDataset {
            resolution: res,
            image_size,
            amodal,
        }),
        "procedural" => {
            let dcfg = crate::dataset::DataConfig {
                res,
                surface: v
                    .get("data_surface")
                    .and_then(|b| b.as_bool())
                    .unwrap_or(true),
                ..Default::default()
            };
            if kind == Kind::Vae {
                Box::new(crate::dataset::ProceduralDataset::occupancy_only(dcfg))
            } else {
                if image_size != 518 || !amodal {
                    return Err(Error::format(
                        &cfg_path,
                        "\"data\": \"procedural\" trains Amodal3R flow models on 518² images \
                         (image_encoder.img_size 518)",
                    ));
                }
                let n = v
                    .get("data_samples")
                    .and_then(|n| n.as_u64())
                    .unwrap_or(512) as usize;
                let t0 = std::time::Instant::now();
                let d = crate::dataset::ProceduralDataset::with_images(
                    dcfg,
                    n,
                    cfg.seed ^ 0xDA7A,
                    &crate::render::Renderer::Cpu,
                )?;
                eprintln!(
                    "drew {n} procedural samples in {:.1} s",
                    t0.elapsed().as_secs_f64()
                );
                Box::new(d)
            }
        }
        o => {
            return Err(Error::format(
                &cfg_path,
                format!("\"data\": {o:?}: expected \"simple\" or \"procedural\""),
            ))
        }
    };
    let total = steps.unwrap_or(cfg.steps);
    let mut backend = BackendChoice::resolve(request)?;
    if !backend_given {
        backend.reason = "train's default without --backend (fastest for tiny models)".into();
    }
    backend.announce(false);
    let s = crate::with_backend!(backend.kind, |be| train(
        be,
        &cfg,
        &task,
        data.as_mut(),
        &out,
        resume,
        total
    )?);
    println!(
        "trained steps {}..{} in {}: {:.4} s/step; final loss {:.5}",
        s.first_step,
        s.last_step,
        out.display(),
        s.seconds_per_step,
        s.losses.last().map_or(f64::NAN, |l| l.1)
    );
    Ok(0)
}
