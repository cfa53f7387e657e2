//! The helpers of `training/train.sh` around a training run:
//! - `train recon-summary --results FILE --step N`: one JSON line with the means of a
//!   `bench synthetic` run's unguided visible-condition rows (`cd_l1`, `f_005`, `contact_mean`,
//!   the number of scored rows and of failed ones), tagged with the training step and the run's
//!   CFG strength (`protocol.cfg_strength`, null when the results do not say);
//! - `train plot --vae DIR --flow DIR --out DIR`: the curves as PNGs (`vae.png`, `flow.png`,
//!   `recon_cd.png`, `recon_f.png`; see [`plot`]);
//! - `train ship --vae DIR --flow DIR --out DIR`: copy the flow run's model folder (which holds
//!   the VAE it was trained on) to a model folder, keeping what was tuned for the folder's
//!   existing `pipeline.json`: its `contact_guidance` block, its sampler's `params` (CFG
//!   strength and interval, steps, `rescale_t`; a training run writes the released ones) and,
//!   when the new model generates in the view frame, its `background_carving` block;
//! - `train rescale-vae --vae DIR --scale S --out DIR`: write the VAE of `DIR/ckpts` with its
//!   latent scaled by `1/S` (an exact reparametrisation, [`crate::train::rescale`]) to
//!   `OUT/ckpts`, for a flow run's `"vae_dir"`;
//! - `train widen-encoder --state DIR --width C --out DIR [--noise R] [--seed S]`: the flow
//!   training state of `DIR` with its image encoder `2C` wide (twice the heads) and the flow's
//!   condition width following, computing what the narrow model did
//!   ([`crate::train::widen`]), written to `OUT` with the run's logs; resume it under a config
//!   with the encoder's `embed_dim` / `num_heads` and the flow's `cond_channels` doubled.

use super::args::Args;
use crate::train::plot::{chart, moving_average};
use crate::{Error, Result};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

pub const HELP: &str = "\
usage: contactgen train recon-summary --results FILE --step N
       contactgen train plot --vae DIR --flow DIR --out DIR
       contactgen train ship --vae DIR --flow DIR --out DIR
       contactgen train rescale-vae --vae DIR --scale S --out DIR
       contactgen train widen-encoder --state DIR --width C --out DIR [--noise R] [--seed S]
";

/// Run one helper; `name` is the positional after `train`.
pub fn run(name: &str, rest: &[String]) -> Result<i32> {
    let a = Args::parse(rest, &[])?;
    match name {
        "recon-summary" => {
            let path = PathBuf::from(a.require("results")?);
            let step: u64 = a
                .parse_opt("step")?
                .ok_or_else(|| Error::usage("recon-summary needs --step N"))?;
            a.finish()?;
            println!("{}", recon_summary(&path, step)?);
        }
        "plot" => {
            let (vae, flow, out) = dirs(&a)?;
            a.finish()?;
            plot(&vae, &flow, &out)?;
        }
        "ship" => {
            let (vae, flow, out) = dirs(&a)?;
            a.finish()?;
            ship(&vae, &flow, &out)?;
        }
        "rescale-vae" => {
            let vae = PathBuf::from(a.require("vae")?);
            let out = PathBuf::from(a.require("out")?);
            let scale: f32 = a
                .parse_opt("scale")?
                .ok_or_else(|| Error::usage("rescale-vae needs --scale S"))?;
            a.finish()?;
            rescale_vae_dir(&vae, scale, &out)?;
        }
        "widen-encoder" => {
            let state = PathBuf::from(a.require("state")?);
            let out = PathBuf::from(a.require("out")?);
            let width: usize = a
                .parse_opt("width")?
                .ok_or_else(|| Error::usage("widen-encoder needs --width C"))?;
            let noise: f32 = a.parse_opt("noise")?.unwrap_or(0.1);
            let seed: u64 = a.parse_opt("seed")?.unwrap_or(0);
            a.finish()?;
            widen_encoder_dir(&state, width, noise, seed, &out)?;
        }
        _ => return Err(Error::usage(HELP)),
    }
    Ok(0)
}

