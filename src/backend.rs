//! The backend seam: models are written once against [`Backend`], and run on the GPU
//! ([`crate::gpu::GpuBackend`], WGSL kernels through wgpu) or on the CPU reference
//! ([`crate::ops::CpuBackend`], the plain-Rust references of the same maths). A parity test can then
//! compare whole models as well as single ops.
//!
//! Conventions shared by every op:
//! - Activations are f32. Weight tensors (the `w`, `b`, `gamma` arguments) may be stored as f16 (the
//!   checkpoint's F16 tensors stay f16 on the GPU) or f32; they are read as f32 exactly.
//! - Shapes are row-major, PyTorch order. "Rows" = the product of all dims but the last.
//! - Every op checks its input shapes and returns [`Error::Shape`](crate::Error) naming the op and
//!   the shapes instead of panicking.
//! - Backward ops return gradients w.r.t. their inputs (`*_backward`) and, where the op has weights,
//!   w.r.t. the weights (`*_backward_weight`).

use crate::{Error, Result};

/// Storage type of a tensor's elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
}

/// Host-side data for an upload of weights, as it sits in a checkpoint (already converted from
/// BF16 where the file had BF16, since no kernel reads BF16).
#[derive(Clone, Copy, Debug)]
pub enum HostData<'a> {
    F32(&'a [f32]),
    F16(&'a [half::f16]),
}

impl HostData<'_> {
    pub fn len(&self) -> usize {
        match self {
            HostData::F32(d) => d.len(),
            HostData::F16(d) => d.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn dtype(&self) -> DType {
        match self {
            HostData::F32(_) => DType::F32,
            HostData::F16(_) => DType::F16,
        }
    }
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            HostData::F32(d) => d.to_vec(),
            HostData::F16(d) => d.iter().map(|v| v.to_f32()).collect(),
        }
    }
}

/// What every backend tensor can tell about itself.
pub trait TensorInfo: Clone {
    fn shape(&self) -> &[usize];
    fn dtype(&self) -> DType;
    fn numel(&self) -> usize {
        self.shape().iter().product()
    }
}

/// The two 3D convolutions stage 1 uses. Weights are PyTorch Conv3d layout
/// `[out, in, k, k, k]`, cross-correlation, zero padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Conv3dKind {
    /// kernel 3, stride 1, padding 1: `[B,Ci,D,H,W] → [B,Co,D,H,W]`.
    K3P1,
    /// kernel 2, stride 2, padding 0: `[B,Ci,D,H,W] → [B,Co,D/2,H/2,W/2]` (D, H, W even).
    K2S2,
}

impl Conv3dKind {
    pub fn kernel(self) -> usize {
        match self {
            Conv3dKind::K3P1 => 3,
            Conv3dKind::K2S2 => 2,
        }
    }
}

/// Unary activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Act {
    /// x·σ(x)
    Silu,
    /// 0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))  (TRELLIS's MLP)
    GeluTanh,
    /// 0.5·x·(1 + erf(x/√2))  (DINOv2's MLP)
    GeluErf,
    /// 1/(1 + e^(−x))
    Sigmoid,
}

/// The op set the models, the sampler and the guidance energies are written against.
///
/// All methods take `&self`; a GPU backend records into an internal command encoder and submits
/// on [`Backend::download`] or [`Backend::flush`], so a whole forward is one submit.
pub trait Backend {
    type Tensor: TensorInfo;

    /// Short name for messages ("cpu", or the adapter name).
    fn name(&self) -> String;

