//! WGSL dispatch of `kernels/norms.wgsl`: LayerNorm (+ input / weight gradients), channel
//! LayerNorm of `[B, C, D, H, W]` volumes (+ gradients), per-head L2 norm (+ gradient).

use crate::backend::TensorInfo;
use crate::gpu::{f16_const, Access, GpuBackend, GpuTensor, Kernel, MatmulPath, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/norms.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

fn defs(w: Option<&GpuTensor>, b: Option<&GpuTensor>) -> String {
    f16_const("W_F16", w) + &f16_const("B_F16", b)
}

/// The LayerNorm row kernel `entry` (`ln_fwd` / `ln_bwd`) with its row reduction: on the
/// subgroup path (llvmpipe-like adapters, fixed subgroup size) one subgroup per row summing
/// with `subgroupAdd` (no workgroup barriers); else 64 invocations summing with `wg_sum`.
fn ln_kernel(be: &GpuBackend, entry: &'static str, defs: String) -> Kernel<'static> {
    let red = match (be.matmul_path(), be.ctx.fixed_subgroup_size()) {
        (MatmulPath::Subgroup, Some(sg)) => format!(
            "const LN_WG: u32 = {sg}u;\nfn row_sum(lid: u32, v: f32) -> f32 {{ return subgroupAdd(v); }}\n"
        ),
        _ => "const LN_WG: u32 = 64u;\nfn row_sum(lid: u32, v: f32) -> f32 { return wg_sum(lid, v); }\n"
            .to_string(),
    };
    Kernel::new("norms", SRC, entry, &[R, R, R, W]).defs(red + &defs)
}

fn check_vec(op: &str, name: &str, t: Option<&GpuTensor>, c: usize, x: &[usize]) -> Result<()> {
    if let Some(t) = t {
        if t.shape() != [c] {
            return Err(Error::shape(
                op,
                format!("{name} {:?} must be [{c}] for x {x:?}", t.shape()),
            ));
        }
    }
    Ok(())
}

fn rows_c(op: &str, x: &GpuTensor) -> Result<(usize, usize)> {
    let s = x.shape();
    match s.last() {
        Some(&c) if c > 0 => Ok((x.numel() / c, c)),
        _ => Err(Error::shape(
            op,
            format!("x {s:?} needs a non-empty last dim"),
        )),
    }
}

pub fn layer_norm(
    be: &GpuBackend,
    x: &GpuTensor,
    w: Option<&GpuTensor>,
    b: Option<&GpuTensor>,
    eps: f32,
) -> Result<GpuTensor> {
    let op = "layer_norm";
    be.require_f32(op, &[("x", x)])?;
    let (rows, c) = rows_c(op, x)?;
    check_vec(op, "w", w, c, x.shape())?;
    check_vec(op, "b", b, c, x.shape())?;
    let d = be.dummy()?;
    let y = be.alloc(op, x.shape())?;
    let k = ln_kernel(be, "ln_fwd", defs(w, b));
    let p = Params::new()
        .u(rows)
        .u(c)
        .f(eps)
        .u(w.is_some() as usize)
        .u(b.is_some() as usize);
    // profiler cost: mean, variance, normalise, affine ≈ 8 FLOPs per element; x read, y written
    let e = (rows * c) as f64;
    be.dispatch_cost(
        &k,
        &p,
        &[x, w.unwrap_or(&d), b.unwrap_or(&d), &y],
        be.groups(rows),
        8.0 * e,
        8.0 * e + 8.0 * c as f64,
    )?;
    Ok(y)
}

pub fn layer_norm_backward(
    be: &GpuBackend,
    x: &GpuTensor,
    w: Option<&GpuTensor>,
    dy: &GpuTensor,
    eps: f32,
) -> Result<GpuTensor> {
    let op = "layer_norm_backward";
    be.require_f32(op, &[("x", x), ("dy", dy)])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(
            op,
            format!("x {:?} vs dy {:?}", x.shape(), dy.shape()),
        ));
    }
    let (rows, c) = rows_c(op, x)?;
    check_vec(op, "w", w, c, x.shape())?;
    let d = be.dummy()?;
    let dx = be.alloc(op, x.shape())?;
    let k = ln_kernel(be, "ln_bwd", defs(w, None));
    let p = Params::new().u(rows).u(c).f(eps).u(w.is_some() as usize);
    be.dispatch(&k, &p, &[x, w.unwrap_or(&d), dy, &dx], be.groups(rows))?;
    Ok(dx)
}

pub fn layer_norm_backward_weight(
    be: &GpuBackend,
    x: &GpuTensor,
    dy: &GpuTensor,
    eps: f32,
) -> Result<(GpuTensor, GpuTensor)> {
    let op = "layer_norm_backward_weight";
    be.require_f32(op, &[("x", x), ("dy", dy)])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(
            op,
            format!("x {:?} vs dy {:?}", x.shape(), dy.shape()),
        ));
    }
    let (rows, c) = rows_c(op, x)?;
    let st = be.alloc(op, &[rows, 2])?;
    let k = Kernel::new("norms", SRC, "ln_stats", &[R, W]).defs(defs(None, None));
    be.dispatch(
        &k,
        &Params::new().u(rows).u(c).f(eps),
        &[x, &st],
        be.groups(rows),
    )?;
    let dw = be.alloc(op, &[c])?;
    let db = be.alloc(op, &[c])?;
    let k = Kernel::new("norms", SRC, "ln_bwd_w", &[R, R, R, W, W]).defs(defs(None, None));
    be.dispatch(
        &k,
        &Params::new().u(rows).u(c),
        &[x, dy, &st, &dw, &db],
        be.groups256(c),
    )?;
    Ok((dw, db))
}

