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

/// The stage-2 sampler as `sample_slat` runs it: 5 steps, the released CFG settings (TRELLIS
/// cfg 5, Amodal3R cfg 3 via `inference.py`), the zero negative condition, de-normalisation.
fn sampler_case(model: &str, case: &str, cfg_strength: f64) {
    use contactgen::flow::slat::{sample_slat, SLAT_MEAN, SLAT_STD};
    use contactgen::flow::SamplerParams;
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(&CpuBackend, &dir.join(model)).unwrap();
    let inp = SafeTensors::open(&dir.join(format!("{case}.in.safetensors"))).unwrap();
    let exp = SafeTensors::open(&dir.join(format!("{case}.expected.safetensors"))).unwrap();
    let flat: Vec<i32> = inp
        .to_f64("coords")
        .unwrap()
        .iter()
        .map(|&v| v as i32)
        .collect();
    let coords = SparseCoords::from_flat(&flat, "coords").unwrap();
    let cond = inp.tensor("cond").unwrap();
    let params = SamplerParams {
        steps: 5,
        cfg_strength,
        ..SamplerParams::amodal3r()
    };
    let s = sample_slat(
        &CpuBackend,
        &m,
        &coords,
        &cond.to_f32(),
        cond.shape,
        &inp.tensor("noise").unwrap().to_f32(),
        &params,
        (&SLAT_MEAN, &SLAT_STD),
    )
    .unwrap();
    let t_seq = exp.to_f64("t_seq").unwrap();
    let model_t = exp.tensor("model_t").unwrap().to_f32();
    let cfg = exp.to_f64("cfg_applied").unwrap();
    for (k, st) in s.steps.iter().enumerate() {
        assert!((st.t - t_seq[k]).abs() < 1e-12, "t_{k}");
        assert_eq!(st.model_t, model_t[k], "model_t {k}");
        assert_eq!(st.cfg, cfg[k] == 1.0, "cfg at step {k}");
        for (name, got) in [
            ("x_step", &st.x),
            ("pred_x0", &st.pred_x0),
            ("info.v_hat", &st.v_hat),
        ] {
            let want = exp.tensor(&format!("{name}.{k}")).unwrap().to_f32();
            common::assert_close(&format!("{case} {name}.{k}"), got, &want, 5e-4);
        }
    }
    common::assert_close(
        &format!("{case} x0"),
        &s.x0,
        &exp.tensor("x0").unwrap().to_f32(),
        5e-4,
    );
    let want = exp.tensor("slat").unwrap().to_f32();
    eprintln!(
        "{case}: slat normalised error {:.2e}",
        common::norm_err(&s.slat, &want).0
    );
    common::assert_close(&format!("{case} slat"), &s.slat, &want, 5e-4);
}

#[test]
fn trellis_slat_sampler_matches_upstream() {
    sampler_case("tiny_slat_flow", "tiny_slat_sampler", 5.0);
}

#[test]
fn amodal_slat_sampler_matches_upstream() {
    sampler_case("tiny_amodal_slat_flow", "tiny_amodal_slat_sampler", 3.0);
}

#[test]
fn mesh_decoder_matches_upstream() {
    use contactgen::models::slat_mesh_decoder::{swin_windows, SLatMeshDecoder};
    let dir = common::fixture("stage2");
    let m = SLatMeshDecoder::open(&dir.join("tiny_mesh_dec")).unwrap();
    let inp = SafeTensors::open(&dir.join("tiny_mesh_dec.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_mesh_dec.expected.safetensors")).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let coords = SparseCoords::from_flat(&ints(&inp, "coords"), "coords").unwrap();
    // the swin windows: sizes in upstream's window order, and each voxel's window
    for i in 0..2usize {
        let w = swin_windows(&coords, 8, 4 * (i % 2));
        let sizes: Vec<i32> = w.iter().map(|r| r.len() as i32).collect();
        assert_eq!(
            sizes,
            ints(&exp, &format!("info.window_seq_lens.{i}")),
            "block {i} windows"
        );
        let mut id = vec![0i32; coords.len()];
        for (k, rows) in w.iter().enumerate() {
            rows.iter().for_each(|&r| id[r] = k as i32);
        }
        assert_eq!(
            id,
            ints(&exp, &format!("info.window_id.{i}")),
            "block {i} window ids"
        );
    }
    let out = m
        .forward(&coords, &inp.tensor("x").unwrap().to_f32())
        .unwrap();
    for (i, b) in out.block_out.iter().enumerate() {
        let want = exp.tensor(&format!("block_out.{i}")).unwrap().to_f32();
        common::assert_close(&format!("mesh decoder block_out.{i}"), b, &want, TOL);
    }
    let want = exp.tensor("info.h.upsample.0").unwrap().to_f32();
    common::assert_close("mesh decoder upsample.0", &out.upsample0, &want, TOL);
    assert_eq!(
        out.coords
            .coords
            .iter()
            .flatten()
            .copied()
            .collect::<Vec<i32>>(),
        ints(&exp, "out_coords")
    );
    let want = exp.tensor("out_feats").unwrap().to_f32();
    eprintln!(
        "mesh decoder: out_feats normalised error {:.2e}",
        common::norm_err(&out.feats, &want).0
    );
    common::assert_close("mesh decoder out_feats", &out.feats, &want, TOL);
}

