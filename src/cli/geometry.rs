//! The geometry subcommands: `eval`, `contacts fps|transform`, `mesh`, and `bench eval`.

use super::args::Args;
use crate::geometry::{
    self, contact_distance, evaluate, frames, marching_cubes, mesh_from_binary, read_contacts,
    read_mesh, volumetric_iou, write_contacts, write_mesh, Mesh,
};
use crate::{Error, Result};
use glam::Mat4;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub const EVAL_USAGE: &str = "\
usage: contactgen eval --pred P --gt G [--contacts C] [--frame unit|metric] [--samples N]
                       [--seed S] [--iou] [--json]
  metrics of a predicted mesh against a ground truth (evaluation.md): CD-L1, CD-L2, F@0.01,
  F@0.02, F@0.05, contact distance (mean, max, signed mean when the prediction is closed) and, with
  --iou, volumetric IoU on 128³ over [-0.5, 0.5]³. --frame names the frame both meshes are in
  (default unit); N = 100000 samples per mesh, seed 0.
";

pub const CONTACTS_USAGE: &str = "\
usage: contactgen contacts fps --in C --k K [--seed S] [--out O]
       contactgen contacts transform --in C (--pose FILE | --scale S) [--scale S] [--inverse] [--out O]
  fps: farthest point sampling of K contact points (seeded, deterministic).
  transform: p' = S · M · p with M from FILE (16 numbers: 4×4 row-major; 7: x y z qx qy qz qw;
  8: … scale, i.e. s·(R p + t)); --inverse applies the inverse. Without --out, points go to stdout.
";

pub const MESH_USAGE: &str = "\
usage: contactgen mesh --logits occupancy.safetensors --out mesh.(ply|obj|glb|gltf)
                       [--tensor NAME] [--level L] [--binary]
  marching cubes of an F32 logits tensor [1,1,R,R,R] or [R,R,R] at level L (default 0; inside =
  logit > L); --binary meshes the occupancy (logit > L) instead of interpolating the logits.
";

fn wants_help(args: &[String]) -> bool {
    args.iter()
        .any(|a| a == "--help" || a == "-h" || a == "help")
}

