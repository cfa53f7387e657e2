//! The evaluation metrics of `evaluation.md`: CD-L1, CD-L2, F@τ, contact distance, volumetric IoU.

use super::kdtree::{nearest_distances, par_map, KdTree};
use super::mesh::Mesh;
use super::sample::sample_surface;
use super::voxelize::inside_centres;
use crate::{Error, Result};
use glam::{DVec3, Vec3};
use parry3d::query::PointQuery;

/// The F-score thresholds, unit frame.
pub const F_TAUS: [f32; 3] = [0.01, 0.02, 0.05];

/// Chamfer / F-score numbers of a prediction against a ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct Metrics {
    /// ½ (mean_p min_g |p − g| + mean_g min_p |g − p|), unsquared distances.
    pub cd_l1: f64,
    /// ½ (mean_p min_g |p − g|² + mean_g min_p |g − p|²).
    pub cd_l2: f64,
    /// F@0.01, F@0.02, F@0.05: F = 2PR/(P + R), 0 when P + R = 0.
    pub f_001: f64,
    pub f_002: f64,
    pub f_005: f64,
    /// P (fraction of prediction samples with a GT sample at distance < τ) per τ of [`F_TAUS`].
    pub precision: [f64; 3],
    /// R (fraction of GT samples with a prediction sample at distance < τ) per τ of [`F_TAUS`].
    pub recall: [f64; 3],
    pub n_pred: usize,
    pub n_gt: usize,
}

/// Metrics of two point sets (prediction samples, GT samples); error if either is empty.
pub fn chamfer_fscore(pred: &[Vec3], gt: &[Vec3]) -> Result<Metrics> {
    if pred.is_empty() || gt.is_empty() {
        return Err(Error::invalid(format!(
            "chamfer: empty sample set ({} prediction, {} ground-truth samples)",
            pred.len(),
            gt.len()
        )));
    }
    let (tree_gt, tree_pred) = std::thread::scope(|s| {
        let h = s.spawn(|| KdTree::new(gt));
        let tp = KdTree::new(pred);
        (h.join().expect("kd-tree build thread"), tp)
    });
    let d_pg = nearest_distances(&tree_gt, pred);
    let d_gp = nearest_distances(&tree_pred, gt);
    let mean = |d: &[f32], sq: bool| {
        d.iter()
            .map(|&x| {
                if sq {
                    (x as f64) * (x as f64)
                } else {
                    x as f64
                }
            })
            .sum::<f64>()
            / d.len() as f64
    };
    let frac = |d: &[f32], tau: f32| d.iter().filter(|&&x| x < tau).count() as f64 / d.len() as f64;
    let mut precision = [0.0; 3];
    let mut recall = [0.0; 3];
    let mut f = [0.0; 3];
    for (k, &tau) in F_TAUS.iter().enumerate() {
        precision[k] = frac(&d_pg, tau);
        recall[k] = frac(&d_gp, tau);
        let s = precision[k] + recall[k];
        f[k] = if s > 0.0 {
            2.0 * precision[k] * recall[k] / s
        } else {
            0.0
        };
    }
    Ok(Metrics {
        cd_l1: 0.5 * (mean(&d_pg, false) + mean(&d_gp, false)),
        cd_l2: 0.5 * (mean(&d_pg, true) + mean(&d_gp, true)),
        f_001: f[0],
        f_002: f[1],
        f_005: f[2],
        precision,
        recall,
        n_pred: pred.len(),
        n_gt: gt.len(),
    })
}

/// Samples `samples` points uniform by area on each mesh, both with the same `seed` (so a mesh
/// and a rigidly moved copy of it get corresponding samples), and computes [`chamfer_fscore`].
pub fn evaluate(pred: &Mesh, gt: &Mesh, samples: usize, seed: u64) -> Result<Metrics> {
    pred.validate("prediction mesh")?;
    gt.validate("ground-truth mesh")?;
    let (p, g) = std::thread::scope(|s| {
        let h = s.spawn(|| sample_surface(gt, samples, seed));
        let p = sample_surface(pred, samples, seed);
        (p, h.join().expect("sampling thread"))
    });
    if p.is_empty() {
        return Err(Error::invalid(
            "prediction mesh has no surface area to sample",
        ));
    }
    if g.is_empty() {
        return Err(Error::invalid(
            "ground-truth mesh has no surface area to sample",
        ));
    }
    chamfer_fscore(&p, &g)
}

