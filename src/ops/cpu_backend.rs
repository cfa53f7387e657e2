//! `impl Backend for CpuBackend`: shape checks, then the plain-Rust references of each family.

use super::{attention, conv3d, elementwise, embeddings, guidance, layout, matmul, norms, sparse};
use super::{CpuBackend, CpuTensor};
use crate::backend::{Act, Backend, Conv3dKind, HostData, PairSet, Pooling, TensorInfo};
use crate::gpu::profiler;
use crate::{Error, Result};
use std::sync::Arc;
use std::time::Instant;

/// Times one op for [`profiler`] (when it is on) from `start` until dropped, with the FLOPs set
/// through [`OpTimer::flops`] (0 = not declared).
struct OpTimer {
    name: &'static str,
    start: Option<Instant>,
    flops: f64,
}

impl OpTimer {
    #[inline]
    fn start(name: &'static str) -> Self {
        OpTimer {
            name,
            start: profiler::enabled().then(Instant::now),
            flops: 0.0,
        }
    }
    #[inline]
    fn flops(&mut self, f: f64) {
        self.flops = f;
    }
}

impl Drop for OpTimer {
    fn drop(&mut self) {
        if let Some(t) = self.start {
            let cost = profiler::Cost {
                flops: self.flops,
                bytes: 0.0,
            };
            profiler::record_host(self.name, cost, t);
        }
    }
}

fn tensor(shape: Vec<usize>, data: Vec<f32>) -> CpuTensor {
    CpuTensor::new(shape, data)
}

/// `(rows, last)`: the product of all dims but the last, and the last (rank ≥ 1 required).
fn rows_last(op: &str, what: &str, s: &[usize]) -> Result<(usize, usize)> {
    match s.split_last() {
        Some((&last, lead)) => Ok((lead.iter().product(), last)),
        None => Err(Error::shape(
            op,
            format!("{what} must have rank ≥ 1, got {s:?}"),
        )),
    }
}

fn same_shape(op: &str, a: &CpuTensor, b: &CpuTensor) -> Result<()> {
    if a.shape != b.shape {
        return Err(Error::shape(
            op,
            format!(
                "operands must have the same shape, got {:?} and {:?}",
                a.shape, b.shape
            ),
        ));
    }
    Ok(())
}

fn want_shape(op: &str, what: &str, t: &CpuTensor, want: &[usize]) -> Result<()> {
    if t.shape != want {
        return Err(Error::shape(
            op,
            format!("{what} must be {want:?}, got {:?}", t.shape),
        ));
    }
    Ok(())
}

/// `x [B, L, C]` with a per-batch vector `v [B, C]` (or `[B, 1, C]`): returns (B, L, C).
fn blc_with_bc(
    op: &str,
    x: &CpuTensor,
    vs: &[(&str, &CpuTensor)],
) -> Result<(usize, usize, usize)> {
    if x.shape.len() != 3 {
        return Err(Error::shape(
            op,
            format!("x must be [B, L, C], got {:?}", x.shape),
        ));
    }
    let (b, l, c) = (x.shape[0], x.shape[1], x.shape[2]);
    for (name, v) in vs {
        if v.shape != [b, c] && v.shape != [b, 1, c] {
            return Err(Error::shape(
                op,
                format!(
                    "{name} must be [{b}, {c}] for x {:?}, got {:?}",
                    x.shape, v.shape
                ),
            ));
        }
    }
    Ok((b, l, c))
}

/// `x·Wᵀ + b` on the CPU backend, timed as `op`, with `epi` fused into the GEMM
/// ([`matmul::linear_then`]): the body of `linear`, `linear_act` and `linear_gated_residual`.
fn fused_linear(
    op: &'static str,
    x: &CpuTensor,
    w: &CpuTensor,
    b: Option<&CpuTensor>,
    epi: Option<super::matmul::gemm::Epilogue<'_>>,
) -> Result<CpuTensor> {
    let mut _op = OpTimer::start(op);
    let (rows, inp, out, shape) = linear_dims(op, x, w, b)?;
    _op.flops(2.0 * (rows * inp * out) as f64);
    let y = matmul::linear_then(
        &x.data,
        rows,
        inp,
        &w.data,
        out,
        b.map(|b| &b.data[..]),
        epi,
    );
    Ok(tensor(shape, y))
}

/// `(rows, in, out, output shape)` of `x [.., in]·w [out, in]ᵀ (+ b [out])`, or an error naming
/// the op and the three shapes.
fn linear_dims(
    op: &str,
    x: &CpuTensor,
    w: &CpuTensor,
    b: Option<&CpuTensor>,
) -> Result<(usize, usize, usize, Vec<usize>)> {
    let (rows, inp) = rows_last(op, "x", &x.shape)?;
    let bad = || {
        Error::shape(
            op,
            format!(
                "x {:?} needs w [out, {inp}], got w {:?}{}",
                x.shape,
                w.shape,
                b.map_or(String::new(), |b| format!(", b {:?}", b.shape))
            ),
        )
    };
    if w.shape.len() != 2 || w.shape[1] != inp {
        return Err(bad());
    }
    let out = w.shape[0];
    if b.is_some_and(|b| b.shape != [out]) {
        return Err(bad());
    }
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap() = out;
    Ok((rows, inp, out, shape))
}

/// `[B, C, D, H, W]` dims of a volume.
fn vol5(op: &str, what: &str, s: &[usize]) -> Result<[usize; 5]> {
    <[usize; 5]>::try_from(s)
        .map_err(|_| Error::shape(op, format!("{what} must be [B, C, D, H, W], got {s:?}")))
}

