//! Stage 2 behind `contactgen reconstruct --stage2` (issue 17) on a tiny stage-2-capable model
//! folder (random TRELLIS-class checkpoints: stage 1 at 4³ → 16³ occupancy, a SLat flow and a mesh
//! decoder at 16³ → FlexiCubes at 64³): `mesh.ply` comes from stage 2 and `mesh_coarse.ply` from
//! stage 1, report.json has both stages' times and voxel counts; `auto` leaves stage 2 off on a
//! folder without it, `on` there is a clear error, `off` keeps stage 1 only. Random stage-2
//! checkpoints in the released configurations reproduce the published file sizes and load
//! strictly.

mod common;

use common::scratch_dir;
use contactgen::flow::rng::Rng;
use contactgen::models::random::{add_tiny_stage2, write_tiny_model_dir};
use contactgen::weights::safetensors::write_f32;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn run(args: &[&str]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

/// A TRELLIS-class tiny folder (flow at 4³, condition `[1, 9, 16]`), with or without stage 2.
fn folder(name: &str, stage2: bool) -> (PathBuf, PathBuf, PathBuf) {
    let d = scratch_dir(name);
    write_tiny_model_dir(&d, false, 4, 32, 16, &[16, 8, 8], 21).unwrap();
    if stage2 {
        add_tiny_stage2(&d, false, 16, 16, 31).unwrap();
    }
    let cond = d.join("cond.safetensors");
    write_f32(
        &cond,
        &[("cond", &[1, 9, 16], &Rng::new(2).normals(9 * 16))],
    )
    .unwrap();
    let contacts = d.join("contacts.txt");
    std::fs::write(&contacts, "0.2 -0.1 0.1\n-0.2 0.2 -0.2\n").unwrap();
    (d, cond, contacts)
}

fn reconstruct(
    d: &Path,
    cond: &Path,
    contacts: &Path,
    out: &Path,
    extra: &[&str],
) -> (bool, String) {
    let mut args = vec![
        "reconstruct",
        "--model",
        d.to_str().unwrap(),
        "--cond",
        cond.to_str().unwrap(),
        "--contacts",
        contacts.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "2",
        "--fine-radius",
        "2",
        "--quiet",
    ];
    if !extra.contains(&"--backend") {
        args.extend_from_slice(&["--backend", "cpu"]);
    }
    args.extend_from_slice(extra);
    run(&args)
}

fn report(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

#[test]
fn reconstruct_writes_the_stage2_mesh_and_keeps_the_coarse_one() {
    let (d, cond, contacts) = folder("stage2_on", true);
    let out = d.join("out");
    let (ok, err) = reconstruct(&d, &cond, &contacts, &out, &["--stage2-steps", "2"]);
    assert!(ok, "{err}");
    let r = report(&out);
    let s2 = &r["stage2"];
    assert_eq!(s2["ran"], true, "{s2}");
    let voxels = s2["voxels"].as_u64().unwrap();
    assert_eq!(voxels, r["occupied_voxels"].as_u64().unwrap());
    assert_eq!(s2["fine_voxels"].as_u64().unwrap(), 64 * voxels);
    assert_eq!(s2["mesh_resolution"], 64);
    assert_eq!(s2["sampler"]["steps"], 2);
    assert_eq!(s2["sampler"]["cfg_strength"], 3.0);
    for k in [
        "stage2_sample",
        "stage2_decode",
        "stage2_extract",
        "guided_pass",
    ] {
        assert!(r["timings_s"][k].as_f64().unwrap() >= 0.0, "timing {k}");
    }
    let mesh = contactgen::geometry::read_mesh(out.join("mesh.ply")).unwrap();
    let coarse = contactgen::geometry::read_mesh(out.join("mesh_coarse.ply")).unwrap();
    assert_eq!(
        r["mesh"]["faces"].as_u64().unwrap() as usize,
        mesh.faces.len()
    );
    assert_eq!(
        s2["coarse_mesh"]["faces"].as_u64().unwrap() as usize,
        coarse.faces.len()
    );
    assert!(!coarse.faces.is_empty());
    mesh.validate("stage-2 mesh").unwrap();
    // FlexiCubes vertices lie in the unit frame grown by the deformation's half cell at 64³, and
    // the stage-2 mesh differs from stage 1's marching-cubes surface (another extractor at 4×
    // the resolution)
    for v in &mesh.vertices {
        assert!(
            v.iter().all(|c| c.abs() <= 0.5 + 0.5 / 64.0 + 1e-6),
            "{v:?}"
        );
    }
    assert_ne!(mesh.vertices.len(), coarse.vertices.len());
}

#[test]
fn stage2_modes_auto_on_off() {
    // a folder without stage 2: auto runs stage 1 only and says why; on is refused early
    let (d, cond, contacts) = folder("stage2_absent", false);
    let out = d.join("auto");
    let (ok, err) = reconstruct(&d, &cond, &contacts, &out, &[]);
    assert!(ok, "{err}");
    let r = report(&out);
    assert_eq!(r["stage2"]["ran"], false);
    assert!(r["stage2"]["why"]
        .as_str()
        .unwrap()
        .contains("slat_flow_model"));
    assert!(!out.join("mesh_coarse.ply").exists());
    let (ok, err) = reconstruct(&d, &cond, &contacts, &d.join("on"), &["--stage2", "on"]);
    assert!(!ok);
    assert!(
        err.contains("--stage2 on") && err.contains("slat_flow_model"),
        "{err}"
    );
    let (ok, err) = reconstruct(&d, &cond, &contacts, &d.join("bad"), &["--stage2", "yes"]);
    assert!(!ok && err.contains("auto, on or off"), "{err}");

    // a folder with stage 2 whose decoder file is missing: auto says which file
    let (d, cond, contacts) = folder("stage2_missing", true);
    std::fs::remove_file(d.join("ckpts/slat_dec_mesh.safetensors")).unwrap();
    let out = d.join("auto");
    let (ok, err) = reconstruct(&d, &cond, &contacts, &out, &[]);
    assert!(ok, "{err}");
    let why = report(&out)["stage2"]["why"].as_str().unwrap().to_string();
    assert!(why.contains("slat_dec_mesh.safetensors"), "{why}");

    // off on a stage-2 folder
    let (d, cond, contacts) = folder("stage2_off", true);
    let out = d.join("off");
    let (ok, err) = reconstruct(&d, &cond, &contacts, &out, &["--stage2", "off"]);
    assert!(ok, "{err}");
    assert_eq!(report(&out)["stage2"]["ran"], false);
    assert!(!out.join("mesh_coarse.ply").exists());
}

/// The mesh decoder in the released configuration, written with random weights: the published
/// size to the byte, and a strict load. (The 1.2 GB flow's layout size is checked in
/// `models_slat_flow.rs`; `contactgen bench model --model slat-flow` writes and loads it.)
#[test]
fn a_random_released_mesh_decoder_has_the_published_size_and_loads() {
    use contactgen::models::random::{full_mesh_decoder_json, write_random_stage2_checkpoint};
    use contactgen::models::slat_mesh_decoder::SLatMeshDecoder;
    let d = scratch_dir("stage2_full_dec");
    let ck = d.join("slat_dec_mesh_swin8_B_64l8m256c_fp16");
    write_random_stage2_checkpoint(&ck, &full_mesh_decoder_json(), 1).unwrap();
    let size = std::fs::metadata(ck.with_extension("safetensors"))
        .unwrap()
        .len();
    assert_eq!(size, 181_903_412);
    let m = SLatMeshDecoder::open(&contactgen::ops::CpuBackend, &ck).unwrap();
    assert_eq!(m.cfg.model_channels, 768);
    std::fs::remove_dir_all(&d).ok();
}

/// `contactgen forward` on the stage-2 fixture checkpoints with the fixtures' own input files:
/// the outputs carry the fixtures' names and values (CPU tolerance 1e-4; grad.x 1e-3).
#[test]
fn forward_cli_runs_stage2_checkpoints_on_the_fixture_inputs() {
    use contactgen::weights::safetensors::SafeTensors;
    let dir = common::fixture("stage2");
    let out_dir = scratch_dir("stage2_forward");
    for (model, case, keys) in [
        (
            "tiny_amodal_slat_flow",
            "tiny_amodal_slat_flow_b1",
            &[
                "v",
                "grad.x",
                "block_out.0",
                "block_out.2",
                "info.coords_coarse",
            ][..],
        ),
        (
            "tiny_mesh_dec",
            "tiny_mesh_dec",
            &["out_feats", "out_coords", "block_out.1"][..],
        ),
    ] {
        let out = out_dir.join(format!("{case}.safetensors"));
        let (ok, err) = run(&[
            "forward",
            dir.join(model).to_str().unwrap(),
            "--inputs",
            dir.join(format!("{case}.in.safetensors")).to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "--taps",
            "all",
        ]);
        assert!(ok, "{case}: {err}");
        let got = SafeTensors::open(&out).unwrap();
        let exp = SafeTensors::open(&dir.join(format!("{case}.expected.safetensors"))).unwrap();
        for k in keys {
            let a: Vec<f32> = got.to_f64(k).unwrap().iter().map(|&v| v as f32).collect();
            let b: Vec<f32> = exp.to_f64(k).unwrap().iter().map(|&v| v as f32).collect();
            let tol = if *k == "grad.x" { 1e-3 } else { 1e-4 };
            common::assert_close(&format!("{case} {k}"), &a, &b, tol);
        }
    }
    // a missing input is named
    let (ok, err) = run(&[
        "forward",
        dir.join("tiny_mesh_dec").to_str().unwrap(),
        "--inputs",
        dir.join("tiny_slat_sampler.expected.safetensors")
            .to_str()
            .unwrap(),
        "--out",
        out_dir.join("bad.safetensors").to_str().unwrap(),
        "--backend",
        "cpu",
    ]);
    assert!(!ok && err.contains("`coords` is missing"), "{err}");
}

/// The same folder with `--backend gpu` (lavapipe): stage 2 runs on the GPU path (SLat flow,
/// sparse kernels, mesh decoder) and writes a stage-2 mesh.
#[test]
fn reconstruct_with_stage2_on_the_gpu_backend() {
    let (d, cond, contacts) = folder("stage2_gpu", true);
    let out = d.join("out");
    let (ok, err) = reconstruct(
        &d,
        &cond,
        &contacts,
        &out,
        &[
            "--stage2-steps",
            "1",
            "--backend",
            "gpu",
            "--guidance",
            "none",
        ],
    );
    assert!(ok, "{err}");
    let r = report(&out);
    assert_eq!(r["stage2"]["ran"], true);
    assert_eq!(r["backend"]["chosen"], "gpu", "{}", r["backend"]);
    let mesh = contactgen::geometry::read_mesh(out.join("mesh.ply")).unwrap();
    assert!(!mesh.faces.is_empty());
    assert!(out.join("mesh_coarse.ply").exists());
}

/// Truncated stage-2 files are refused with the file named, before anything is loaded: the
/// SLat flow and the mesh decoder cut short, and the decoder's weights under a mismatched
/// config (another width).
#[test]
fn truncated_or_mismatched_stage2_files_are_refused() {
    use contactgen::models::slat_flow::SLatFlowModel;
    use contactgen::models::slat_mesh_decoder::SLatMeshDecoder;
    use contactgen::ops::CpuBackend;
    let dir = common::fixture("stage2");
    let scratch = scratch_dir("stage2_truncated");
    for name in ["tiny_slat_flow", "tiny_mesh_dec"] {
        std::fs::copy(
            dir.join(format!("{name}.json")),
            scratch.join(format!("{name}.json")),
        )
        .unwrap();
        let bytes = std::fs::read(dir.join(format!("{name}.safetensors"))).unwrap();
        std::fs::write(
            scratch.join(format!("{name}.safetensors")),
            &bytes[..bytes.len() - 1000],
        )
        .unwrap();
    }
    let e = SLatFlowModel::open(&CpuBackend, &scratch.join("tiny_slat_flow"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("tiny_slat_flow.safetensors") && e.contains("truncated"),
        "{e}"
    );
    let e = SLatMeshDecoder::open(&CpuBackend, &scratch.join("tiny_mesh_dec"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("tiny_mesh_dec.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // the fixture decoder's weights under a config of another width
    let mut cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("tiny_mesh_dec.json")).unwrap())
            .unwrap();
    cfg["args"]["model_channels"] = serde_json::json!(512);
    std::fs::write(scratch.join("wide.json"), cfg.to_string()).unwrap();
    std::fs::copy(
        dir.join("tiny_mesh_dec.safetensors"),
        scratch.join("wide.safetensors"),
    )
    .unwrap();
    let e = SLatMeshDecoder::open(&CpuBackend, &scratch.join("wide"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("wide.safetensors") && e.contains("512"), "{e}");
}

/// The released TRELLIS SLat flow written with random weights: 1,203,755,136 B, the published
/// size, and its layout passes the strict check the loader runs first.
#[test]
fn a_random_released_slat_flow_has_the_published_size_and_a_strict_layout() {
    use contactgen::models::random::{full_slat_flow_json, write_random_stage2_checkpoint};
    use contactgen::models::slat_flow::SLatFlowConfig;
    use contactgen::weights::check_layout;
    use contactgen::weights::safetensors::SafeTensors;
    let d = scratch_dir("stage2_full_flow");
    let ck = d.join("slat_flow_img_dit_L_64l8p2_fp16");
    let cfg_json = full_slat_flow_json(false);
    write_random_stage2_checkpoint(&ck, &cfg_json, 1).unwrap();
    let path = ck.with_extension("safetensors");
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 1_203_755_136);
    let st = SafeTensors::open(&path).unwrap();
    let cfg = SLatFlowConfig::from_json(&ck.with_extension("json"), &cfg_json).unwrap();
    check_layout(&st, &cfg.expected()).unwrap();
    drop(st);
    std::fs::remove_dir_all(&d).ok();
}
