//! `impl Backend for GpuBackend`: shape checks and dispatch live in `ops/<family>/gpu.rs`; this
//! file only routes the trait's methods there.

use super::{GpuBackend, GpuTensor};
use crate::backend::{Act, Backend, Conv3dKind, HostData, TensorInfo};
use crate::ops::{attention, conv3d, elementwise as ew, embeddings, layout, matmul, norms, sparse};
use crate::{Error, Result};

impl GpuBackend {
    /// Absolute 3D position embedding `[res³, channels]` (see `ops::embeddings::gpu`).
    pub fn abs_pos_embedding(&self, res: usize, channels: usize) -> Result<GpuTensor> {
        embeddings::gpu::abs_pos_embedding(self, res, channels)
    }
}

impl Backend for GpuBackend {
    type Tensor = GpuTensor;

    fn name(&self) -> String {
        self.ctx.info.name.clone()
    }

    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        self.upload_host(shape, HostData::F32(data))
    }
    fn upload_weight(&self, shape: &[usize], data: HostData<'_>) -> Result<GpuTensor> {
        self.upload_host(shape, data)
    }
    fn zeros(&self, shape: &[usize]) -> Result<GpuTensor> {
        self.zeros_f32(shape)
    }
    fn download(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        self.download_f32(t)
    }
    fn flush(&self) -> Result<()> {
        self.submit()
    }
    fn reshape(&self, t: &GpuTensor, shape: &[usize]) -> Result<GpuTensor> {
        let n: usize = shape.iter().product();
        if n != t.numel() {
            return Err(Error::shape(
                "reshape",
                format!(
                    "{:?} ({} elements) to {shape:?} ({n} elements)",
                    t.shape(),
                    t.numel()
                ),
            ));
        }
        Ok(t.with_shape(shape))
    }

    fn transpose_last2(&self, x: &GpuTensor) -> Result<GpuTensor> {
        layout::gpu::transpose_last2(self, x)
    }
    fn slice_last(&self, x: &GpuTensor, start: usize, len: usize) -> Result<GpuTensor> {
        layout::gpu::slice_last(self, x, start, len)
    }
    fn concat_last(&self, xs: &[&GpuTensor]) -> Result<GpuTensor> {
        layout::gpu::concat_last(self, xs)
    }
    fn slice_batch(&self, x: &GpuTensor, start: usize, len: usize) -> Result<GpuTensor> {
        self.slice_batch_copy(x, start, len)
    }
    fn concat_batch(&self, xs: &[&GpuTensor]) -> Result<GpuTensor> {
        self.concat_batch_copy(xs)
    }

    fn add(&self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
        if a.shape() == b.shape() && self.oversized(&[a]) {
            let c = a.rows_cols().1;
            return self.by_rows("add", &[a, b], c, &|v| ew::gpu::add(self, &v[0], &v[1]));
        }
        ew::gpu::add(self, a, b)
    }
    fn axpby(&self, alpha: f32, a: &GpuTensor, beta: f32, b: &GpuTensor) -> Result<GpuTensor> {
        if a.shape() == b.shape() && self.oversized(&[a]) {
            let c = a.rows_cols().1;
            return self.by_rows("axpby", &[a, b], c, &|v| {
                ew::gpu::axpby(self, alpha, &v[0], beta, &v[1])
            });
        }
        ew::gpu::axpby(self, alpha, a, beta, b)
    }
    fn mul(&self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
        if a.shape() == b.shape() && self.oversized(&[a]) {
            let c = a.rows_cols().1;
            return self.by_rows("mul", &[a, b], c, &|v| ew::gpu::mul(self, &v[0], &v[1]));
        }
        ew::gpu::mul(self, a, b)
    }
    fn scale(&self, x: &GpuTensor, s: f32) -> Result<GpuTensor> {
        if self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("scale", &[x], c, &|v| ew::gpu::scale(self, &v[0], s));
        }
        ew::gpu::scale(self, x, s)
    }
    fn act(&self, act: Act, x: &GpuTensor) -> Result<GpuTensor> {
        if self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("act", &[x], c, &|v| ew::gpu::act(self, act, &v[0]));
        }
        ew::gpu::act(self, act, x)
    }
    fn act_backward(&self, act: Act, x: &GpuTensor, dy: &GpuTensor) -> Result<GpuTensor> {
        if x.shape() == dy.shape() && self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("act_backward", &[x, dy], c, &|v| {
                ew::gpu::act_backward(self, act, &v[0], &v[1])
            });
        }
        ew::gpu::act_backward(self, act, x, dy)
    }
    fn modulate(&self, x: &GpuTensor, shift: &GpuTensor, scale: &GpuTensor) -> Result<GpuTensor> {
        // one batch element ([1, L, C] with [1, C] shift/scale): rows are independent
        if x.shape().first() == Some(&1) && x.shape().len() == 3 && self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("modulate", &[x], c, &|v| {
                let n = v[0].rows_cols().0;
                ew::gpu::modulate(self, &v[0].with_shape(&[1, n, c]), shift, scale)
            });
        }
        ew::gpu::modulate(self, x, shift, scale)
    }
    fn modulate_backward(&self, dy: &GpuTensor, scale: &GpuTensor) -> Result<GpuTensor> {
        ew::gpu::modulate_backward(self, dy, scale)
    }
    fn gated_residual(&self, x: &GpuTensor, gate: &GpuTensor, h: &GpuTensor) -> Result<GpuTensor> {
        if x.shape().first() == Some(&1)
            && x.shape().len() == 3
            && x.shape() == h.shape()
            && self.oversized(&[x])
        {
            let c = x.rows_cols().1;
            return self.by_rows("gated_residual", &[x, h], c, &|v| {
                let n = v[0].rows_cols().0;
                let s = [1, n, c];
                ew::gpu::gated_residual(self, &v[0].with_shape(&s), gate, &v[1].with_shape(&s))
            });
        }
        ew::gpu::gated_residual(self, x, gate, h)
    }
    fn gate_backward(&self, dy: &GpuTensor, gate: &GpuTensor) -> Result<GpuTensor> {
        ew::gpu::gate_backward(self, dy, gate)
    }
    fn dot(&self, a: &GpuTensor, b: &GpuTensor) -> Result<f32> {
        ew::gpu::dot(self, a, b)
    }

    fn linear(&self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>) -> Result<GpuTensor> {
        self.linear_fused(x, w, b, None)
    }
    fn linear_act(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        act: Act,
    ) -> Result<GpuTensor> {
        self.linear_fused(x, w, b, Some(act))
    }
    fn linear_backward(&self, dy: &GpuTensor, w: &GpuTensor) -> Result<GpuTensor> {
        let ws = w.shape();
        if ws.len() == 2 && dy.shape().last() == Some(&ws[0]) && !self.oversized(&[w]) {
            let mut os = dy.shape().to_vec();
            *os.last_mut().expect("rank ≥ 1") = ws[1];
            if self.oversized(&[dy]) || self.oversized_shape(&os) {
                return self.by_rows("linear_backward", &[dy], ws[1], &|v| {
                    matmul::gpu::linear_backward(self, &v[0], w)
                });
            }
        }
        matmul::gpu::linear_backward(self, dy, w)
    }
    fn linear_backward_weight(
        &self,
        dy: &GpuTensor,
        x: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor)> {
        if dy.rows_cols().0 == x.rows_cols().0 && self.oversized(&[dy, x]) {
            let mut p = self.sum_by_rows("linear_backward_weight", &[dy, x], &|v| {
                let (dw, db) = matmul::gpu::linear_backward_weight(self, &v[0], &v[1])?;
                Ok(vec![dw, db])
            })?;
            let db = p.pop().expect("two parts");
            let dw = p.pop().expect("two parts");
            return Ok((dw, db));
        }
        matmul::gpu::linear_backward_weight(self, dy, x)
    }

    fn layer_norm(
        &self,
        x: &GpuTensor,
        w: Option<&GpuTensor>,
        b: Option<&GpuTensor>,
        eps: f32,
    ) -> Result<GpuTensor> {
        if self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("layer_norm", &[x], c, &|v| {
                norms::gpu::layer_norm(self, &v[0], w, b, eps)
            });
        }
        norms::gpu::layer_norm(self, x, w, b, eps)
    }
    fn layer_norm_backward(
        &self,
        x: &GpuTensor,
        w: Option<&GpuTensor>,
        dy: &GpuTensor,
        eps: f32,
    ) -> Result<GpuTensor> {
        if x.shape() == dy.shape() && self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("layer_norm_backward", &[x, dy], c, &|v| {
                norms::gpu::layer_norm_backward(self, &v[0], w, &v[1], eps)
            });
        }
        norms::gpu::layer_norm_backward(self, x, w, dy, eps)
    }
    fn layer_norm_backward_weight(
        &self,
        x: &GpuTensor,
        dy: &GpuTensor,
        eps: f32,
    ) -> Result<(GpuTensor, GpuTensor)> {
        if x.shape() == dy.shape() && self.oversized(&[x]) {
            let mut p = self.sum_by_rows("layer_norm_backward_weight", &[x, dy], &|v| {
                let (dw, db) = norms::gpu::layer_norm_backward_weight(self, &v[0], &v[1], eps)?;
                Ok(vec![dw, db])
            })?;
            let db = p.pop().expect("two parts");
            let dw = p.pop().expect("two parts");
            return Ok((dw, db));
        }
        norms::gpu::layer_norm_backward_weight(self, x, dy, eps)
    }
    fn channel_layer_norm(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: &GpuTensor,
        eps: f32,
    ) -> Result<GpuTensor> {
        norms::gpu::channel_layer_norm(self, x, w, b, eps)
    }
    fn channel_layer_norm_backward(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        dy: &GpuTensor,
        eps: f32,
    ) -> Result<GpuTensor> {
        norms::gpu::channel_layer_norm_backward(self, x, w, dy, eps)
    }
    fn channel_layer_norm_backward_weight(
        &self,
        x: &GpuTensor,
        dy: &GpuTensor,
        eps: f32,
    ) -> Result<(GpuTensor, GpuTensor)> {
        norms::gpu::channel_layer_norm_backward_weight(self, x, dy, eps)
    }
    fn head_l2_norm(&self, x: &GpuTensor, gamma: &GpuTensor) -> Result<GpuTensor> {
        if self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("head_l2_norm", &[x], c, &|v| {
                norms::gpu::head_l2_norm(self, &v[0], gamma)
            });
        }
        norms::gpu::head_l2_norm(self, x, gamma)
    }
    fn head_l2_norm_backward(
        &self,
        x: &GpuTensor,
        gamma: &GpuTensor,
        dy: &GpuTensor,
    ) -> Result<GpuTensor> {
        if x.shape() == dy.shape() && self.oversized(&[x]) {
            let c = x.rows_cols().1;
            return self.by_rows("head_l2_norm_backward", &[x, dy], c, &|v| {
                norms::gpu::head_l2_norm_backward(self, &v[0], gamma, &v[1])
            });
        }
        norms::gpu::head_l2_norm_backward(self, x, gamma, dy)
    }

    fn attention(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        heads: usize,
        key_bias: Option<&GpuTensor>,
        scale: f32,
    ) -> Result<GpuTensor> {
        if self.oversized(&[q, k, v]) {
            return self.attention_chunked(q, k, v, heads, key_bias, scale);
        }
        attention::gpu::attention(self, q, k, v, heads, key_bias, scale)
    }
    fn attention_backward(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        heads: usize,
        key_bias: Option<&GpuTensor>,
        scale: f32,
        dy: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor, GpuTensor)> {
        attention::gpu::attention_backward(self, q, k, v, heads, key_bias, scale, dy)
    }

    fn conv3d(
        &self,
        kind: Conv3dKind,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        conv3d::gpu::conv3d(self, kind, x, w, b)
    }
    fn conv3d_backward(
        &self,
        kind: Conv3dKind,
        dy: &GpuTensor,
        w: &GpuTensor,
        in_shape: &[usize],
    ) -> Result<GpuTensor> {
        conv3d::gpu::conv3d_backward(self, kind, dy, w, in_shape)
    }
    fn conv3d_backward_weight(
        &self,
        kind: Conv3dKind,
        dy: &GpuTensor,
        x: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor)> {
        conv3d::gpu::conv3d_backward_weight(self, kind, dy, x)
    }
    fn pixel_shuffle3d(&self, x: &GpuTensor) -> Result<GpuTensor> {
        conv3d::gpu::pixel_shuffle3d(self, x)
    }
    fn pixel_unshuffle3d(&self, x: &GpuTensor) -> Result<GpuTensor> {
        conv3d::gpu::pixel_unshuffle3d(self, x)
    }

    fn timestep_embedding(&self, t: &[f32], dim: usize) -> Result<GpuTensor> {
        embeddings::gpu::timestep_embedding(self, t, dim)
    }

    fn pair_energy(
        &self,
        kind: crate::ops::guidance::PairKind,
        x: &GpuTensor,
        y: &GpuTensor,
        pairs: &crate::backend::PairSet<GpuTensor>,
    ) -> Result<(GpuTensor, GpuTensor)> {
        crate::ops::guidance::gpu::pair_energy(self, kind, x, y, pairs)
    }

    fn subm_conv3(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        nbr: &GpuTensor,
    ) -> Result<GpuTensor> {
        let co = w.shape().first().copied().unwrap_or(0);
        if self.oversized(&[x, nbr]) || self.oversized_shape(&[x.rows_cols().0, co]) {
            let mut ins = vec![x, w, nbr];
            ins.extend(b);
            return sparse::gpu::on_host(self, "subm_conv3", &ins, |cpu, t| {
                cpu.subm_conv3(&t[0], &t[1], t.get(3), &t[2])
            });
        }
        sparse::gpu::subm_conv3(self, x, w, b, nbr)
    }
    fn subm_conv3_backward(
        &self,
        dy: &GpuTensor,
        w: &GpuTensor,
        nbr: &GpuTensor,
    ) -> Result<GpuTensor> {
        let ci = w.shape().last().copied().unwrap_or(0);
        if self.oversized(&[dy, nbr]) || self.oversized_shape(&[dy.rows_cols().0, ci]) {
            return sparse::gpu::on_host(self, "subm_conv3_backward", &[dy, w, nbr], |cpu, t| {
                cpu.subm_conv3_backward(&t[0], &t[1], &t[2])
            });
        }
        sparse::gpu::subm_conv3_backward(self, dy, w, nbr)
    }
    fn gather_rows(&self, x: &GpuTensor, idx: &GpuTensor) -> Result<GpuTensor> {
        if self.oversized(&[x, idx]) || self.oversized_shape(&[idx.numel(), x.rows_cols().1]) {
            return sparse::gpu::on_host(self, "gather_rows", &[x, idx], |cpu, t| {
                cpu.gather_rows(&t[0], &t[1])
            });
        }
        sparse::gpu::gather_rows(self, x, idx)
    }
    fn sparse_pool(
        &self,
        x: &GpuTensor,
        pool: &crate::backend::Pooling<GpuTensor>,
        mean: bool,
    ) -> Result<GpuTensor> {
        let c = x.rows_cols().1;
        if self.oversized(&[x, &pool.parent, &pool.members])
            || self.oversized_shape(&[pool.coarse, c])
        {
            return sparse::gpu::pooling_on_host(self, "sparse_pool", x, pool, |cpu, x, p| {
                cpu.sparse_pool(x, p, mean)
            });
        }
        sparse::gpu::sparse_pool(self, x, pool, mean)
    }
    fn sparse_unpool(
        &self,
        y: &GpuTensor,
        pool: &crate::backend::Pooling<GpuTensor>,
        mean: bool,
    ) -> Result<GpuTensor> {
        let c = y.rows_cols().1;
        if self.oversized(&[y, &pool.parent, &pool.members])
            || self.oversized_shape(&[pool.fine, c])
        {
            return sparse::gpu::pooling_on_host(self, "sparse_unpool", y, pool, |cpu, y, p| {
                cpu.sparse_unpool(y, p, mean)
            });
        }
        sparse::gpu::sparse_unpool(self, y, pool, mean)
    }
    fn sparse_group_norm(
        &self,
        x: &GpuTensor,
        offsets: &GpuTensor,
        groups: usize,
        w: Option<&GpuTensor>,
        b: Option<&GpuTensor>,
        eps: f32,
    ) -> Result<GpuTensor> {
        if self.oversized(&[x]) {
            let mut ins = vec![x, offsets];
            let (hw, hb) = (w.is_some(), b.is_some());
            ins.extend(w);
            ins.extend(b);
            return sparse::gpu::on_host(self, "sparse_group_norm", &ins, |cpu, t| {
                let wt = hw.then(|| &t[2]);
                let bt = hb.then(|| &t[if hw { 3 } else { 2 }]);
                cpu.sparse_group_norm(&t[0], &t[1], groups, wt, bt, eps)
            });
        }
        sparse::gpu::sparse_group_norm(self, x, offsets, groups, w, b, eps)
    }
    fn segment_attention(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        offsets: &GpuTensor,
        heads: usize,
        scale: f32,
    ) -> Result<GpuTensor> {
        if self.oversized(&[q, k, v]) {
            return sparse::gpu::on_host(
                self,
                "segment_attention",
                &[q, k, v, offsets],
                |cpu, t| cpu.segment_attention(&t[0], &t[1], &t[2], &t[3], heads, scale),
            );
        }
        sparse::gpu::segment_attention(self, q, k, v, offsets, heads, scale)
    }

    fn sync(&self) -> Result<()> {
        GpuBackend::sync(self)
    }

    fn memory_stats(&self) -> Option<(u64, u64)> {
        Some(self.memory())
    }

    fn reset_peak_memory(&self) {
        self.reset_peak();
    }

    fn trim_memory(&self) {
        self.trim_pool();
    }
}

impl GpuBackend {
    /// `act(x·Wᵀ + b)` (`act` None: the plain linear), by row windows when x or y exceeds one
    /// storage binding.
    fn linear_fused(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        act: Option<Act>,
    ) -> Result<GpuTensor> {
        let path = self.matmul_path();
        let ws = w.shape();
        if ws.len() == 2 && x.shape().last() == Some(&ws[1]) && !self.oversized(&[w]) {
            let mut os = x.shape().to_vec();
            *os.last_mut().expect("rank ≥ 1") = ws[0];
            if self.oversized(&[x]) || self.oversized_shape(&os) {
                return self.by_rows("linear", &[x], ws[0], &|v| {
                    matmul::gpu::linear_act_with(self, path, &v[0], w, b, act)
                });
            }
        }
        matmul::gpu::linear_act_with(self, path, x, w, b, act)
    }
}
