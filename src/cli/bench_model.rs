//! `contactgen bench model` and `contactgen bench reconstruct`: full-size models with random
//! weights built in memory (the released L configurations), timed on the current adapter (or the
//! CPU reference with `--backend cpu`), with peak device memory where the backend tracks it.

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendKind, BackendRequest};
use crate::backend::{Backend, TensorInfo};
use crate::flow::rng::Rng;
use crate::flow::SamplerParams;
use crate::guidance::{GuidanceKind, GuidanceParams};
use crate::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use crate::models::random::{
    full_flow_json, vae_json, write_random_checkpoint, write_random_checkpoint_with,
};
use crate::models::{Decoder, FlowModel};
use crate::pipeline::{ReconstructOptions, Reconstructor};
use crate::weights::Checkpoint;
use crate::Result;
use serde_json::json;
use std::time::Instant;

fn mib(b: u64) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

fn peak<B: Backend>(be: &B) -> serde_json::Value {
    match be.memory_stats() {
        Some((_, p)) => json!(mib(p)),
        None => serde_json::Value::Null,
    }
}

/// The process's peak resident set so far (`VmHWM` of /proc/self/status), MiB; None where the
/// system has no such file. It only grows: run one model per process (`--skip`) for per-model
/// peaks, as upstream_bench.py does.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Reset the process's peak resident set (`VmHWM`) to the current one (writes 5 to
/// /proc/self/clear_refs; a no-op where that is refused). The rows call it after writing their
/// random checkpoint to disk, so that a row's peak is that of loading the file and running the
/// model, as a user's run with a real checkpoint, not that of generating the random weights.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Reset both peaks a row reports, the backend's device memory and the process's RSS
/// ([`reset_peak_rss`]): called between writing a row's random checkpoint and loading it.
pub fn reset_peaks<B: Backend>(be: &B) {
    be.reset_peak_memory();
    reset_peak_rss();
}

/// A scratch folder for the rows' random checkpoints, removed when dropped.
struct ScratchDir(std::path::PathBuf);

impl ScratchDir {
    fn new() -> Result<Self> {
        let d = std::env::temp_dir().join(format!("contactgen-bench-{}", std::process::id()));
        std::fs::create_dir_all(&d).map_err(|e| crate::Error::io(&d, e))?;
        Ok(ScratchDir(d))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A result row: what ran, seconds, the backend's peak device memory and the process's peak RSS.
fn row<B: Backend>(be: &B, what: String, model: String, seconds: f64) -> serde_json::Value {
    json!({"what": what, "model": model, "seconds": seconds, "peak_mib": peak(be),
           "peak_rss_mib": peak_rss_mib()})
}

/// [`row`] of `times` (one per timed call, `--repeats`): `seconds` is the fastest (as
/// upstream_bench.py reports its `min`), `all_seconds` every one.
fn row_of<B: Backend>(be: &B, what: String, model: String, times: &[f64]) -> serde_json::Value {
    let mut r = row(
        be,
        what,
        model,
        times.iter().copied().fold(f64::INFINITY, f64::min),
    );
    r["all_seconds"] = json!(times);
    r
}

/// Run `f` `repeats` times, returning each call's wall time in seconds.
fn time_calls(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            f()?;
            Ok(t0.elapsed().as_secs_f64())
        })
        .collect()
}

fn report(rows: &[serde_json::Value], as_json: bool) {
    if as_json {
        println!("{}", serde_json::to_string_pretty(rows).expect("json"));
        return;
    }
    for r in rows {
        let mem = |k: &str| {
            r[k].as_f64()
                .map(|p| format!("{p:.0} MiB"))
                .unwrap_or_else(|| "n/a".into())
        };
        println!(
            "{:<42} {:>10.3} s   peak device {}   peak RSS {}",
            r["what"].as_str().unwrap_or(""),
            r["seconds"].as_f64().unwrap_or(0.0),
            mem("peak_mib"),
            mem("peak_rss_mib")
        );
        if let Some(all) = r["all_seconds"].as_array().filter(|a| a.len() > 1) {
            let all: Vec<String> = all
                .iter()
                .map(|t| format!("{:.3}", t.as_f64().unwrap_or(0.0)))
                .collect();
            println!("{:<42} (fastest of {} s)", "", all.join(", "));
        }
    }
}

