//! WGSL dispatch of `kernels/embeddings.wgsl`: timestep embedding and absolute position
//! embedding.

use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/embeddings.wgsl");

/// `[len(t), dim]`: `[cos(t·f_i), sin(t·f_i)]`, `f_i = exp(−ln(1e4)·i/(dim/2))` (odd dim: a
/// trailing zero).
pub fn timestep_embedding(be: &GpuBackend, t: &[f32], dim: usize) -> Result<GpuTensor> {
    if dim < 2 {
        return Err(Error::invalid(format!(
            "timestep_embedding: dim {dim} must be ≥ 2"
        )));
    }
    let tt = be.upload_host(&[t.len()], crate::HostData::F32(t))?;
    // frequencies rounded on the host exactly like the CPU reference (f32 exp of (−ln 1e4·i)/half)
    let half = dim / 2;
    let nl = -(10000f64.ln()) as f32;
    let freqs: Vec<f32> = (0..half)
        .map(|i| ((nl * i as f32) / half as f32).exp())
        .collect();
    let ff = be.upload_host(&[half], crate::HostData::F32(&freqs))?;
    let y = be.alloc("timestep_embedding", &[t.len(), dim])?;
    let k = Kernel::new(
        "embeddings",
        SRC,
        "timestep",
        &[Access::Read, Access::Read, Access::ReadWrite],
    );
    be.dispatch(
        &k,
        &Params::new().u(t.len()).u(dim),
        &[&tt, &ff, &y],
        be.groups256(t.len() * dim),
    )?;
    Ok(y)
}

/// `[res³, channels]`: per token `(i, j, k)` (row-major over a res³ grid) and axis, `fd` sines
/// `sin(p·f_j)` then `fd` cosines, `f_j = 1/10000^(j/fd)`, `fd = channels/3/2`; zero padded.
pub fn abs_pos_embedding(be: &GpuBackend, res: usize, channels: usize) -> Result<GpuTensor> {
    let fd = channels / 3 / 2;
    if fd == 0 || res == 0 {
        return Err(Error::invalid(format!(
            "abs_pos_embedding: res {res} and channels {channels} must give ≥ 1 frequency (channels ≥ 6)"
        )));
    }
    let n = res * res * res;
    let y = be.alloc("abs_pos_embedding", &[n, channels])?;
    let k = Kernel::new("embeddings", SRC, "abs_pos", &[Access::ReadWrite]);
    be.dispatch(
        &k,
        &Params::new().u(n).u(res).u(channels).u(fd),
        &[&y],
        be.groups256(n * channels),
    )?;
    Ok(y)
}
