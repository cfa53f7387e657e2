//! Stage 2's mesh extraction (issue 17): TRELLIS `SparseFeatures2Mesh` + FlexiCubes (inference
//! path, `training = False`) on the CPU, from the mesh decoder's per-voxel features at `res` =
//! 4 × the decoder's resolution (facts: `shared/fixtures/upstream/stage2/README.md` §7.5, read
//! against `trellis/representations/mesh/cube2mesh.py` and FlexiCubes' `flexicubes.py`).
//!
//! Per voxel `(x, y, z)` the features are (corner `k = (k&1, (k>>1)&1, (k>>2)&1)`):
//! ```text
//! [0:8]  sdf_k            [8:32] deform_k (3 per corner)   [32:53] weights: β[12] α[8] γ
//! [53:101] colour_k (6 per corner; only with use_color)
//! ```
//! 1. `sdf += −1/res`; every grid vertex `v = voxel + k` gets the **mean** of `[sdf, deform,
//!    colour]` over its (voxel, corner) occurrences; untouched vertices have sdf 1, deform 0,
//!    colour 0. Position `p(v) = v/res − 0.5 + (1 − 1e−8)/(2·res) · tanh(deform)`.
//! 2. A cube is a surface cube when 1–7 of its corners have sdf < 0 (cubes outside the voxel set
//!    count too, with all weights 0). Case id `c = Σ_k [sdf_k < 0]·2^k`.
//! 3. Weights: `β = tanh(w_β)·0.99 + 1`, `α = tanh(w_α)·0.99 + 1`, `γ = σ(w_γ)·0.99 + 0.005`.
//! 4. Each surface cube emits one dual vertex per group of its case ([`CaseTables`]). On an edge
//!    `(v₀, v₁)` the crossing is `u = (x₀·w₁ − x₁·w₀)/(w₁ − w₀)`, `w = sdf·α` (α of the cube's own
//!    corners); the dual vertex is `Σ β_e·u_e / Σ β_e` over its group, the colour the same with
//!    `σ(colour)` in place of `x`.
//! 5. Every sign-changing grid edge shared by exactly 4 surface cubes gives a quad of their dual
//!    vertices, split into two triangles along the diagonal with the larger `γ` product.
//!
//! Vertex and face order are upstream's (§7.5 steps 7–8), so the output compares index by index.
//!
//! The dense `(res+1)³` grids of upstream are never built: only vertices touched by a voxel can have
//! sdf < 0, so the surface cubes are among the 8 cubes around each such vertex.

use crate::geometry::Mesh;
use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::OnceLock;

/// Corner `k` of a cube: `(k&1, (k>>1)&1, (k>>2)&1)`.
pub const CORNERS: [[i32; 3]; 8] = {
    let mut c = [[0i32; 3]; 8];
    let mut k = 0;
    while k < 8 {
        c[k] = [(k & 1) as i32, ((k >> 1) & 1) as i32, ((k >> 2) & 1) as i32];
        k += 1;
    }
    c
};

/// FlexiCubes' cube edges as ordered corner pairs `(k₀, k₁)`: x-edges from low x, z-edges from low
/// z, y-edges (slots 8–11) from **high** y. The order fixes `(x₀, s₀, α₀)` in the crossing.
pub const EDGES: [[usize; 2]; 12] = [
    [0, 1],
    [1, 5],
    [4, 5],
    [0, 4],
    [2, 3],
    [3, 7],
    [6, 7],
    [2, 6],
    [2, 0],
    [3, 1],
    [7, 5],
    [6, 4],
];

/// The per-case tables FlexiCubes reads (its `dmc_table`, `num_vd_table` and `check_table`),
/// derived here from their definition rather than stored:
/// - `groups[c]`: the dual vertices of case `c`, each the ascending list of its sign-changing edge
///   slots. The isosurface crosses each cube face in segments joining the face's sign-changing
///   edges; on an ambiguous face (equal signs on each diagonal) the segments cut off the two
///   **occupied** corners. Each closed loop of segments is one patch, i.e. one dual vertex.
///   Vertices are ordered by the smallest corner on the smaller side of their patch (the
///   occupied side on a tie) — the order of upstream's table.
/// - `check[c]`: for the cases with exactly one ambiguous face whose occupied-separating
///   resolution gives fewer vertices than the opposite one (C16/C19 of the FlexiCubes
///   supplement), the outward direction of that face. When the cube across it is such a case
///   too, both cubes use the groups of the complement case `255 − c` (the same edges, the face
///   resolved the other way).
///
/// A test compares these with the properties upstream relies on (every sign-changing edge in
/// exactly one group, groups as closed loops); the fixture mesh compares them with upstream's.
pub struct CaseTables {
    pub groups: Vec<Vec<Vec<u8>>>,
    pub check: Vec<Option<[i32; 3]>>,
}

