//! WGSL dispatch of `kernels/layout.wgsl`: transpose of the last two dims, column slices and
//! concatenation along the last dim.

use crate::backend::TensorInfo;
use crate::gpu::{Access, GpuBackend, GpuTensor, Kernel, Params};
use crate::{Error, Result};

pub const SRC: &str = include_str!("../../../kernels/layout.wgsl");
const R: Access = Access::Read;
const W: Access = Access::ReadWrite;

/// `[B, C, N] → [B, N, C]` (any rank ≥ 2: leading dims are the batch).
pub fn transpose_last2(be: &GpuBackend, x: &GpuTensor) -> Result<GpuTensor> {
    let s = x.shape();
    if s.len() < 2 {
        return Err(Error::shape(
            "transpose_last2",
            format!("x {s:?} needs at least 2 dims"),
        ));
    }
    be.require_f32("transpose_last2", &[("x", x)])?;
    let (c, n) = (s[s.len() - 2], s[s.len() - 1]);
    let b: usize = s[..s.len() - 2].iter().product();
    let mut os = s.to_vec();
    let l = os.len();
    os.swap(l - 2, l - 1);
    let y = be.alloc("transpose_last2", &os)?;
    let (tn, tc) = (n.div_ceil(16), c.div_ceil(16));
    let k = Kernel::new("layout", SRC, "transpose", &[R, W]);
    let p = Params::new().u(b).u(c).u(n).u(tn).u(tc);
    be.dispatch(&k, &p, &[x, &y], be.groups(b * tn * tc))?;
    Ok(y)
}

#[allow(clippy::too_many_arguments)]
fn copy_cols(
    be: &GpuBackend,
    x: &GpuTensor,
    y: &GpuTensor,
    rows: usize,
    cols: usize,
    ss: usize,
    so: usize,
    ds: usize,
    d_o: usize,
) -> Result<()> {
    let k = Kernel::new("layout", SRC, "copy_cols", &[R, W]);
    let p = Params::new().u(rows).u(cols).u(ss).u(so).u(ds).u(d_o);
    be.dispatch(&k, &p, &[x, y], be.groups256(rows * cols))
}

/// `x[..., start .. start + len]`.
pub fn slice_last(be: &GpuBackend, x: &GpuTensor, start: usize, len: usize) -> Result<GpuTensor> {
    let s = x.shape();
    let Some(&c) = s.last() else {
        return Err(Error::shape("slice_last", "x is a scalar".to_string()));
    };
    if start.checked_add(len).is_none_or(|e| e > c) {
        return Err(Error::shape(
            "slice_last",
            format!("{start}..{start}+{len} out of last dim of x {s:?}"),
        ));
    }
    be.require_f32("slice_last", &[("x", x)])?;
    let rows = x.numel().checked_div(c).unwrap_or(0);
    let mut os = s.to_vec();
    *os.last_mut().expect("rank ≥ 1") = len;
    let y = be.alloc("slice_last", &os)?;
    copy_cols(be, x, &y, rows, len, c, start, len, 0)?;
    Ok(y)
}

/// Concatenate along the last dim.
pub fn concat_last(be: &GpuBackend, xs: &[&GpuTensor]) -> Result<GpuTensor> {
    let Some(first) = xs.first() else {
        return Err(Error::shape("concat_last", "no inputs".to_string()));
    };
    let s0 = first.shape();
    if s0.is_empty() {
        return Err(Error::shape(
            "concat_last",
            "inputs are scalars".to_string(),
        ));
    }
    let lead = &s0[..s0.len() - 1];
    let mut total = 0;
    for (i, t) in xs.iter().enumerate() {
        let s = t.shape();
        if s.len() != s0.len() || &s[..s.len() - 1] != lead {
            return Err(Error::shape(
                "concat_last",
                format!("input {i} {s:?} vs input 0 {s0:?}: leading dims differ"),
            ));
        }
        be.require_f32("concat_last", &[("input", t)])?;
        total += s[s.len() - 1];
    }
    let rows: usize = lead.iter().product();
    let mut os = lead.to_vec();
    os.push(total);
    let y = be.alloc("concat_last", &os)?;
    let mut off = 0;
    for t in xs {
        let c = *t.shape().last().expect("rank ≥ 1");
        copy_cols(be, t, &y, rows, c, c, 0, total, off)?;
        off += c;
    }
    Ok(y)
}
