//! The training loop: [`TrainConfig`] (the JSON of `contactgen train --config`), the two tasks
//! ([`Task::Vae`], [`Task::Flow`]) that turn a batch into a loss and named gradients, and
//! [`train`], which runs steps with logging, resumable checkpoints and the final EMA export.

use super::aux_head::{AuxGrads, AuxHead};
use super::data::{Batch, Dataset};
use super::loss::{flow_pair, kl_loss, logit_normal, mse, recon_loss, VaeLoss};
use super::optim::{step_seed, AdamWConfig, TrainState};
use super::store::ParamStore;
use crate::backend::{Backend, TensorInfo};
use crate::flow::rng::Rng;
use crate::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use crate::models::random::random_checkpoint;
use crate::models::{Decoder, Encoder, FlowModel};
use crate::weights::{Checkpoint, ModelConfig};
use crate::{Error, Result};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Model names inside the parameter store (and the checkpoint stems under `ckpts/`).
pub const ENC: &str = "ss_enc";
pub const DEC: &str = "ss_dec";
pub const FLOW: &str = "ss_flow";
pub const IMAGE_ENCODER: &str = "image_encoder";

/// What is trained.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Vae,
    Flow,
}

/// A training run's settings (see the CLI doc for the JSON keys).
#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub kind: Kind,
    /// `{"name", "args"}` of the encoder / decoder (vae) or of the flow model (flow).
    pub encoder_json: Option<Value>,
    pub decoder_json: Option<Value>,
    pub flow_json: Option<Value>,
    pub image_encoder: Option<Dinov2Config>,
    /// Folder of a `train vae` run (flow).
    pub vae_dir: Option<PathBuf>,
    pub batch_size: usize,
    pub steps: u64,
    pub log_every: u64,
    pub checkpoint_every: u64,
    pub seed: u64,
    pub opt: AdamWConfig,
    pub vae_loss: VaeLoss,
    pub lambda_kl: f64,
    pub p_uncond: f64,
    /// `"image_pos_init": "view"`: the image encoder's `pos_embed` starts view-aligned
    /// ([`super::pos_init`]); `"random"` (default): DINOv2's random start.
    pub view_pos_init: bool,
    /// `"cross_attn_init": "view"`: head 0 of every block's image cross-attention starts
    /// position-matching ([`super::pos_init::view_aligned_cross_attn`]); `"random"` (default).
    /// Needs `"image_pos_init": "view"`.
    pub view_cross_init: bool,
    pub t_mean: f64,
    pub t_std: f64,
    pub sigma_min: f64,
    /// `"aux_head": {"weight": w}`: weight of the training-only patch-geometry head's loss
    /// ([`super::aux_head`]); 0 (default, key absent) trains without it.
    pub aux_weight: f64,
    /// `"aux_head": {"patch_bias": true}`: the head also has a per-patch bias.
    pub aux_patch_bias: bool,
    /// Occupancy grid side for VAE training (flow: implied by the VAE and the flow resolution).
    pub resolution: usize,
    /// The raw JSON (stored in the training state).
    pub raw: Value,
}

fn get_f(v: &Value, k: &str, d: f64, p: &Path) -> Result<f64> {
    match v.get(k) {
        None | Some(Value::Null) => Ok(d),
        Some(x) => x
            .as_f64()
            .ok_or_else(|| Error::format(p, format!("{k:?} must be a number"))),
    }
}

fn get_u(v: &Value, k: &str, d: u64, p: &Path) -> Result<u64> {
    match v.get(k) {
        None | Some(Value::Null) => Ok(d),
        Some(x) => x
            .as_u64()
            .ok_or_else(|| Error::format(p, format!("{k:?} must be a non-negative integer"))),
    }
}

/// `"lr_decay": {"start": S, "end": E, "final": F}` (F defaults to 0): the learning rate goes
/// linearly from its value at step S to F times it at step E ([`super::optim::LrDecay`]).
fn lr_decay(v: &Value, p: &Path) -> Result<Option<super::optim::LrDecay>> {
    let Some(d) = v.get("lr_decay").filter(|d| !d.is_null()) else {
        return Ok(None);
    };
    let bad = |why: &str| Error::format(p, format!("\"lr_decay\": {why} (got {d})"));
    if !d.is_object() {
        return Err(bad("expected {\"start\": S, \"end\": E, \"final\": F}"));
    }
    let start = get_u(d, "start", 0, p)?;
    let end = d
        .get("end")
        .and_then(|x| x.as_u64())
        .ok_or_else(|| bad("\"end\" (a step) is required"))?;
    let final_factor = get_f(d, "final", 0.0, p)?;
    if end <= start {
        return Err(bad("\"end\" must be after \"start\""));
    }
    if !(0.0..=1.0).contains(&final_factor) {
        return Err(bad("\"final\" must be in [0, 1]"));
    }
    Ok(Some(super::optim::LrDecay {
        start,
        end,
        final_factor,
    }))
}

