//! DINOv2 ViT-L's 24 blocks (random weights, 1374 tokens, the forward's op order) on the CPU
//! backend with the GEMM epilogues fused (`linear_act` for fc1 + GELU, `linear_gated_residual`
//! for proj and fc2 with their layer scales) against the separate ops (linear, then act /
//! gated_residual), alternated in one process so that the host's drift hits both alike, and
//! the two outputs compared bit for bit.
//!
//! `ROUNDS=N cargo run --release --example block_fusion_ab` (default 4 rounds of one forward
//! each way, the order swapped every round) prints each forward's time and the best of each.
//! A measure for `docs/cpu-backend.md`, not a test.
use contactgen::backend::Act;
use contactgen::ops::CpuBackend;
use contactgen::Backend;
use std::time::Instant;

fn rnd(seed: u64, n: usize, s: f32) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            ((x >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * s
        })
        .collect()
}

fn main() {
    let rounds: usize = std::env::var("ROUNDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let be = CpuBackend;
    let (t, c, f, heads) = (1374, 1024, 4096, 16);
    let up = |sh: &[usize], seed: u64, s: f32| {
        be.upload(sh, &rnd(seed, sh.iter().product(), s)).unwrap()
    };
    struct Blk<T> {
        n1w: T,
        n1b: T,
        qkv_w: T,
        qkv_b: T,
        proj_w: T,
        proj_b: T,
        ls1: T,
        n2w: T,
        n2b: T,
        fc1_w: T,
        fc1_b: T,
        fc2_w: T,
        fc2_b: T,
        ls2: T,
    }
    let blocks: Vec<_> = (0..24u64)
        .map(|i| {
            let s = i * 100;
            Blk {
                n1w: up(&[c], s + 1, 0.2),
                n1b: up(&[c], s + 2, 0.1),
                qkv_w: up(&[3 * c, c], s + 3, 0.06),
                qkv_b: up(&[3 * c], s + 4, 0.1),
                proj_w: up(&[c, c], s + 5, 0.06),
                proj_b: up(&[c], s + 6, 0.1),
                ls1: up(&[1, c], s + 7, 0.2),
                n2w: up(&[c], s + 8, 0.2),
                n2b: up(&[c], s + 9, 0.1),
                fc1_w: up(&[f, c], s + 10, 0.06),
                fc1_b: up(&[f], s + 11, 0.1),
                fc2_w: up(&[c, f], s + 12, 0.03),
                fc2_b: up(&[c], s + 13, 0.1),
                ls2: up(&[1, c], s + 14, 0.2),
            }
        })
        .collect();
    let x0 = up(&[1, t, c], 7, 2.0);
    let scale = 1.0 / 8.0;
    let run = |fused: bool| {
        let mut x = x0.clone();
        for b in &blocks {
            let h = be.layer_norm(&x, Some(&b.n1w), Some(&b.n1b), 1e-6).unwrap();
            let qkv = be.linear(&h, &b.qkv_w, Some(&b.qkv_b)).unwrap();
            let a = be.attention_qkv(&qkv, heads, scale).unwrap();
            if fused {
                x = be
                    .linear_gated_residual(&x, &b.ls1, &a, &b.proj_w, Some(&b.proj_b))
                    .unwrap();
            } else {
                let o = be.linear(&a, &b.proj_w, Some(&b.proj_b)).unwrap();
                x = be.gated_residual(&x, &b.ls1, &o).unwrap();
            }
            let h = be.layer_norm(&x, Some(&b.n2w), Some(&b.n2b), 1e-6).unwrap();
            if fused {
                let g = be
                    .linear_act(&h, &b.fc1_w, Some(&b.fc1_b), Act::GeluErf)
                    .unwrap();
                x = be
                    .linear_gated_residual(&x, &b.ls2, &g, &b.fc2_w, Some(&b.fc2_b))
                    .unwrap();
            } else {
                let f1 = be.linear(&h, &b.fc1_w, Some(&b.fc1_b)).unwrap();
                let g = be.act(Act::GeluErf, &f1).unwrap();
                drop(f1);
                let o = be.linear(&g, &b.fc2_w, Some(&b.fc2_b)).unwrap();
                x = be.gated_residual(&x, &b.ls2, &o).unwrap();
            }
        }
        be.download(&x).unwrap()
    };
    let model = std::env::var("MODEL").is_ok().then(|| {
        use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
        let w = Dinov2Weights::random(Dinov2Config::vitl14_reg(), 6);
        Dinov2::load_owned(&be, w).unwrap()
    });
    let img = rnd(9, 3 * 518 * 518, 3.0);
    let (mut bf, mut bs) = (f64::MAX, f64::MAX);
    let mut last = (Vec::new(), Vec::new());
    for r in 0..rounds {
        for fused in [r % 2 == 0, r % 2 != 0] {
            let t0 = Instant::now();
            let y = run(fused);
            let s = t0.elapsed().as_secs_f64();
            println!(
                "round {r} {}: {s:.3} s",
                if fused { "fused   " } else { "separate" }
            );
            if fused {
                bf = bf.min(s);
                last.0 = y
            } else {
                bs = bs.min(s);
                last.1 = y
            }
        }
        if let Some(m) = &model {
            let t0 = Instant::now();
            be.download(&m.condition(&be, &img, 518).unwrap()).unwrap();
            println!("round {r} model   : {:.3} s", t0.elapsed().as_secs_f64());
        }
    }
    let same = last.0 == last.1;
    println!(
        "best fused {bf:.3} s, separate {bs:.3} s, ratio {:.3}; outputs identical: {same}",
        bf / bs
    );
}
