//! The training losses (host side, f64 sums) with their gradients; formulas as upstream (see
//! [`crate::train`]).

use crate::flow::rng::Rng;

/// Which reconstruction loss the VAE uses (upstream `loss_type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VaeLoss {
    /// `1 − (2·Σ σ(l)·y + 1) / (Σ σ(l) + Σ y + 1)` over the whole batch.
    Dice,
    /// mean binary cross-entropy with logits.
    Bce,
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `(loss, dloss/dlogits)` of the VAE reconstruction term.
pub fn recon_loss(kind: VaeLoss, logits: &[f32], target: &[f32]) -> (f64, Vec<f32>) {
    match kind {
        VaeLoss::Dice => {
            let s: Vec<f64> = logits.iter().map(|&l| sigmoid(l as f64)).collect();
            let inter: f64 = s.iter().zip(target).map(|(a, &y)| a * y as f64).sum();
            let sum = s.iter().sum::<f64>() + target.iter().map(|&y| y as f64).sum::<f64>();
            let (num, den) = (2.0 * inter + 1.0, sum + 1.0);
            let loss = 1.0 - num / den;
            // d/ds_i [−num/den] = −(2·y_i·den − num)/den²; ds/dl = s(1 − s)
            let g = s
                .iter()
                .zip(target)
                .map(|(&si, &y)| {
                    let ds = -(2.0 * y as f64 * den - num) / (den * den);
                    (ds * si * (1.0 - si)) as f32
                })
                .collect();
            (loss, g)
        }
        VaeLoss::Bce => {
            let n = logits.len().max(1) as f64;
            let mut loss = 0.0;
            let g = logits
                .iter()
                .zip(target)
                .map(|(&l, &y)| {
                    let (l, y) = (l as f64, y as f64);
                    // log(1 + e^l) − y·l, stable
                    loss += l.max(0.0) - l * y + (-l.abs()).exp().ln_1p();
                    ((sigmoid(l) - y) / n) as f32
                })
                .collect();
            (loss / n, g)
        }
    }
}

/// `KL = ½·mean(μ² + e^{lv} − lv − 1)` with `(dKL/dμ, dKL/dlv)`.
pub fn kl_loss(mean: &[f32], logvar: &[f32]) -> (f64, Vec<f32>, Vec<f32>) {
    let n = mean.len().max(1) as f64;
    let mut kl = 0.0;
    let mut dm = Vec::with_capacity(mean.len());
    let mut dl = Vec::with_capacity(mean.len());
    for (&m, &l) in mean.iter().zip(logvar) {
        let (m, l) = (m as f64, l as f64);
        kl += m * m + l.exp() - l - 1.0;
        dm.push((m / n) as f32);
        dl.push((0.5 * (l.exp() - 1.0) / n) as f32);
    }
    (0.5 * kl / n, dm, dl)
}

/// `t = sigmoid(mean + std·N(0, 1))` (upstream's `logitNormal` schedule).
pub fn logit_normal(rng: &mut Rng, mean: f64, std: f64) -> f64 {
    sigmoid(mean + std * rng.normal())
}

/// Rectified-flow pair for one sample: `x_t = (1 − t)·x0 + (σ_min + (1 − σ_min)·t)·ε` and the
/// target `v = (1 − σ_min)·ε − x0`.
pub fn flow_pair(x0: &[f32], eps: &[f32], t: f64, sigma_min: f64) -> (Vec<f32>, Vec<f32>) {
    let a = 1.0 - t;
    let b = sigma_min + (1.0 - sigma_min) * t;
    let xt = x0
        .iter()
        .zip(eps)
        .map(|(&x, &e)| (a * x as f64 + b * e as f64) as f32)
        .collect();
    let v = x0
        .iter()
        .zip(eps)
        .map(|(&x, &e)| ((1.0 - sigma_min) * e as f64 - x as f64) as f32)
        .collect();
    (xt, v)
}

/// `(mean((p − y)²), d/dp)`.
pub fn mse(pred: &[f32], target: &[f32]) -> (f64, Vec<f32>) {
    let n = pred.len().max(1) as f64;
    let mut l = 0.0;
    let g = pred
        .iter()
        .zip(target)
        .map(|(&p, &y)| {
            let d = p as f64 - y as f64;
            l += d * d;
            (2.0 * d / n) as f32
        })
        .collect();
    (l / n, g)
}