fn attn_dims(
    op: &str,
    q: &CpuTensor,
    k: &CpuTensor,
    v: &CpuTensor,
    heads: usize,
    bias: Option<&CpuTensor>,
) -> Result<attention::AttnDims> {
    let bad = || {
        Error::shape(
            op,
            format!(
                "q [B, Lq, H·D], k, v [B, Lk, H·D] with {heads} heads expected, got q {:?}, k {:?}, v {:?}",
                q.shape, k.shape, v.shape
            ),
        )
    };
    if q.shape.len() != 3 || k.shape.len() != 3 || k.shape != v.shape || heads == 0 {
        return Err(bad());
    }
    let (b, lq, c) = (q.shape[0], q.shape[1], q.shape[2]);
    let lk = k.shape[1];
    if k.shape[0] != b || k.shape[2] != c || !c.is_multiple_of(heads) {
        return Err(bad());
    }
    if let Some(bias) = bias {
        want_shape(op, "key bias", bias, &[b, lk])?;
    }
    Ok(attention::AttnDims {
        b,
        lq,
        lk,
        heads,
        d: c / heads,
    })
}

fn check_conv_w(op: &str, kind: Conv3dKind, w: &CpuTensor) -> Result<(usize, usize)> {
    let k = kind.kernel();
    match w.shape[..] {
        [co, ci, a, b, c] if a == k && b == k && c == k => Ok((co, ci)),
        _ => Err(Error::shape(
            op,
            format!(
                "weight must be [Co, Ci, {k}, {k}, {k}] for {kind:?}, got {:?}",
                w.shape
            ),
        )),
    }
}

fn check_k2s2_even(op: &str, kind: Conv3dKind, s: &[usize; 5]) -> Result<()> {
    if kind == Conv3dKind::K2S2
        && (!s[2].is_multiple_of(2) || !s[3].is_multiple_of(2) || !s[4].is_multiple_of(2))
    {
        return Err(Error::shape(
            op,
            format!("K2S2 needs even D, H, W, got input {s:?}"),
        ));
    }
    Ok(())
}

impl Backend for CpuBackend {
    type Tensor = CpuTensor;

