//! Stage 2 (issue 17) against the upstream fixtures of `../shared/fixtures/upstream/stage2/`, on
//! both backends (the CPU reference and the WGSL kernels on the GPU adapter, lavapipe in CI):
//! velocities and per-block taps of TRELLIS `SLatFlowModel` at batch 1 and at batch 2 with
//! different voxel counts and per-sample t, of Amodal3R `SLatFlowModelMaskAsCondWeighted` at
//! batch 1, their input gradients, the two samplers and the mesh decoder, at the fixture
//! README's suggested tolerances (§9, normalised): CPU 1e-4 (v, taps, out_feats), 1e-3 (grad.x),
//! 5e-4 (sampler); GPU 1e-3, 5e-3, 5e-3. Coarse sites and output coords exactly; strict loading.

mod common;
mod gpu_support;

use contactgen::models::slat_flow::SLatFlowModel;
use contactgen::ops::sparse::SparseCoords;
use contactgen::ops::CpuBackend;
use contactgen::weights::safetensors::SafeTensors;
use contactgen::Backend;

/// README §9 tolerances of one backend.
#[derive(Clone, Copy)]
struct Tol {
    name: &'static str,
    /// v, block_out.*, out_feats
    out: f32,
    /// grad.x
    grad: f32,
    /// x_step, pred_x0, v_hat, x0, slat
    sampler: f32,
}

const CPU: Tol = Tol {
    name: "cpu",
    out: 1e-4,
    grad: 1e-3,
    sampler: 5e-4,
};
const GPU: Tol = Tol {
    name: "gpu",
    out: 1e-3,
    grad: 5e-3,
    sampler: 5e-3,
};

fn case<B: Backend>(be: &B, tol: Tol, model: &str, case: &str) {
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(be, &dir.join(model)).unwrap();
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
        .forward(be, &coords, &x, &t, &cond.to_f32(), cond.shape, &taps)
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
        let b = b.as_ref().unwrap();
        eprintln!(
            "{} {case}: block_out.{i} normalised error {:.2e}",
            tol.name,
            common::norm_err(b, &want).0
        );
        common::assert_close(
            &format!("{} {case} block_out.{i}", tol.name),
            b,
            &want,
            tol.out,
        );
    }
    let want = exp.tensor("v").unwrap().to_f32();
    eprintln!(
        "{} {case}: v normalised error {:.2e}",
        tol.name,
        common::norm_err(&out.v, &want).0
    );
    common::assert_close(&format!("{} {case} v", tol.name), &out.v, &want, tol.out);
}

#[test]
fn slat_flow_batch1_matches_upstream() {
    case(&CpuBackend, CPU, "tiny_slat_flow", "tiny_slat_flow_b1");
}

#[test]
fn slat_flow_batch2_with_different_voxel_counts_matches_upstream() {
    case(&CpuBackend, CPU, "tiny_slat_flow", "tiny_slat_flow_b2");
}

#[test]
fn amodal_slat_flow_batch1_matches_upstream() {
    case(
        &CpuBackend,
        CPU,
        "tiny_amodal_slat_flow",
        "tiny_amodal_slat_flow_b1",
    );
}

/// The three flow cases on the GPU (one test: one adapter, its pipelines compiled once).
#[test]
fn slat_flow_on_the_gpu_matches_upstream() {
    let be = gpu_support::gpu();
    case(&*be, GPU, "tiny_slat_flow", "tiny_slat_flow_b1");
    case(&*be, GPU, "tiny_slat_flow", "tiny_slat_flow_b2");
    case(
        &*be,
        GPU,
        "tiny_amodal_slat_flow",
        "tiny_amodal_slat_flow_b1",
    );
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
fn sampler_case<B: Backend>(be: &B, tol: Tol, model: &str, case: &str, cfg_strength: f64) {
    use contactgen::flow::slat::{sample_slat, SLAT_MEAN, SLAT_STD};
    use contactgen::flow::SamplerParams;
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(be, &dir.join(model)).unwrap();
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
        be,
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
            common::assert_close(
                &format!("{} {case} {name}.{k}", tol.name),
                got,
                &want,
                tol.sampler,
            );
        }
    }
    common::assert_close(
        &format!("{} {case} x0", tol.name),
        &s.x0,
        &exp.tensor("x0").unwrap().to_f32(),
        tol.sampler,
    );
    let want = exp.tensor("slat").unwrap().to_f32();
    eprintln!(
        "{} {case}: slat normalised error {:.2e}",
        tol.name,
        common::norm_err(&s.slat, &want).0
    );
    common::assert_close(
        &format!("{} {case} slat", tol.name),
        &s.slat,
        &want,
        tol.sampler,
    );
}

