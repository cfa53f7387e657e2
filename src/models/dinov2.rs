//! DINOv2 ViT with registers (`dinov2_vitl14_reg`; facts in `shared/reference/trellis-stage1.md`
//! §5.4), written against [`Backend`]. Output: `x_prenorm` (the tokens after the last block,
//! before DINOv2's own final norm) `[1, 1 + R + P, C]`, and the TRELLIS/Amodal3R condition =
//! non-affine LayerNorm(x_prenorm, eps 1e-5).
//!
//! ```text
//! patches = conv14×14/14(image) as a matmul over 3·p·p im2col rows ((c, ky, kx) order), row-major
//! x       = [cls + pos[0], reg_1..reg_R, patch_i + pos[1 + i]]   (registers get no position)
//! block:  x += ls1 ⊙ proj(attn(LN₁(x)))   x += ls2 ⊙ fc2(GELU_erf(fc1(LN₂(x))))   LN eps 1e-6
//! ```
//!
//! Weights come in either layout a user can have: the torch-hub state dict (`blocks.N.attn.qkv`,
//! `ls1.gamma`, … — as the `.pth` itself, read by [`crate::weights::pth`], or converted to
//! safetensors) and the Hugging Face `Dinov2WithRegistersModel` (`model.safetensors` +
//! `config.json`; `encoder.layer.N.attention.attention.{query,key,value}` are concatenated into
//! the hub's q | k | v rows). Both are mapped to the hub names and checked key by key.
//!
//! Training: [`Dinov2::condition_with_tape`] + [`Dinov2::condition_backward_params`] give dL/dθ
//! (hub keys) of the condition for one image, recomputing each block from its saved input.

use crate::backend::{Act, Backend, HostData, TensorInfo};
use crate::models::{accumulate, ParamGrads};
use crate::weights::safetensors::{HostTensor, SafeTensors};
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Architecture numbers of a DINOv2-with-registers ViT.
#[derive(Clone, Debug, PartialEq)]
pub struct Dinov2Config {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden: usize,
    pub patch_size: usize,
    pub num_register_tokens: usize,
    /// Training image size (the position-embedding grid is img_size / patch_size squared).
    pub img_size: usize,
    pub ln_eps: f32,
}

impl Dinov2Config {
    /// `dinov2_vitl14_reg`: embed 1024, depth 24, 16 heads, mlp 4096, patch 14, 4 registers,
    /// 518² (37×37 patches).
    pub fn vitl14_reg() -> Self {
        Dinov2Config {
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            mlp_hidden: 4096,
            patch_size: 14,
            num_register_tokens: 4,
            img_size: 518,
            ln_eps: 1e-6,
        }
    }
    pub fn grid(&self) -> usize {
        self.img_size / self.patch_size
    }
    pub fn tokens(&self) -> usize {
        1 + self.num_register_tokens + self.grid() * self.grid()
    }

    /// Every hub key with its shape.
    pub fn expected(&self) -> Vec<(String, Vec<usize>)> {
        let c = self.embed_dim;
        let p = self.patch_size;
        let g = self.grid();
        let mut v = vec![
            ("cls_token".to_string(), vec![1, 1, c]),
            (
                "register_tokens".to_string(),
                vec![1, self.num_register_tokens, c],
            ),
            ("pos_embed".to_string(), vec![1, 1 + g * g, c]),
            ("mask_token".to_string(), vec![1, c]),
            ("patch_embed.proj.weight".to_string(), vec![c, 3, p, p]),
            ("patch_embed.proj.bias".to_string(), vec![c]),
            ("norm.weight".to_string(), vec![c]),
            ("norm.bias".to_string(), vec![c]),
        ];
        for i in 0..self.depth {
            let b = format!("blocks.{i}");
            for (k, s) in [
                ("norm1.weight", vec![c]),
                ("norm1.bias", vec![c]),
                ("attn.qkv.weight", vec![3 * c, c]),
                ("attn.qkv.bias", vec![3 * c]),
                ("attn.proj.weight", vec![c, c]),
                ("attn.proj.bias", vec![c]),
                ("ls1.gamma", vec![c]),
                ("norm2.weight", vec![c]),
                ("norm2.bias", vec![c]),
                ("mlp.fc1.weight", vec![self.mlp_hidden, c]),
                ("mlp.fc1.bias", vec![self.mlp_hidden]),
                ("mlp.fc2.weight", vec![c, self.mlp_hidden]),
                ("mlp.fc2.bias", vec![c]),
                ("ls2.gamma", vec![c]),
            ] {
                v.push((format!("{b}.{k}"), s));
            }
        }
        v
    }
}

