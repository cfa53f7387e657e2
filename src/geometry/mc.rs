//! Occupancy / logit grid → triangle mesh.
//!
//! The algorithm is marching tetrahedra on the Kuhn (Freudenthal) split of every cube of voxel
//! centres into 6 tetrahedra along its main diagonal: corners `0 → e_p0 → e_p0 + e_p1 → (1,1,1)`
//! for each permutation `(p0, p1, p2)` of the axes. Neighbouring cubes split their shared face
//! along the same diagonal, so the tetrahedra form one simplicial complex; every surface vertex
//! lives on a lattice edge and is shared by key between all tetrahedra around that edge, which
//! makes the surface of a bounded region watertight by construction (every edge in exactly two
//! triangles, no ambiguous cases). Triangles are wound so their normal points from the inside
//! (value > level) to the outside. The grid is padded by one layer of [`PAD_LOGIT`] so a region
//! touching the border is closed there.
//!
//! Geometry: sample `(x, y, z)` of an `R`³ grid sits at voxel centre `((i + 0.5)/R − 0.5, …)`
//! and is read at `field[x·R² + y·R + z]`. A surface vertex on the lattice edge from `p` (value
//! `f_p`) to `q` (value `f_q`) is `p + t (q − p)`, `t = (level − f_p)/(f_q − f_p)`, clamped to
//! `[1e-4, 1 − 1e-4]` so no triangle degenerates to zero area.

use super::mesh::Mesh;
use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::OnceLock;

/// Value given to the (virtual) samples outside the grid: very negative, i.e. empty.
pub const PAD_LOGIT: f32 = -1.0e4;

const T_CLAMP: f32 = 1e-4;

/// Corner bit masks of the 6 Kuhn tetrahedra (bit 0 = x, bit 1 = y, bit 2 = z).
fn kuhn_tets() -> [[u8; 4]; 6] {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    perms.map(|p| {
        let a = 1u8 << p[0];
        let b = a | (1u8 << p[1]);
        [0, a, b, 7]
    })
}

fn corner_pos(c: u8) -> [f32; 3] {
    [(c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32]
}

/// A triangle as three lattice edges, each `(corner, corner)` by bit mask.
type TriEdges = [(u8, u8); 3];

/// `table[tet][inside mask over the tet's 4 corners]` = oriented triangles.
fn table() -> &'static Vec<Vec<Vec<TriEdges>>> {
    static TABLE: OnceLock<Vec<Vec<Vec<TriEdges>>>> = OnceLock::new();
    TABLE.get_or_init(|| {
        kuhn_tets()
            .iter()
            .map(|tet| (0u8..16).map(|mask| tet_case(tet, mask)).collect())
            .collect()
    })
}

fn tet_case(tet: &[u8; 4], mask: u8) -> Vec<TriEdges> {
    let inside: Vec<u8> = (0..4)
        .filter(|k| mask >> k & 1 == 1)
        .map(|k| tet[k])
        .collect();
    let outside: Vec<u8> = (0..4)
        .filter(|k| mask >> k & 1 == 0)
        .map(|k| tet[k])
        .collect();
    let mut tris: Vec<TriEdges> = match (inside.len(), outside.len()) {
        (1, 3) => {
            let a = inside[0];
            vec![[(a, outside[0]), (a, outside[1]), (a, outside[2])]]
        }
        (3, 1) => {
            let d = outside[0];
            vec![[(inside[0], d), (inside[1], d), (inside[2], d)]]
        }
        (2, 2) => {
            let (a, b, c, d) = (inside[0], inside[1], outside[0], outside[1]);
            vec![[(a, c), (a, d), (b, d)], [(a, c), (b, d), (b, c)]]
        }
        _ => Vec::new(),
    };
    // Orient: the normal of the triangle through the edge midpoints must point from the mean of
    // the inside corners to the mean of the outside corners (the midpoint triangles are never
    // degenerate, and the orientation does not change for any interpolation parameter in (0, 1)).
    let mean = |cs: &[u8]| {
        let mut m = [0f32; 3];
        for &c in cs {
            let p = corner_pos(c);
            for k in 0..3 {
                m[k] += p[k] / cs.len() as f32;
            }
        }
        glam::Vec3::from_array(m)
    };
    if !tris.is_empty() {
        let dir = mean(&outside) - mean(&inside);
        for t in tris.iter_mut() {
            let mid = |(u, v): (u8, u8)| {
                (glam::Vec3::from_array(corner_pos(u)) + glam::Vec3::from_array(corner_pos(v)))
                    * 0.5
            };
            let (p0, p1, p2) = (mid(t[0]), mid(t[1]), mid(t[2]));
            if (p1 - p0).cross(p2 - p0).dot(dir) < 0.0 {
                t.swap(1, 2);
            }
        }
    }
    tris
}

