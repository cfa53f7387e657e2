//! `contactgen bench synthetic` end to end on 2 shared meshes with a tiny random Amodal3R model
//! (flow at 8³, decoder to 32³ with a positive output bias so shapes are not empty, tiny DINOv2
//! at 518²), 2 sampler steps, 64² renders, CPU backend: every file is written, the table's
//! numbers are the means / medians of results.json, the contacts lie on the GT surface and are
//! hidden from the camera, the panels decode at 4·64 × 64.

mod common;

use common::{scratch_dir, shared_dir};
use contactgen::backend::HostData;
use contactgen::geometry::{point_mesh_distance, read_mesh};
use contactgen::models::random::write_tiny_model_dir;
use contactgen::render::{render_cpu, Camera, SceneObject};
use contactgen::weights::safetensors::{write, HostTensor, SafeTensors};
use glam::Vec3;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Tiny Amodal3R folder whose decoder output bias is 0.5.
fn model_dir(name: &str) -> PathBuf {
    let d = scratch_dir(name);
    write_tiny_model_dir(&d, true, 8, 32, 16, &[16, 8], 11).unwrap();
    let dec = d.join("ckpts/ss_dec.safetensors");
    let st = SafeTensors::open(&dec).unwrap();
    let names: Vec<String> = st.names().map(|s| s.to_string()).collect();
    let mut host: Vec<(String, Vec<usize>, HostTensor)> = names
        .iter()
        .map(|n| {
            let v = st.tensor(n).unwrap();
            (n.clone(), v.shape.to_vec(), v.to_host())
        })
        .collect();
    drop(st);
    let bias = host
        .iter_mut()
        .find(|(n, _, _)| n == "out_layer.2.bias")
        .expect("decoder output bias");
    let n = bias.2.len();
    bias.2 = HostTensor::F32(vec![0.5; n]);
    let views: Vec<(&str, &[usize], HostData<'_>)> = host
        .iter()
        .map(|(n, s, t)| (n.as_str(), s.as_slice(), t.as_host_data()))
        .collect();
    write(&dec, &views).unwrap();
    common::write_tiny_dinov2(&d, 5);
    d
}

/// `contactgen bench synthetic --model MODEL --meshes <shared meshes> --out OUT` plus `extra`.
fn bench_synthetic(model: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let meshes = shared_dir().join("data/meshes");
    let mut args = vec![
        "bench",
        "synthetic",
        "--model",
        model.to_str().unwrap(),
        "--meshes",
        meshes.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(&args)
        .output()
        .unwrap()
}

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// The cells of the table rows of section `heading` (method → cells after the method name).
fn section(md: &str, heading: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut on = false;
    for line in md.lines() {
        if line.starts_with("## ") {
            on = line == heading;
            continue;
        }
        if on
            && line.starts_with("| ")
            && !line.starts_with("| method")
            && !line.starts_with("| ---")
        {
            out.push(
                line.trim_matches('|')
                    .split('|')
                    .map(|c| c.trim().to_string())
                    .collect(),
            );
        }
    }
    out
}

#[test]
fn synthetic_protocol_on_two_shared_meshes() {
    let model = model_dir("synthetic_model");
    let out = scratch_dir("synthetic_out");
    let o = bench_synthetic(
        &model,
        &out,
        &[
            "--objects",
            "2",
            "--seed",
            "3",
            "--backend",
            "cpu",
            "--steps",
            "2",
            "--cfg",
            "1.5",
            "--rescale-t",
            "2",
            "--side",
            "64",
            "--samples",
            "2000",
            "--methods",
            "none,voxel,latent,feature,box",
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("[synthetic 1/"), "progress on stderr: {err}");
    let res = json(&out.join("results.json"));
    // the sampler overrides are what ran
    assert_eq!(res["protocol"]["steps"], 2);
    assert_eq!(res["protocol"]["cfg_strength"], 1.5);
    assert_eq!(res["protocol"]["rescale_t"], 2.0);
    let objects = res["objects"].as_array().unwrap();
    assert_eq!(objects.len(), 2);
    let rows = res["rows"].as_array().unwrap();
    // 2 objects × 2 conditions × 5 methods
    assert_eq!(rows.len(), 20, "{rows:#?}");
    for obj in objects {
        assert!(obj["skipped"].is_null(), "{obj}");
        let id = obj["id"].as_str().unwrap();
        let dir = out.join("objects").join(id);
        for f in [
            "input.png",
            "mask.png",
            "contacts.txt",
            "panel_oracle.png",
            "panel_visible.png",
        ] {
            assert!(dir.join(f).is_file(), "{id}: {f} missing");
        }
        for c in ["oracle", "visible"] {
            let p = contactgen::vision::image_io::load_image(&dir.join(format!("panel_{c}.png")))
                .unwrap();
            assert_eq!((p.width, p.height), (5 * 64, 64), "{id} panel {c}");
        }
        let s = obj["conditions"]["visible"]["similarity"]["scale"]
            .as_f64()
            .unwrap();
        assert!(s > 1.0, "{id}: the visible crop should zoom in, scale {s}");
        // a model without pipeline.json "frame" generates in the object frame: no rotation
        let sim = &obj["conditions"]["visible"]["similarity"];
        assert_eq!(sim["frame"], "object");
        assert_eq!(sim["rotation_xyzw"], json!([0.0, 0.0, 0.0, 1.0]));
        // contacts: on the GT surface, hidden from the camera
        assert!(!obj["normalized"].as_bool().unwrap());
        let gt = read_mesh(obj["mesh"].as_str().unwrap()).unwrap();
        let contacts: Vec<Vec3> = obj["contacts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                let v: Vec<f32> = c
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect();
                Vec3::new(v[0], v[1], v[2])
            })
            .collect();
        assert_eq!(contacts.len(), 10);
        for d in point_mesh_distance(&gt, &contacts).unwrap() {
            assert!(d <= 1e-5, "{id}: contact {d} off the surface");
        }
        let cam = &obj["camera"];
        let (yaw, pitch) = (
            cam["yaw"].as_f64().unwrap() as f32,
            cam["pitch"].as_f64().unwrap() as f32,
        );
        let cam = Camera::trellis(yaw, pitch, 2.0, 40.0, 64, 64).unwrap();
        let fr = render_cpu(
            &cam,
            &[SceneObject {
                mesh: &gt,
                colour: [1.0; 3],
                id: 1,
            }],
        )
        .unwrap();
        for c in &contacts {
            let q = cam.project(*c).unwrap();
            let (x, y) = (q.x.floor() as i64, q.y.floor() as i64);
            if x < 0 || y < 0 || x >= 64 || y >= 64 {
                continue;
            }
            let i = y as usize * 64 + x as usize;
            assert_eq!(
                fr.mask[i], 1,
                "{id}: contact {c} projects onto the background"
            );
            assert!(
                fr.depth[i] < q.z - 1e-3,
                "{id}: contact {c} at depth {} is visible (depth buffer {})",
                q.z,
                fr.depth[i]
            );
        }
    }
    // every row has its metrics (the biased decoder gives non-empty shapes)
    for r in rows {
        assert!(r["error"].is_null(), "{r}");
        for k in [
            "cd_l1",
            "cd_l2",
            "f_001",
            "f_002",
            "f_005",
            "contact_mean",
            "contact_max",
        ] {
            assert!(r[k].as_f64().unwrap().is_finite(), "{k} in {r}");
        }
        let m = r["method"].as_str().unwrap();
        let (c, id) = (
            r["condition"].as_str().unwrap(),
            r["object"].as_str().unwrap(),
        );
        if m != "box" {
            assert!(out
                .join("objects")
                .join(id)
                .join(format!("{c}_{m}.ply"))
                .is_file());
        }
    }
    // the table's numbers are the means / medians of results.json
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("0.0430"), "paper reference block");
    let keys = ["cd_l1", "cd_l2", "f_001", "f_002", "f_005", "contact_mean"];
    for c in ["oracle", "visible"] {
        for stat in ["mean", "median"] {
            let sec = section(&md, &format!("## condition {c} — {stat}"));
            assert_eq!(sec.len(), 5, "{c} {stat}: {sec:?}");
            for cells in sec {
                let m = &cells[0];
                let sel: Vec<&Value> = rows
                    .iter()
                    .filter(|r| r["method"] == m.as_str() && r["condition"] == c)
                    .collect();
                assert_eq!(cells[1], sel.len().to_string());
                for (k, cell) in keys.iter().zip(&cells[2..]) {
                    let mut v: Vec<f64> = sel.iter().map(|r| r[*k].as_f64().unwrap()).collect();
                    v.sort_by(|a, b| a.total_cmp(b));
                    let want = if stat == "mean" {
                        v.iter().sum::<f64>() / v.len() as f64
                    } else {
                        0.5 * (v[0] + v[1])
                    };
                    let got: f64 = cell.parse().unwrap();
                    assert!(
                        (got - want).abs() <= 1e-6,
                        "{c} {stat} {m} {k}: table {got}, results {want}"
                    );
                }
            }
        }
    }
    // unguided = the reference pass of the guided runs: identical across methods' references is
    // not observable here, but box is condition-independent
    let boxes: Vec<f64> = rows
        .iter()
        .filter(|r| r["method"] == "box")
        .map(|r| r["cd_l1"].as_f64().unwrap())
        .collect();
    assert_eq!(boxes[0], boxes[1]);
}

#[test]
fn synthetic_bad_options_are_usage_errors() {
    let out = scratch_dir("synthetic_bad");
    for (args, want) in [
        (vec!["--methods", "none,bogus"], "unknown method"),
        (vec!["--conditions", "oracle,x"], "unknown condition"),
        (vec!["--occluder", "left"], "--occluder"),
        (vec!["--side", "4"], "--side"),
        (vec!["--methods", "gt-voxels"], "needs a network method"),
        (vec!["--seeds", "4-3"], "must run upwards"),
        (vec!["--seeds", "1,0-2"], "seed 1 twice"),
        (vec!["--seeds", "x"], "not a seed"),
        (vec!["--seed", "1", "--seeds", "2-3"], "give one"),
    ] {
        let mut a = vec!["--backend", "cpu"];
        a.extend(args);
        let o = bench_synthetic(Path::new("/nonexistent"), &out, &a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{a:?}: {err}");
    }
    // a sampler override out of range is refused with the model's own sampler settings, before
    // anything is sampled
    let model = model_dir("synthetic_bad_model");
    let o = bench_synthetic(
        &model,
        &out,
        &["--backend", "cpu", "--methods", "none", "--rescale-t", "0"],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("rescale_t must be > 0"),
        "{err}"
    );
    assert!(!err.contains("[synthetic 1/"), "nothing sampled: {err}");
}

/// `gt-voxels` scores the GT's own occupancy in the generator frame at the model's resolution:
/// under the oracle condition (the identity map, every GT inside the cube) it lands on the GT
/// within half a voxel of the tiny model's 16³ grid; under the visible crop it is still far better
/// than the random network, and its mesh is written beside the predictions.
#[test]
fn gt_voxels_is_the_frame_ceiling() {
    let model = model_dir("synthetic_gtvox_model");
    // a model that wants its occluder painted: the panel's input shows what the model was given
    let fill = [200u8, 60, 20];
    let pj = model.join("pipeline.json");
    let mut p = json(&pj);
    p["args"]["occluder_fill"] = json!(fill);
    std::fs::write(&pj, p.to_string()).unwrap();
    let out = scratch_dir("synthetic_gtvox_out");
    let o = bench_synthetic(
        &model,
        &out,
        &[
            "--objects",
            "2",
            "--backend",
            "cpu",
            "--steps",
            "1",
            "--side",
            "64",
            "--samples",
            "4000",
            "--methods",
            "none,gt-voxels",
            "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let res = json(&out.join("results.json"));
    let rows = res["rows"].as_array().unwrap();
    // 2 objects × 2 conditions × 2 methods
    assert_eq!(rows.len(), 8, "{rows:#?}");
    for r in rows.iter().filter(|r| r["method"] == "gt-voxels") {
        // the tiny model decodes to 16³
        assert_eq!(r["resolution"], 16, "{r}");
        let voxel = 1.0 / r["resolution"].as_f64().unwrap();
        let cd = r["cd_l1"].as_f64().unwrap();
        let net = rows
            .iter()
            .find(|q| {
                q["method"] == "none"
                    && q["object"] == r["object"]
                    && q["condition"] == r["condition"]
            })
            .unwrap()["cd_l1"]
            .as_f64()
            .unwrap();
        assert!(
            cd < 0.5 * net,
            "gt-voxels {cd} against the random network's {net}: {r}"
        );
        if r["condition"] == "oracle" {
            assert!(
                cd < 0.5 * voxel,
                "oracle gt-voxels CD-L1 {cd} ≥ half a voxel ({voxel}): {r}"
            );
        }
        let (id, c) = (
            r["object"].as_str().unwrap(),
            r["condition"].as_str().unwrap(),
        );
        let ply = out
            .join("objects")
            .join(id)
            .join(format!("{c}_gt-voxels.ply"));
        assert!(ply.is_file(), "{}", ply.display());
    }
    for obj in res["objects"].as_array().unwrap() {
        let dir = out.join("objects").join(obj["id"].as_str().unwrap());
        let load = |f: &str| contactgen::vision::image_io::load_image(&dir.join(f)).unwrap();
        let (input, mask, panel) = (
            load("input.png"),
            load("mask.png"),
            load("panel_visible.png"),
        );
        let (mut occluded, mut painted) = (0, 0);
        for y in 0..64 {
            for x in 0..64 {
                // mask.png: 0 occluded (the protocol's input keeps them black)
                if mask.data[(y * 64 + x) * mask.channels] != 0 {
                    continue;
                }
                occluded += 1;
                assert_eq!(&input.data[(y * 64 + x) * 3..][..3], &[0, 0, 0]);
                let q = (y * panel.width + x) * panel.channels;
                painted += usize::from(panel.data[q..q + 3] == fill);
            }
        }
        // all but the contacts' crosses
        assert!(
            occluded > 500 && painted as f64 > 0.9 * occluded as f64,
            "{painted} of {occluded} occluded pixels in the fill colour"
        );
        assert_eq!(
            obj["conditions"]["visible"]["preprocessing"]["occluder_fill"],
            json!(fill),
            "{obj}"
        );
    }
}

/// The crop → 3D similarity is exact for points on the plane through the origin facing the
/// camera: projecting S(P) gives the crop's image map applied to the projection of P.
#[test]
fn crop_similarity_matches_the_image_map_on_the_focal_plane() {
    use contactgen::synthetic::scene::visible_crop_similarity;
    use contactgen::vision::crop::{CropInfo, CropParams};
    let cam = Camera::trellis(0.9, 0.4, 2.0, 40.0, 200, 200).unwrap();
    let info = CropInfo {
        params: CropParams::default(),
        input_size: (200, 200),
        scaled_size: (700, 702),
        scale: (3.5, 3.51),
        shift: (-310, -180),
        visible_bbox: [0, 0, 1, 1],
        crop_box: [0.0; 4],
    };
    let s = visible_crop_similarity(&cam, &info);
    let (r, u, f) = cam.basis();
    let out = info.params.out_size as f32;
    for (a, b) in [(0.1f32, -0.2f32), (-0.3, 0.25), (0.0, 0.0)] {
        let p = a * r + b * u;
        let q = cam.project(p).unwrap();
        let (mu, mv) = info.map(q.x as f64, q.y as f64);
        // the generator sees the crop as a 518² image of S(P) taken by the same camera
        let q2 = cam.project(s.apply(p)).unwrap();
        let (nu, nv) = (q2.x / 200.0, q2.y / 200.0);
        assert!(
            (nu - mu as f32 / out).abs() < 2e-3,
            "u: {nu} vs {}",
            mu as f32 / out
        );
        assert!(
            (nv - mv as f32 / out).abs() < 2e-3,
            "v: {nv} vs {}",
            mv as f32 / out
        );
        assert!(s.apply(p).dot(f).abs() < 1e-5, "S keeps the focal plane");
        // and back
        assert!((s.inverse().apply(s.apply(p)) - p).length() < 1e-5);
    }
}

/// The GPU backend and renderer run the protocol too (unguided + box, visible condition).
#[test]
fn synthetic_protocol_on_the_gpu() {
    let model = model_dir("synthetic_model_gpu");
    let out = scratch_dir("synthetic_out_gpu");
    let o = bench_synthetic(
        &model,
        &out,
        &[
            "--objects",
            "1",
            "--backend",
            "gpu",
            "--steps",
            "2",
            "--side",
            "48",
            "--samples",
            "1000",
            "--methods",
            "none,box",
            "--conditions",
            "visible",
            "--occluder",
            "halfplane",
            "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let res = json(&out.join("results.json"));
    assert_eq!(res["protocol"]["renderer"], "gpu");
    assert_eq!(res["objects"][0]["occluder"]["kind"], "halfplane");
    let rows = res["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert!(r["cd_l1"].as_f64().unwrap() > 0.0, "{r}");
    }
    let id = res["objects"][0]["id"].as_str().unwrap();
    let p = contactgen::vision::image_io::load_image(
        &out.join("objects").join(id).join("panel_visible.png"),
    )
    .unwrap();
    assert_eq!((p.width, p.height), (5 * 48, 48));
}

/// A flat folder of meshes (any frame) works: meshes are listed in name order and normalised to
/// the unit frame when they are not in it (the box baseline needs no model).
#[test]
fn flat_mesh_folder_with_a_non_unit_mesh() {
    use contactgen::geometry::{write_mesh, Mesh};
    let d = scratch_dir("synthetic_flat");
    let src = shared_dir().join("data/meshes/unit/pybullet_duck.ply");
    std::fs::copy(&src, d.join("b_duck.ply")).unwrap();
    let big = Mesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 1.5],
        ],
        vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    );
    write_mesh(d.join("a_tet.obj"), &big).unwrap();
    let l = contactgen::synthetic::list_meshes(&d).unwrap();
    let ids: Vec<&str> = l.iter().map(|(i, _)| i.as_str()).collect();
    assert_eq!(ids, ["a_tet", "b_duck"]);
    let out = d.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args([
            "bench",
            "synthetic",
            "--model",
            "/nonexistent",
            "--meshes",
            d.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--backend",
            "cpu",
            "--side",
            "48",
            "--samples",
            "500",
            "--methods",
            "box",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let res = json(&out.join("results.json"));
    assert_eq!(res["objects"][0]["normalized"], true);
    assert_eq!(res["objects"][1]["normalized"], false);
    assert_eq!(res["rows"].as_array().unwrap().len(), 4);
}

/// `--seeds 3-4`: one run per seed in `seed-S/`, each what `--seed S` alone writes, and the
/// pooled results.json / table.md: every object and seed a row, the table's means those of the
/// pooled rows, its per-seed column the seed's own mean, and the paired difference of `box` to
/// `none` the mean of the per-(object, seed) differences.
#[test]
fn several_seeds_are_pooled() {
    let model = model_dir("synthetic_seeds_model");
    let out = scratch_dir("synthetic_seeds_out");
    let common = [
        "--objects",
        "2",
        "--backend",
        "cpu",
        "--steps",
        "2",
        "--side",
        "64",
        "--samples",
        "2000",
        "--conditions",
        "visible",
        "--methods",
        "none,box",
        "--quiet",
    ];
    let mut args = common.to_vec();
    args.extend(["--seeds", "3-4"]);
    let o = bench_synthetic(&model, &out, &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // seed 4 alone, as --seed writes it
    let alone = scratch_dir("synthetic_seeds_alone");
    let mut args = common.to_vec();
    args.extend(["--seed", "4"]);
    let o = bench_synthetic(&model, &alone, &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cd = |rows: &[Value], m: &str| -> Vec<f64> {
        rows.iter()
            .filter(|r| r["method"] == m)
            .map(|r| r["cd_l1"].as_f64().unwrap())
            .collect()
    };
    let one = json(&alone.join("results.json"));
    let s4 = json(&out.join("seed-4/results.json"));
    let rows4 = s4["rows"].as_array().unwrap();
    assert_eq!(
        cd(rows4, "none"),
        cd(one["rows"].as_array().unwrap(), "none")
    );
    assert!(out.join("seed-3/table.md").is_file());
    let pooled = json(&out.join("results.json"));
    assert_eq!(pooled["protocol"]["seeds"], json!([3, 4]));
    let rows = pooled["rows"].as_array().unwrap();
    // 2 objects × 2 seeds × 2 methods
    assert_eq!(rows.len(), 8, "{rows:#?}");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("× 2 seeds (3, 4), pooled"), "{md}");
    let means = section(&md, "## condition visible — mean");
    let none = means.iter().find(|r| r[0] == "none").unwrap();
    assert_eq!(none[1], "4");
    let got: f64 = none[2].parse().unwrap();
    assert!((got - mean(&cd(rows, "none"))).abs() < 1e-6, "{none:?}");
    let per = section(&md, "## condition visible — CD-L1 per seed");
    let none = per.iter().find(|r| r[0] == "none").unwrap();
    let seed4: f64 = none[2].parse().unwrap();
    assert!((seed4 - mean(&cd(rows4, "none"))).abs() < 1e-6, "{per:?}");
    let boxes = per.iter().find(|r| r[0] == "box").unwrap();
    let want = mean(
        &cd(rows, "box")
            .iter()
            .zip(cd(rows, "none"))
            .map(|(b, n)| b - n)
            .collect::<Vec<_>>(),
    );
    let diff: f64 = boxes[4].split_whitespace().next().unwrap().parse().unwrap();
    assert!((diff - want).abs() < 1e-6, "{boxes:?} against {want}");
    assert!(boxes[4].contains("4 pairs"), "{boxes:?}");
}
