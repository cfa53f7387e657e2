//! `contactgen inspect <CKPT>`: a checkpoint's class, args, parameter count, bytes, dtype mix,
//! tensor count and every mismatch against the layout its config implies (exit code 1 then).

use super::args::Args;
use crate::models::slat_flow::{SLatFlowConfig, AMODAL_SLAT_FLOW_CLASS, SLAT_FLOW_CLASS};
use crate::models::slat_mesh_decoder::{MeshDecoderConfig, MESH_DECODER_CLASS};
use crate::weights::{self, layout, ModelConfig, SafeTensors};
use crate::Result;
use std::path::Path;

pub const USAGE: &str = "\
usage: contactgen inspect <CKPT>

CKPT is the checkpoint path without extension (reads CKPT.json and CKPT.safetensors);
a path ending in .json or .safetensors is accepted too. Exit code 1 when the file does not
match the layout of the model its JSON names.";

pub fn run(args: &[String]) -> Result<i32> {
    let a = Args::parse(args, &["help"])?;
    if a.flag("help") {
        println!("{USAGE}");
        return Ok(0);
    }
    a.finish()?;
    let [ckpt] = a.positional.as_slice() else {
        return Err(crate::Error::usage(format!(
            "inspect takes exactly one checkpoint path\n{USAGE}"
        )));
    };
    let (stem, json_path, st_path) = weights::checkpoint_paths(Path::new(ckpt));
    let text = std::fs::read_to_string(&json_path).map_err(|e| crate::Error::io(&json_path, e))?;
    let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        crate::Error::format(&json_path, format!("model config is not valid JSON: {e}"))
    })?;
    // stage 2 (issue 17): the SLat flows and the mesh decoder have their own configs
    let (class, derived, expected) = match raw["name"].as_str() {
        Some(c @ (SLAT_FLOW_CLASS | AMODAL_SLAT_FLOW_CLASS)) => {
            let f = SLatFlowConfig::from_json(&json_path, &raw)?;
            let b = &f.blocks;
            let d = format!(
                "sparse tokens, patch {} io {:?} × {} res blocks, width {} heads {} × {} mlp {} blocks {}{}",
                f.patch_size,
                f.io_block_channels,
                f.num_io_res_blocks,
                b.model_channels,
                b.num_heads,
                b.head_dim(),
                b.mlp_hidden(),
                b.num_blocks,
                if b.amodal { " (Amodal3R)" } else { "" }
            );
            (c.to_string(), d, f.expected())
        }
        Some(c @ MESH_DECODER_CLASS) => {
            let m = MeshDecoderConfig::from_json(&json_path, &raw)?;
            let d = format!(
                "sparse swin window {} width {} heads {} blocks {} → {} channels at {}³",
                m.window_size,
                m.model_channels,
                m.num_heads,
                m.num_blocks,
                m.out_channels(),
                4 * m.resolution
            );
            (c.to_string(), d, m.expected())
        }
        _ => {
            let (cfg, _) = ModelConfig::read(&json_path)?;
            let d = match &cfg {
                ModelConfig::Flow(f) => format!(
                    "tokens {} width {} heads {} × {} mlp {} blocks {}{}",
                    f.tokens(),
                    f.model_channels,
                    f.num_heads,
                    f.head_dim(),
                    f.mlp_hidden(),
                    f.num_blocks,
                    if f.amodal { " (Amodal3R)" } else { "" }
                ),
                ModelConfig::Encoder(v) | ModelConfig::Decoder(v) => format!(
                    "in {} out {} latent {} channels {:?}",
                    v.in_channels, v.out_channels, v.latent_channels, v.channels
                ),
            };
            (cfg.class().to_string(), d, layout::expected_layout(&cfg))
        }
    };
    let st = SafeTensors::open(&st_path)?;
    let report = weights::layout_report(&st, &expected);

    let numel: usize = st
        .names()
        .filter_map(|n| st.info(n).ok())
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    let (f16, bf16, f32) = weights::dtype_mix(&st);
    println!("checkpoint  {}", stem.display());
    println!("class       {class}");
    let args_txt = raw.get("args").map(|v| v.to_string()).unwrap_or_default();
    println!("args        {args_txt}");
    println!("derived     {derived}");
    println!(
        "tensors     {} (layout expects {})",
        st.len(),
        expected.len()
    );
    println!("parameters  {numel} elements");
    println!("bytes       {}", st.file_len());
    println!("dtype mix   F16 {f16}  BF16 {bf16}  F32 {f32} elements");
    let other = numel - f16 - bf16 - f32;
    if other > 0 {
        println!("            {other} elements of other dtypes");
    }
    if let Some(m) = st.metadata() {
        println!("metadata    {}", serde_json::Value::Object(m.clone()));
    }
    let predicted = layout::predicted_file_size(&expected);
    println!(
        "release-layout size {predicted} B{}",
        if predicted == st.file_len() {
            " (equal)"
        } else {
            ""
        }
    );
    for n in &report.dtype_notes {
        println!("note: {n}");
    }
    let problems = report.problems();
    if problems.is_empty() {
        println!("layout      OK");
        Ok(0)
    } else {
        println!("layout      {} problem(s)", problems.len());
        for p in &problems {
            eprintln!("{}: {p}", st_path.display());
        }
        Ok(1)
    }
}
