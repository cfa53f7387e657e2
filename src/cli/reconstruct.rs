//! `contactgen reconstruct`: condition + contacts → mesh, `occupancy.safetensors`, `report.json`.

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendRequest};
use crate::conditioning::{
    find_dinov2, image_condition, prepare_image_inputs, ImageInputs, ImageOptions, MaskSource,
};
use crate::flow::SamplerParams;
use crate::geometry::OutsideFrame;
use crate::guidance::{GuidanceKind, GuidanceParams};
use crate::models::dinov2::{Dinov2, Dinov2Weights};
use crate::pipeline::{ModelDir, ReconstructOptions, Reconstruction, Reconstructor};
use crate::weights::safetensors::{write_f32, SafeTensors};
use crate::{Error, Result};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Where the condition tokens come from.
enum Source {
    Tokens(Vec<f32>, Vec<usize>),
    Image(Box<ImageInputs>, Box<Dinov2Weights>),
}

pub const HELP: &str = "\
contactgen reconstruct [--model DIR] (--image RGB --mask MASK | --cond COND.safetensors)
                       [--contacts FILE] --out DIR
  --model DIR            folder with pipeline.json + the checkpoints it names
                         (default: the embedded assets/default-model)
  --image FILE           the RGB (or RGBA) image
  --mask FILE            Amodal3R gray mask: < 127 occluded, > 230 background, else visible
  --visible-mask FILE    instead of --mask: visible part (> 127) [--occluder-mask FILE]
  --crop visible|none    the visible-part crop of method.md §4 (default visible)
  --crop-fraction F      longest visible side / output side (default 0.68)
  --crop-left-offset F   left shift of the centred mask, fraction of the side (default 0)
  --erode-kernel N       dilation of the occluded mask (default 3; 0 = none)
  --dinov2 PATH          DINOv2 weights (.pth, .safetensors or HF folder; default: in --model)
  --save-inputs          write the 518² image and masks fed to the networks into --out
  --cond FILE            instead of an image: safetensors holding `cond` [1, N, C]
                         (Amodal3R: N = 4112; rows 1374.. hold mask ratios in [0, 1])
  --contacts FILE        text, one `x y z` per line (the generator's frame), # comments;
                         none = unguided. The frame is the model's (pipeline.json \"frame\"):
                         `object` = the unit frame [-0.5, 0.5]³, Z up (released models);
                         `view` = the camera's view frame (the embedded default): X = image
                         right, Y = away from the camera, Z = image up. The mesh comes back
                         in the same frame (report.json \"frame\")
  --contacts-outside error|clamp|drop   contacts outside the generator's frame [-0.5, 0.5]³:
                         refused (default, naming the line), moved onto the box, or left out
                         (clamp / drop print and report.json record how many); non-finite
                         coordinates are always refused
  --guidance KIND        none | voxel | latent | feature (default feature)
  --seed N               noise seed (default 42)      --noise FILE   `noise` [1,8,R,R,R] instead
  --steps N  --cfg W  --cfg-interval LO,HI  --rescale-t R  --sigma-min S   sampler overrides
  --lambda A,B,C         step sizes early/middle/late  --recurrence N,N,N  repetitions per step
  --fine-radius N  --coarse-radius N                   neighbourhood half-widths (10, 2, or the
                         model's pipeline.json contact_guidance)
  --no-batch-cfg         run CFG's two branches as separate forwards (less memory)
  --mesh-format ply|obj|glb (default ply)   --quiet
  --components largest|all   mesh only the largest 26-connected occupied region (default; small
                         floating pieces are dropped, counted in report.json) or every region
  --carve auto|on|off    background carving (view-frame models): voxels whose pixel the picture
                         shows as background (neither visible nor occluded) are emptied, in the
                         reference pass (before the drag sources are found) and the result;
                         auto (default) = as pipeline.json's \"background_carving\" says (on for
                         the embedded default). Needs --image; report.json records what it removed
  --backend auto|gpu|cpu auto (default): the GPU when the adapter wgpu would use is a hardware
                         GPU, the CPU backend on a software adapter (lavapipe, SwiftShader, WARP)
                         or with no adapter; gpu / cpu force either (choice in report.json)
  --stage2 auto|on|off   stage 2 (structured latent → FlexiCubes mesh at 4× the occupancy
                         resolution) on the final occupancy: auto (default) when pipeline.json
                         names models.slat_flow_model + models.slat_decoder_mesh and both are
                         there. With stage 2, mesh.* is its mesh and mesh_coarse.* the stage-1 one
  --stage2-steps N  --stage2-cfg W                     stage-2 sampler overrides (default: the
                         folder's slat_sampler)
";

fn parse_list<T: std::str::FromStr + Clone>(s: &str, n: usize, what: &str) -> Result<Vec<T>> {
    let v: Vec<T> = s
        .split(',')
        .map(|p| p.trim().parse::<T>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::usage(format!("--{what}: cannot parse {s:?}")))?;
    if v.len() == 1 && n > 1 {
        return Ok(vec![v[0].clone(); n]);
    }
    if v.len() != n {
        return Err(Error::usage(format!(
            "--{what}: expected {n} comma-separated values, got {s:?}"
        )));
    }
    Ok(v)
}

/// The embedded default model folder.
pub fn default_model_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/default-model")
}

pub fn run(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &["quiet", "help", "save-inputs", "no-batch-cfg"])?;
    if a.flag("help") {
        print!("{HELP}");
        return Ok(0);
    }
    let model = a
        .get("model")
        .map(PathBuf::from)
        .unwrap_or_else(default_model_dir);
    let out = PathBuf::from(a.require("out")?);
    let kind = GuidanceKind::parse(a.get("guidance").unwrap_or("feature"))?;
    let lambda = a
        .get("lambda")
        .map(|s| parse_list::<f64>(s, 3, "lambda"))
        .transpose()?;
    let recurrence = a
        .get("recurrence")
        .map(|s| parse_list::<usize>(s, 3, "recurrence"))
        .transpose()?;
    let fine_radius: Option<i32> = a.parse_opt("fine-radius")?;
    let coarse_radius: Option<i32> = a.parse_opt("coarse-radius")?;
    let seed: u64 = a.parse_or("seed", 42)?;
    let backend_req = BackendRequest::parse(a.get("backend").unwrap_or("auto"))?;
    let mesh_format = a.get("mesh-format").unwrap_or("ply").to_string();
    let largest_only = match a.get("components").unwrap_or("largest") {
        "largest" => true,
        "all" => false,
        o => {
            return Err(Error::usage(format!(
                "--components {o:?}: expected largest or all"
            )))
        }
    };
    if !["ply", "obj", "glb"].contains(&mesh_format.as_str()) {
        return Err(Error::usage(format!(
            "--mesh-format {mesh_format:?}: expected ply, obj or glb"
        )));
    }
    let quiet = a.flag("quiet");
    let stage2 = crate::stage2::Stage2Mode::parse(a.get("stage2").unwrap_or("auto"))?;
    let stage2_steps: Option<usize> = a.parse_opt("stage2-steps")?;
    let stage2_cfg: Option<f64> = a.parse_opt("stage2-cfg")?;
    let cond_path = a.get("cond").map(PathBuf::from);
    let image = a.get("image").map(PathBuf::from);
    let mask = a.get("mask").map(PathBuf::from);
    let visible_mask = a.get("visible-mask").map(PathBuf::from);
    let occluder_mask = a.get("occluder-mask").map(PathBuf::from);
    let crop_mode = a.get("crop").unwrap_or("visible").to_string();
    let mut crop = crate::vision::crop::CropParams::default();
    crop.fraction = a.parse_or("crop-fraction", crop.fraction)?;
    crop.left_offset = a.parse_or("crop-left-offset", crop.left_offset)?;
    let kernel_size: usize = a.parse_or("erode-kernel", 3)?;
    let dinov2 = a.get("dinov2").map(PathBuf::from);
    let save_inputs = a.flag("save-inputs");
    let contacts_path = a.get("contacts").map(PathBuf::from);
    let outside = OutsideFrame::parse(a.get("contacts-outside").unwrap_or("error"))?;
    let noise_path = a.get("noise").map(PathBuf::from);
    let steps: Option<usize> = a.parse_opt("steps")?;
    let cfg: Option<f64> = a.parse_opt("cfg")?;
    let interval = a
        .get("cfg-interval")
        .map(|s| parse_list::<f64>(s, 2, "cfg-interval"))
        .transpose()?;
    let rescale: Option<f64> = a.parse_opt("rescale-t")?;
    let sigma_min: Option<f64> = a.parse_opt("sigma-min")?;
    let no_batch_cfg = a.flag("no-batch-cfg");
    let carve_mode = crate::vision::silhouette::CarveMode::parse(a.get("carve").unwrap_or("auto"))?;
    a.finish()?;

    // every file is read and checked before any GPU work
    let md = ModelDir::open(&model)?;
    let md_frame = md.frame;
    let carving = carve_mode.resolve(
        md.carving,
        md.frame == crate::pipeline::GeneratorFrame::View,
        &model.join("pipeline.json"),
    )?;
    // (`resolve` gives On its settings or an error, so On here means carving)
    if cond_path.is_some() && carve_mode == crate::vision::silhouette::CarveMode::On {
        return Err(Error::usage(
            "--carve on needs the picture (--image and its masks), not --cond",
        ));
    }
    let stage2_sampler = match (&md.stage2, stage2) {
        (crate::stage2::Stage2Files::Absent(why), crate::stage2::Stage2Mode::On) => {
            return Err(Error::invalid(format!("--stage2 on: {why}")))
        }
        (crate::stage2::Stage2Files::Present(d), _)
            if stage2_steps.is_some() || stage2_cfg.is_some() =>
        {
            let mut p = d.sampler.clone();
            if let Some(n) = stage2_steps {
                p.steps = n;
            }
            if let Some(w) = stage2_cfg {
                p.cfg_strength = w;
            }
            p.validate()?;
            Some(p)
        }
        _ => None,
    };
    // the model folder's own guidance defaults (pipeline.json contact_guidance), then the flags
    let mut gp = GuidanceParams::for_model(kind, &md.pipeline)
        .map_err(|e| Error::format(model.join("pipeline.json"), e.to_string()))?;
    if let Some(v) = lambda {
        gp.lambda = [v[0], v[1], v[2]];
    }
    if let Some(v) = recurrence {
        gp.repetitions = [v[0], v[1], v[2]];
    }
    gp.fine_radius = fine_radius.unwrap_or(gp.fine_radius);
    gp.coarse_radius = coarse_radius.unwrap_or(gp.coarse_radius);
    let mut sampler: SamplerParams = md.sampler.clone();
    if let Some(s) = steps {
        sampler.steps = s;
    }
    if let Some(c) = cfg {
        sampler.cfg_strength = c;
    }
    if let Some(i) = interval {
        sampler.cfg_interval = [i[0], i[1]];
    }
    if let Some(r) = rescale {
        sampler.rescale_t = r;
    }
    sampler.batch_cfg = !no_batch_cfg;
    if let Some(s) = sigma_min {
        sampler.sigma_min = s;
    }
    sampler.validate()?;
    let (want_c, amodal) = match &md.flow.config {
        crate::weights::config::ModelConfig::Flow(f) => (f.cond_channels, f.amodal),
        _ => {
            return Err(Error::invalid(
                "pipeline.json's sparse_structure_flow_model is not a flow model",
            ))
        }
    };
    // the condition: from a file, or image + masks (host preprocessing and DINOv2 weights are
    // read and checked here, before any GPU work)
    let source = match (&cond_path, &image) {
        (Some(_), Some(_)) => return Err(Error::usage("give either --cond or --image, not both")),
        (None, None) => {
            return Err(Error::usage(
                "missing --image IMAGE --mask MASK (or --cond COND.safetensors)",
            ))
        }
        (Some(cp), None) => {
            let (cond, cond_shape) = read_tensor(cp, "cond")?;
            if cond_shape.len() != 3 || cond_shape[0] != 1 || cond_shape[2] != want_c {
                return Err(Error::format(
                    cp,
                    format!("tensor cond: shape {cond_shape:?} where [1, N, {want_c}] was expected (the model's cond_channels)"),
                ));
            }
            Source::Tokens(cond, cond_shape)
        }
        (None, Some(img)) => {
            let masks = match (&mask, &visible_mask) {
                (Some(m), None) => MaskSource::Gray(m.clone()),
                (None, Some(v)) => MaskSource::Separate {
                    visible: v.clone(),
                    occluder: occluder_mask.clone(),
                },
                (Some(_), Some(_)) => {
                    return Err(Error::usage(
                        "give either --mask or --visible-mask, not both",
                    ))
                }
                (None, None) => {
                    return Err(Error::usage(
                        "--image needs --mask MASK (or --visible-mask)",
                    ))
                }
            };
            let crop = match crop_mode.as_str() {
                "visible" => Some(crop),
                "none" => None,
                o => {
                    return Err(Error::usage(format!(
                        "--crop {o:?}: expected visible or none"
                    )))
                }
            };
            let opts = ImageOptions {
                image: img.clone(),
                masks,
                crop,
                kernel_size,
                occluder_fill: md.occluder_fill,
            };
            let inputs = prepare_image_inputs(&opts, amodal)?;
            let dpath = find_dinov2(&model, md.image_cond_model.as_deref(), dinov2.as_deref())?;
            let w = Dinov2Weights::open(&dpath)?;
            if w.config.embed_dim != want_c {
                return Err(Error::format(
                    &dpath,
                    format!(
                        "DINOv2 width {} does not match the flow model's cond_channels {want_c}",
                        w.config.embed_dim
                    ),
                ));
            }
            Source::Image(Box::new(inputs), Box::new(w))
        }
    };
    let framed = match &contacts_path {
        Some(p) => {
            let f = crate::geometry::read_contacts_in_frame(p, outside)?;
            if let Some(s) = f.summary(&p.display().to_string()) {
                // said even with --quiet: the contacts used are not the file's
                eprintln!("{s}");
            }
            Some(f)
        }
        None => None,
    };
    let contacts: Vec<[f32; 3]> = framed
        .iter()
        .flat_map(|f| f.points.iter().map(|v| v.to_array()))
        .collect();
    let noise = match &noise_path {
        Some(p) => Some(read_tensor(p, "noise")?.0),
        None => None,
    };
    let (background, carving_report) = match (&source, carving) {
        (_, None) => (
            None,
            json!({"on": false, "why": if carve_mode == crate::vision::silhouette::CarveMode::Off { "--carve off" } else { "the model folder does not ask for it" }}),
        ),
        (Source::Image(inputs, _), Some(p)) => match &inputs.amodal {
            Some(a) => (
                Some(crate::vision::silhouette::BackgroundPicture::new(a, p)?),
                json!({"on": true, "settings": p.json()}),
            ),
            None => (
                None,
                json!({"on": false, "why": "not an Amodal3R model (no masks)"}),
            ),
        },
        (Source::Tokens(..), Some(_)) => {
            (None, json!({"on": false, "why": "--cond gives no picture"}))
        }
    };
    let opts = ReconstructOptions {
        guidance: gp,
        sampler: Some(sampler),
        seed,
        noise,
        quiet,
        features_on_host: None,
        // already applied to the file's contacts above (with file and line in messages)
        contacts_outside: outside,
        stage2,
        stage2_sampler,
        background,
    };
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    let t0 = std::time::Instant::now();
    let mut preprocessing = serde_json::Value::Null;
    if let Source::Image(inputs, _) = &source {
        preprocessing = inputs.report.clone();
        if save_inputs {
            crate::conditioning::save_inputs(inputs, &out)?;
        }
    }
    let backend = BackendChoice::resolve(backend_req)?;
    backend.announce(quiet);
    crate::gpu::profiler::set_stage("condition");
    let mut rec = crate::with_backend!(backend.kind, |be| {
        let t_enc = std::time::Instant::now();
        // the weights are consumed: the CPU backend keeps their f32 vectors without a copy,
        // and they are freed before the flow model loads
        let (cond, cond_shape) = match source {
            Source::Tokens(c, s) => (c, s),
            Source::Image(inputs, w) => {
                let dino = Dinov2::load_owned(be, *w)?;
                image_condition(be, &dino, &inputs)?
            }
        };
        let enc_secs = t_enc.elapsed().as_secs_f64();
        crate::gpu::profiler::set_stage("load");
        let r = Reconstructor::from_dir(be, &md, opts.clone())?;
        let mut rec = r.reconstruct(&cond, &cond_shape, &contacts)?;
        rec.timings.insert(0, ("condition".to_string(), enc_secs));
        Ok::<_, Error>(rec)
    })?;
    rec.preprocessing = preprocessing;
    crate::gpu::profiler::set_stage("mesh");
    let mut extra = serde_json::Map::new();
    extra.insert("backend".into(), backend.json());
    extra.insert("frame".into(), json!(md_frame.name()));
    let mut carving_report = carving_report;
    if let (Some(c), Some(b)) = (&rec.carved, &opts.background) {
        carving_report["occupied_voxels_removed"] = json!(c.iter().filter(|&&v| v).count());
        let (rays, missed) = b.visible_rays_missed(&rec.logits, 2)?;
        carving_report["visible_rays"] = json!(rays);
        carving_report["visible_rays_missed"] = json!(missed);
    }
    extra.insert("background_carving".into(), carving_report);
    extra.insert(
        "contacts_outside".into(),
        match &framed {
            Some(f) => f.report_json(),
            None => json!({"policy": outside.name(), "affected": 0}),
        },
    );
    write_outputs(
        &out,
        &rec,
        &contacts,
        &MeshOptions {
            format: mesh_format,
            largest_only,
        },
        &model,
        t0.elapsed().as_secs_f64(),
        extra,
    )?;
    crate::gpu::profiler::end_stage();
    if !quiet {
        eprintln!("wrote {}", out.display());
    }
    Ok(0)
}

fn read_tensor(path: &Path, name: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let st = SafeTensors::open(path)?;
    let v = st.tensor(name)?;
    Ok((v.to_f32(), v.shape.to_vec()))
}

/// How the result's logits become `mesh.*`.
pub struct MeshOptions {
    /// `ply`, `obj` or `glb`.
    pub format: String,
    /// Mesh only the largest connected occupied region ([`crate::geometry::keep_largest_component`]).
    pub largest_only: bool,
}

/// Write mesh, occupancy.safetensors and report.json (with the `extra` keys added at its top
/// level). `occupancy.safetensors` keeps the logits (after background carving, when it ran);
/// only the meshes drop other regions.
pub fn write_outputs(
    out: &Path,
    rec: &Reconstruction,
    contacts: &[[f32; 3]],
    mesh_opts: &MeshOptions,
    model: &Path,
    total_seconds: f64,
    extra: serde_json::Map<String, serde_json::Value>,
) -> Result<()> {
    let res = rec.logits_shape[2];
    let t_mesh = std::time::Instant::now();
    let mesh_format = &mesh_opts.format;
    let mesh_of =
        |logits: &[f32], carved: &Option<Vec<bool>>| -> Result<(crate::geometry::Mesh, usize)> {
            let mut l = logits.to_vec();
            let cleared = if mesh_opts.largest_only {
                // the region as the network made it, carved voxels included
                let joined = carved.as_deref().unwrap_or(&[]);
                crate::geometry::keep_largest_component_joined(&mut l, res, 0.0, joined)
            } else {
                0
            };
            Ok((crate::geometry::marching_cubes(&l, res, 0.0)?, cleared))
        };
    let (coarse, cleared) = mesh_of(&rec.logits, &rec.carved)?;
    let mesh_path = out.join(format!("mesh.{mesh_format}"));
    // with stage 2, mesh.* is its FlexiCubes mesh and mesh_coarse.* the stage-1 surface
    let (mesh, coarse_path) = match &rec.stage2 {
        Some(s2) => {
            let p = out.join(format!("mesh_coarse.{mesh_format}"));
            crate::geometry::write_mesh(&p, &coarse)?;
            (s2.mesh.to_mesh(), Some(p))
        }
        None => (coarse.clone(), None),
    };
    crate::geometry::write_mesh(&mesh_path, &mesh)?;
    let preview_path = out.join("preview.png");
    crate::vision::image_io::save_png(&preview(&mesh, contacts)?, &preview_path)?;
    let mesh_secs = t_mesh.elapsed().as_secs_f64();
    let pts: Vec<glam::Vec3> = contacts
        .iter()
        .map(|p| glam::Vec3::from_array(*p))
        .collect();
    // contact distances to a mesh (the result's mesh is reused; the reference's is extracted only
    // when a guided pass ran)
    let dist = |m: &crate::geometry::Mesh| -> Result<serde_json::Value> {
        if pts.is_empty() {
            return Ok(serde_json::Value::Null);
        }
        if m.faces.is_empty() {
            return Ok(json!({"error": "empty mesh (no occupied voxel)"}));
        }
        let s = crate::geometry::contact_distance(m, &pts)?;
        Ok(json!({"mean": s.mean, "max": s.max, "signed_mean": s.signed_mean}))
    };
    let result_distance = dist(&mesh)?;
    let coarse_distance = if rec.stage2.is_some() {
        dist(&coarse)?
    } else {
        result_distance.clone()
    };
    let reference_distance = match &rec.reference {
        Some(r) if !pts.is_empty() => dist(&mesh_of(&r.logits, &r.carved)?.0)?,
        _ => coarse_distance.clone(),
    };
    let mut tensors: Vec<(&str, &[usize], &[f32])> = vec![
        ("logits", &rec.logits_shape, &rec.logits),
        ("latent", &rec.latent_shape, &rec.latent),
    ];
    if let Some(r) = &rec.reference {
        tensors.push(("reference.logits", &rec.logits_shape, &r.logits));
        tensors.push(("reference.latent", &rec.latent_shape, &r.latent));
    }
    write_f32(&out.join("occupancy.safetensors"), &tensors)?;
    let s = &rec.sampler;
    let g = &rec.guidance;
    let mut report = json!({
        "model": model.display().to_string(),
        "seed": rec.seed,
        "preprocessing": rec.preprocessing,
        "sampler": {"steps": s.steps, "cfg_strength": s.cfg_strength, "cfg_interval": s.cfg_interval, "batch_cfg": s.batch_cfg,
                    "rescale_t": s.rescale_t, "sigma_min": s.sigma_min},
        "guidance": {"kind": g.kind.name(), "lambda": g.lambda, "repetitions": g.repetitions,
                     "fine_radius": g.fine_radius, "coarse_radius": g.coarse_radius,
                     "applied": rec.reference.is_some()},
        "contacts": contacts,
        "sources": rec.sources,
        "energies_per_step": rec.guided.energies,
        "final_energy": {"reference": rec.final_energy_reference, "guided": rec.final_energy_guided},
        "contact_distance": {
            "reference": reference_distance,
            "result": result_distance,
            "result_coarse": coarse_distance,
        },
        "occupied_voxels": rec.logits.iter().filter(|&&l| l > 0.0).count(),
        "mesh": {"path": mesh_path.display().to_string(), "vertices": mesh.vertices.len(), "faces": mesh.faces.len(),
                 "components": mesh.components(), "closed": mesh.is_closed(), "preview": preview_path.display().to_string(),
                 "regions": if mesh_opts.largest_only { "largest" } else { "all" }, "voxels_dropped": cleared},
        "timings_s": rec.timings.iter().map(|(k, v)| (k.clone(), json!(v))).chain([("mesh".to_string(), json!(mesh_secs)), ("total".to_string(), json!(total_seconds))]).collect::<serde_json::Map<_, _>>(),
    });
    let stage2 = match &rec.stage2 {
        Some(r) => {
            let s = &r.sampler;
            json!({"ran": true, "voxels": r.voxels, "fine_voxels": r.fine_voxels,
                   "mesh_resolution": r.mesh_resolution,
                   "sampler": {"steps": s.steps, "cfg_strength": s.cfg_strength, "cfg_interval": s.cfg_interval,
                               "rescale_t": s.rescale_t, "sigma_min": s.sigma_min},
                   "mesh": {"path": mesh_path.display().to_string(), "vertices": mesh.vertices.len(),
                            "faces": mesh.faces.len(), "components": mesh.components(), "closed": mesh.is_closed()},
                   "timings_s": r.timings.iter().map(|(k, v)| (k.clone(), json!(v))).collect::<serde_json::Map<_, _>>(),
                   "coarse_mesh": {"path": coarse_path.as_ref().map(|p| p.display().to_string()),
                                   "vertices": coarse.vertices.len(), "faces": coarse.faces.len()}})
        }
        None => json!({"ran": false, "why": rec.stage2_skipped}),
    };
    if let Some(m) = report.as_object_mut() {
        m.insert("stage2".into(), stage2);
        m.extend(extra);
    }
    let rp = out.join("report.json");
    std::fs::write(&rp, serde_json::to_string_pretty(&report).expect("json"))
        .map_err(|e| Error::io(&rp, e))?;
    Ok(())
}

/// Side of one view of `preview.png`.
const PREVIEW_SIDE: usize = 320;

/// `preview.png`: the mesh (generator frame) from three TRELLIS-framed views (yaw 30°, 150°,
/// 270°, pitch 20°) with the CPU renderer, the contacts as yellow crosses; dark gray tiles for an
/// empty mesh.
fn preview(mesh: &crate::geometry::Mesh, contacts: &[[f32; 3]]) -> Result<crate::vision::Image8> {
    use crate::render::camera::{TRELLIS_FOV_DEG, TRELLIS_RADIUS};
    use crate::render::{Camera, Renderer, SceneObject};
    let pts: Vec<glam::Vec3> = contacts
        .iter()
        .map(|p| glam::Vec3::from_array(*p))
        .collect();
    let mut tiles = Vec::new();
    for yaw in [30f32, 150.0, 270.0] {
        let cam = Camera::trellis(
            yaw.to_radians(),
            20f32.to_radians(),
            TRELLIS_RADIUS,
            TRELLIS_FOV_DEG,
            PREVIEW_SIDE,
            PREVIEW_SIDE,
        )?;
        if mesh.faces.is_empty() {
            tiles.push(crate::synthetic::panel::blank(PREVIEW_SIDE));
            continue;
        }
        let mut img = Renderer::Cpu
            .render(
                &cam,
                &[SceneObject {
                    mesh,
                    colour: [0.75, 0.75, 0.78],
                    id: 1,
                }],
            )?
            .image();
        crate::synthetic::panel::draw_contacts(&mut img, &cam, &pts);
        tiles.push(img);
    }
    Ok(crate::synthetic::panel::compose(&tiles))
}
