//! The trivial `box` baseline (no network): the visible pixels' depths back-projected to 3D,
//! the box they span in the camera axes, extruded along the view direction.
//!
//! With the visible points' camera coordinates `(a, b, c)` (along right, up, forward from the
//! eye), the box is `[min a, max a] × [min b, max b] × [min c, min c + e]`. The extrusion `e`
//! ("median depth") is the median of the box's three measured sides `{Δa, Δb, Δc}` and at least
//! `Δc`: the visible surface says nothing about the depth behind it, so the box is given a depth
//! like its other sides (no ground truth used). Returned as a closed outward mesh (12 faces)
//! in the world frame.

use crate::geometry::Mesh;
use crate::render::{Camera, Frame};
use crate::{Error, Result};
use glam::Vec3;

/// The box of the pixels of object `id` not in `occ`; error when there are none.
pub fn box_baseline(cam: &Camera, frame: &Frame, occ: &[bool], id: u32) -> Result<(Mesh, f32)> {
    let (r, u, f) = cam.basis();
    let mut lo = Vec3::splat(f32::INFINITY);
    let mut hi = Vec3::splat(f32::NEG_INFINITY);
    let mut n = 0;
    for y in 0..frame.height {
        for x in 0..frame.width {
            let i = y * frame.width + x;
            if occ[i] || frame.mask[i] != id {
                continue;
            }
            if let Some(p) = frame.point(cam, x, y) {
                let d = p - cam.eye;
                let q = Vec3::new(d.dot(r), d.dot(u), d.dot(f));
                lo = lo.min(q);
                hi = hi.max(q);
                n += 1;
            }
        }
    }
    if n == 0 {
        return Err(Error::invalid("box baseline: no visible pixel"));
    }
    let side = hi - lo;
    let mut s = [side.x, side.y, side.z];
    s.sort_by(|a, b| a.total_cmp(b));
    let e = s[1].max(side.z).max(1e-4);
    let (lo, hi) = (lo, Vec3::new(hi.x, hi.y, lo.z + e));
    let corner = |i: usize| {
        let a = if i & 1 == 1 { hi.x } else { lo.x };
        let b = if i & 2 == 2 { hi.y } else { lo.y };
        let c = if i & 4 == 4 { hi.z } else { lo.z };
        (cam.eye + a * r + b * u + c * f).to_array()
    };
    let vertices: Vec<[f32; 3]> = (0..8).map(corner).collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut faces = Vec::new();
    for q in quads {
        faces.push([q[0], q[1], q[2]]);
        faces.push([q[0], q[2], q[3]]);
    }
    let mut m = Mesh::new(vertices, faces);
    if m.signed_volume() < 0.0 {
        for t in &mut m.faces {
            t.swap(1, 2);
        }
    }
    Ok((m, e))
}
