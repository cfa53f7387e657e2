//! WGSL dispatch of `kernels/conv3d.wgsl`: direct 3D convolution (K3P1, K2S2), input and
//! weight gradients, factor-2 pixel shuffle / unshuffle.

use crate::backend::{Conv3dKind, TensorInfo};
use crate::gpu::{f16_const, Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/conv3d.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

fn kdefs(kind: Conv3dKind, w: Option<&GpuTensor>, b: Option<&GpuTensor>) -> String {
    let (k, s, p) = match kind {
        Conv3dKind::K3P1 => (3, 1, 1),
        Conv3dKind::K2S2 => (2, 2, 0),
    };
    format!("const K: i32 = {k};\nconst S: i32 = {s};\nconst PAD: i32 = {p};\n")
        + &f16_const("W_F16", w)
        + &f16_const("B_F16", b)
}

/// `[B, C, D, H, W]` and the output spatial dims of `kind`.
fn dims(op: &str, kind: Conv3dKind, s: &[usize]) -> Result<[usize; 8]> {
    if s.len() != 5 {
        return Err(Error::shape(
            op,
            format!("input {s:?} must be [B, C, D, H, W]"),
        ));
    }
    let (d, h, w) = (s[2], s[3], s[4]);
    let (od, oh, ow) = match kind {
        Conv3dKind::K3P1 => (d, h, w),
        Conv3dKind::K2S2 => {
            if d % 2 != 0 || h % 2 != 0 || w % 2 != 0 {
                return Err(Error::shape(
                    op,
                    format!("input {s:?}: K2S2 needs even D, H, W"),
                ));
            }
            (d / 2, h / 2, w / 2)
        }
    };
    Ok([s[0], s[1], d, h, w, od, oh, ow])
}

fn params(x: &[usize; 8], co: usize, has_bias: bool, n: usize) -> Params {
    Params::new()
        .u(x[0])
        .u(x[1])
        .u(co)
        .u(x[2])
        .u(x[3])
        .u(x[4])
        .u(x[5])
        .u(x[6])
        .u(x[7])
        .u(has_bias as usize)
        .u(n)
}

fn check_w(op: &str, kind: Conv3dKind, w: &GpuTensor, ci: usize) -> Result<usize> {
    let k = kind.kernel();
    let ws = w.shape();
    if ws.len() != 5 || ws[1] != ci || ws[2] != k || ws[3] != k || ws[4] != k {
        return Err(Error::shape(
            op,
            format!("w {ws:?} must be [Co, {ci}, {k}, {k}, {k}]"),
        ));
    }
    Ok(ws[0])
}

pub fn conv3d(
    be: &GpuBackend,
    kind: Conv3dKind,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    let op = "conv3d";
    be.require_f32(op, &[("x", x)])?;
    let dm = dims(op, kind, x.shape())?;
    let co = check_w(op, kind, w, dm[1])?;
    if let Some(b) = b {
        if b.shape() != [co] {
            return Err(Error::shape(
                op,
                format!("b {:?} must be [{co}]", b.shape()),
            ));
        }
    }
    let os = [dm[0], co, dm[5], dm[6], dm[7]];
    let n: usize = os.iter().product();
    let y = be.alloc(op, &os)?;
    let d = be.dummy()?;
    let k = Kernel::new("conv3d", SRC, "fwd", &[R, R, R, W]).defs(kdefs(kind, Some(w), b));
    be.dispatch(
        &k,
        &params(&dm, co, b.is_some(), n),
        &[x, w, b.unwrap_or(&d), &y],
        be.groups256(n),
    )?;
    Ok(y)
}

pub fn conv3d_backward(
    be: &GpuBackend,
    kind: Conv3dKind,
    dy: &GpuTensor,
    w: &GpuTensor,
    in_shape: &[usize],
) -> Result<GpuTensor> {
    let op = "conv3d_backward";
    be.require_f32(op, &[("dy", dy)])?;
    let dm = dims(op, kind, in_shape)?;
    let co = check_w(op, kind, w, dm[1])?;
    let os = [dm[0], co, dm[5], dm[6], dm[7]];
    if dy.shape() != os {
        return Err(Error::shape(
            op,
            format!("dy {:?} must be {os:?} for input {in_shape:?}", dy.shape()),
        ));
    }
    let n: usize = in_shape.iter().product();
    let dx = be.alloc(op, in_shape)?;
    let k = Kernel::new("conv3d", SRC, "bwd_in", &[R, R, W]).defs(kdefs(kind, Some(w), None));
    be.dispatch(
        &k,
        &params(&dm, co, false, n),
        &[dy, w, &dx],
        be.groups256(n),
    )?;
    Ok(dx)
}

pub fn conv3d_backward_weight(
    be: &GpuBackend,
    kind: Conv3dKind,
    dy: &GpuTensor,
    x: &GpuTensor,
) -> Result<(GpuTensor, GpuTensor)> {
    let op = "conv3d_backward_weight";
    be.require_f32(op, &[("dy", dy), ("x", x)])?;
    let dm = dims(op, kind, x.shape())?;
    let ds = dy.shape();
    if ds.len() != 5 || ds[0] != dm[0] || ds[2..] != [dm[5], dm[6], dm[7]] {
        return Err(Error::shape(
            op,
            format!("dy {ds:?} does not fit input {:?}", x.shape()),
        ));
    }
    let co = ds[1];
    let k = kind.kernel();
    let ws = [co, dm[1], k, k, k];
    let nw: usize = ws.iter().product();
    let dw = be.alloc(op, &ws)?;
    let db = be.alloc(op, &[co])?;
    let kern = Kernel::new("conv3d", SRC, "bwd_w", &[R, R, W]).defs(kdefs(kind, None, None));
    be.dispatch(
        &kern,
        &params(&dm, co, false, nw),
        &[dy, x, &dw],
        be.groups(nw),
    )?;
    let kern = Kernel::new("conv3d", SRC, "bwd_b", &[R, W]).defs(kdefs(kind, None, None));
    be.dispatch(
        &kern,
        &params(&dm, co, false, co),
        &[dy, &db],
        be.groups(co),
    )?;
    Ok((dw, db))
}

fn shuffle(be: &GpuBackend, op: &str, x: &GpuTensor, dir: usize) -> Result<GpuTensor> {
    be.require_f32(op, &[("x", x)])?;
    let s = x.shape();
    if s.len() != 5 {
        return Err(Error::shape(op, format!("x {s:?} must be [B, C, D, H, W]")));
    }
    // small-side dims (C = channels / 8 on the small side)
    let (c, d, h, w, os) = if dir == 0 {
        if !s[1].is_multiple_of(8) {
            return Err(Error::shape(
                op,
                format!("x {s:?}: channels must be a multiple of 8"),
            ));
        }
        (
            s[1] / 8,
            s[2],
            s[3],
            s[4],
            vec![s[0], s[1] / 8, s[2] * 2, s[3] * 2, s[4] * 2],
        )
    } else {
        if !s[2].is_multiple_of(2) || !s[3].is_multiple_of(2) || !s[4].is_multiple_of(2) {
            return Err(Error::shape(op, format!("x {s:?}: D, H, W must be even")));
        }
        (
            s[1],
            s[2] / 2,
            s[3] / 2,
            s[4] / 2,
            vec![s[0], s[1] * 8, s[2] / 2, s[3] / 2, s[4] / 2],
        )
    };
    let n = x.numel();
    let y = be.alloc(op, &os)?;
    let k =
        Kernel::new("conv3d", SRC, "shuffle", &[R, W]).defs(kdefs(Conv3dKind::K3P1, None, None));
    be.dispatch(
        &k,
        &Params::new().u(n).u(c).u(d).u(h).u(w).u(dir),
        &[x, &y],
        be.groups256(n),
    )?;
    Ok(y)
}

/// `[B, 8C, D, H, W] → [B, C, 2D, 2H, 2W]`.
pub fn pixel_shuffle3d(be: &GpuBackend, x: &GpuTensor) -> Result<GpuTensor> {
    shuffle(be, "pixel_shuffle3d", x, 0)
}

/// `[B, C, 2D, 2H, 2W] → [B, 8C, D, H, W]`.
pub fn pixel_unshuffle3d(be: &GpuBackend, x: &GpuTensor) -> Result<GpuTensor> {
    shuffle(be, "pixel_unshuffle3d", x, 1)
}
