//! Frames, OBB, scale matching, FPS, contact and pose files, and the geometry CLI commands.

mod common;
mod geometry_shapes;

use contactgen::geometry::contacts::parse_contacts;
use contactgen::geometry::frames::{mesh_points, pose_from_numbers};
use contactgen::geometry::rng::Rng;
use contactgen::geometry::{
    fps, normalize_to_unit, obb, obb_scale_match, read_contacts, read_mesh, read_pose,
    write_contacts,
};
use geometry_shapes::box_mesh;
use glam::{Mat3, Quat, Vec3};

fn min_spacing(p: &[Vec3]) -> f32 {
    let mut m = f32::INFINITY;
    for i in 0..p.len() {
        for j in 0..i {
            m = m.min(p[i].distance(p[j]));
        }
    }
    m
}

#[test]
fn fps_is_deterministic_and_spreads_points() {
    let m = read_mesh(common::shared_dir().join("data/meshes/unit/ycb_006_mustard_bottle.ply"))
        .unwrap();
    let pts = contactgen::geometry::sample_surface(&m, 2000, 4);
    let a = fps(&pts, 20, 1);
    assert_eq!(a, fps(&pts, 20, 1));
    assert_eq!(a.len(), 20);
    let mut u = a.clone();
    u.sort();
    u.dedup();
    assert_eq!(u.len(), 20, "repeated indices");
    let sel: Vec<Vec3> = a.iter().map(|&i| pts[i]).collect();
    let fps_gap = min_spacing(&sel);
    let mut rng = Rng::new(77);
    for _ in 0..50 {
        let rand: Vec<Vec3> = (0..20).map(|_| pts[rng.below(pts.len())]).collect();
        assert!(
            fps_gap >= min_spacing(&rand),
            "random subset spreads wider than FPS"
        );
    }
    assert_eq!(fps(&pts[..5], 20, 0).len(), 5);
    assert!(fps(&[], 3, 0).is_empty());
}

#[test]
fn obb_of_a_rotated_box_recovers_its_extents() {
    let ext = [0.6f32, 0.3, 0.1];
    let b = box_mesh([-0.3, -0.15, -0.05], [0.3, 0.15, 0.05]);
    let q = Quat::from_euler(glam::EulerRot::XYZ, 0.4, -0.7, 1.1);
    let t = Vec3::new(0.2, -0.1, 0.3);
    // the box's vertices plus samples of its surface
    let mut pts: Vec<Vec3> = contactgen::geometry::sample_surface(&b, 500, 2);
    pts.extend(mesh_points(&b));
    let moved: Vec<Vec3> = pts.iter().map(|p| q * *p + t).collect();
    let o = obb(&moved).unwrap();
    let got = o.sorted_extents();
    for k in 0..3 {
        assert!((got[k] - ext[k]).abs() < 1e-4, "extents {got:?} vs {ext:?}");
    }
    assert!((o.centre - t).length() < 1e-4, "centre {:?}", o.centre);
    let axes: Mat3 = o.axes;
    assert!((axes.transpose() * axes - Mat3::IDENTITY)
        .abs()
        .to_cols_array()
        .iter()
        .all(|&e| e < 1e-5));
    // scale matching by OBB diagonal
    let big: Vec<Vec3> = moved.iter().map(|p| *p * 2.5).collect();
    let s = obb_scale_match(&moved, &big).unwrap();
    assert!((s - 2.5).abs() < 1e-4, "scale {s}");
    assert!(obb(&[]).is_err());
    // degenerate inputs still give a box
    let flat = obb(&[Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(1.0, 1.0, 0.0)]).unwrap();
    assert!((flat.sorted_extents()[0] - 1.0).abs() < 1e-5 && flat.sorted_extents()[2].abs() < 1e-5);
}