/// DINOv2 weights on the host under the hub key names, checked against a config.
pub struct Dinov2Weights {
    pub config: Dinov2Config,
    pub source: PathBuf,
    tensors: BTreeMap<String, (Vec<usize>, HostTensor)>,
}

fn json_usize(v: &serde_json::Value, key: &str, path: &Path) -> Result<usize> {
    v.get(key)
        .and_then(|x| x.as_u64())
        .map(|x| x as usize)
        .ok_or_else(|| Error::format(path, format!("missing or non-integer {key:?}")))
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::format(path, format!("not valid JSON: {e}")))
}

impl Dinov2Weights {
    /// Open any supported layout: a Hugging Face folder (`config.json` + `model.safetensors`),
    /// a hub `.pth`, or a hub-layout `.safetensors`. For hub files the architecture comes from
    /// `<same name>.json` (`{"args": {embed_dim, depth, num_heads, mlp_ratio, patch_size,
    /// num_register_tokens, img_size}}`) when present, else `dinov2_vitl14_reg`.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            return Self::open_hf(path);
        }
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        let cfg_path = path.with_extension("json");
        let config = if cfg_path.exists() {
            let v = read_json(&cfg_path)?;
            let a = v.get("args").unwrap_or(&v);
            let c = json_usize(a, "embed_dim", &cfg_path)?;
            let ratio = a.get("mlp_ratio").and_then(|x| x.as_f64()).unwrap_or(4.0);
            Dinov2Config {
                embed_dim: c,
                depth: json_usize(a, "depth", &cfg_path)?,
                num_heads: json_usize(a, "num_heads", &cfg_path)?,
                mlp_hidden: (c as f64 * ratio) as usize,
                patch_size: json_usize(a, "patch_size", &cfg_path)?,
                num_register_tokens: json_usize(a, "num_register_tokens", &cfg_path)?,
                img_size: json_usize(a, "img_size", &cfg_path)?,
                ln_eps: 1e-6,
            }
        } else {
            Dinov2Config::vitl14_reg()
        };
        let mut tensors = BTreeMap::new();
        match ext {
            "pth" | "pt" => {
                for t in crate::weights::pth::read_pth(path)? {
                    let h = match t.data {
                        crate::weights::pth::PthData::F32(v) => HostTensor::F32(v),
                        crate::weights::pth::PthData::F16(v) => HostTensor::F16(v),
                    };
                    tensors.insert(t.name, (t.shape, h));
                }
            }
            "safetensors" => {
                let st = SafeTensors::open(path)?;
                for n in st.names() {
                    let v = st.tensor(n)?;
                    tensors.insert(n.to_string(), (v.shape.to_vec(), v.to_host()));
                    st.release(n);
                }
            }
            _ => {
                return Err(Error::format(
                    path,
                    "DINOv2 weights must be a .pth, a .safetensors or a Hugging Face folder",
                ))
            }
        }
        let w = Dinov2Weights {
            config,
            source: path.to_path_buf(),
            tensors,
        };
        w.check()?;
        Ok(w)
    }

    fn open_hf(dir: &Path) -> Result<Self> {
        let cp = dir.join("config.json");
        let v = read_json(&cp)?;
        let c = json_usize(&v, "hidden_size", &cp)?;
        let ratio = v.get("mlp_ratio").and_then(|x| x.as_f64()).unwrap_or(4.0);
        if v.get("use_swiglu_ffn")
            .and_then(|x| x.as_bool())
            .unwrap_or(false)
        {
            return Err(Error::format(
                &cp,
                "use_swiglu_ffn = true is not supported (dinov2_vitl14_reg uses an MLP)",
            ));
        }
        if let Some(act) = v.get("hidden_act").and_then(|x| x.as_str()) {
            if act != "gelu" {
                return Err(Error::format(
                    &cp,
                    format!("hidden_act {act:?} is not supported (expected \"gelu\")"),
                ));
            }
        }
        let config = Dinov2Config {
            embed_dim: c,
            depth: json_usize(&v, "num_hidden_layers", &cp)?,
            num_heads: json_usize(&v, "num_attention_heads", &cp)?,
            mlp_hidden: (c as f64 * ratio) as usize,
            patch_size: json_usize(&v, "patch_size", &cp)?,
            num_register_tokens: json_usize(&v, "num_register_tokens", &cp)?,
            img_size: json_usize(&v, "image_size", &cp)?,
            ln_eps: v
                .get("layer_norm_eps")
                .and_then(|x| x.as_f64())
                .unwrap_or(1e-6) as f32,
        };
        let sp = dir.join("model.safetensors");
        let st = SafeTensors::open(&sp)?;
        let get = |k: &str| -> Result<(Vec<usize>, HostTensor)> {
            let t = st.tensor(k)?;
            Ok((t.shape.to_vec(), t.to_host()))
        };
        let mut tensors = BTreeMap::new();
        let mut used = std::collections::BTreeSet::new();
        let mut renames: Vec<(String, String)> = [
            ("cls_token", "embeddings.cls_token"),
            ("mask_token", "embeddings.mask_token"),
            ("register_tokens", "embeddings.register_tokens"),
            ("pos_embed", "embeddings.position_embeddings"),
            (
                "patch_embed.proj.weight",
                "embeddings.patch_embeddings.projection.weight",
            ),
            (
                "patch_embed.proj.bias",
                "embeddings.patch_embeddings.projection.bias",
            ),
            ("norm.weight", "layernorm.weight"),
            ("norm.bias", "layernorm.bias"),
        ]
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
        for i in 0..config.depth {
            let (b, l) = (format!("blocks.{i}"), format!("encoder.layer.{i}"));
            for (h, f) in [
                ("norm1.weight", "norm1.weight"),
                ("norm1.bias", "norm1.bias"),
                ("attn.proj.weight", "attention.output.dense.weight"),
                ("attn.proj.bias", "attention.output.dense.bias"),
                ("ls1.gamma", "layer_scale1.lambda1"),
                ("norm2.weight", "norm2.weight"),
                ("norm2.bias", "norm2.bias"),
                ("mlp.fc1.weight", "mlp.fc1.weight"),
                ("mlp.fc1.bias", "mlp.fc1.bias"),
                ("mlp.fc2.weight", "mlp.fc2.weight"),
                ("mlp.fc2.bias", "mlp.fc2.bias"),
                ("ls2.gamma", "layer_scale2.lambda1"),
            ] {
                renames.push((format!("{b}.{h}"), format!("{l}.{f}")));
            }
        }
        for (hub, hf) in &renames {
            tensors.insert(hub.clone(), get(hf)?);
            used.insert(hf.clone());
        }
        for i in 0..config.depth {
            let (b, l) = (format!("blocks.{i}"), format!("encoder.layer.{i}"));
            for part in ["weight", "bias"] {
                let mut shape = None;
                let mut data = Vec::new();
                for qkv in ["query", "key", "value"] {
                    let k = format!("{l}.attention.attention.{qkv}.{part}");
                    let (s, h) = get(&k)?;
                    used.insert(k);
                    shape.get_or_insert(s);
                    data.extend(h.as_host_data().to_f32());
                }
                let mut s = shape.expect("three parts");
                s[0] *= 3;
                tensors.insert(format!("{b}.attn.qkv.{part}"), (s, HostTensor::F32(data)));
            }
        }
        if let Some(extra) = st.names().find(|n| !used.contains(*n)) {
            return Err(Error::format(
                &sp,
                format!(
                    "unexpected tensor {extra:?} for a Dinov2WithRegistersModel of this config"
                ),
            ));
        }
        let w = Dinov2Weights {
            config,
            source: sp,
            tensors,
        };
        w.check()?;
        Ok(w)
    }

    /// Random weights for a config (benchmarks and tests): Linear/conv N(0,1)/√fan_in, biases
    /// 0.02·N, norm weights 1 + 0.1·N, layer-scale gammas 0.5 + 0.1·N, tokens N(0, 1).
    pub fn random(config: Dinov2Config, seed: u64) -> Self {
        let mut rng = crate::flow::rng::Rng::new(seed);
        let mut tensors = BTreeMap::new();
        for (k, s) in config.expected() {
            let n: usize = s.iter().product();
            let v: Vec<f32> = if k.ends_with("gamma") {
                (0..n).map(|_| 0.5 + 0.1 * rng.normal() as f32).collect()
            } else if k.contains("norm") && k.ends_with("weight") {
                (0..n).map(|_| 1.0 + 0.1 * rng.normal() as f32).collect()
            } else if k.ends_with("bias") {
                (0..n).map(|_| 0.02 * rng.normal() as f32).collect()
            } else if k.ends_with("weight") {
                let fan: usize = s[1..].iter().product();
                let sc = 1.0 / (fan as f64).sqrt();
                (0..n).map(|_| (sc * rng.normal()) as f32).collect()
            } else {
                rng.normals(n)
            };
            tensors.insert(k, (s, HostTensor::F32(v)));
        }
        Dinov2Weights {
            config,
            source: PathBuf::from("<random>"),
            tensors,
        }
    }

    /// Write the weights in the hub layout: `<stem>.safetensors` (F32) and `<stem>.json`
    /// (`{"args": {...}}`, read back by [`Dinov2Weights::open`]).
    pub fn save_hub(&self, stem: &Path) -> Result<()> {
        let views: Vec<(&str, &[usize], HostData<'_>)> = self
            .tensors
            .iter()
            .map(|(k, (s, h))| (k.as_str(), s.as_slice(), h.as_host_data()))
            .collect();
        crate::weights::safetensors::write(&stem.with_extension("safetensors"), &views)?;
        let c = &self.config;
        let j = serde_json::json!({"args": {"img_size": c.img_size, "patch_size": c.patch_size,
            "embed_dim": c.embed_dim, "depth": c.depth, "num_heads": c.num_heads,
            "mlp_ratio": c.mlp_hidden as f64 / c.embed_dim as f64,
            "num_register_tokens": c.num_register_tokens}});
        let jp = stem.with_extension("json");
        std::fs::write(&jp, serde_json::to_string_pretty(&j).expect("json"))
            .map_err(|e| Error::io(&jp, e))
    }

    /// Weights from named f32 tensors under the hub keys (e.g. a training run's parameters),
    /// checked against `config` like a file.
    pub fn from_tensors(
        config: Dinov2Config,
        tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
        source: &Path,
    ) -> Result<Self> {
        let w = Dinov2Weights {
            config,
            source: source.to_path_buf(),
            tensors: tensors
                .into_iter()
                .map(|(k, s, d)| (k, (s, HostTensor::F32(d))))
                .collect(),
        };
        w.check()?;
        Ok(w)
    }

    /// Every tensor as `(hub key, shape, f32 data)`, in key order.
    pub fn to_tensors(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        self.tensors
            .iter()
            .map(|(k, (s, h))| (k.clone(), s.clone(), h.as_host_data().to_f32()))
            .collect()
    }

    /// Every expected key present with its shape, nothing else.
    fn check(&self) -> Result<()> {
        let exp = self.config.expected();
        for (k, s) in &exp {
            match self.tensors.get(k) {
                None => {
                    return Err(Error::format(
                        &self.source,
                        format!("missing tensor {k:?} (DINOv2 hub layout)"),
                    ))
                }
                Some((got, _)) if got != s => {
                    return Err(Error::format(
                        &self.source,
                        format!("tensor {k}: shape {got:?} where {s:?} was expected"),
                    ))
                }
                _ => {}
            }
        }
        if let Some(k) = self
            .tensors
            .keys()
            .find(|k| !exp.iter().any(|(e, _)| e == *k))
        {
            return Err(Error::format(
                &self.source,
                format!("unexpected tensor {k:?} for this DINOv2 config"),
            ));
        }
        if !self.config.embed_dim.is_multiple_of(self.config.num_heads) {
            return Err(Error::invalid(format!(
                "DINOv2 embed_dim {} is not divisible by num_heads {}",
                self.config.embed_dim, self.config.num_heads
            )));
        }
        Ok(())
    }

    /// Replace tensor `k` by f32 `values` of the same shape, returning the old values as f32
    /// (error naming the tensor when it is missing or the count differs).
    pub fn replace_f32(&mut self, k: &str, values: Vec<f32>) -> Result<Vec<f32>> {
        let (shape, old) = self
            .tensors
            .get(k)
            .ok_or_else(|| Error::invalid(format!("DINOv2 weights: no tensor {k:?}")))?;
        let n: usize = shape.iter().product();
        if values.len() != n {
            return Err(Error::invalid(format!(
                "DINOv2 weights: {k} {shape:?} holds {n} values, got {}",
                values.len()
            )));
        }
        let prev = old.as_host_data().to_f32();
        let shape = shape.clone();
        self.tensors
            .insert(k.to_string(), (shape, HostTensor::F32(values)));
        Ok(prev)
    }

    fn host(&self, k: &str) -> (&[usize], HostData<'_>) {
        let (s, h) = &self.tensors[k];
        (s, h.as_host_data())
    }

    /// Move tensor `k` out ([`Dinov2Weights::check`] ran when the weights were made, so it is
    /// there unless it was taken already).
    fn take(&mut self, k: &str) -> Result<(Vec<usize>, HostTensor)> {
        self.tensors.remove(k).ok_or_else(|| {
            Error::format(
                &self.source,
                format!("no tensor {k:?} (or it was taken twice)"),
            )
        })
    }
}

