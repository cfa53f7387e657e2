//! Typed model configs from a checkpoint's `<name>.json` = `{"name": class, "args": {...}}`,
//! with the upstream constructor defaults. Anything we cannot run (patch_size ≠ 1, RoPE,
//! share_mod, group norm, an unknown class or argument) is refused here, before any GPU work.

use crate::{Error, Result};
use serde_json::{Map, Value};
use std::path::Path;

/// TRELLIS stage-1 flow class.
pub const FLOW_CLASS: &str = "SparseStructureFlowModel";
/// Amodal3R stage-1 flow class (extra mask-weighted and occlusion cross-attentions).
pub const AMODAL_FLOW_CLASS: &str = "SparseStructureFlowModelMaskAsCondWeighted";
pub const ENCODER_CLASS: &str = "SparseStructureEncoder";
pub const DECODER_CLASS: &str = "SparseStructureDecoder";

/// A checkpoint's model, by family.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelConfig {
    Flow(FlowConfig),
    Encoder(VaeConfig),
    Decoder(VaeConfig),
}

impl ModelConfig {
    /// The upstream class name.
    pub fn class(&self) -> &str {
        match self {
            ModelConfig::Flow(f) => &f.class,
            ModelConfig::Encoder(_) => ENCODER_CLASS,
            ModelConfig::Decoder(_) => DECODER_CLASS,
        }
    }

    /// Parse `{"name", "args"}`; `path` names the JSON file in errors.
    pub fn from_json(path: &Path, json: &Value) -> Result<ModelConfig> {
        let fe = |m: String| Error::format(path, m);
        let obj = json
            .as_object()
            .ok_or_else(|| fe("model config is not a JSON object".into()))?;
        let class = obj
            .get("name")
            .and_then(|v| v.as_str())
            .ok_or_else(|| fe("model config has no string \"name\" (the model class)".into()))?;
        let args = obj
            .get("args")
            .and_then(|v| v.as_object())
            .ok_or_else(|| fe("model config has no \"args\" object".into()))?;
        match class {
            FLOW_CLASS | AMODAL_FLOW_CLASS => {
                Ok(ModelConfig::Flow(FlowConfig::from_args(path, class, args)?))
            }
            ENCODER_CLASS => Ok(ModelConfig::Encoder(VaeConfig::from_args(
                path, args, false,
            )?)),
            DECODER_CLASS => Ok(ModelConfig::Decoder(VaeConfig::from_args(
                path, args, true,
            )?)),
            other => Err(fe(format!(
                "unknown model class {other:?} (supported: {FLOW_CLASS}, {AMODAL_FLOW_CLASS}, {ENCODER_CLASS}, {DECODER_CLASS})"
            ))),
        }
    }

    /// Read and parse a JSON config file.
    pub fn read(path: &Path) -> Result<(ModelConfig, Value)> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            Error::format(
                path,
                format!("cannot read the checkpoint's model config (<ckpt>.json): {e}"),
            )
        })?;
        let json: Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("model config is not valid JSON: {e}")))?;
        let cfg = ModelConfig::from_json(path, &json)?;
        Ok((cfg, json))
    }
}

/// `SparseStructureFlowModel` / `SparseStructureFlowModelMaskAsCondWeighted` arguments.
///
/// Token grid `resolution³`; width `model_channels`; `num_heads` heads of
/// [`head_dim`](FlowConfig::head_dim) = model_channels / num_heads; MLP hidden
/// [`mlp_hidden`](FlowConfig::mlp_hidden) = ⌊model_channels · mlp_ratio⌋.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowConfig {
    pub class: String,
    /// Amodal3R's block (mask-weighted cross-attention + occlusion cross-attention `cross_attn_mask`).
    pub amodal: bool,
    pub resolution: usize,
    pub in_channels: usize,
    pub out_channels: usize,
    pub model_channels: usize,
    pub cond_channels: usize,
    pub num_blocks: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub patch_size: usize,
    pub pe_mode: String,
    pub qk_rms_norm: bool,
    pub qk_rms_norm_cross: bool,
    pub share_mod: bool,
    pub use_fp16: bool,
}

impl FlowConfig {
    pub fn head_dim(&self) -> usize {
        self.model_channels / self.num_heads
    }
    pub fn mlp_hidden(&self) -> usize {
        (self.model_channels as f64 * self.mlp_ratio) as usize
    }
    /// Tokens = resolution³ (patch size 1).
    pub fn tokens(&self) -> usize {
        self.resolution.pow(3)
    }

