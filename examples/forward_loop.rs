//! One full-size model on the CPU backend (random weights, as `contactgen bench model` builds
//! them), kept loaded, timing one forward per line read from stdin and printing
//! `ours SECONDS` after each: the Rust side of `benches/interleaved/run.sh`, which alternates it
//! forward by forward with the upstream PyTorch class so that the host's drift hits both alike.
//!
//! `cargo run --release --example forward_loop -- dinov2|decoder [BLOCKS]` (BLOCKS: DINOv2's
//! depth, 24 by default); prints `ready` once loaded.
use contactgen::flow::rng::Rng;
use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use contactgen::models::random::{vae_json, write_random_checkpoint};
use contactgen::models::Decoder;
use contactgen::ops::CpuBackend;
use contactgen::weights::Checkpoint;
use contactgen::Backend;
use std::io::{BufRead, Write};
use std::time::Instant;

fn main() -> contactgen::Result<()> {
    let which = std::env::args().nth(1).unwrap_or_default();
    let be = CpuBackend;
    let forward: Box<dyn Fn() -> contactgen::Result<()>> = match which.as_str() {
        "dinov2" => {
            let mut cfg = Dinov2Config::vitl14_reg();
            if let Some(n) = std::env::args().nth(2).and_then(|s| s.parse().ok()) {
                cfg.depth = n;
            }
            let m = Dinov2::load_owned(&be, Dinov2Weights::random(cfg, 6))?;
            let img = Rng::new(7).normals(3 * 518 * 518);
            Box::new(move || be.download(&m.condition(&be, &img, 518)?).map(drop))
        }
        "decoder" => {
            let path =
                std::env::temp_dir().join(format!("forward_loop_dec_{}", std::process::id()));
            write_random_checkpoint(&path, &vae_json(true, &[512, 128, 32]), 4)?;
            let d = Decoder::load(&be, &Checkpoint::open(&path)?)?;
            for ext in ["json", "safetensors"] {
                let _ = std::fs::remove_file(path.with_extension(ext));
            }
            let z = be.upload(&[1, 8, 16, 16, 16], &Rng::new(5).normals(8 * 4096))?;
            Box::new(move || be.download(&d.forward(&be, &z)?).map(drop))
        }
        _ => {
            eprintln!("usage: forward_loop dinov2|decoder");
            std::process::exit(2);
        }
    };
    let mut out = std::io::stdout();
    writeln!(out, "ready").ok();
    out.flush().ok();
    for line in std::io::stdin().lock().lines() {
        let l = line.unwrap_or_default();
        if l.trim() == "quit" {
            break;
        }

        let t = Instant::now();
        forward()?;
        writeln!(out, "ours {:.3}", t.elapsed().as_secs_f64()).ok();
        out.flush().ok();
    }
    Ok(())
}