/// Marching "cubes" (tetrahedra, see the module doc) of the level set `field = level` of an
/// `res`³ grid (`field[x·res² + y·res + z]`), inside = `field > level`, padded with
/// [`PAD_LOGIT`]. Error when `field.len() != res³` or a value is NaN.
pub fn marching_cubes(field: &[f32], res: usize, level: f32) -> Result<Mesh> {
    marching_cubes_padded(field, res, level, PAD_LOGIT.min(level - 1.0))
}

/// [`marching_cubes`] with an explicit value `pad` (must be ≤ `level`, i.e. outside) for the
/// samples beyond the border.
pub fn marching_cubes_padded(field: &[f32], res: usize, level: f32, pad: f32) -> Result<Mesh> {
    if res == 0 || field.len() != res * res * res {
        return Err(Error::shape(
            "marching_cubes",
            format!("grid of {} values is not res³ for res = {res}", field.len()),
        ));
    }
    if let Some(i) = field.iter().position(|v| v.is_nan()) {
        return Err(Error::invalid(format!(
            "marching_cubes: value {i} of the grid is NaN"
        )));
    }
    if !level.is_finite() || pad.is_nan() || pad > level {
        return Err(Error::invalid(format!(
            "marching_cubes: level {level} must be finite and the pad value {pad} ≤ level"
        )));
    }
    let n = res + 2; // padded samples per axis; padded index a ↔ voxel a − 1
    let value = |a: usize, b: usize, c: usize| -> f32 {
        if a == 0 || b == 0 || c == 0 || a > res || b > res || c > res {
            pad
        } else {
            field[((a - 1) * res + (b - 1)) * res + (c - 1)]
        }
    };
    let coord = |a: usize| -> f32 { ((a as f32 - 1.0) + 0.5) / res as f32 - 0.5 };
    let table = table();
    let mut mesh = Mesh::default();
    let mut vert_id: HashMap<u64, u32> = HashMap::new();
    for a in 0..n - 1 {
        for b in 0..n - 1 {
            for c in 0..n - 1 {
                let mut vals = [0f32; 8];
                let mut cube_mask = 0u8;
                for (k, v) in vals.iter_mut().enumerate() {
                    *v = value(a + (k & 1), b + ((k >> 1) & 1), c + ((k >> 2) & 1));
                    if *v > level {
                        cube_mask |= 1 << k;
                    }
                }
                if cube_mask == 0 || cube_mask == 0xFF {
                    continue;
                }
                for (t, tet) in kuhn_tets().iter().enumerate() {
                    let mut m = 0usize;
                    for (k, &corner) in tet.iter().enumerate() {
                        if cube_mask >> corner & 1 == 1 {
                            m |= 1 << k;
                        }
                    }
                    for tri in &table[t][m] {
                        let mut idx = [0u32; 3];
                        for (slot, &(u, v)) in idx.iter_mut().zip(tri.iter()) {
                            // The Kuhn tetrahedra only have monotone edges: one corner's bits
                            // are a subset of the other's.
                            let (lo, hi) = if u & v == u { (u, v) } else { (v, u) };
                            let (la, lb, lc) = (
                                a + (lo & 1) as usize,
                                b + (lo >> 1 & 1) as usize,
                                c + (lo >> 2 & 1) as usize,
                            );
                            let key = (((la * n + lb) * n + lc) as u64) << 3 | (lo ^ hi) as u64;
                            *slot = *vert_id.entry(key).or_insert_with(|| {
                                let (fu, fv) = (vals[u as usize], vals[v as usize]);
                                let t = ((level - fu) / (fv - fu)).clamp(T_CLAMP, 1.0 - T_CLAMP);
                                let pu = corner_pos(u);
                                let pv = corner_pos(v);
                                let base = [a, b, c];
                                let mut p = [0f32; 3];
                                for k in 0..3 {
                                    let x0 = coord(base[k] + pu[k] as usize);
                                    let x1 = coord(base[k] + pv[k] as usize);
                                    p[k] = x0 + t * (x1 - x0);
                                }
                                mesh.vertices.push(p);
                                (mesh.vertices.len() - 1) as u32
                            });
                        }
                        mesh.faces.push(idx);
                    }
                }
            }
        }
    }
    Ok(mesh)
}