    fn from_args(path: &Path, class: &str, args: &Map<String, Value>) -> Result<FlowConfig> {
        let amodal = class == AMODAL_FLOW_CLASS;
        let a = ArgReader { path, class, args };
        let mut known = vec![
            "resolution",
            "in_channels",
            "model_channels",
            "cond_channels",
            "out_channels",
            "num_blocks",
            "num_heads",
            "num_head_channels",
            "mlp_ratio",
            "patch_size",
            "pe_mode",
            "use_fp16",
            "use_checkpoint",
            "share_mod",
            "qk_rms_norm",
            "qk_rms_norm_cross",
        ];
        if amodal {
            known.push("mask_cond_type"); // accepted and unused upstream
        }
        a.reject_unknown(&known)?;
        let model_channels = a.usize_req("model_channels")?;
        let num_heads = match a.usize_opt("num_heads")? {
            Some(h) => h,
            None => {
                let hc = a.usize_opt("num_head_channels")?.unwrap_or(64);
                if hc == 0 {
                    return Err(a.err("num_head_channels must be positive"));
                }
                model_channels / hc
            }
        };
        let cfg = FlowConfig {
            class: class.to_string(),
            amodal,
            resolution: a.usize_req("resolution")?,
            in_channels: a.usize_req("in_channels")?,
            out_channels: a.usize_req("out_channels")?,
            model_channels,
            cond_channels: a.usize_req("cond_channels")?,
            num_blocks: a.usize_req("num_blocks")?,
            num_heads,
            mlp_ratio: a.f64_opt("mlp_ratio")?.unwrap_or(4.0),
            patch_size: a.usize_opt("patch_size")?.unwrap_or(2),
            pe_mode: a.str_opt("pe_mode")?.unwrap_or("ape").to_string(),
            qk_rms_norm: a.bool_opt("qk_rms_norm")?.unwrap_or(false),
            qk_rms_norm_cross: a.bool_opt("qk_rms_norm_cross")?.unwrap_or(false),
            share_mod: a.bool_opt("share_mod")?.unwrap_or(false),
            use_fp16: a.bool_opt("use_fp16")?.unwrap_or(false),
        };
        a.bool_opt("use_checkpoint")?;
        for (k, v) in [
            ("resolution", cfg.resolution),
            ("in_channels", cfg.in_channels),
            ("out_channels", cfg.out_channels),
            ("model_channels", cfg.model_channels),
            ("cond_channels", cfg.cond_channels),
            ("num_heads", cfg.num_heads),
        ] {
            if v == 0 {
                return Err(a.err(&format!("{k} must be positive")));
            }
        }
        if cfg.patch_size != 1 {
            return Err(a.err(&format!(
                "patch_size {} not supported (only 1, as in the released checkpoints; the constructor default is 2)",
                cfg.patch_size
            )));
        }
        if cfg.pe_mode != "ape" {
            return Err(a.err(&format!(
                "pe_mode {:?} not supported (only \"ape\")",
                cfg.pe_mode
            )));
        }
        if cfg.share_mod {
            return Err(a.err(
                "share_mod true not supported (no released stage-1 checkpoint uses a shared adaLN)",
            ));
        }
        if !cfg.model_channels.is_multiple_of(cfg.num_heads) {
            return Err(a.err(&format!(
                "model_channels {} is not divisible by num_heads {}",
                cfg.model_channels, cfg.num_heads
            )));
        }
        if !(cfg.mlp_ratio.is_finite() && cfg.mlp_ratio > 0.0) || cfg.mlp_hidden() == 0 {
            return Err(a.err(&format!("mlp_ratio {} gives no MLP width", cfg.mlp_ratio)));
        }
        if amodal && cfg.qk_rms_norm_cross {
            return Err(a.err(
                "qk_rms_norm_cross true not supported for the Amodal3R class (its occlusion cross-attention layout is unverified)",
            ));
        }
        Ok(cfg)
    }
}

/// `SparseStructureEncoder` / `SparseStructureDecoder` arguments.
///
/// Encoder: `[B, in_channels, R³] → [B, 2·latent_channels, (R/2^(L−1))³]` (mean ‖ logvar), with
/// `channels` = widths from fine to coarse. Decoder: `[B, latent_channels, r³] → [B, out_channels,
/// (r·2^(L−1))³]`, `channels` from coarse to fine. L = channels.len().
#[derive(Clone, Debug, PartialEq)]
pub struct VaeConfig {
    /// Channels of the model's input tensor: the encoder's `in_channels` arg; for the decoder
    /// this is `latent_channels`.
    pub in_channels: usize,
    /// Channels of the model's output tensor: the decoder's `out_channels` arg; for the encoder
    /// this is `2 · latent_channels` (mean ‖ logvar).
    pub out_channels: usize,
    pub latent_channels: usize,
    pub num_res_blocks: usize,
    pub num_res_blocks_middle: usize,
    pub channels: Vec<usize>,
    pub use_fp16: bool,
    /// Only "layer" (ChannelLayerNorm32, eps 1e-5, affine) is supported.
    pub norm_type: String,
}

