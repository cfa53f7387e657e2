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
//! `resolution` 64 (vae grid side), `aux_head {weight, patch_bias false}` (flow: the
//! training-only patch-geometry head, [`crate::train::aux_head`]; absent = none). A resumed state
//! gains the parameters its config adds (the head), started fresh.

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendRequest};
use crate::dataset::household::{HouseholdConfig, HouseholdDataset, ScanLibrary};
use crate::train::run::{data_resolution, make_task, train_validated, Validation};
use crate::train::{Kind, ShapesDataset, TrainConfig};
use crate::{Error, Result};
use std::path::PathBuf;

pub const HELP: &str = "\
usage: contactgen train vae|flow --config FILE.json --out DIR [--resume] [--steps N]
                        [--backend auto|gpu|cpu] [--vae DIR]
       contactgen train recon-summary|plot|ship|rescale-vae|widen-encoder ... (helpers of training/train.sh)
  trains on procedural shapes; logs DIR/log.jsonl, checkpoints DIR/train_state.*, writes the EMA
  weights as released checkpoints under DIR/ckpts/ (flow: also DIR/pipeline.json and the image
  encoder, a model folder) and DIR/loss.png. --backend defaults to cpu (fastest for tiny models);
  auto picks the GPU on a hardware adapter, the CPU backend on a software one or with none.
";

pub fn run(rest: &[String]) -> Result<i32> {
    if let Some(t) = rest.first().filter(|t| {
        matches!(
            t.as_str(),
            "recon-summary" | "plot" | "ship" | "rescale-vae" | "widen-encoder"
        )
    }) {
        return super::train_tools::run(t, &rest[1..]);
    }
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
    // only the household data paint the occluder and place the targets in the view frame;
    // elsewhere the exported pipeline.json would claim a preprocessing or a frame the model was
    // never trained on
    for (key, what) in [
        ("data_occluder_fill", "paint the occluder"),
        ("data_frame", "place their targets in a chosen frame"),
    ] {
        if source != "household" && v.get(key).is_some() {
            return Err(Error::format(
                &cfg_path,
                format!(
                    "{key:?} needs \"data\": \"household\" (got {source:?}), the only data that \
                     {what}"
                ),
            ));
        }
    }
    let mut household: Option<(HouseholdDataset, crate::train::Batch)> = None;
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
        "household" => {
            household = Some(household_data(&v, &cfg_path, res, kind, &out)?);
            Box::new(household.as_ref().expect("set").0.clone())
        }
        o => {
            return Err(Error::format(
                &cfg_path,
                format!("\"data\": {o:?}: expected \"simple\", \"procedural\" or \"household\""),
            ))
        }
    };
    let total = steps.unwrap_or(cfg.steps);
    let mut backend = BackendChoice::resolve(request)?;
    if !backend_given {
        backend.reason = "train's default without --backend (fastest for tiny models)".into();
    }
    backend.announce(false);
    let every = v.get("val_every").and_then(|x| x.as_u64()).unwrap_or(0);
    let val = household
        .as_ref()
        .filter(|_| every > 0)
        .map(|(_, b)| Validation {
            batch: b,
            every,
            seed: cfg.seed ^ 0x5A11,
        });
    let s = crate::with_backend!(backend.kind, |be| train_validated(
        be,
        &cfg,
        &task,
        data.as_mut(),
        &out,
        resume,
        total,
        val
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

/// `"data": "household"` (issue 15, [`crate::dataset::household`]): procedural shapes and the
/// scans of `"data_scans"` (a `manifest.json` folder, relative to the config file; optional),
/// `"data_scan_prob"` (default 0.6), `"data_crop_prob"` (default 0.85), `"data_surface"`
/// (default false: solid occupancy) and `"data_frame"` (`"object"`, the default, or `"view"`:
/// targets in the camera's view frame, and the exported pipeline.json says `"frame": "view"`;
/// [`crate::pipeline::GeneratorFrame`]) and `"data_occluder_fill"` (absent: occluded pixels
/// black, as upstream; `[r, g, b]`: painted that colour, and the exported pipeline.json says
/// `"occluder_fill": [r, g, b]`; [`crate::vision::amodal::AmodalParams::occluder_fill`]).
/// Returns the training
/// dataset and the fixed validation batch (`"val_samples"`, default 16: half held-out scans, half
/// procedural shapes from a fixed seed); writes `out/val-meshes/manifest.json` listing the
/// held-out scans for `bench synthetic`.
fn household_data(
    v: &serde_json::Value,
    cfg_path: &std::path::Path,
    res: usize,
    kind: Kind,
    out: &std::path::Path,
) -> Result<(HouseholdDataset, crate::train::Batch)> {
    let num = |k: &str, d: f64| -> Result<f64> {
        match v.get(k) {
            None => Ok(d),
            Some(x) => x
                .as_f64()
                .filter(|p| (0.0..=1.0).contains(p))
                .ok_or_else(|| {
                    Error::format(cfg_path, format!("{k:?} must be a number in [0, 1]"))
                }),
        }
    };
    let surface = match v.get("data_surface") {
        None => false,
        Some(b) => b
            .as_bool()
            .ok_or_else(|| Error::format(cfg_path, "\"data_surface\" must be true or false"))?,
    };
    let frame = match v.get("data_frame") {
        None => crate::pipeline::GeneratorFrame::Object,
        Some(f) => f
            .as_str()
            .ok_or_else(|| "must be a string".to_string())
            .and_then(crate::pipeline::GeneratorFrame::parse)
            .map_err(|e| Error::format(cfg_path, format!("\"data_frame\": {e}")))?,
    };
    let occluder_fill = crate::vision::amodal::parse_occluder_fill(
        v.get("data_occluder_fill"),
        &format!("{}: \"data_occluder_fill\"", cfg_path.display()),
    )?;
    let cfg = HouseholdConfig {
        res,
        scan_prob: num("data_scan_prob", 0.6)?,
        crop_prob: num("data_crop_prob", 0.85)?,
        surface,
        frame,
        occluder_fill,
        ..Default::default()
    };
    let lib = match v.get("data_scans").and_then(|d| d.as_str()) {
        Some(d) => {
            let dir = cfg_path
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .join(d);
            let lib = ScanLibrary::open(&dir)?;
            lib.write_val_manifest(&out.join("val-meshes"))?;
            eprintln!(
                "scans: {} for training, {} held out ({})",
                lib.train.len(),
                lib.val.len(),
                lib.val
                    .iter()
                    .map(|s| s.id.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            lib
        }
        None => ScanLibrary::default(),
    };
    let occupancy_only = kind == Kind::Vae;
    let n = v.get("val_samples").and_then(|x| x.as_u64()).unwrap_or(16) as usize;
    let val_set = HouseholdDataset {
        cfg: HouseholdConfig {
            scan_prob: if lib.val.is_empty() { 0.0 } else { 0.5 },
            ..cfg.clone()
        },
        scans: lib.val,
        occupancy_only,
    };
    let val = val_set.draw_batch(&mut crate::flow::rng::Rng::new(0x7A1D_5EED), n.max(1))?;
    Ok((
        HouseholdDataset {
            cfg,
            scans: lib.train,
            occupancy_only,
        },
        val,
    ))
}
