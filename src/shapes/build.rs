//! Mesh-building blocks for the procedural shapes: surfaces of revolution (lathe), convex
//! polytopes from face lists, swept tubes along a circular arc (torus segments) and the merge of
//! closed parts into one mesh. Every builder emits closed meshes with faces counter-clockwise
//! seen from outside (normal `(v1 − v0) × (v2 − v0)` outward).

use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::Vec3;
use std::f32::consts::TAU;

/// Surface of revolution about +Z of the closed profile `profile[k] = [r, z]`.
///
/// The profile starts and ends on the axis (`r == 0`: those become single pole vertices), every
/// other point has `r > 0`, and it runs counter-clockwise in the `(r, z)` half-plane (the solid
/// on its left; e.g. bottom centre → outer wall → top centre). Each interior point becomes a ring
/// of `segments` vertices at angles `θ_j = 2πj / segments`: `(r cos θ, r sin θ, z)`.
/// Faces: `segments · (2·(points − 3) + 2)` triangles.
pub fn lathe(profile: &[[f32; 2]], segments: usize) -> Result<Mesh> {
    let n = profile.len();
    if n < 3 {
        return Err(Error::invalid(format!(
            "lathe: the profile has {n} points (need at least 3: two poles and one ring)"
        )));
    }
    if segments < 3 {
        return Err(Error::invalid(format!(
            "lathe: {segments} segments (need at least 3)"
        )));
    }
    if let Some(p) = profile
        .iter()
        .find(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(Error::invalid(format!(
            "lathe: non-finite profile point {p:?}"
        )));
    }
    if profile[0][0] != 0.0 || profile[n - 1][0] != 0.0 {
        return Err(Error::invalid(format!(
            "lathe: the profile must start and end on the axis (r = 0), got r = {} and {}",
            profile[0][0],
            profile[n - 1][0]
        )));
    }
    if let Some((k, p)) = profile[1..n - 1]
        .iter()
        .enumerate()
        .find(|(_, p)| p[0] <= 0.0)
    {
        return Err(Error::invalid(format!(
            "lathe: interior profile point {} = {p:?} must have r > 0",
            k + 1
        )));
    }
    let (cs, sn): (Vec<f32>, Vec<f32>) = (0..segments)
        .map(|j| {
            let t = TAU * j as f32 / segments as f32;
            (t.cos(), t.sin())
        })
        .unzip();
    let mut vertices = Vec::with_capacity(2 + (n - 2) * segments);
    // start index of each profile point (poles: one vertex)
    let mut start = Vec::with_capacity(n);
    for (k, p) in profile.iter().enumerate() {
        start.push(vertices.len() as u32);
        if k == 0 || k == n - 1 {
            vertices.push([0.0, 0.0, p[1]]);
        } else {
            for j in 0..segments {
                vertices.push([p[0] * cs[j], p[0] * sn[j], p[1]]);
            }
        }
    }
    let s = segments as u32;
    let mut faces = Vec::with_capacity(segments * (2 * n));
    for k in 0..n - 1 {
        for j in 0..s {
            let jn = (j + 1) % s;
            if k == 0 {
                let p = start[0];
                let r = start[1];
                faces.push([p, r + jn, r + j]);
            } else if k + 1 == n - 1 {
                let p = start[n - 1];
                let r = start[k];
                faces.push([r + j, r + jn, p]);
            } else {
                let (a, b) = (start[k] + j, start[k] + jn);
                let (c, d) = (start[k + 1] + jn, start[k + 1] + j);
                faces.push([a, b, c]);
                faces.push([a, c, d]);
            }
        }
    }
    Ok(Mesh::new(vertices, faces))
}