/// `bench model [--backend auto|gpu|cpu|both] [--amodal] [--backward] [--blocks N]
/// [--repeats N] [--skip dinov2,flow,decoder] [--json]` (default auto,
/// [`super::backend_choice`]); `--repeats N` times each model N times and reports the fastest
/// (every time is in the row's `all_seconds`; upstream_bench.py's `--repeats`); `both` runs
/// every model on the GPU adapter and then on the CPU path and adds a row with the CPU / GPU time
/// ratio per model (issue 4's same-run comparison). `--backward` adds a row for the DiT forward
/// with a tape + `backward_input` (the guided step: a gradient on v and on the two
/// feature-guidance taps); `--blocks N` builds the DiT (and the ViT) with N blocks at full width,
/// for partial runs (upstream_bench.py's `--blocks`). `--stage2 [--voxels N]` adds the stage-2
/// rows ([`super::bench_stage2`]: SLat flow forward at N sites, default 20000, mesh decoder,
/// FlexiCubes at 256³); `--skip flow,decoder,dinov2 --stage2` runs only those.
pub fn run_model(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &["json", "amodal", "backward", "stage2"])?;
    let backend = a.get("backend").unwrap_or("auto").to_string();
    let request = if backend == "both" {
        None
    } else {
        Some(BackendRequest::parse(&backend).map_err(|_| {
            crate::Error::usage(format!(
                "--backend {backend:?}: expected auto, gpu, cpu or both"
            ))
        })?)
    };
    let as_json = a.flag("json");
    let amodal = a.flag("amodal");
    let opts = ModelBench {
        amodal,
        backward: a.flag("backward"),
        blocks: a.parse_opt("blocks")?,
        repeats: a.parse_or("repeats", 1usize)?,
        stage2: a
            .flag("stage2")
            .then(|| a.parse_or("voxels", 20_000usize))
            .transpose()?,
    };
    if opts.stage2.is_some_and(|v| v == 0 || v > 64 * 64 * 64) {
        return Err(crate::Error::usage("--voxels must be in 1..=262144"));
    }
    if opts.repeats == 0 {
        return Err(crate::Error::usage("--repeats must be at least 1"));
    }
    if opts.blocks == Some(0) {
        return Err(crate::Error::usage("--blocks must be at least 1"));
    }
    let skip: Vec<String> = a
        .get("skip")
        .unwrap_or("")
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    a.finish()?;
    let kinds = match request {
        None => {
            eprintln!("backend: gpu, then cpu (--backend both)");
            vec![BackendKind::Gpu, BackendKind::Cpu]
        }
        Some(r) => {
            let c = BackendChoice::resolve(r)?;
            c.announce(false);
            vec![c.kind]
        }
    };
    let mut per_kind = Vec::new();
    for kind in kinds {
        let rows = crate::with_backend!(kind, |be| bench_model(be, &opts, &skip))?;
        if !as_json {
            report(&rows, false);
        }
        per_kind.push(rows);
    }
    let mut rows: Vec<serde_json::Value> = per_kind.concat();
    if let [gpu, cpu] = per_kind.as_slice() {
        for (g, c) in gpu.iter().zip(cpu) {
            let (gs, cs) = (g["seconds"].as_f64(), c["seconds"].as_f64());
            if let (Some(gs), Some(cs)) = (gs, cs) {
                let r = json!({"what": format!("CPU / GPU time: {}", g["model"].as_str().unwrap_or("")),
                               "ratio": cs / gs, "gpu_seconds": gs, "cpu_seconds": cs});
                if !as_json {
                    println!("{:<60} {:>8.2}×", r["what"].as_str().unwrap_or(""), cs / gs);
                }
                rows.push(r);
            }
        }
    }
    if as_json {
        report(&rows, true);
    }
    Ok(0)
}

