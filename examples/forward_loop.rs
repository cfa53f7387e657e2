//! One full-size model on the CPU backend (random weights, as `contactgen bench model` builds
//! them), kept loaded, timing one forward per line read from stdin and printing
//! `ours SECONDS` after each: the Rust side of `benches/interleaved/run.sh`, which alternates it
//! forward by forward with the upstream PyTorch class so that the host's drift hits both alike.
//!
//! `cargo run --release --example forward_loop -- dinov2|decoder [BLOCKS]` (BLOCKS: DINOv2's
//! depth, 24 by default); prints `ready` once loaded.
//!
//! Two op-level modes take DINOv2 ViT-L's forward apart, one "forward" being 24 blocks' worth,
//! each block with its own tensors (so that every call finds its operands out of cache, as in
//! the model):
//! - `dinov2-linears`: the four linears as the model calls them, with their fused epilogues
//!   (qkv `linear`; proj and fc2 `linear_gated_residual` with a layer scale; fc1 `linear_act`
//!   GELU-erf) on 1374 tokens;
//! - `dinov2-attention`: `attention_qkv` over a fused `[1374, 3072]` qkv, 16 heads of 64.
use contactgen::flow::rng::Rng;
use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use contactgen::models::random::{vae_json, write_random_checkpoint};
use contactgen::models::Decoder;
use contactgen::ops::CpuBackend;
use contactgen::weights::Checkpoint;
use contactgen::Backend;
use std::io::{BufRead, Write};
use std::time::Instant;

/// As the `contactgen` binary runs: large buffers on huge pages (`contactgen::alloc`).
#[global_allocator]
static ALLOC: contactgen::alloc::HugePageAlloc = contactgen::alloc::HugePageAlloc;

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
        "dinov2-linears" => {
            let (m, d, h) = (1374usize, 1024usize, 4096usize);
            let mut rng = Rng::new(11);
            let mut w = |o: usize, i: usize| -> contactgen::Result<_> {
                let s = 1.0 / (i as f32).sqrt();
                let v: Vec<f32> = rng.normals(o * i).iter().map(|x| x * s).collect();
                be.upload(&[o, i], &v)
            };
            let mut blocks = Vec::new();
            for _ in 0..24 {
                blocks.push((
                    [w(3 * d, d)?, w(d, d)?, w(h, d)?, w(d, h)?],
                    [
                        be.upload(&[3 * d], &vec![0.01; 3 * d])?,
                        be.upload(&[d], &vec![0.01; d])?,
                        be.upload(&[h], &vec![0.01; h])?,
                    ],
                ));
            }
            let ls = be.upload(&[1, d], &vec![0.1; d])?;
            let x = be.upload(&[1, m, d], &Rng::new(7).normals(m * d))?;
            // ONLY=qkv|proj|fc1|fc2: that linear alone, plain (no epilogue), 24 times
            if let Ok(only) = std::env::var("ONLY") {
                let s = ["qkv", "proj", "fc1", "fc2"]
                    .iter()
                    .position(|&n| n == only)
                    .expect("ONLY: qkv, proj, fc1 or fc2");
                let input = if s == 3 {
                    be.upload(&[1, m, h], &Rng::new(8).normals(m * h))?
                } else {
                    x
                };
                return run_loop(Box::new(move || {
                    for (ws, bs) in &blocks {
                        // the CPU backend runs eagerly: nothing to download
                        drop(be.linear(&input, &ws[s], Some(&bs[[0, 1, 2, 1][s]]))?);
                    }
                    Ok(())
                }));
            }
            Box::new(move || {
                let mut x = be.linear(&x, &blocks[0].0[1], None)?;
                for ([qkv, proj, fc1, fc2], [bq, bd, bh]) in &blocks {
                    drop(be.linear(&x, qkv, Some(bq))?);
                    // the attention's output stands in as x itself
                    x = be.linear_gated_residual(&x, &ls, &x, proj, Some(bd))?;
                    let f = be.linear_act(&x, fc1, Some(bh), contactgen::backend::Act::GeluErf)?;
                    x = be.linear_gated_residual(&x, &ls, &f, fc2, Some(bd))?;
                }
                be.download(&x).map(drop)
            })
        }
        "dinov2-attention" => {
            let n = 1374usize;
            let qkvs = (0..24)
                .map(|b| be.upload(&[1, n, 3072], &Rng::new(100 + b).normals(n * 3072)))
                .collect::<contactgen::Result<Vec<_>>>()?;
            Box::new(move || {
                for qkv in &qkvs {
                    // the download copies the output, as upstream's `.contiguous()` does
                    be.download(&be.attention_qkv(qkv, 16, 0.125)?)?;
                }
                Ok(())
            })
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
            eprintln!("usage: forward_loop dinov2|decoder|dinov2-linears|dinov2-attention");
            std::process::exit(2);
        }
    };
    run_loop(forward)
}

/// `ready`, then one timed `forward` per stdin line until `quit`, printing `ours SECONDS`.
fn run_loop(forward: Box<dyn Fn() -> contactgen::Result<()>>) -> contactgen::Result<()> {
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