/// `contactgen eval`.
pub fn eval(argv: &[String]) -> Result<i32> {
    if wants_help(argv) {
        print!("{EVAL_USAGE}");
        return Ok(0);
    }
    let a = Args::parse(argv, &["json", "iou"])?;
    let pred_path = a.require("pred")?.to_string();
    let gt_path = a.require("gt")?.to_string();
    let contacts = a.get("contacts").map(|s| s.to_string());
    let frame = a.get("frame").unwrap_or("unit").to_string();
    if frame != "unit" && frame != "metric" {
        return Err(Error::usage(format!(
            "--frame must be unit or metric, got {frame:?}"
        )));
    }
    let samples: usize = a.parse_or("samples", 100_000)?;
    let seed: u64 = a.parse_or("seed", 0)?;
    let json = a.flag("json");
    let iou = a.flag("iou");
    a.finish()?;
    if !a.positional.is_empty() {
        return Err(Error::usage(format!(
            "eval takes no positional arguments, got {:?}",
            a.positional
        )));
    }
    if samples == 0 {
        return Err(Error::usage("--samples must be at least 1"));
    }
    let pred = read_mesh(&pred_path)?;
    let gt = read_mesh(&gt_path)?;
    let m = evaluate(&pred, &gt, samples, seed)?;
    let cstats = match &contacts {
        Some(c) => {
            let pts = read_contacts(c)?;
            Some(contact_distance(&pred, &pts)?)
        }
        None => None,
    };
    let iou_v = iou.then(|| volumetric_iou(&pred, &gt, 128));
    if json {
        let mut o = serde_json::json!({
            "frame": frame,
            "pred": pred_path,
            "gt": gt_path,
            "samples": samples,
            "seed": seed,
            "CD-L1": m.cd_l1,
            "CD-L2": m.cd_l2,
            "F@0.01": m.f_001,
            "F@0.02": m.f_002,
            "F@0.05": m.f_005,
            "precision": m.precision,
            "recall": m.recall,
        });
        if let Some(c) = &cstats {
            o["contact distance"] = serde_json::json!(c.mean);
            o["contact distance max"] = serde_json::json!(c.max);
            o["contact distance signed mean"] = serde_json::json!(c.signed_mean);
            o["contacts"] = serde_json::json!(contacts);
            o["contact count"] = serde_json::json!(c.distances.len());
        }
        if let Some(v) = iou_v {
            o["Volumetric IoU"] = serde_json::json!(v);
        }
        println!("{}", serde_json::to_string_pretty(&o).expect("JSON value"));
    } else {
        println!("pred: {pred_path}");
        println!("gt: {gt_path}");
        println!("samples: {samples} per mesh (seed {seed})");
        println!("CD-L1 ({frame} frame): {:.6}", m.cd_l1);
        println!("CD-L2 ({frame} frame): {:.6e}", m.cd_l2);
        for (k, name) in ["F@0.01", "F@0.02", "F@0.05"].iter().enumerate() {
            let f = [m.f_001, m.f_002, m.f_005][k];
            println!(
                "{name} ({frame} frame): {f:.4} (precision {:.4}, recall {:.4})",
                m.precision[k], m.recall[k]
            );
        }
        if let Some(c) = &cstats {
            println!(
                "contact distance ({frame} frame, {} points): {:.6}",
                c.distances.len(),
                c.mean
            );
            println!("contact distance max ({frame} frame): {:.6}", c.max);
            match c.signed_mean {
                Some(s) => println!("contact distance signed mean ({frame} frame): {s:.6}"),
                None => println!(
                    "contact distance signed mean ({frame} frame): n/a (prediction is not closed)"
                ),
            }
        }
        if let Some(v) = iou_v {
            println!("Volumetric IoU (128³ over [-0.5, 0.5]³): {v:.4}");
        }
    }
    Ok(0)
}

/// `contactgen contacts fps|transform`.
pub fn contacts(argv: &[String]) -> Result<i32> {
    let Some(sub) = argv.first() else {
        print!("{CONTACTS_USAGE}");
        return Ok(2);
    };
    if wants_help(argv) {
        print!("{CONTACTS_USAGE}");
        return Ok(0);
    }
    let a = Args::parse(&argv[1..], &["inverse"])?;
    let input = a.require("in")?.to_string();
    let (points, comment) = match sub.as_str() {
        "fps" => {
            let k: usize = a
                .parse_opt("k")?
                .ok_or_else(|| Error::usage("missing required option --k"))?;
            let seed: u64 = a.parse_or("seed", 0)?;
            let out = a.get("out").map(PathBuf::from);
            a.finish()?;
            let pts = read_contacts(&input)?;
            if k == 0 {
                return Err(Error::usage("--k must be at least 1"));
            }
            if k > pts.len() {
                eprintln!(
                    "contactgen: note: --k {k} ≥ the {} points of {input}: all are kept",
                    pts.len()
                );
            }
            let idx = geometry::fps(&pts, k, seed);
            let sel: Vec<_> = idx.iter().map(|&i| pts[i]).collect();
            (
                (sel, out),
                format!("farthest point sampling of {input}: k = {k}, seed = {seed}"),
            )
        }
        "transform" => {
            let pose = a.get("pose").map(|s| s.to_string());
            let scale: Option<f32> = a.parse_opt("scale")?;
            let inverse = a.flag("inverse");
            let out = a.get("out").map(PathBuf::from);
            a.finish()?;
            if pose.is_none() && scale.is_none() {
                return Err(Error::usage(
                    "contacts transform needs --pose FILE and/or --scale S",
                ));
            }
            if let Some(s) = scale {
                if !(s > 0.0 && s.is_finite()) {
                    return Err(Error::usage(format!("--scale must be positive, got {s}")));
                }
            }
            let m = match &pose {
                Some(p) => frames::read_pose(p)?,
                None => Mat4::IDENTITY,
            };
            let mut m = Mat4::from_scale(glam::Vec3::splat(scale.unwrap_or(1.0))) * m;
            if inverse {
                if m.determinant().abs() < 1e-12 {
                    return Err(Error::invalid(
                        "contacts transform: the transform is singular",
                    ));
                }
                m = m.inverse();
            }
            let pts = read_contacts(&input)?;
            (
                (frames::transform_points(&m, &pts), out),
                format!(
                    "{input} transformed by {} scale {}{}",
                    pose.as_deref().unwrap_or("(no pose)"),
                    scale.unwrap_or(1.0),
                    if inverse { ", inverted" } else { "" }
                ),
            )
        }
        other => {
            return Err(Error::usage(format!(
                "unknown contacts subcommand {other:?}\n{CONTACTS_USAGE}"
            )))
        }
    };
    let (pts, out) = points;
    match out {
        Some(o) => {
            write_contacts(&o, &pts, &comment)?;
            eprintln!("wrote {} points to {}", pts.len(), o.display());
        }
        None => {
            println!("# {comment}");
            for p in &pts {
                println!("{} {} {}", p.x, p.y, p.z);
            }
        }
    }
    Ok(0)
}

