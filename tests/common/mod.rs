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