    fn name(&self) -> String {
        "cpu".into()
    }

    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<CpuTensor> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::shape(
                "upload",
                format!(
                    "shape {shape:?} holds {n} elements, data has {}",
                    data.len()
                ),
            ));
        }
        Ok(tensor(shape.to_vec(), data.to_vec()))
    }

    fn upload_weight(&self, shape: &[usize], data: HostData<'_>) -> Result<CpuTensor> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::shape(
                "upload_weight",
                format!(
                    "shape {shape:?} holds {n} elements, data has {}",
                    data.len()
                ),
            ));
        }
        Ok(CpuTensor {
            shape: shape.to_vec(),
            data: Arc::new(data.to_f32()),
            stored: data.dtype(),
        })
    }

    fn upload_weight_owned(
        &self,
        shape: &[usize],
        data: crate::weights::HostTensor,
    ) -> Result<CpuTensor> {
        let crate::weights::HostTensor::F32(v) = data else {
            return self.upload_weight(shape, data.as_host_data());
        };
        let n: usize = shape.iter().product();
        if n != v.len() {
            return Err(Error::shape(
                "upload_weight_owned",
                format!("shape {shape:?} holds {n} elements, data has {}", v.len()),
            ));
        }
        Ok(CpuTensor {
            shape: shape.to_vec(),
            data: Arc::new(v),
            stored: crate::backend::DType::F32,
        })
    }

    fn zeros(&self, shape: &[usize]) -> Result<CpuTensor> {
        Ok(tensor(shape.to_vec(), vec![0.0; shape.iter().product()]))
    }

    fn download(&self, t: &CpuTensor) -> Result<Vec<f32>> {
        Ok(t.data.to_vec())
    }

    fn reshape(&self, t: &CpuTensor, shape: &[usize]) -> Result<CpuTensor> {
        let n: usize = shape.iter().product();
        if n != t.numel() {
            return Err(Error::shape(
                "reshape",
                format!(
                    "cannot view {:?} ({} elements) as {shape:?} ({n})",
                    t.shape,
                    t.numel()
                ),
            ));
        }
        Ok(CpuTensor {
            shape: shape.to_vec(),
            data: t.data.clone(),
            stored: t.stored,
        })
    }

    // ---- layout ----
    fn transpose_last2(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("transpose_last2");
        let r = x.shape.len();
        if r < 2 {
            return Err(Error::shape(
                "transpose_last2",
                format!("x must have rank ≥ 2 ([B, C, N]), got {:?}", x.shape),
            ));
        }
        let (c, n) = (x.shape[r - 2], x.shape[r - 1]);
        let b: usize = x.shape[..r - 2].iter().product();
        let mut shape = x.shape.clone();
        shape.swap(r - 2, r - 1);
        Ok(tensor(shape, layout::transpose_last2(&x.data, b, c, n)))
    }

    fn slice_last(&self, x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
        let _op = OpTimer::start("slice_last");
        let (rows, c) = rows_last("slice_last", "x", &x.shape)?;
        if start.checked_add(len).is_none_or(|e| e > c) {
            return Err(Error::shape(
                "slice_last",
                format!(
                    "range {start}..{start}+{len} outside last dim of {:?}",
                    x.shape
                ),
            ));
        }
        let mut shape = x.shape.clone();
        *shape.last_mut().unwrap() = len;
        Ok(tensor(
            shape,
            layout::slice_last(&x.data, rows, c, start, len),
        ))
    }

    fn concat_last(&self, xs: &[&CpuTensor]) -> Result<CpuTensor> {
        let _op = OpTimer::start("concat_last");
        let first = xs
            .first()
            .ok_or_else(|| Error::shape("concat_last", "no tensors to concatenate"))?;
        let (rows, _) = rows_last("concat_last", "x", &first.shape)?;
        let lead = &first.shape[..first.shape.len() - 1];
        let mut parts = Vec::with_capacity(xs.len());
        let mut total = 0;
        for x in xs {
            let (_, c) = rows_last("concat_last", "x", &x.shape)?;
            if &x.shape[..x.shape.len() - 1] != lead {
                let shapes: Vec<_> = xs.iter().map(|t| t.shape.clone()).collect();
                return Err(Error::shape(
                    "concat_last",
                    format!("leading dims differ: {shapes:?}"),
                ));
            }
            parts.push((&x.data[..], c));
            total += c;
        }
        let mut shape = lead.to_vec();
        shape.push(total);
        Ok(tensor(shape, layout::concat_last(&parts, rows)))
    }

    // ---- elementwise ----
    fn add(&self, a: &CpuTensor, b: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("add");
        if b.shape.len() > a.shape.len() || !a.shape.ends_with(&b.shape) {
            return Err(Error::shape(
                "add",
                format!(
                    "b's shape must equal or be a suffix of a's, got a {:?}, b {:?}",
                    a.shape, b.shape
                ),
            ));
        }
        Ok(tensor(a.shape.clone(), elementwise::add(&a.data, &b.data)))
    }

    fn axpby(&self, alpha: f32, a: &CpuTensor, beta: f32, b: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("axpby");
        same_shape("axpby", a, b)?;
        Ok(tensor(
            a.shape.clone(),
            elementwise::axpby(alpha, &a.data, beta, &b.data),
        ))
    }

    fn mul(&self, a: &CpuTensor, b: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("mul");
        same_shape("mul", a, b)?;
        Ok(tensor(a.shape.clone(), elementwise::mul(&a.data, &b.data)))
    }

    fn scale(&self, x: &CpuTensor, s: f32) -> Result<CpuTensor> {
        let _op = OpTimer::start("scale");
        Ok(tensor(x.shape.clone(), elementwise::scale(&x.data, s)))
    }

    fn act(&self, act: Act, x: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("act");
        Ok(tensor(x.shape.clone(), elementwise::act(act, &x.data)))
    }

    fn act_backward(&self, act: Act, x: &CpuTensor, dy: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("act_backward");
        same_shape("act_backward", x, dy)?;
        Ok(tensor(
            x.shape.clone(),
            elementwise::act_backward(act, &x.data, &dy.data),
        ))
    }

    fn modulate(&self, x: &CpuTensor, shift: &CpuTensor, scale: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("modulate");
        let (b, l, c) = blc_with_bc("modulate", x, &[("shift", shift), ("scale", scale)])?;
        Ok(tensor(
            x.shape.clone(),
            elementwise::modulate(&x.data, b, l, c, &shift.data, &scale.data),
        ))
    }

    fn modulate_backward(&self, dy: &CpuTensor, scale: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("modulate_backward");
        let (b, l, c) = blc_with_bc("modulate_backward", dy, &[("scale", scale)])?;
        Ok(tensor(
            dy.shape.clone(),
            elementwise::modulate_backward(&dy.data, b, l, c, &scale.data),
        ))
    }

    fn gated_residual(&self, x: &CpuTensor, gate: &CpuTensor, h: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("gated_residual");
        let (b, l, c) = blc_with_bc("gated_residual", x, &[("gate", gate)])?;
        same_shape("gated_residual", x, h)?;
        Ok(tensor(
            x.shape.clone(),
            elementwise::gated_residual(&x.data, b, l, c, &gate.data, &h.data),
        ))
    }

    fn gate_backward(&self, dy: &CpuTensor, gate: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("gate_backward");
        let (b, l, c) = blc_with_bc("gate_backward", dy, &[("gate", gate)])?;
        Ok(tensor(
            dy.shape.clone(),
            elementwise::gate_backward(&dy.data, b, l, c, &gate.data),
        ))
    }

    fn dot(&self, a: &CpuTensor, b: &CpuTensor) -> Result<f32> {
        let _op = OpTimer::start("dot");
        same_shape("dot", a, b)?;
        Ok(elementwise::dot(&a.data, &b.data) as f32)
    }

    // ---- matmul ----
    fn linear(&self, x: &CpuTensor, w: &CpuTensor, b: Option<&CpuTensor>) -> Result<CpuTensor> {
        fused_linear("linear", x, w, b, None)
    }

    /// The activation runs as the GEMM's epilogue, on each finished piece of the output while
    /// it is in cache: the same values as `act(linear(..))`, without the second pass.
    fn linear_act(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        act: Act,
    ) -> Result<CpuTensor> {
        let epi = |_: usize, _: usize, seg: &mut [f32]| elementwise::act_serial(act, seg);
        fused_linear("linear_act", x, w, b, Some(&epi))
    }

    /// The residual runs as the GEMM's epilogue (`y = x + gate ⊙ y` on each finished piece):
    /// the same values as `gated_residual(x, gate, linear(h, ..))`, without the second pass or
    /// the linear's separate output.
    fn linear_gated_residual(
        &self,
        x: &CpuTensor,
        gate: &CpuTensor,
        h: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let op = "linear_gated_residual";
        let (_, _, out, shape) = linear_dims(op, h, w, b)?;
        let (_, l, _) = blc_with_bc(op, x, &[("gate", gate)])?;
        if shape != x.shape {
            return Err(Error::shape(
                op,
                format!(
                    "the linear's output {shape:?} (h {:?}, w {:?}) must have x's shape {:?}",
                    h.shape, w.shape, x.shape
                ),
            ));
        }
        let (xr, g) = (&x.data[..], &gate.data[..]);
        let epi = |r: usize, o0: usize, seg: &mut [f32]| {
            let xs = &xr[r * out + o0..][..seg.len()];
            let gs = &g[(r / l) * out + o0..][..seg.len()];
            for ((y, &xv), &gv) in seg.iter_mut().zip(xs).zip(gs) {
                *y = xv + gv * *y;
            }
        };
        fused_linear(op, h, w, b, Some(&epi))
    }

    fn linear_backward(&self, dy: &CpuTensor, w: &CpuTensor) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("linear_backward");
        let (rows, out) = rows_last("linear_backward", "dy", &dy.shape)?;
        if w.shape.len() != 2 || w.shape[0] != out {
            return Err(Error::shape(
                "linear_backward",
                format!("dy {:?} needs w [{out}, in], got w {:?}", dy.shape, w.shape),
            ));
        }
        let inp = w.shape[1];
        _op.flops(2.0 * (rows * inp * out) as f64);
        let mut shape = dy.shape.clone();
        *shape.last_mut().unwrap() = inp;
        Ok(tensor(
            shape,
            matmul::linear_backward_input(&dy.data, rows, out, &w.data, inp),
        ))
    }

    fn linear_backward_weight(
        &self,
        dy: &CpuTensor,
        x: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let mut _op = OpTimer::start("linear_backward_weight");
        let (rows, out) = rows_last("linear_backward_weight", "dy", &dy.shape)?;
        let (xrows, inp) = rows_last("linear_backward_weight", "x", &x.shape)?;
        if xrows != rows || dy.shape[..dy.shape.len() - 1] != x.shape[..x.shape.len() - 1] {
            return Err(Error::shape(
                "linear_backward_weight",
                format!(
                    "dy {:?} and x {:?} must share leading dims",
                    dy.shape, x.shape
                ),
            ));
        }
        _op.flops(2.0 * (rows * inp * out) as f64);
        let (dw, db) = matmul::linear_backward_weight(&dy.data, &x.data, rows, out, inp);
        Ok((tensor(vec![out, inp], dw), tensor(vec![out], db)))
    }

    // ---- norms ----
    fn layer_norm(
        &self,
        x: &CpuTensor,
        w: Option<&CpuTensor>,
        b: Option<&CpuTensor>,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("layer_norm");
        let (rows, c) = rows_last("layer_norm", "x", &x.shape)?;
        for (name, t) in [("w", w), ("b", b)] {
            if let Some(t) = t {
                want_shape("layer_norm", name, t, &[c])?;
            }
        }
        Ok(tensor(
            x.shape.clone(),
            norms::layer_norm(
                &x.data,
                rows,
                c,
                w.map(|t| &t.data[..]),
                b.map(|t| &t.data[..]),
                eps,
            ),
        ))
    }

    fn layer_norm_backward(
        &self,
        x: &CpuTensor,
        w: Option<&CpuTensor>,
        dy: &CpuTensor,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("layer_norm_backward");
        let (rows, c) = rows_last("layer_norm_backward", "x", &x.shape)?;
        same_shape("layer_norm_backward", x, dy)?;
        if let Some(w) = w {
            want_shape("layer_norm_backward", "w", w, &[c])?;
        }
        Ok(tensor(
            x.shape.clone(),
            norms::layer_norm_backward(&x.data, rows, c, w.map(|t| &t.data[..]), &dy.data, eps),
        ))
    }

    fn layer_norm_backward_weight(
        &self,
        x: &CpuTensor,
        dy: &CpuTensor,
        eps: f32,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let _op = OpTimer::start("layer_norm_backward_weight");
        let (rows, c) = rows_last("layer_norm_backward_weight", "x", &x.shape)?;
        same_shape("layer_norm_backward_weight", x, dy)?;
        let (dw, db) = norms::layer_norm_backward_weight(&x.data, rows, c, &dy.data, eps);
        Ok((tensor(vec![c], dw), tensor(vec![c], db)))
    }

    fn channel_layer_norm(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: &CpuTensor,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("channel_layer_norm");
        let s = vol5("channel_layer_norm", "x", &x.shape)?;
        want_shape("channel_layer_norm", "w", w, &[s[1]])?;
        want_shape("channel_layer_norm", "b", b, &[s[1]])?;
        let n = s[2] * s[3] * s[4];
        Ok(tensor(
            x.shape.clone(),
            norms::channel_layer_norm(&x.data, s[0], s[1], n, &w.data, &b.data, eps),
        ))
    }

    /// The activation runs on each channel's outputs right after they are normalised: the same
    /// values as `act(channel_layer_norm(..))`, without the second pass.
    fn channel_layer_norm_act(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: &CpuTensor,
        eps: f32,
        act: Act,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("channel_layer_norm_act");
        let s = vol5("channel_layer_norm_act", "x", &x.shape)?;
        want_shape("channel_layer_norm_act", "w", w, &[s[1]])?;
        want_shape("channel_layer_norm_act", "b", b, &[s[1]])?;
        let n = s[2] * s[3] * s[4];
        let then = |y: &mut [f32]| elementwise::act_serial(act, y);
        Ok(tensor(
            x.shape.clone(),
            norms::channel_layer_norm_then(&x.data, s[0], s[1], n, &w.data, &b.data, eps, then),
        ))
    }

    fn channel_layer_norm_backward(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        dy: &CpuTensor,
        eps: f32,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("channel_layer_norm_backward");
        let s = vol5("channel_layer_norm_backward", "x", &x.shape)?;
        want_shape("channel_layer_norm_backward", "w", w, &[s[1]])?;
        same_shape("channel_layer_norm_backward", x, dy)?;
        let n = s[2] * s[3] * s[4];
        Ok(tensor(
            x.shape.clone(),
            norms::channel_layer_norm_backward(&x.data, s[0], s[1], n, &w.data, &dy.data, eps),
        ))
    }

    fn channel_layer_norm_backward_weight(
        &self,
        x: &CpuTensor,
        dy: &CpuTensor,
        eps: f32,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let _op = OpTimer::start("channel_layer_norm_backward_weight");
        let s = vol5("channel_layer_norm_backward_weight", "x", &x.shape)?;
        same_shape("channel_layer_norm_backward_weight", x, dy)?;
        let n = s[2] * s[3] * s[4];
        let (dw, db) =
            norms::channel_layer_norm_backward_weight(&x.data, s[0], s[1], n, &dy.data, eps);
        Ok((tensor(vec![s[1]], dw), tensor(vec![s[1]], db)))
    }

    fn head_l2_norm(&self, x: &CpuTensor, gamma: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("head_l2_norm");
        let (rows, _, h, d) = head_dims("head_l2_norm", x, gamma)?;
        Ok(tensor(
            x.shape.clone(),
            norms::head_l2_norm(&x.data, rows, h, d, &gamma.data),
        ))
    }

    fn head_l2_norm_backward(
        &self,
        x: &CpuTensor,
        gamma: &CpuTensor,
        dy: &CpuTensor,
    ) -> Result<CpuTensor> {
        let _op = OpTimer::start("head_l2_norm_backward");
        let (rows, _, h, d) = head_dims("head_l2_norm_backward", x, gamma)?;
        same_shape("head_l2_norm_backward", x, dy)?;
        Ok(tensor(
            x.shape.clone(),
            norms::head_l2_norm_backward(&x.data, rows, h, d, &gamma.data, &dy.data),
        ))
    }

    // ---- attention ----
    fn attention(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        heads: usize,
        key_bias: Option<&CpuTensor>,
        scale: f32,
    ) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("attention");
        let dims = attn_dims("attention", q, k, v, heads, key_bias)?;
        _op.flops(4.0 * (dims.b * dims.lq * dims.lk * dims.heads * dims.d) as f64);
        let y = attention::attention(
            &q.data,
            &k.data,
            &v.data,
            dims,
            key_bias.map(|t| &t.data[..]),
            scale,
        );
        Ok(tensor(q.shape.clone(), y))
    }

    fn attention_qkv(&self, qkv: &CpuTensor, heads: usize, scale: f32) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("attention");
        let bad = || {
            Error::shape(
                "attention_qkv",
                format!(
                    "qkv [B, L, 3·H·D] with {heads} heads expected, got {:?}",
                    qkv.shape
                ),
            )
        };
        let [b, l, c3] = qkv.shape[..] else {
            return Err(bad());
        };
        if heads == 0 || !c3.is_multiple_of(3 * heads) {
            return Err(bad());
        }
        let c = c3 / 3;
        let dims = attention::AttnDims {
            b,
            lq: l,
            lk: l,
            heads,
            d: c / heads,
        };
        _op.flops(4.0 * (b * l * l * c) as f64);
        let x = &qkv.data[..];
        let (y, _) = attention::attention_strided(
            [
                (x, c3),
                (&x[c.min(x.len())..], c3),
                (&x[(2 * c).min(x.len())..], c3),
            ],
            dims,
            None,
            scale,
        );
        Ok(tensor(vec![b, l, c], y))
    }

    fn attention_backward(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        heads: usize,
        key_bias: Option<&CpuTensor>,
        scale: f32,
        dy: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor, CpuTensor)> {
        self.attention_backward_saved(q, k, v, heads, key_bias, scale, dy, None)
    }

    fn attention_lse(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        heads: usize,
        key_bias: Option<&CpuTensor>,
        scale: f32,
    ) -> Result<(CpuTensor, Option<CpuTensor>)> {
        let mut _op = OpTimer::start("attention");
        let dims = attn_dims("attention_lse", q, k, v, heads, key_bias)?;
        _op.flops(4.0 * (dims.b * dims.lq * dims.lk * dims.heads * dims.d) as f64);
        let (o, lse) = attention::attention_lse(
            &q.data,
            &k.data,
            &v.data,
            dims,
            key_bias.map(|t| &t.data[..]),
            scale,
        );
        Ok((
            tensor(q.shape.clone(), o),
            Some(tensor(vec![dims.b * dims.heads, dims.lq], lse)),
        ))
    }

    fn attention_backward_saved(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        heads: usize,
        key_bias: Option<&CpuTensor>,
        scale: f32,
        dy: &CpuTensor,
        saved: Option<(&CpuTensor, &CpuTensor)>,
    ) -> Result<(CpuTensor, CpuTensor, CpuTensor)> {
        let mut _op = OpTimer::start("attention_backward");
        let dims = attn_dims("attention_backward", q, k, v, heads, key_bias)?;
        want_shape("attention_backward", "dy", dy, &q.shape)?;
        let saved = saved_stats("attention_backward", dims, q, saved)?;
        // S, dP, dQ, dK, dV (and S, PV of a forward recompute without `saved`)
        let units = if saved.is_some() { 10.0 } else { 14.0 };
        _op.flops(units * (dims.b * dims.lq * dims.lk * dims.heads * dims.d) as f64);
        let (dq, dk, dv) = attention::attention_backward_saved(
            &q.data,
            &k.data,
            &v.data,
            dims,
            key_bias.map(|t| &t.data[..]),
            scale,
            &dy.data,
            saved,
        );
        Ok((
            tensor(q.shape.clone(), dq),
            tensor(k.shape.clone(), dk),
            tensor(v.shape.clone(), dv),
        ))
    }

    fn attention_backward_q(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        heads: usize,
        key_bias: Option<&CpuTensor>,
        scale: f32,
        dy: &CpuTensor,
        saved: Option<(&CpuTensor, &CpuTensor)>,
    ) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("attention_backward_q");
        let dims = attn_dims("attention_backward_q", q, k, v, heads, key_bias)?;
        want_shape("attention_backward_q", "dy", dy, &q.shape)?;
        let saved = saved_stats("attention_backward_q", dims, q, saved)?;
        // S, dP, dQ (and S, PV of a forward recompute without `saved`)
        let units = if saved.is_some() { 6.0 } else { 10.0 };
        _op.flops(units * (dims.b * dims.lq * dims.lk * dims.heads * dims.d) as f64);
        let dq = attention::attention_backward_q(
            &q.data,
            &k.data,
            &v.data,
            dims,
            key_bias.map(|t| &t.data[..]),
            scale,
            &dy.data,
            saved,
        );
        Ok(tensor(q.shape.clone(), dq))
    }

    // ---- conv3d ----
    fn conv3d(
        &self,
        kind: Conv3dKind,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("conv3d");
        let s = vol5("conv3d", "x", &x.shape)?;
        let (co, ci) = check_conv_w("conv3d", kind, w)?;
        if ci != s[1] {
            return Err(Error::shape(
                "conv3d",
                format!(
                    "x {:?} has {} channels, weight {:?} expects {ci}",
                    x.shape, s[1], w.shape
                ),
            ));
        }
        if let Some(b) = b {
            want_shape("conv3d", "bias", b, &[co])?;
        }
        check_k2s2_even("conv3d", kind, &s)?;
        let (od, oh, ow) = conv3d::out_dims(kind, s[2], s[3], s[4]);
        _op.flops(2.0 * (s[0] * od * oh * ow * w.numel()) as f64);
        let y = conv3d::conv3d(
            kind,
            &x.data,
            s[0],
            ci,
            s[2],
            s[3],
            s[4],
            &w.data,
            co,
            b.map(|t| &t.data[..]),
        );
        Ok(tensor(vec![s[0], co, od, oh, ow], y))
    }

    fn conv3d_backward(
        &self,
        kind: Conv3dKind,
        dy: &CpuTensor,
        w: &CpuTensor,
        in_shape: &[usize],
    ) -> Result<CpuTensor> {
        let mut _op = OpTimer::start("conv3d_backward");
        let s = vol5("conv3d_backward", "in_shape", in_shape)?;
        let (co, ci) = check_conv_w("conv3d_backward", kind, w)?;
        check_k2s2_even("conv3d_backward", kind, &s)?;
        let (od, oh, ow) = conv3d::out_dims(kind, s[2], s[3], s[4]);
        if ci != s[1] || dy.shape != [s[0], co, od, oh, ow] {
            return Err(Error::shape(
                "conv3d_backward",
                format!(
                    "in_shape {in_shape:?} and weight {:?} need dy {:?}, got {:?}",
                    w.shape,
                    [s[0], co, od, oh, ow],
                    dy.shape
                ),
            ));
        }
        _op.flops(2.0 * (s[0] * od * oh * ow * w.numel()) as f64);
        let dx =
            conv3d::conv3d_backward_input(kind, &dy.data, s[0], co, &w.data, ci, s[2], s[3], s[4]);
        Ok(tensor(in_shape.to_vec(), dx))
    }

    fn conv3d_backward_weight(
        &self,
        kind: Conv3dKind,
        dy: &CpuTensor,
        x: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let mut _op = OpTimer::start("conv3d_backward_weight");
        let s = vol5("conv3d_backward_weight", "x", &x.shape)?;
        check_k2s2_even("conv3d_backward_weight", kind, &s)?;
        let (od, oh, ow) = conv3d::out_dims(kind, s[2], s[3], s[4]);
        let dys = vol5("conv3d_backward_weight", "dy", &dy.shape)?;
        if dys[0] != s[0] || dys[2..] != [od, oh, ow] {
            return Err(Error::shape(
                "conv3d_backward_weight",
                format!(
                    "x {:?} with {kind:?} needs dy [{}, Co, {od}, {oh}, {ow}], got {:?}",
                    x.shape, s[0], dy.shape
                ),
            ));
        }
        let co = dys[1];
        let k = kind.kernel();
        _op.flops(2.0 * (s[0] * od * oh * ow * co * s[1] * k * k * k) as f64);
        let (dw, db) = conv3d::conv3d_backward_weight(
            kind, &dy.data, co, &x.data, s[0], s[1], s[2], s[3], s[4],
        );
        Ok((tensor(vec![co, s[1], k, k, k], dw), tensor(vec![co], db)))
    }

    fn pixel_shuffle3d(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("pixel_shuffle3d");
        let s = vol5("pixel_shuffle3d", "x", &x.shape)?;
        if !s[1].is_multiple_of(8) {
            return Err(Error::shape(
                "pixel_shuffle3d",
                format!("channels must be a multiple of 8, got x {:?}", x.shape),
            ));
        }
        let c = s[1] / 8;
        let y = conv3d::pixel_shuffle3d(&x.data, s[0], c, s[2], s[3], s[4]);
        Ok(tensor(vec![s[0], c, 2 * s[2], 2 * s[3], 2 * s[4]], y))
    }

    fn pixel_unshuffle3d(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let _op = OpTimer::start("pixel_unshuffle3d");
        let s = vol5("pixel_unshuffle3d", "x", &x.shape)?;
        if !s[2].is_multiple_of(2) || !s[3].is_multiple_of(2) || !s[4].is_multiple_of(2) {
            return Err(Error::shape(
                "pixel_unshuffle3d",
                format!("D, H, W must be even, got x {:?}", x.shape),
            ));
        }
        let (d, h, w) = (s[2] / 2, s[3] / 2, s[4] / 2);
        let y = conv3d::pixel_unshuffle3d(&x.data, s[0], s[1], d, h, w);
        Ok(tensor(vec![s[0], s[1] * 8, d, h, w], y))
    }

    // ---- embeddings ----
    fn timestep_embedding(&self, t: &[f32], dim: usize) -> Result<CpuTensor> {
        let _op = OpTimer::start("timestep_embedding");
        Ok(tensor(
            vec![t.len(), dim],
            embeddings::timestep_embedding(t, dim),
        ))
    }

    // ---- guidance ----
    fn pair_energy(
        &self,
        kind: guidance::PairKind,
        x: &CpuTensor,
        y: &CpuTensor,
        pairs: &PairSet<CpuTensor>,
    ) -> Result<(CpuTensor, CpuTensor)> {
        let _op = OpTimer::start("pair_energy");
        let (nx, c) = rows_last("pair_energy", "x", &x.shape)?;
        let (ny, cy) = rows_last("pair_energy", "y", &y.shape)?;
        if c != cy {
            return Err(Error::shape(
                "pair_energy",
                format!("x {:?} and y {:?} differ in channels", x.shape, y.shape),
            ));
        }
        let list: Vec<(u32, u32)> = pairs
            .pairs
            .data
            .chunks_exact(2)
            .map(|p| (p[0] as u32, p[1] as u32))
            .collect();
        if let Some(&(i, j)) = list
            .iter()
            .find(|&&(i, j)| i as usize >= nx || j as usize >= ny)
        {
            return Err(Error::shape(
                "pair_energy",
                format!("pair ({i}, {j}) outside x rows {nx} / y rows {ny}"),
            ));
        }
        let (j, g) = guidance::pair_energy(kind, &x.data, &y.data, c, &list);
        Ok((tensor(vec![1], vec![j]), tensor(x.shape.clone(), g)))
    }

    // ---- sparse ----
    fn subm_conv3(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        nbr: &CpuTensor,
    ) -> Result<CpuTensor> {
        let op = "subm_conv3";
        let mut _op = OpTimer::start(op);
        let (n, ci, co) =
            sparse::conv_shapes(op, &x.shape, &w.shape, b.map(|b| &b.shape[..]), &nbr.shape)?;
        let nb = neighbours(op, nbr, n)?;
        _op.flops(2.0 * 27.0 * (n * ci * co) as f64);
        let y = sparse::subm_conv3(&x.data, ci, &w.data, b.map(|b| &b.data[..]), co, &nb)?;
        Ok(tensor(vec![n, co], y))
    }

    fn subm_conv3_backward(
        &self,
        dy: &CpuTensor,
        w: &CpuTensor,
        nbr: &CpuTensor,
    ) -> Result<CpuTensor> {
        let op = "subm_conv3_backward";
        let mut _op = OpTimer::start(op);
        let (n, ci, co) = sparse::conv_backward_shapes(op, &dy.shape, &w.shape, &nbr.shape)?;
        let nb = neighbours(op, nbr, n)?;
        _op.flops(2.0 * 27.0 * (n * ci * co) as f64);
        let dx = sparse::subm_conv3_backward_input(&dy.data, ci, &w.data, co, &nb)?;
        Ok(tensor(vec![n, ci], dx))
    }

    fn gather_rows(&self, x: &CpuTensor, idx: &CpuTensor) -> Result<CpuTensor> {
        let op = "gather_rows";
        let _op = OpTimer::start(op);
        let (m, c) = sparse::rows_cols(op, "x", &x.shape)?;
        let r = sparse::len1(op, "index", &idx.shape)?;
        let idx = sparse::decode_index(op, "index", &idx.data, m)?;
        Ok(tensor(vec![r, c], sparse::gather_rows(&x.data, c, &idx)?))
    }

    fn sparse_pool(
        &self,
        x: &CpuTensor,
        pool: &Pooling<CpuTensor>,
        mean: bool,
    ) -> Result<CpuTensor> {
        let op = "sparse_pool";
        let _op = OpTimer::start(op);
        let (nf, c) = sparse::rows_cols(op, "x", &x.shape)?;
        let parent = parents(op, pool, nf)?;
        Ok(tensor(
            vec![pool.coarse, c],
            sparse::pool_rows(&x.data, c, &parent, pool.coarse, mean)?,
        ))
    }

    fn sparse_unpool(
        &self,
        y: &CpuTensor,
        pool: &Pooling<CpuTensor>,
        mean: bool,
    ) -> Result<CpuTensor> {
        let op = "sparse_unpool";
        let _op = OpTimer::start(op);
        let (nc, c) = sparse::rows_cols(op, "y", &y.shape)?;
        if nc != pool.coarse {
            return Err(Error::shape(
                op,
                format!("y {:?} must have {} coarse rows", y.shape, pool.coarse),
            ));
        }
        let parent = parents(op, pool, pool.fine)?;
        Ok(tensor(
            vec![pool.fine, c],
            sparse::unpool_rows(&y.data, c, &parent, pool.coarse, mean)?,
        ))
    }

    fn sparse_group_norm(
        &self,
        x: &CpuTensor,
        offsets: &CpuTensor,
        groups: usize,
        w: Option<&CpuTensor>,
        b: Option<&CpuTensor>,
        eps: f32,
    ) -> Result<CpuTensor> {
        let op = "sparse_group_norm";
        let _op = OpTimer::start(op);
        let (n, c) = sparse::rows_cols(op, "x", &x.shape)?;
        sparse::len1(op, "offsets", &offsets.shape)?;
        let off = sparse::decode_offsets(op, &offsets.data, n)?;
        if off.len() < 2 {
            return Err(Error::shape(op, "offsets need at least one sample"));
        }
        let ranges: Vec<std::ops::Range<usize>> = off.windows(2).map(|w| w[0]..w[1]).collect();
        for (name, t) in [("w", w), ("b", b)] {
            if let Some(t) = t {
                want_shape(op, name, t, &[c])?;
            }
        }
        let y = sparse::group_norm_ranges(
            &x.data,
            c,
            &ranges,
            groups,
            w.map(|w| &w.data[..]),
            b.map(|b| &b.data[..]),
            eps,
        )?;
        Ok(tensor(vec![n, c], y))
    }

    fn segment_attention(
        &self,
        q: &CpuTensor,
        k: &CpuTensor,
        v: &CpuTensor,
        offsets: &CpuTensor,
        heads: usize,
        scale: f32,
    ) -> Result<CpuTensor> {
        let op = "segment_attention";
        let mut _op = OpTimer::start(op);
        let (n, c) = sparse::rows_cols(op, "q", &q.shape)?;
        want_shape(op, "k", k, &q.shape)?;
        want_shape(op, "v", v, &q.shape)?;
        sparse::len1(op, "offsets", &offsets.shape)?;
        let off = sparse::decode_offsets(op, &offsets.data, n)?;
        _op.flops(
            4.0 * off
                .windows(2)
                .map(|w| ((w[1] - w[0]) * (w[1] - w[0])) as f64)
                .sum::<f64>()
                * c as f64,
        );
        let o = sparse::segment_attention(&q.data, &k.data, &v.data, c, &off, heads, scale)?;
        Ok(tensor(vec![n, c], o))
    }
}

