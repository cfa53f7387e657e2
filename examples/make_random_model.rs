//! Writes a random-weight Amodal3R-layout model folder with small widths (what the embedded
//! default was before it was trained; handy for smoke tests of the pipeline on any machine).
//! Reproducible: `cargo run --release --example make_random_model -- OUT_DIR`.

use contactgen::models::dinov2::{Dinov2Config, Dinov2Weights};
use contactgen::models::random::write_tiny_model_dir;
use std::path::PathBuf;

fn main() -> contactgen::Result<()> {
    let Some(dir) = std::env::args().nth(1).map(PathBuf::from) else {
        eprintln!("usage: make_random_model OUT_DIR");
        std::process::exit(2);
    };
    // flow: Amodal3R class, 8³ latent (512 tokens), width 32, condition width 32, 2 blocks;
    // VAE [16, 8, 8]: 8³ × 8 latent → 32³ logits
    write_tiny_model_dir(&dir, true, 8, 32, 32, &[16, 8, 8], 2026)?;
    let cfg = Dinov2Config {
        embed_dim: 32,
        depth: 2,
        num_heads: 2,
        mlp_hidden: 128,
        ..Dinov2Config::vitl14_reg()
    };
    Dinov2Weights::random(cfg, 2027).save_hub(&dir.join("dinov2_vitl14_reg"))?;
    println!("wrote {}", dir.display());
    Ok(())
}
