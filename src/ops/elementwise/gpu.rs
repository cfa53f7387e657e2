//! WGSL dispatch of `kernels/elementwise.wgsl`: add (suffix broadcast), axpby, mul, scale,
//! activations and derivatives, modulate / gated residual and their gradients, dot.

use crate::backend::{Act, TensorInfo};
use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

/// The family's source behind the shared activation functions (`kernels/activation.wgsl`).
pub const SRC: &str = concat!(
    include_str!("../../../kernels/activation.wgsl"),
    include_str!("../../../kernels/elementwise.wgsl")
);
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

pub(crate) fn act_code(a: Act) -> usize {
    match a {
        Act::Silu => 0,
        Act::GeluTanh => 1,
        Act::GeluErf => 2,
        Act::Sigmoid => 3,
    }
}

fn binary(
    be: &GpuBackend,
    op: &str,
    code: usize,
    a: &GpuTensor,
    b: &GpuTensor,
    al: f32,
    bt: f32,
) -> Result<GpuTensor> {
    be.require_f32(op, &[("a", a), ("b", b)])?;
    let n = a.numel();
    let y = be.alloc(op, a.shape())?;
    let k = Kernel::new("elementwise", SRC, "binary", &[R, R, W]);
    let p = Params::new().u(n).u(b.numel().max(1)).u(code).f(al).f(bt);
    be.dispatch(&k, &p, &[a, b, &y], be.groups256(n))?;
    Ok(y)
}

/// `a + b`, b's shape equal to a's or a suffix of it.
pub fn add(be: &GpuBackend, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
    let (sa, sb) = (a.shape(), b.shape());
    if sb.len() > sa.len() || sa[sa.len() - sb.len()..] != *sb {
        return Err(Error::shape(
            "add",
            format!("b {sb:?} is not a suffix of a {sa:?}"),
        ));
    }
    if b.numel() == 0 && a.numel() != 0 {
        return Err(Error::shape(
            "add",
            format!("b {sb:?} is empty, a {sa:?} is not"),
        ));
    }
    binary(be, "add", 0, a, b, 1.0, 1.0)
}

fn same(op: &str, a: &GpuTensor, b: &GpuTensor) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(Error::shape(
            op,
            format!("a {:?} vs b {:?}", a.shape(), b.shape()),
        ));
    }
    Ok(())
}

/// `α·a + β·b`.
pub fn axpby(
    be: &GpuBackend,
    alpha: f32,
    a: &GpuTensor,
    beta: f32,
    b: &GpuTensor,
) -> Result<GpuTensor> {
    same("axpby", a, b)?;
    binary(be, "axpby", 1, a, b, alpha, beta)
}

/// `a ⊙ b`.
pub fn mul(be: &GpuBackend, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
    same("mul", a, b)?;
    binary(be, "mul", 2, a, b, 1.0, 1.0)
}

/// `s·x`.
pub fn scale(be: &GpuBackend, x: &GpuTensor, s: f32) -> Result<GpuTensor> {
    be.require_f32("scale", &[("x", x)])?;
    let n = x.numel();
    let y = be.alloc("scale", x.shape())?;
    let k = Kernel::new("elementwise", SRC, "scale", &[R, W]);
    be.dispatch(&k, &Params::new().u(n).f(s), &[x, &y], be.groups256(n))?;
    Ok(y)
}

pub fn act(be: &GpuBackend, a: Act, x: &GpuTensor) -> Result<GpuTensor> {
    be.require_f32("act", &[("x", x)])?;
    let n = x.numel();
    let y = be.alloc("act", x.shape())?;
    let k = Kernel::new("elementwise", SRC, "act", &[R, W]);
    be.dispatch(
        &k,
        &Params::new().u(n).u(act_code(a)),
        &[x, &y],
        be.groups256(n),
    )?;
    Ok(y)
}

