//! The three drag energies as sampler hooks, each returning ∇_{x_t} J by the hand-written
//! backward passes, all on the backend (no readback per step):
//!
//! - [`FeatureGuide`]: J = Σ_{b ∈ {mid, final}} mean D(F_b(c^c + Δ), F*_{b,k}(c^s + Δ)) on the DiT's
//!   block outputs; gradient: block outputs → blocks → input layer → x_t.
//! - [`VoxelGuide`]: J = mean (σ(Dec(x̂₀))(p^c + Δ) − s*₀(p^s + Δ))²; gradient through the decoder
//!   to x̂₀, then x̂₀ = (1 − σ)·x_t − (σ + (1 − σ)t)·v(x_t) to x_t (DiT backward on v).
//! - [`LatentGuide`]: J = mean D(x̂₀(c^c + Δ), x**₀,k(c^s' + Δ)) against per-contact re-encoded,
//!   shifted references; gradient x̂₀ → x_t as above.
//!
//! With CFG active, energies use the conditional branch only (method.md §3.2), and the gradient
//! is added to the CFG-combined velocity by the sampler.

use super::GuidanceParams;
use crate::backend::{Act, Backend, PairSet, TensorInfo};
use crate::flow::{StepCtx, StepGuidance, StepHook};
use crate::models::vae::Decoder;
use crate::ops::guidance::PairKind;
use crate::Result;

fn lambda_of(p: &GuidanceParams, k: usize, steps: usize) -> f64 {
    p.lambda[GuidanceParams::third(k, steps)]
}
fn reps_of(p: &GuidanceParams, k: usize, steps: usize) -> usize {
    p.repetitions[GuidanceParams::third(k, steps)]
}

/// A cached reference feature map: on the device, or downloaded to host memory so the GPU holds
/// only the current step's (peak device memory then does not grow with the step count).
pub enum Cached<B: Backend> {
    Device(B::Tensor),
    Host { shape: Vec<usize>, data: Vec<f32> },
}

impl<B: Backend> Cached<B> {
    /// The map as a device tensor (uploaded again when it lives on the host).
    pub fn get(&self, be: &B) -> Result<B::Tensor> {
        match self {
            Cached::Device(t) => Ok(t.clone()),
            Cached::Host { shape, data } => be.upload(shape, data),
        }
    }
}

/// Reference pass hook: caches the conditional branch's outputs of `blocks` at every step, as
/// `[N, C]` (batch 1). With `on_host` the maps are downloaded as they are produced (one readback
/// of 2 × N·C floats per step, 32 MiB for the L model) and uploaded again by [`FeatureGuide`]
/// at their step: the GPU then holds 2 maps instead of 2 × steps.
pub struct FeatureCache<B: Backend> {
    pub blocks: Vec<usize>,
    pub on_host: bool,
    /// `per_step[k][i]` = output of `blocks[i]` at step k.
    pub per_step: Vec<Vec<Cached<B>>>,
}

impl<B: Backend> FeatureCache<B> {
    pub fn new(blocks: Vec<usize>, on_host: bool) -> Self {
        FeatureCache {
            blocks,
            on_host,
            per_step: Vec::new(),
        }
    }
}

fn as_rows<B: Backend>(be: &B, t: &B::Tensor) -> Result<B::Tensor> {
    let s = t.shape();
    let c = s[s.len() - 1];
    be.reshape(t, &[t.numel() / c, c])
}