#[test]
fn trellis_slat_sampler_matches_upstream() {
    sampler_case(&CpuBackend, CPU, "tiny_slat_flow", "tiny_slat_sampler", 5.0);
}

#[test]
fn amodal_slat_sampler_matches_upstream() {
    sampler_case(
        &CpuBackend,
        CPU,
        "tiny_amodal_slat_flow",
        "tiny_amodal_slat_sampler",
        3.0,
    );
}

#[test]
fn slat_samplers_on_the_gpu_match_upstream() {
    let be = gpu_support::gpu();
    sampler_case(&*be, GPU, "tiny_slat_flow", "tiny_slat_sampler", 5.0);
    sampler_case(
        &*be,
        GPU,
        "tiny_amodal_slat_flow",
        "tiny_amodal_slat_sampler",
        3.0,
    );
}

fn mesh_decoder_case<B: Backend>(be: &B, tol: Tol) {
    use contactgen::models::slat_mesh_decoder::{swin_windows, SLatMeshDecoder};
    let dir = common::fixture("stage2");
    let m = SLatMeshDecoder::open(be, &dir.join("tiny_mesh_dec")).unwrap();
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
        .forward(be, &coords, &inp.tensor("x").unwrap().to_f32())
        .unwrap();
    let t = tol.name;
    for (i, b) in out.block_out.iter().enumerate() {
        let want = exp.tensor(&format!("block_out.{i}")).unwrap().to_f32();
        eprintln!(
            "{t} mesh decoder: block_out.{i} normalised error {:.2e}",
            common::norm_err(b, &want).0
        );
        common::assert_close(
            &format!("{t} mesh decoder block_out.{i}"),
            b,
            &want,
            tol.out,
        );
    }
    let want = exp.tensor("info.h.upsample.0").unwrap().to_f32();
    eprintln!(
        "{t} mesh decoder: upsample.0 normalised error {:.2e}",
        common::norm_err(&out.upsample0, &want).0
    );
    common::assert_close(
        &format!("{t} mesh decoder upsample.0"),
        &out.upsample0,
        &want,
        tol.out,
    );
    assert_eq!(
        out.coords
            .coords
            .iter()
            .flatten()
            .copied()
            .collect::<Vec<i32>>(),
        ints(&exp, "out_coords"),
        "{t} out_coords"
    );
    let want = exp.tensor("out_feats").unwrap().to_f32();
    eprintln!(
        "{t} mesh decoder: out_feats normalised error {:.2e}",
        common::norm_err(&out.feats, &want).0
    );
    common::assert_close(
        &format!("{t} mesh decoder out_feats"),
        &out.feats,
        &want,
        tol.out,
    );
}

#[test]
fn mesh_decoder_matches_upstream() {
    mesh_decoder_case(&CpuBackend, CPU);
}

#[test]
fn mesh_decoder_on_the_gpu_matches_upstream() {
    mesh_decoder_case(&*gpu_support::gpu(), GPU);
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
/// at the fixture README's tolerance (CPU 1e-3, GPU 5e-3).
fn grad_case<B: Backend>(be: &B, tol: Tol, model: &str, case: &str) {
    let dir = common::fixture("stage2");
    let m = SLatFlowModel::open(be, &dir.join(model)).unwrap();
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
            be,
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
        "{} {case}: grad.x normalised error {:.2e}",
        tol.name,
        common::norm_err(&g, &want).0
    );
    common::assert_close(&format!("{} {case} grad.x", tol.name), &g, &want, tol.grad);
}

fn grad_cases<B: Backend>(be: &B, tol: Tol) {
    grad_case(be, tol, "tiny_slat_flow", "tiny_slat_flow_b1");
    grad_case(be, tol, "tiny_slat_flow", "tiny_slat_flow_b2");
    grad_case(be, tol, "tiny_amodal_slat_flow", "tiny_amodal_slat_flow_b1");
}

#[test]
fn slat_flow_input_gradients_match_upstream_autograd() {
    grad_cases(&CpuBackend, CPU);
}

#[test]
fn slat_flow_input_gradients_on_the_gpu_match_upstream_autograd() {
    grad_cases(&*gpu_support::gpu(), GPU);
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
