//! CPU reference of the embeddings: timestep embedding against a hand computation, absolute
//! position embedding structure and against upstream's stored `pos_emb`.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod common;
mod ops_cpu_support;

use contactgen::ops::{embeddings, CpuBackend};
use contactgen::Backend;

#[test]
fn timestep_embedding_t600_by_hand() {
    let cpu = CpuBackend;
    let e = cpu.timestep_embedding(&[600.0, 0.0], 256).unwrap();
    assert_eq!(e.shape, vec![2, 256]);
    let half = 128;
    let mut worst = 0f64;
    for i in 0..half {
        let f = (-(10000f64.ln()) * i as f64 / half as f64).exp();
        let a = 600.0 * f;
        // f32 rounding of t·f_i moves the argument by up to ~600·2⁻²⁴
        worst = worst.max((e.data[i] as f64 - a.cos()).abs());
        worst = worst.max((e.data[half + i] as f64 - a.sin()).abs());
        // t = 0: cos 1, sin 0
        assert_eq!(e.data[256 + i], 1.0);
        assert_eq!(e.data[256 + half + i], 0.0);
    }
    assert!(worst < 1e-4, "t=600 embedding error {worst:e}");
    // i = 0 is cos(600), sin(600) exactly up to f32 rounding
    assert!((e.data[0] - 600f32.cos()).abs() < 1e-6);
    assert!((e.data[128] - 600f32.sin()).abs() < 1e-6);
    // odd dims get one zero pad
    let odd = embeddings::timestep_embedding(&[3.0], 5);
    assert_eq!(odd.len(), 5);
    assert_eq!(odd[4], 0.0);
}

#[test]
fn abs_pos_embedding_structure() {
    let pe = embeddings::abs_pos_embedding(4, 1024);
    assert_eq!(pe.len(), 64 * 1024);
    // freq_dim 170: 3·340 = 1020 values then 4 zeros
    for n in 0..64 {
        assert_eq!(&pe[n * 1024 + 1020..(n + 1) * 1024], &[0.0; 4]);
    }
    // token n = 1·16 + 2·4 + 3 = 27 ↔ (1, 2, 3); axis 2 block starts at 680
    let n = 27;
    let row = &pe[n * 1024..(n + 1) * 1024];
    for (axis, p) in [(0usize, 1f32), (1, 2.0), (2, 3.0)] {
        let base = axis * 340;
        assert_eq!(row[base], p.sin());
        assert_eq!(row[base + 170], p.cos());
        let f5 = 1.0 / 10000f32.powf(5.0 / 170.0);
        assert!((row[base + 5] - (p * f5).sin()).abs() < 1e-7);
    }
    // token 0 is the origin: sines 0, cosines 1
    assert!(pe[..170].iter().all(|&v| v == 0.0));
    assert!(pe[170..340].iter().all(|&v| v == 1.0));
}

/// Reads one F32 tensor from a safetensors file by hand.
fn read_f32_tensor(path: &std::path::Path, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let t = &header[name];
    assert_eq!(t["dtype"], "F32", "{name} dtype");
    let shape: Vec<usize> = t["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let off = t["data_offsets"].as_array().unwrap();
    let (b, e) = (
        off[0].as_u64().unwrap() as usize,
        off[1].as_u64().unwrap() as usize,
    );
    let data = bytes[8 + n + b..8 + n + e]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (shape, data)
}

#[test]
fn abs_pos_embedding_matches_upstream_pos_emb() {
    let (shape, stored) = read_f32_tensor(&common::fixture("tiny_flow.safetensors"), "pos_emb");
    assert_eq!(shape, vec![4096, 64]);
    let ours = embeddings::abs_pos_embedding(16, 64);
    let worst = ours
        .iter()
        .zip(&stored)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    println!("abs_pos_embedding(16, 64) vs upstream pos_emb: max abs error {worst:e}");
    assert!(worst <= 1e-6, "max abs error {worst:e}");
}