/// Where [`Dinov2::load_from`] takes its tensors: borrowed weights are copied, owned ones are
/// moved out one by one.
enum WeightSource<'a> {
    Borrowed(&'a Dinov2Weights),
    Owned(Dinov2Weights),
}

impl WeightSource<'_> {
    fn config(&self) -> &Dinov2Config {
        match self {
            WeightSource::Borrowed(w) => &w.config,
            WeightSource::Owned(w) => &w.config,
        }
    }

    /// Tensor `k` on the backend (its file shape, or `shape` when given).
    fn upload<B: Backend>(
        &mut self,
        be: &B,
        k: &str,
        shape: Option<&[usize]>,
    ) -> Result<B::Tensor> {
        match self {
            WeightSource::Borrowed(w) => {
                let (s, d) = w.host(k);
                be.upload_weight(shape.unwrap_or(s), d)
            }
            WeightSource::Owned(w) => {
                let (s, h) = w.take(k)?;
                be.upload_weight_owned(shape.unwrap_or(&s), h)
            }
        }
    }

    /// Tensor `k` as host f32 (taken out of owned weights).
    fn host_f32(&mut self, k: &str) -> Result<Vec<f32>> {
        Ok(match self {
            WeightSource::Borrowed(w) => w.host(k).1.to_f32(),
            WeightSource::Owned(w) => match w.take(k)?.1 {
                HostTensor::F32(v) => v,
                h => h.as_host_data().to_f32(),
            },
        })
    }
}

