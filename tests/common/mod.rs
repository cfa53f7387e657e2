//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared` beside the clone (or `$CONTACTGEN_SHARED`): upstream fixtures and real meshes.
/// Panics with the fix when it is missing: a test that needs it must not pass silently.
pub fn shared_dir() -> PathBuf {
    let p = match std::env::var_os("CONTACTGEN_SHARED") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"),
    };
    assert!(
        p.join("fixtures/upstream").is_dir(),
        "shared data not found at {} (set CONTACTGEN_SHARED to the shared/ folder)",
        p.display()
    );
    p
}

pub fn fixture(name: &str) -> PathBuf {
    shared_dir().join("fixtures/upstream").join(name)
}

/// A fresh empty directory under the target dir for a test's outputs.
pub fn scratch_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Normalised error max|a−b| / max|b| and the worst index.
pub fn norm_err(a: &[f32], b: &[f32]) -> (f32, usize) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    let mut worst = (0f32, 0usize);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let d = (x - y).abs();
        if d > worst.0 || d.is_nan() {
            worst = (d, i);
        }
    }
    (worst.0 / scale, worst.1)
}

/// Assert normalised error ≤ tol, printing what, the worst index and both values.
pub fn assert_close(what: &str, a: &[f32], b: &[f32], tol: f32) {
    let (e, i) = norm_err(a, b);
    assert!(
        e <= tol,
        "{what}: normalised error {e:.3e} > {tol:.1e} at index {i}: got {} expected {}",
        a[i],
        b[i]
    );
}

/// A random 16-wide, 1-block DINOv2-with-registers at 518² saved in the torch-hub layout as
/// `<dir>/dinov2_vitl14_reg.{safetensors,json}` (the image encoder of tiny test model folders).
pub fn write_tiny_dinov2(dir: &std::path::Path, seed: u64) {
    use contactgen::models::dinov2::{Dinov2Config, Dinov2Weights};
    let cfg = Dinov2Config {
        embed_dim: 16,
        depth: 1,
        num_heads: 2,
        mlp_hidden: 32,
        ..Dinov2Config::vitl14_reg()
    };
    Dinov2Weights::random(cfg, seed)
        .save_hub(&dir.join("dinov2_vitl14_reg"))
        .unwrap();
}
