//! Mesh → occupancy grid on [-0.5, 0.5]³ (TRELLIS-style surface voxels, optionally filled).

use super::mesh::Mesh;
use glam::{Vec2, Vec3};

/// Occupancy of an `res`³ grid over [-0.5, 0.5]³ (`occ[x·res² + y·res + z]`, voxel `i` spans
/// `[i/res − 0.5, (i+1)/res − 0.5]`): a voxel is occupied when a triangle of `mesh` intersects its
/// closed box (separating-axis test); with `fill`, voxels whose centre is inside the mesh (parity
/// of crossings of a ray along +z, for closed meshes) are occupied too. Geometry outside the cube
/// is ignored.
pub fn voxelize(mesh: &Mesh, res: usize, fill: bool) -> Vec<bool> {
    let mut occ = vec![false; res * res * res];
    if res == 0 {
        return occ;
    }
    let rf = res as f32;
    let h = Vec3::splat(0.5 / rf);
    let to_index = |x: f32| ((x + 0.5) * rf).floor();
    for f in 0..mesh.faces.len() {
        let t = mesh.tri(f);
        if !t.iter().all(|p| p.is_finite()) {
            continue;
        }
        let lo = t[0].min(t[1]).min(t[2]);
        let hi = t[0].max(t[1]).max(t[2]);
        let range = |k: usize| {
            let a = to_index(lo[k]).max(0.0) as usize;
            let b = to_index(hi[k]).min(rf - 1.0);
            if b < 0.0 || a as f32 > b {
                None
            } else {
                Some(a..=b as usize)
            }
        };
        let (Some(rx), Some(ry), Some(rz)) = (range(0), range(1), range(2)) else {
            continue;
        };
        for x in rx {
            for y in ry.clone() {
                for z in rz.clone() {
                    let c = Vec3::new(x as f32, y as f32, z as f32) / rf + h - Vec3::splat(0.5);
                    if tri_box_overlap(c, h, &t) {
                        occ[(x * res + y) * res + z] = true;
                    }
                }
            }
        }
    }
    if fill {
        let inside = inside_centres(mesh, res);
        for (o, i) in occ.iter_mut().zip(inside) {
            *o |= i;
        }
    }
    occ
}

/// Whether each voxel centre of an `res`³ grid lies inside `mesh` (parity of the crossings of
/// the ray from the centre along +z; the column is shifted by ~1e-3 voxel in x and y so rays do
/// not pass exactly through lattice-aligned vertices or edges). Meaningful for closed meshes.
pub fn inside_centres(mesh: &Mesh, res: usize) -> Vec<bool> {
    let rf = res as f32;
    let mut cols: Vec<Vec<f32>> = vec![Vec::new(); res * res];
    let (dx, dy) = (0.5 + 3.7e-4, 0.5 + 6.1e-4);
    let col = |i: usize, d: f32| (i as f32 + d) / rf - 0.5;
    for f in 0..mesh.faces.len() {
        let t = mesh.tri(f);
        if !t.iter().all(|p| p.is_finite()) {
            continue;
        }
        let lo = t[0].min(t[1]).min(t[2]);
        let hi = t[0].max(t[1]).max(t[2]);
        let ix0 = (((lo.x + 0.5) * rf - dx).ceil().max(0.0)) as usize;
        let ix1 = ((hi.x + 0.5) * rf - dx).floor().min(rf - 1.0);
        let iy0 = (((lo.y + 0.5) * rf - dy).ceil().max(0.0)) as usize;
        let iy1 = ((hi.y + 0.5) * rf - dy).floor().min(rf - 1.0);
        if ix1 < 0.0 || iy1 < 0.0 {
            continue;
        }
        let (a, b, c) = (t[0].truncate(), t[1].truncate(), t[2].truncate());
        let area = (b - a).perp_dot(c - a);
        if area == 0.0 {
            continue;
        }
        for ix in ix0..=ix1 as usize {
            for iy in iy0..=iy1 as usize {
                let p = Vec2::new(col(ix, dx), col(iy, dy));
                let w0 = (c - b).perp_dot(p - b);
                let w1 = (a - c).perp_dot(p - c);
                let w2 = (b - a).perp_dot(p - a);
                let pos = w0 > 0.0 && w1 > 0.0 && w2 > 0.0;
                let neg = w0 < 0.0 && w1 < 0.0 && w2 < 0.0;
                if pos || neg {
                    let s = w0 + w1 + w2;
                    let z = (w0 * t[0].z + w1 * t[1].z + w2 * t[2].z) / s;
                    cols[ix * res + iy].push(z);
                }
            }
        }
    }
    let mut inside = vec![false; res * res * res];
    for (ci, zs) in cols.iter_mut().enumerate() {
        zs.sort_by(|a, b| a.total_cmp(b));
        for pair in zs.chunks_exact(2) {
            for z in 0..res {
                let zc = (z as f32 + 0.5) / rf - 0.5;
                if zc >= pair[0] && zc <= pair[1] {
                    inside[ci * res + z] = true;
                }
            }
        }
    }
    inside
}

/// Separating-axis test of triangle `t` against the box centred at `c` with half sizes `h`
/// (touching counts as overlap): the 3 box axes, the triangle normal and the 9 cross products of
/// box axes with triangle edges.
pub fn tri_box_overlap(c: Vec3, h: Vec3, t: &[Vec3; 3]) -> bool {
    let v = [t[0] - c, t[1] - c, t[2] - c];
    let e = [v[1] - v[0], v[2] - v[1], v[0] - v[2]];
    let separated = |axis: Vec3| {
        if axis.length_squared() < 1e-30 {
            return false;
        }
        let p = [axis.dot(v[0]), axis.dot(v[1]), axis.dot(v[2])];
        let r = h.x * axis.x.abs() + h.y * axis.y.abs() + h.z * axis.z.abs();
        let mn = p[0].min(p[1]).min(p[2]);
        let mx = p[0].max(p[1]).max(p[2]);
        mn > r || mx < -r
    };
    for axis in [Vec3::X, Vec3::Y, Vec3::Z] {
        if separated(axis) {
            return false;
        }
    }
    if separated(e[0].cross(e[1])) {
        return false;
    }
    for b in [Vec3::X, Vec3::Y, Vec3::Z] {
        for ed in e {
            if separated(b.cross(ed)) {
                return false;
            }
        }
    }
    true
}