struct Dinov2Block<B: Backend> {
    n1w: B::Tensor,
    n1b: B::Tensor,
    qkv_w: B::Tensor,
    qkv_b: B::Tensor,
    proj_w: B::Tensor,
    proj_b: B::Tensor,
    ls1: B::Tensor,
    n2w: B::Tensor,
    n2b: B::Tensor,
    fc1_w: B::Tensor,
    fc1_b: B::Tensor,
    fc2_w: B::Tensor,
    fc2_b: B::Tensor,
    ls2: B::Tensor,
}

/// What [`Dinov2::condition_backward_params`] needs: the im2col patches `[1, P, 3·p·p]`, each
/// block's input and `x_prenorm`.
pub struct Dinov2Tape<B: Backend> {
    cols: B::Tensor,
    block_in: Vec<B::Tensor>,
    x_out: B::Tensor,
}

/// DINOv2 on a backend.
pub struct Dinov2<B: Backend> {
    pub cfg: Dinov2Config,
    patch_w: B::Tensor,
    patch_b: B::Tensor,
    /// Host copies for the token assembly: cls + pos[0], registers, pos[1..].
    cls_pos0: Vec<f32>,
    registers: Vec<f32>,
    pos_patches: B::Tensor,
    blocks: Vec<Dinov2Block<B>>,
}

