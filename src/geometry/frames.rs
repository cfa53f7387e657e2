//! Frames: the unit frame, similarity transforms, pose files, oriented bounding boxes and scale
//! matching by OBB diagonal (method.md §4).

use super::mesh::{bounds_of, read_bytes, Mesh};
use crate::{Error, Result};
use glam::{Mat3, Mat4, Quat, Vec2, Vec3};
use std::path::Path;

/// A similarity transform `p' = scale · (rotation · p) + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f32,
    pub rotation: Quat,
    pub translation: Vec3,
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity {
        scale: 1.0,
        rotation: Quat::IDENTITY,
        translation: Vec3::ZERO,
    };
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.scale * (self.rotation * p) + self.translation
    }
    /// `next ∘ self`: `p ↦ next.apply(self.apply(p))`, i.e. scale `s₂s₁`, rotation `R₂R₁`,
    /// translation `s₂R₂t₁ + t₂`.
    pub fn followed_by(&self, next: &Similarity) -> Similarity {
        Similarity {
            scale: next.scale * self.scale,
            rotation: (next.rotation * self.rotation).normalize(),
            translation: next.scale * (next.rotation * self.translation) + next.translation,
        }
    }
    /// A pure rotation.
    pub fn rotation(rotation: Quat) -> Similarity {
        Similarity {
            scale: 1.0,
            rotation,
            translation: Vec3::ZERO,
        }
    }
    /// The inverse: `p = rotation⁻¹ · (p' − translation) / scale`.
    pub fn inverse(&self) -> Similarity {
        let r = self.rotation.inverse();
        Similarity {
            scale: 1.0 / self.scale,
            rotation: r,
            translation: -(r * self.translation) / self.scale,
        }
    }
    /// As a 4×4 matrix (column vectors).
    pub fn to_mat4(&self) -> Mat4 {
        Mat4::from_scale_rotation_translation(
            Vec3::splat(self.scale),
            self.rotation,
            self.translation,
        )
    }
}

/// Normalises `mesh` to the unit frame (its axis-aligned box centred at the origin, longest side
/// 1, i.e. inside [-0.5, 0.5]³; TRELLIS `normalize_scene`) and returns the transform used
/// (`unit = T(original)`, `T.scale = 1 / longest side`). Error for a mesh without vertices or of
/// zero extent.
pub fn normalize_to_unit(mesh: &Mesh) -> Result<(Mesh, Similarity)> {
    let (lo, hi) = mesh
        .bounds()
        .ok_or_else(|| Error::invalid("normalize: the mesh has no vertices"))?;
    let side = (hi - lo).max_element();
    if !(side > 0.0 && side.is_finite()) {
        return Err(Error::invalid(format!(
            "normalize: the mesh's bounding box has extent {:?}",
            hi - lo
        )));
    }
    let scale = 1.0 / side;
    let t = Similarity {
        scale,
        rotation: Quat::IDENTITY,
        translation: -(lo + hi) * 0.5 * scale,
    };
    Ok((mesh.map_vertices(|p| t.apply(p)), t))
}

/// Applies a 4×4 (column-vector convention, `p' = M·[p; 1]`) to points.
pub fn transform_points(m: &Mat4, points: &[Vec3]) -> Vec<Vec3> {
    points.iter().map(|p| m.transform_point3(*p)).collect()
}

/// Reads a pose file: numbers separated by white space, commas or brackets, `#` comments.
/// - 16 numbers: a 4×4 matrix, row-major as written (`p' = M·[p; 1]`); last row must be 0 0 0 1;
/// - 7 numbers: `x y z qx qy qz qw` (quaternion normalised): `p' = R·p + t`;
/// - 8 numbers: `x y z qx qy qz qw s`: `p' = s·(R·p + t)`.
pub fn read_pose(path: impl AsRef<Path>) -> Result<Mat4> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| Error::format(path, format!("pose file is not UTF-8 text: {e}")))?;
    let mut nums = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for tok in line
            .split(|c: char| c.is_whitespace() || matches!(c, ',' | '[' | ']' | '(' | ')' | ';'))
            .filter(|t| !t.is_empty())
        {
            let v: f32 = tok.parse().map_err(|_| {
                Error::format(path, format!("line {}: {tok:?} is not a number", ln + 1))
            })?;
            if !v.is_finite() {
                return Err(Error::format(
                    path,
                    format!("line {}: non-finite value {tok:?}", ln + 1),
                ));
            }
            nums.push(v);
        }
    }
    pose_from_numbers(&nums).map_err(|m| Error::format(path, m))
}

