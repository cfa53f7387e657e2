//! Stage 2's sampler (issue 17): `FlowEulerGuidanceIntervalSampler` over a structured latent, as
//! TRELLIS's and Amodal3R's `sample_slat` call it (fixture README §5.4), then the de-normalisation
//! `slat = x0·std + mean` with the pipeline's `slat_normalization`.
//!
//! Steps k = 0 … steps−1 over the warped schedule `t_k` ([`SamplerParams::schedule`]):
//! ```text
//! v̂    = (1 + w)·v(x, 1000·t_k, cond) − w·v(x, 1000·t_k, 0)   where t_k ∈ cfg_interval (inclusive)
//!        v(x, 1000·t_k, cond)                                  otherwise
//! x̂₀   = f32(1 − σ)·x − f32(σ + (1 − σ)·t_k)·v̂
//! x    ← x − f32(t_k − t_{k+1})·v̂                              (the f64 step rounded to f32 first)
//! ```
//! The negative condition is all zeros of the condition's shape (Amodal3R's `neg_cond[:1]`
//! included).

use super::SamplerParams;
use crate::backend::Backend;
use crate::models::slat_flow::SLatFlowModel;
use crate::ops::sparse::SparseCoords;
use crate::{Error, Result};

/// TRELLIS's `slat_normalization` (also Amodal3R's; `shared/reference/trellis-stage1.md`), with
/// the digits of the released `pipeline.json` (each the float64 spelling of an f32 value).
#[allow(clippy::excessive_precision)]
pub const SLAT_MEAN: [f32; 8] = [
    -2.1687545776367188,
    -0.004347046371549368,
    -0.13352349400520325,
    -0.08418072760105133,
    -0.5271206498146057,
    0.7238689064979553,
    -1.1414450407028198,
    1.2039363384246826,
];
#[allow(clippy::excessive_precision)]
pub const SLAT_STD: [f32; 8] = [
    2.377650737762451,
    2.386378288269043,
    2.124418020248413,
    2.1748552322387695,
    2.663944721221924,
    2.371192216873169,
    2.6217446327209473,
    2.684523105621338,
];

/// One step's record.
#[derive(Clone, Debug)]
pub struct SLatStep {
    pub t: f64,
    pub model_t: f32,
    pub cfg: bool,
    /// The combined velocity `v̂`, the sampler's `x̂₀` and the sample after the step, `[N, C]`.
    pub v_hat: Vec<f32>,
    pub pred_x0: Vec<f32>,
    pub x: Vec<f32>,
}

/// A finished stage-2 sample.
#[derive(Clone, Debug)]
pub struct SLatSample {
    pub steps: Vec<SLatStep>,
    /// The final sample, normalised.
    pub x0: Vec<f32>,
    /// `x0·std + mean` per channel.
    pub slat: Vec<f32>,
}

/// Sample a structured latent on `coords` from `noise [N, C]` (see the module docs); `norm` =
/// `(mean, std)` per channel.
#[allow(clippy::too_many_arguments)]
pub fn sample_slat<B: Backend>(
    be: &B,
    model: &SLatFlowModel<B>,
    coords: &SparseCoords,
    cond: &[f32],
    cond_shape: &[usize],
    noise: &[f32],
    params: &SamplerParams,
    norm: (&[f32], &[f32]),
) -> Result<SLatSample> {
    params.validate()?;
    let c = model.cfg.blocks.out_channels;
    if noise.len() != coords.len() * c || norm.0.len() != c || norm.1.len() != c {
        return Err(Error::shape(
            "slat sampler",
            format!(
                "noise has {} values for {} sites × {c} channels; mean/std have {}/{} (need {c})",
                noise.len(),
                coords.len(),
                norm.0.len(),
                norm.1.len()
            ),
        ));
    }
    let ts = params.schedule();
    let (sm, w) = (params.sigma_min, params.cfg_strength);
    let zero = vec![0f32; cond.len()];
    let b = coords.batch();
    let mut x = noise.to_vec();
    let mut steps = Vec::with_capacity(params.steps);
    for k in 0..params.steps {
        let (t, tp) = (ts[k], ts[k + 1]);
        let model_t = (1000.0 * t) as f32;
        let tv = vec![model_t; b];
        let cfg = params.cfg_applies(t);
        let vc = model.forward(be, coords, &x, &tv, cond, cond_shape, &[])?.v;
        let v_hat: Vec<f32> = if cfg {
            let vu = model
                .forward(be, coords, &x, &tv, &zero, cond_shape, &[])?
                .v;
            let (a, bw) = ((1.0 + w) as f32, w as f32);
            vc.iter().zip(&vu).map(|(c, u)| a * c - bw * u).collect()
        } else {
            vc
        };
        let (p, q) = ((1.0 - sm) as f32, (sm + (1.0 - sm) * t) as f32);
        let pred_x0: Vec<f32> = x.iter().zip(&v_hat).map(|(x, v)| p * x - q * v).collect();
        let dt = (t - tp) as f32;
        x.iter_mut().zip(&v_hat).for_each(|(x, v)| *x -= dt * v);
        steps.push(SLatStep {
            t,
            model_t,
            cfg,
            v_hat,
            pred_x0,
            x: x.clone(),
        });
    }
    let slat = x
        .chunks(c)
        .flat_map(|r| r.iter().enumerate().map(|(i, v)| v * norm.1[i] + norm.0[i]))
        .collect();
    Ok(SLatSample { steps, x0: x, slat })
}
