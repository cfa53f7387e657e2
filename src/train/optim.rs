//! AdamW with decoupled weight decay, global-norm gradient clipping, learning-rate warm-up, an EMA
//! of the weights, and the resumable training state ([`TrainState`]).
//!
//! One step with gradient g (after clipping), learning rate η_t = η·min(1, (t+1)/warmup),
//! t the number of steps already taken (PyTorch `AdamW` order):
//! ```text
//! p ← p·(1 − η_t·λ)            (only where Param::decay)
//! m ← β₁·m + (1 − β₁)·g        v ← β₂·v + (1 − β₂)·g²
//! p ← p − η_t · (m / (1 − β₁^(t+1))) / (√(v / (1 − β₂^(t+1))) + ε)
//! ema ← r·ema + (1 − r)·p
//! ```
//! Clipping: with G = √(Σ g²) over every trainable gradient, g ← g·c/(G + 1e-6) when G > c.
//!
//! A tensor added to a resumed state ([`TrainState::add_missing`], a deeper config) starts its
//! moments at step `s₀` (its entry in [`TrainState::born`]) and its bias correction counts its
//! own steps, `1 − β^(t+1−s₀)`: its first update is `η_t·g/(|g| + ε)` as for a fresh run, not
//! the `η_t·0.1·g/√(0.001·g²) ≈ 3.2·η_t` that the global count (`1 − β^t ≈ 1` late in a run)
//! would give. The learning rate's warm-up and decay stay on the global step.

use super::store::{write_atomic, Param, ParamStore};
use crate::weights::safetensors::SafeTensors;
use crate::{Error, Result};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// Optimiser hyper-parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub warmup_steps: u64,
    /// A linear decay of the learning rate (`"lr_decay"` in a run's config).
    pub decay: Option<LrDecay>,
    /// Global-norm clip threshold (`None` = no clipping).
    pub grad_clip: Option<f64>,
    pub ema_rate: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            warmup_steps: 0,
            decay: None,
            grad_clip: Some(1.0),
            ema_rate: 0.999,
        }
    }
}

/// The learning rate's linear decay: factor 1 up to step `start`, `final_factor` from step `end`
/// on, linear in between (`start < end`). A "warmup-stable-decay" schedule: a constant-rate run
/// can be branched at any step and decayed on a copy of its state for a release, while the
/// constant-rate state goes on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LrDecay {
    pub start: u64,
    pub end: u64,
    pub final_factor: f64,
}

impl LrDecay {
    /// The factor at step t.
    pub fn factor(&self, step: u64) -> f64 {
        if step <= self.start {
            return 1.0;
        }
        let f = ((step - self.start) as f64 / (self.end - self.start) as f64).min(1.0);
        1.0 - (1.0 - self.final_factor) * f
    }
}

impl AdamWConfig {
    /// η_t for step t (0-based): the warmup ramp, times the decay's factor.
    pub fn lr_at(&self, step: u64) -> f64 {
        let warm = if self.warmup_steps == 0 {
            1.0
        } else {
            ((step + 1) as f64 / self.warmup_steps as f64).min(1.0)
        };
        self.lr * warm * self.decay.map_or(1.0, |d| d.factor(step))
    }
}

/// Everything that makes a run resumable: weights, Adam moments, EMA, step, RNG seed and the
/// run's config. The training RNG of step t is `Rng::new(step_seed(seed, t))`, so (seed, step)
/// is the whole RNG state.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainState {
    pub params: ParamStore,
    pub m: BTreeMap<String, Vec<f32>>,
    pub v: BTreeMap<String, Vec<f32>>,
    pub ema: BTreeMap<String, Vec<f32>>,
    /// The step at which each tensor added by [`TrainState::add_missing`] after step 0 started
    /// its moments (tensors of the first step are absent: they count from 0). Saved as the
    /// parameter's `"born"` in the state's JSON.
    pub born: BTreeMap<String, u64>,
    pub step: u64,
    pub seed: u64,
    pub config: Value,
}

/// The seed of step t's RNG.
pub fn step_seed(seed: u64, step: u64) -> u64 {
    seed ^ step.wrapping_add(1).wrapping_mul(0xD134_2543_DE82_EF95)
}

/// `√(Σ g²)` over the gradients, in f64.
pub fn global_norm(grads: &BTreeMap<String, Vec<f32>>) -> f64 {
    grads
        .values()
        .flat_map(|g| g.iter())
        .map(|&x| x as f64 * x as f64)
        .sum::<f64>()
        .sqrt()
}

impl TrainState {
    /// A fresh state: zero moments, EMA = the initial weights, step 0.
    pub fn new(params: ParamStore, seed: u64, config: Value) -> Self {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        let mut ema = BTreeMap::new();
        for (k, p) in params.params.iter().filter(|(_, p)| p.trainable) {
            m.insert(k.clone(), vec![0.0; p.data.len()]);
            v.insert(k.clone(), vec![0.0; p.data.len()]);
            ema.insert(k.clone(), p.data.clone());
        }
        TrainState {
            params,
            m,
            v,
            ema,
            born: BTreeMap::new(),
            step: 0,
            seed,
            config,
        }
    }