fn occupied(case: usize, k: usize) -> bool {
    (case >> k) & 1 == 1
}

/// The 6 faces as (axis, value, corners in the order (00, 10, 01, 11) of the two free axes).
fn faces() -> Vec<(usize, i32, [usize; 4])> {
    let mut out = Vec::new();
    for ax in 0..3 {
        for v in 0..2 {
            let mut f = [0usize; 4];
            let mut n = 0;
            for (k, c) in CORNERS.iter().enumerate() {
                if c[ax] == v {
                    f[n] = k;
                    n += 1;
                }
            }
            out.push((ax, v, f));
        }
    }
    out
}

fn edge_slot(a: usize, b: usize) -> Option<usize> {
    EDGES
        .iter()
        .position(|e| (e[0] == a && e[1] == b) || (e[0] == b && e[1] == a))
}

/// Groups of sign-changing edges of `case` (ambiguous faces separate the occupied corners; see
/// [`CaseTables`]), in table order.
fn derive_groups(case: usize) -> Vec<Vec<u8>> {
    let crossing: Vec<usize> = (0..12)
        .filter(|&e| occupied(case, EDGES[e][0]) != occupied(case, EDGES[e][1]))
        .collect();
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); 12];
    let mut link = |a: usize, b: usize| {
        adj[a].push(b);
        adj[b].push(a);
    };
    for (_, _, f) in faces() {
        let mut on_face = Vec::new();
        for i in 0..4 {
            for j in i + 1..4 {
                if let Some(e) = edge_slot(f[i], f[j]) {
                    if crossing.contains(&e) {
                        on_face.push(e);
                    }
                }
            }
        }
        match on_face.len() {
            2 => link(on_face[0], on_face[1]),
            4 => {
                // ambiguous face: a segment around each occupied corner
                for &k in f.iter().filter(|&&k| occupied(case, k)) {
                    let around: Vec<usize> = on_face
                        .iter()
                        .copied()
                        .filter(|&e| EDGES[e].contains(&k))
                        .collect();
                    link(around[0], around[1]);
                }
            }
            _ => {}
        }
    }
    let mut seen = [false; 12];
    let mut groups: Vec<Vec<u8>> = Vec::new();
    for &e in &crossing {
        if seen[e] {
            continue;
        }
        let (mut stack, mut g) = (vec![e], Vec::new());
        seen[e] = true;
        while let Some(x) = stack.pop() {
            g.push(x as u8);
            for &y in &adj[x] {
                if !seen[y] {
                    seen[y] = true;
                    stack.push(y);
                }
            }
        }
        g.sort_unstable();
        groups.push(g);
    }
    let key = |g: &Vec<u8>| {
        let (mut occ, mut free) = (Vec::new(), Vec::new());
        for &e in g {
            for &k in &EDGES[e as usize] {
                let side = if occupied(case, k) {
                    &mut occ
                } else {
                    &mut free
                };
                if !side.contains(&k) {
                    side.push(k);
                }
            }
        }
        let side = if free.len() < occ.len() { free } else { occ };
        side.into_iter().min().unwrap_or(8)
    };
    groups.sort_by_key(key);
    groups
}

fn ambiguous_faces(case: usize) -> Vec<[i32; 3]> {
    faces()
        .into_iter()
        .filter(|(_, _, f)| {
            let o = |i: usize| occupied(case, f[i]);
            o(0) == o(3) && o(1) == o(2) && o(0) != o(1)
        })
        .map(|(ax, v, _)| {
            let mut d = [0i32; 3];
            d[ax] = if v == 0 { -1 } else { 1 };
            d
        })
        .collect()
}

