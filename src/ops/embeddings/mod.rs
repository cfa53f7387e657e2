//! CPU reference and backward of the `embeddings` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;

/// TRELLIS timestep embedding: `t [n]` (already ×1000) → `[n, dim]`,
/// `[cos(t·f_0 .. t·f_(half−1)), sin(t·f_0 .. t·f_(half−1))]` (then one zero if dim is odd),
/// `half = dim/2`, `f_i = exp(−ln(10000)·i/half)`. Computed in f32 like PyTorch:
/// `f_i = exp((−ln(1e4)·i)/half)` and `t·f_i` rounded to f32.
pub fn timestep_embedding(t: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let nl = -(10000f64.ln()) as f32;
    let freqs: Vec<f32> = (0..half)
        .map(|i| ((nl * i as f32) / half as f32).exp())
        .collect();
    let mut y = vec![0f32; t.len() * dim];
    for (n, &tv) in t.iter().enumerate() {
        let row = &mut y[n * dim..(n + 1) * dim];
        for (i, &f) in freqs.iter().enumerate() {
            let a = tv * f;
            row[i] = a.cos();
            row[half + i] = a.sin();
        }
    }
    y
}

/// TRELLIS absolute position embedding of a `res³` grid: `[res³, channels]`.
/// `freq_dim = channels/3/2`, `f_j = 1/10000^(j/freq_dim)` (f32); token `n ↔ (n / res²,
/// (n / res) % res, n % res)`; per axis value p: `[sin(p·f_0 ..), cos(p·f_0 ..)]` (sines first);
/// the three axes concatenated in order, then zeros up to `channels`.
pub fn abs_pos_embedding(res: usize, channels: usize) -> Vec<f32> {
    let fd = channels / 3 / 2;
    let freqs: Vec<f32> = (0..fd)
        .map(|j| 1.0 / 10000f32.powf(j as f32 / fd as f32))
        .collect();
    let n = res * res * res;
    let mut y = vec![0f32; n * channels];
    for tok in 0..n {
        let coords = [tok / (res * res), (tok / res) % res, tok % res];
        let row = &mut y[tok * channels..(tok + 1) * channels];
        for (axis, &p) in coords.iter().enumerate() {
            let base = axis * 2 * fd;
            for (j, &f) in freqs.iter().enumerate() {
                let a = p as f32 * f;
                row[base + j] = a.sin();
                row[base + fd + j] = a.cos();
            }
        }
    }
    y
}