impl TrainConfig {
    /// Parse a config (`path` for messages; relative `vae_dir` is resolved against its folder).
    pub fn from_json(kind: Kind, v: &Value, path: &Path) -> Result<TrainConfig> {
        let known = [
            "encoder",
            "decoder",
            "flow",
            "image_encoder",
            "vae_dir",
            "batch_size",
            "steps",
            "log_every",
            "checkpoint_every",
            "seed",
            "lr",
            "weight_decay",
            "warmup_steps",
            "lr_decay",
            "grad_clip",
            "ema_rate",
            "loss_type",
            "lambda_kl",
            "p_uncond",
            "image_pos_init",
            "cross_attn_init",
            "t_schedule",
            "sigma_min",
            "aux_head",
            "resolution",
            "comment",
            // data source (read by the CLI: crate::dataset)
            "data",
            "data_samples",
            "data_surface",
            "data_scans",
            "data_scan_prob",
            "data_crop_prob",
            "data_frame",
            "data_occluder_fill",
            "val_every",
            "val_samples",
        ];
        let obj = v
            .as_object()
            .ok_or_else(|| Error::format(path, "train config must be a JSON object"))?;
        if let Some(k) = obj.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(Error::format(
                path,
                format!("unknown key {k:?} (known: {})", known.join(", ")),
            ));
        }
        let model = |k: &str| -> Result<Option<Value>> {
            match v.get(k) {
                None => Ok(None),
                Some(j) => {
                    ModelConfig::from_json(path, j)
                        .map_err(|e| Error::format(path, format!("{k}: {e}")))?;
                    Ok(Some(j.clone()))
                }
            }
        };
        let (encoder_json, decoder_json, flow_json) =
            (model("encoder")?, model("decoder")?, model("flow")?);
        let need = |o: &Option<Value>, k: &str| -> Result<()> {
            if o.is_none() {
                return Err(Error::format(
                    path,
                    format!(
                        "train {}: missing {k:?}",
                        if kind == Kind::Vae { "vae" } else { "flow" }
                    ),
                ));
            }
            Ok(())
        };
        let image_encoder = match v.get("image_encoder") {
            None => None,
            Some(a) => {
                let c = get_u(a, "embed_dim", 0, path)? as usize;
                let ratio = get_f(a, "mlp_ratio", 4.0, path)?;
                Some(Dinov2Config {
                    embed_dim: c,
                    depth: get_u(a, "depth", 0, path)? as usize,
                    num_heads: get_u(a, "num_heads", 1, path)? as usize,
                    mlp_hidden: (c as f64 * ratio) as usize,
                    patch_size: get_u(a, "patch_size", 14, path)? as usize,
                    num_register_tokens: get_u(a, "num_register_tokens", 4, path)? as usize,
                    img_size: get_u(a, "img_size", 518, path)? as usize,
                    ln_eps: 1e-6,
                })
            }
        };
        match kind {
            Kind::Vae => {
                need(&encoder_json, "encoder")?;
                need(&decoder_json, "decoder")?;
            }
            Kind::Flow => {
                need(&flow_json, "flow")?;
                let ie = image_encoder
                    .as_ref()
                    .ok_or_else(|| Error::format(path, "train flow: missing \"image_encoder\""))?;
                if ie.embed_dim == 0
                    || ie.depth == 0
                    || ie.patch_size == 0
                    || ie.img_size % ie.patch_size != 0
                    || ie.num_heads == 0
                    || ie.embed_dim % ie.num_heads != 0
                {
                    return Err(Error::format(path, "image_encoder: need embed_dim, depth, num_heads, patch_size > 0, img_size divisible by patch_size and embed_dim by num_heads"));
                }
            }
        }
        let loss = match v
            .get("loss_type")
            .and_then(|x| x.as_str())
            .unwrap_or("dice")
        {
            "dice" => VaeLoss::Dice,
            "bce" => VaeLoss::Bce,
            o => {
                return Err(Error::format(
                    path,
                    format!("loss_type {o:?}: expected dice or bce"),
                ))
            }
        };
        let ts = v.get("t_schedule").cloned().unwrap_or(json!({}));
        let ts = ts.get("args").cloned().unwrap_or(ts);
        let clip = get_f(v, "grad_clip", 1.0, path)?;
        let (aux_weight, aux_patch_bias) = match v.get("aux_head") {
            None => (0.0, false),
            Some(a) => {
                let w = a
                    .get("weight")
                    .and_then(|x| x.as_f64())
                    .filter(|w| *w > 0.0);
                let pb = match a.get("patch_bias") {
                    None => Some(false),
                    Some(b) => b.as_bool(),
                };
                let extra = a.as_object().and_then(|o| {
                    o.keys()
                        .find(|k| !["weight", "patch_bias"].contains(&k.as_str()))
                });
                match (w, pb, extra) {
                    (Some(w), Some(pb), None) => (w, pb),
                    _ => {
                        return Err(Error::format(
                            path,
                            "\"aux_head\" must be {\"weight\": w, \"patch_bias\": true|false} \
                             with w > 0 (patch_bias optional)",
                        ))
                    }
                }
            }
        };
        let base = path.parent().unwrap_or(Path::new("."));
        let cfg = TrainConfig {
            kind,
            encoder_json,
            decoder_json,
            flow_json,
            image_encoder,
            vae_dir: v
                .get("vae_dir")
                .and_then(|x| x.as_str())
                .map(|s| base.join(s)),
            batch_size: get_u(v, "batch_size", 4, path)?.max(1) as usize,
            steps: get_u(v, "steps", 1000, path)?,
            log_every: get_u(v, "log_every", 1, path)?.max(1),
            checkpoint_every: get_u(v, "checkpoint_every", 100, path)?.max(1),
            seed: get_u(v, "seed", 0, path)?,
            opt: AdamWConfig {
                lr: get_f(v, "lr", 1e-4, path)?,
                weight_decay: get_f(v, "weight_decay", 0.0, path)?,
                warmup_steps: get_u(v, "warmup_steps", 0, path)?,
                decay: lr_decay(v, path)?,
                grad_clip: (clip > 0.0).then_some(clip),
                ema_rate: get_f(v, "ema_rate", 0.999, path)?,
                ..AdamWConfig::default()
            },
            vae_loss: loss,
            lambda_kl: get_f(v, "lambda_kl", 1e-3, path)?,
            p_uncond: get_f(v, "p_uncond", 0.1, path)?,
            view_pos_init: random_or_view(v, "image_pos_init", path)?,
            view_cross_init: random_or_view(v, "cross_attn_init", path)?,
            t_mean: get_f(&ts, "mean", 1.0, path)?,
            t_std: get_f(&ts, "std", 1.0, path)?,
            sigma_min: get_f(v, "sigma_min", 1e-5, path)?,
            aux_weight,
            aux_patch_bias,
            resolution: get_u(v, "resolution", 64, path)? as usize,
            raw: v.clone(),
        };
        Ok(cfg)
    }
}

