//! The triangle mesh type and extension-based reading / writing.

use crate::{Error, Result};
use glam::Vec3;
use std::collections::HashMap;
use std::path::Path;

/// An indexed triangle mesh: `vertices[i] = [x, y, z]`, `faces[f] = [i0, i1, i2]` counter-clockwise
/// seen from outside (normal = (v1 − v0) × (v2 − v0) points out for a closed, outward mesh).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
}

impl Mesh {
    pub fn new(vertices: Vec<[f32; 3]>, faces: Vec<[u32; 3]>) -> Self {
        Mesh { vertices, faces }
    }

    /// Vertex `i` as a `Vec3`.
    #[inline]
    pub fn v(&self, i: u32) -> Vec3 {
        Vec3::from_array(self.vertices[i as usize])
    }

    /// The three corners of face `f`.
    #[inline]
    pub fn tri(&self, f: usize) -> [Vec3; 3] {
        let [a, b, c] = self.faces[f];
        [self.v(a), self.v(b), self.v(c)]
    }

    /// Checks that every index is in range and every coordinate finite; `what` names the mesh.
    pub fn validate(&self, what: &str) -> Result<()> {
        let n = self.vertices.len();
        for (i, v) in self.vertices.iter().enumerate() {
            if !v.iter().all(|c| c.is_finite()) {
                return Err(Error::invalid(format!(
                    "{what}: vertex {i} has a non-finite coordinate {v:?}"
                )));
            }
        }
        for (f, t) in self.faces.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= n) {
                return Err(Error::invalid(format!(
                    "{what}: face {f} {t:?} indexes past the {n} vertices"
                )));
            }
        }
        Ok(())
    }

    /// Area of face `f`: ½ |(b − a) × (c − a)|.
    pub fn face_area(&self, f: usize) -> f32 {
        let [a, b, c] = self.tri(f);
        0.5 * (b - a).cross(c - a).length()
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.faces.len())
            .map(|f| self.face_area(f) as f64)
            .sum()
    }

    /// Signed volume Σ a·(b × c) / 6 (positive for a closed outward mesh).
    pub fn signed_volume(&self) -> f64 {
        (0..self.faces.len())
            .map(|f| {
                let [a, b, c] = self.tri(f);
                a.as_dvec3().dot(b.as_dvec3().cross(c.as_dvec3()))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Axis-aligned bounds (min, max); `None` for a mesh without vertices.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        bounds_of(self.vertices.iter().map(|v| Vec3::from_array(*v)))
    }

    /// Applies `f` to every vertex.
    pub fn map_vertices(&self, f: impl Fn(Vec3) -> Vec3) -> Mesh {
        Mesh {
            vertices: self
                .vertices
                .iter()
                .map(|v| f(Vec3::from_array(*v)).to_array())
                .collect(),
            faces: self.faces.clone(),
        }
    }

    /// Face indices re-expressed over vertices merged by exact position (for topology checks).
    fn welded_faces(&self) -> Vec<[u32; 3]> {
        let mut id: HashMap<[u32; 3], u32> = HashMap::with_capacity(self.vertices.len());
        let remap: Vec<u32> = self
            .vertices
            .iter()
            .map(|v| {
                let key = [v[0].to_bits(), v[1].to_bits(), v[2].to_bits()];
                let next = id.len() as u32;
                *id.entry(key).or_insert(next)
            })
            .collect();
        self.faces
            .iter()
            .map(|t| t.map(|i| remap[i as usize]))
            .collect()
    }

    /// The number of connected components (faces joined through shared vertices, after merging
    /// vertices at equal positions); 0 for a mesh without faces.
    pub fn components(&self) -> usize {
        let faces = self.welded_faces();
        let n = faces
            .iter()
            .flatten()
            .map(|&i| i as usize + 1)
            .max()
            .unwrap_or(0);
        let mut parent: Vec<usize> = (0..n).collect();
        fn root(p: &mut [usize], mut i: usize) -> usize {
            while p[i] != i {
                p[i] = p[p[i]];
                i = p[i];
            }
            i
        }
        for t in &faces {
            for k in 1..3 {
                let (a, b) = (
                    root(&mut parent, t[0] as usize),
                    root(&mut parent, t[k] as usize),
                );
                if a != b {
                    parent[a] = b;
                }
            }
        }
        let mut used = vec![false; n];
        faces
            .iter()
            .flatten()
            .for_each(|&i| used[i as usize] = true);
        (0..n)
            .filter(|&i| used[i] && root(&mut parent, i) == i)
            .count()
    }

    /// True when the mesh is closed and consistently oriented: after merging vertices at equal
    /// positions, every directed edge (a → b) occurs exactly once and its reverse (b → a) exactly
    /// once, and no face is degenerate in its indices.
    pub fn is_closed(&self) -> bool {
        if self.faces.is_empty() {
            return false;
        }
        let faces = self.welded_faces();
        let mut directed: HashMap<(u32, u32), u32> = HashMap::with_capacity(faces.len() * 3);
        for t in &faces {
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                return false;
            }
            for k in 0..3 {
                *directed.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        directed
            .iter()
            .all(|(&(a, b), &n)| n == 1 && directed.get(&(b, a)) == Some(&1))
    }

    /// A parry3d `TriMesh` of this mesh (for point projection); error for an empty or invalid mesh.
    pub fn to_trimesh(&self, what: &str) -> Result<parry3d::shape::TriMesh> {
        self.validate(what)?;
        if self.faces.is_empty() {
            return Err(Error::invalid(format!("{what}: the mesh has no faces")));
        }
        let verts: Vec<Vec3> = self.vertices.iter().map(|v| Vec3::from_array(*v)).collect();
        parry3d::shape::TriMesh::new(verts, self.faces.clone())
            .map_err(|e| Error::invalid(format!("{what}: cannot build a triangle mesh: {e:?}")))
    }
}

/// Bounds (min, max) of points; `None` when there are none.
pub fn bounds_of(points: impl IntoIterator<Item = Vec3>) -> Option<(Vec3, Vec3)> {
    let mut it = points.into_iter();
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), p| (lo.min(p), hi.max(p))))
}

