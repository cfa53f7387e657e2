//! Loading without holding the weights twice: `SafeTensors::release` (the mapped pages of a
//! tensor leave the resident set once it is on the backend) keeps every view valid, and
//! `Dinov2::load_owned` (host tensors moved into the CPU backend) builds the same model as
//! `Dinov2::load`.

use contactgen::backend::Backend;
use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use contactgen::ops::CpuBackend;
use contactgen::weights::SafeTensors;

fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("contactgen-release-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn released_tensors_read_back_unchanged() {
    let d = scratch("st");
    let p = d.join("t.safetensors");
    // large enough to span many pages, so that DONTNEED really drops some
    let a: Vec<f32> = (0..300_000).map(|i| (i as f32 * 0.37).sin()).collect();
    let b: Vec<f32> = (0..1000).map(|i| i as f32 - 500.0).collect();
    contactgen::weights::safetensors::write_f32(
        &p,
        &[("a", &[300_000], &a), ("b", &[10, 100], &b)],
    )
    .unwrap();
    let st = SafeTensors::open(&p).unwrap();
    assert_eq!(st.tensor("a").unwrap().to_f32(), a);
    st.release("a");
    st.release("no such tensor"); // a no-op, not an error
    assert_eq!(st.tensor("a").unwrap().to_f32(), a, "a after release");
    assert_eq!(
        st.tensor("b").unwrap().to_f32(),
        b,
        "b beside a released tensor"
    );
    st.release("b");
    assert_eq!(st.tensor("b").unwrap().to_f32(), b, "b after release");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn dinov2_load_owned_matches_load() {
    let cfg = Dinov2Config {
        embed_dim: 16,
        depth: 2,
        num_heads: 2,
        mlp_hidden: 32,
        patch_size: 2,
        num_register_tokens: 2,
        img_size: 4,
        ln_eps: 1e-6,
    };
    let be = CpuBackend;
    // through a file, as `reconstruct` opens them (the reader releases each tensor's pages)
    let d = scratch("dino");
    let stem = d.join("enc");
    Dinov2Weights::random(cfg, 3).save_hub(&stem).unwrap();
    let open = || Dinov2Weights::open(&stem.with_extension("safetensors")).unwrap();
    let img: Vec<f32> = (0..3 * 16)
        .map(|i| ((i * 7) % 11) as f32 / 5.0 - 1.0)
        .collect();
    let w = open();
    let borrowed = Dinov2::load(&be, &w).unwrap();
    let owned = Dinov2::load_owned(&be, open()).unwrap();
    let y0 = be
        .download(&borrowed.forward_prenorm(&be, &img, 4).unwrap())
        .unwrap();
    let y1 = be
        .download(&owned.forward_prenorm(&be, &img, 4).unwrap())
        .unwrap();
    assert!(y0.iter().all(|v| v.is_finite()) && y0.iter().any(|&v| v != 0.0));
    assert_eq!(
        y0, y1,
        "load_owned must build exactly the model load builds"
    );
    std::fs::remove_dir_all(&d).unwrap();
}