/// A `"random"` (default, false) or `"view"` (true) start option `key` of a config.
fn random_or_view(v: &Value, key: &str, path: &Path) -> Result<bool> {
    match v.get(key).map(|x| x.as_str()) {
        None | Some(Some("random")) => Ok(false),
        Some(Some("view")) => Ok(true),
        Some(o) => Err(Error::format(
            path,
            format!("\"{key}\" must be \"random\" or \"view\", got {o:?}"),
        )),
    }
}

/// One step's result: total loss, named terms, and gradients under the store's keys.
pub struct StepOut {
    pub loss: f64,
    pub terms: Vec<(String, f64)>,
    pub grads: BTreeMap<String, Vec<f32>>,
}

/// What a step computes.
pub enum Task {
    Vae {
        encoder_json: Value,
        decoder_json: Value,
        loss: VaeLoss,
        lambda_kl: f64,
    },
    Flow {
        flow_json: Value,
        image_encoder: Dinov2Config,
        /// The frozen VAE encoder (its posterior mean is x0).
        vae_encoder: Box<Checkpoint>,
        p_uncond: f64,
        /// The image encoder's `pos_embed` starts view-aligned ([`super::pos_init`]).
        view_pos_init: bool,
        /// Head 0 of the image cross-attention starts position-matching
        /// ([`super::pos_init::view_aligned_cross_attn`]).
        view_cross_init: bool,
        t_mean: f64,
        t_std: f64,
        sigma_min: f64,
        /// Weight of the patch-geometry head's loss ([`super::aux_head`]); 0: no head.
        aux_weight: f64,
        /// The head has a per-patch bias.
        aux_patch_bias: bool,
    },
}

fn download_grads<B: Backend>(
    be: &B,
    model: &str,
    g: crate::models::ParamGrads<B>,
    out: &mut BTreeMap<String, Vec<f32>>,
) -> Result<()> {
    for (k, t) in g {
        let d = be.download(&t)?;
        let key = format!("{model}/{k}");
        match out.get_mut(&key) {
            Some(acc) => acc.iter_mut().zip(&d).for_each(|(a, b)| *a += b),
            None => {
                out.insert(key, d);
            }
        }
    }
    Ok(())
}

impl Task {
    /// The initial parameters (random, as [`crate::models::random`] draws them).
    pub fn init_params(&self, seed: u64) -> Result<ParamStore> {
        let mut s = ParamStore::default();
        match self {
            Task::Vae {
                encoder_json,
                decoder_json,
                ..
            } => {
                s.add_checkpoint(ENC, &random_checkpoint(encoder_json, seed, ENC)?)?;
                s.add_checkpoint(DEC, &random_checkpoint(decoder_json, seed + 1, DEC)?)?;
            }
            Task::Flow {
                flow_json,
                image_encoder,
                view_pos_init,
                view_cross_init,
                aux_weight,
                aux_patch_bias,
                ..
            } => {
                if *aux_weight > 0.0 {
                    let g = image_encoder.grid();
                    let patches = aux_patch_bias.then_some(g * g);
                    super::aux_head::add_params(&mut s, image_encoder.embed_dim, patches, seed + 2);
                }
                s.add_checkpoint(FLOW, &random_checkpoint(flow_json, seed, FLOW)?)?;
                let mut w = Dinov2Weights::random(image_encoder.clone(), seed + 1);
                let fc = match ModelConfig::from_json(Path::new(FLOW), flow_json)? {
                    ModelConfig::Flow(f) => f,
                    _ => return Err(Error::invalid("train flow: \"flow\" is not a flow model")),
                };
                if *view_pos_init {
                    let c = image_encoder.embed_dim;
                    if fc.model_channels != c {
                        return Err(Error::invalid(format!(
                            "\"image_pos_init\": \"view\" needs the image encoder's embed_dim ({c}) \
                             equal to the flow's model_channels ({}): the code is the flow's own \
                             position embedding",
                            fc.model_channels
                        )));
                    }
                    let g = image_encoder.grid();
                    // the class token's row keeps its random start
                    let old = w.replace_f32("pos_embed", vec![0.0; (1 + g * g) * c])?;
                    let v =
                        super::pos_init::view_aligned_pos_embed(g, c, fc.resolution, &old[..c])?;
                    w.replace_f32("pos_embed", v)?;
                }
                s.add_dinov2(IMAGE_ENCODER, &w);
                if *view_cross_init {
                    if !*view_pos_init {
                        return Err(Error::invalid(
                            "\"cross_attn_init\": \"view\" needs \"image_pos_init\": \"view\" \
                             (the keys' position codes it matches)",
                        ));
                    }
                    super::pos_init::view_aligned_cross_attn(
                        &mut s,
                        FLOW,
                        &fc,
                        super::pos_init::CROSS_ATTN_INIT_SCALE,
                    )?;
                }
            }
        }
        Ok(s)
    }

