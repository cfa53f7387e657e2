//! Ops on tensors larger than one storage binding.
//!
//! A buffer may be as large as the adapter's `max_buffer_size`, but a kernel can only bind
//! `max_storage_buffer_binding_size` bytes of it at once (128 MiB on llvmpipe and on many
//! Vulkan drivers). Row-local ops (every output row depends only on the same row of the split
//! inputs: linear, activations, same-shape elementwise ops, LayerNorm, the linear backward)
//! and attention (rows = queries of one batch element) therefore run chunk by chunk: the split
//! inputs are bound as row windows of their buffers (`GpuTensor::offset`, aligned to
//! `min_storage_buffer_offset_alignment`), each chunk's result is a tensor of its own, and a
//! buffer copy (not limited by the binding size) places it in the full output. Weight-gradient
//! reductions over rows (`dW = Σ_rows dyᵀ·x`) sum the chunks' partial results instead.

use super::{GpuBackend, GpuTensor};
use crate::backend::{DType, TensorInfo};
use crate::{Error, Result};

impl GpuBackend {
    /// The largest binding a kernel may use: the adapter's `max_storage_buffer_binding_size`,
    /// or the lower limit set by [`set_binding_limit`](Self::set_binding_limit).
    pub fn max_binding(&self) -> u64 {
        let a = self.ctx.limits.max_storage_buffer_binding_size;
        match self.binding_limit.get() {
            Some(l) => l.min(a),
            None => a,
        }
    }

    /// Pretend the adapter binds at most `bytes` per storage binding (`None`: its own limit),
    /// so the chunked paths can be tested on small tensors.
    pub fn set_binding_limit(&self, bytes: Option<u64>) {
        self.binding_limit.set(bytes);
    }

    /// Whether any of `ts` is too large to bind.
    pub(crate) fn oversized(&self, ts: &[&GpuTensor]) -> bool {
        let m = self.max_binding();
        ts.iter().any(|t| t.byte_len() > m)
    }

    /// Whether a tensor of `shape` (f32) would be too large to bind.
    pub(crate) fn oversized_shape(&self, shape: &[usize]) -> bool {
        shape.iter().product::<usize>() as u64 * 4 > self.max_binding()
    }

    /// Rows `r0 .. r0 + n` (rows = all dims but the last) of an f32 tensor as a `[n, cols]`
    /// tensor: a window on its buffer when the window starts on an aligned offset, else a copy.
    fn window(&self, t: &GpuTensor, r0: usize, n: usize) -> Result<GpuTensor> {
        let (_, c) = t.rows_cols();
        let view = GpuTensor {
            buf: t.buf.clone(),
            offset: t.offset + r0 * c,
            shape: vec![n, c],
            dtype: t.dtype,
        };
        let align = self.ctx.limits.min_storage_buffer_offset_alignment.max(4) as u64;
        if view.byte_offset().is_multiple_of(align) {
            return Ok(view);
        }
        let y = self.alloc("window", &[n, c])?;
        self.copy_into(&view, &y, 0)?;
        Ok(y)
    }

    /// Rows per chunk so that every tensor with `cols` f32 columns stays within one binding and
    /// every chunk starts on an aligned byte offset.
    fn rows_per_chunk(&self, op: &str, cols: &[usize]) -> Result<usize> {
        let align = self.ctx.limits.min_storage_buffer_offset_alignment.max(4) as usize;
        let maxb = self.max_binding() as usize;
        let widest = cols.iter().copied().max().unwrap_or(1).max(1);
        // rows must be a multiple of `step` for every row window to start aligned
        let step = cols.iter().fold(1usize, |acc, &c| {
            let bytes = (c * 4).max(1);
            let need = align / gcd(align, bytes);
            lcm(acc, need)
        });
        let rows = (maxb / (widest * 4)) / step * step;
        if rows == 0 {
            return Err(Error::gpu(format!(
                "{op}: a chunk of {step} rows of {widest} f32 values exceeds this adapter's \
                 max_storage_buffer_binding_size {maxb}; the op cannot be split further"
            )));
        }
        Ok(rows)
    }

