//! CPU reference of the `guidance` family: the drag energies' neighbourhood gather with their
//! gradient (see gpu.rs for the WGSL dispatch).
//!
//! Inputs: `x [Nx, C]` (the current features / occupancies, one row per token or voxel),
//! `y [Ny, C]` (the reference, a constant), and a pair list `(i_p, j_p)`, p = 0..P, sorted by
//! `i_p`, with `segs` = `(i, start, end)` per distinct `i` (the pairs `start..end` all read row
//! i of x) so the gradient is a gather per x row, deterministic and free of atomics. Index
//! tensors hold integers as f32 (exact below 2²⁴ rows).
//!
//! Energies (mean over the P valid pairs):
//! - [`PairKind::InvCos`]: `J = (1/P) Σ_p D(x_i, y_j)`, `D = 1 / (0.5·cos + 0.5 + ε)`,
//!   `cos = x·y / ((‖x‖ + ε)(‖y‖ + ε))`, ε = 1e-6 (method.md §3.2: the ε keeps zero vectors finite);
//!   `∂D/∂x = −0.5·D²·( y / ((‖x‖+ε)(‖y‖+ε)) − (x·y)·x / (‖x‖·(‖x‖+ε)²(‖y‖+ε)) )`
//!   (the second term is dropped where ‖x‖ = 0).
//! - [`PairKind::SqDiff`]: `J = (1/P) Σ_p ‖x_i − y_j‖²`, `∂/∂x_i = (2/P) Σ (x_i − y_j)`.

pub mod gpu;

/// ε of the inverse cosine similarity.
pub const INV_COS_EPS: f32 = 1e-6;

/// Which pair energy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PairKind {
    InvCos,
    SqDiff,
}

/// `D(x, y)` and `∂D/∂x` for one pair (row vectors of length C), in f64.
fn pair_term(kind: PairKind, x: &[f32], y: &[f32], gx: Option<&mut [f64]>, w: f64) -> f64 {
    match kind {
        PairKind::SqDiff => {
            let mut e = 0.0;
            for (a, b) in x.iter().zip(y) {
                let d = (*a - *b) as f64;
                e += d * d;
            }
            if let Some(g) = gx {
                for ((gi, a), b) in g.iter_mut().zip(x).zip(y) {
                    *gi += w * 2.0 * (*a - *b) as f64;
                }
            }
            e
        }
        PairKind::InvCos => {
            let eps = INV_COS_EPS as f64;
            let (mut xy, mut xx, mut yy) = (0.0f64, 0.0f64, 0.0f64);
            for (a, b) in x.iter().zip(y) {
                let (a, b) = (*a as f64, *b as f64);
                xy += a * b;
                xx += a * a;
                yy += b * b;
            }
            let (nx, ny) = (xx.sqrt(), yy.sqrt());
            let den = (nx + eps) * (ny + eps);
            let c = xy / den;
            let d = 1.0 / (0.5 * c + 0.5 + eps);
            if let Some(g) = gx {
                let dd_dc = -0.5 * d * d;
                let k2 = if nx > 0.0 {
                    xy / (nx * (nx + eps) * (nx + eps) * (ny + eps))
                } else {
                    0.0
                };
                for ((gi, a), b) in g.iter_mut().zip(x).zip(y) {
                    *gi += w * dd_dc * (*b as f64 / den - k2 * *a as f64);
                }
            }
            d
        }
    }
}

/// Energy and gradient (see the module doc). `pairs` holds `(i, j)`; `x` has `nx` rows of `c`.
/// Returns `(J, dJ/dx)` with `dJ/dx` of x's size (zero on untouched rows).
pub fn pair_energy(
    kind: PairKind,
    x: &[f32],
    y: &[f32],
    c: usize,
    pairs: &[(u32, u32)],
) -> (f32, Vec<f32>) {
    let p = pairs.len().max(1) as f64;
    let w = 1.0 / p;
    let mut total = 0.0f64;
    let mut g = vec![0.0f64; x.len()];
    for &(i, j) in pairs {
        let (i, j) = (i as usize, j as usize);
        let xi = &x[i * c..(i + 1) * c];
        let yj = &y[j * c..(j + 1) * c];
        total += pair_term(kind, xi, yj, Some(&mut g[i * c..(i + 1) * c]), w);
    }
    (
        (total / p) as f32,
        g.into_iter().map(|v| v as f32).collect(),
    )
}

/// Energy only.
pub fn pair_energy_value(
    kind: PairKind,
    x: &[f32],
    y: &[f32],
    c: usize,
    pairs: &[(u32, u32)],
) -> f64 {
    let p = pairs.len().max(1) as f64;
    pairs
        .iter()
        .map(|&(i, j)| {
            let (i, j) = (i as usize, j as usize);
            pair_term(
                kind,
                &x[i * c..(i + 1) * c],
                &y[j * c..(j + 1) * c],
                None,
                0.0,
            )
        })
        .sum::<f64>()
        / p
}

/// Sort pairs by x row and build the segments `(i, start, end)`.
pub fn build_segments(pairs: &mut [(u32, u32)]) -> Vec<(u32, u32, u32)> {
    pairs.sort_unstable();
    let mut segs = Vec::new();
    let mut s = 0usize;
    while s < pairs.len() {
        let i = pairs[s].0;
        let mut e = s;
        while e < pairs.len() && pairs[e].0 == i {
            e += 1;
        }
        segs.push((i, s as u32, e as u32));
        s = e;
    }
    segs
}