#[test]
fn metric_meshes_normalise_to_the_unit_meshes() {
    let dir = common::shared_dir().join("data/meshes");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    for e in manifest.as_array().unwrap().iter().take(4) {
        let metric = read_mesh(dir.join(e["metric_ply"].as_str().unwrap())).unwrap();
        let unit = read_mesh(dir.join(e["unit_ply"].as_str().unwrap())).unwrap();
        let (n, t) = normalize_to_unit(&metric).unwrap();
        let scale = e["unit_scale"].as_f64().unwrap() as f32;
        assert!(
            (t.scale - scale).abs() < 1e-4 * scale,
            "{}: scale {} vs {scale}",
            e["id"],
            t.scale
        );
        let (lo, hi) = n.bounds().unwrap();
        assert!((hi - lo).max_element() - 1.0 < 1e-6 && (lo + hi).abs().max_element() < 1e-6);
        let worst = n
            .vertices
            .iter()
            .zip(&unit.vertices)
            .map(|(a, b)| (Vec3::from_array(*a) - Vec3::from_array(*b)).length())
            .fold(0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{}: normalised metric mesh is {worst} from the unit mesh",
            e["id"]
        );
        // the inverse maps back
        let back = t.inverse().apply(Vec3::from_array(n.vertices[0]));
        assert!((back - Vec3::from_array(metric.vertices[0])).length() < 1e-5);
    }
}

