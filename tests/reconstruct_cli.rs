//! `contactgen reconstruct` end to end on tiny model folders (the test writes `pipeline.json`
//! next to random tiny checkpoints): from a condition file and from a PNG + mask (with a tiny
//! random DINOv2 at 518²), writing a readable mesh, `occupancy.safetensors` and `report.json`;
//! and the clear errors for bad inputs.

mod common;

use common::{fixture, scratch_dir};
use contactgen::flow::rng::Rng;
use contactgen::models::random::write_tiny_model_dir;
use contactgen::weights::safetensors::{write_f32, SafeTensors};
use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_contactgen"))
}

/// Amodal3R tiny folder (flow at 8³, cond width 16) with a tiny DINOv2 at 518² of width 16.
fn amodal_dir(name: &str) -> PathBuf {
    let d = scratch_dir(name);
    write_tiny_model_dir(&d, true, 8, 32, 16, &[16, 8, 8], 11).unwrap();
    common::write_tiny_dinov2(&d, 5);
    d
}

fn contacts(d: &Path) -> PathBuf {
    let p = d.join("contacts.txt");
    std::fs::write(
        &p,
        "# three contacts\n0.30 -0.20 0.10\n-0.25 0.30 -0.30\n\n0.1 0.35 0.3  # trailing comment\n",
    )
    .unwrap();
    p
}

