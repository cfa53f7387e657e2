//! DINOv2 ViT-L's linears as its forward calls them: 24 blocks, each with its own four weights
//! (qkv 1024 → 3072, proj 1024 → 1024, fc1 1024 → 4096, fc2 4096 → 1024, 1.2 GB in all, so every
//! call finds its weight out of cache), each call's input the previous call's output, through
//! `ops::matmul::linear` (a fresh output per call). Prints the time per shape summed over the
//! 24 blocks, per chain, and the fastest chain.
//!
//! `cargo run --release --example linear_chain [-- CHAINS]` (default 3). `REUSE=1` writes every
//! call into a buffer kept from the last chain instead of a fresh one (what `examples/gemm_rate`
//! does), to tell the GEMM from the allocation. A scratch measure for the in-model gap of
//! `docs/cpu-backend.md`.
use contactgen::ops::matmul::gemm::{gemm_init, BSource, Init};
use contactgen::ops::matmul::linear;
use std::time::Instant;

#[path = "common/dinov2_linears.rs"]
mod dinov2_linears;
use dinov2_linears::{bias, first_input, next_input, weights, BLOCKS, D, H, M, SHAPES};

fn main() {
    let chains: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
        .max(1);
    let reuse = std::env::var("REUSE").is_ok_and(|v| v == "1");
    let (m, d, h, blocks, shapes) = (M, D, H, BLOCKS, SHAPES);
    let weights = weights();
    let bias = bias();
    let x0 = first_input();
    let mut bufs: Vec<Vec<f32>> = shapes.iter().map(|&(_, n)| vec![0f32; m * n]).collect();
    let mut best = f64::MAX;
    for chain in 0..chains {
        let mut per = [0f64; 4];
        let mut x = x0.clone();
        let t_chain = Instant::now();
        for wb in &weights {
            for (s, &(k, n)) in shapes.iter().enumerate() {
                let input = next_input(&mut x, k);
                let t = Instant::now();
                if reuse {
                    let out = &mut bufs[s];
                    gemm_init(
                        m,
                        n,
                        k,
                        &input,
                        k,
                        BSource::Transposed(&wb[s], k),
                        out,
                        n,
                        Init::Bias(&bias[..n]),
                    );
                    per[s] += t.elapsed().as_secs_f64();
                    x = out.clone();
                } else {
                    x = linear(&input, m, k, &wb[s], n, Some(&bias[..n]));
                    per[s] += t.elapsed().as_secs_f64();
                }
            }
        }
        let total: f64 = per.iter().sum();
        let flop = 2.0 * (m * d * (3 * d + d + 2 * h)) as f64 * blocks as f64;
        println!(
            "chain {chain}: linears {:.0} ms ({:.1} GFLOP/s; per block {:.1} ms: qkv {:.1}, proj {:.1}, fc1 {:.1}, fc2 {:.1}), chain wall {:.0} ms{}",
            total * 1e3,
            flop / total / 1e9,
            total * 1e3 / blocks as f64,
            per[0] * 1e3 / blocks as f64,
            per[1] * 1e3 / blocks as f64,
            per[2] * 1e3 / blocks as f64,
            per[3] * 1e3 / blocks as f64,
            t_chain.elapsed().as_secs_f64() * 1e3,
            if reuse { " (REUSE)" } else { "" }
        );
        best = best.min(total);
        std::hint::black_box(&x);
    }
    println!("best chain: linears {:.0} ms", best * 1e3);
}