/// What `bench model` runs.
struct ModelBench {
    amodal: bool,
    backward: bool,
    blocks: Option<usize>,
    /// `--repeats N`: timed calls per model (the row keeps the fastest).
    repeats: usize,
    /// `--stage2 [--voxels N]`: the stage-2 rows at N sites ([`super::bench_stage2`]).
    stage2: Option<usize>,
}

fn bench_model<B: Backend>(
    be: &B,
    opts: &ModelBench,
    skip: &[String],
) -> Result<Vec<serde_json::Value>> {
    let amodal = opts.amodal;
    let mut rows = Vec::new();
    let name = be.name();
    let blocks_note = opts
        .blocks
        .map(|n| format!(", {n} blocks"))
        .unwrap_or_default();
    if !skip.iter().any(|s| s == "flow") {
        let mut flow_cfg = full_flow_json(amodal);
        if let Some(n) = opts.blocks {
            flow_cfg["args"]["num_blocks"] = json!(n);
        }
        // written to disk and loaded as a user's checkpoint is (memory-mapped, each tensor's
        // pages released once on the backend)
        let scratch = ScratchDir::new()?;
        let path = scratch.0.join("random_ss_flow_L");
        write_random_checkpoint(&path, &flow_cfg, 1)?;
        reset_peaks(be);
        let ck = Checkpoint::open(&path)?;
        let m = FlowModel::load(be, &ck)?;
        drop(ck);
        drop(scratch);
        let n = m.expected_cond_len().unwrap_or(1374);
        let cond = if amodal {
            amodal_random_cond(2)
        } else {
            Rng::new(2).normals(n * 1024)
        };
        let pc = m.prepare_cond(be, &cond, &[1, n, 1024])?;
        let x = be.upload(&[1, 8, 16, 16, 16], &Rng::new(3).normals(8 * 4096))?;
        be.download(&x)?;
        let times = time_calls(opts.repeats, || {
            let v = m.forward(be, &x, &[500.0], &pc, &[], false)?.v;
            be.download(&v)?;
            Ok(())
        })?;
        let family = if amodal { "Amodal3R" } else { "TRELLIS" };
        let model = format!("DiT forward ({family}, L, 4096 tok, {n} cond{blocks_note})");
        rows.push(row_of(be, format!("{model} [{name}]"), model, &times));
        if opts.backward {
            // the guided step: forward with a tape and the feature taps, then the gradient
            // w.r.t. x of a seed on v and on both tapped blocks
            let taps = m.feature_blocks();
            be.reset_peak_memory();
            let times = time_calls(opts.repeats, || {
                let out = m.forward(be, &x, &[500.0], &pc, &taps, true)?;
                let tape = out.tape.as_ref().expect("recorded");
                let seed = |s: u64, shape: &[usize]| {
                    be.upload(shape, &Rng::new(s).normals(shape.iter().product()))
                };
                let gv = seed(11, out.v.shape())?;
                let mut gb = Vec::new();
                for (i, h) in out.block_out.iter().enumerate() {
                    if let Some(h) = h {
                        gb.push((i, seed(12 + i as u64, h.shape())?));
                    }
                }
                let dx = m.backward_input(be, tape, &pc, Some(&gv), &gb)?;
                be.download(&dx)?;
                Ok(())
            })?;
            let model = format!(
                "DiT forward + backward_input ({family}, L, 4096 tok, {n} cond{blocks_note})"
            );
            rows.push(row_of(be, format!("{model} [{name}]"), model, &times));
        }
    }
    if !skip.iter().any(|s| s == "decoder") {
        let scratch = ScratchDir::new()?;
        let path = scratch.0.join("random_ss_dec");
        write_random_checkpoint(&path, &vae_json(true, &[512, 128, 32]), 4)?;
        reset_peaks(be);
        let ck = Checkpoint::open(&path)?;
        let d = Decoder::load(be, &ck)?;
        drop(ck);
        drop(scratch);
        let z = be.upload(&[1, 8, 16, 16, 16], &Rng::new(5).normals(8 * 4096))?;
        be.download(&z)?;
        let times = time_calls(opts.repeats, || {
            let y = d.forward(be, &z)?;
            be.download(&y)?;
            Ok(())
        })?;
        let model = "decoder forward 16³×8 → 64³".to_string();
        rows.push(row_of(be, format!("{model} [{name}]"), model, &times));
    }
    if !skip.iter().any(|s| s == "dinov2") {
        let mut cfg = Dinov2Config::vitl14_reg();
        if let Some(n) = opts.blocks {
            cfg.depth = n;
        }
        let scratch = ScratchDir::new()?;
        let stem = scratch.0.join("random_dinov2");
        Dinov2Weights::random(cfg, 6).save_hub(&stem)?;
        reset_peaks(be);
        let w = Dinov2Weights::open(&stem.with_extension("safetensors"))?;
        let m = Dinov2::load_owned(be, w)?;
        drop(scratch);
        let img = Rng::new(7).normals(3 * 518 * 518);
        let times = time_calls(opts.repeats, || {
            let c = m.condition(be, &img, 518)?;
            be.download(&c)?;
            Ok(())
        })?;
        let model = format!("DINOv2 ViT-L/14-reg forward 518²{blocks_note}");
        rows.push(row_of(be, format!("{model} [{name}]"), model, &times));
    }
    if let Some(voxels) = opts.stage2 {
        rows.extend(super::bench_stage2::rows(
            be,
            amodal,
            voxels,
            |what, secs| {
                let model = what
                    .rsplit_once(" [")
                    .map_or(what.clone(), |(m, _)| m.to_string());
                row(be, what, model, secs)
            },
        )?);
    }
    Ok(rows)
}