impl<B: Backend> Dinov2<B> {
    /// Upload the weights, which stay with the caller.
    pub fn load(be: &B, w: &Dinov2Weights) -> Result<Self> {
        Self::load_from(be, &mut WeightSource::Borrowed(w))
    }

    /// Upload the weights, consuming them: each host tensor is dropped as soon as it is on the
    /// backend (the CPU backend keeps f32 vectors without a copy), so loading never holds the
    /// weights twice.
    pub fn load_owned(be: &B, w: Dinov2Weights) -> Result<Self> {
        Self::load_from(be, &mut WeightSource::Owned(w))
    }

    fn load_from(be: &B, w: &mut WeightSource<'_>) -> Result<Self> {
        let config = w.config().clone();
        let c = config.embed_dim;
        let p = config.patch_size;
        let patch_w = w.upload(be, "patch_embed.proj.weight", Some(&[c, 3 * p * p]))?;
        let patch_b = w.upload(be, "patch_embed.proj.bias", None)?;
        let pos = w.host_f32("pos_embed")?;
        let cls = w.host_f32("cls_token")?;
        let registers = w.host_f32("register_tokens")?;
        let mut up = |k: &str| -> Result<B::Tensor> { w.upload(be, k, None) };
        let cls_pos0: Vec<f32> = cls.iter().zip(&pos[..c]).map(|(a, b)| a + b).collect();
        let g2 = config.grid() * config.grid();
        let pos_patches = be.upload(&[g2, c], &pos[c..])?;
        let mut blocks = Vec::new();
        for i in 0..config.depth {
            let mut b = |k: &str| up(&format!("blocks.{i}.{k}"));
            let ls1 = b("ls1.gamma")?;
            let ls2 = b("ls2.gamma")?;
            blocks.push(Dinov2Block {
                n1w: b("norm1.weight")?,
                n1b: b("norm1.bias")?,
                qkv_w: b("attn.qkv.weight")?,
                qkv_b: b("attn.qkv.bias")?,
                proj_w: b("attn.proj.weight")?,
                proj_b: b("attn.proj.bias")?,
                ls1: be.reshape(&ls1, &[1, c])?,
                n2w: b("norm2.weight")?,
                n2b: b("norm2.bias")?,
                fc1_w: b("mlp.fc1.weight")?,
                fc1_b: b("mlp.fc1.bias")?,
                fc2_w: b("mlp.fc2.weight")?,
                fc2_b: b("mlp.fc2.bias")?,
                ls2: be.reshape(&ls2, &[1, c])?,
            });
        }
        Ok(Dinov2 {
            cfg: config,
            patch_w,
            patch_b,
            cls_pos0,
            registers,
            pos_patches,
            blocks,
        })
    }