    /// Loss and gradients of one batch. All randomness (posterior noise, t, ε, condition drop)
    /// comes from `rng`.
    pub fn step<B: Backend>(
        &self,
        be: &B,
        params: &ParamStore,
        batch: &Batch,
        rng: &mut Rng,
    ) -> Result<StepOut> {
        match self {
            Task::Vae {
                encoder_json,
                decoder_json,
                loss,
                lambda_kl,
            } => {
                let enc = Encoder::load(be, &params.checkpoint(ENC, encoder_json)?)?;
                let dec = Decoder::load(be, &params.checkpoint(DEC, decoder_json)?)?;
                let (b, r) = (batch.batch, batch.resolution);
                let x = be.upload(&[b, 1, r, r, r], &batch.occupancy)?;
                let (mean_t, logvar_t) = enc.forward(be, &x)?;
                let zs = mean_t.shape().to_vec();
                let (mean, logvar) = (be.download(&mean_t)?, be.download(&logvar_t)?);
                let eps = rng.normals(mean.len());
                let std: Vec<f32> = logvar.iter().map(|&l| (0.5 * l).exp()).collect();
                let z: Vec<f32> = (0..mean.len()).map(|i| mean[i] + std[i] * eps[i]).collect();
                let zt = be.upload(&zs, &z)?;
                let logits = dec.forward(be, &zt)?;
                let (rec, dlog) = recon_loss(*loss, &be.download(&logits)?, &batch.occupancy);
                let (kl, dkm, dkl) = kl_loss(&mean, &logvar);
                let dlog_t = be.upload(logits.shape(), &dlog)?;
                let (gdec, dz) = dec.backward_params(be, &zt, &dlog_t)?;
                let dz = be.download(&dz)?;
                let lk = *lambda_kl as f32;
                let dmean: Vec<f32> = (0..z.len()).map(|i| dz[i] + lk * dkm[i]).collect();
                let dlv: Vec<f32> = (0..z.len())
                    .map(|i| dz[i] * eps[i] * 0.5 * std[i] + lk * dkl[i])
                    .collect();
                let (genc, _) =
                    enc.backward_params(be, &x, &be.upload(&zs, &dmean)?, &be.upload(&zs, &dlv)?)?;
                let mut grads = BTreeMap::new();
                download_grads(be, ENC, genc, &mut grads)?;
                download_grads(be, DEC, gdec, &mut grads)?;
                let name = match loss {
                    VaeLoss::Dice => "dice",
                    VaeLoss::Bce => "bce",
                };
                Ok(StepOut {
                    loss: rec + lambda_kl * kl,
                    terms: vec![(name.into(), rec), ("kl".into(), kl)],
                    grads,
                })
            }
            Task::Flow {
                flow_json,
                image_encoder,
                vae_encoder,
                p_uncond,
                t_mean,
                t_std,
                sigma_min,
                aux_weight,
                ..
            } => {
                let flow = FlowModel::load(be, &params.checkpoint(FLOW, flow_json)?)?;
                let aux = if *aux_weight > 0.0 {
                    Some(AuxHead::from_store(params)?)
                } else {
                    None
                };
                let dino = Dinov2::load(be, &params.dinov2(IMAGE_ENCODER, image_encoder)?)?;
                let venc = Encoder::load(be, vae_encoder)?;
                let (b, r) = (batch.batch, batch.resolution);
                let x = be.upload(&[b, 1, r, r, r], &batch.occupancy)?;
                let (mean_t, _) = venc.forward(be, &x)?;
                let xs = mean_t.shape().to_vec();
                let fr = flow.cfg.resolution;
                if xs[1..] != [flow.cfg.in_channels, fr, fr, fr] {
                    return Err(Error::invalid(format!(
                        "train flow: the VAE encodes the {r}³ grids to {:?} but the flow model reads [B, {}, {fr}, {fr}, {fr}]",
                        xs, flow.cfg.in_channels
                    )));
                }
                let x0 = be.download(&mean_t)?;
                let per = x0.len() / b;
                let s = image_encoder.img_size;
                let cc = flow.cfg.cond_channels;
                if batch.image_size != s || batch.images.len() != b * 3 * s * s {
                    return Err(Error::invalid(format!(
                        "train flow: batch has {} image values at size {}, expected [{b}, 3, {s}, {s}]",
                        batch.images.len(), batch.image_size
                    )));
                }
                if cc != image_encoder.embed_dim {
                    return Err(Error::invalid(format!(
                        "train flow: flow cond_channels {cc} != image_encoder embed_dim {}",
                        image_encoder.embed_dim
                    )));
                }
                let m_tok = image_encoder.tokens();
                let n_tok = if flow.cfg.amodal {
                    crate::models::flow::AMODAL_IMAGE_TOKENS
                        + 2 * crate::models::flow::AMODAL_MASK_TOKENS
                } else {
                    m_tok
                };
                if flow.cfg.amodal && m_tok != crate::models::flow::AMODAL_IMAGE_TOKENS {
                    return Err(Error::invalid(format!(
                        "train flow: an Amodal3R model needs 1374 image tokens (518² images, patch 14, 4 registers); the image encoder gives {m_tok}"
                    )));
                }
                let mut cond = Vec::with_capacity(b * n_tok * cc);
                let mut tapes = Vec::with_capacity(b);
                let patch0 = 1 + image_encoder.num_register_tokens;
                let grid = image_encoder.grid();
                // per kept item: dL_aux/d(patch tokens) [g², C], already scaled by w/B; the
                // head's parameter gradients summed over the batch
                let mut aux_dtok: Vec<Option<Vec<f32>>> = vec![None; b];
                let mut aux_loss = 0f64;
                let mut aux_grads: Option<AuxGrads> = None;
                let (mut xt, mut target, mut ts) = (Vec::new(), Vec::new(), Vec::new());
                for i in 0..b {
                    let drop = rng.uniform() < *p_uncond;
                    if drop {
                        cond.extend(std::iter::repeat_n(0.0, n_tok * cc));
                        tapes.push(None);
                    } else {
                        let img = &batch.images[i * 3 * s * s..(i + 1) * 3 * s * s];
                        let (c, tape) = dino.condition_with_tape(be, img, s)?;
                        let tokens = be.download(&c)?;
                        if let Some(head) = &aux {
                            let vox = r * r * r;
                            let occ = &batch.occupancy[i * vox..(i + 1) * vox];
                            let (l, g) = head.image_loss(&tokens, patch0, grid, occ, r)?;
                            let k = (*aux_weight / b as f64) as f32;
                            aux_loss += l / b as f64;
                            aux_dtok[i] = Some(g.tokens.iter().map(|d| k * d).collect());
                            aux_grads
                                .get_or_insert_with(|| g.params_zeroed())
                                .add_params_scaled(&g, k);
                        }
                        cond.extend(sample_condition(batch, i, tokens, flow.cfg.amodal, cc)?);
                        tapes.push(Some(tape));
                    }
                    let t = logit_normal(rng, *t_mean, *t_std);
                    let eps = rng.normals(per);
                    let (a, v) = flow_pair(&x0[i * per..(i + 1) * per], &eps, t, *sigma_min);
                    xt.extend(a);
                    target.extend(v);
                    ts.push((t * 1000.0) as f32);
                }
                let pc = flow.prepare_cond(be, &cond, &[b, n_tok, cc])?;
                let xt_t = be.upload(&xs, &xt)?;
                let o = flow.forward(be, &xt_t, &ts, &pc, &[], true)?;
                let (l, dv) = mse(&be.download(&o.v)?, &target);
                let tape = o
                    .tape
                    .ok_or_else(|| Error::invalid("flow forward kept no tape"))?;
                let fg = flow.backward_params(be, &tape, &pc, &be.upload(&xs, &dv)?)?;
                let mut grads = BTreeMap::new();
                download_grads(be, FLOW, fg.params, &mut grads)?;
                let mut dcond = be.download(&fg.cond)?;
                for (i, tp) in tapes.iter().enumerate() {
                    if let Some(tp) = tp {
                        let di = &mut dcond[i * m_tok * cc..(i + 1) * m_tok * cc];
                        if let Some(d) = &aux_dtok[i] {
                            di[patch0 * cc..(patch0 + grid * grid) * cc]
                                .iter_mut()
                                .zip(d)
                                .for_each(|(a, x)| *a += x);
                        }
                        let gi = be.upload(&[1, m_tok, cc], di)?;
                        let g = dino.condition_backward_params(be, tp, &gi)?;
                        download_grads(be, IMAGE_ENCODER, g, &mut grads)?;
                    }
                }
                let mut terms = vec![("mse".into(), l)];
                let mut loss = l;
                if aux.is_some() {
                    // every condition dropped: the head has no gradient this step
                    grads.extend(aux_grads.map(AuxGrads::into_params).unwrap_or_default());
                    terms.push(("aux".into(), aux_loss));
                    loss += *aux_weight * aux_loss;
                }
                Ok(StepOut { loss, terms, grads })
            }
        }
    }
}