/// `bench reconstruct [--backend auto|gpu|cpu] [--steps N] [--contacts K]
/// [--only unguided|feature|stage2] [--stage2-steps N] [--voxels N] [--json]`: full-size Amodal3R
/// (random weights): one unguided sample and one feature-guided sample; `--only stage2` the
/// stage-2 sample instead ([`super::bench_stage2::sample_row`], default 20000 voxels).
pub fn run_reconstruct(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &["json"])?;
    let request = BackendRequest::parse(a.get("backend").unwrap_or("auto"))?;
    let as_json = a.flag("json");
    let steps: usize = a.parse_or("steps", 12)?;
    let k: usize = a.parse_or("contacts", 10)?;
    let only = a.get("only").map(|s| s.to_string());
    let stage2_steps: Option<usize> = a.parse_opt("stage2-steps")?;
    let voxels: usize = a.parse_or("voxels", 20_000)?;
    a.finish()?;
    let which = match only.as_deref() {
        None => [true, true],
        Some("unguided") => [true, false],
        Some("feature") => [false, true],
        Some("stage2") => [false, false],
        Some(o) => {
            return Err(crate::Error::usage(format!(
                "--only {o:?}: expected unguided, feature or stage2"
            )))
        }
    };
    if voxels == 0 || voxels > 64 * 64 * 64 {
        return Err(crate::Error::usage("--voxels must be in 1..=262144"));
    }
    let choice = BackendChoice::resolve(request)?;
    choice.announce(false);
    if only.as_deref() == Some("stage2") {
        let cond = amodal_random_cond(2);
        let row = crate::with_backend!(choice.kind, |be| super::bench_stage2::sample_row(
            be,
            voxels,
            stage2_steps,
            &cond
        ))?;
        report(&[row], as_json);
        return Ok(0);
    }
    let rows = crate::with_backend!(choice.kind, |be| bench_reconstruct(be, steps, k, which))?;
    report(&rows, as_json);
    Ok(0)
}