/// A convex polytope from its vertices and faces (each face a list of vertex indices of one
/// planar convex polygon, in any order). Each face is ordered counter-clockwise about the
/// direction from the polytope's vertex centroid to the face's centroid (outward for a convex
/// body) and fan-triangulated.
pub fn convex_polytope(vertices: &[Vec3], faces: &[Vec<u32>]) -> Result<Mesh> {
    if vertices.len() < 4 {
        return Err(Error::invalid(format!(
            "convex polytope: {} vertices (need at least 4)",
            vertices.len()
        )));
    }
    let centre = vertices.iter().copied().sum::<Vec3>() / vertices.len() as f32;
    let mut tris = Vec::new();
    for (fi, f) in faces.iter().enumerate() {
        if f.len() < 3 || f.iter().any(|&i| i as usize >= vertices.len()) {
            return Err(Error::invalid(format!(
                "convex polytope: face {fi} {f:?} needs ≥ 3 indices below {}",
                vertices.len()
            )));
        }
        let fc = f.iter().map(|&i| vertices[i as usize]).sum::<Vec3>() / f.len() as f32;
        let nrm = (fc - centre).normalize_or_zero();
        if nrm == Vec3::ZERO {
            return Err(Error::invalid(format!(
                "convex polytope: face {fi} is centred on the body's centroid"
            )));
        }
        let u = nrm.any_orthonormal_vector();
        let v = nrm.cross(u);
        let mut ring: Vec<(f32, u32)> = f
            .iter()
            .map(|&i| {
                let d = vertices[i as usize] - fc;
                (d.dot(v).atan2(d.dot(u)), i)
            })
            .collect();
        ring.sort_by(|a, b| a.0.total_cmp(&b.0));
        for k in 1..ring.len() - 1 {
            tris.push([ring[0].1, ring[k].1, ring[k + 1].1]);
        }
    }
    Ok(Mesh::new(
        vertices.iter().map(|p| p.to_array()).collect(),
        tris,
    ))
}

/// A tube of radius `tube` swept along the arc `centre + rho·(cos φ, 0, sin φ)` (in the XZ plane)
/// for `φ` from `phi0` to `phi1` (radians, `phi1 > phi0`), closed by flat end caps: a torus
/// segment. `arc_steps` rings along the arc, `tube_steps` vertices per ring.
pub fn torus_segment(
    centre: Vec3,
    rho: f32,
    tube: f32,
    phi0: f32,
    phi1: f32,
    arc_steps: usize,
    tube_steps: usize,
) -> Result<Mesh> {
    if !(rho > 0.0 && tube > 0.0 && tube < rho && phi1 > phi0 && phi1 - phi0 < TAU) {
        return Err(Error::invalid(format!(
            "torus segment: need 0 < tube {tube} < rho {rho} and 0 < phi1 − phi0 < 2π \
             (phi0 {phi0}, phi1 {phi1})"
        )));
    }
    if arc_steps < 1 || tube_steps < 3 || !centre.is_finite() {
        return Err(Error::invalid(format!(
            "torus segment: {arc_steps} arc steps (≥ 1), {tube_steps} tube steps (≥ 3), \
             centre {centre:?}"
        )));
    }
    let radial = |phi: f32| Vec3::new(phi.cos(), 0.0, phi.sin());
    let mut vertices = Vec::with_capacity((arc_steps + 1) * tube_steps + 2);
    for i in 0..=arc_steps {
        let phi = phi0 + (phi1 - phi0) * i as f32 / arc_steps as f32;
        let rd = radial(phi);
        let c = centre + rho * rd;
        for j in 0..tube_steps {
            let psi = TAU * j as f32 / tube_steps as f32;
            vertices.push((c + tube * (psi.cos() * rd + psi.sin() * Vec3::Y)).to_array());
        }
    }
    let p0 = vertices.len() as u32;
    vertices.push((centre + rho * radial(phi0)).to_array());
    let p1 = p0 + 1;
    vertices.push((centre + rho * radial(phi1)).to_array());
    let t = tube_steps as u32;
    let idx = |i: usize, j: u32| i as u32 * t + j % t;
    let mut faces = Vec::with_capacity(2 * arc_steps * tube_steps + 2 * tube_steps);
    for i in 0..arc_steps {
        for j in 0..t {
            let (a, b) = (idx(i, j), idx(i, j + 1));
            let (c, d) = (idx(i + 1, j + 1), idx(i + 1, j));
            faces.push([a, b, c]);
            faces.push([a, c, d]);
        }
    }
    for j in 0..t {
        faces.push([p0, idx(0, j + 1), idx(0, j)]);
        faces.push([p1, idx(arc_steps, j), idx(arc_steps, j + 1)]);
    }
    Ok(Mesh::new(vertices, faces))
}

/// The parts concatenated into one mesh (indices offset; vertices are not merged, so a union of
/// closed parts stays closed part by part even where the parts overlap).
pub fn merge(parts: &[Mesh]) -> Mesh {
    let mut out = Mesh::default();
    for p in parts {
        let off = out.vertices.len() as u32;
        out.vertices.extend_from_slice(&p.vertices);
        out.faces
            .extend(p.faces.iter().map(|f| [f[0] + off, f[1] + off, f[2] + off]));
    }
    out
}
