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
    if kind == Conv3dKind::K3P1 && n > 0 && k3_subgroup(be, x, w, b, &y, &dm, co, false)? {
        return Ok(y);
    }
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
    if kind == Conv3dKind::K3P1 && n > 0 {
        // dx = K3P1 conv of dy with channels swapped and taps flipped
        let dmb = [dm[0], co, dm[2], dm[3], dm[4], dm[2], dm[3], dm[4]];
        if k3_subgroup(be, dy, w, None, &dx, &dmb, dm[1], true)? {
            return Ok(dx);
        }
    }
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

/// Generated subgroup kernel for a 3×3×3, padding 1 convolution (llvmpipe-like adapters): one
/// subgroup computes RM output channels × SG·CN consecutive x positions of one (z, y) row; for
/// each input channel the lanes load the RM rows' 27 tap weights and `subgroupBroadcast` them,
/// each lane gathers its positions' 27 shifted inputs, so every gathered input feeds RM FMAs.
/// Weight (out row r, in channel c, tap t) is `w[(r·wr + c·wc)·27 + t]` (`flip`: tap 26 − t),
/// so the input gradient runs the same kernel with wr = 1, wc = Ci and flipped taps.
fn k3_source(sg: usize, rm: usize, cn: usize, w_f16: bool, flip: bool) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let mut l = |t: String| {
        s.push_str(&t);
        s.push('\n');
    };
    l("struct P { b: u32, ci: u32, co: u32, d: u32, h: u32, w: u32, has_bias: u32, wr: u32, wc: u32, tiles_x: u32, tiles_c: u32 }".into());
    l("@group(0) @binding(0) var<uniform> p: P;".into());
    l("@group(0) @binding(1) var<storage, read> x: array<f32>;".into());
    l("@group(0) @binding(2) var<storage, read> wt: array<u32>;".into());
    l("@group(0) @binding(3) var<storage, read> bias: array<u32>;".into());
    l("@group(0) @binding(4) var<storage, read_write> y: array<f32>;".into());
    let ld = |f16: bool, name: &str, buf: &str| {
        if f16 {
            format!("fn {name}(i: u32) -> f32 {{ let v = unpack2x16float({buf}[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); }}")
        } else {
            format!("fn {name}(i: u32) -> f32 {{ return bitcast<f32>({buf}[i]); }}")
        }
    };
    l(ld(w_f16, "ldw", "wt"));
    l("fn ldb(i: u32) -> f32 { if (B_F16) { let v = unpack2x16float(bias[i >> 1u]); return select(v.x, v.y, (i & 1u) == 1u); } return bitcast<f32>(bias[i]); }".into());
    l(format!("@compute @workgroup_size({sg})"));
    l("fn k3(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {".into());
    l("  let g = wid.x + wid.y * nwg.x;".into());
    l("  let tx = g % p.tiles_x; var t = g / p.tiles_x;".into());
    l("  let yy = t % p.h; t /= p.h; let zz = t % p.d; t /= p.d;".into());
    l("  let c0 = (t % p.tiles_c) * RMu; let bi = t / p.tiles_c;".replace("RM", &rm.to_string()));
    l("  if (bi >= p.b) { return; }".into());
    l("  let hw = p.h * p.w;".into());
    for c in 0..cn {
        l(format!(
            "  let xp{c} = tx * {}u + {}u + lane;",
            sg * cn,
            c * sg
        ));
    }
    for r in 0..rm {
        for c in 0..cn {
            l(format!("  var a{r}_{c} = 0.0;"));
        }
    }
    let nch = 27usize.div_ceil(sg);
    l("  for (var ci = 0u; ci < p.ci; ci++) {".into());
    l("    let xb = (bi * p.ci + ci) * p.d * hw;".into());
    for r in 0..rm {
        l(format!(
            "    let wr{r} = (min(c0 + {r}u, p.co - 1u) * p.wr + ci * p.wc) * 27u;"
        ));
        for q in 0..nch {
            let tap = format!("min(lane + {}u, 26u)", q * sg);
            let tap = if flip { format!("(26u - {tap})") } else { tap };
            l(format!(
                "    let wl{r}_{q} = select(0.0, ldw(wr{r} + {tap}), lane + {}u < 27u);",
                q * sg
            ));
        }
    }
    for dz in 0..3 {
        l(format!("    let iz{dz} = i32(zz) + {};", dz as i32 - 1));
        for dy in 0..3 {
            l(format!("    let iy{dz}{dy} = i32(yy) + {};", dy as i32 - 1));
            l(format!("    let ok{dz}{dy} = iz{dz} >= 0 && iz{dz} < i32(p.d) && iy{dz}{dy} >= 0 && iy{dz}{dy} < i32(p.h);"));
            l(format!("    let rb{dz}{dy} = xb + u32(clamp(iz{dz}, 0, i32(p.d) - 1)) * hw + u32(clamp(iy{dz}{dy}, 0, i32(p.h) - 1)) * p.w;"));
            for dx in 0..3 {
                let tap = (dz * 3 + dy) * 3 + dx;
                for c in 0..cn {
                    l(format!(
                        "    let ix{tap}_{c} = i32(xp{c}) + {};",
                        dx as i32 - 1
                    ));
                    l(format!("    let xv{tap}_{c} = select(0.0, x[rb{dz}{dy} + u32(clamp(ix{tap}_{c}, 0, i32(p.w) - 1))], ok{dz}{dy} && ix{tap}_{c} >= 0 && ix{tap}_{c} < i32(p.w));"));
                }
                for r in 0..rm {
                    l(format!(
                        "    let b{r}_{tap} = subgroupBroadcast(wl{r}_{}, {}u);",
                        tap / sg,
                        tap % sg
                    ));
                    for c in 0..cn {
                        l(format!(
                            "    a{r}_{c} = fma(b{r}_{tap}, xv{tap}_{c}, a{r}_{c});"
                        ));
                    }
                }
            }
        }
    }
    l("  }".into());
    for r in 0..rm {
        l(format!("  if (c0 + {r}u < p.co) {{"));
        l(format!(
            "    var bb = 0.0; if (p.has_bias != 0u) {{ bb = ldb(c0 + {r}u); }}"
        ));
        for c in 0..cn {
            l(format!("    if (xp{c} < p.w) {{ y[((bi * p.co + c0 + {r}u) * p.d + zz) * hw + yy * p.w + xp{c}] = a{r}_{c} + bb; }}"));
        }
        l("  }".into());
    }
    l("}".into());
    let _ = write!(s, "");
    s
}

