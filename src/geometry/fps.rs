//! Farthest point sampling.

use super::rng::Rng;
use glam::Vec3;

/// Indices of `k` points of `points` chosen by farthest point sampling: the first is drawn with
/// `seed`, each next one maximises the distance to those already chosen (ties → lowest index).
/// Deterministic for a seed; returns all indices (in FPS order) when `k ≥ points.len()`.
pub fn fps(points: &[Vec3], k: usize, seed: u64) -> Vec<usize> {
    let n = points.len();
    let k = k.min(n);
    if k == 0 {
        return Vec::new();
    }
    let mut rng = Rng::new(seed);
    let first = rng.below(n);
    let mut chosen = Vec::with_capacity(k);
    chosen.push(first);
    let mut dist: Vec<f32> = points
        .iter()
        .map(|p| p.distance_squared(points[first]))
        .collect();
    while chosen.len() < k {
        let mut best = 0usize;
        let mut best_d = f32::NEG_INFINITY;
        for (i, &d) in dist.iter().enumerate() {
            if d > best_d {
                best_d = d;
                best = i;
            }
        }
        chosen.push(best);
        let q = points[best];
        for (d, p) in dist.iter_mut().zip(points) {
            *d = d.min(p.distance_squared(q));
        }
    }
    chosen
}