impl<B: Backend> StepHook<B> for FeatureCache<B> {
    fn taps(&self) -> Vec<usize> {
        self.blocks.clone()
    }
    fn on_cond(&mut self, be: &B, ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>> {
        if ctx.rep == 0 {
            let mut v = Vec::new();
            for &b in &self.blocks {
                let f = ctx.cond_out.block_out[b]
                    .as_ref()
                    .expect("tapped block output present");
                let f = as_rows(be, f)?;
                v.push(if self.on_host {
                    Cached::Host {
                        shape: f.shape().to_vec(),
                        data: be.download(&f)?,
                    }
                } else {
                    Cached::Device(f)
                });
            }
            self.per_step.push(v);
        }
        Ok(None)
    }
}

/// J_feat.
pub struct FeatureGuide<B: Backend> {
    pub params: GuidanceParams,
    pub blocks: Vec<usize>,
    /// `reference[k][i]`: the reference pass's map of `blocks[i]` at step k.
    pub reference: Vec<Vec<Cached<B>>>,
    pub pairs: PairSet<B::Tensor>,
}

impl<B: Backend> StepHook<B> for FeatureGuide<B> {
    fn taps(&self) -> Vec<usize> {
        self.blocks.clone()
    }
    fn needs_tape(&self) -> bool {
        true
    }
    fn lambda(&self, k: usize, steps: usize) -> f64 {
        lambda_of(&self.params, k, steps)
    }
    fn repetitions(&self, k: usize, steps: usize) -> usize {
        reps_of(&self.params, k, steps)
    }
    fn on_cond(&mut self, be: &B, ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>> {
        let mut energy: Option<B::Tensor> = None;
        let mut grads = Vec::new();
        for (bi, &b) in self.blocks.iter().enumerate() {
            let f = ctx.cond_out.block_out[b]
                .as_ref()
                .expect("tapped block output present");
            let (j, df) = be.pair_energy(
                PairKind::InvCos,
                &as_rows(be, f)?,
                &self.reference[ctx.k][bi].get(be)?,
                &self.pairs,
            )?;
            grads.push((b, be.reshape(&df, f.shape())?));
            energy = Some(match energy {
                Some(e) => be.add(&e, &j)?,
                None => j,
            });
        }
        let tape = ctx.cond_out.tape.as_ref().expect("tape recorded");
        let grad = ctx.model.backward_input(be, tape, ctx.cond, None, &grads)?;
        Ok(Some(StepGuidance {
            grad,
            energy: energy.expect("two blocks"),
        }))
    }
}

/// x̂₀ of the conditional branch and its coefficient on v: `x̂₀ = (1−σ)·x − c·v`.
fn pred_x0<B: Backend>(be: &B, ctx: &StepCtx<'_, B>) -> Result<(B::Tensor, f64)> {
    let sm = ctx.sigma_min;
    let c = sm + (1.0 - sm) * ctx.t;
    Ok((
        be.axpby((1.0 - sm) as f32, ctx.x, -c as f32, &ctx.cond_out.v)?,
        c,
    ))
}

/// dJ/dx_t from dJ/dx̂₀ (`x̂₀ = (1−σ)·x − c·v(x)`): `(1−σ)·g − c·(∂v/∂x)ᵀ g`.
fn chain_x0<B: Backend>(be: &B, ctx: &StepCtx<'_, B>, g: &B::Tensor, c: f64) -> Result<B::Tensor> {
    let tape = ctx.cond_out.tape.as_ref().expect("tape recorded");
    let gv = be.scale(g, -c as f32)?;
    let through_v = ctx
        .model
        .backward_input(be, tape, ctx.cond, Some(&gv), &[])?;
    be.axpby(1.0, &through_v, (1.0 - ctx.sigma_min) as f32, g)
}

/// J_vox.
pub struct VoxelGuide<'d, B: Backend> {
    pub params: GuidanceParams,
    pub decoder: &'d Decoder<B>,
    /// s*₀ = σ(reference logits), `[R³, 1]`.
    pub reference: B::Tensor,
    pub pairs: PairSet<B::Tensor>,
}

impl<B: Backend> StepHook<B> for VoxelGuide<'_, B> {
    fn needs_tape(&self) -> bool {
        true
    }
    fn lambda(&self, k: usize, steps: usize) -> f64 {
        lambda_of(&self.params, k, steps)
    }
    fn repetitions(&self, k: usize, steps: usize) -> usize {
        reps_of(&self.params, k, steps)
    }
    fn on_cond(&mut self, be: &B, ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>> {
        let (x0, c) = pred_x0(be, ctx)?;
        let logits = self.decoder.forward(be, &x0)?;
        let s = be.act(Act::Sigmoid, &logits)?;
        let (j, ds) = be.pair_energy(
            PairKind::SqDiff,
            &as_rows(be, &be.reshape(&s, &[s.numel(), 1])?)?,
            &self.reference,
            &self.pairs,
        )?;
        let dlog = be.act_backward(Act::Sigmoid, &logits, &be.reshape(&ds, logits.shape())?)?;
        let dx0 = self.decoder.backward_input(be, &x0, &dlog)?;
        let grad = chain_x0(be, ctx, &dx0, c)?;
        Ok(Some(StepGuidance { grad, energy: j }))
    }
}

/// J_lat.
pub struct LatentGuide<B: Backend> {
    pub params: GuidanceParams,
    /// Per-contact re-encoded references stacked as rows: `[K·N, C_lat]`.
    pub reference: B::Tensor,
    pub pairs: PairSet<B::Tensor>,
}

impl<B: Backend> StepHook<B> for LatentGuide<B> {
    fn needs_tape(&self) -> bool {
        true
    }
    fn lambda(&self, k: usize, steps: usize) -> f64 {
        lambda_of(&self.params, k, steps)
    }
    fn repetitions(&self, k: usize, steps: usize) -> usize {
        reps_of(&self.params, k, steps)
    }
    fn on_cond(&mut self, be: &B, ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>> {
        let (x0, c) = pred_x0(be, ctx)?;
        let s = x0.shape().to_vec();
        let (b, cl) = (s[0], s[1]);
        let n: usize = s[2..].iter().product();
        let rows = be.transpose_last2(&be.reshape(&x0, &[b, cl, n])?)?;
        let (j, drows) = be.pair_energy(
            PairKind::InvCos,
            &be.reshape(&rows, &[b * n, cl])?,
            &self.reference,
            &self.pairs,
        )?;
        let d = be.transpose_last2(&be.reshape(&drows, &[b, n, cl])?)?;
        let dx0 = be.reshape(&d, &s)?;
        let grad = chain_x0(be, ctx, &dx0, c)?;
        Ok(Some(StepGuidance { grad, energy: j }))
    }
}