/// A tensor read from a safetensors file: shape and F32 data.
pub struct F32Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Minimal safetensors reader for one F32 tensor (`name`, else "logits", else the only tensor).
pub fn read_safetensors_f32(path: &Path, name: Option<&str>) -> Result<F32Tensor> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let fmt = |m: String| Error::format(path, m);
    if bytes.len() < 8 {
        return Err(fmt(format!(
            "byte offset 0: {} bytes, too short for the 8-byte safetensors header length",
            bytes.len()
        )));
    }
    let hlen = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    if hlen > bytes.len() - 8 {
        return Err(fmt(format!(
            "byte offset 0: header length {hlen} runs past the end of the file ({} bytes)",
            bytes.len()
        )));
    }
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + hlen])
        .map_err(|e| fmt(format!("header JSON (byte offset 8): {e}")))?;
    let obj = header
        .as_object()
        .ok_or_else(|| fmt("header is not a JSON object".into()))?;
    let names: Vec<&String> = obj.keys().filter(|k| *k != "__metadata__").collect();
    let key = match name {
        Some(n) => obj
            .get_key_value(n)
            .map(|(k, _)| k)
            .ok_or_else(|| fmt(format!("no tensor {n:?} (tensors: {names:?})")))?,
        None => {
            if obj.contains_key("logits") {
                obj.get_key_value("logits")
                    .map(|(k, _)| k)
                    .expect("present")
            } else if names.len() == 1 {
                names[0]
            } else {
                return Err(fmt(format!(
                    "no tensor \"logits\" and {} tensors to choose from ({names:?}); pass --tensor",
                    names.len()
                )));
            }
        }
    };
    let t = &obj[key];
    let dtype = t.get("dtype").and_then(|d| d.as_str()).unwrap_or("?");
    if dtype != "F32" {
        return Err(fmt(format!(
            "tensor {key:?} has dtype {dtype}, expected F32"
        )));
    }
    let shape: Vec<usize> = t
        .get("shape")
        .and_then(|s| s.as_array())
        .and_then(|s| s.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
        .ok_or_else(|| fmt(format!("tensor {key:?}: bad or missing \"shape\"")))?;
    let offs: Vec<usize> = t
        .get("data_offsets")
        .and_then(|s| s.as_array())
        .and_then(|s| s.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
        .filter(|v: &Vec<usize>| v.len() == 2)
        .ok_or_else(|| fmt(format!("tensor {key:?}: bad or missing \"data_offsets\"")))?;
    let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    let base = 8 + hlen;
    let fits = offs[0] <= offs[1] && offs[1] <= bytes.len() - base;
    if !fits || numel.and_then(|n| n.checked_mul(4)) != Some(offs[1] - offs[0]) {
        return Err(fmt(format!(
            "tensor {key:?}: data_offsets {offs:?} do not hold the {shape:?} F32 values within the file ({} bytes after the header)",
            bytes.len() - base
        )));
    }
    let data = bytes[base + offs[0]..base + offs[1]]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(F32Tensor { shape, data })
}

/// `contactgen mesh`.
pub fn mesh(argv: &[String]) -> Result<i32> {
    if wants_help(argv) {
        print!("{MESH_USAGE}");
        return Ok(0);
    }
    let a = Args::parse(argv, &["binary"])?;
    let input = PathBuf::from(a.require("logits")?);
    let out = PathBuf::from(a.require("out")?);
    let tensor = a.get("tensor").map(|s| s.to_string());
    let level: f32 = a.parse_or("level", 0.0)?;
    let binary = a.flag("binary");
    a.finish()?;
    let t = read_safetensors_f32(&input, tensor.as_deref())?;
    let res = match t.shape.as_slice() {
        [1, 1, a, b, c] | [a, b, c] if a == b && b == c => *a,
        s => {
            return Err(Error::format(
                &input,
                format!("logits shape {s:?}: expected [1, 1, R, R, R] or [R, R, R]"),
            ))
        }
    };
    let m: Mesh = if binary {
        let occ: Vec<bool> = t.data.iter().map(|&v| v > level).collect();
        mesh_from_binary(&occ, res)?
    } else {
        marching_cubes(&t.data, res, level)?
    };
    write_mesh(&out, &m)?;
    println!(
        "{}: {} vertices, {} faces, closed: {} (grid {res}³, level {level}{})",
        out.display(),
        m.vertices.len(),
        m.faces.len(),
        m.is_closed(),
        if binary { ", binary" } else { "" }
    );
    Ok(0)
}

/// The shared data folder: `$CONTACTGEN_SHARED`, else `../shared` beside the crate.
fn shared_dir() -> PathBuf {
    match std::env::var_os("CONTACTGEN_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"),
    }
}