    // ---- data movement -------------------------------------------------------------------
    /// Upload f32 activations of `shape` (`data.len()` must equal the product of `shape`).
    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<Self::Tensor>;
    /// Upload a weight tensor, keeping f16 as f16 where the backend can read it.
    fn upload_weight(&self, shape: &[usize], data: HostData<'_>) -> Result<Self::Tensor>;
    /// [`Backend::upload_weight`] of a tensor the caller gives up: the CPU backend keeps an f32
    /// vector as it is instead of copying it (so a model built from owned host weights does not
    /// hold them twice); other backends upload and drop it.
    fn upload_weight_owned(
        &self,
        shape: &[usize],
        data: crate::weights::HostTensor,
    ) -> Result<Self::Tensor> {
        self.upload_weight(shape, data.as_host_data())
    }
    fn zeros(&self, shape: &[usize]) -> Result<Self::Tensor>;
    /// Read a tensor back as f32 (flushes pending work).
    fn download(&self, t: &Self::Tensor) -> Result<Vec<f32>>;
    /// `(bytes allocated now, peak bytes)` of device memory held by tensors, where the backend
    /// tracks it (the GPU backend does; the CPU reference returns `None`).
    fn memory_stats(&self) -> Option<(u64, u64)> {
        None
    }
    /// Reset the peak of [`Backend::memory_stats`] to the current allocation.
    fn reset_peak_memory(&self) {}
    /// Release cached free device memory (the GPU backend's buffer pool, which reuses buffers
    /// of the same size only): called between pipeline stages whose tensors differ in size, so
    /// one stage's leftovers do not add to the next stage's peak. No-op on the CPU.
    fn trim_memory(&self) {}
    /// Submit pending work (no-op on the CPU).
    fn flush(&self) -> Result<()> {
        Ok(())
    }
    /// Submit pending work and wait until the device has finished it (for stage timings).
    fn sync(&self) -> Result<()> {
        self.flush()
    }
    /// The same data under another shape with the same element count (no copy where possible).
    fn reshape(&self, t: &Self::Tensor, shape: &[usize]) -> Result<Self::Tensor>;

    // ---- layout --------------------------------------------------------------------------
    /// `[B, C, N] → [B, N, C]` (N = product of the trailing spatial dims of a `[B,C,D,H,W]`
    /// volume; pass the volume reshaped to `[B, C, N]`). Its own inverse with C and N swapped.
    fn transpose_last2(&self, x: &Self::Tensor) -> Result<Self::Tensor>;
    /// `x[..., start .. start+len]` along the last dim.
    fn slice_last(&self, x: &Self::Tensor, start: usize, len: usize) -> Result<Self::Tensor>;
    /// Concatenate along the last dim (all leading dims equal).
    fn concat_last(&self, xs: &[&Self::Tensor]) -> Result<Self::Tensor>;
    /// `x[start .. start+len, ...]` along the first (batch) dim. Default: a flat
    /// [`slice_last`](Self::slice_last) of `x` viewed as `[1, numel]`.
    fn slice_batch(&self, x: &Self::Tensor, start: usize, len: usize) -> Result<Self::Tensor> {
        let shape = batch_slice_shape(x.shape(), start, len)?;
        let per = x.numel() / x.shape()[0];
        let flat = self.reshape(x, &[1, x.numel()])?;
        let y = self.slice_last(&flat, start * per, len * per)?;
        self.reshape(&y, &shape)
    }
    /// Concatenate along the first (batch) dim (all other dims equal). Default: a flat
    /// [`concat_last`](Self::concat_last) of the inputs viewed as `[1, numel]`.
    fn concat_batch(&self, xs: &[&Self::Tensor]) -> Result<Self::Tensor> {
        let shape = batch_concat_shape(xs.iter().map(|x| x.shape()))?;
        let flat = xs
            .iter()
            .map(|x| self.reshape(x, &[1, x.numel()]))
            .collect::<Result<Vec<_>>>()?;
        let y = self.concat_last(&flat.iter().collect::<Vec<_>>())?;
        self.reshape(&y, &shape)
    }

    // ---- elementwise ---------------------------------------------------------------------
    /// `a + b`, where `b`'s shape equals `a`'s or is a suffix of it (broadcast over leading dims).
    fn add(&self, a: &Self::Tensor, b: &Self::Tensor) -> Result<Self::Tensor>;
    /// `α·a + β·b` (same shapes).
    fn axpby(
        &self,
        alpha: f32,
        a: &Self::Tensor,
        beta: f32,
        b: &Self::Tensor,
    ) -> Result<Self::Tensor>;
    /// `a ⊙ b` (same shapes).
    fn mul(&self, a: &Self::Tensor, b: &Self::Tensor) -> Result<Self::Tensor>;
    /// `s·x`.
    fn scale(&self, x: &Self::Tensor, s: f32) -> Result<Self::Tensor>;
    fn act(&self, act: Act, x: &Self::Tensor) -> Result<Self::Tensor>;
    /// `dy ⊙ act'(x)`.
    fn act_backward(&self, act: Act, x: &Self::Tensor, dy: &Self::Tensor) -> Result<Self::Tensor>;
    /// adaLN modulate: `x [B, L, C]`, `shift`, `scale` `[B, C]` → `x·(1 + scale) + shift`.
    fn modulate(
        &self,
        x: &Self::Tensor,
        shift: &Self::Tensor,
        scale: &Self::Tensor,
    ) -> Result<Self::Tensor>;
    /// Gradient of [`Backend::modulate`] w.r.t. x: `dy·(1 + scale)`.
    fn modulate_backward(&self, dy: &Self::Tensor, scale: &Self::Tensor) -> Result<Self::Tensor>;
    /// Gated residual: `x [B, L, C] + gate [B, C] ⊙ h [B, L, C]`.
    fn gated_residual(
        &self,
        x: &Self::Tensor,
        gate: &Self::Tensor,
        h: &Self::Tensor,
    ) -> Result<Self::Tensor>;
    /// `gate [B, C] ⊙ dy [B, L, C]` — the gradient of the gated residual w.r.t. h
    /// (w.r.t. x it is dy itself).
    fn gate_backward(&self, dy: &Self::Tensor, gate: &Self::Tensor) -> Result<Self::Tensor>;
    /// Sum of all elements of each tensor, `Σ a ⊙ b` (read back; for energies and tests).
    fn dot(&self, a: &Self::Tensor, b: &Self::Tensor) -> Result<f32>;

    // ---- matmul --------------------------------------------------------------------------
    /// `y = x·Wᵀ + b`: `x [.., in]`, `w [out, in]` (PyTorch Linear), `b [out]` → `[.., out]`.
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// `y = act(x·Wᵀ + b)`, forward only (a backward needs the pre-activation). Backends that can
    /// apply the activation in the matmul's epilogue override this to save the pass over y.
    fn linear_act(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        act: Act,
    ) -> Result<Self::Tensor> {
        let y = self.linear(x, w, b)?;
        self.act(act, &y)
    }
    /// `x + gate ⊙ (h·Wᵀ + b)`: a linear's output added to the residual stream through a gate
    /// (`x [B, L, out]`, `gate [B, out]`, `h [B, L, in]`, `w [out, in]`), forward only; the same
    /// as [`Backend::gated_residual`] of [`Backend::linear`]. Backends that can apply the residual
    /// in the matmul's epilogue override this to save the pass and the linear's own output.
    fn linear_gated_residual(
        &self,
        x: &Self::Tensor,
        gate: &Self::Tensor,
        h: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor> {
        let o = self.linear(h, w, b)?;
        self.gated_residual(x, gate, &o)
    }
    /// `dX = dY·W`.
    fn linear_backward(&self, dy: &Self::Tensor, w: &Self::Tensor) -> Result<Self::Tensor>;
    /// `(dW = dYᵀ·X, db = Σ_rows dY)`, both f32.
    fn linear_backward_weight(
        &self,
        dy: &Self::Tensor,
        x: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor)>;

    // ---- norms ---------------------------------------------------------------------------
    /// LayerNorm over the last dim, biased variance, optional affine `w`, `b` `[C]`.
    fn layer_norm(
        &self,
        x: &Self::Tensor,
        w: Option<&Self::Tensor>,
        b: Option<&Self::Tensor>,
        eps: f32,
    ) -> Result<Self::Tensor>;
    /// Gradient w.r.t. x of [`Backend::layer_norm`].
    fn layer_norm_backward(
        &self,
        x: &Self::Tensor,
        w: Option<&Self::Tensor>,
        dy: &Self::Tensor,
        eps: f32,
    ) -> Result<Self::Tensor>;
    /// `(dw, db)` of the affine LayerNorm.
    fn layer_norm_backward_weight(
        &self,
        x: &Self::Tensor,
        dy: &Self::Tensor,
        eps: f32,
    ) -> Result<(Self::Tensor, Self::Tensor)>;
    /// Channel LayerNorm of a volume `[B, C, D, H, W]`: normalise over C per voxel, affine.
    fn channel_layer_norm(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: &Self::Tensor,
        eps: f32,
    ) -> Result<Self::Tensor>;
    /// `act(channel_layer_norm(x))`, forward only (a backward needs the norm's output). Backends
    /// that can apply the activation while the normalised values are in cache override this to
    /// save the second pass over the volume.
    fn channel_layer_norm_act(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: &Self::Tensor,
        eps: f32,
        act: Act,
    ) -> Result<Self::Tensor> {
        let y = self.channel_layer_norm(x, w, b, eps)?;
        self.act(act, &y)
    }
    fn channel_layer_norm_backward(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        dy: &Self::Tensor,
        eps: f32,
    ) -> Result<Self::Tensor>;
    fn channel_layer_norm_backward_weight(
        &self,
        x: &Self::Tensor,
        dy: &Self::Tensor,
        eps: f32,
    ) -> Result<(Self::Tensor, Self::Tensor)>;
    /// TRELLIS's per-head "RMS norm": `x [.., H·D]`, `gamma [H, D]`:
    /// `y = x / max(‖x_head‖₂, 1e-12) · gamma · √D`.
    fn head_l2_norm(&self, x: &Self::Tensor, gamma: &Self::Tensor) -> Result<Self::Tensor>;
    fn head_l2_norm_backward(
        &self,
        x: &Self::Tensor,
        gamma: &Self::Tensor,
        dy: &Self::Tensor,
    ) -> Result<Self::Tensor>;

    /// Gradient w.r.t. gamma `[H, D]` of [`Backend::head_l2_norm`]:
    /// `dgamma[h, j] = Σ_rows dy[.., h·D + j] · x[.., h·D + j] / max(‖x_h‖, 1e-12) · √D`.
    /// The default is built from other ops (no host round trip): `head_l2_norm(x, 1) ⊙ dy`,
    /// summed over rows by [`Backend::token_sums`].
    fn head_l2_norm_backward_gamma(
        &self,
        x: &Self::Tensor,
        gamma: &Self::Tensor,
        dy: &Self::Tensor,
    ) -> Result<Self::Tensor> {
        let gs = gamma.shape().to_vec();
        let c = x.shape().last().copied().unwrap_or(0);
        if gs.len() != 2 || gs[0] * gs[1] != c || c == 0 || dy.shape() != x.shape() {
            return Err(crate::shape_err!(
                "head_l2_norm_backward_gamma",
                "x {:?}, gamma {:?}, dy {:?}",
                x.shape(),
                gs,
                dy.shape()
            ));
        }
        let rows = x.numel() / c;
        let ones = self.upload(&gs, &vec![1.0; c])?;
        let u = self.head_l2_norm(x, &ones)?;
        let (_, s) = self.token_sums(
            &self.reshape(&u, &[1, rows, c])?,
            &self.reshape(dy, &[1, rows, c])?,
        )?;
        self.reshape(&s, &gs)
    }

    /// Per-sample sums over tokens for the weight side of adaLN: with `x`, `dy` `[B, L, C]`,
    /// returns `(Σ_L dy, Σ_L dy ⊙ x)`, each `[B, C]` — the gradients of [`Backend::modulate`]
    /// w.r.t. shift and scale (pass the un-modulated input as `x`), and of
    /// [`Backend::gated_residual`] w.r.t. the gate (pass `h` as `x`; use the second output).
    /// The default is built from other ops (no host round trip): the tokens are moved last by
    /// [`Backend::transpose_last2`] and summed by a [`Backend::linear`] with a ones row.
    fn token_sums(
        &self,
        x: &Self::Tensor,
        dy: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor)> {
        let s = x.shape().to_vec();
        if s.len() != 3 || dy.shape() != s.as_slice() {
            return Err(crate::shape_err!(
                "token_sums",
                "x {:?} and dy {:?} must both be [B, L, C]",
                s,
                dy.shape()
            ));
        }
        let (b, l, c) = (s[0], s[1], s[2]);
        let ones = self.upload(&[1, l], &vec![1.0; l])?;
        let sum = |t: &Self::Tensor| -> Result<Self::Tensor> {
            let tt = self.transpose_last2(t)?;
            self.reshape(&self.linear(&tt, &ones, None)?, &[b, c])
        };
        Ok((sum(dy)?, sum(&self.mul(dy, x)?)?))
    }

    // ---- attention -----------------------------------------------------------------------
    /// Multi-head softmax attention: `q [B, Lq, H·D]`, `k`, `v [B, Lk, H·D]`, optional additive
    /// per-key bias `[B, Lk]` (the same for every head and query) →
    /// `softmax(q·kᵀ·scale + bias)·v`, `[B, Lq, H·D]`.
    fn attention(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        heads: usize,
        key_bias: Option<&Self::Tensor>,
        scale: f32,
    ) -> Result<Self::Tensor>;
    /// [`Backend::attention`] of a fused projection `qkv [B, L, 3·H·D]` (q, k, v side by side in
    /// the last dim, as a `qkv` Linear writes them) → `[B, L, H·D]`, no key bias. Default: the
    /// three [`slice_last`](Self::slice_last)s and [`Backend::attention`]; the CPU backend
    /// reads the three straight out of `qkv`.
    fn attention_qkv(&self, qkv: &Self::Tensor, heads: usize, scale: f32) -> Result<Self::Tensor> {
        let c3 = *qkv.shape().last().unwrap_or(&0);
        if !c3.is_multiple_of(3) {
            return Err(Error::shape(
                "attention_qkv",
                format!("qkv {:?}: last dim not a multiple of 3", qkv.shape()),
            ));
        }
        let c = c3 / 3;
        let q = self.slice_last(qkv, 0, c)?;
        let k = self.slice_last(qkv, c, c)?;
        let v = self.slice_last(qkv, 2 * c, c)?;
        self.attention(&q, &k, &v, heads, None, scale)
    }
    /// `(dq, dk, dv)` of [`Backend::attention`] (the bias is a constant).
    #[allow(clippy::too_many_arguments)]
    fn attention_backward(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        heads: usize,
        key_bias: Option<&Self::Tensor>,
        scale: f32,
        dy: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor, Self::Tensor)>;

    /// [`Backend::attention`] that also returns what a backward can reuse: the per-row
    /// log-sum-exp of the scores, `lse [B·H, Lq]`, where the backend computes it (`None`: its
    /// backward recomputes the forward).
    fn attention_lse(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        heads: usize,
        key_bias: Option<&Self::Tensor>,
        scale: f32,
    ) -> Result<(Self::Tensor, Option<Self::Tensor>)> {
        Ok((self.attention(q, k, v, heads, key_bias, scale)?, None))
    }

    /// [`Backend::attention_backward`] given the forward's output `o` and `lse` from
    /// [`Backend::attention_lse`] (`saved`), so that the forward is not recomputed. The default
    /// ignores `saved`.
    #[allow(clippy::too_many_arguments)]
    fn attention_backward_saved(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        heads: usize,
        key_bias: Option<&Self::Tensor>,
        scale: f32,
        dy: &Self::Tensor,
        saved: Option<(&Self::Tensor, &Self::Tensor)>,
    ) -> Result<(Self::Tensor, Self::Tensor, Self::Tensor)> {
        let _ = saved;
        self.attention_backward(q, k, v, heads, key_bias, scale, dy)
    }

    /// `dq` alone of [`Backend::attention_backward_saved`], for keys and values that are
    /// constants (the condition's, in the guidance backward w.r.t. x). The default runs the full
    /// backward.
    #[allow(clippy::too_many_arguments)]
    fn attention_backward_q(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        heads: usize,
        key_bias: Option<&Self::Tensor>,
        scale: f32,
        dy: &Self::Tensor,
        saved: Option<(&Self::Tensor, &Self::Tensor)>,
    ) -> Result<Self::Tensor> {
        Ok(self
            .attention_backward_saved(q, k, v, heads, key_bias, scale, dy, saved)?
            .0)
    }

    // ---- conv3d --------------------------------------------------------------------------
    /// 3D convolution (see [`Conv3dKind`]), `w [Co, Ci, k, k, k]`, `b [Co]`.
    fn conv3d(
        &self,
        kind: Conv3dKind,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;
    /// Gradient w.r.t. x. `in_shape` is x's shape.
    fn conv3d_backward(
        &self,
        kind: Conv3dKind,
        dy: &Self::Tensor,
        w: &Self::Tensor,
        in_shape: &[usize],
    ) -> Result<Self::Tensor>;
    /// `(dw, db)`.
    fn conv3d_backward_weight(
        &self,
        kind: Conv3dKind,
        dy: &Self::Tensor,
        x: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor)>;
    /// 3D pixel shuffle, factor 2: `[B, C·8, D, H, W] → [B, C, 2D, 2H, 2W]`, input channel
    /// `c·8 + sx·4 + sy·2 + sz` → output voxel `(2d + sx, 2h + sy, 2w + sz)` of channel c.
    fn pixel_shuffle3d(&self, x: &Self::Tensor) -> Result<Self::Tensor>;
    /// The inverse permutation (= the backward of the shuffle).
    fn pixel_unshuffle3d(&self, x: &Self::Tensor) -> Result<Self::Tensor>;

    // ---- embeddings ----------------------------------------------------------------------
    /// TRELLIS timestep embedding of `t` (already ×1000): `[len(t), dim]`,
    /// `[cos(t·f_i), sin(t·f_i)]`, `f_i = exp(−ln(1e4)·i/(dim/2))`.
    fn timestep_embedding(&self, t: &[f32], dim: usize) -> Result<Self::Tensor>;

    // ---- guidance energies -------------------------------------------------------------
    /// Upload a pair list `(i, j)` for [`Backend::pair_energy`]: sorted by i, with its segments
    /// (see [`crate::ops::guidance`]). Integers are stored as f32 (exact below 2²⁴).
    fn upload_pairs(&self, pairs: &[(u32, u32)]) -> Result<PairSet<Self::Tensor>> {
        let mut p = pairs.to_vec();
        let segs = crate::ops::guidance::build_segments(&mut p);
        if p.is_empty() {
            return Err(crate::Error::invalid(
                "pair energy: no valid (contact, offset) pairs",
            ));
        }
        let flat: Vec<f32> = p.iter().flat_map(|&(i, j)| [i as f32, j as f32]).collect();
        let sflat: Vec<f32> = segs
            .iter()
            .flat_map(|&(i, a, b)| [i as f32, a as f32, b as f32])
            .collect();
        Ok(PairSet {
            pairs: self.upload(&[p.len(), 2], &flat)?,
            segs: self.upload(&[segs.len(), 3], &sflat)?,
            count: p.len(),
        })
    }
    /// Drag energy over pairs: `x [Nx, C]`, `y [Ny, C]` (constant) → `(J [1], dJ/dx [Nx, C])`;
    /// see [`crate::ops::guidance`] for the formulas.
    fn pair_energy(
        &self,
        kind: crate::ops::guidance::PairKind,
        x: &Self::Tensor,
        y: &Self::Tensor,
        pairs: &PairSet<Self::Tensor>,
    ) -> Result<(Self::Tensor, Self::Tensor)>;

    // ---- sparse (stage 2) ----------------------------------------------------------------
    // Index data are f32 tensors holding integers (exact below 2²⁴, see
    // [`crate::ops::sparse`]): build them with the `upload_*` helpers below. The CPU reference
    // refuses an index that is not such an integer in range (`Error::Shape`); the GPU, which
    // cannot read device data back without a stall, treats it as absent.

    /// Upload a level's neighbour table for [`Backend::subm_conv3`]: `[N, 27]`, row `p`'s
    /// neighbour at offset `(a−1, b−1, c−1)` in column `9a + 3b + c`, −1 where absent.
    fn upload_neighbours(&self, nb: &crate::ops::sparse::Neighbours) -> Result<Self::Tensor> {
        let t = crate::ops::sparse::neighbour_table(nb)?;
        self.upload(&[nb.rows.len(), 27], &t)
    }
    /// Upload a row index `[R]` for [`Backend::gather_rows`]
    /// ([`crate::ops::sparse::NONE`] = a zero row).
    fn upload_index(&self, idx: &[u32]) -> Result<Self::Tensor> {
        let v = crate::ops::sparse::index_f32("upload_index", idx)?;
        self.upload(&[idx.len()], &v)
    }
    /// Upload segment offsets `[S + 1]` (from 0, non-decreasing; segment s = rows
    /// `offsets[s] .. offsets[s + 1]`) for [`Backend::sparse_group_norm`] (one segment per
    /// sample) and [`Backend::segment_attention`].
    fn upload_offsets(&self, offsets: &[usize]) -> Result<Self::Tensor> {
        let v = crate::ops::sparse::offsets_f32("upload_offsets", offsets)?;
        self.upload(&[offsets.len()], &v)
    }
    /// Upload the fine → coarse map of a [`crate::ops::sparse::Downsample`] for
    /// [`Backend::sparse_pool`] / [`Backend::sparse_unpool`].
    fn upload_pooling(&self, ds: &crate::ops::sparse::Downsample) -> Result<Pooling<Self::Tensor>> {
        let (offsets, members) = ds.segments();
        Ok(Pooling {
            parent: self.upload_index(&ds.parent)?,
            offsets: self.upload_offsets(&offsets)?,
            members: self.upload_index(&members)?,
            fine: ds.parent.len(),
            coarse: ds.counts.len(),
        })
    }

    /// Submanifold 3³ conv over a neighbour table: `x [N, Ci]`, `w [Co, 3, 3, 3, Ci]` (spconv
    /// KRSC), `b [Co]`, `nbr [N, 27]` → `[N, Co]`,
    /// `y[p] = b + Σ_k W[:, k, :]·x[nbr[p, k]]` over the present neighbours
    /// ([`crate::ops::sparse::subm_conv3`]).
    fn subm_conv3(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        nbr: &Self::Tensor,
    ) -> Result<Self::Tensor>;
    /// Gradient w.r.t. x of [`Backend::subm_conv3`]: `dy [N, Co]` → `[N, Ci]`,
    /// `dx[q] = Σ_k W[:, k, :]ᵀ·dy[nbr[q, 26 − k]]` (the neighbour relation is symmetric).
    fn subm_conv3_backward(
        &self,
        dy: &Self::Tensor,
        w: &Self::Tensor,
        nbr: &Self::Tensor,
    ) -> Result<Self::Tensor>;
    /// Row gather: `x [M, C]`, `idx [R]` → `[R, C]`, `y[r] = x[idx[r]]`, zeros where
    /// `idx[r] = −1` (subdivision, nearest upsampling, window reordering).
    fn gather_rows(&self, x: &Self::Tensor, idx: &Self::Tensor) -> Result<Self::Tensor>;
    /// Fine rows onto their coarse sites: `x [N_fine, C]` → `[N_coarse, C]`, the sum over each
    /// site's fine rows, with `mean` divided by `count + 1` (upstream's `SparseDownsample`,
    /// [`crate::ops::sparse::Downsample::mean`]); without it the backward of the nearest
    /// upsampling.
    fn sparse_pool(
        &self,
        x: &Self::Tensor,
        pool: &Pooling<Self::Tensor>,
        mean: bool,
    ) -> Result<Self::Tensor>;
    /// The adjoint of [`Backend::sparse_pool`]: `y [N_coarse, C]` → `[N_fine, C]`, each fine row
    /// its parent's row, with `mean` divided by the parent's `count + 1` (the downsample's
    /// backward); without it the nearest upsampling (`SparseUpsample`).
    fn sparse_unpool(
        &self,
        y: &Self::Tensor,
        pool: &Pooling<Self::Tensor>,
        mean: bool,
    ) -> Result<Self::Tensor>;
    /// GroupNorm with statistics per sample: `x [N, C]`, samples = the row segments of
    /// `offsets [B + 1]`, `groups` groups of C/groups consecutive channels, biased variance,
    /// optional affine `w`, `b [C]` ([`crate::ops::sparse::group_norm`]).
    fn sparse_group_norm(
        &self,
        x: &Self::Tensor,
        offsets: &Self::Tensor,
        groups: usize,
        w: Option<&Self::Tensor>,
        b: Option<&Self::Tensor>,
        eps: f32,
    ) -> Result<Self::Tensor>;
    /// Variable-length multi-head attention: `q`, `k`, `v [N, H·D]`, rows grouped into the
    /// contiguous segments of `offsets [S + 1]` (ending at N); each query attends only to the
    /// keys of its own segment: `softmax(q·K_sᵀ·scale)·V_s` per head, `[N, H·D]`
    /// ([`crate::ops::sparse::segment_attention`]).
    fn segment_attention(
        &self,
        q: &Self::Tensor,
        k: &Self::Tensor,
        v: &Self::Tensor,
        offsets: &Self::Tensor,
        heads: usize,
        scale: f32,
    ) -> Result<Self::Tensor>;
}

/// A pair list on a backend (see [`Backend::upload_pairs`]).
#[derive(Clone, Debug)]
pub struct PairSet<T> {
    /// `[P, 2]`: (x row, y row), sorted by x row.
    pub pairs: T,
    /// `[U, 3]`: (x row, start, end) into `pairs` per distinct x row.
    pub segs: T,
    pub count: usize,
}

/// A downsample's fine → coarse map on a backend (see [`Backend::upload_pooling`]).
#[derive(Clone, Debug)]
pub struct Pooling<T> {
    /// `[N_fine]`: each fine row's coarse row.
    pub parent: T,
    /// `[N_coarse + 1]`: coarse row p's fine rows are `members[offsets[p] .. offsets[p + 1]]`.
    pub offsets: T,
    /// `[N_fine]`: the fine rows grouped by coarse row, increasing within a group.
    pub members: T,
    pub fine: usize,
    pub coarse: usize,
}

/// Shape of rows `start .. start + len` of the first dim of a tensor of `shape` (an error
/// unless they are a non-empty range inside it).
pub fn batch_slice_shape(shape: &[usize], start: usize, len: usize) -> Result<Vec<usize>> {
    match shape.first() {
        Some(&b) if len > 0 && start + len <= b => {
            let mut out = shape.to_vec();
            out[0] = len;
            Ok(out)
        }
        _ => Err(Error::shape(
            "slice_batch",
            format!(
                "rows {start}..{} of the first dim of {shape:?}",
                start + len
            ),
        )),
    }
}

/// Shape of the concatenation of tensors of `shapes` along their first dim (an error unless
/// every other dim agrees).
pub fn batch_concat_shape<'a>(mut shapes: impl Iterator<Item = &'a [usize]>) -> Result<Vec<usize>> {
    let first = shapes
        .next()
        .filter(|s| !s.is_empty())
        .ok_or_else(|| Error::shape("concat_batch", "nothing to concatenate"))?;
    let mut out = first.to_vec();
    for s in shapes {
        if s.len() != first.len() || s[1..] != first[1..] {
            return Err(Error::shape(
                "concat_batch",
                format!("{s:?} does not match {first:?} past the first dim"),
            ));
        }
        out[0] += s[0];
    }
    Ok(out)
}
