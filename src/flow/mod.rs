//! Flow sampling (TRELLIS convention, `shared/reference/method.md` §2): t ∈ [0, 1], t = 1 noise,
//! t = 0 data, the DiT predicts v and is fed 1000·t.
//!
//! ```text
//! s_k = linspace(1, 0, steps + 1)          t_k = r·s_k / (1 + (r − 1)·s_k)     (r = rescale_t)
//! v̂   = (1 + w)·v_cond − w·v_uncond  if cfg_interval[0] ≤ t_k ≤ cfg_interval[1], else v_cond
//! v'  = v̂ + λ_k·∇_x J(x_t)             (contact guidance, from a [`StepHook`])
//! x̂₀  = (1 − σ_min)·x_t − (σ_min + (1 − σ_min)·t_k)·v'
//! x_{t_{k+1}} = x_{t_k} − (t_k − t_{k+1})·v'
//! ```
//! With recurrent guidance (n > 1 repetitions of a step) the guided step t → t' is taken, then
//! re-noised back to t with fresh noise, `x_t = ((1−t)/(1−t'))·x_{t'} + √(t² − ((1−t)·t'/(1−t'))²)·ε`,
//! and repeated; the last repetition's x_{t'} is kept.

pub mod rng;
pub mod slat;

use crate::backend::{Backend, TensorInfo};
use crate::models::flow::{FlowModel, FlowOutput, PreparedCond};
use crate::{Error, Result};
use rng::Rng;

/// Parameters of `FlowEulerGuidanceIntervalSampler`.
#[derive(Clone, Debug, PartialEq)]
pub struct SamplerParams {
    pub steps: usize,
    pub cfg_strength: f64,
    pub cfg_interval: [f64; 2],
    pub rescale_t: f64,
    pub sigma_min: f64,
    /// Run CFG's two branches as one batched forward on steps without a DiT backward (the
    /// reference pass, unguided sampling); an execution choice, not read from `pipeline.json`.
    /// Same result either way; batching halves the dispatches of self-attention, adaLN and MLP
    /// and holds both branches' activations at once.
    pub batch_cfg: bool,
}

impl SamplerParams {
    /// Amodal3R's released stage-1 sampler (and the paper's 12 steps).
    pub fn amodal3r() -> Self {
        SamplerParams {
            steps: 12,
            cfg_strength: 7.5,
            cfg_interval: [0.5, 1.0],
            rescale_t: 3.0,
            sigma_min: 1e-5,
            batch_cfg: true,
        }
    }

    /// TRELLIS-image-large's `pipeline.json`.
    pub fn trellis() -> Self {
        SamplerParams {
            steps: 25,
            cfg_strength: 5.0,
            ..Self::amodal3r()
        }
    }

    /// Read `sparse_structure_sampler` of a `pipeline.json` (`{"name", "args": {"sigma_min"},
    /// "params": {"steps", "cfg_strength", "cfg_interval", "rescale_t"}}`); absent fields keep
    /// Amodal3R's defaults. `path` is for messages.
    pub fn from_pipeline(v: &serde_json::Value, path: &std::path::Path) -> Result<Self> {
        Self::from_pipeline_key(v, path, "sparse_structure_sampler", Self::amodal3r())
    }

    /// Amodal3R's released stage-2 sampler (`slat_sampler` of its `pipeline.json`, and what its
    /// `inference.py` passes): 12 steps, cfg 3.0 on [0.5, 1], rescale_t 3.
    pub fn amodal3r_slat() -> Self {
        SamplerParams {
            cfg_strength: 3.0,
            batch_cfg: false,
            ..Self::amodal3r()
        }
    }

