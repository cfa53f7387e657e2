//! An exact reparametrisation of a stage-1 VAE that scales its latent by `1/s`
//! (`contactgen train rescale-vae`), for flow training.
//!
//! The flow's noise has unit variance, so the data's scale sets how long the noise hides the
//! latent: at `x_t = (1 − t)·x0 + t·ε`, a coarse structure spread over `N` latent values stays
//! visible down to a per-value signal-to-noise `((1 − t)/t · σ₀)²` of about `1/N`. With the
//! embedded VAE's latent (std σ₀ ≈ 1.5 per value over household data, `examples/latent_stats`),
//! the coarse shape of an 8³×8 latent shows through the noise from about t ≈ 0.96–0.99 down, so the
//! flow needs the image only above it, a sliver of TRELLIS's logit-normal training times. Dividing
//! the latent by `s` lengthens that range without touching the sampler, the layouts or any code
//! path: the same released VAE classes, with
//! - encoder `out_layer.2` (conv → `[mean | logvar]`, `2·L` output channels): the mean's `L`
//!   output channels' weights and biases × `1/s`, the logvar's biases `− 2·ln s` (the posterior
//!   `N(mean/s, σ²/s²)`: the same distribution, scaled);
//! - decoder `input_layer` (conv from the `L` latent channels): weights × `s`, biases kept,
//!   so `dec'(z/s) = dec(z)` (a convolution is linear in its input).
//!
//! With `s` a power of two every scaled weight is exact in fp16 and f32 (short of subnormals).

use super::store::ParamStore;
use crate::{Error, Result};

/// Rescale the VAE held in `store` under `enc` / `dec` (see the module docs) by `s`, for
/// `latent` latent channels.
pub fn rescale_vae(
    store: &mut ParamStore,
    enc: &str,
    dec: &str,
    latent: usize,
    s: f32,
) -> Result<()> {
    if !(s.is_finite() && s > 0.0) {
        return Err(Error::invalid(format!(
            "rescale-vae: the scale must be a positive number, got {s}"
        )));
    }
    fn get(
        store: &mut ParamStore,
        key: String,
        rows: usize,
        latent: usize,
    ) -> Result<&mut super::store::Param> {
        let p = store
            .params
            .get_mut(&key)
            .ok_or_else(|| Error::invalid(format!("rescale-vae: no tensor {key}")))?;
        if p.shape.first() != Some(&rows) {
            return Err(Error::invalid(format!(
                "rescale-vae: {key} has shape {:?}, expected {rows} first (2 × {latent} latent \
                 channels for the encoder's output)",
                p.shape
            )));
        }
        Ok(p)
    }
    let w = get(
        store,
        format!("{enc}/out_layer.2.weight"),
        2 * latent,
        latent,
    )?;
    let per = w.data.len() / (2 * latent);
    w.data[..latent * per].iter_mut().for_each(|x| *x /= s);
    let b = get(store, format!("{enc}/out_layer.2.bias"), 2 * latent, latent)?;
    let shift = 2.0 * s.ln();
    for (i, x) in b.data.iter_mut().enumerate() {
        if i < latent {
            *x /= s;
        } else {
            *x -= shift;
        }
    }
    let key = format!("{dec}/input_layer.weight");
    let w = store
        .params
        .get_mut(&key)
        .ok_or_else(|| Error::invalid(format!("rescale-vae: no tensor {key}")))?;
    if w.shape.get(1) != Some(&latent) {
        return Err(Error::invalid(format!(
            "rescale-vae: {key} has shape {:?}, expected {latent} input channels",
            w.shape
        )));
    }
    w.data.iter_mut().for_each(|x| *x *= s);
    Ok(())
}
