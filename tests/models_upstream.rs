//! Upstream parity of the stage-1 models (issue 2's acceptance test): the fixtures in
//! `../shared/fixtures/upstream/` were made with the upstream PyTorch classes; `forward` must
//! reproduce `v`, `block_out.*`, `logits`, `mean`, `logvar` within normalised error 1e-4 (CPU
//! reference) / 1e-3 (GPU), and `grad.x` / `grad.z` within 1e-3 (CPU) / 5e-3 (GPU).

mod common;

use common::{assert_close, check_case, fixture, read};
use contactgen::models::Taps;
use contactgen::ops::CpuBackend;

#[test]
fn cpu_tiny_flow_taps_and_grad() {
    check_case(
        &CpuBackend,
        "tiny_flow",
        "tiny_flow_taps",
        Taps::All,
        1e-4,
        1e-3,
    );
}

#[test]
fn cpu_tiny_flow_v_grad() {
    check_case(
        &CpuBackend,
        "tiny_flow",
        "tiny_flow_v",
        Taps::None,
        1e-4,
        1e-3,
    );
}

#[test]
fn cpu_tiny_amodal_flow_taps_and_grad() {
    check_case(
        &CpuBackend,
        "tiny_amodal_flow",
        "tiny_amodal_flow_taps",
        Taps::All,
        1e-4,
        1e-3,
    );
}

#[test]
fn cpu_tiny_amodal_flow_v_grad() {
    check_case(
        &CpuBackend,
        "tiny_amodal_flow",
        "tiny_amodal_flow_v",
        Taps::None,
        1e-4,
        1e-3,
    );
}

#[test]
fn cpu_tiny_decoder_and_grad() {
    check_case(&CpuBackend, "tiny_dec", "tiny_dec", Taps::None, 1e-4, 1e-3);
}

#[test]
fn cpu_tiny_encoder() {
    check_case(&CpuBackend, "tiny_enc", "tiny_enc", Taps::None, 1e-4, 1e-3);
}

mod gpu {
    use super::*;
    use contactgen::gpu::GpuBackend;

    fn be() -> GpuBackend {
        GpuBackend::new().expect("a wgpu adapter (lavapipe in CI)")
    }

    #[test]
    fn gpu_tiny_flow_taps_and_grad() {
        check_case(&be(), "tiny_flow", "tiny_flow_taps", Taps::All, 1e-3, 5e-3);
    }
    #[test]
    fn gpu_tiny_flow_v_grad() {
        check_case(&be(), "tiny_flow", "tiny_flow_v", Taps::None, 1e-3, 5e-3);
    }
    #[test]
    fn gpu_tiny_amodal_flow_taps_and_grad() {
        check_case(
            &be(),
            "tiny_amodal_flow",
            "tiny_amodal_flow_taps",
            Taps::All,
            1e-3,
            5e-3,
        );
    }
    #[test]
    fn gpu_tiny_amodal_flow_v_grad() {
        check_case(
            &be(),
            "tiny_amodal_flow",
            "tiny_amodal_flow_v",
            Taps::None,
            1e-3,
            5e-3,
        );
    }
    #[test]
    fn gpu_tiny_decoder_and_grad() {
        check_case(&be(), "tiny_dec", "tiny_dec", Taps::None, 1e-3, 5e-3);
    }
    #[test]
    fn gpu_tiny_encoder() {
        check_case(&be(), "tiny_enc", "tiny_enc", Taps::None, 1e-3, 5e-3);
    }
}

#[test]
fn forward_cli_matches_upstream_and_rejects_bad_input() {
    let out = common::scratch_dir("forward_cli");
    let o = out.join("out.safetensors");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(["forward"])
        .arg(fixture("tiny_flow"))
        .arg("--inputs")
        .arg(fixture("tiny_flow_v.in.safetensors"))
        .arg("--out")
        .arg(&o)
        .args(["--backend", "cpu"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let got = read(&o);
    let exp = read(&fixture("tiny_flow_v.expected.safetensors"));
    for name in ["v", "grad.x"] {
        let g = got.iter().find(|n| n.name == name).unwrap();
        let e = exp.iter().find(|n| n.name == name).unwrap();
        assert_close(name, &g.data, &e.data, 1e-3);
    }
    // a decoder input given to a flow model: a clear error, non-zero exit
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(["forward"])
        .arg(fixture("tiny_flow"))
        .arg("--inputs")
        .arg(fixture("tiny_dec.in.safetensors"))
        .arg("--out")
        .arg(&o)
        .args(["--backend", "cpu"])
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.contains("\"z\"") || err.contains("missing input"),
        "{err}"
    );
}