    /// [`SamplerParams::from_pipeline`] for the sampler entry `key` (`sparse_structure_sampler`,
    /// `slat_sampler`), absent fields keeping `defaults`.
    pub fn from_pipeline_key(
        v: &serde_json::Value,
        path: &std::path::Path,
        key: &str,
        defaults: SamplerParams,
    ) -> Result<Self> {
        let mut p = defaults;
        let Some(s) = v
            .get("args")
            .and_then(|a| a.get(key))
            .or_else(|| v.get(key))
        else {
            return Ok(p);
        };
        let bad = |what: &str| Error::format(path, format!("{key}: {what}"));
        if let Some(name) = s.get("name").and_then(|n| n.as_str()) {
            if name != "FlowEulerGuidanceIntervalSampler"
                && name != "FlowEulerCfgSampler"
                && name != "FlowEulerSampler"
            {
                return Err(bad(&format!("unsupported sampler {name:?}")));
            }
        }
        if let Some(sm) = s.get("args").and_then(|a| a.get("sigma_min")) {
            p.sigma_min = sm
                .as_f64()
                .ok_or_else(|| bad("args.sigma_min is not a number"))?;
        }
        if let Some(pr) = s.get("params") {
            if let Some(x) = pr.get("steps") {
                p.steps = x
                    .as_u64()
                    .ok_or_else(|| bad("params.steps is not an integer"))?
                    as usize;
            }
            if let Some(x) = pr.get("cfg_strength") {
                p.cfg_strength = x
                    .as_f64()
                    .ok_or_else(|| bad("params.cfg_strength is not a number"))?;
            }
            if let Some(x) = pr.get("rescale_t") {
                p.rescale_t = x
                    .as_f64()
                    .ok_or_else(|| bad("params.rescale_t is not a number"))?;
            }
            if let Some(x) = pr.get("cfg_interval") {
                let a = x
                    .as_array()
                    .filter(|a| a.len() == 2)
                    .ok_or_else(|| bad("params.cfg_interval is not [lo, hi]"))?;
                p.cfg_interval = [
                    a[0].as_f64()
                        .ok_or_else(|| bad("cfg_interval[0] is not a number"))?,
                    a[1].as_f64()
                        .ok_or_else(|| bad("cfg_interval[1] is not a number"))?,
                ];
            }
        }
        p.validate()?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 {
            return Err(Error::invalid("sampler steps must be at least 1"));
        }
        if self.rescale_t.is_nan() || self.rescale_t <= 0.0 {
            return Err(Error::invalid(format!(
                "rescale_t must be > 0, got {}",
                self.rescale_t
            )));
        }
        if !(0.0..1.0).contains(&self.sigma_min) {
            return Err(Error::invalid(format!(
                "sigma_min must be in [0, 1), got {}",
                self.sigma_min
            )));
        }
        Ok(())
    }

    /// The warped times t_0 = 1 … t_steps = 0 (f64, as numpy computes them).
    pub fn schedule(&self) -> Vec<f64> {
        schedule(self.steps, self.rescale_t)
    }

    /// Whether CFG applies at warped time t (inclusive interval).
    pub fn cfg_applies(&self, t: f64) -> bool {
        self.cfg_strength != 0.0 && self.cfg_interval[0] <= t && t <= self.cfg_interval[1]
    }
}

/// `linspace(1, 0, steps + 1)` warped by `t = r·s / (1 + (r − 1)·s)`, numpy's arithmetic
/// (`s_i = 1 + i·(−1/steps)`, last value exactly 0).
pub fn schedule(steps: usize, r: f64) -> Vec<f64> {
    let step = -1.0 / steps as f64;
    (0..=steps)
        .map(|i| {
            let s = if i == steps {
                0.0
            } else {
                1.0 + i as f64 * step
            };
            r * s / (1.0 + (r - 1.0) * s)
        })
        .collect()
}

/// What a hook sees after the conditional branch of one step (or one recurrence).
pub struct StepCtx<'a, B: Backend> {
    pub k: usize,
    pub rep: usize,
    pub t: f64,
    pub x: &'a B::Tensor,
    pub cond_out: &'a FlowOutput<B>,
    pub cond: &'a PreparedCond<B>,
    pub model: &'a FlowModel<B>,
    pub sigma_min: f64,
}

/// A guidance gradient for one step: `grad` = ∇_x J (unscaled), `energy` = J as a `[1]` tensor
/// (kept on the device; read back once at the end).
pub struct StepGuidance<B: Backend> {
    pub grad: B::Tensor,
    pub energy: B::Tensor,
}

