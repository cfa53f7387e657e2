//! Marching cubes (marching tetrahedra) and voxelisation.

mod common;
mod geometry_shapes;

use contactgen::geometry::rng::Rng;
use contactgen::geometry::voxelize::inside_centres;
use contactgen::geometry::{
    marching_cubes, mesh_from_binary, point_mesh_distance, sample_surface, voxelize, Mesh,
};
use geometry_shapes::icosphere;
use glam::Vec3;

/// CD-L1 of `mesh` to the analytic sphere (centre 0, radius r): ½ (mean over mesh samples of
/// | |p| − r | + mean over sphere samples of the distance to the mesh).
fn cd_to_sphere(mesh: &Mesh, r: f32, n: usize) -> f64 {
    let a: f64 = sample_surface(mesh, n, 1)
        .iter()
        .map(|p| (p.length() - r).abs() as f64)
        .sum::<f64>()
        / n as f64;
    // uniform points on the analytic sphere (normalised Gaussians via Box–Muller)
    let mut rng = Rng::new(9);
    let pts: Vec<Vec3> = (0..n)
        .map(|_| {
            let mut g = || {
                let u = rng.next_f64().max(1e-12);
                let v = rng.next_f64();
                ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
            };
            Vec3::new(g(), g(), g()).normalize() * r
        })
        .collect();
    let d = point_mesh_distance(mesh, &pts).unwrap();
    let b = d.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    0.5 * (a + b)
}

#[test]
fn voxelised_sphere_meshes_closed_outward_and_close() {
    let res = 64;
    let r = 0.3;
    let s = icosphere(r, [0.0; 3], 5);
    // inside-centre occupancy: the unbiased staircase of the solid
    let occ = inside_centres(&s, res);
    let m = mesh_from_binary(&occ, res).unwrap();
    assert!(m.is_closed(), "binary mesh not closed");
    let vol = m.signed_volume();
    let want = 4.0 / 3.0 * std::f64::consts::PI * (r as f64).powi(3);
    assert!(
        vol > 0.0 && (vol - want).abs() < 0.03 * want,
        "volume {vol} vs {want}"
    );
    let cd = cd_to_sphere(&m, r, 20_000);
    assert!(cd < 0.5 / res as f64, "CD {cd} ≥ half a voxel");
    // TRELLIS-style voxelisation (surface voxels + filled inside) encloses the sphere: meshed it
    // is closed, outward, and lies within about one voxel outside
    let occ2 = voxelize(&s, res, true);
    assert!(
        occ.iter().zip(&occ2).all(|(a, b)| !a || *b),
        "filled voxelisation misses inside voxels"
    );
    let m2 = mesh_from_binary(&occ2, res).unwrap();
    assert!(m2.is_closed() && m2.signed_volume() > want);
    let cd2 = cd_to_sphere(&m2, r, 20_000);
    assert!(cd2 < 1.0 / res as f64, "CD {cd2}");
}

#[test]
fn logit_field_surface_is_interpolated_not_a_staircase() {
    let res = 32;
    let r = 0.31;
    let mut field = vec![0f32; res * res * res];
    for x in 0..res {
        for y in 0..res {
            for z in 0..res {
                let c = |i: usize| (i as f32 + 0.5) / res as f32 - 0.5;
                let p = Vec3::new(c(x), c(y), c(z));
                field[(x * res + y) * res + z] = (r - p.length()) * 40.0;
            }
        }
    }
    let m = marching_cubes(&field, res, 0.0).unwrap();
    assert!(m.is_closed());
    assert!(m.signed_volume() > 0.0);
    let worst = m
        .vertices
        .iter()
        .map(|v| (Vec3::from_array(*v).length() - r).abs())
        .fold(0f32, f32::max);
    // linear interpolation of a signed distance along lattice edges: error ≪ a voxel
    assert!(
        worst < 0.05 / res as f32,
        "vertex off the sphere by {worst}"
    );
    // a different level moves the surface: level 4 ↔ radius r − 0.1
    let m2 = marching_cubes(&field, res, 4.0).unwrap();
    let mean_r = m2
        .vertices
        .iter()
        .map(|v| Vec3::from_array(*v).length())
        .sum::<f32>()
        / m2.vertices.len() as f32;
    assert!((mean_r - (r - 0.1)).abs() < 0.002, "mean radius {mean_r}");
}

#[test]
fn random_occupancy_grids_give_watertight_outward_meshes() {
    // random grids hit every ambiguous configuration; the tetrahedral split has none
    let mut rng = Rng::new(42);
    for trial in 0..40 {
        let res = 3 + trial % 5;
        let density = [0.2, 0.5, 0.8][trial % 3];
        let occ: Vec<bool> = (0..res * res * res)
            .map(|_| rng.next_f64() < density)
            .collect();
        let count = occ.iter().filter(|&&o| o).count();
        let m = mesh_from_binary(&occ, res).unwrap();
        if count == 0 {
            assert!(m.faces.is_empty());
            continue;
        }
        assert!(m.is_closed(), "trial {trial}: not closed (res {res})");
        assert!(m.signed_volume() > 0.0, "trial {trial}: inward");
        // the same with random logits (interpolated vertices)
        let field: Vec<f32> = (0..res * res * res)
            .map(|_| (rng.next_f64() as f32 - 0.5) * 4.0)
            .collect();
        let m = marching_cubes(&field, res, 0.0).unwrap();
        if !m.faces.is_empty() {
            assert!(m.is_closed(), "trial {trial}: logit mesh not closed");
            assert!(m.signed_volume() > 0.0, "trial {trial}: logit mesh inward");
        }
    }
}

