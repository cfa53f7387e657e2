//! `contactgen bench synthetic`: the paper's synthetic experiment ([`crate::synthetic`]).

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendKind, BackendRequest};
use crate::render::{GpuRenderer, Renderer};
use crate::synthetic::scene::ContactRegion;
use crate::synthetic::{Condition, Method, SyntheticOptions};
use crate::{Error, Result};
use std::path::PathBuf;

pub const HELP: &str = "\
contactgen bench synthetic --model DIR --meshes DIR [--objects N] [--seed S] --out DIR
  --model DIR            model folder (pipeline.json + checkpoints + DINOv2 weights)
  --meshes DIR           manifest.json + unit/*.ply (shared/data/meshes), or a folder of meshes
  --objects N            the first N objects (default all)    --seed S   (default 0)
  --out DIR              results.json, table.md, objects/<id>/{input,mask,panel_*}.png, meshes
  --occluder right|halfplane   the right half (default) or a seeded half-plane through the centre
  --methods LIST         of none,voxel,latent,feature,box (default all), and gt-voxels: the GT's
                         own occupancy in the generator frame at the model's resolution, mapped
                         back (the frame's ceiling; needs a network method beside it)
  --conditions LIST      of oracle,visible (default both)
  --steps N              sampler steps (default: pipeline.json)
  --cfg W                CFG strength (default: pipeline.json)
  --rescale-t R          the sampler's time warp (default: pipeline.json)
  --side N               render side in pixels (default 518)
  --samples N            surface samples per mesh for CD / F-score (default 100000)
  --contacts N           contacts per object (default 10)
  --contacts-on hidden|unobserved   hidden by the depth buffer (default), or also behind the occluder
  --crop-fraction F  --crop-left-offset F   the visible-part crop (0.68, 0)
  --components largest|all   score the largest connected occupied region of each prediction
                         (default, as reconstruct meshes it) or every region
  --erode-kernel N       dilation of the occluded mask (default 3)
  --carve auto|on|off    background carving of the predictions, as reconstruct's (default auto:
                         as the model's pipeline.json says)
  --dinov2 PATH          DINOv2 weights (default: in --model)
  --backend auto|gpu|cpu networks and renderer; auto (default): the GPU on a hardware adapter,
                         the CPU backend on a software one (lavapipe ...) or with none   --quiet
";

fn list<T>(s: &str, parse: impl Fn(&str) -> Result<T>) -> Result<Vec<T>> {
    s.split(',')
        .map(|p| p.trim())
        .filter(|p| !p.is_empty())
        .map(parse)
        .collect()
}

pub fn run(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &["quiet", "help"])?;
    if a.flag("help") {
        print!("{HELP}");
        return Ok(0);
    }
    let mut o = SyntheticOptions {
        model: PathBuf::from(a.require("model")?),
        meshes: PathBuf::from(a.require("meshes")?),
        out: PathBuf::from(a.require("out")?),
        ..SyntheticOptions::default()
    };
    o.objects = a.parse_opt("objects")?;
    o.seed = a.parse_or("seed", 0)?;
    o.occluder = a.get("occluder").unwrap_or("right").to_string();
    if let Some(s) = a.get("methods") {
        o.methods = list(s, Method::parse)?;
    }
    if let Some(s) = a.get("conditions") {
        o.conditions = list(s, Condition::parse)?;
    }
    o.steps = a.parse_opt("steps")?;
    o.cfg = a.parse_opt("cfg")?;
    // checked with the other sampler settings (`SamplerParams::validate`)
    o.rescale_t = a.parse_opt("rescale-t")?;
    o.side = a.parse_or("side", o.side)?;
    o.samples = a.parse_or("samples", o.samples)?;
    o.contacts = a.parse_or("contacts", o.contacts)?;
    o.contacts_on = ContactRegion::parse(a.get("contacts-on").unwrap_or("hidden"))?;
    o.crop.fraction = a.parse_or("crop-fraction", o.crop.fraction)?;
    o.crop.left_offset = a.parse_or("crop-left-offset", o.crop.left_offset)?;
    o.kernel_size = a.parse_or("erode-kernel", o.kernel_size)?;
    o.dinov2 = a.get("dinov2").map(PathBuf::from);
    o.quiet = a.flag("quiet");
    o.largest_only = match a.get("components").unwrap_or("largest") {
        "largest" => true,
        "all" => false,
        c => {
            return Err(crate::Error::usage(format!(
                "--components {c:?}: expected largest or all"
            )))
        }
    };
    o.carve = crate::vision::silhouette::CarveMode::parse(a.get("carve").unwrap_or("auto"))?;
    let request = BackendRequest::parse(a.get("backend").unwrap_or("auto"))?;
    a.finish()?;
    if !a.positional.is_empty() {
        return Err(Error::usage(format!(
            "bench synthetic: unexpected argument {:?}\n{HELP}",
            a.positional[0]
        )));
    }
    let backend = BackendChoice::resolve(request)?;
    backend.announce(o.quiet);
    match backend.kind {
        BackendKind::Cpu => {
            crate::synthetic::run(&crate::ops::CpuBackend, &Renderer::Cpu, &o)?;
        }
        BackendKind::Gpu => {
            let gpu = crate::gpu::GpuBackend::new()?;
            let r = Renderer::Gpu(GpuRenderer::new(&gpu.ctx)?);
            crate::synthetic::run(&gpu, &r, &o)?;
        }
    }
    if !o.quiet {
        eprintln!(
            "wrote {} and {}",
            o.out.join("results.json").display(),
            o.out.join("table.md").display()
        );
    }
    Ok(0)
}