/// The matrix of a pose given as 16, 7 or 8 numbers (see [`read_pose`]).
pub fn pose_from_numbers(n: &[f32]) -> std::result::Result<Mat4, String> {
    match n.len() {
        16 => {
            let last = [n[12], n[13], n[14], n[15]];
            if (last[0].abs() + last[1].abs() + last[2].abs()) > 1e-6
                || (last[3] - 1.0).abs() > 1e-6
            {
                return Err(format!("4×4 pose: last row must be 0 0 0 1, got {last:?}"));
            }
            // row-major as written → glam's column-major
            Ok(Mat4::from_cols_array(&[
                n[0], n[4], n[8], n[12], n[1], n[5], n[9], n[13], n[2], n[6], n[10], n[14], n[3],
                n[7], n[11], n[15],
            ]))
        }
        7 | 8 => {
            let q = Quat::from_xyzw(n[3], n[4], n[5], n[6]);
            let len = q.length();
            if len.is_nan() || len <= 1e-6 {
                return Err(format!("pose quaternion {:?} has zero length", &n[3..7]));
            }
            let s = if n.len() == 8 { n[7] } else { 1.0 };
            if s.is_nan() || s <= 0.0 {
                return Err(format!("pose scale {s} must be positive"));
            }
            let rt = Mat4::from_rotation_translation(q / len, Vec3::new(n[0], n[1], n[2]));
            Ok(Mat4::from_scale(Vec3::splat(s)) * rt)
        }
        k => Err(format!(
            "expected 16 numbers (4×4), 7 (x y z qx qy qz qw) or 8 (… scale), found {k}"
        )),
    }
}

/// An oriented bounding box: `centre + axes · (±half_extents)`; `axes` columns are orthonormal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub centre: Vec3,
    pub axes: Mat3,
    pub half_extents: Vec3,
}

impl Obb {
    /// Length of the box diagonal, 2 |half_extents|.
    pub fn diagonal(&self) -> f32 {
        2.0 * self.half_extents.length()
    }
    pub fn volume(&self) -> f32 {
        8.0 * self.half_extents.x * self.half_extents.y * self.half_extents.z
    }
    /// Extents (full side lengths) sorted descending.
    pub fn sorted_extents(&self) -> [f32; 3] {
        let mut e = (self.half_extents * 2.0).to_array();
        e.sort_by(|a, b| b.total_cmp(a));
        e
    }
}

/// The box of `points` along the orthonormal `axes` (columns).
fn box_along(points: &[Vec3], axes: Mat3) -> Obb {
    let inv = axes.transpose();
    let (lo, hi) = bounds_of(points.iter().map(|p| inv * *p)).unwrap_or((Vec3::ZERO, Vec3::ZERO));
    Obb {
        centre: axes * ((lo + hi) * 0.5),
        axes,
        half_extents: (hi - lo) * 0.5,
    }
}