/// Runs [`k3_source`] if the subgroup path applies (`CONTACTGEN_CONV=direct` turns it off): `x [B, ci, D, H, W]` → `y [B, co, D, H, W]`.
#[allow(clippy::too_many_arguments)]
fn k3_subgroup(
    be: &GpuBackend,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    y: &GpuTensor,
    dm: &[usize; 8],
    co: usize,
    flip: bool,
) -> Result<bool> {
    if be.matmul_path() != crate::gpu::MatmulPath::Subgroup
        || std::env::var("CONTACTGEN_CONV").is_ok_and(|s| s == "direct")
    {
        return Ok(false);
    }
    let Some(sg) = be.ctx.fixed_subgroup_size() else {
        return Ok(false);
    };
    let sg = sg as usize;
    let (bn, ci, d, h, wd) = (dm[0], dm[1], dm[2], dm[3], dm[4]);
    let rm = if co <= 8 { 8 } else { 16 };
    let cn = if wd >= 2 * sg { 2 } else { 1 };
    let f16 = w.dtype == crate::backend::DType::F16;
    let tag = format!("// sg{sg} rm{rm} cn{cn} flip {flip} w_f16 {f16}\n");
    let src = be.generated(&format!("conv3d k3 {tag}"), || {
        k3_source(sg, rm, cn, f16, flip)
    });
    let kern = Kernel::new("conv3d", &src, "k3", &[R, R, R, W])
        .defs(tag + &f16_const("B_F16", b))
        .section(None);
    let tiles_x = wd.div_ceil(sg * cn);
    let tiles_c = co.div_ceil(rm);
    let (wr, wc) = if flip { (1, co) } else { (ci, 1) };
    let p = Params::new()
        .u(bn)
        .u(ci)
        .u(co)
        .u(d)
        .u(h)
        .u(wd)
        .u(b.is_some() as usize)
        .u(wr)
        .u(wc)
        .u(tiles_x)
        .u(tiles_c);
    let dd = be.dummy()?;
    let groups = tiles_x * h * d * tiles_c * bn;
    be.dispatch(&kern, &p, &[x, w, b.unwrap_or(&dd), y], be.groups(groups))?;
    Ok(true)
}