fn run(args: &[&str]) -> (bool, String) {
    let o = bin().args(args).output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

/// `OUT/report.json`, parsed.
fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// The README's main job on the embedded default (CPU backend, quiet) with `extra` arguments,
/// from the crate root, into a scratch folder `name`; fails the test on a non-zero exit.
fn main_job(name: &str, extra: &[&str]) -> PathBuf {
    let out = scratch_dir(name);
    let st = bin()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args([
            "reconstruct",
            "--image",
            "examples/mug.png",
            "--mask",
            "examples/mug_mask.png",
            "--backend",
            "cpu",
            "--quiet",
        ])
        .args(extra)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    out
}

#[test]
fn reconstruct_from_image_and_mask_writes_mesh_report_and_inputs() {
    let d = amodal_dir("rec_image");
    let out = d.join("out");
    let c = contacts(&d);
    let (ok, err) = run(&[
        "reconstruct",
        "--model",
        d.to_str().unwrap(),
        "--image",
        fixture("amodal_preprocess.rgb.png").to_str().unwrap(),
        "--mask",
        fixture("amodal_preprocess.mask.png").to_str().unwrap(),
        "--contacts",
        c.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--backend",
        "cpu",
        "--steps",
        "4",
        "--save-inputs",
        "--quiet",
    ]);
    assert!(ok, "{err}");
    let mesh = contactgen::geometry::read_mesh(out.join("mesh.ply")).unwrap();
    let report = report(&out);
    assert_eq!(
        report["mesh"]["faces"].as_u64().unwrap() as usize,
        mesh.faces.len()
    );
    assert_eq!(report["guidance"]["kind"], "feature");
    assert_eq!(report["sampler"]["steps"], 4);
    assert_eq!(report["energies_per_step"].as_array().unwrap().len(), 4);
    assert_eq!(report["contacts"].as_array().unwrap().len(), 3);
    assert!(
        report["preprocessing"]["crop"]["scale"].is_array(),
        "crop recorded: {}",
        report["preprocessing"]
    );
    for k in [
        "condition",
        "reference_pass",
        "guided_pass",
        "decode",
        "mesh",
        "total",
    ] {
        assert!(
            report["timings_s"][k].is_number(),
            "timing {k} missing: {}",
            report["timings_s"]
        );
    }
    let occ = SafeTensors::open(&out.join("occupancy.safetensors")).unwrap();
    assert_eq!(occ.tensor("logits").unwrap().shape, &[1, 1, 32, 32, 32]);
    assert_eq!(
        occ.tensor("reference.latent").unwrap().shape,
        &[1, 8, 8, 8, 8]
    );
    for f in ["input_image.png", "input_visible.png", "input_occluded.png"] {
        let img = contactgen::vision::image_io::load_image(&out.join(f)).unwrap();
        assert_eq!((img.width, img.height), (518, 518), "{f}");
    }
}

#[test]
fn reconstruct_from_condition_file_all_guidance_kinds_and_formats() {
    let d = scratch_dir("rec_cond");
    write_tiny_model_dir(&d, false, 8, 32, 16, &[16, 8, 8], 3).unwrap();
    let cond = d.join("cond.safetensors");
    write_f32(
        &cond,
        &[("cond", &[1, 9, 16], &Rng::new(1).normals(9 * 16))],
    )
    .unwrap();
    let c = contacts(&d);
    for (kind, fmt) in [("none", "obj"), ("voxel", "glb"), ("latent", "ply")] {
        let out = d.join(format!("out_{kind}"));
        let (ok, err) = run(&[
            "reconstruct",
            "--model",
            d.to_str().unwrap(),
            "--cond",
            cond.to_str().unwrap(),
            "--contacts",
            c.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "--guidance",
            kind,
            "--steps",
            "3",
            "--mesh-format",
            fmt,
            "--quiet",
            "--fine-radius",
            "3",
        ]);
        assert!(ok, "{kind}: {err}");
        let m = contactgen::geometry::read_mesh(out.join(format!("mesh.{fmt}"))).unwrap();
        let r = report(&out);
        assert_eq!(
            r["mesh"]["faces"].as_u64().unwrap() as usize,
            m.faces.len(),
            "{kind}"
        );
        assert_eq!(r["guidance"]["applied"], kind != "none");
    }
}

#[test]
fn bad_inputs_give_clear_errors() {
    let d = amodal_dir("rec_bad");
    let out = d.join("out");
    let rgb = fixture("amodal_preprocess.rgb.png");
    let mask = fixture("amodal_preprocess.mask.png");
    let base = |extra: &[&str]| -> (bool, String) {
        let mut a = vec![
            "reconstruct",
            "--model",
            d.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "--steps",
            "2",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    // --carve on with a model of the object frame (the random amodal folder has no "frame"):
    // refused before any work, naming its pipeline.json
    let (ok, err) = base(&[
        "--image",
        rgb.to_str().unwrap(),
        "--mask",
        mask.to_str().unwrap(),
        "--carve",
        "on",
    ]);
    assert!(
        !ok && err.contains("object frame") && err.contains("pipeline.json"),
        "{err}"
    );
    let (ok, err) = base(&["--carve", "sometimes"]);
    assert!(!ok && err.contains("--carve"), "{err}");
    // a contact file with a bad line: the error names the file and the line
    let bad = d.join("bad_contacts.txt");
    std::fs::write(&bad, "0 0 0\n0.1 zero 0.2\n").unwrap();
    let (ok, err) = base(&[
        "--image",
        rgb.to_str().unwrap(),
        "--mask",
        mask.to_str().unwrap(),
        "--contacts",
        bad.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("bad_contacts.txt") && err.contains('2'),
        "{err}"
    );
    // a mask whose size differs from the image
    let small = d.join("small_mask.png");
    contactgen::vision::image_io::save_png(
        &contactgen::vision::image_io::Image8::from_vec(10, 10, 1, vec![188; 100]).unwrap(),
        &small,
    )
    .unwrap();
    let (ok, err) = base(&[
        "--image",
        rgb.to_str().unwrap(),
        "--mask",
        small.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("small_mask.png") && err.contains("10×10"),
        "{err}"
    );
    // an empty visible region
    let empty = d.join("empty_mask.png");
    contactgen::vision::image_io::save_png(
        &contactgen::vision::image_io::Image8::from_vec(200, 160, 1, vec![255; 200 * 160]).unwrap(),
        &empty,
    )
    .unwrap();
    let (ok, err) = base(&[
        "--image",
        rgb.to_str().unwrap(),
        "--mask",
        empty.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("visible"), "{err}");
    // a non-image file
    let junk = d.join("junk.png");
    std::fs::write(&junk, b"this is not a png").unwrap();
    let (ok, err) = base(&[
        "--image",
        junk.to_str().unwrap(),
        "--mask",
        mask.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("junk.png"), "{err}");
    // a condition of the wrong width
    let cond = d.join("cond.safetensors");
    write_f32(&cond, &[("cond", &[1, 4112, 24], &vec![0.0; 4112 * 24])]).unwrap();
    let (ok, err) = base(&["--cond", cond.to_str().unwrap()]);
    assert!(!ok && err.contains("cond") && err.contains("16"), "{err}");
    // a checkpoint named by pipeline.json that does not exist
    let pj = d.join("pipeline.json");
    let text = std::fs::read_to_string(&pj)
        .unwrap()
        .replace("ckpts/ss_dec", "ckpts/missing_dec");
    std::fs::write(&pj, text).unwrap();
    let (ok, err) = base(&["--cond", cond.to_str().unwrap()]);
    assert!(
        !ok && err.contains("missing_dec") && err.contains("sparse_structure_decoder"),
        "{err}"
    );
}

/// `bench model` refuses a bad `--repeats` before it builds any model.
#[test]
fn bench_model_refuses_zero_repeats() {
    let (ok, err) = run(&["bench", "model", "--backend", "cpu", "--repeats", "0"]);
    assert!(!ok && err.contains("--repeats"), "{err}");
    let (ok, err) = run(&["bench", "model", "--backend", "cpu", "--repeats", "two"]);
    assert!(!ok && err.contains("repeats"), "{err}");
}

/// The README's main job on the embedded default model (CPU backend, as fast as lavapipe for a
/// model this small): the shipped folder loads, and the result is a closed mesh inside the unit
/// cube with a report whose guidance settings and frame come from the folder's pipeline.json.
#[test]
fn main_job_on_the_embedded_default_model() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let out = main_job(
        "main_job_default",
        &["--contacts", "examples/mug_contacts.txt"],
    );
    let mesh = contactgen::geometry::read_mesh(out.join("mesh.ply")).unwrap();
    assert!(!mesh.faces.is_empty(), "empty mesh from the default model");
    assert!(mesh.is_closed());
    let (lo, hi) = mesh.bounds().unwrap();
    assert!(lo.min_element() >= -0.5 - 1e-4 && hi.max_element() <= 0.5 + 1e-4);
    let r = report(&out);
    assert_eq!(r["guidance"]["fine_radius"], 5, "{}", r["guidance"]);
    // λ is the folder's own (pipeline.json's contact_guidance), not the paper's default of 1
    let pj: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("assets/default-model/pipeline.json")).unwrap(),
    )
    .unwrap();
    let lambda = &pj["args"]["contact_guidance"]["lambda"]["feature"];
    assert!(lambda[0].as_f64().is_some_and(|l| l > 1.0), "{lambda}");
    assert_eq!(r["guidance"]["lambda"], *lambda, "{}", r["guidance"]);
    // the default is trained in the camera's view frame: contacts and mesh are in that frame
    assert_eq!(r["frame"], "view", "{}", r["frame"]);
    // and with its occluded pixels grey in the picture (pipeline.json "occluder_fill")
    assert_eq!(
        r["preprocessing"]["occluder_fill"],
        serde_json::json!([128, 128, 128]),
        "{}",
        r["preprocessing"]
    );
    // and carves what the picture shows as background (pipeline.json "background_carving")
    let bc = &r["background_carving"];
    assert_eq!(bc["on"], true, "{bc}");
    assert_eq!(bc["settings"], pj["args"]["background_carving"], "{bc}");
    let (rays, missed) = (
        bc["visible_rays"].as_u64().unwrap(),
        bc["visible_rays_missed"].as_u64().unwrap(),
    );
    assert!(rays > 1000 && missed < rays, "{bc}");
    assert!(bc["occupied_voxels_removed"].is_u64(), "{bc}");
    // --carve off: the same job without it, said so in the report
    let r = report(&main_job(
        "main_job_default_uncarved",
        &["--guidance", "none", "--carve", "off"],
    ));
    assert_eq!(
        r["background_carving"]["on"], false,
        "{}",
        r["background_carving"]
    );
    assert_eq!(r["background_carving"]["why"], "--carve off");
}

/// Contacts outside the generator's frame [-0.5, 0.5]³: refused by default (file, line, point and
/// bounds in the message, non-zero exit), clamped or dropped on request (counted on stderr and in
/// report.json); a non-finite coordinate is refused under every policy. report.json also records
/// the backend choice.
#[test]
fn contacts_outside_the_frame_are_refused_unless_clamped_or_dropped() {
    let d = scratch_dir("rec_outside");
    write_tiny_model_dir(&d, false, 8, 32, 16, &[16, 8, 8], 3).unwrap();
    let cond = d.join("cond.safetensors");
    write_f32(
        &cond,
        &[("cond", &[1, 9, 16], &Rng::new(1).normals(9 * 16))],
    )
    .unwrap();
    let far = d.join("far_contacts.txt");
    std::fs::write(&far, "0.1 0.2 0.3\n# comment\n5 5 5\n0.2 -0.3 0.1\n").unwrap();
    let base = |out: &str, extra: &[&str]| -> (bool, String, PathBuf) {
        let out = d.join(out);
        let mut a = vec![
            "reconstruct",
            "--model",
            d.to_str().unwrap(),
            "--cond",
            cond.to_str().unwrap(),
            "--contacts",
            far.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--guidance",
            "voxel",
            "--steps",
            "2",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        let (ok, err) = run(&a);
        (ok, err, out)
    };
    // the default: a non-zero exit with a message naming file, line, point and bounds
    let (ok, err, out) = base("out_error", &["--backend", "cpu"]);
    assert!(!ok, "an out-of-frame contact was accepted: {err}");
    for want in ["far_contacts.txt", "line 3", "(5, 5, 5)", "[-0.5, 0.5]³"] {
        assert!(err.contains(want), "{want:?} missing in: {err}");
    }
    assert!(!out.join("report.json").exists());
    // clamp: the point moves onto the box's corner, counted on stderr and in report.json
    let (ok, err, out) = base(
        "out_clamp",
        &["--backend", "cpu", "--contacts-outside", "clamp"],
    );
    assert!(ok, "{err}");
    assert!(
        err.contains("1 contact(s)") && err.contains("clamped"),
        "{err}"
    );
    let r = report(&out);
    assert_eq!(r["contacts_outside"]["policy"], "clamp");
    assert_eq!(r["contacts_outside"]["affected"], 1);
    assert_eq!(r["contacts_outside"]["points"][0]["at"], "line 3");
    assert_eq!(r["contacts"].as_array().unwrap().len(), 3);
    assert_eq!(r["contacts"][1], serde_json::json!([0.5, 0.5, 0.5]));
    assert_eq!(
        r["backend"],
        serde_json::json!({"requested": "cpu", "chosen": "cpu", "reason": "forced by --backend cpu"})
    );
    // drop, with the default backend (auto: whichever this machine's adapter calls for)
    let (ok, err, out) = base("out_drop", &["--contacts-outside", "drop"]);
    assert!(ok, "{err}");
    assert!(
        err.contains("1 contact(s)") && err.contains("dropped"),
        "{err}"
    );
    let r = report(&out);
    assert_eq!(r["contacts_outside"]["affected"], 1);
    assert_eq!(r["contacts"].as_array().unwrap().len(), 2);
    assert_eq!(r["backend"]["requested"], "auto");
    assert!(
        ["cpu", "gpu"].contains(&r["backend"]["chosen"].as_str().unwrap())
            && r["backend"]["reason"].as_str().unwrap().starts_with("auto"),
        "{}",
        r["backend"]
    );
    // non-finite coordinates: refused whatever the policy
    std::fs::write(&far, "0 0 0\n0.1 nan 0.2\n").unwrap();
    for policy in ["error", "clamp", "drop"] {
        let (ok, err, _) = base(
            "out_nan",
            &["--backend", "cpu", "--contacts-outside", policy],
        );
        assert!(
            !ok && err.contains("far_contacts.txt") && err.contains("line 2"),
            "{policy}: {err}"
        );
    }
    // a bad policy names the choices
    let (ok, err, _) = base("out_bad", &["--contacts-outside", "wrap"]);
    assert!(!ok && err.contains("error, clamp or drop"), "{err}");
}