/// Contact distance statistics of points against a surface.
#[derive(Clone, Debug, PartialEq)]
pub struct ContactStats {
    /// mean unsigned point-to-surface distance
    pub mean: f32,
    /// max unsigned distance
    pub max: f32,
    /// mean signed distance (negative inside) when the mesh is closed, else `None`
    pub signed_mean: Option<f32>,
    /// per-point unsigned distances
    pub distances: Vec<f32>,
    /// per-point signed distances when the mesh is closed
    pub signed: Option<Vec<f32>>,
}

/// Unsigned distance from each point to the nearest point of the triangles of `mesh` (parry3d
/// `TriMesh` projection through its BVH), multithreaded.
pub fn point_mesh_distance(mesh: &Mesh, points: &[Vec3]) -> Result<Vec<f32>> {
    let tm = mesh.to_trimesh("mesh")?;
    Ok(par_map(points, |p| {
        let proj = tm.project_local_point(*p, false);
        (proj.point - *p).length()
    }))
}

/// Generalised winding number of `mesh` at `p`: Σ over faces of the signed solid angle / 4π
/// (Van Oosterom–Strackee), ≈ 1 inside and ≈ 0 outside a closed outward mesh.
pub fn winding_number(mesh: &Mesh, p: Vec3) -> f64 {
    let p = p.as_dvec3();
    let mut total = 0.0;
    for f in 0..mesh.faces.len() {
        let [a, b, c] = mesh.tri(f);
        let (a, b, c): (DVec3, DVec3, DVec3) =
            (a.as_dvec3() - p, b.as_dvec3() - p, c.as_dvec3() - p);
        let (la, lb, lc) = (a.length(), b.length(), c.length());
        let num = a.dot(b.cross(c));
        let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
        total += 2.0 * num.atan2(den);
    }
    total / (4.0 * std::f64::consts::PI)
}

/// Contact distance of `points` to `mesh`: mean and max unsigned point-to-triangle distance, and,
/// when the mesh is closed ([`Mesh::is_closed`]), the mean signed distance (negative where the
/// winding number is > ½, i.e. the point is inside). Error for no points or an empty mesh.
pub fn contact_distance(mesh: &Mesh, points: &[Vec3]) -> Result<ContactStats> {
    if points.is_empty() {
        return Err(Error::invalid("contact distance: no contact points"));
    }
    let distances = point_mesh_distance(mesh, points)?;
    let n = distances.len() as f64;
    let mean = (distances.iter().map(|&d| d as f64).sum::<f64>() / n) as f32;
    let max = distances.iter().fold(0f32, |m, &d| m.max(d));
    let signed = if mesh.is_closed() {
        let w = par_map(points, |p| winding_number(mesh, *p));
        Some(
            distances
                .iter()
                .zip(w)
                .map(|(&d, w)| if w > 0.5 { -d } else { d })
                .collect::<Vec<f32>>(),
        )
    } else {
        None
    };
    let signed_mean = signed
        .as_ref()
        .map(|s| (s.iter().map(|&d| d as f64).sum::<f64>() / n) as f32);
    Ok(ContactStats {
        mean,
        max,
        signed_mean,
        distances,
        signed,
    })
}

/// Volumetric IoU of two closed meshes on a `res`³ grid over [-0.5, 0.5]³ (voxel centres inside
/// each mesh by ray parity); 0 when both are empty.
pub fn volumetric_iou(a: &Mesh, b: &Mesh, res: usize) -> f64 {
    let (ia, ib) = std::thread::scope(|s| {
        let h = s.spawn(|| inside_centres(b, res));
        (
            inside_centres(a, res),
            h.join().expect("voxelisation thread"),
        )
    });
    let inter = ia.iter().zip(&ib).filter(|(x, y)| **x && **y).count();
    let union = ia.iter().zip(&ib).filter(|(x, y)| **x || **y).count();
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}