/// `dy ⊙ act'(x)`.
pub fn act_backward(be: &GpuBackend, a: Act, x: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
    same("act_backward", x, dy)?;
    be.require_f32("act_backward", &[("x", x), ("dy", dy)])?;
    let n = x.numel();
    let y = be.alloc("act_backward", x.shape())?;
    let k = Kernel::new("elementwise", SRC, "act_backward", &[R, R, W]);
    be.dispatch(
        &k,
        &Params::new().u(n).u(act_code(a)),
        &[x, dy, &y],
        be.groups256(n),
    )?;
    Ok(y)
}

/// Check `x [B, L, C]` against per-batch `[B, C]` tensors; returns (B, L, C).
fn blc(op: &str, x: &GpuTensor, per_b: &[(&str, &GpuTensor)]) -> Result<(usize, usize, usize)> {
    let s = x.shape();
    if s.len() != 3 {
        return Err(Error::shape(op, format!("x {s:?} must be [B, L, C]")));
    }
    for (name, t) in per_b {
        if t.shape() != [s[0], s[2]] {
            return Err(Error::shape(
                op,
                format!(
                    "{name} {:?} must be [B, C] = [{}, {}] for x {s:?}",
                    t.shape(),
                    s[0],
                    s[2]
                ),
            ));
        }
    }
    Ok((s[0], s[1], s[2]))
}

fn bcast(
    be: &GpuBackend,
    op: &str,
    mode: usize,
    x: &GpuTensor,
    s: &GpuTensor,
    t: &GpuTensor,
) -> Result<GpuTensor> {
    be.require_f32(op, &[("x", x), ("s", s), ("t", t)])?;
    let sh = x.shape();
    let n = x.numel();
    let y = be.alloc(op, sh)?;
    let k = Kernel::new("elementwise", SRC, "bcast", &[R, R, R, W]);
    let p = Params::new().u(n).u(sh[1] * sh[2]).u(sh[2]).u(mode);
    be.dispatch(&k, &p, &[x, s, t, &y], be.groups256(n))?;
    Ok(y)
}

/// `x·(1 + scale) + shift`.
pub fn modulate(
    be: &GpuBackend,
    x: &GpuTensor,
    shift: &GpuTensor,
    scale: &GpuTensor,
) -> Result<GpuTensor> {
    blc("modulate", x, &[("shift", shift), ("scale", scale)])?;
    bcast(be, "modulate", 0, x, scale, shift)
}

/// `dy·(1 + scale)`.
pub fn modulate_backward(be: &GpuBackend, dy: &GpuTensor, scale: &GpuTensor) -> Result<GpuTensor> {
    blc("modulate_backward", dy, &[("scale", scale)])?;
    bcast(be, "modulate_backward", 1, dy, scale, scale)
}

/// `x + gate ⊙ h`.
pub fn gated_residual(
    be: &GpuBackend,
    x: &GpuTensor,
    gate: &GpuTensor,
    h: &GpuTensor,
) -> Result<GpuTensor> {
    blc("gated_residual", x, &[("gate", gate)])?;
    same("gated_residual", x, h)?;
    bcast(be, "gated_residual", 2, x, gate, h)
}

/// `gate ⊙ dy`.
pub fn gate_backward(be: &GpuBackend, dy: &GpuTensor, gate: &GpuTensor) -> Result<GpuTensor> {
    blc("gate_backward", dy, &[("gate", gate)])?;
    bcast(be, "gate_backward", 3, dy, gate, gate)
}

/// `Σ a ⊙ b`: per-workgroup partial sums on the GPU, the final sum (in f64) on the host.
pub fn dot(be: &GpuBackend, a: &GpuTensor, b: &GpuTensor) -> Result<f32> {
    same("dot", a, b)?;
    be.require_f32("dot", &[("a", a), ("b", b)])?;
    let n = a.numel();
    let g = n.div_ceil(256).clamp(1, 256);
    let part = be.alloc("dot", &[g])?;
    let k = Kernel::new("elementwise", SRC, "dot", &[R, R, W]);
    be.dispatch(&k, &Params::new().u(n), &[a, b, &part], [g as u32, 1, 1])?;
    let v = be.download_f32(&part)?;
    Ok(v.iter().map(|&x| x as f64).sum::<f64>() as f32)
}
