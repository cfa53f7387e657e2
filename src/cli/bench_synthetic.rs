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
  --seeds LIST           several seeds instead (e.g. 0-7 or 0,3,5-6): each seed's run in
                         OUT/seed-S/, and OUT/results.json + table.md pooled over them (every
                         object and seed a row), with each method's CD-L1 per seed and its
                         paired difference to the first method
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
    let seeds = a.get("seeds").map(parse_seeds).transpose()?;
    if seeds.is_some() && a.get("seed").is_some() {
        return Err(Error::usage("--seed and --seeds: give one of them"));
    }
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
    let seeds = seeds.unwrap_or_default();
    match backend.kind {
        BackendKind::Cpu => run_seeds(&crate::ops::CpuBackend, &Renderer::Cpu, &o, &seeds)?,
        BackendKind::Gpu => {
            let gpu = crate::gpu::GpuBackend::new()?;
            let r = Renderer::Gpu(GpuRenderer::new(&gpu.ctx)?);
            run_seeds(&gpu, &r, &o, &seeds)?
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

/// `--seeds`: a comma list of seeds and inclusive ranges `A-B`, in the order given, each seed
/// once.
fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let bad = |why: &str| Error::usage(format!("--seeds {s:?}: {why} (e.g. 0-7 or 0,3,5-6)"));
    let mut out: Vec<u64> = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let num = |x: &str| x.trim().parse::<u64>().map_err(|_| bad("not a seed"));
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => (num(part)?, num(part)?),
        };
        if a > b {
            return Err(bad("a range must run upwards"));
        }
        if b - a >= 1000 || out.len() + (b - a) as usize >= 1000 {
            return Err(bad("at most 1000 seeds"));
        }
        for v in a..=b {
            if out.contains(&v) {
                return Err(bad(&format!("seed {v} twice")));
            }
            out.push(v);
        }
    }
    if out.is_empty() {
        return Err(bad("no seed"));
    }
    Ok(out)
}

/// One run at `o.seed` (`seeds` empty), or one per seed into `OUT/seed-S/` and the pooled
/// `OUT/results.json` and `OUT/table.md`.
fn run_seeds<B: crate::backend::Backend>(
    be: &B,
    renderer: &Renderer<'_>,
    o: &SyntheticOptions,
    seeds: &[u64],
) -> Result<()> {
    if seeds.is_empty() {
        crate::synthetic::run(be, renderer, o)?;
        return Ok(());
    }
    let mut rows = Vec::new();
    let mut first: Option<serde_json::Value> = None;
    for &s in seeds {
        let one = SyntheticOptions {
            seed: s,
            out: o.out.join(format!("seed-{s}")),
            ..o.clone()
        };
        let res = crate::synthetic::run(be, renderer, &one)?;
        for r in res["rows"].as_array().into_iter().flatten() {
            let mut r = r.clone();
            r["seed"] = s.into();
            rows.push(r);
        }
        first.get_or_insert(res);
    }
    let first = first.expect("at least one seed");
    let mut protocol = first["protocol"].clone();
    protocol["seed"] = serde_json::Value::Null;
    protocol["seeds"] = seeds.into();
    let n_obj = first["objects"].as_array().map_or(0, |v| v.len());
    let mut notes: Vec<String> = protocol["notes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|v| v.as_str().map(str::to_string))
        .collect();
    let pooled =
        format!(
        "{n_obj} objects from {} × {} seeds ({}), pooled: every object and seed one row (object i \
         at seed S is rendered and sampled with seed S + i); each seed's own run in seed-S/",
        o.meshes.display(),
        seeds.len(),
        seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
    );
    match notes.first_mut() {
        Some(n) => *n = pooled,
        None => notes.push(pooled),
    }
    protocol["notes"] = notes.clone().into();
    // the order of the one-seed tables (`synthetic::run`'s)
    let methods: Vec<&str> = o.methods.iter().map(|m| m.name()).collect();
    let conditions: Vec<&str> = o.conditions.iter().map(|c| c.name()).collect();
    // the per-seed section goes before the paper's reference block
    let mut md = crate::synthetic::table::table_md(&rows, &methods, &conditions, &notes);
    let per_seed = crate::synthetic::table::seeds_md(&rows, &methods, &conditions, seeds);
    md.insert_str(md.find("## reference").unwrap_or(md.len()), &per_seed);
    let tp = o.out.join("table.md");
    std::fs::write(&tp, md).map_err(|e| Error::io(&tp, e))?;
    let results = serde_json::json!({ "protocol": protocol, "rows": rows });
    let rp = o.out.join("results.json");
    std::fs::write(&rp, serde_json::to_string_pretty(&results).expect("json"))
        .map_err(|e| Error::io(&rp, e))?;
    Ok(())
}