/// 2-d convex hull (monotone chain), counter-clockwise, without collinear points.
fn hull2(mut p: Vec<Vec2>) -> Vec<Vec2> {
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let mut h: Vec<Vec2> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = h.len();
        let iter: Box<dyn Iterator<Item = &Vec2>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while h.len() >= start + 2 {
                let (a, b) = (h[h.len() - 2], h[h.len() - 1]);
                if (b - a).perp_dot(q - a) <= 0.0 {
                    h.pop();
                } else {
                    break;
                }
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

/// Best-fitting (minimum-volume) oriented bounding box of `points`, searched over: the principal
/// axes, and, for every distinct face normal `n` of the convex hull, the minimum-area rectangle
/// (over the hull's edge directions, rotating calipers) of the hull projected on the plane ⊥ `n`.
/// Exact for boxes, prisms and any shape whose optimal box has a face flush with a hull face.
/// Error for no points.
pub fn obb(points: &[Vec3]) -> Result<Obb> {
    if points.is_empty() {
        return Err(Error::invalid("obb: no points"));
    }
    if let Some(p) = points.iter().find(|p| !p.is_finite()) {
        return Err(Error::invalid(format!("obb: non-finite point {p:?}")));
    }
    // principal axes of the point cloud
    let n = points.len() as f32;
    let mean = points.iter().copied().sum::<Vec3>() / n;
    let mut cov = Mat3::ZERO;
    for p in points {
        let d = *p - mean;
        cov += Mat3::from_cols(d * d.x, d * d.y, d * d.z);
    }
    let eig = parry3d::math::SymmetricEigen::new(cov * (1.0 / n));
    let mut best = box_along(points, orthonormalise(eig.eigenvectors));
    let hull = std::panic::catch_unwind(|| parry3d::transformation::try_convex_hull(points));
    let Ok(Ok((hv, hf))) = hull else {
        return Ok(best);
    };
    if hv.len() < 4 {
        return Ok(best);
    }
    let mut normals: Vec<Vec3> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for f in &hf {
        let (a, b, c) = (hv[f[0] as usize], hv[f[1] as usize], hv[f[2] as usize]);
        let nrm = (b - a).cross(c - a);
        if nrm.length_squared() <= 0.0 {
            continue;
        }
        let nrm = nrm.normalize();
        // one representative per direction up to sign
        let key = (nrm * 1e4).round().as_ivec3();
        if seen.contains(&key) || seen.contains(&-key) {
            continue;
        }
        if seen.insert(key) {
            normals.push(nrm);
        }
    }
    for nrm in normals {
        let u = nrm.any_orthonormal_vector();
        let v = nrm.cross(u);
        let h2 = hull2(hv.iter().map(|p| Vec2::new(p.dot(u), p.dot(v))).collect());
        if h2.len() < 3 {
            continue;
        }
        let (mut hmin, mut hmax) = (f32::INFINITY, f32::NEG_INFINITY);
        for p in &hv {
            let d = p.dot(nrm);
            hmin = hmin.min(d);
            hmax = hmax.max(d);
        }
        let height = hmax - hmin;
        for i in 0..h2.len() {
            let e = h2[(i + 1) % h2.len()] - h2[i];
            if e.length_squared() <= 0.0 {
                continue;
            }
            let d = e.normalize();
            let o = d.perp();
            let (mut a0, mut a1, mut b0, mut b1) = (
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
            );
            for q in &h2 {
                let (x, y) = (q.dot(d), q.dot(o));
                a0 = a0.min(x);
                a1 = a1.max(x);
                b0 = b0.min(y);
                b1 = b1.max(y);
            }
            let vol = (a1 - a0) * (b1 - b0) * height;
            if vol < best.volume() {
                let ax = u * d.x + v * d.y;
                let ay = u * o.x + v * o.y;
                best = box_along(&hv, orthonormalise(Mat3::from_cols(ax, ay, nrm)));
            }
        }
    }
    Ok(best)
}

/// Gram–Schmidt on the columns, right-handed.
fn orthonormalise(m: Mat3) -> Mat3 {
    let x = m.x_axis.try_normalize().unwrap_or(Vec3::X);
    let y = (m.y_axis - x * x.dot(m.y_axis))
        .try_normalize()
        .unwrap_or_else(|| x.any_orthonormal_vector());
    Mat3::from_cols(x, y, x.cross(y))
}

/// Scale factor `s` such that `s ·` (OBB diagonal of `src`) = OBB diagonal of `reference`
/// (method.md §4: match the unguided mesh's OBB diagonal to the Vysics mesh's).
pub fn obb_scale_match(src: &[Vec3], reference: &[Vec3]) -> Result<f32> {
    let ds = obb(src)?.diagonal();
    let dr = obb(reference)?.diagonal();
    if ds.is_nan() || ds <= 0.0 {
        return Err(Error::invalid(
            "obb scale match: the source has a zero-size box",
        ));
    }
    Ok(dr / ds)
}

/// Vertices of a mesh as `Vec3`s.
pub fn mesh_points(mesh: &Mesh) -> Vec<Vec3> {
    mesh.vertices.iter().map(|v| Vec3::from_array(*v)).collect()
}