#[test]
fn a_full_grid_closes_at_the_border() {
    let res = 4;
    let m = mesh_from_binary(&vec![true; res * res * res], res).unwrap();
    assert!(m.is_closed());
    // the surface sits halfway between the border centres and the (empty) padding: the cube
    // [-0.5, 0.5]³ ... its volume is 1 minus the chamfered edges of the tetrahedral split
    let v = m.signed_volume();
    assert!(v > 0.85 && v <= 1.0, "volume {v}");
    let single = {
        let mut o = vec![false; 27];
        o[13] = true;
        o
    };
    let m = mesh_from_binary(&single, 3).unwrap();
    assert!(m.is_closed() && m.signed_volume() > 0.0);
}

#[test]
fn marching_cubes_rejects_bad_grids() {
    let e = marching_cubes(&[0.0; 7], 2, 0.0).unwrap_err().to_string();
    assert!(e.contains("marching_cubes") && e.contains("res = 2"), "{e}");
    let mut f = vec![0.0; 8];
    f[3] = f32::NAN;
    let e = marching_cubes(&f, 2, 0.0).unwrap_err().to_string();
    assert!(e.contains("value 3") && e.contains("NaN"), "{e}");
    assert!(marching_cubes(&f[..0], 0, 0.0).is_err());
}

#[test]
fn voxelize_marks_the_voxels_a_triangle_passes_through() {
    let res = 8;
    // one triangle in the plane z = 0.01 (inside voxel layer z = 4), covering x, y ∈ [0, 0.3]
    let t = Mesh::new(
        vec![[0.0, 0.0, 0.01], [0.3, 0.0, 0.01], [0.0, 0.3, 0.01]],
        vec![[0, 1, 2]],
    );
    let occ = voxelize(&t, res, false);
    let on = |x: usize, y: usize, z: usize| occ[(x * res + y) * res + z];
    assert!(on(4, 4, 4) && on(6, 4, 4) && on(4, 6, 4));
    assert!(!on(6, 6, 4), "voxel beyond the hypotenuse marked");
    assert!(!on(4, 4, 3) && !on(4, 4, 5));
    assert_eq!(occ.iter().filter(|&&o| o).count(), 6);
    // geometry outside the cube is ignored
    let far = t.map_vertices(|p| p + Vec3::splat(2.0));
    assert!(voxelize(&far, res, true).iter().all(|&o| !o));
}

#[test]
fn keep_largest_component_drops_floaters_and_leaves_the_kept_surface_unchanged() {
    use contactgen::geometry::keep_largest_component;
    let r = 12;
    let idx = |x: usize, y: usize, z: usize| (x * r + y) * r + z;
    let mut big = vec![-1.0f32; r * r * r];
    for x in 2..7 {
        for y in 2..7 {
            for z in 2..7 {
                big[idx(x, y, z)] = 1.0;
            }
        }
    }
    let mut field = big.clone();
    field[idx(10, 10, 10)] = 0.5; // a floater
    field[idx(9, 1, 9)] = 0.7; // another
    field[idx(7, 7, 7)] = 0.3; // diagonal neighbour of the block's corner: same region
    let mut want = big.clone();
    want[idx(7, 7, 7)] = 0.3;
    let cleared = keep_largest_component(&mut field, r, 0.0);
    assert_eq!(cleared, 2);
    let m = marching_cubes(&field, r, 0.0).unwrap();
    let w = marching_cubes(&want, r, 0.0).unwrap();
    assert_eq!(m.vertices, w.vertices);
    assert_eq!(m.faces, w.faces);
    assert_eq!(m.components(), 1);
    assert_eq!(keep_largest_component(&mut [-1.0; 8], 2, 0.0), 0);
}

#[test]
fn joined_voxels_hold_a_cut_region_together_and_keep_their_values() {
    use contactgen::geometry::{keep_largest_component, keep_largest_component_joined};
    let r = 12;
    let idx = |x: usize, y: usize, z: usize| (x * r + y) * r + z;
    // a bar of 9 voxels along x cut at x = 5 (emptied by carving: logit −8), beside a block of 8
    let mut field = vec![-1.0f32; r * r * r];
    let mut joined = vec![false; r * r * r];
    for x in 1..10 {
        field[idx(x, 2, 2)] = 1.0;
    }
    field[idx(5, 2, 2)] = -8.0;
    joined[idx(5, 2, 2)] = true;
    for x in 7..9 {
        for y in 6..8 {
            for z in 6..8 {
                field[idx(x, y, z)] = 1.0;
            }
        }
    }
    // without the join the block (8) beats each half of the bar (4 + 4)
    let mut plain = field.clone();
    assert_eq!(keep_largest_component(&mut plain, r, 0.0), 8);
    assert!(plain[idx(8, 6, 6)] > 0.0 && plain[idx(1, 2, 2)] < 0.0);
    // joined, the bar is one region of 9 and both halves stay; the cut voxel keeps its −8
    let mut f = field.clone();
    assert_eq!(keep_largest_component_joined(&mut f, r, 0.0, &joined), 8);
    assert!(f[idx(1, 2, 2)] > 0.0 && f[idx(9, 2, 2)] > 0.0);
    assert_eq!(f[idx(5, 2, 2)], -8.0);
    assert!(f[idx(8, 6, 6)] < 0.0);
    // a join mask of the wrong size changes nothing
    let mut g = field.clone();
    assert_eq!(keep_largest_component_joined(&mut g, r, 0.0, &[true; 5]), 0);
    assert_eq!(g, field);
}