impl CaseTables {
    fn derive() -> CaseTables {
        let groups: Vec<Vec<Vec<u8>>> = (0..256).map(derive_groups).collect();
        let check = (0..256)
            .map(|c| {
                let amb = ambiguous_faces(c);
                (amb.len() == 1 && groups[c].len() < groups[255 - c].len()).then(|| amb[0])
            })
            .collect();
        CaseTables { groups, check }
    }

    /// The tables, derived once.
    pub fn get() -> &'static CaseTables {
        static T: OnceLock<CaseTables> = OnceLock::new();
        T.get_or_init(CaseTables::derive)
    }
}

/// What [`sparse_features_to_mesh`] returns.
#[derive(Clone, Debug, Default)]
pub struct FlexiMesh {
    /// Dual vertices in the unit-cube frame `[−0.5, 0.5]³`, upstream order.
    pub vertices: Vec<[f32; 3]>,
    /// Triangles, upstream order and winding.
    pub faces: Vec<[u32; 3]>,
    /// `σ(colour)` interpolated like the vertices, `colour_channels` per vertex (empty without
    /// colour).
    pub vertex_attrs: Vec<f32>,
    pub colour_channels: usize,
    /// The touched grid vertices (lexicographic) and their averaged `[sdf + bias, deform(3),
    /// colour]` before tanh / sigmoid (upstream's `info.mesh.v_pos` / `v_attrs`).
    pub v_pos: Vec<[i32; 3]>,
    pub v_attrs: Vec<f32>,
}

impl FlexiMesh {
    pub fn to_mesh(&self) -> Mesh {
        Mesh::new(self.vertices.clone(), self.faces.clone())
    }
}

/// Feature channels per voxel: 53, or 101 with colour.
pub fn feature_channels(use_color: bool) -> usize {
    8 + 24 + 21 + if use_color { 48 } else { 0 }
}