    /// `x_prenorm [1, T, C]` of a normalised image `[3, S, S]` (S = img_size; another size
    /// would need position-embedding interpolation, which is refused).
    pub fn forward_prenorm(&self, be: &B, image: &[f32], size: usize) -> Result<B::Tensor> {
        Ok(self.forward_tape(be, image, size, false)?.0)
    }

    /// The TRELLIS condition with what [`Dinov2::condition_backward_params`] needs.
    pub fn condition_with_tape(
        &self,
        be: &B,
        image: &[f32],
        size: usize,
    ) -> Result<(B::Tensor, Dinov2Tape<B>)> {
        let (x, tape) = self.forward_tape(be, image, size, true)?;
        let tape = tape.ok_or_else(|| Error::invalid("dinov2: tape missing"))?;
        Ok((be.layer_norm(&x, None, None, 1e-5)?, tape))
    }

    /// Gradients w.r.t. every parameter the condition depends on (hub keys) of `L` with
    /// `dL/dcondition = grad_cond` `[1, T, C]`. `mask_token` and the final `norm.*` are not used
    /// by the condition and get no entry (their gradient is zero).
    pub fn condition_backward_params(
        &self,
        be: &B,
        tape: &Dinov2Tape<B>,
        grad_cond: &B::Tensor,
    ) -> Result<ParamGrads<B>> {
        let cfg = &self.cfg;
        let (c, t) = (cfg.embed_dim, cfg.tokens());
        if grad_cond.shape() != [1, t, c] {
            return Err(Error::shape(
                "dinov2 backward",
                format!(
                    "gradient on the condition has shape {:?}, expected [1, {t}, {c}]",
                    grad_cond.shape()
                ),
            ));
        }
        let heads = cfg.num_heads;
        let scale = 1.0 / ((c / heads) as f32).sqrt();
        let eps = cfg.ln_eps;
        let mut g = ParamGrads::<B>::new();
        let mut dx = be.layer_norm_backward(&tape.x_out, None, grad_cond, 1e-5)?;
        let lin = |g: &mut ParamGrads<B>, name: String, dy: &B::Tensor, x: &B::Tensor| {
            let (dw, db) = be.linear_backward_weight(dy, x)?;
            accumulate(be, g, &format!("{name}.weight"), dw)?;
            accumulate(be, g, &format!("{name}.bias"), db)
        };
        for (i, b) in self.blocks.iter().enumerate().rev() {
            let p = format!("blocks.{i}");
            let x = &tape.block_in[i];
            // recompute the block
            let h = be.layer_norm(x, Some(&b.n1w), Some(&b.n1b), eps)?;
            let qkv = be.linear(&h, &b.qkv_w, Some(&b.qkv_b))?;
            let q = be.slice_last(&qkv, 0, c)?;
            let k = be.slice_last(&qkv, c, c)?;
            let v = be.slice_last(&qkv, 2 * c, c)?;
            let a = be.attention(&q, &k, &v, heads, None, scale)?;
            let o = be.linear(&a, &b.proj_w, Some(&b.proj_b))?;
            let x1 = be.gated_residual(x, &b.ls1, &o)?;
            let h2 = be.layer_norm(&x1, Some(&b.n2w), Some(&b.n2b), eps)?;
            let f1 = be.linear(&h2, &b.fc1_w, Some(&b.fc1_b))?;
            let f = be.act(Act::GeluErf, &f1)?;
            let o2 = be.linear(&f, &b.fc2_w, Some(&b.fc2_b))?;
            // MLP half
            let (_, dls2) = be.token_sums(&o2, &dx)?;
            accumulate(
                be,
                &mut g,
                &format!("{p}.ls2.gamma"),
                be.reshape(&dls2, &[c])?,
            )?;
            let do2 = be.gate_backward(&dx, &b.ls2)?;
            lin(&mut g, format!("{p}.mlp.fc2"), &do2, &f)?;
            let df = be.linear_backward(&do2, &b.fc2_w)?;
            let df1 = be.act_backward(Act::GeluErf, &f1, &df)?;
            lin(&mut g, format!("{p}.mlp.fc1"), &df1, &h2)?;
            let dh2 = be.linear_backward(&df1, &b.fc1_w)?;
            let (dw, db) = be.layer_norm_backward_weight(&x1, &dh2, eps)?;
            accumulate(be, &mut g, &format!("{p}.norm2.weight"), dw)?;
            accumulate(be, &mut g, &format!("{p}.norm2.bias"), db)?;
            let dx1 = be.add(&dx, &be.layer_norm_backward(&x1, Some(&b.n2w), &dh2, eps)?)?;
            // attention half
            let (_, dls1) = be.token_sums(&o, &dx1)?;
            accumulate(
                be,
                &mut g,
                &format!("{p}.ls1.gamma"),
                be.reshape(&dls1, &[c])?,
            )?;
            let do_ = be.gate_backward(&dx1, &b.ls1)?;
            lin(&mut g, format!("{p}.attn.proj"), &do_, &a)?;
            let da = be.linear_backward(&do_, &b.proj_w)?;
            let (dq, dk, dv) = be.attention_backward(&q, &k, &v, heads, None, scale, &da)?;
            let dqkv = be.concat_last(&[&dq, &dk, &dv])?;
            lin(&mut g, format!("{p}.attn.qkv"), &dqkv, &h)?;
            let dh = be.linear_backward(&dqkv, &b.qkv_w)?;
            let (dw, db) = be.layer_norm_backward_weight(x, &dh, eps)?;
            accumulate(be, &mut g, &format!("{p}.norm1.weight"), dw)?;
            accumulate(be, &mut g, &format!("{p}.norm1.bias"), db)?;
            dx = be.add(&dx1, &be.layer_norm_backward(x, Some(&b.n1w), &dh, eps)?)?;
        }
        // token assembly: [cls + pos0, registers, patches + pos[1..]]
        let d0 = be.download(&dx)?;
        let r = cfg.num_register_tokens;
        let g2 = cfg.grid() * cfg.grid();
        let up = |shape: &[usize], v: &[f32]| be.upload(shape, v);
        accumulate(be, &mut g, "cls_token", up(&[1, 1, c], &d0[..c])?)?;
        accumulate(
            be,
            &mut g,
            "register_tokens",
            up(&[1, r, c], &d0[c..(1 + r) * c])?,
        )?;
        let mut dpos = d0[..c].to_vec();
        dpos.extend_from_slice(&d0[(1 + r) * c..]);
        accumulate(be, &mut g, "pos_embed", up(&[1, 1 + g2, c], &dpos)?)?;
        let dpatch = up(&[1, g2, c], &d0[(1 + r) * c..])?;
        let (dw, db) = be.linear_backward_weight(&dpatch, &tape.cols)?;
        let p = cfg.patch_size;
        accumulate(
            be,
            &mut g,
            "patch_embed.proj.weight",
            be.reshape(&dw, &[c, 3, p, p])?,
        )?;
        accumulate(be, &mut g, "patch_embed.proj.bias", db)?;
        Ok(g)
    }