fn bench_reconstruct<B: Backend>(
    be: &B,
    steps: usize,
    k: usize,
    which: [bool; 2],
) -> Result<Vec<serde_json::Value>> {
    // removed when the rows are done (it used to be left behind)
    let scratch = ScratchDir::new()?;
    let dir = scratch.0.clone();
    // written to files and opened as a user's model folder is (memory-mapped, each tensor's
    // pages released once loaded): held in memory instead, the fp16 bytes of the DiT stayed
    // resident for the whole run and counted in every row's peak RSS
    let flow_stem = dir.join("random_amodal_flow_L");
    write_random_checkpoint(&flow_stem, &full_flow_json(true), 1)?;
    let flow = Checkpoint::open(&flow_stem)?;
    // the reference shape must have a surface (contacts need drag sources), but a random DiT's
    // latent can drive every logit negative (a +0.5 output bias was not enough: the guided row
    // failed on an empty reference). A zero output conv with bias +1 makes every logit +1 for any
    // latent: the reference fills the grid and its surface is the grid border. The decoder still
    // runs every convolution, so time and memory are those of the real one.
    let dec_stem = dir.join("random_ss_dec");
    write_random_checkpoint_with(
        &dec_stem,
        &vae_json(true, &[512, 128, 32]),
        4,
        &[("out_layer.2.weight", 0.0), ("out_layer.2.bias", 1.0)],
    )?;
    let dec = Checkpoint::open(&dec_stem)?;
    let md = crate::pipeline::ModelDir {
        dir: dir.clone(),
        pipeline: json!({}),
        flow,
        decoder: dec,
        encoder: None,
        sampler: SamplerParams {
            steps,
            ..SamplerParams::amodal3r()
        },
        image_cond_model: None,
        frame: crate::pipeline::GeneratorFrame::Object,
        occluder_fill: None,
        stage2: crate::stage2::Stage2Files::Absent("bench".to_string()),
        carving: None,
    };
    let cond = amodal_random_cond(2);
    let mut rng = Rng::new(9);
    let contacts: Vec<[f32; 3]> = (0..k)
        .map(|_| {
            [
                (rng.uniform() - 0.5) as f32 * 0.8,
                (rng.uniform() - 0.5) as f32 * 0.8,
                (rng.uniform() - 0.5) as f32 * 0.8,
            ]
        })
        .collect();
    let mut rows = Vec::new();
    let name = be.name();
    for ((label, kind, cts), run) in [
        ("unguided", GuidanceKind::None, vec![]),
        ("feature-guided", GuidanceKind::Feature, contacts),
    ]
    .into_iter()
    .zip(which)
    {
        if !run {
            continue;
        }
        // the row's peaks are those of loading and sampling, as in a user's run: not those of
        // generating the random checkpoints above, nor the previous row's
        reset_peaks(be);
        let opts = ReconstructOptions {
            guidance: GuidanceParams::defaults(kind),
            ..Default::default()
        };
        let r = Reconstructor::from_dir(be, &md, opts)?;
        let t0 = Instant::now();
        let out = r.reconstruct(&cond, &[1, 4112, 1024], &cts)?;
        let row = json!({"what": format!("{label} sample, Amodal3R L, {steps} steps, {} contacts [{name}]", cts.len()),
                         "seconds": t0.elapsed().as_secs_f64(), "peak_mib": peak(be),
                         "peak_rss_mib": peak_rss_mib(),
                         "timings": out.timings.iter().map(|(a, b)| json!([a, b])).collect::<Vec<_>>()});
        // print each row as it completes (full-size samples take long on CPU adapters)
        eprintln!("{row}");
        rows.push(row);
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(rows)
}

/// A random full-size Amodal3R condition `[1, 4112, 1024]`: normal image tokens, and mask-ratio
/// rows filled with ratios in [0, 1] (a negative visibility ratio has no key bias ln(w + 1e-6)).
fn amodal_random_cond(seed: u64) -> Vec<f32> {
    let c = 1024;
    let mut cond = Rng::new(seed).normals(4112 * c);
    let mut rng = Rng::new(seed + 1);
    for row in cond[crate::models::flow::AMODAL_IMAGE_TOKENS * c..].chunks_mut(c) {
        row.fill(rng.uniform() as f32);
    }
    cond
}