/// Batch item `i`'s flow condition from its image tokens: the tokens themselves (TRELLIS), or
/// Amodal3R's tokens + visibility + occlusion rows from the batch's patch ratios.
fn sample_condition(
    batch: &Batch,
    i: usize,
    tokens: Vec<f32>,
    amodal: bool,
    cc: usize,
) -> Result<Vec<f32>> {
    if !amodal {
        return Ok(tokens);
    }
    let np = crate::models::flow::AMODAL_MASK_TOKENS;
    let b = batch.batch;
    if batch.vis_ratio.len() != b * np || batch.occ_ratio.len() != b * np {
        return Err(Error::invalid(
            "train flow: an Amodal3R model needs vis_ratio and occ_ratio [B, 1369] in the batch",
        ));
    }
    crate::vision::amodal::assemble_condition(
        &tokens,
        &batch.vis_ratio[i * np..(i + 1) * np],
        &batch.occ_ratio[i * np..(i + 1) * np],
        cc,
    )
}

/// The flow-matching times of the validation loss (a fixed grid, so the curve does not move
/// with the t draw).
pub const VAL_T_GRID: [f64; 5] = [0.1, 0.3, 0.5, 0.7, 0.9];

/// Validation items per forward (bounds the memory of a large validation batch).
const VAL_CHUNK: usize = 4;

