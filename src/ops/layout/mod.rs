//! CPU reference and backward of the `layout` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;

/// `x [B, C, N] → [B, N, C]`: `y[b, n, c] = x[b, c, n]`.
pub fn transpose_last2(x: &[f32], b: usize, c: usize, n: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(b * c * n);
    for bi in 0..b {
        y.extend(super::matmul::transpose(
            &x[bi * c * n..(bi + 1) * c * n],
            c,
            n,
        ));
    }
    y
}

/// `x [rows, c][:, start .. start+len]` → `[rows, len]`.
pub fn slice_last(x: &[f32], rows: usize, c: usize, start: usize, len: usize) -> Vec<f32> {
    let mut y = Vec::with_capacity(rows * len);
    for r in 0..rows {
        y.extend_from_slice(&x[r * c + start..r * c + start + len]);
    }
    y
}

/// Concatenate `xs[i] [rows, c_i]` along the last dim → `[rows, Σ c_i]`.
pub fn concat_last(xs: &[(&[f32], usize)], rows: usize) -> Vec<f32> {
    let total: usize = xs.iter().map(|(_, c)| c).sum();
    let mut y = Vec::with_capacity(rows * total);
    for r in 0..rows {
        for (d, c) in xs {
            y.extend_from_slice(&d[r * c..(r + 1) * c]);
        }
    }
    y
}