/// Mesh of a binary occupancy grid (`occ[x·res² + y·res + z]`): the level-0 surface of the field
/// +1 (occupied) / −1 (empty), i.e. through the midpoints between occupied and empty voxel centres.
pub fn mesh_from_binary(occ: &[bool], res: usize) -> Result<Mesh> {
    let field: Vec<f32> = occ.iter().map(|&o| if o { 1.0 } else { -1.0 }).collect();
    marching_cubes_padded(&field, res, 0.0, -1.0)
}

/// Keep only the largest connected region of a logit grid: the samples `> level` are grouped
/// into 26-connected components (every pair of corners of one marching cube is 26-adjacent, so
/// separate components never share a cube and mesh separately), and every sample of the other
/// components is set to `level − 1`, which removes their surfaces and leaves the kept one's
/// untouched. Returns the number of samples cleared. Ties keep the component found first (lowest
/// index). `field` is `[res³]`, index `x·R² + y·R + z`.
pub fn keep_largest_component(field: &mut [f32], res: usize, level: f32) -> usize {
    keep_largest_component_joined(field, res, level, &[])
}

/// [`keep_largest_component`] with the voxels of `joined` (`[res³]`, or empty for none)
/// counted as occupied while the regions are found, though their values stay as they are: the
/// regions are those of `field > level ∨ joined`, the largest by voxel count is kept, and the
/// voxels with `field > level` outside it are cleared (returned count). Background carving
/// passes the voxels it emptied, so that a region it cut in two is still one region.
pub fn keep_largest_component_joined(
    field: &mut [f32],
    res: usize,
    level: f32,
    joined: &[bool],
) -> usize {
    let n = res * res * res;
    if field.len() != n || n == 0 || !(joined.is_empty() || joined.len() == n) {
        return 0;
    }
    let occ = |f: &[f32], v: usize| f[v] > level || joined.get(v).copied().unwrap_or(false);
    let mut label = vec![u32::MAX; n];
    let mut sizes: Vec<usize> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..n {
        if !occ(field, start) || label[start] != u32::MAX {
            continue;
        }
        let id = sizes.len() as u32;
        let mut size = 0;
        label[start] = id;
        stack.push(start);
        while let Some(v) = stack.pop() {
            size += 1;
            let (x, y, z) = (v / (res * res), v / res % res, v % res);
            for dx in -1i64..=1 {
                for dy in -1i64..=1 {
                    for dz in -1i64..=1 {
                        let (a, b, c) = (x as i64 + dx, y as i64 + dy, z as i64 + dz);
                        if a < 0
                            || b < 0
                            || c < 0
                            || a >= res as i64
                            || b >= res as i64
                            || c >= res as i64
                        {
                            continue;
                        }
                        let u = (a as usize * res + b as usize) * res + c as usize;
                        if occ(field, u) && label[u] == u32::MAX {
                            label[u] = id;
                            stack.push(u);
                        }
                    }
                }
            }
        }
        sizes.push(size);
    }
    let Some(keep) = (0..sizes.len()).max_by(|&a, &b| sizes[a].cmp(&sizes[b]).then(b.cmp(&a)))
    else {
        return 0;
    };
    let mut cleared = 0;
    for (v, l) in field.iter_mut().zip(&label) {
        if *l != u32::MAX && *l as usize != keep && *v > level {
            *v = level - 1.0;
            cleared += 1;
        }
    }
    cleared
}
