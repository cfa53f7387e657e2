//! DINOv2 ViT-L's four linears at 518² (M = 1374 tokens), shared by `examples/linear_chain` and
//! `examples/linear_chain_ab`: the shapes, 24 blocks of deterministic weights, the bias and the
//! chain's first input, and how each call's input is made from the previous call's output.

/// Tokens (1369 patches + class + 4 registers).
pub const M: usize = 1374;
/// Width and MLP width.
pub const D: usize = 1024;
pub const H: usize = 4096;
/// Blocks of the forward.
pub const BLOCKS: usize = 24;
/// `(k, n)` of qkv, proj, fc1, fc2 (`y [M, n] = x [M, k]·Wᵀ + b`).
pub const SHAPES: [(usize, usize); 4] = [(D, 3 * D), (D, D), (D, H), (H, D)];

/// `[block][shape]` weights `[n, k]`, small, so that the chain neither grows nor vanishes (no
/// denormals, no inf); about 1.2 GB in all, so every call finds its weight out of cache.
pub fn weights() -> Vec<Vec<Vec<f32>>> {
    (0..BLOCKS)
        .map(|b| {
            SHAPES
                .iter()
                .map(|&(k, n)| {
                    let s = 1.0 / (k as f32).sqrt();
                    (0..n * k)
                        .map(|i| (((i * 7 + b * 13) % 17) as f32 - 8.0) / 8.0 * s)
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// A bias long enough for every shape (take `[..n]`).
pub fn bias() -> Vec<f32> {
    vec![0.01; H.max(3 * D)]
}

/// The chain's first input, `[M, D]`.
pub fn first_input() -> Vec<f32> {
    (0..M * D)
        .map(|i| ((i % 23) as f32 - 11.0) * 0.05)
        .collect()
}

/// The input `[M, k]` of the next call from the last output `x` (taken when it has that shape;
/// otherwise each row's first `k` columns: the qkv output's first 1024 stand in for the
/// attention's output).
pub fn next_input(x: &mut Vec<f32>, k: usize) -> Vec<f32> {
    if x.len() == M * k {
        std::mem::take(x)
    } else {
        x.chunks(x.len() / M)
            .flat_map(|r| &r[..k])
            .copied()
            .collect()
    }
}
