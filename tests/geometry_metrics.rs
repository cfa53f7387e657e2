//! Metrics on the shared meshes and analytic shapes (evaluation.md definitions).

mod common;
mod geometry_shapes;

use contactgen::geometry::metrics::chamfer_fscore;
use contactgen::geometry::{
    contact_distance, evaluate, read_mesh, sample_surface, volumetric_iou, Mesh,
};
use geometry_shapes::{box_mesh, icosphere};
use glam::Vec3;

fn shared_mesh(name: &str) -> Mesh {
    read_mesh(common::shared_dir().join("data/meshes/unit").join(name)).unwrap()
}

#[test]
fn chamfer_of_a_mesh_with_itself_is_zero() {
    let m = shared_mesh("ycb_006_mustard_bottle.ply");
    let r = evaluate(&m, &m, 100_000, 7).unwrap();
    assert!(r.cd_l1 <= 1e-3, "CD-L1 {}", r.cd_l1);
    assert!(r.cd_l2 <= 1e-6, "CD-L2 {}", r.cd_l2);
    assert_eq!((r.f_001, r.f_002, r.f_005), (1.0, 1.0, 1.0));
    // Independent samples of the same surface: CD is the sampling gap, small but not 0.
    let a = sample_surface(&m, 100_000, 1);
    let b = sample_surface(&m, 100_000, 2);
    let r2 = chamfer_fscore(&a, &b).unwrap();
    assert!(r2.cd_l1 > 0.0 && r2.cd_l1 < 5e-3, "CD-L1 {}", r2.cd_l1);
    assert!(r2.f_001 > 0.99, "F@0.01 {}", r2.f_001);
}

#[test]
fn chamfer_of_a_translated_copy_lies_in_zero_delta() {
    let m = shared_mesh("ycb_003_cracker_box.ply");
    let d = Vec3::new(0.01, -0.02, 0.015);
    let moved = m.map_vertices(|p| p + d);
    let r = evaluate(&moved, &m, 50_000, 3).unwrap();
    assert!(
        r.cd_l1 > 0.0 && r.cd_l1 <= d.length() as f64,
        "CD-L1 {} |δ| {}",
        r.cd_l1,
        d.length()
    );
    assert!(r.cd_l2 <= (d.length() as f64).powi(2));
}

#[test]
fn chamfer_of_a_translated_sphere_is_half_the_offset() {
    let s = icosphere(0.4, [0.0; 3], 5);
    let d = Vec3::new(0.02, 0.0, 0.0);
    let moved = s.map_vertices(|p| p + d);
    let r = evaluate(&moved, &s, 100_000, 11).unwrap();
    // mean over the sphere of |n·δ| = |δ|/2; sampling adds a little
    let want = 0.5 * d.length() as f64;
    assert!(
        (r.cd_l1 - want).abs() < 0.12 * want,
        "CD-L1 {} expected ≈ {want}",
        r.cd_l1
    );
}

#[test]
fn fscore_falls_for_a_known_offset() {
    // a sphere inflated by 0.03: every sample is ≥ ~0.03 from the other surface and has a
    // corresponding sample at ≤ 0.03
    let r0 = 0.35f32;
    let s = icosphere(r0, [0.0; 3], 4);
    let big = s.map_vertices(|p| p * ((r0 + 0.03) / r0));
    let r = evaluate(&big, &s, 30_000, 5).unwrap();
    assert_eq!(r.f_001, 0.0);
    assert_eq!(r.f_002, 0.0);
    assert_eq!(r.f_005, 1.0);
    assert!(r.cd_l1 > 0.029 && r.cd_l1 <= 0.0301, "CD-L1 {}", r.cd_l1);
    // a half-step: the recall of F@0.02 is 0 too, precision of translated-by-0.015 is not
    let shifted = s.map_vertices(|p| p + Vec3::new(0.0, 0.0, 0.015));
    let r = evaluate(&shifted, &s, 30_000, 5).unwrap();
    assert!(r.f_001 > 0.3 && r.f_001 < 0.9, "F@0.01 {}", r.f_001);
    assert_eq!(r.f_002, 1.0);
}

#[test]
fn contact_distance_to_a_box_is_exact() {
    let b = box_mesh([-0.25, -0.2, -0.1], [0.25, 0.2, 0.1]);
    let pts = [
        Vec3::new(0.35, 0.0, 0.05),     // 0.1 off the +x face
        Vec3::new(0.0, -0.25, 0.0),     // 0.05 off −y
        Vec3::new(0.3, 0.3, 0.0),       // edge: sqrt(0.05² + 0.1²)
        Vec3::new(-0.28, -0.24, -0.15), // corner: sqrt(0.03² + 0.04² + 0.05²)
        Vec3::new(0.0, 0.0, 0.07),      // inside, 0.03 below +z
        Vec3::new(0.2, 0.0, 0.0),       // inside, 0.05 from +x
    ];
    let want = [
        0.1f32,
        0.05,
        (0.05f32 * 0.05 + 0.1 * 0.1).sqrt(),
        (0.03f32 * 0.03 + 0.04 * 0.04 + 0.05 * 0.05).sqrt(),
        0.03,
        0.05,
    ];
    let c = contact_distance(&b, &pts).unwrap();
    for (i, (&got, &w)) in c.distances.iter().zip(&want).enumerate() {
        assert!((got - w).abs() <= 1e-6, "point {i}: {got} vs {w}");
    }
    let mean = want.iter().sum::<f32>() / 6.0;
    assert!((c.mean - mean).abs() <= 1e-6);
    assert!((c.max - want[2]).abs() <= 1e-6, "max {}", c.max);
    let signed = c.signed.as_ref().expect("box is closed");
    assert!(signed[..4].iter().all(|&s| s > 0.0));
    assert!((signed[4] + 0.03).abs() <= 1e-6 && (signed[5] + 0.05).abs() <= 1e-6);
    let sm = (want[..4].iter().sum::<f32>() - 0.08) / 6.0;
    assert!((c.signed_mean.unwrap() - sm).abs() <= 1e-6);
    // an open mesh (one face removed) has no signed mean
    let mut open = b.clone();
    open.faces.pop();
    assert!(contact_distance(&open, &pts).unwrap().signed_mean.is_none());
    assert!(contact_distance(&b, &[]).is_err());
}

#[test]
fn volumetric_iou_of_boxes() {
    let a = box_mesh([-0.25; 3], [0.25; 3]);
    assert_eq!(volumetric_iou(&a, &a, 64), 1.0);
    // half-overlapping along x: |A∩B| = ½|A| → IoU = 1/3
    let b = box_mesh([0.0, -0.25, -0.25], [0.5, 0.25, 0.25]);
    let iou = volumetric_iou(&a, &b, 64);
    assert!((iou - 1.0 / 3.0).abs() < 0.02, "IoU {iou}");
}

#[test]
fn metrics_reject_empty_inputs() {
    let m = box_mesh([-0.1; 3], [0.1; 3]);
    assert!(evaluate(&Mesh::default(), &m, 100, 0).is_err());
    assert!(evaluate(&m, &Mesh::default(), 100, 0).is_err());
    let bad = Mesh::new(vec![[0.0; 3]], vec![[0, 1, 2]]);
    let e = evaluate(&bad, &m, 100, 0).unwrap_err().to_string();
    assert!(e.contains("prediction mesh") && e.contains("face 0"), "{e}");
}
