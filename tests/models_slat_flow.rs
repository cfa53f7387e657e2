//! Stage 2's SLat flow (issue 17) against the upstream fixtures of
//! `../shared/fixtures/upstream/stage2/` on the CPU reference path: velocities and per-block taps
//! of TRELLIS `SLatFlowModel` at batch 1 and at batch 2 with different voxel counts and
//! per-sample t, of Amodal3R `SLatFlowModelMaskAsCondWeighted` at batch 1, at the fixture
//! README's suggested CPU tolerance (1e-4 normalised); the coarse sites exactly; strict loading.

mod common;

use contactgen::models::slat_flow::SLatFlowModel;
use contactgen::ops::sparse::SparseCoords;
use contactgen::ops::CpuBackend;
use contactgen::weights::safetensors::SafeTensors;

const TOL: f32 = 1e-4;

fn case(model: &str, case: &str) {
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(&CpuBackend, &dir.join(model)).unwrap();
    let inp = SafeTensors::open(&dir.join(format!("{case}.in.safetensors"))).unwrap();
    let exp = SafeTensors::open(&dir.join(format!("{case}.expected.safetensors"))).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let coords = SparseCoords::from_flat(&ints(&inp, "coords"), "coords").unwrap();
    let x = inp.tensor("x").unwrap().to_f32();
    let t = inp.tensor("t").unwrap().to_f32();
    let cond = inp.tensor("cond").unwrap();
    let taps: Vec<usize> = (0..m.cfg.blocks.num_blocks).collect();
    let out = m
        .forward(
            &CpuBackend,
            &coords,
            &x,
            &t,
            &cond.to_f32(),
            cond.shape,
            &taps,
        )
        .unwrap();
    assert_eq!(
        out.coarse
            .coords
            .iter()
            .flatten()
            .copied()
            .collect::<Vec<i32>>(),
        ints(&exp, "info.coords_coarse"),
        "{case}: coarse sites"
    );
    for (i, b) in out.block_out.iter().enumerate() {
        let want = exp.tensor(&format!("block_out.{i}")).unwrap().to_f32();
        common::assert_close(
            &format!("{case} block_out.{i}"),
            b.as_ref().unwrap(),
            &want,
            TOL,
        );
    }
    let want = exp.tensor("v").unwrap().to_f32();
    eprintln!(
        "{case}: v normalised error {:.2e}",
        common::norm_err(&out.v, &want).0
    );
    common::assert_close(&format!("{case} v"), &out.v, &want, TOL);
}

#[test]
fn slat_flow_batch1_matches_upstream() {
    case("tiny_slat_flow", "tiny_slat_flow_b1");
}

#[test]
fn slat_flow_batch2_with_different_voxel_counts_matches_upstream() {
    case("tiny_slat_flow", "tiny_slat_flow_b2");
}

#[test]
fn amodal_slat_flow_batch1_matches_upstream() {
    case("tiny_amodal_slat_flow", "tiny_amodal_slat_flow_b1");
}

#[test]
fn a_mismatched_slat_checkpoint_is_refused_before_loading() {
    let dir = common::fixture("stage2");
    let scratch = common::scratch_dir("slat_bad");
    // the TRELLIS weights under the Amodal3R config: the occlusion cross-attention is missing
    std::fs::copy(
        dir.join("tiny_amodal_slat_flow.json"),
        scratch.join("m.json"),
    )
    .unwrap();
    std::fs::copy(
        dir.join("tiny_slat_flow.safetensors"),
        scratch.join("m.safetensors"),
    )
    .unwrap();
    let e = SLatFlowModel::open(&CpuBackend, &scratch.join("m"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("m.safetensors") && e.contains("cross_attn_mask"),
        "{e}"
    );
}