/// FlexiCubes extraction of one sample (see the module docs): `coords [N, 3]` voxel indices in
/// `[0, res)³`, `feats [N, 53 or 101]`.
pub fn sparse_features_to_mesh(
    coords: &[[i32; 3]],
    feats: &[f32],
    res: usize,
    use_color: bool,
) -> Result<FlexiMesh> {
    let nf = feature_channels(use_color);
    let n = coords.len();
    if feats.len() != n * nf {
        return Err(Error::shape(
            "mesh extraction",
            format!(
                "{} feature values for {n} voxels × {nf} channels (use_color {use_color})",
                feats.len()
            ),
        ));
    }
    if res == 0 || res > 1 << 20 {
        return Err(Error::invalid(format!("mesh extraction: resolution {res}")));
    }
    if let Some(c) = coords
        .iter()
        .find(|c| c.iter().any(|&v| v < 0 || v as usize >= res))
    {
        return Err(Error::invalid(format!(
            "mesh extraction: voxel {c:?} outside the {res}³ grid"
        )));
    }
    let cc = if use_color { 6 } else { 0 };
    let na = 4 + cc;
    let r1 = res as u64 + 1;
    let rc = res as u64;
    let vid = |p: [i32; 3]| (p[0] as u64 * r1 + p[1] as u64) * r1 + p[2] as u64;
    let cid = |p: [i32; 3]| (p[0] as u64 * rc + p[1] as u64) * rc + p[2] as u64;
    let bias = -1.0f32 / res as f32;

    // 1. corner vertices: mean of the (voxel, corner) occurrences
    let mut acc: HashMap<u64, (Vec<f32>, u32)> = HashMap::with_capacity(n * 2);
    let mut cube_row: HashMap<u64, usize> = HashMap::with_capacity(n);
    for (r, c) in coords.iter().enumerate() {
        let f = &feats[r * nf..(r + 1) * nf];
        cube_row.insert(cid(*c), r);
        for (k, o) in CORNERS.iter().enumerate() {
            let p = [c[0] + o[0], c[1] + o[1], c[2] + o[2]];
            let e = acc.entry(vid(p)).or_insert_with(|| (vec![0f32; na], 0));
            e.0[0] += f[k] + bias;
            for j in 0..3 {
                e.0[1 + j] += f[8 + 3 * k + j];
            }
            for j in 0..cc {
                e.0[4 + j] += f[53 + 6 * k + j];
            }
            e.1 += 1;
        }
    }
    let mut ids: Vec<u64> = acc.keys().copied().collect();
    ids.sort_unstable();
    let unflat = |id: u64| {
        [
            (id / (r1 * r1)) as i32,
            ((id / r1) % r1) as i32,
            (id % r1) as i32,
        ]
    };
    let mut vattr: HashMap<u64, Vec<f32>> = HashMap::with_capacity(ids.len());
    let mut v_pos = Vec::with_capacity(ids.len());
    let mut v_attrs = Vec::with_capacity(ids.len() * na);
    for &id in &ids {
        let (s, cnt) = &acc[&id];
        let m: Vec<f32> = s.iter().map(|v| v / *cnt as f32).collect();
        v_pos.push(unflat(id));
        v_attrs.extend_from_slice(&m);
        vattr.insert(id, m);
    }
    drop(acc);
    let half_cell = ((1.0f64 - 1e-8) / (2.0 * res as f64)) as f32;
    let sdf = |id: u64| vattr.get(&id).map_or(1.0, |a| a[0]);
    let pos = |id: u64| -> [f32; 3] {
        let p = unflat(id);
        let d = vattr.get(&id);
        let mut out = [0f32; 3];
        for j in 0..3 {
            let t = d.map_or(0.0, |a| a[1 + j].tanh());
            out[j] = p[j] as f32 / res as f32 - 0.5 + half_cell * t;
        }
        out
    };
    let colour = |id: u64, j: usize| -> f32 {
        let raw = vattr.get(&id).map_or(0.0, |a| a[4 + j]);
        1.0 / (1.0 + (-raw).exp())
    };

    // 2. surface cubes, sorted by cube id
    let mut cand: Vec<u64> = Vec::new();
    for (id, a) in &vattr {
        if a[0] < 0.0 {
            let p = unflat(*id);
            for o in &CORNERS {
                let q = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
                if q.iter().all(|&v| v >= 0 && (v as usize) < res) {
                    cand.push(cid(q));
                }
            }
        }
    }
    cand.sort_unstable();
    cand.dedup();
    let ununflat = |id: u64| {
        [
            (id / (rc * rc)) as i32,
            ((id / rc) % rc) as i32,
            (id % rc) as i32,
        ]
    };
    let corner_ids = |q: [i32; 3]| -> [u64; 8] {
        let mut out = [0u64; 8];
        for (k, o) in CORNERS.iter().enumerate() {
            out[k] = vid([q[0] + o[0], q[1] + o[1], q[2] + o[2]]);
        }
        out
    };
    struct Cube {
        id: u64,
        verts: [u64; 8],
        case: usize,
    }
    let mut cubes: Vec<Cube> = Vec::new();
    for &id in &cand {
        let verts = corner_ids(ununflat(id));
        let case = (0..8).fold(0usize, |c, k| c | ((sdf(verts[k]) < 0.0) as usize) << k);
        if case != 0 && case != 255 {
            cubes.push(Cube { id, verts, case });
        }
    }
    let tables = CaseTables::get();
    let mut result = FlexiMesh {
        colour_channels: cc,
        v_pos,
        v_attrs,
        ..Default::default()
    };
    if cubes.is_empty() {
        return Ok(result);
    }
    // ambiguous C16/C19 pairs: both cubes take the complement's groups
    let case_of: HashMap<u64, usize> = cubes.iter().map(|c| (c.id, c.case)).collect();
    let cases: Vec<usize> = cubes
        .iter()
        .map(|c| {
            let Some(d) = tables.check[c.case] else {
                return c.case;
            };
            let q = ununflat(c.id);
            let a = [q[0] + d[0], q[1] + d[1], q[2] + d[2]];
            if a.iter().any(|&v| v < 0 || v as usize >= res) {
                return c.case;
            }
            match case_of.get(&cid(a)) {
                Some(&ca) if tables.check[ca].is_some() => 255 - c.case,
                _ => c.case,
            }
        })
        .collect();

    // 3. weights of each surface cube (0 for cubes outside the voxel set)
    let ws = 0.99f32;
    let gamma_off = ((1.0f64 - 0.99) / 2.0) as f32;
    let weights = |cube: &Cube| -> ([f32; 12], [f32; 8], f32) {
        let raw = cube_row
            .get(&cube.id)
            .map(|&r| &feats[r * nf + 32..r * nf + 53]);
        let w = |i: usize| raw.map_or(0.0, |f| f[i]);
        let mut beta = [0f32; 12];
        let mut alpha = [0f32; 8];
        for (e, b) in beta.iter_mut().enumerate() {
            *b = w(e).tanh() * ws + 1.0;
        }
        for (k, a) in alpha.iter_mut().enumerate() {
            *a = w(12 + k).tanh() * ws + 1.0;
        }
        let g = 1.0 / (1.0 + (-w(20)).exp()) * ws + gamma_off;
        (beta, alpha, g)
    };

    // 4. dual vertices: cubes grouped by vertex count (ascending), then cube id, then slot
    let mut by_count: Vec<usize> = (0..cubes.len()).collect();
    by_count.sort_by_key(|&i| tables.groups[cases[i]].len()); // stable: cube id within a count
    let mut vd_of = vec![[u32::MAX; 12]; cubes.len()];
    let mut gamma_of_vd = Vec::new();
    for &i in &by_count {
        let cube = &cubes[i];
        let (beta, alpha, g) = weights(cube);
        for group in &tables.groups[cases[i]] {
            let vd = result.vertices.len() as u32;
            let mut sum = [0f32; 3];
            let mut csum = [0f32; 6];
            let mut bsum = 0f32;
            for &e in group {
                let e = e as usize;
                let [k0, k1] = EDGES[e];
                let (v0, v1) = (cube.verts[k0], cube.verts[k1]);
                let w0 = sdf(v0) * alpha[k0];
                let w1 = sdf(v1) * alpha[k1];
                let den = w1 + -w0;
                let (x0, x1) = (pos(v0), pos(v1));
                for j in 0..3 {
                    sum[j] += (x0[j] * w1 + x1[j] * -w0) / den * beta[e];
                }
                for (j, s) in csum.iter_mut().enumerate().take(cc) {
                    *s += (colour(v0, j) * w1 + colour(v1, j) * -w0) / den * beta[e];
                }
                bsum += beta[e];
                vd_of[i][e] = vd;
            }
            result.vertices.push(sum.map(|s| s / bsum));
            result
                .vertex_attrs
                .extend(csum.iter().take(cc).map(|s| s / bsum));
            gamma_of_vd.push(g);
        }
    }

    // 5. quads on sign-changing edges shared by 4 surface cubes, in (v₀, v₁) order
    let mut occ: Vec<(u64, u64, u32)> = Vec::with_capacity(cubes.len() * 12);
    for (i, cube) in cubes.iter().enumerate() {
        for (e, &[k0, k1]) in EDGES.iter().enumerate() {
            occ.push((cube.verts[k0], cube.verts[k1], (i * 12 + e) as u32));
        }
    }
    occ.sort_unstable(); // (v₀, v₁), then cube order (i·12 + e grows with the cube index)
    let (mut first, mut second) = (Vec::new(), Vec::new());
    let mut s = 0;
    while s < occ.len() {
        let mut t = s;
        while t < occ.len() && occ[t].0 == occ[s].0 && occ[t].1 == occ[s].1 {
            t += 1;
        }
        let (v0, v1) = (occ[s].0, occ[s].1);
        let (s0, s1) = (sdf(v0), sdf(v1));
        if t - s == 4 && ((s0 < 0.0) != (s1 < 0.0)) {
            let q: Vec<u32> = occ[s..t]
                .iter()
                .map(|o| vd_of[o.2 as usize / 12][o.2 as usize % 12])
                .collect();
            if q.contains(&u32::MAX) {
                return Err(Error::invalid(
                    "mesh extraction: a sign-changing edge without a dual vertex (case tables)",
                ));
            }
            if s0 > 0.0 {
                first.push([q[0], q[1], q[3], q[2]]);
            } else {
                second.push([q[2], q[3], q[1], q[0]]);
            }
        }
        s = t;
    }
    for q in first.into_iter().chain(second) {
        let g = |i: usize| gamma_of_vd[q[i] as usize];
        if g(0) * g(2) > g(1) * g(3) {
            result.faces.push([q[0], q[1], q[2]]);
            result.faces.push([q[0], q[2], q[3]]);
        } else {
            result.faces.push([q[0], q[1], q[3]]);
            result.faces.push([q[3], q[1], q[2]]);
        }
    }
    Ok(result)
}
