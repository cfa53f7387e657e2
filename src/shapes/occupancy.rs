//! Solid occupancy of closed meshes on the models' grid, by winding number.
//!
//! Grid convention (as [`crate::geometry`] and TRELLIS's sparse-structure grids): `res`³ voxels
//! over [-0.5, 0.5]³, voxel `(x, y, z)` has centre `((i + 0.5)/res − 0.5)` per axis and linear
//! index `x·res² + y·res + z` (tensor dims 2, 3, 4 of `[1, 1, res, res, res]`).
//!
//! A voxel is occupied when the winding number of the mesh about its centre is positive. The
//! winding number is counted along the ray from the centre towards +z: each crossed face adds
//! `sign(n_z)` (+1 leaving an outward surface, −1 entering one). For a union of overlapping
//! closed outward parts (a cup body and its handle) the number is ≥ 1 inside any part, so the
//! occupancy is their union with no per-part bookkeeping; for a single closed part it equals the
//! parity test. Rays run through the voxel-centre columns shifted by ~5e-4 voxel (the offsets of [`crate::geometry::voxelize::inside_centres`]) in x and y, so
//! they do not pass exactly through lattice-aligned vertices or edges.

use crate::geometry::Mesh;
use crate::{Error, Result};

/// Largest grid side accepted (a 256³ grid is 16.8 M voxels).
pub const MAX_RES: usize = 256;

/// Solid occupancy, 0.0 / 1.0 per voxel, `[res³]` with index `x·res² + y·res + z` (see the
/// module docs): 1 where the winding number about the voxel centre is positive. Geometry outside
/// the cube is clipped away. Error for `res` outside `1..=MAX_RES` or an invalid mesh.
pub fn occupancy(mesh: &Mesh, res: usize) -> Result<Vec<f32>> {
    Ok(winding_grid(mesh, res)?
        .into_iter()
        .map(|w| if w > 0 { 1.0 } else { 0.0 })
        .collect())
}

/// The same occupancy as booleans.
pub fn occupancy_bool(mesh: &Mesh, res: usize) -> Result<Vec<bool>> {
    Ok(winding_grid(mesh, res)?
        .into_iter()
        .map(|w| w > 0)
        .collect())
}

/// Surface voxels (TRELLIS's dataset voxelisation keeps the voxels a triangle touches, not the
/// solid): [`crate::geometry::voxelize`] without filling, as 0.0 / 1.0, same layout.
pub fn surface_occupancy(mesh: &Mesh, res: usize) -> Result<Vec<f32>> {
    check(mesh, res)?;
    Ok(crate::geometry::voxelize(mesh, res, false)
        .into_iter()
        .map(|b| if b { 1.0 } else { 0.0 })
        .collect())
}

fn check(mesh: &Mesh, res: usize) -> Result<()> {
    if !(1..=MAX_RES).contains(&res) {
        return Err(Error::invalid(format!(
            "occupancy: grid side {res} must be in 1..={MAX_RES}"
        )));
    }
    mesh.validate("occupancy mesh")
}

/// Winding number about every voxel centre, `[res³]`, index `x·res² + y·res + z`.
///
/// For a mesh with holes a column's crossings may not balance (Σ signs ≠ 0); the number is then
/// counted both from above and from below and the smaller is kept, so a missing face does not
/// fill the rest of its column.
pub fn winding_grid(mesh: &Mesh, res: usize) -> Result<Vec<i32>> {
    check(mesh, res)?;
    let rf = res as f32;
    let (dx, dy) = (0.5 + 3.7e-4, 0.5 + 6.1e-4);
    // crossings (column, z, sign) of the rays through the column points
    let mut hits: Vec<(u32, f32, i32)> = Vec::new();
    for f in 0..mesh.faces.len() {
        let t = mesh.tri(f);
        let (a, b, c) = (t[0].truncate(), t[1].truncate(), t[2].truncate());
        let area = (b - a).perp_dot(c - a);
        if area == 0.0 || !area.is_finite() {
            continue;
        }
        let lo = a.min(b).min(c);
        let hi = a.max(b).max(c);
        let ix0 = ((lo.x + 0.5) * rf - dx).ceil().max(0.0);
        let ix1 = ((hi.x + 0.5) * rf - dx).floor().min(rf - 1.0);
        let iy0 = ((lo.y + 0.5) * rf - dy).ceil().max(0.0);
        let iy1 = ((hi.y + 0.5) * rf - dy).floor().min(rf - 1.0);
        if ix1 < ix0 || iy1 < iy0 {
            continue;
        }
        let sign = if area > 0.0 { 1 } else { -1 };
        for ix in ix0 as usize..=ix1 as usize {
            let px = (ix as f32 + dx) / rf - 0.5;
            for iy in iy0 as usize..=iy1 as usize {
                let p = glam::Vec2::new(px, (iy as f32 + dy) / rf - 0.5);
                let w0 = (c - b).perp_dot(p - b);
                let w1 = (a - c).perp_dot(p - c);
                let w2 = (b - a).perp_dot(p - a);
                let inside = if area > 0.0 {
                    w0 > 0.0 && w1 > 0.0 && w2 > 0.0
                } else {
                    w0 < 0.0 && w1 < 0.0 && w2 < 0.0
                };
                if inside {
                    let s = w0 + w1 + w2;
                    let z = (w0 * t[0].z + w1 * t[1].z + w2 * t[2].z) / s;
                    hits.push(((ix * res + iy) as u32, z, sign));
                }
            }
        }
    }
    hits.sort_unstable_by(|p, q| p.0.cmp(&q.0).then(p.1.total_cmp(&q.1)));
    let mut grid = vec![0i32; res * res * res];
    let mut k = 0;
    while k < hits.len() {
        let col = hits[k].0 as usize;
        let end = k + hits[k..].iter().take_while(|h| h.0 as usize == col).count();
        let run = &hits[k..end];
        // winding below every crossing = Σ signs (0 for closed meshes); passing a crossing
        // upwards removes it from the crossings above the point
        let total: i32 = run.iter().map(|h| h.2).sum();
        let mut w = total;
        let mut next = 0;
        let cells = &mut grid[col * res..(col + 1) * res];
        for (z, cell) in cells.iter_mut().enumerate() {
            let zc = (z as f32 + 0.5) / rf - 0.5;
            while next < run.len() && run[next].1 <= zc {
                w -= run[next].2;
                next += 1;
            }
            // counted from above (w) and from below (w − total); equal for a closed mesh
            *cell = w.min(w - total);
        }
        k = end;
    }
    Ok(grid)
}
