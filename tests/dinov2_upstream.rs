//! DINOv2-with-registers parity with upstream (`dinov2_tiny*` fixtures, made with the upstream
//! `DinoVisionTransformer`): `x_prenorm` and the TRELLIS condition (non-affine LayerNorm, eps
//! 1e-5) within normalised error 1e-4 on the CPU reference and 1e-3 on the GPU, from all three
//! weight layouts (torch-hub `.pth`, hub-layout safetensors, Hugging Face folder).

mod common;

use common::{assert_close, fixture};
use contactgen::models::dinov2::{Dinov2, Dinov2Weights};
use contactgen::ops::CpuBackend;
use contactgen::weights::safetensors::SafeTensors;
use contactgen::Backend;

fn check<B: Backend>(be: &B, weights: &str, tol: f32) {
    let w = Dinov2Weights::open(&fixture(weights)).unwrap();
    assert_eq!(w.config.embed_dim, 64);
    assert_eq!(w.config.num_heads, 4);
    let m = Dinov2::load(be, &w).unwrap();
    let input = SafeTensors::open(&fixture("dinov2_tiny.in.safetensors")).unwrap();
    let img = input.tensor("image").unwrap().to_f32();
    let exp = SafeTensors::open(&fixture("dinov2_tiny.expected.safetensors")).unwrap();
    let pre = be
        .download(&m.forward_prenorm(be, &img, 98).unwrap())
        .unwrap();
    assert_close(
        &format!("{weights} [{}] x_prenorm", be.name()),
        &pre,
        &exp.tensor("x_prenorm").unwrap().to_f32(),
        tol,
    );
    let cond = be.download(&m.condition(be, &img, 98).unwrap()).unwrap();
    assert_close(
        &format!("{weights} [{}] cond", be.name()),
        &cond,
        &exp.tensor("cond").unwrap().to_f32(),
        tol,
    );
}

#[test]
fn cpu_hub_safetensors() {
    check(&CpuBackend, "dinov2_tiny_hub.safetensors", 1e-4);
}

#[test]
fn cpu_hub_pth() {
    check(&CpuBackend, "dinov2_tiny_hub.pth", 1e-4);
}

#[test]
fn cpu_hugging_face_folder() {
    check(&CpuBackend, "dinov2_tiny_hf", 1e-4);
}

#[test]
fn gpu_all_layouts() {
    let be = contactgen::gpu::GpuBackend::new().unwrap();
    for w in [
        "dinov2_tiny_hub.safetensors",
        "dinov2_tiny_hub.pth",
        "dinov2_tiny_hf",
    ] {
        check(&be, w, 1e-3);
    }
}

#[test]
fn wrong_image_size_and_bad_layouts_are_errors() {
    let w = Dinov2Weights::open(&fixture("dinov2_tiny_hub.safetensors")).unwrap();
    let m = Dinov2::load(&CpuBackend, &w).unwrap();
    let e = m
        .forward_prenorm(&CpuBackend, &vec![0.0; 3 * 112 * 112], 112)
        .err()
        .unwrap();
    assert!(e.to_string().contains("98"), "{e}");
    // a hub file without its config JSON is read as ViT-L/14 and refused key by key
    let d = common::scratch_dir("dinov2_bad");
    let p = d.join("weights.safetensors");
    std::fs::copy(fixture("dinov2_tiny_hub.safetensors"), &p).unwrap();
    let e = Dinov2Weights::open(&p).err().unwrap().to_string();
    assert!(
        e.contains("weights.safetensors") && e.contains("shape"),
        "{e}"
    );
    let e = Dinov2Weights::open(&d.join("nothing.bin"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nothing.bin"), "{e}");
}