impl Task {
    /// Validation metrics of `params` (the EMA weights) on a fixed batch, no gradients:
    /// - VAE: `val_iou` (decoded logits > 0 against the occupancy, over the whole batch) and
    ///   `val_dice` (`1 −` the soft dice loss) of the posterior mean (no sampling);
    /// - flow: `val_mse` (mean) and `val_mse_t<t>` per time of [`VAL_T_GRID`], with noise from
    ///   `seed` and every condition kept, and `val_mse_uncond`, the mean with the same noise and
    ///   the condition dropped (zeros, as training's `p_uncond` drops it), and
    ///   `val_mse_uncond_t<t>` per time: the gap between the two is what the image tells the
    ///   model, and where on the t grid it tells it.
    pub fn validate<B: Backend>(
        &self,
        be: &B,
        params: &ParamStore,
        batch: &Batch,
        seed: u64,
    ) -> Result<Vec<(String, f64)>> {
        let (b, r) = (batch.batch, batch.resolution);
        let vox = r * r * r;
        match self {
            Task::Vae {
                encoder_json,
                decoder_json,
                ..
            } => {
                let enc = Encoder::load(be, &params.checkpoint(ENC, encoder_json)?)?;
                let dec = Decoder::load(be, &params.checkpoint(DEC, decoder_json)?)?;
                let (mut inter, mut uni, mut ps, mut py, mut psy) = (0f64, 0f64, 0f64, 0f64, 0f64);
                for c0 in (0..b).step_by(VAL_CHUNK) {
                    let n = VAL_CHUNK.min(b - c0);
                    let occ = &batch.occupancy[c0 * vox..(c0 + n) * vox];
                    let x = be.upload(&[n, 1, r, r, r], occ)?;
                    let (mean, _) = enc.forward(be, &x)?;
                    let logits = be.download(&dec.forward(be, &mean)?)?;
                    for (&l, &y) in logits.iter().zip(occ) {
                        let (p, y) = (l > 0.0, y > 0.5);
                        inter += (p && y) as u8 as f64;
                        uni += (p || y) as u8 as f64;
                        let s = 1.0 / (1.0 + (-l as f64).exp());
                        ps += s;
                        py += y as u8 as f64;
                        psy += s * y as u8 as f64;
                    }
                }
                Ok(vec![
                    ("val_iou".into(), inter / uni.max(1.0)),
                    ("val_dice".into(), (2.0 * psy + 1.0) / (ps + py + 1.0)),
                ])
            }
            Task::Flow {
                flow_json,
                image_encoder,
                vae_encoder,
                sigma_min,
                aux_weight,
                ..
            } => {
                let flow = FlowModel::load(be, &params.checkpoint(FLOW, flow_json)?)?;
                let dino = Dinov2::load(be, &params.dinov2(IMAGE_ENCODER, image_encoder)?)?;
                let venc = Encoder::load(be, vae_encoder)?;
                let aux = if *aux_weight > 0.0 {
                    Some(AuxHead::from_store(params)?)
                } else {
                    None
                };
                let (patch0, grid) = (1 + image_encoder.num_register_tokens, image_encoder.grid());
                let mut aux_sum = 0f64;
                let s = image_encoder.img_size;
                let cc = flow.cfg.cond_channels;
                let mut rng = Rng::new(seed);
                let mut sums = vec![0f64; VAL_T_GRID.len()];
                // the same noise and times with the condition dropped (zeros, as in training's
                // p_uncond and the sampler's CFG): how much the image tells the model
                let mut sums_uncond = vec![0f64; VAL_T_GRID.len()];
                for c0 in (0..b).step_by(VAL_CHUNK) {
                    let n = VAL_CHUNK.min(b - c0);
                    let x =
                        be.upload(&[n, 1, r, r, r], &batch.occupancy[c0 * vox..(c0 + n) * vox])?;
                    let (mean_t, _) = venc.forward(be, &x)?;
                    let xs = mean_t.shape().to_vec();
                    let x0 = be.download(&mean_t)?;
                    let per = x0.len() / n;
                    let mut cond = Vec::new();
                    for i in c0..c0 + n {
                        let img = &batch.images[i * 3 * s * s..(i + 1) * 3 * s * s];
                        let tokens = be.download(&dino.condition(be, img, s)?)?;
                        if let Some(head) = &aux {
                            let occ = &batch.occupancy[i * vox..(i + 1) * vox];
                            aux_sum += head.image_loss(&tokens, patch0, grid, occ, r)?.0;
                        }
                        cond.extend(sample_condition(batch, i, tokens, flow.cfg.amodal, cc)?);
                    }
                    let n_tok = cond.len() / (n * cc);
                    let pc = flow.prepare_cond(be, &cond, &[n, n_tok, cc])?;
                    let pc0 = flow.prepare_cond(be, &vec![0.0; cond.len()], &[n, n_tok, cc])?;
                    for (k, &t) in VAL_T_GRID.iter().enumerate() {
                        let (mut xt, mut target) = (Vec::new(), Vec::new());
                        for i in 0..n {
                            let eps = rng.normals(per);
                            let (a, v) =
                                flow_pair(&x0[i * per..(i + 1) * per], &eps, t, *sigma_min);
                            xt.extend(a);
                            target.extend(v);
                        }
                        let ts = vec![(t * 1000.0) as f32; n];
                        let xt = be.upload(&xs, &xt)?;
                        let o = flow.forward(be, &xt, &ts, &pc, &[], false)?;
                        sums[k] += mse(&be.download(&o.v)?, &target).0 * n as f64;
                        let o = flow.forward(be, &xt, &ts, &pc0, &[], false)?;
                        sums_uncond[k] += mse(&be.download(&o.v)?, &target).0 * n as f64;
                    }
                }
                let mut out: Vec<(String, f64)> = VAL_T_GRID
                    .iter()
                    .zip(&sums)
                    .map(|(t, s)| (format!("val_mse_t{t}"), s / b as f64))
                    .collect();
                let m = sums.iter().sum::<f64>() / (b * VAL_T_GRID.len()) as f64;
                out.insert(0, ("val_mse".into(), m));
                let mu = sums_uncond.iter().sum::<f64>() / (b * VAL_T_GRID.len()) as f64;
                out.push(("val_mse_uncond".into(), mu));
                out.extend(
                    VAL_T_GRID
                        .iter()
                        .zip(&sums_uncond)
                        .map(|(t, s)| (format!("val_mse_uncond_t{t}"), s / b as f64)),
                );
                if aux.is_some() {
                    out.push(("val_aux".into(), aux_sum / b as f64));
                }
                Ok(out)
            }
        }
    }
}

/// A fixed validation batch and how often to evaluate it (steps; the EMA weights are
/// evaluated after every `every`-th step and after the last one).
pub struct Validation<'a> {
    pub batch: &'a Batch,
    pub every: u64,
    pub seed: u64,
}

/// Summary of a finished [`train`] call.
#[derive(Clone, Debug)]
pub struct RunSummary {
    pub first_step: u64,
    pub last_step: u64,
    pub losses: Vec<(u64, f64)>,
    /// Mean wall time of one step (data + forward + backward + update), seconds.
    pub seconds_per_step: f64,
}

