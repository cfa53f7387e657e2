//! GFLOP/s of the CPU backend's GEMM at DINOv2 ViT-L's four linear shapes (M = 1374 tokens at
//! 518², K × N = 1024 × 3072, 1024 × 1024, 1024 × 4096, 4096 × 1024), the way
//! `ops::matmul::linear` calls it: weight as Bᵀ `[out, in]`, bias start.
//!
//! `cargo run --release --example gemm_rate [-- REPEATS]` prints the fastest of REPEATS calls
//! (default 10) per shape. `COLD=N` uses N copies of each weight in turn, so that every call
//! finds its weight out of cache as a model's forward does (8 copies of 16 MiB are beyond any
//! L3 seen here). A scratch measure for tuning the GEMM (`docs/cpu-backend.md`); the models'
//! own per-op rates come from `contactgen profile bench model --backend cpu`.
use contactgen::ops::matmul::gemm::{gemm_init, BSource, Init};
use std::time::Instant;

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10)
        .max(1);
    let copies: usize = std::env::var("COLD")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1);
    let m = 1374;
    let (mut flop_all, mut secs_all) = (0f64, 0f64);
    for (k, n) in [(1024, 3072), (1024, 1024), (1024, 4096), (4096, 1024)] {
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.01)
            .collect();
        let ws: Vec<Vec<f32>> = (0..copies)
            .map(|c| {
                (0..n * k)
                    .map(|i| (((i + c) * 5 % 11) as f32 - 5.0) * 0.01)
                    .collect()
            })
            .collect();
        let bias = vec![0.5f32; n];
        let mut c = vec![0f32; m * n];
        let mut best = f64::MAX;
        // one warm-up call, then `reps` timed ones
        for rep in 0..=reps {
            let w = &ws[rep % copies];
            let t = Instant::now();
            let b = BSource::Transposed(w, k);
            gemm_init(m, n, k, &a, k, b, &mut c, n, Init::Bias(&bias));
            if rep > 0 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        let flop = 2.0 * (m * n * k) as f64;
        flop_all += flop;
        secs_all += best;
        let rate = flop / best / 1e9;
        println!("M {m} K {k} N {n}: {:.1} ms, {rate:.1} GFLOP/s", best * 1e3);
    }
    let rate = flop_all / secs_all / 1e9;
    println!("all four: {:.1} ms, {rate:.1} GFLOP/s", secs_all * 1e3);
}
