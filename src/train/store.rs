//! Named f32 master weights of one or more models ([`ParamStore`]), converted to in-memory
//! checkpoints for the loaders and written back in the release dtypes.

use crate::backend::HostData;
use crate::models::dinov2::{Dinov2Config, Dinov2Weights};
use crate::weights::layout::expected_layout;
use crate::weights::safetensors::{to_bytes, FileDType, SafeTensors};
use crate::weights::{Checkpoint, ModelConfig};
use crate::{Error, Result};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// One parameter: f32 master data, the dtype its released checkpoint stores, and whether the
/// optimiser updates it / applies weight decay to it.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    pub dtype: FileDType,
    pub trainable: bool,
    pub decay: bool,
}

/// Keys `"<model>/<checkpoint key>"` (e.g. `ss_flow/blocks.0.self_attn.to_qkv.weight`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParamStore {
    pub params: BTreeMap<String, Param>,
}

/// Weight decay applies to matrices only: not to biases, norm weights (1-D), RMS-norm gammas,
/// layer-scale gammas, nor the token / position embeddings.
pub fn decays(key: &str, shape: &[usize]) -> bool {
    let embed = [
        "pos_emb",
        "pos_embed",
        "cls_token",
        "register_tokens",
        "mask_token",
    ];
    shape.len() >= 2 && !key.ends_with("gamma") && !embed.contains(&key)
}

/// Write `bytes` to `path` atomically (a `.tmp` beside it, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

impl ParamStore {
    /// Add every tensor of a stage-1 checkpoint under `model/`. `pos_emb` (a fixed buffer) is
    /// not trainable.
    pub fn add_checkpoint(&mut self, model: &str, ck: &Checkpoint) -> Result<()> {
        for e in expected_layout(&ck.config) {
            let v = ck.get(&e.key)?;
            let data = v.to_host().as_host_data().to_f32();
            let trainable = e.key != "pos_emb";
            self.params.insert(
                format!("{model}/{}", e.key),
                Param {
                    decay: trainable && decays(&e.key, &e.shape),
                    shape: e.shape,
                    data,
                    dtype: e.dtype,
                    trainable,
                },
            );
        }
        Ok(())
    }

    /// Add DINOv2 weights under `model/` (all F32 in the file).
    pub fn add_dinov2(&mut self, model: &str, w: &Dinov2Weights) {
        for (k, s, d) in w.to_tensors() {
            self.params.insert(
                format!("{model}/{k}"),
                Param {
                    decay: decays(&k, &s),
                    shape: s,
                    data: d,
                    dtype: FileDType::F32,
                    trainable: true,
                },
            );
        }
    }

    /// The `(key without prefix, param)` pairs of one model.
    pub fn model<'a>(&'a self, model: &'a str) -> impl Iterator<Item = (&'a str, &'a Param)> {
        self.params
            .iter()
            .filter_map(move |(k, p)| Some((k.strip_prefix(model)?.strip_prefix('/')?, p)))
    }

    /// Bytes of a safetensors file with one model's tensors; `release` writes the layout's
    /// dtypes (F16 where the release has F16), else everything F32.
    pub fn model_bytes(&self, model: &str, release: bool) -> Result<Vec<u8>> {
        let items: Vec<(&str, &Param)> = self.model(model).collect();
        if items.is_empty() {
            return Err(Error::invalid(format!(
                "parameter store has no model {model:?}"
            )));
        }
        let halves: Vec<Option<Vec<half::f16>>> = items
            .iter()
            .map(|(_, p)| {
                (release && p.dtype == FileDType::F16)
                    .then(|| p.data.iter().map(|&x| half::f16::from_f32(x)).collect())
            })
            .collect();
        let views: Vec<(&str, &[usize], HostData<'_>)> = items
            .iter()
            .zip(&halves)
            .map(|((k, p), h)| {
                (
                    *k,
                    p.shape.as_slice(),
                    match h {
                        Some(h) => HostData::F16(h),
                        None => HostData::F32(&p.data),
                    },
                )
            })
            .collect();
        to_bytes(&views)
    }

    /// One model as an in-memory all-F32 checkpoint for `config_json` (`{"name", "args"}`), for
    /// the models' loaders. `name` is used in messages.
    pub fn checkpoint(&self, model: &str, config_json: &Value) -> Result<Checkpoint> {
        let path = Path::new(model);
        let config = ModelConfig::from_json(path, config_json)?;
        let st = SafeTensors::from_bytes(
            &path.with_extension("safetensors"),
            self.model_bytes(model, false)?,
        )?;
        Ok(Checkpoint {
            json_path: path.with_extension("json"),
            st,
            config,
            raw_args: config_json.clone(),
        })
    }

    /// Write one model as a released-format checkpoint `<stem>.json` + `<stem>.safetensors`
    /// (layout dtypes), each atomically.
    pub fn write_checkpoint(&self, model: &str, stem: &Path, config_json: &Value) -> Result<()> {
        if let Some(d) = stem.parent() {
            std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
        }
        let (_, j, s) = crate::weights::checkpoint_paths(stem);
        write_atomic(&s, &self.model_bytes(model, true)?)?;
        let text = serde_json::to_string_pretty(config_json)
            .map_err(|e| Error::invalid(format!("config JSON: {e}")))?;
        write_atomic(&j, text.as_bytes())
    }

    /// One model as DINOv2 weights (hub keys).
    pub fn dinov2(&self, model: &str, config: &Dinov2Config) -> Result<Dinov2Weights> {
        let t = self
            .model(model)
            .map(|(k, p)| (k.to_string(), p.shape.clone(), p.data.clone()))
            .collect();
        Dinov2Weights::from_tensors(config.clone(), t, Path::new(model))
    }

    /// Number of trainable elements.
    pub fn trainable_count(&self) -> usize {
        self.params
            .values()
            .filter(|p| p.trainable)
            .map(|p| p.data.len())
            .sum()
    }
}