/// Set up the task of a config: for flow, the frozen VAE encoder from `vae_dir`
/// (`<vae_dir>/ckpts/ss_enc`).
pub fn make_task(cfg: &TrainConfig) -> Result<Task> {
    Ok(match cfg.kind {
        Kind::Vae => Task::Vae {
            encoder_json: cfg
                .encoder_json
                .clone()
                .ok_or_else(|| Error::invalid("no encoder config"))?,
            decoder_json: cfg
                .decoder_json
                .clone()
                .ok_or_else(|| Error::invalid("no decoder config"))?,
            loss: cfg.vae_loss,
            lambda_kl: cfg.lambda_kl,
        },
        Kind::Flow => {
            let vd = cfg.vae_dir.as_ref().ok_or_else(|| {
                Error::usage("train flow needs the VAE run's folder (--vae DIR or \"vae_dir\")")
            })?;
            Task::Flow {
                flow_json: cfg
                    .flow_json
                    .clone()
                    .ok_or_else(|| Error::invalid("no flow config"))?,
                image_encoder: cfg
                    .image_encoder
                    .clone()
                    .ok_or_else(|| Error::invalid("no image_encoder config"))?,
                vae_encoder: Box::new(Checkpoint::open(&vd.join("ckpts").join(ENC))?),
                p_uncond: cfg.p_uncond,
                view_pos_init: cfg.view_pos_init,
                view_cross_init: cfg.view_cross_init,
                t_mean: cfg.t_mean,
                t_std: cfg.t_std,
                sigma_min: cfg.sigma_min,
                aux_weight: cfg.aux_weight,
                aux_patch_bias: cfg.aux_patch_bias,
            }
        }
    })
}

/// Occupancy resolution a run trains on.
pub fn data_resolution(cfg: &TrainConfig, task: &Task) -> Result<usize> {
    match task {
        Task::Vae { .. } => Ok(cfg.resolution),
        Task::Flow {
            vae_encoder,
            flow_json,
            ..
        } => {
            let ModelConfig::Encoder(v) = &vae_encoder.config else {
                return Err(Error::format(
                    &vae_encoder.json_path,
                    "not a SparseStructureEncoder",
                ));
            };
            let ModelConfig::Flow(f) = ModelConfig::from_json(Path::new(FLOW), flow_json)? else {
                return Err(Error::invalid("flow config is not a flow model"));
            };
            Ok(f.resolution << v.channels.len().saturating_sub(1))
        }
    }
}

/// The training-state stem in a run folder.
pub fn state_stem(out: &Path) -> PathBuf {
    out.join("train_state")
}

/// Run (or resume) training in `out` until `steps` steps are done in total: one line of JSON per
/// step in `out/log.jsonl` (`step`, `loss`, the terms, `lr`, `grad_norm`, `seconds`), the
/// resumable state `out/train_state.{json,safetensors}` every `checkpoint_every` steps and at
/// the end, then the EMA weights as released checkpoints under `out/ckpts/` (plus, for flow, the
/// image encoder and a `pipeline.json` that makes `out` a model folder) and `out/loss.png`.
pub fn train<B: Backend>(
    be: &B,
    cfg: &TrainConfig,
    task: &Task,
    data: &mut dyn Dataset,
    out: &Path,
    resume: bool,
    steps: u64,
) -> Result<RunSummary> {
    train_validated(be, cfg, task, data, out, resume, steps, None)
}

/// [`train`] with a validation batch: its metrics ([`Task::validate`], EMA weights) go to
/// `out/val.jsonl` (`step` plus the metrics), one line per evaluation; lines of steps beyond a
/// resumed state are dropped as the log's are.
#[allow(clippy::too_many_arguments)]
pub fn train_validated<B: Backend>(
    be: &B,
    cfg: &TrainConfig,
    task: &Task,
    data: &mut dyn Dataset,
    out: &Path,
    resume: bool,
    steps: u64,
    val: Option<Validation<'_>>,
) -> Result<RunSummary> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let stem = state_stem(out);
    let log_path = out.join("log.jsonl");
    let mut state = if resume && stem.with_extension("json").exists() {
        let mut s = TrainState::load(&stem)?;
        if s.config != cfg.raw {
            eprintln!("warning: resuming {} with a changed config", out.display());
        }
        // parameters the config adds (e.g. "aux_head") start fresh; nothing is dropped
        let added = s.add_missing(&task.init_params(cfg.seed)?);
        let grown = super::grow::identity_new_blocks(&mut s, &added);
        if !grown.is_empty() {
            eprintln!(
                "resuming {}: new {} start as the identity, so the resumed model computes what \
                 the shallower one did",
                out.display(),
                grown.join(", ")
            );
        }
        if !added.is_empty() {
            eprintln!(
                "resuming {} at step {}: {} new parameter tensor(s) start fresh (Adam's bias \
                 correction counting from step {}): {}",
                out.display(),
                s.step,
                added.len(),
                s.step,
                super::grow::summarise_keys(&added)
            );
        }
        s
    } else {
        TrainState::new(task.init_params(cfg.seed)?, cfg.seed, cfg.raw.clone())
    };
    // keep the log lines of the steps the state has
    let mut kept = String::new();
    let mut losses = Vec::new();
    if state.step > 0 {
        if let Ok(text) = std::fs::read_to_string(&log_path) {
            for line in text.lines() {
                let v: Value = serde_json::from_str(line).unwrap_or(Value::Null);
                if let (Some(s), Some(l)) = (v["step"].as_u64(), v["loss"].as_f64()) {
                    if s <= state.step {
                        kept.push_str(line);
                        kept.push('\n');
                        losses.push((s, l));
                    }
                }
            }
        }
    }
    std::fs::write(&log_path, &kept).map_err(|e| Error::io(&log_path, e))?;
    let val_path = out.join("val.jsonl");
    let mut val_kept = String::new();
    if state.step > 0 {
        if let Ok(text) = std::fs::read_to_string(&val_path) {
            for line in text.lines() {
                let v: Value = serde_json::from_str(line).unwrap_or(Value::Null);
                if v["step"].as_u64().is_some_and(|s| s <= state.step) {
                    val_kept.push_str(line);
                    val_kept.push('\n');
                }
            }
        }
    }
    if val.is_some() || !val_kept.is_empty() {
        std::fs::write(&val_path, &val_kept).map_err(|e| Error::io(&val_path, e))?;
    }
    let run_val = |state: &TrainState| -> Result<()> {
        let Some(v) = &val else { return Ok(()) };
        let t = std::time::Instant::now();
        let m = task.validate(be, &state.ema_store(), v.batch, v.seed)?;
        let mut line = json!({"step": state.step, "seconds": t.elapsed().as_secs_f64()});
        let mut msg = format!("val step {}", state.step);
        for (k, x) in &m {
            line[k] = json!(x);
            if !k.contains("_t") {
                msg.push_str(&format!(" {k} {x:.5}"));
            }
        }
        println!("{msg}");
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&val_path)
            .map_err(|e| Error::io(&val_path, e))?;
        writeln!(f, "{line}").map_err(|e| Error::io(&val_path, e))
    };
    let mut log = std::fs::OpenOptions::new()
        .append(true)
        .open(&log_path)
        .map_err(|e| Error::io(&log_path, e))?;
    let first = state.step;
    let t0 = std::time::Instant::now();
    while state.step < steps {
        let ts = std::time::Instant::now();
        let mut rng = Rng::new(step_seed(state.seed, state.step));
        let batch = data.sample(&mut rng, cfg.batch_size)?;
        let mut so = task.step(be, &state.params, &batch, &mut rng)?;
        let lr = cfg.opt.lr_at(state.step);
        let norm = state.apply(&cfg.opt, &mut so.grads)?;
        let mut line = json!({"step": state.step, "loss": so.loss, "lr": lr, "grad_norm": norm,
            "seconds": ts.elapsed().as_secs_f64()});
        for (k, v) in &so.terms {
            line[k] = json!(v);
        }
        writeln!(log, "{line}").map_err(|e| Error::io(&log_path, e))?;
        losses.push((state.step, so.loss));
        if state.step % cfg.log_every == 0 {
            println!(
                "step {} loss {:.5} grad_norm {:.3e} ({:.3}s)",
                state.step,
                so.loss,
                norm,
                ts.elapsed().as_secs_f64()
            );
        }
        if state.step % cfg.checkpoint_every == 0 {
            state.save(&stem)?;
        }
        if val
            .as_ref()
            .is_some_and(|v| state.step % v.every.max(1) == 0)
        {
            run_val(&state)?;
        }
    }
    if let Some(v) = &val {
        if state.step % v.every.max(1) != 0 && state.step > first {
            run_val(&state)?;
        }
    }
    let done = state.step - first;
    let sps = if done > 0 {
        t0.elapsed().as_secs_f64() / done as f64
    } else {
        0.0
    };
    state.save(&stem)?;
    export(cfg, task, &state, out)?;
    super::plot::loss_curve(&losses, &out.join("loss.png"))?;
    Ok(RunSummary {
        first_step: first,
        last_step: state.step,
        losses,
        seconds_per_step: sps,
    })
}