/// Hook into the sampler: observe the conditional branch (the reference pass caches features)
/// and/or return a guidance gradient.
pub trait StepHook<B: Backend> {
    /// Block outputs of the conditional branch the hook reads.
    fn taps(&self) -> Vec<usize> {
        Vec::new()
    }
    /// Whether the conditional branch must keep its tape (for a DiT backward).
    fn needs_tape(&self) -> bool {
        false
    }
    /// Step size λ at step k of `steps`.
    fn lambda(&self, _k: usize, _steps: usize) -> f64 {
        0.0
    }
    /// Repetitions of step k (recurrent guidance; 1 = none).
    fn repetitions(&self, _k: usize, _steps: usize) -> usize {
        1
    }
    fn on_cond(&mut self, be: &B, ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>>;
}

/// A hook that does nothing (plain sampling).
pub struct NoHook;

impl<B: Backend> StepHook<B> for NoHook {
    fn on_cond(&mut self, _be: &B, _ctx: &StepCtx<'_, B>) -> Result<Option<StepGuidance<B>>> {
        Ok(None)
    }
}

/// Per-step bookkeeping of a sample.
pub struct StepRecord<B: Backend> {
    pub t: f64,
    pub model_t: f32,
    pub cfg: bool,
    /// J at each repetition, as `[1]` tensors.
    pub energies: Vec<B::Tensor>,
    /// x after the step (when `keep_steps`).
    pub x: Option<B::Tensor>,
    /// x̂₀ of the (last repetition of the) step (when `keep_steps`).
    pub pred_x0: Option<B::Tensor>,
}

pub struct SampleOutput<B: Backend> {
    pub x0: B::Tensor,
    pub steps: Vec<StepRecord<B>>,
}

/// Run the Euler sampler from `noise` (x at t = 1). `neg` is the all-zero condition (only used
/// on CFG steps). `rng` draws the re-noising noise of recurrent guidance. `progress(k, t, J)` is
/// called after each step with that step's energies (device tensors; reading them syncs).
#[allow(clippy::too_many_arguments)]
pub fn sample<B: Backend>(
    be: &B,
    model: &FlowModel<B>,
    cond: &PreparedCond<B>,
    neg: &PreparedCond<B>,
    noise: &B::Tensor,
    params: &SamplerParams,
    hook: &mut dyn StepHook<B>,
    rng: &mut Rng,
    keep_steps: bool,
    mut progress: impl FnMut(usize, f64, &[B::Tensor]),
) -> Result<SampleOutput<B>> {
    params.validate()?;
    let ts = params.schedule();
    let b = cond.batch;
    let sm = params.sigma_min;
    let w = params.cfg_strength;
    let taps = hook.taps();
    let tape = hook.needs_tape();
    let mut x = noise.clone();
    let mut steps = Vec::with_capacity(params.steps);
    for k in 0..params.steps {
        let (t, tp) = (ts[k], ts[k + 1]);
        let model_t = (1000.0 * t) as f32;
        let tvec = vec![model_t; b];
        let cfg = params.cfg_applies(t);
        let reps = hook.repetitions(k, params.steps).max(1);
        let lambda = hook.lambda(k, params.steps);
        let mut energies = Vec::new();
        let mut pred_x0 = None;
        for rep in 0..reps {
            let (out, vu) = if cfg && params.batch_cfg && !tape && neg.is_zero_constant() {
                let (o, vu) = model.forward_cfg(be, &x, &tvec, cond, neg, &taps)?;
                (o, Some(vu))
            } else {
                let o = model.forward(be, &x, &tvec, cond, &taps, tape)?;
                let vu = match cfg {
                    true => Some(model.forward(be, &x, &tvec, neg, &[], false)?.v),
                    false => None,
                };
                (o, vu)
            };
            let mut v = match &vu {
                Some(vu) => be.axpby((1.0 + w) as f32, &out.v, -w as f32, vu)?,
                None => out.v.clone(),
            };
            drop(vu);
            let ctx = StepCtx {
                k,
                rep,
                t,
                x: &x,
                cond_out: &out,
                cond,
                model,
                sigma_min: sm,
            };
            if let Some(g) = hook.on_cond(be, &ctx)? {
                if lambda != 0.0 {
                    v = be.axpby(1.0, &v, lambda as f32, &g.grad)?;
                }
                energies.push(g.energy);
            }
            drop(out);
            if keep_steps {
                pred_x0 =
                    Some(be.axpby((1.0 - sm) as f32, &x, -(sm + (1.0 - sm) * t) as f32, &v)?);
            }
            let x_prev = be.axpby(1.0, &x, -(t - tp) as f32, &v)?;
            if rep + 1 < reps {
                // re-noise t' → t with the exact flow kernel (σ_min ignored)
                let a = (1.0 - t) / (1.0 - tp);
                let s2 = t * t - ((1.0 - t) * tp / (1.0 - tp)).powi(2);
                let shape = x_prev.shape().to_vec();
                let eps = be.upload(&shape, &rng.normals(x_prev.numel()))?;
                x = be.axpby(a as f32, &x_prev, s2.max(0.0).sqrt() as f32, &eps)?;
            } else {
                x = x_prev;
            }
        }
        progress(k, t, &energies);
        steps.push(StepRecord {
            t,
            model_t,
            cfg,
            energies,
            x: keep_steps.then(|| x.clone()),
            pred_x0,
        });
    }
    Ok(SampleOutput { x0: x, steps })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amodal_schedule_matches_the_spec() {
        let p = SamplerParams::amodal3r();
        let ts = p.schedule();
        let want = [
            1.0, 0.9706, 0.9375, 0.9, 0.8571, 0.8077, 0.75, 0.6818, 0.6, 0.5, 0.375, 0.2143, 0.0,
        ];
        for (a, b) in ts.iter().zip(want) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        let cfg: Vec<bool> = ts[..12].iter().map(|&t| p.cfg_applies(t)).collect();
        assert_eq!(
            cfg.iter().filter(|&&c| c).count(),
            10,
            "steps 0–9 get CFG (step 9 at t = 0.5)"
        );
        assert!(cfg[9] && !cfg[10]);
    }

    #[test]
    fn trellis_schedule_has_19_cfg_steps() {
        let p = SamplerParams::trellis();
        let ts = p.schedule();
        assert_eq!(ts.len(), 26);
        assert!((ts[1] - 0.986301).abs() < 1e-6);
        assert_eq!(ts[..25].iter().filter(|&&t| p.cfg_applies(t)).count(), 19);
    }
}
