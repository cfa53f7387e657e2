//! WGSL dispatch of `kernels/attention.wgsl`: flash-style attention forward (online softmax
//! over key tiles, row log-sum-exp saved) and backward (dQ per query; dK, dV per key; the
//! probabilities are recomputed from the saved log-sum-exp).

use crate::backend::TensorInfo;
use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/attention.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

/// Largest supported head dim.
pub const MAX_HEAD_DIM: usize = 128;

struct Dims {
    b: usize,
    lq: usize,
    lk: usize,
    h: usize,
    d: usize,
}

fn check(
    op: &str,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
) -> Result<Dims> {
    let (qs, ks, vs) = (q.shape(), k.shape(), v.shape());
    if qs.len() != 3 || ks.len() != 3 || ks != vs || qs[0] != ks[0] || qs[2] != ks[2] {
        return Err(Error::shape(
            op,
            format!("q {qs:?}, k {ks:?}, v {vs:?} must be [B, Lq, H·D], [B, Lk, H·D] ×2"),
        ));
    }
    if heads == 0 || qs[2] % heads != 0 {
        return Err(Error::shape(
            op,
            format!(
                "{heads} heads do not divide the width {} of q {qs:?}",
                qs[2]
            ),
        ));
    }
    let d = qs[2] / heads;
    if d == 0 || d > MAX_HEAD_DIM {
        return Err(Error::invalid(format!(
            "{op}: head dim {d} must be in 1..={MAX_HEAD_DIM}"
        )));
    }
    if ks[1] == 0 {
        return Err(Error::shape(op, format!("k {ks:?} has no keys")));
    }
    if let Some(bb) = bias {
        if bb.shape() != [ks[0], ks[1]] {
            return Err(Error::shape(
                op,
                format!(
                    "key bias {:?} must be [B, Lk] = [{}, {}]",
                    bb.shape(),
                    ks[0],
                    ks[1]
                ),
            ));
        }
    }
    Ok(Dims {
        b: qs[0],
        lq: qs[1],
        lk: ks[1],
        h: heads,
        d,
    })
}

fn defs(d: usize) -> String {
    let kt = (1024 / d).clamp(1, 16);
    format!("const D: u32 = {d}u;\nconst KT: u32 = {kt}u;\n")
}

fn forward(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    bias: Option<&GpuTensor>,
    scale: f32,
    dm: &Dims,
) -> Result<(GpuTensor, GpuTensor)> {
    let o = be.alloc("attention", q.shape())?;
    let lse = be.alloc("attention", &[dm.b * dm.h, dm.lq.max(1)])?;
    if dm.lq == 0 {
        return Ok((o, lse));
    }
    let dummy = be.dummy()?;
    let kern = Kernel::new("attention", SRC, "fwd", &[R, R, R, R, W, W]).defs(defs(dm.d));
    let p = Params::new()
        .u(dm.b)
        .u(dm.h)
        .u(dm.lq)
        .u(dm.lk)
        .u(bias.is_some() as usize)
        .f(scale);
    let g = [dm.lq.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bias.unwrap_or(&dummy), &o, &lse], g)?;
    Ok((o, lse))
}

/// `softmax(q·kᵀ·scale + bias)·v` per head.
pub fn attention(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
    scale: f32,
) -> Result<GpuTensor> {
    let op = "attention";
    be.require_f32(op, &[("q", q), ("k", k), ("v", v)])?;
    if let Some(b) = bias {
        be.require_f32(op, &[("key_bias", b)])?;
    }
    let dm = check(op, q, k, v, heads, bias)?;
    Ok(forward(be, q, k, v, bias, scale, &dm)?.0)
}

/// `(dq, dk, dv)`.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    heads: usize,
    bias: Option<&GpuTensor>,
    scale: f32,
    dy: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
    let op = "attention_backward";
    be.require_f32(op, &[("q", q), ("k", k), ("v", v), ("dy", dy)])?;
    if let Some(b) = bias {
        be.require_f32(op, &[("key_bias", b)])?;
    }
    let dm = check(op, q, k, v, heads, bias)?;
    if dy.shape() != q.shape() {
        return Err(Error::shape(
            op,
            format!("dy {:?} must equal q {:?}", dy.shape(), q.shape()),
        ));
    }
    if dm.lq == 0 {
        return Ok((
            be.zeros_f32(q.shape())?,
            be.zeros_f32(k.shape())?,
            be.zeros_f32(v.shape())?,
        ));
    }
    let (o, lse) = forward(be, q, k, v, bias, scale, &dm)?;
    let dummy = be.dummy()?;
    let bb = bias.unwrap_or(&dummy);
    let p = Params::new()
        .u(dm.b)
        .u(dm.h)
        .u(dm.lq)
        .u(dm.lk)
        .u(bias.is_some() as usize)
        .f(scale);
    let di = be.alloc(op, &[dm.b * dm.h, dm.lq])?;
    let dq = be.alloc(op, q.shape())?;
    let kern =
        Kernel::new("attention", SRC, "bwd_dq", &[R, R, R, R, R, R, R, W, W]).defs(defs(dm.d));
    let g = [dm.lq.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bb, &o, dy, &lse, &di, &dq], g)?;
    let dk = be.alloc(op, k.shape())?;
    let dv = be.alloc(op, v.shape())?;
    let kern =
        Kernel::new("attention", SRC, "bwd_dkdv", &[R, R, R, R, R, R, R, W, W]).defs(defs(dm.d));
    let g = [dm.lk.div_ceil(64) as u32, (dm.b * dm.h) as u32, 1];
    be.dispatch(&kern, &p, &[q, k, v, bb, dy, &lse, &di, &dk, &dv], g)?;
    Ok((dq, dk, dv))
}