/// `(B·S, C, S)` of a `[B, C, D, H, W]` volume (any rank ≥ 2: `[B, C, ...]`).
fn vol(op: &str, x: &GpuTensor) -> Result<(usize, usize, usize)> {
    let s = x.shape();
    if s.len() < 2 || s[1] == 0 {
        return Err(Error::shape(op, format!("x {s:?} must be [B, C, D, H, W]")));
    }
    let sp: usize = s[2..].iter().product();
    Ok((s[0] * sp, s[1], sp))
}

pub fn channel_layer_norm(
    be: &GpuBackend,
    x: &GpuTensor,
    w: &GpuTensor,
    b: &GpuTensor,
    eps: f32,
) -> Result<GpuTensor> {
    let op = "channel_layer_norm";
    be.require_f32(op, &[("x", x)])?;
    let (n, c, s) = vol(op, x)?;
    check_vec(op, "w", Some(w), c, x.shape())?;
    check_vec(op, "b", Some(b), c, x.shape())?;
    let y = be.alloc(op, x.shape())?;
    let k = Kernel::new("norms", SRC, "cln_fwd", &[R, R, R, W]).defs(defs(Some(w), Some(b)));
    // profiler cost as layer_norm: ≈ 8 FLOPs per element
    let e = (n * c) as f64;
    be.dispatch_cost(
        &k,
        &Params::new().u(n).u(c).u(s).f(eps),
        &[x, w, b, &y],
        be.groups256(n),
        8.0 * e,
        8.0 * e + 8.0 * c as f64,
    )?;
    Ok(y)
}

pub fn channel_layer_norm_backward(
    be: &GpuBackend,
    x: &GpuTensor,
    w: &GpuTensor,
    dy: &GpuTensor,
    eps: f32,
) -> Result<GpuTensor> {
    let op = "channel_layer_norm_backward";
    be.require_f32(op, &[("x", x), ("dy", dy)])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(
            op,
            format!("x {:?} vs dy {:?}", x.shape(), dy.shape()),
        ));
    }
    let (n, c, s) = vol(op, x)?;
    check_vec(op, "w", Some(w), c, x.shape())?;
    let dx = be.alloc(op, x.shape())?;
    let k = Kernel::new("norms", SRC, "cln_bwd", &[R, R, R, W]).defs(defs(Some(w), None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(c).u(s).f(eps),
        &[x, w, dy, &dx],
        be.groups256(n),
    )?;
    Ok(dx)
}

pub fn channel_layer_norm_backward_weight(
    be: &GpuBackend,
    x: &GpuTensor,
    dy: &GpuTensor,
    eps: f32,
) -> Result<(GpuTensor, GpuTensor)> {
    let op = "channel_layer_norm_backward_weight";
    be.require_f32(op, &[("x", x), ("dy", dy)])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(
            op,
            format!("x {:?} vs dy {:?}", x.shape(), dy.shape()),
        ));
    }
    let (n, c, s) = vol(op, x)?;
    let st = be.alloc(op, &[n, 2])?;
    let k = Kernel::new("norms", SRC, "cln_stats", &[R, W]).defs(defs(None, None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(c).u(s).f(eps),
        &[x, &st],
        be.groups256(n),
    )?;
    let dw = be.alloc(op, &[c])?;
    let db = be.alloc(op, &[c])?;
    let k = Kernel::new("norms", SRC, "cln_bwd_w", &[R, R, R, W, W]).defs(defs(None, None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(c).u(s),
        &[x, dy, &st, &dw, &db],
        be.groups(c),
    )?;
    Ok((dw, db))
}

fn heads(op: &str, x: &GpuTensor, gamma: &GpuTensor) -> Result<(usize, usize, usize)> {
    let gs = gamma.shape();
    let xs = x.shape();
    if gs.len() != 2 || gs[1] == 0 || xs.last() != Some(&(gs[0] * gs[1])) {
        return Err(Error::shape(
            op,
            format!("gamma {gs:?} must be [H, D] with H·D = last dim of x {xs:?}"),
        ));
    }
    Ok((x.numel() / gs[1], gs[1], gs[0] * gs[1]))
}

pub fn head_l2_norm(be: &GpuBackend, x: &GpuTensor, gamma: &GpuTensor) -> Result<GpuTensor> {
    let op = "head_l2_norm";
    be.require_f32(op, &[("x", x)])?;
    let (n, d, hd) = heads(op, x, gamma)?;
    let y = be.alloc(op, x.shape())?;
    let k = Kernel::new("norms", SRC, "hl2_fwd", &[R, R, W]).defs(defs(Some(gamma), None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(d).u(hd),
        &[x, gamma, &y],
        be.groups256(n),
    )?;
    Ok(y)
}

pub fn head_l2_norm_backward(
    be: &GpuBackend,
    x: &GpuTensor,
    gamma: &GpuTensor,
    dy: &GpuTensor,
) -> Result<GpuTensor> {
    let op = "head_l2_norm_backward";
    be.require_f32(op, &[("x", x), ("dy", dy)])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(
            op,
            format!("x {:?} vs dy {:?}", x.shape(), dy.shape()),
        ));
    }
    let (n, d, hd) = heads(op, x, gamma)?;
    let dx = be.alloc(op, x.shape())?;
    let k = Kernel::new("norms", SRC, "hl2_bwd", &[R, R, R, W]).defs(defs(Some(gamma), None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(d).u(hd),
        &[x, gamma, dy, &dx],
        be.groups256(n),
    )?;
    Ok(dx)
}