    /// [`Backend::slice_batch`](crate::backend::Backend::slice_batch) by one buffer copy (no
    /// binding, so any size): f32 tensors only.
    pub(crate) fn slice_batch_copy(
        &self,
        x: &GpuTensor,
        start: usize,
        len: usize,
    ) -> Result<GpuTensor> {
        let shape = crate::backend::batch_slice_shape(x.shape(), start, len)?;
        if x.dtype != DType::F32 {
            return Err(Error::shape(
                "slice_batch",
                format!("{:?} is {:?}; f32 only", x.shape(), x.dtype),
            ));
        }
        let per = x.numel() / x.shape()[0];
        let view = GpuTensor {
            buf: x.buf.clone(),
            offset: x.offset + start * per,
            shape: shape.clone(),
            dtype: x.dtype,
        };
        let y = self.alloc("slice_batch", &shape)?;
        self.copy_into(&view, &y, 0)?;
        Ok(y)
    }

    /// [`Backend::concat_batch`](crate::backend::Backend::concat_batch) by buffer copies: f32
    /// tensors only.
    pub(crate) fn concat_batch_copy(&self, xs: &[&GpuTensor]) -> Result<GpuTensor> {
        let shape = crate::backend::batch_concat_shape(xs.iter().map(|x| x.shape()))?;
        if let Some(x) = xs.iter().find(|x| x.dtype != DType::F32) {
            return Err(Error::shape(
                "concat_batch",
                format!("{:?} is {:?}; f32 only", x.shape(), x.dtype),
            ));
        }
        let y = self.alloc("concat_batch", &shape)?;
        let mut at = 0;
        for x in xs {
            self.copy_into(x, &y, at)?;
            at += x.numel();
        }
        Ok(y)
    }

    /// Copy all of `src` into `dst` starting at element `at` (f32 words) of `dst`'s window.
    fn copy_into(&self, src: &GpuTensor, dst: &GpuTensor, at: usize) -> Result<()> {
        let mut rec = self.rec.borrow_mut();
        rec.pass = None;
        let enc = self.encoder(&mut rec);
        enc.copy_buffer_to_buffer(
            src.buffer(),
            src.byte_offset(),
            dst.buffer(),
            dst.byte_offset() + at as u64 * 4,
            src.byte_len(),
        );
        Ok(())
    }

    /// Check that `split` are f32 tensors with the same row count and walk their row chunks
    /// (at most one binding each, `extra_cols` more columns also counted): `f(r0, windows)` per
    /// chunk. Returns the row count.
    fn for_each_chunk(
        &self,
        op: &str,
        split: &[&GpuTensor],
        extra_cols: Option<usize>,
        f: &mut dyn FnMut(usize, &[GpuTensor]) -> Result<()>,
    ) -> Result<usize> {
        let first = split
            .first()
            .ok_or_else(|| Error::gpu(format!("{op}: nothing to split")))?;
        let (rows, _) = first.rows_cols();
        for t in split {
            if t.dtype != DType::F32 || t.rows_cols().0 != rows {
                return Err(Error::shape(
                    op,
                    format!(
                        "cannot split {:?} ({:?}) by the {rows} rows of {:?}",
                        t.shape(),
                        t.dtype,
                        first.shape()
                    ),
                ));
            }
        }
        let mut cols: Vec<usize> = split.iter().map(|t| t.rows_cols().1).collect();
        cols.extend(extra_cols);
        let chunk = self.rows_per_chunk(op, &cols)?;
        let mut r0 = 0;
        while r0 < rows {
            let n = chunk.min(rows - r0);
            let views = split
                .iter()
                .map(|t| self.window(t, r0, n))
                .collect::<Result<Vec<_>>>()?;
            f(r0, &views)?;
            r0 += n;
        }
        Ok(rows)
    }