    /// Add the parameters of `fresh` this state lacks, with zero moments and EMA = their
    /// value (as [`TrainState::new`] starts them) and their bias correction counting from the
    /// present step ([`TrainState::born`]); returns their keys. Existing ones are kept.
    pub fn add_missing(&mut self, fresh: &ParamStore) -> Vec<String> {
        let mut added = Vec::new();
        for (k, p) in &fresh.params {
            if self.params.params.contains_key(k) {
                continue;
            }
            if p.trainable {
                self.m.insert(k.clone(), vec![0.0; p.data.len()]);
                self.v.insert(k.clone(), vec![0.0; p.data.len()]);
                self.ema.insert(k.clone(), p.data.clone());
                if self.step > 0 {
                    self.born.insert(k.clone(), self.step);
                }
            }
            self.params.params.insert(k.clone(), p.clone());
            added.push(k.clone());
        }
        added
    }

    /// One optimiser step with `grads` (keys as in the store; a trainable parameter without an
    /// entry has zero gradient). Returns the global gradient norm before clipping.
    pub fn apply(
        &mut self,
        opt: &AdamWConfig,
        grads: &mut BTreeMap<String, Vec<f32>>,
    ) -> Result<f64> {
        for (k, g) in grads.iter() {
            match self.params.params.get(k) {
                Some(p) if p.trainable && p.data.len() == g.len() => {}
                Some(p) if p.trainable => {
                    return Err(Error::shape(
                        "optimiser",
                        format!(
                            "gradient {k} has {} values for shape {:?}",
                            g.len(),
                            p.shape
                        ),
                    ))
                }
                _ => {
                    return Err(Error::invalid(format!(
                        "optimiser: gradient for unknown or frozen parameter {k}"
                    )))
                }
            }
        }
        let norm = global_norm(grads);
        if !norm.is_finite() {
            return Err(Error::invalid(format!(
                "optimiser step {}: gradient norm is {norm} (diverged)",
                self.step
            )));
        }
        if let Some(c) = opt.grad_clip {
            if norm > c {
                let s = (c / (norm + 1e-6)) as f32;
                grads
                    .values_mut()
                    .flat_map(|g| g.iter_mut())
                    .for_each(|x| *x *= s);
            }
        }
        let t = self.step + 1;
        let lr = opt.lr_at(self.step);
        // β^n in f64; n saturates at i32::MAX, where β^n is 0 to f64 precision anyway
        let bc = |beta: f64, born: u64| {
            1.0 - beta.powi(i32::try_from(t.saturating_sub(born)).unwrap_or(i32::MAX))
        };
        let (b1, b2) = (opt.beta1 as f32, opt.beta2 as f32);
        for (k, p) in self.params.params.iter_mut() {
            if !p.trainable {
                continue;
            }
            let (Some(m), Some(v), Some(e)) =
                (self.m.get_mut(k), self.v.get_mut(k), self.ema.get_mut(k))
            else {
                return Err(Error::invalid(format!(
                    "optimiser: no moments for parameter {k}"
                )));
            };
            let g = grads.get(k);
            let born = self.born.get(k).copied().unwrap_or(0);
            let (bc1, bc2) = (bc(opt.beta1, born), bc(opt.beta2, born));
            step_param(p, m, v, g.map(|g| g.as_slice()), opt, lr, bc1, bc2, b1, b2);
            let r = opt.ema_rate as f32;
            for (ei, &pi) in e.iter_mut().zip(&p.data) {
                *ei = r * *ei + (1.0 - r) * pi;
            }
        }
        self.step = t;
        Ok(norm)
    }

    /// The EMA weights as a parameter store (frozen parameters as they are).
    pub fn ema_store(&self) -> ParamStore {
        let mut s = self.params.clone();
        for (k, p) in s.params.iter_mut() {
            if let Some(e) = self.ema.get(k) {
                p.data.clone_from(e);
            }
        }
        s
    }