/// The lower-case extension of `path` ("" when none).
pub(crate) fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Reads a mesh by extension: `.ply`, `.obj`, `.glb`, `.gltf`.
pub fn read_mesh(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    let mesh = match extension(path).as_str() {
        "ply" => super::io_ply::read_ply(path)?,
        "obj" => super::io_obj::read_obj(path)?,
        "glb" | "gltf" => super::io_gltf::read_gltf(path)?,
        other => {
            return Err(Error::format(
                path,
                format!("unknown mesh extension {other:?} (expected .ply, .obj, .glb or .gltf)"),
            ))
        }
    };
    Ok(mesh)
}

/// Writes a mesh by extension: `.ply` (binary little endian), `.obj`, `.glb`, `.gltf` (buffer as
/// a data URI).
pub fn write_mesh(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    let path = path.as_ref();
    mesh.validate(&path.display().to_string())?;
    match extension(path).as_str() {
        "ply" => super::io_ply::write_ply(path, mesh, false),
        "obj" => super::io_obj::write_obj(path, mesh),
        "glb" => super::io_gltf::write_glb(path, mesh),
        "gltf" => super::io_gltf::write_gltf(path, mesh),
        other => Err(Error::format(
            path,
            format!("unknown mesh extension {other:?} (expected .ply, .obj, .glb or .gltf)"),
        )),
    }
}

/// Reads a whole file, mapping the I/O error to one naming the file.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Writes a whole file, mapping the I/O error to one naming the file.
pub(crate) fn write_bytes(path: &Path, data: &[u8]) -> Result<()> {
    std::fs::write(path, data).map_err(|e| Error::io(path, e))
}
