//! Training of the stage-1 models with the hand-written backward passes: a parameter store
//! ([`store`]), AdamW + clipping + warm-up + EMA and resumable state ([`optim`]), the losses
//! ([`loss`]), the data source ([`data`]), the loop and export ([`run`]), the loss curve
//! ([`plot`]) the image encoder's view-aligned position-embedding start ([`pos_init`]), the VAE's
//! latent rescaling ([`rescale`]), the training-only patch-geometry head ([`aux_head`]) and the
//! identity start of the blocks a deeper resume adds ([`grow`]).
//!
//! What upstream TRELLIS does (read from `microsoft/TRELLIS`, `trellis/trainers/` and
//! `configs/`), and what is followed here:
//! - **SS VAE** (`SparseStructureVaeTrainer`, `configs/vae/ss_vae_conv3d_16l8_fp16.json`):
//!   `z = mean + exp(½·logvar)·ε` (posterior sample, reparameterised), `logits = dec(z)`.
//!   `loss_type` "dice" in the config (trainer default "bce"): with s = σ(logits),
//!   `dice = 1 − (2·Σ s·y + 1)/(Σ s + Σ y + 1)` summed over the whole batch (no BCE term in that
//!   mode); `kl = ½·mean(mean² + e^logvar − logvar − 1)`; `loss = dice + λ_kl·kl` with
//!   `lambda_kl = 0.001` (trainer default 1e-6). AdamW lr 1e-4, weight decay 0, EMA 0.9999,
//!   batch 4 per GPU, AdaptiveGradClipper(max_norm 1, 95th percentile).
//! - **SS flow** (`ImageConditionedFlowMatchingCFGTrainer`,
//!   `configs/generation/ss_flow_img_dit_L_16l8_fp16.json`): x0 = the VAE encoder's mean of
//!   the grid; `t = sigmoid(N(0,1)·std + mean)` with `t_schedule logitNormal mean 1.0, std 1.0`;
//!   `x_t = (1 − t)·x0 + (σ_min + (1 − σ_min)·t)·ε`, `σ_min = 1e-5`; target
//!   `v = (1 − σ_min)·ε − x0`; `loss = mse(model(x_t, 1000·t, cond), v)`; the condition of each
//!   sample is replaced by the negative condition (all zeros, `zeros_like(cond)`) with
//!   `p_uncond = 0.1`. AdamW lr 1e-4, weight decay 0, EMA 0.9999, batch 8 per GPU, same clipper.
//!   Upstream keeps DINOv2 frozen; here the small image encoder is trained jointly (its
//!   gradient comes from the DiT's cross-attention condition input). For Amodal3R the whole
//!   condition (tokens and ratio rows) is zeroed on a drop, as its sampler's negative condition.
//!
//! Differences: gradient clipping is a plain global-norm clip at `grad_clip` (not the adaptive
//! percentile clipper); training is f32 throughout (no fp16 master/loss scaling); the flow
//! model's `pos_emb` is a fixed buffer (not trained), as upstream.

pub mod aux_head;
pub mod data;
pub mod grow;
pub mod loss;
pub mod optim;
pub mod plot;
pub mod pos_init;
pub mod rescale;
pub mod run;
pub mod store;
pub mod widen;

pub use data::{Batch, Dataset, ShapesDataset};
pub use optim::{AdamWConfig, TrainState};
pub use run::{train, Kind, Task, TrainConfig};
pub use store::{Param, ParamStore};