    fn forward_tape(
        &self,
        be: &B,
        image: &[f32],
        size: usize,
        keep: bool,
    ) -> Result<(B::Tensor, Option<Dinov2Tape<B>>)> {
        let cfg = &self.cfg;
        if size != cfg.img_size || image.len() != 3 * size * size {
            return Err(Error::shape(
                "dinov2 forward",
                format!(
                    "image of {} values for size {size}, expected [3, {s}, {s}] (the model's img_size; position-embedding interpolation is not implemented)",
                    image.len(),
                    s = cfg.img_size
                ),
            ));
        }
        let (p, g, c) = (cfg.patch_size, cfg.grid(), cfg.embed_dim);
        // im2col: one row per patch, (channel, ky, kx) order like the conv weight
        let mut cols = vec![0f32; g * g * 3 * p * p];
        for gy in 0..g {
            for gx in 0..g {
                let row = &mut cols[(gy * g + gx) * 3 * p * p..][..3 * p * p];
                for ch in 0..3 {
                    for ky in 0..p {
                        let src = ch * size * size + (gy * p + ky) * size + gx * p;
                        row[(ch * p + ky) * p..][..p].copy_from_slice(&image[src..src + p]);
                    }
                }
            }
        }
        let cols = be.upload(&[1, g * g, 3 * p * p], &cols)?;
        let patches = be.add(
            &be.linear(&cols, &self.patch_w, Some(&self.patch_b))?,
            &self.pos_patches,
        )?;
        let mut head = self.cls_pos0.clone();
        head.extend_from_slice(&self.registers);
        let head = be.upload(&[1, 1 + cfg.num_register_tokens, c], &head)?;
        let mut x = concat_tokens(be, &head, &patches)?;
        let heads = cfg.num_heads;
        let scale = 1.0 / ((c / heads) as f32).sqrt();
        let mut block_in = Vec::new();
        for b in &self.blocks {
            if keep {
                block_in.push(x.clone());
            }
            let h = be.layer_norm(&x, Some(&b.n1w), Some(&b.n1b), cfg.ln_eps)?;
            let qkv = be.linear(&h, &b.qkv_w, Some(&b.qkv_b))?;
            let a = be.attention_qkv(&qkv, heads, scale)?;
            x = be.linear_gated_residual(&x, &b.ls1, &a, &b.proj_w, Some(&b.proj_b))?;
            let h = be.layer_norm(&x, Some(&b.n2w), Some(&b.n2b), cfg.ln_eps)?;
            let f = be.linear_act(&h, &b.fc1_w, Some(&b.fc1_b), Act::GeluErf)?;
            x = be.linear_gated_residual(&x, &b.ls2, &f, &b.fc2_w, Some(&b.fc2_b))?;
        }
        let tape = keep.then(|| Dinov2Tape {
            cols,
            block_in,
            x_out: x.clone(),
        });
        Ok((x, tape))
    }