/// The forward's `(o [B, Lq, H·D], lse [B·H, Lq])` handed to a backward, shape-checked.
fn saved_stats<'a>(
    op: &str,
    dims: attention::AttnDims,
    q: &CpuTensor,
    saved: Option<(&'a CpuTensor, &'a CpuTensor)>,
) -> Result<Option<(&'a [f32], &'a [f32])>> {
    let Some((o, lse)) = saved else {
        return Ok(None);
    };
    want_shape(op, "saved forward output", o, &q.shape)?;
    want_shape(
        op,
        "saved log-sum-exp",
        lse,
        &[dims.b * dims.heads, dims.lq],
    )?;
    Ok(Some((&o.data[..], &lse.data[..])))
}

/// `(rows, H·D, H, D)` of a head norm: `x [.., H·D]`, `gamma [H, D]`.
fn head_dims(op: &str, x: &CpuTensor, gamma: &CpuTensor) -> Result<(usize, usize, usize, usize)> {
    let (rows, c) = rows_last(op, "x", &x.shape)?;
    match gamma.shape[..] {
        [h, d] if h * d == c => Ok((rows, c, h, d)),
        _ => Err(Error::shape(
            op,
            format!(
                "gamma must be [H, D] with H·D = last dim of x {:?}, got {:?}",
                x.shape, gamma.shape
            ),
        )),
    }
}

/// A `[N, 27]` neighbour-table tensor back as [`sparse::Neighbours`] over `n` rows.
fn neighbours(op: &str, nbr: &CpuTensor, n: usize) -> Result<sparse::Neighbours> {
    let v = sparse::decode_index(op, "neighbours", &nbr.data, n)?;
    Ok(sparse::Neighbours {
        rows: v
            .chunks_exact(27)
            .map(|r| <[u32; 27]>::try_from(r).expect("chunks of 27"))
            .collect(),
    })
}

/// A pooling's parent list, checked against `fine` rows and its coarse count.
fn parents(op: &str, pool: &Pooling<CpuTensor>, fine: usize) -> Result<Vec<u32>> {
    if fine != pool.fine || pool.parent.shape != [pool.fine] {
        return Err(Error::shape(
            op,
            format!(
                "{fine} fine rows for a pooling of {} fine rows (parent {:?})",
                pool.fine, pool.parent.shape
            ),
        ));
    }
    let p = sparse::decode_index(op, "parent", &pool.parent.data, pool.coarse)?;
    if p.contains(&sparse::NONE) {
        return Err(Error::shape(op, "every fine row needs a parent"));
    }
    Ok(p)
}