/// `train widen-encoder`: see the module docs. The state's recorded config gets the new widths;
/// `log.jsonl`, `val.jsonl` and `recon.jsonl` are copied so the curves go on.
pub fn widen_encoder_dir(
    state_dir: &Path,
    width: usize,
    noise: f32,
    seed: u64,
    out: &Path,
) -> Result<()> {
    use crate::train::optim::TrainState;
    use crate::train::run::state_stem;
    if out == state_dir {
        return Err(Error::usage(
            "widen-encoder: --out must be another folder than --state (the narrow state stays)",
        ));
    }
    let mut s = TrainState::load(&state_stem(state_dir))?;
    let keys = crate::train::widen::widen_image_encoder(&mut s, width, noise, seed)?;
    let cfg = &mut s.config;
    for (path, key) in [
        (&["image_encoder"][..], "embed_dim"),
        (&["image_encoder"][..], "num_heads"),
        (&["flow", "args"][..], "cond_channels"),
    ] {
        let mut v = &mut *cfg;
        for p in path {
            v = &mut v[*p];
        }
        if let Some(n) = v[key].as_u64() {
            v[key] = json!(2 * n);
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    s.save(&state_stem(out))?;
    for f in ["log.jsonl", "val.jsonl", "recon.jsonl"] {
        let src = state_dir.join(f);
        if src.exists() {
            std::fs::copy(&src, out.join(f)).map_err(|e| Error::io(&src, e))?;
        }
    }
    eprintln!(
        "widened {} tensors at step {} ({width} -> {} channels, heads x2) into {}",
        keys.len(),
        s.step,
        2 * width,
        out.display()
    );
    Ok(())
}

/// `train rescale-vae`: `vae/ckpts/ss_{enc,dec}` → `out/ckpts/ss_{enc,dec}` with the latent
/// scaled by `1/scale` (see [`crate::train::rescale`]); the JSON configs are copied as they are.
pub fn rescale_vae_dir(vae: &Path, scale: f32, out: &Path) -> Result<()> {
    use crate::train::ParamStore;
    use crate::weights::Checkpoint;
    let mut store = ParamStore::default();
    let mut configs = Vec::new();
    for m in ["ss_enc", "ss_dec"] {
        let stem = vae.join("ckpts").join(m);
        let ck = Checkpoint::open(&stem)?;
        store.add_checkpoint(m, &ck)?;
        configs.push((m, stem.clone(), read_json(&stem.with_extension("json"))?));
    }
    let latent = configs[0].2["args"]["latent_channels"]
        .as_u64()
        .ok_or_else(|| {
            Error::format(
                configs[0].1.with_extension("json"),
                "rescale-vae: no integer args.latent_channels",
            )
        })? as usize;
    crate::train::rescale::rescale_vae(&mut store, "ss_enc", "ss_dec", latent, scale)?;
    for (m, _, cfg) in &configs {
        store.write_checkpoint(m, &out.join("ckpts").join(m), cfg)?;
    }
    Ok(())
}

fn dirs(a: &Args) -> Result<(PathBuf, PathBuf, PathBuf)> {
    Ok((
        PathBuf::from(a.require("vae")?),
        PathBuf::from(a.require("flow")?),
        PathBuf::from(a.require("out")?),
    ))
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::format(path, format!("not valid JSON: {e}")))
}

/// See the module docs.
pub fn recon_summary(path: &Path, step: u64) -> Result<Value> {
    let v = read_json(path)?;
    let rows = v["rows"]
        .as_array()
        .ok_or_else(|| Error::format(path, "no \"rows\" array"))?;
    let (mut cd, mut f, mut c, mut failed) = (Vec::new(), Vec::new(), Vec::new(), 0usize);
    for r in rows
        .iter()
        .filter(|r| r["method"] == "none" && r["condition"] == "visible")
    {
        match (
            r["cd_l1"].as_f64(),
            r["f_005"].as_f64(),
            r["contact_mean"].as_f64(),
        ) {
            (Some(a), Some(b), Some(d)) => {
                cd.push(a);
                f.push(b);
                c.push(d);
            }
            _ => failed += 1,
        }
    }
    let mean = |x: &[f64]| {
        if x.is_empty() {
            Value::Null
        } else {
            json!(x.iter().sum::<f64>() / x.len() as f64)
        }
    };
    Ok(
        json!({"step": step, "cfg": v["protocol"]["cfg_strength"], "cd_l1": mean(&cd),
              "f_005": mean(&f), "contact_mean": mean(&c), "scored": cd.len(), "failed": failed}),
    )
}

/// `(step, key)` of every JSON line of `path` that has both (missing file: no points).
fn series(path: &Path, key: &str) -> Vec<(u64, f64)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_u64()?, v[key].as_f64()?)))
        .collect()
}

