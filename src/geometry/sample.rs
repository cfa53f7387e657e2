//! Uniform-by-area surface sampling.

use super::mesh::Mesh;
use super::rng::Rng;
use glam::Vec3;

/// `n` points uniform by area on the surface of `mesh`, deterministic for `seed`: a face is drawn
/// with probability area/total (binary search in the cumulative areas, f64), then a point uniform
/// in it, `a + u (b − a) + v (c − a)` with `(u, v)` reflected into the triangle when `u + v > 1`.
/// Returns an empty vector for a mesh of zero area.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Vec<Vec3> {
    sample_surface_with_faces(mesh, n, seed)
        .into_iter()
        .map(|(p, _)| p)
        .collect()
}

/// [`sample_surface`] returning the face each point lies on, too.
pub fn sample_surface_with_faces(mesh: &Mesh, n: usize, seed: u64) -> Vec<(Vec3, usize)> {
    let mut cum = Vec::with_capacity(mesh.faces.len());
    let mut total = 0f64;
    for f in 0..mesh.faces.len() {
        let a = mesh.face_area(f) as f64;
        total += if a.is_finite() { a } else { 0.0 };
        cum.push(total);
    }
    if total <= 0.0 || n == 0 {
        return Vec::new();
    }
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| {
            let r = rng.next_f64() * total;
            let f = cum.partition_point(|&c| c <= r).min(cum.len() - 1);
            let mut u = rng.next_f64() as f32;
            let mut v = rng.next_f64() as f32;
            if u + v > 1.0 {
                u = 1.0 - u;
                v = 1.0 - v;
            }
            let [a, b, c] = mesh.tri(f);
            (a + u * (b - a) + v * (c - a), f)
        })
        .collect()
}