/// `contactgen bench eval [--pred P --gt G] [--samples N] [--repeat K]`: times the metric
/// pipeline (read, sample, kd-trees + nearest neighbours both ways) on two meshes, by default two
/// shared YCB meshes in the unit frame.
pub fn bench_eval(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &[])?;
    let meshes = shared_dir().join("data/meshes/unit");
    let pred = a
        .get("pred")
        .map(PathBuf::from)
        .unwrap_or_else(|| meshes.join("ycb_003_cracker_box.ply"));
    let gt = a
        .get("gt")
        .map(PathBuf::from)
        .unwrap_or_else(|| meshes.join("ycb_004_sugar_box.ply"));
    let samples: usize = a.parse_or("samples", 100_000)?;
    let repeat: usize = a.parse_or("repeat", 1)?;
    a.finish()?;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "bench eval: {} vs {}, {samples} samples each, {threads} threads",
        pred.display(),
        gt.display()
    );
    for r in 0..repeat.max(1) {
        let t0 = Instant::now();
        let p = read_mesh(&pred)?;
        let g = read_mesh(&gt)?;
        let t1 = Instant::now();
        let sp = geometry::sample_surface(&p, samples, 0);
        let sg = geometry::sample_surface(&g, samples, 0);
        let t2 = Instant::now();
        let m = geometry::metrics::chamfer_fscore(&sp, &sg)?;
        let t3 = Instant::now();
        println!(
            "run {r}: read {:.3} s, sample {:.3} s, nearest neighbours + metrics {:.3} s, total {:.3} s (CD-L1 {:.6}, F@0.01 {:.4})",
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            (t3 - t2).as_secs_f64(),
            (t3 - t0).as_secs_f64(),
            m.cd_l1,
            m.f_001
        );
    }
    Ok(0)
}