    /// Run a row-local op chunk by chunk: `split` tensors (f32, same row count) are cut into row
    /// windows and passed to `f` in order; `f` returns the chunk's `[rows, out_cols]` result,
    /// which lands in the full `[.., out_cols]` output (the first split tensor's leading dims).
    pub(crate) fn by_rows(
        &self,
        op: &str,
        split: &[&GpuTensor],
        out_cols: usize,
        f: &dyn Fn(&[GpuTensor]) -> Result<GpuTensor>,
    ) -> Result<GpuTensor> {
        let mut out_shape = split
            .first()
            .map(|t| t.shape().to_vec())
            .unwrap_or_default();
        match out_shape.last_mut() {
            Some(l) => *l = out_cols,
            None => out_shape.push(out_cols),
        }
        let out = self.alloc(op, &out_shape)?;
        self.for_each_chunk(op, split, Some(out_cols), &mut |r0, views| {
            let n = views[0].rows_cols().0;
            let y = f(views)?;
            if y.numel() != n * out_cols || y.dtype != DType::F32 {
                return Err(Error::gpu(format!(
                    "{op}: chunk result {:?} is not [{n}, {out_cols}] f32",
                    y.shape()
                )));
            }
            self.copy_into(&y, &out, r0 * out_cols)
        })?;
        Ok(out)
    }

    /// Sum over row chunks of a reduction (`f` gets the row windows of `split` and returns
    /// partial results of fixed shapes, which are added up).
    pub(crate) fn sum_by_rows(
        &self,
        op: &str,
        split: &[&GpuTensor],
        f: &dyn Fn(&[GpuTensor]) -> Result<Vec<GpuTensor>>,
    ) -> Result<Vec<GpuTensor>> {
        let mut acc: Option<Vec<GpuTensor>> = None;
        self.for_each_chunk(op, split, None, &mut |_, views| {
            let parts = f(views)?;
            acc = Some(match acc.take() {
                None => parts,
                Some(a) => a
                    .iter()
                    .zip(&parts)
                    .map(|(x, y)| crate::ops::elementwise::gpu::add(self, x, y))
                    .collect::<Result<Vec<_>>>()?,
            });
            Ok(())
        })?;
        acc.ok_or_else(|| Error::shape(op, "nothing to sum: no rows"))
    }

    /// Attention with tensors too large to bind: one batch element at a time, and within it
    /// query-row chunks (keys, values and the key bias of one batch element must fit).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn attention_chunked(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        heads: usize,
        key_bias: Option<&GpuTensor>,
        scale: f32,
    ) -> Result<GpuTensor> {
        let op = "attention";
        let (qs, ks) = (q.shape(), k.shape());
        if qs.len() != 3 || ks.len() != 3 || v.shape() != ks || qs[0] != ks[0] || qs[2] != ks[2] {
            return Err(Error::shape(
                op,
                format!(
                    "q {qs:?}, k {ks:?}, v {:?} must be [B, L, C] alike",
                    v.shape()
                ),
            ));
        }
        let (b, lq, c) = (qs[0], qs[1], qs[2]);
        let lk = ks[1];
        let out = self.alloc(op, qs)?;
        for bi in 0..b {
            let kb = self.window(k, bi * lk, lk)?.with_shape(&[1, lk, c]);
            let vb = self.window(v, bi * lk, lk)?.with_shape(&[1, lk, c]);
            let biasb = match key_bias {
                Some(t) => Some(self.window(&t.with_shape(&[b, lk]), bi, 1)?),
                None => None,
            };
            if self.oversized(&[&kb, &vb]) {
                return Err(Error::gpu(format!(
                    "{op}: keys [{lk}, {c}] of one batch element exceed max_storage_buffer_binding_size {}",
                    self.max_binding()
                )));
            }
            let qb = self.window(q, bi * lq, lq)?;
            let y = self.by_rows(op, &[&qb], c, &|w| {
                let n = w[0].rows_cols().0;
                let qq = w[0].with_shape(&[1, n, c]);
                crate::ops::attention::gpu::attention(
                    self,
                    &qq,
                    &kb,
                    &vb,
                    heads,
                    biasb.as_ref(),
                    scale,
                )
            })?;
            self.copy_into(&y, &out, bi * lq * c)?;
        }
        Ok(out)
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}
