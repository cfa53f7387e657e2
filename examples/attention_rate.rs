//! GFLOP/s of the CPU backend's flash attention at DINOv2 ViT-L's shape (one image at 518²:
//! 1374 tokens, 16 heads of 64, q/k/v read out of one fused `qkv [1374, 3072]` as the forward
//! does), counting `4·L²·d` FLOP per head (the two products).
//!
//! `cargo run --release --example attention_rate [-- REPEATS]` prints the fastest of REPEATS
//! calls (default 10). `L`, `HEADS`, `D` override the shape (e.g. the small trained models'). A scratch measure for tuning the attention (`docs/cpu-backend.md`);
//! torch's sdpa on the same shape is timed by the snippet in that file.
use contactgen::ops::attention::{attention_strided, AttnDims};
use std::time::Instant;

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10)
        .max(1);
    let env = |k: &str, v: usize| {
        std::env::var(k)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(v)
    };
    let (l, heads, d) = (env("L", 1374), env("HEADS", 16), env("D", 64));
    let c = heads * d;
    let qkv: Vec<f32> = (0..l * 3 * c)
        .map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.05)
        .collect();
    let dims = AttnDims {
        b: 1,
        lq: l,
        lk: l,
        heads,
        d,
    };
    let scale = 1.0 / (d as f32).sqrt();
    let mut best = f64::MAX;
    let mut check = 0f32;
    for rep in 0..=reps {
        let t = Instant::now();
        let (o, _) = attention_strided(
            [
                (&qkv[..], 3 * c),
                (&qkv[c..], 3 * c),
                (&qkv[2 * c..], 3 * c),
            ],
            dims,
            None,
            scale,
        );
        if rep > 0 {
            best = best.min(t.elapsed().as_secs_f64());
        }
        check = o[o.len() / 2];
    }
    let flop = 4.0 * (l * l * d * heads) as f64;
    println!(
        "L {l} heads {heads} d {d}: {:.2} ms, {:.1} GFLOP/s (check {check})",
        best * 1e3,
        flop / best / 1e9
    );
}