const BLUE: [u8; 3] = [30, 80, 200];
const ORANGE: [u8; 3] = [230, 120, 20];

/// See the module docs. Training losses are drawn as 50-step moving averages.
pub fn plot(vae: &Path, flow: &Path, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let one_minus = |p: Vec<(u64, f64)>| p.into_iter().map(|(s, x)| (s, 1.0 - x)).collect();
    chart(
        &[
            (
                moving_average(&series(&vae.join("log.jsonl"), "dice"), 50),
                BLUE,
            ),
            (
                one_minus(series(&vae.join("val.jsonl"), "val_dice")),
                ORANGE,
            ),
        ],
        true,
        &out.join("vae.png"),
    )?;
    chart(
        &[
            (
                moving_average(&series(&flow.join("log.jsonl"), "mse"), 50),
                BLUE,
            ),
            (series(&flow.join("val.jsonl"), "val_mse"), ORANGE),
        ],
        true,
        &out.join("flow.png"),
    )?;
    let recon = flow.join("recon.jsonl");
    chart(
        &[(series(&recon, "cd_l1"), BLUE)],
        false,
        &out.join("recon_cd.png"),
    )?;
    chart(
        &[(series(&recon, "f_005"), BLUE)],
        false,
        &out.join("recon_f.png"),
    )
}

/// See the module docs.
pub fn ship(vae: &Path, flow: &Path, out: &Path) -> Result<()> {
    let mut p = read_json(&flow.join("pipeline.json"))?;
    let enc = vae.join("ckpts").join("ss_enc.safetensors");
    let shipped = flow.join("ckpts").join("ss_enc.safetensors");
    let same = std::fs::read(&enc).map_err(|e| Error::io(&enc, e))?
        == std::fs::read(&shipped).map_err(|e| Error::io(&shipped, e))?;
    if !same {
        return Err(Error::invalid(format!(
            "{} is not the VAE encoder the flow run {} was trained on ({}); ship the VAE the flow \
             model learned",
            enc.display(),
            flow.display(),
            shipped.display()
        )));
    }
    let old = out.join("pipeline.json");
    if old.is_file() {
        let o = read_json(&old)?;
        if let Some(g) = o["args"].get("contact_guidance") {
            p["args"]["contact_guidance"] = g.clone();
            println!("kept contact_guidance of {}", old.display());
        }
        if let Some(c) = o["args"].get("background_carving") {
            if p["args"]["frame"] == "view" {
                p["args"]["background_carving"] = c.clone();
                println!("kept background_carving of {}", old.display());
            }
        }
        let key = "sparse_structure_sampler";
        if let Some(sp) = o["args"][key].get("params") {
            if p["args"][key].is_object() {
                p["args"][key]["params"] = sp.clone();
                println!("kept {key}.params of {}: {sp}", old.display());
            }
        }
    }
    std::fs::create_dir_all(out.join("ckpts")).map_err(|e| Error::io(out, e))?;
    let mut files: Vec<String> = ["ss_flow", "ss_enc", "ss_dec"]
        .iter()
        .flat_map(|m| ["json", "safetensors"].map(|e| format!("ckpts/{m}.{e}")))
        .collect();
    files.push("image_encoder.json".into());
    files.push("image_encoder.safetensors".into());
    for f in &files {
        let (src, dst) = (flow.join(f), out.join(f));
        std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
    }
    let text = serde_json::to_string_pretty(&p).expect("json");
    crate::train::store::write_atomic(&old, text.as_bytes())
}