/// Write the EMA weights as released checkpoints (see [`train`]).
pub fn export(cfg: &TrainConfig, task: &Task, state: &TrainState, out: &Path) -> Result<()> {
    let ema = state.ema_store();
    let ck = out.join("ckpts");
    match task {
        Task::Vae {
            encoder_json,
            decoder_json,
            ..
        } => {
            ema.write_checkpoint(ENC, &ck.join(ENC), encoder_json)?;
            ema.write_checkpoint(DEC, &ck.join(DEC), decoder_json)?;
        }
        Task::Flow {
            flow_json,
            image_encoder,
            ..
        } => {
            ema.write_checkpoint(FLOW, &ck.join(FLOW), flow_json)?;
            ema.dinov2(IMAGE_ENCODER, image_encoder)?
                .save_hub(&out.join(IMAGE_ENCODER))?;
            let vd = cfg
                .vae_dir
                .as_ref()
                .ok_or_else(|| Error::invalid("no vae_dir"))?;
            for m in [ENC, DEC] {
                for ext in ["json", "safetensors"] {
                    let src = vd.join("ckpts").join(format!("{m}.{ext}"));
                    let dst = ck.join(format!("{m}.{ext}"));
                    std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
                }
            }
            let amodal = matches!(ModelConfig::from_json(Path::new(FLOW), flow_json)?, ModelConfig::Flow(f) if f.amodal);
            // the released pipelines' sampler settings (Amodal3R: 12 steps; TRELLIS: 25)
            let sp = if amodal {
                crate::flow::SamplerParams::amodal3r()
            } else {
                crate::flow::SamplerParams::trellis()
            };
            let p = json!({
                "name": if amodal { "Amodal3RImageTo3DPipeline" } else { "TrellisImageTo3DPipeline" },
                "args": {
                    "models": {
                        "sparse_structure_flow_model": format!("ckpts/{FLOW}"),
                        "sparse_structure_decoder": format!("ckpts/{DEC}"),
                        "sparse_structure_encoder": format!("ckpts/{ENC}")
                    },
                    "sparse_structure_sampler": {
                        "name": "FlowEulerGuidanceIntervalSampler",
                        "args": {"sigma_min": cfg.sigma_min},
                        "params": {"steps": sp.steps, "cfg_strength": sp.cfg_strength,
                                   "cfg_interval": sp.cfg_interval, "rescale_t": sp.rescale_t}
                    },
                    "image_cond_model": IMAGE_ENCODER
                }
            });
            let mut p = p;
            // the generator frame of the targets (crate::pipeline::GeneratorFrame; absent =
            // the object frame, as in the released pipelines)
            if let Some(f) = cfg.raw.get("data_frame").and_then(|f| f.as_str()) {
                p["args"]["frame"] = json!(f);
            }
            // the colour of occluded pixels in the picture (crate::vision::amodal; absent =
            // black, as upstream)
            if let Some(f) = cfg.raw.get("data_occluder_fill") {
                p["args"]["occluder_fill"] = f.clone();
            }
            let text =
                serde_json::to_string_pretty(&p).map_err(|e| Error::invalid(e.to_string()))?;
            super::store::write_atomic(&out.join("pipeline.json"), text.as_bytes())?;
        }
    }
    Ok(())
}