#[test]
fn contact_files_round_trip_and_reject_bad_lines() {
    let dir = common::scratch_dir("geometry_contacts");
    let p = dir.join("c.txt");
    let pts = vec![Vec3::new(0.1, -0.2, 0.3), Vec3::new(1e-7, 4.0, -0.0625)];
    write_contacts(&p, &pts, "two points\nsecond line").unwrap();
    assert_eq!(read_contacts(&p).unwrap(), pts);
    assert_eq!(
        parse_contacts(b"# header\n\n 1 2 3 # trailing\n4,5,6\n\t\n").unwrap(),
        vec![Vec3::new(1.0, 2.0, 3.0), Vec3::new(4.0, 5.0, 6.0)]
    );
    let cases: [(&[u8], &[&str]); 6] = [
        (
            b"1 2 3\n1 2\n",
            &["line 2", "expected 3 numbers", "2 field"],
        ),
        (b"1 2 3 4\n", &["line 1", "4 field"]),
        (b"# c\n1 b 3\n", &["line 2", "\"b\" is not a number"]),
        (b"1 2 inf\n", &["line 1", "non-finite"]),
        (b"1 2 3\n\xff 2 3\n", &["line 2", "UTF-8"]),
        (b"x y z\n", &["line 1", "\"x\""]),
    ];
    for (i, (bytes, needles)) in cases.iter().enumerate() {
        let f = dir.join(format!("bad{i}.txt"));
        std::fs::write(&f, bytes).unwrap();
        let e = read_contacts(&f).unwrap_err().to_string();
        assert!(e.contains(&format!("bad{i}.txt")), "{e}");
        for n in *needles {
            assert!(e.contains(n), "case {i}: {e} lacks {n:?}");
        }
    }
    let e = read_contacts(dir.join("absent.txt"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.txt"), "{e}");
}

#[test]
fn pose_files_parse_matrices_and_quaternions() {
    let dir = common::scratch_dir("geometry_pose");
    let p = dir.join("m.txt");
    std::fs::write(&p, "# pose\n0 -1 0 1\n1 0 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
    let m = read_pose(&p).unwrap();
    assert_eq!(
        m.transform_point3(Vec3::new(1.0, 0.0, 0.0)),
        Vec3::new(1.0, 3.0, 3.0)
    );
    // 90° about z as a quaternion, then scale 2: p' = 2 (R p + t)
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let m = pose_from_numbers(&[1.0, 2.0, 3.0, 0.0, 0.0, h, h, 2.0]).unwrap();
    let q = m.transform_point3(Vec3::new(1.0, 0.0, 0.0));
    assert!((q - Vec3::new(2.0, 6.0, 6.0)).length() < 1e-5, "{q:?}");
    let cases: [(&str, &str); 5] = [
        ("1 2 3", "found 3"),
        ("1 2 3 0 0 0 0", "zero length"),
        ("1 2 3 0 0 0 1 -1", "scale -1"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1", "last row"),
        ("[1, 2, 3, 0, 0, 0, 1, q]", "line 1: \"q\""),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let f = dir.join(format!("bad{i}.txt"));
        std::fs::write(&f, text).unwrap();
        let e = read_pose(&f).unwrap_err().to_string();
        assert!(
            e.contains(&format!("bad{i}.txt")) && e.contains(needle),
            "{e}"
        );
    }
}

fn run(args: &[&str]) -> contactgen::Result<i32> {
    let v: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    contactgen::cli::run(&v)
}

fn write_safetensors(
    path: &std::path::Path,
    name: &str,
    dtype: &str,
    shape: &[usize],
    data: &[f32],
) {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    let header = serde_json::json!({ name: {"dtype": dtype, "shape": shape, "data_offsets": [0, bytes.len()]} });
    let h = serde_json::to_vec(&header).unwrap();
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes);
    std::fs::write(path, out).unwrap();
}

#[test]
fn cli_mesh_eval_and_contacts() {
    let dir = common::scratch_dir("geometry_cli");
    let res = 16;
    let mut logits = vec![0f32; res * res * res];
    for (i, v) in logits.iter_mut().enumerate() {
        let c = |k: usize| (k as f32 + 0.5) / res as f32 - 0.5;
        let p = Vec3::new(c(i / (res * res)), c(i / res % res), c(i % res));
        *v = (0.3 - p.length()) * 20.0;
    }
    let st = dir.join("occ.safetensors");
    write_safetensors(&st, "logits", "F32", &[1, 1, res, res, res], &logits);
    let out = dir.join("mesh.ply");
    assert_eq!(
        run(&[
            "mesh",
            "--logits",
            st.to_str().unwrap(),
            "--out",
            out.to_str().unwrap()
        ])
        .unwrap(),
        0
    );
    let m = read_mesh(&out).unwrap();
    assert!(m.is_closed() && m.faces.len() > 100);
    let out_b = dir.join("mesh.glb");
    run(&[
        "mesh",
        "--logits",
        st.to_str().unwrap(),
        "--out",
        out_b.to_str().unwrap(),
        "--binary",
    ])
    .unwrap();
    assert!(read_mesh(&out_b).unwrap().is_closed());

    // contacts: fps then transform
    let cin = dir.join("c.txt");
    let pts: Vec<Vec3> = contactgen::geometry::sample_surface(&m, 200, 3);
    write_contacts(&cin, &pts, "").unwrap();
    let cfps = dir.join("c20.txt");
    run(&[
        "contacts",
        "fps",
        "--in",
        cin.to_str().unwrap(),
        "--k",
        "20",
        "--out",
        cfps.to_str().unwrap(),
    ])
    .unwrap();
    let sel = read_contacts(&cfps).unwrap();
    assert_eq!(sel.len(), 20);
    let pose = dir.join("pose.txt");
    std::fs::write(&pose, "0.1 0 0 0 0 0 1").unwrap();
    let ct = dir.join("ct.txt");
    run(&[
        "contacts",
        "transform",
        "--in",
        cfps.to_str().unwrap(),
        "--pose",
        pose.to_str().unwrap(),
        "--scale",
        "2",
        "--out",
        ct.to_str().unwrap(),
    ])
    .unwrap();
    let moved = read_contacts(&ct).unwrap();
    assert!(((sel[0] + Vec3::new(0.1, 0.0, 0.0)) * 2.0 - moved[0]).length() < 1e-6);

    // eval of the mesh against itself with contacts on it
    assert_eq!(
        run(&[
            "eval",
            "--pred",
            out.to_str().unwrap(),
            "--gt",
            out.to_str().unwrap(),
            "--contacts",
            cfps.to_str().unwrap(),
            "--samples",
            "2000",
            "--json",
            "--iou"
        ])
        .unwrap(),
        0
    );

    // usage and format errors
    assert!(matches!(
        run(&["eval", "--pred", "x.ply"]),
        Err(contactgen::Error::Usage(_))
    ));
    assert!(matches!(
        run(&["eval", "--pred", "a", "--gt", "b", "--frame", "cm"]),
        Err(contactgen::Error::Usage(_))
    ));
    assert!(matches!(
        run(&["contacts", "spin", "--in", "c"]),
        Err(contactgen::Error::Usage(_))
    ));
    let bad_cases: [(&str, Vec<u8>, &str); 4] = [
        ("short.safetensors", vec![1, 2, 3], "byte offset 0"),
        (
            "hdr.safetensors",
            [100u64.to_le_bytes().to_vec(), b"{}".to_vec()].concat(),
            "header length 100",
        ),
        (
            "json.safetensors",
            [2u64.to_le_bytes().to_vec(), b"{]".to_vec()].concat(),
            "header JSON",
        ),
        (
            "none.safetensors",
            [2u64.to_le_bytes().to_vec(), b"{}".to_vec()].concat(),
            "no tensor \"logits\"",
        ),
    ];
    for (name, bytes, needle) in bad_cases {
        let f = dir.join(name);
        std::fs::write(&f, bytes).unwrap();
        let e = run(&["mesh", "--logits", f.to_str().unwrap(), "--out", "x.ply"])
            .unwrap_err()
            .to_string();
        assert!(e.contains(name) && e.contains(needle), "{e}");
    }
    let f = dir.join("f16.safetensors");
    write_safetensors(&f, "logits", "F16", &[2, 2, 2], &[0.0; 4]);
    let e = run(&["mesh", "--logits", f.to_str().unwrap(), "--out", "x.ply"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("dtype F16"), "{e}");
    let f = dir.join("shape.safetensors");
    write_safetensors(&f, "logits", "F32", &[2, 4], &[0.0; 8]);
    let e = run(&["mesh", "--logits", f.to_str().unwrap(), "--out", "x.ply"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("[2, 4]"), "{e}");
    let f = dir.join("offs.safetensors");
    write_safetensors(&f, "logits", "F32", &[2, 2, 2], &[0.0; 7]);
    let e = run(&["mesh", "--logits", f.to_str().unwrap(), "--out", "x.ply"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("data_offsets"), "{e}");
}

/// `a.followed_by(b)` applies `a` then `b`, and composes with its inverse to the identity.
#[test]
fn similarity_composition_applies_in_order() {
    use contactgen::geometry::Similarity;
    use glam::{Quat, Vec3};
    let a = Similarity {
        scale: 1.7,
        rotation: Quat::from_axis_angle(Vec3::new(1.0, 2.0, -0.5).normalize(), 0.9),
        translation: Vec3::new(0.1, -0.3, 0.2),
    };
    let b = Similarity {
        scale: 0.6,
        rotation: Quat::from_axis_angle(Vec3::new(-0.3, 0.2, 1.0).normalize(), -2.1),
        translation: Vec3::new(-0.4, 0.05, 0.3),
    };
    let ab = a.followed_by(&b);
    let id = ab.followed_by(&ab.inverse());
    for p in [Vec3::new(0.2, -0.1, 0.4), Vec3::new(-0.5, 0.5, 0.0)] {
        let want = b.apply(a.apply(p));
        assert!(
            (ab.apply(p) - want).length() < 1e-5,
            "{} vs {want}",
            ab.apply(p)
        );
        assert!((id.apply(p) - p).length() < 1e-5);
    }
    // a rotation by itself
    let r = Similarity::rotation(a.rotation);
    assert!((r.apply(Vec3::X) - a.rotation * Vec3::X).length() < 1e-6);
}