    /// The TRELLIS condition: non-affine LayerNorm(x_prenorm, eps 1e-5), `[1, T, C]`.
    pub fn condition(&self, be: &B, image: &[f32], size: usize) -> Result<B::Tensor> {
        let x = self.forward_prenorm(be, image, size)?;
        be.layer_norm(&x, None, None, 1e-5)
    }
}

/// `[1, A, C]` ‖ `[1, B, C]` along tokens → `[1, A + B, C]` (through the channel-major layout,
/// where token concatenation is a last-dim concatenation).
pub fn concat_tokens<B: Backend>(be: &B, a: &B::Tensor, b: &B::Tensor) -> Result<B::Tensor> {
    let at = be.transpose_last2(a)?;
    let bt = be.transpose_last2(b)?;
    be.transpose_last2(&be.concat_last(&[&at, &bt])?)
}

/// ImageNet normalisation of an RGB image in [0, 1], `[3, H, W]` in place.
pub fn imagenet_normalise(img: &mut [f32], hw: usize) {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    for ch in 0..3 {
        for v in &mut img[ch * hw..(ch + 1) * hw] {
            *v = (*v - MEAN[ch]) / STD[ch];
        }
    }
}

/// Token count of a config (for messages).
pub fn describe(cfg: &Dinov2Config) -> String {
    format!(
        "DINOv2 embed {} depth {} heads {} patch {} registers {} at {}² → {} tokens",
        cfg.embed_dim,
        cfg.depth,
        cfg.num_heads,
        cfg.patch_size,
        cfg.num_register_tokens,
        cfg.img_size,
        cfg.tokens()
    )
}
