//! WGSL dispatch of `kernels/sparse.wgsl`: the neighbour-table submanifold 3³ conv (tiled
//! gather-GEMM, forward and input gradient), row gather / unpool, segment pooling, per-sample
//! GroupNorm (statistics pass + apply pass) and variable-length segment attention. Shapes are
//! checked with the same helpers as the CPU reference ([`super`]); the maths and index
//! conventions are documented there and in the WGSL file.

use super::{conv_backward_shapes, conv_shapes, len1, rows_cols};
use crate::backend::{Pooling, TensorInfo};
use crate::gpu::{f16_const, Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/sparse.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

/// Largest head dim of [`segment_attention`] (its per-invocation accumulators).
pub const MAX_HEAD_DIM: usize = 128;

fn wdefs(w: Option<&GpuTensor>, b: Option<&GpuTensor>) -> String {
    f16_const("W_F16", w) + &f16_const("B_F16", b)
}

/// The tiled gather-GEMM of the `conv` entry: `y [n, o]` from `x [n, j]` (see the WGSL).
#[allow(clippy::too_many_arguments)]
fn gather_gemm(
    be: &GpuBackend,
    op: &str,
    x: &GpuTensor,
    nbr: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    (n, j, o): (usize, usize, usize),
    (s_out, s_k, s_in, flip): (usize, usize, usize, bool),
) -> Result<GpuTensor> {
    let y = be.alloc(op, &[n, o])?;
    if n == 0 || o == 0 {
        return Ok(y);
    }
    let d = be.dummy()?;
    let tiles_o = o.div_ceil(64);
    let p = Params::new()
        .u(n)
        .u(j)
        .u(o)
        .u(s_out)
        .u(s_k)
        .u(s_in)
        .u(flip as usize)
        .u(b.is_some() as usize)
        .u(tiles_o);
    let k = Kernel::new("sparse", SRC, "conv", &[R, R, R, R, W]).defs(wdefs(Some(w), b));
    // profiler cost: at most 27 neighbours × j × o FMAs per row
    let flops = 2.0 * 27.0 * (n * j * o) as f64;
    let bytes = 4.0 * (27 * n * j + n * o + 27 * n) as f64;
    be.dispatch_cost(
        &k,
        &p,
        &[x, nbr, w, b.unwrap_or(&d), &y],
        be.groups(tiles_o * n.div_ceil(64)),
        flops,
        bytes,
    )?;
    Ok(y)
}

/// Submanifold 3³ conv: `x [N, Ci]`, `w [Co, 3, 3, 3, Ci]`, `b [Co]`, `nbr [N, 27]` → `[N, Co]`.
pub fn subm_conv3(
    be: &GpuBackend,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    nbr: &GpuTensor,
) -> Result<GpuTensor> {
    let op = "subm_conv3";
    be.require_f32(op, &[("x", x), ("neighbours", nbr)])?;
    let (n, ci, co) = conv_shapes(op, x.shape(), w.shape(), b.map(|b| b.shape()), nbr.shape())?;
    gather_gemm(be, op, x, nbr, w, b, (n, ci, co), (27 * ci, ci, 1, false))
}

/// Input gradient of [`subm_conv3`]: `dy [N, Co]` → `[N, Ci]` (the same gather-GEMM over the
/// transposed table `nbr[q, 26 − k]`, weight read as `[Ci, 27, Co]` with flipped taps).
pub fn subm_conv3_backward(
    be: &GpuBackend,
    dy: &GpuTensor,
    w: &GpuTensor,
    nbr: &GpuTensor,
) -> Result<GpuTensor> {
    let op = "subm_conv3_backward";
    be.require_f32(op, &[("dy", dy), ("neighbours", nbr)])?;
    let (n, ci, co) = conv_backward_shapes(op, dy.shape(), w.shape(), nbr.shape())?;
    gather_gemm(
        be,
        op,
        dy,
        nbr,
        w,
        None,
        (n, co, ci),
        (1, ci, 27 * ci, true),
    )
}

/// The `gather` entry: `y[r] = x[idx[r]]` (× 1/(count + 1) with `mean`, counts from `off`).
fn gather_impl(
    be: &GpuBackend,
    op: &str,
    x: &GpuTensor,
    idx: &GpuTensor,
    off: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    be.require_f32(op, &[("x", x), ("index", idx)])?;
    let (m, c) = rows_cols(op, "x", x.shape())?;
    let r = len1(op, "index", idx.shape())?;
    let y = be.alloc(op, &[r, c])?;
    let n = r * c;
    if n == 0 {
        return Ok(y);
    }
    let d = be.dummy()?;
    let k = Kernel::new("sparse", SRC, "gather", &[R, R, R, W]);
    be.dispatch(
        &k,
        &Params::new().u(r).u(c).u(m).u(off.is_some() as usize),
        &[x, idx, off.unwrap_or(&d), &y],
        be.groups256(n),
    )?;
    Ok(y)
}

/// `x [M, C]`, `idx [R]` → `[R, C]`, `y[r] = x[idx[r]]` (zeros where −1).
pub fn gather_rows(be: &GpuBackend, x: &GpuTensor, idx: &GpuTensor) -> Result<GpuTensor> {
    gather_impl(be, "gather_rows", x, idx, None)
}

fn check_pool(op: &str, pool: &Pooling<GpuTensor>) -> Result<()> {
    if pool.parent.shape() != [pool.fine]
        || pool.members.shape() != [pool.fine]
        || pool.offsets.shape() != [pool.coarse + 1]
    {
        return Err(Error::shape(
            op,
            format!(
                "pooling tensors parent {:?}, members {:?}, offsets {:?} do not match {} fine / {} coarse rows",
                pool.parent.shape(),
                pool.members.shape(),
                pool.offsets.shape(),
                pool.fine,
                pool.coarse
            ),
        ));
    }
    Ok(())
}

/// `x [N_fine, C]` → `[N_coarse, C]`: per coarse row the sum of its fine rows, with `mean`
/// divided by `count + 1`.
pub fn sparse_pool(
    be: &GpuBackend,
    x: &GpuTensor,
    pool: &Pooling<GpuTensor>,
    mean: bool,
) -> Result<GpuTensor> {
    let op = "sparse_pool";
    be.require_f32(op, &[("x", x)])?;
    check_pool(op, pool)?;
    let (nf, c) = rows_cols(op, "x", x.shape())?;
    if nf != pool.fine {
        return Err(Error::shape(
            op,
            format!("x {:?} must have {} fine rows", x.shape(), pool.fine),
        ));
    }
    let y = be.alloc(op, &[pool.coarse, c])?;
    let n = pool.coarse * c;
    if n == 0 {
        return Ok(y);
    }
    let k = Kernel::new("sparse", SRC, "pool", &[R, R, R, W]);
    be.dispatch(
        &k,
        &Params::new().u(pool.coarse).u(c).u(nf).u(mean as usize),
        &[x, &pool.offsets, &pool.members, &y],
        be.groups256(n),
    )?;
    Ok(y)
}

/// `y [N_coarse, C]` → `[N_fine, C]`: each fine row its parent's, with `mean` divided by the
/// parent's `count + 1`.
pub fn sparse_unpool(
    be: &GpuBackend,
    y: &GpuTensor,
    pool: &Pooling<GpuTensor>,
    mean: bool,
) -> Result<GpuTensor> {
    let op = "sparse_unpool";
    check_pool(op, pool)?;
    let (nc, _) = rows_cols(op, "y", y.shape())?;
    if nc != pool.coarse {
        return Err(Error::shape(
            op,
            format!("y {:?} must have {} coarse rows", y.shape(), pool.coarse),
        ));
    }
    gather_impl(be, op, y, &pool.parent, mean.then_some(&pool.offsets))
}

/// Per-sample GroupNorm: `x [N, C]`, `offsets [B + 1]` → `[N, C]`.
pub fn sparse_group_norm(
    be: &GpuBackend,
    x: &GpuTensor,
    offsets: &GpuTensor,
    groups: usize,
    w: Option<&GpuTensor>,
    b: Option<&GpuTensor>,
    eps: f32,
) -> Result<GpuTensor> {
    let op = "sparse_group_norm";
    be.require_f32(op, &[("x", x), ("offsets", offsets)])?;
    let (n, c) = rows_cols(op, "x", x.shape())?;
    let segs = len1(op, "offsets", offsets.shape())?.saturating_sub(1);
    if segs == 0 || groups == 0 || c == 0 || !c.is_multiple_of(groups) {
        return Err(Error::shape(
            op,
            format!(
                "x {:?} with offsets {:?}: needs ≥ 1 sample and C divisible into {groups} groups",
                x.shape(),
                offsets.shape()
            ),
        ));
    }
    for (name, t) in [("w", w), ("b", b)] {
        if let Some(t) = t {
            if t.shape() != [c] {
                return Err(Error::shape(
                    op,
                    format!("{name} {:?} must be [{c}]", t.shape()),
                ));
            }
        }
    }
    let y = be.alloc(op, &[n, c])?;
    if n == 0 {
        return Ok(y);
    }
    let stats = be.alloc(op, &[segs * groups, 2])?;
    let k = Kernel::new("sparse", SRC, "gn_stats", &[R, R, W]);
    be.dispatch(
        &k,
        &Params::new().u(segs).u(c).u(groups).f(eps),
        &[x, offsets, &stats],
        be.groups(segs * groups),
    )?;
    let d = be.dummy()?;
    let k = Kernel::new("sparse", SRC, "gn_apply", &[R, R, R, R, R, W]).defs(wdefs(w, b));
    be.dispatch(
        &k,
        &Params::new()
            .u(n)
            .u(c)
            .u(groups)
            .u(segs)
            .u(w.is_some() as usize)
            .u(b.is_some() as usize),
        &[x, offsets, &stats, w.unwrap_or(&d), b.unwrap_or(&d), &y],
        be.groups256(n * c),
    )?;
    Ok(y)
}

/// Segment attention: `q`, `k`, `v [N, H·D]`, `offsets [S + 1]` → `[N, H·D]`.
pub fn segment_attention(
    be: &GpuBackend,
    q: &GpuTensor,
    k: &GpuTensor,
    v: &GpuTensor,
    offsets: &GpuTensor,
    heads: usize,
    scale: f32,
) -> Result<GpuTensor> {
    let op = "segment_attention";
    be.require_f32(op, &[("q", q), ("k", k), ("v", v), ("offsets", offsets)])?;
    let (n, c) = rows_cols(op, "q", q.shape())?;
    if k.shape() != q.shape() || v.shape() != q.shape() {
        return Err(Error::shape(
            op,
            format!(
                "q {:?}, k {:?}, v {:?} must be the same [N, H·D]",
                q.shape(),
                k.shape(),
                v.shape()
            ),
        ));
    }
    if heads == 0 || c == 0 || !c.is_multiple_of(heads) {
        return Err(Error::shape(
            op,
            format!("width {c} does not split into {heads} heads"),
        ));
    }
    let d = c / heads;
    if d > MAX_HEAD_DIM {
        return Err(Error::invalid(format!(
            "{op}: head dim {d} must be in 1..={MAX_HEAD_DIM}"
        )));
    }
    let segs = len1(op, "offsets", offsets.shape())?;
    if segs == 0 {
        return Err(Error::shape(op, "offsets must hold at least [0]"));
    }
    let o = be.alloc(op, &[n, c])?;
    if n == 0 {
        return Ok(o);
    }
    let kern = Kernel::new("sparse", SRC, "seg_attn", &[R, R, R, R, W])
        .defs(format!("const D: u32 = {d}u;\n"));
    be.dispatch(
        &kern,
        &Params::new().u(n).u(heads).u(segs - 1).f(scale),
        &[q, k, v, offsets, &o],
        be.groups((n * heads).div_ceil(64)),
    )?;
    Ok(o)
}

/// The sparse ops' fallback for tensors larger than one storage binding (128 MiB on llvmpipe and
/// on some drivers; e.g. the full-size mesh decoder's last level, 64·N rows × 96 channels): the
/// inputs are read back, the op runs on the CPU reference (the same arithmetic the kernels are
/// tested against) and the result is uploaded. Announced once per process on stderr. Real GPUs
/// bind far more and never take it.
pub(crate) fn on_host(
    be: &GpuBackend,
    op: &str,
    inputs: &[&GpuTensor],
    run: impl FnOnce(&crate::ops::CpuBackend, &[crate::ops::CpuTensor]) -> Result<crate::ops::CpuTensor>,
) -> Result<GpuTensor> {
    use crate::backend::{Backend, TensorInfo};
    static ANNOUNCED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    if !ANNOUNCED.swap(true, std::sync::atomic::Ordering::Relaxed) {
        eprintln!(
            "note: {op}: a tensor exceeds the adapter's storage binding limit ({} MiB); the \
             sparse ops that do run on the CPU reference",
            be.max_binding() >> 20
        );
    }
    let host: Vec<crate::ops::CpuTensor> = inputs
        .iter()
        .map(|t| {
            Ok(crate::ops::CpuTensor::new(
                t.shape().to_vec(),
                be.download(t)?,
            ))
        })
        .collect::<Result<_>>()?;
    let y = run(&crate::ops::CpuBackend, &host)?;
    be.upload(&y.shape, &y.data)
}

/// [`on_host`] for the pooling ops: `x` and the pooling tables read back as a CPU
/// [`Pooling`].
pub(crate) fn pooling_on_host(
    be: &GpuBackend,
    op: &str,
    x: &GpuTensor,
    pool: &Pooling<GpuTensor>,
    run: impl FnOnce(
        &crate::ops::CpuBackend,
        &crate::ops::CpuTensor,
        &Pooling<crate::ops::CpuTensor>,
    ) -> Result<crate::ops::CpuTensor>,
) -> Result<GpuTensor> {
    let (fine, coarse) = (pool.fine, pool.coarse);
    on_host(
        be,
        op,
        &[x, &pool.parent, &pool.offsets, &pool.members],
        |cpu, t| {
            let p = Pooling {
                parent: t[1].clone(),
                offsets: t[2].clone(),
                members: t[3].clone(),
                fine,
                coarse,
            };
            run(cpu, &t[0], &p)
        },
    )
}