    /// Write `<stem>.safetensors` (F32: `param/K`, `adam_m/K`, `adam_v/K`, `ema/K`,
    /// `state/step`) and `<stem>.json` (step, seed, config, per-parameter dtype/flags), each
    /// atomically (tmp + rename; the tensors first, so a JSON always names a complete file).
    pub fn save(&self, stem: &Path) -> Result<()> {
        let mut views: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        for (k, p) in &self.params.params {
            views.push((format!("param/{k}"), p.shape.clone(), &p.data));
            for (pre, map) in [("adam_m", &self.m), ("adam_v", &self.v), ("ema", &self.ema)] {
                if let Some(d) = map.get(k) {
                    views.push((format!("{pre}/{k}"), p.shape.clone(), d));
                }
            }
        }
        // the step as two exact f32 words: low 24 bits, then the rest
        let step = [(self.step & 0xFF_FFFF) as f32, (self.step >> 24) as f32];
        views.push(("state/step".into(), vec![2], &step));
        let refs: Vec<(&str, &[usize], crate::HostData<'_>)> = views
            .iter()
            .map(|(k, s, d)| (k.as_str(), s.as_slice(), crate::HostData::F32(d)))
            .collect();
        let bytes = crate::weights::safetensors::to_bytes(&refs)?;
        write_atomic(&stem.with_extension("safetensors"), &bytes)?;
        let meta: BTreeMap<&str, Value> = self
            .params
            .params
            .iter()
            .map(|(k, p)| {
                let mut info =
                    json!({"dtype": p.dtype.name(), "trainable": p.trainable, "decay": p.decay});
                if let Some(&b) = self.born.get(k) {
                    info["born"] = json!(b);
                }
                (k.as_str(), info)
            })
            .collect();
        let j =
            json!({"step": self.step, "seed": self.seed, "config": self.config, "params": meta});
        let text = serde_json::to_string_pretty(&j)
            .map_err(|e| Error::invalid(format!("train state JSON: {e}")))?;
        write_atomic(&stem.with_extension("json"), text.as_bytes())
    }

    /// Read a state written by [`TrainState::save`].
    pub fn load(stem: &Path) -> Result<TrainState> {
        let jp = stem.with_extension("json");
        let text = std::fs::read_to_string(&jp).map_err(|e| Error::io(&jp, e))?;
        let j: Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(&jp, format!("not valid JSON: {e}")))?;
        let step = j["step"]
            .as_u64()
            .ok_or_else(|| Error::format(&jp, "missing integer \"step\""))?;
        let seed = j["seed"]
            .as_u64()
            .ok_or_else(|| Error::format(&jp, "missing integer \"seed\""))?;
        let meta = j["params"]
            .as_object()
            .ok_or_else(|| Error::format(&jp, "missing \"params\" object"))?;
        let sp = stem.with_extension("safetensors");
        let st = SafeTensors::open(&sp)?;
        let read = |k: &str| -> Result<(Vec<usize>, Vec<f32>)> {
            let t = st.tensor(k)?;
            Ok((t.shape.to_vec(), t.to_host().as_host_data().to_f32()))
        };
        let (_, s) = read("state/step")?;
        let file_step = s.first().copied().unwrap_or(-1.0) as u64
            + ((s.get(1).copied().unwrap_or(0.0) as u64) << 24);
        if s.len() != 2 || file_step != step {
            return Err(Error::format(
                &sp,
                format!("holds step {file_step} but {} says {step}", jp.display()),
            ));
        }
        let mut params = ParamStore::default();
        let (mut m, mut v, mut ema) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
        let mut born = BTreeMap::new();
        for (k, info) in meta {
            let (shape, data) = read(&format!("param/{k}"))?;
            let dtype = info["dtype"]
                .as_str()
                .and_then(crate::weights::FileDType::parse)
                .ok_or_else(|| Error::format(&jp, format!("params.{k}: bad dtype")))?;
            let trainable = info["trainable"].as_bool().unwrap_or(true);
            match &info["born"] {
                Value::Null => {}
                b => {
                    let b = b.as_u64().filter(|&b| b <= step).ok_or_else(|| {
                        Error::format(
                            &jp,
                            format!("params.{k}.born: {b} is not a step in 0..={step}"),
                        )
                    })?;
                    born.insert(k.clone(), b);
                }
            }
            if trainable {
                for (pre, map) in [("adam_m", &mut m), ("adam_v", &mut v), ("ema", &mut ema)] {
                    let (s2, d) = read(&format!("{pre}/{k}"))?;
                    if s2 != shape {
                        return Err(Error::format(
                            &sp,
                            format!("{pre}/{k} has shape {s2:?} but param/{k} {shape:?}"),
                        ));
                    }
                    map.insert(k.clone(), d);
                }
            }
            params.params.insert(
                k.clone(),
                Param {
                    shape,
                    data,
                    dtype,
                    trainable,
                    decay: info["decay"].as_bool().unwrap_or(false),
                },
            );
        }
        Ok(TrainState {
            params,
            m,
            v,
            ema,
            born,
            step,
            seed,
            config: j["config"].clone(),
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn step_param(
    p: &mut Param,
    m: &mut [f32],
    v: &mut [f32],
    g: Option<&[f32]>,
    opt: &AdamWConfig,
    lr: f64,
    bc1: f64,
    bc2: f64,
    b1: f32,
    b2: f32,
) {
    let decay = if p.decay {
        (1.0 - lr * opt.weight_decay) as f32
    } else {
        1.0
    };
    let (lr_f, bc1_f, bc2_f, eps) = (lr as f32, bc1 as f32, bc2 as f32, opt.eps as f32);
    for i in 0..p.data.len() {
        let gi = g.map_or(0.0, |g| g[i]);
        m[i] = b1 * m[i] + (1.0 - b1) * gi;
        v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
        let mh = m[i] / bc1_f;
        let vh = v[i] / bc2_f;
        p.data[i] = p.data[i] * decay - lr_f * mh / (vh.sqrt() + eps);
    }
}