impl VaeConfig {
    fn from_args(path: &Path, args: &Map<String, Value>, decoder: bool) -> Result<VaeConfig> {
        let class = if decoder {
            DECODER_CLASS
        } else {
            ENCODER_CLASS
        };
        let a = ArgReader { path, class, args };
        let io = if decoder {
            "out_channels"
        } else {
            "in_channels"
        };
        a.reject_unknown(&[
            io,
            "latent_channels",
            "num_res_blocks",
            "channels",
            "num_res_blocks_middle",
            "norm_type",
            "use_fp16",
            "use_checkpoint",
        ])?;
        let io_ch = a.usize_req(io)?;
        let latent = a.usize_req("latent_channels")?;
        let channels = match args.get("channels") {
            None => return Err(a.err("missing required argument \"channels\"")),
            Some(Value::Array(v)) => v
                .iter()
                .map(|x| x.as_u64().and_then(|x| usize::try_from(x).ok()))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| a.err("\"channels\" must be a list of non-negative integers"))?,
            Some(_) => return Err(a.err("\"channels\" must be a list of integers")),
        };
        if channels.is_empty() || channels.contains(&0) {
            return Err(a.err(&format!(
                "\"channels\" {channels:?} must be non-empty and positive"
            )));
        }
        if io_ch == 0 || latent == 0 {
            return Err(a.err(&format!("{io} and latent_channels must be positive")));
        }
        let cfg = VaeConfig {
            in_channels: if decoder { latent } else { io_ch },
            out_channels: if decoder { io_ch } else { 2 * latent },
            latent_channels: latent,
            num_res_blocks: a.usize_req("num_res_blocks")?,
            num_res_blocks_middle: a.usize_opt("num_res_blocks_middle")?.unwrap_or(2),
            channels,
            use_fp16: a.bool_opt("use_fp16")?.unwrap_or(false),
            norm_type: a.str_opt("norm_type")?.unwrap_or("layer").to_string(),
        };
        a.bool_opt("use_checkpoint")?;
        if cfg.norm_type != "layer" {
            return Err(a.err(&format!(
                "norm_type {:?} not supported (only \"layer\", as released)",
                cfg.norm_type
            )));
        }
        Ok(cfg)
    }
}

/// Typed reads of a model config's `args`, with errors naming the file and the class (shared by
/// the stage-1 configs here and the stage-2 ones in [`crate::models::slat_flow`] and
/// [`crate::models::slat_mesh_decoder`]).
pub(crate) struct ArgReader<'a> {
    pub(crate) path: &'a Path,
    pub(crate) class: &'a str,
    pub(crate) args: &'a Map<String, Value>,
}

impl ArgReader<'_> {
    pub(crate) fn err(&self, m: &str) -> Error {
        Error::format(self.path, format!("{} args: {m}", self.class))
    }
    pub(crate) fn reject_unknown(&self, known: &[&str]) -> Result<()> {
        for k in self.args.keys() {
            if !known.contains(&k.as_str()) {
                return Err(self.err(&format!(
                    "unknown argument {k:?} (the upstream constructor would refuse it)"
                )));
            }
        }
        Ok(())
    }
    pub(crate) fn usize_opt(&self, k: &str) -> Result<Option<usize>> {
        match self.args.get(k) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v
                .as_u64()
                .and_then(|x| usize::try_from(x).ok())
                .map(Some)
                .ok_or_else(|| self.err(&format!("{k} = {v} is not a non-negative integer"))),
        }
    }
    pub(crate) fn usize_req(&self, k: &str) -> Result<usize> {
        self.usize_opt(k)?
            .ok_or_else(|| self.err(&format!("missing required argument {k:?}")))
    }
    pub(crate) fn f64_opt(&self, k: &str) -> Result<Option<f64>> {
        match self.args.get(k) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v
                .as_f64()
                .map(Some)
                .ok_or_else(|| self.err(&format!("{k} = {v} is not a number"))),
        }
    }
    pub(crate) fn bool_opt(&self, k: &str) -> Result<Option<bool>> {
        match self.args.get(k) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v
                .as_bool()
                .map(Some)
                .ok_or_else(|| self.err(&format!("{k} = {v} is not true/false"))),
        }
    }
    pub(crate) fn str_opt(&self, k: &str) -> Result<Option<&str>> {
        match self.args.get(k) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v
                .as_str()
                .map(Some)
                .ok_or_else(|| self.err(&format!("{k} = {v} is not a string"))),
        }
    }
}