/// The layouts the stage-2 loaders require reproduce the tiny fixtures' and the released files'
/// sizes to the byte (fixture README §3, §4.4: 1,203,755,136 B flow, 181,903,412 B mesh decoder).
#[test]
fn stage2_layouts_reproduce_the_released_file_sizes() {
    use contactgen::models::slat_flow::SLatFlowConfig;
    use contactgen::models::slat_mesh_decoder::MeshDecoderConfig;
    use contactgen::weights::layout::predicted_file_size;
    let p = std::path::Path::new("released.json");
    let flow = serde_json::json!({"name": "SLatFlowModel", "args": {
        "resolution": 64, "in_channels": 8, "out_channels": 8, "model_channels": 1024,
        "cond_channels": 1024, "num_blocks": 24, "num_heads": 16, "mlp_ratio": 4, "patch_size": 2,
        "num_io_res_blocks": 2, "io_block_channels": [128], "pe_mode": "ape", "qk_rms_norm": true,
        "use_fp16": true}});
    let f = SLatFlowConfig::from_json(p, &flow).unwrap();
    assert_eq!(predicted_file_size(&f.expected()), 1_203_755_136);
    let dec = serde_json::json!({"name": "SLatMeshDecoder", "args": {
        "resolution": 64, "model_channels": 768, "latent_channels": 8, "num_blocks": 12,
        "num_heads": 12, "mlp_ratio": 4, "attn_mode": "swin", "window_size": 8, "use_fp16": true,
        "representation_config": {"use_color": true}}});
    let d = MeshDecoderConfig::from_json(p, &dec).unwrap();
    assert_eq!(predicted_file_size(&d.expected()), 181_903_412);
    let dir = common::fixture("stage2");
    for (name, size) in [
        ("tiny_slat_flow", 1_128_360u64),
        ("tiny_amodal_slat_flow", 1_205_448),
    ] {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        let c = SLatFlowConfig::from_json(p, &v).unwrap();
        assert_eq!(predicted_file_size(&c.expected()), size, "{name}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("tiny_mesh_dec.json")).unwrap())
            .unwrap();
    let c = MeshDecoderConfig::from_json(p, &v).unwrap();
    assert_eq!(predicted_file_size(&c.expected()), 4_493_844);
}

/// The hand-written input gradient against upstream autograd (`grad.x` = ∂/∂x Σ grad_seed.v ⊙ v),
/// at the fixture README's CPU tolerance 1e-3.
fn grad_case(model: &str, case: &str) {
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(&CpuBackend, &dir.join(model)).unwrap();
    let inp = SafeTensors::open(&dir.join(format!("{case}.in.safetensors"))).unwrap();
    let exp = SafeTensors::open(&dir.join(format!("{case}.expected.safetensors"))).unwrap();
    let flat: Vec<i32> = inp
        .to_f64("coords")
        .unwrap()
        .iter()
        .map(|&v| v as i32)
        .collect();
    let coords = SparseCoords::from_flat(&flat, "coords").unwrap();
    let cond = inp.tensor("cond").unwrap();
    let g = m
        .backward_input(
            &CpuBackend,
            &coords,
            &inp.tensor("x").unwrap().to_f32(),
            &inp.tensor("t").unwrap().to_f32(),
            &cond.to_f32(),
            cond.shape,
            &inp.tensor("grad_seed.v").unwrap().to_f32(),
        )
        .unwrap();
    let want = exp.tensor("grad.x").unwrap().to_f32();
    eprintln!(
        "{case}: grad.x normalised error {:.2e}",
        common::norm_err(&g, &want).0
    );
    common::assert_close(&format!("{case} grad.x"), &g, &want, 1e-3);
}

#[test]
fn slat_flow_input_gradients_match_upstream_autograd() {
    grad_case("tiny_slat_flow", "tiny_slat_flow_b1");
    grad_case("tiny_slat_flow", "tiny_slat_flow_b2");
    grad_case("tiny_amodal_slat_flow", "tiny_amodal_slat_flow_b1");
}

#[test]
fn inspect_understands_stage2_checkpoints() {
    let bin = env!("CARGO_BIN_EXE_contactgen");
    let dir = common::fixture("stage2");
    for m in ["tiny_slat_flow", "tiny_amodal_slat_flow", "tiny_mesh_dec"] {
        let o = std::process::Command::new(bin)
            .arg("inspect")
            .arg(dir.join(m))
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{m}: {out}");
        assert!(
            out.contains("layout      OK") && out.contains("(equal)"),
            "{m}: {out}"
        );
    }
    // a mismatched file: exit code 1 and the missing keys named
    let scratch = common::scratch_dir("slat_inspect_bad");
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
    let o = std::process::Command::new(bin)
        .arg("inspect")
        .arg(scratch.join("m"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cross_attn_mask"));
}
