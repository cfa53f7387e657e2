//! WGSL dispatch of `kernels/guidance.wgsl`: the pair energies (two-stage reduction) and their
//! gradient (one invocation per distinct x row, so no atomics are needed).

use super::{PairKind, INV_COS_EPS};
use crate::backend::{PairSet, TensorInfo};
use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/guidance.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

fn rows_cols(op: &str, t: &GpuTensor) -> Result<(usize, usize)> {
    match t.shape().split_last() {
        Some((&c, lead)) => Ok((lead.iter().product(), c)),
        None => Err(Error::shape(op, "rank-0 tensor")),
    }
}

/// `(J [1], dJ/dx)`; see the module doc of [`crate::ops::guidance`].
pub fn pair_energy(
    be: &GpuBackend,
    kind: PairKind,
    x: &GpuTensor,
    y: &GpuTensor,
    pairs: &PairSet<GpuTensor>,
) -> Result<(GpuTensor, GpuTensor)> {
    be.require_f32("pair_energy", &[("x", x), ("y", y)])?;
    let (_, c) = rows_cols("pair_energy", x)?;
    let (_, cy) = rows_cols("pair_energy", y)?;
    if c != cy {
        return Err(Error::shape(
            "pair_energy",
            format!("x {:?} and y {:?} differ in channels", x.shape(), y.shape()),
        ));
    }
    let p = pairs.count;
    let u = pairs.segs.shape()[0];
    let groups = p.div_ceil(256).clamp(1, 1024);
    let params = Params::new()
        .u(c)
        .u(p)
        .u(u)
        .u(match kind {
            PairKind::InvCos => 0,
            PairKind::SqDiff => 1,
        })
        .f(INV_COS_EPS)
        .f(1.0 / p.max(1) as f32)
        .u(groups)
        .u(0);
    let partial = be.alloc("pair_energy", &[groups])?;
    // profiler costs: per pair InvCos 3 dots (6c), SqDiff 3c; grad_rows adds ~4c per pair
    let (pf, cf) = (p as f64, c as f64);
    let term = match kind {
        PairKind::InvCos => 6.0,
        PairKind::SqDiff => 3.0,
    };
    let k = Kernel::new("guidance", SRC, "energy_partial", &[R, R, R, W]);
    be.dispatch_cost(
        &k,
        &params,
        &[x, y, &pairs.pairs, &partial],
        [groups as u32, 1, 1],
        term * pf * cf,
        pf * (8.0 * cf + 8.0),
    )?;
    let energy = be.alloc("pair_energy", &[1])?;
    let dummy = be.dummy()?;
    let k = Kernel::new("guidance", SRC, "energy_final", &[R, R, R, W]);
    be.dispatch(&k, &params, &[&partial, &dummy, &dummy, &energy], [1, 1, 1])?;
    let grad = be.zeros_f32(x.shape())?;
    let k = Kernel::new("guidance", SRC, "grad_rows", &[R, R, R, R, W]);
    be.dispatch_cost(
        &k,
        &params,
        &[x, y, &pairs.pairs, &pairs.segs, &grad],
        [u.div_ceil(64) as u32, 1, 1],
        (term + 4.0) * pf * cf,
        pf * (8.0 * cf + 8.0) + u as f64 * (12.0 + 8.0 * cf),
    )?;
    Ok((energy, grad))
}
