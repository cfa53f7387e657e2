//! The state-dict layout (every key, shape and dtype, no prefix) each model config implies, as the
//! upstream modules name their parameters. Linear weights are `[out, in]`, Conv3d weights
//! `[out, in, k, k, k]`. With `use_fp16`, Linear/Conv weights and biases inside `blocks` (and the
//! VAE's `middle_block`) are F16 (upstream `convert_to_fp16`); everything else is F32.

use super::config::{FlowConfig, ModelConfig, VaeConfig};
use super::safetensors::FileDType;

/// One tensor a checkpoint must hold.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    pub key: String,
    pub shape: Vec<usize>,
    pub dtype: FileDType,
}

impl Expected {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

struct L(Vec<Expected>);

impl L {
    fn push(&mut self, key: String, shape: &[usize], dtype: FileDType) {
        self.0.push(Expected {
            key,
            shape: shape.to_vec(),
            dtype,
        });
    }
    /// `P.weight [out, in]` + `P.bias [out]`.
    fn linear(&mut self, p: &str, out: usize, inp: usize, dt: FileDType) {
        self.push(format!("{p}.weight"), &[out, inp], dt);
        self.push(format!("{p}.bias"), &[out], dt);
    }
    /// `P.weight [out, in, k, k, k]` + `P.bias [out]`.
    fn conv(&mut self, p: &str, out: usize, inp: usize, k: usize, dt: FileDType) {
        self.push(format!("{p}.weight"), &[out, inp, k, k, k], dt);
        self.push(format!("{p}.bias"), &[out], dt);
    }
    /// Affine norm `P.weight [c]`, `P.bias [c]` (always F32).
    fn norm(&mut self, p: &str, c: usize) {
        self.push(format!("{p}.weight"), &[c], FileDType::F32);
        self.push(format!("{p}.bias"), &[c], FileDType::F32);
    }
    /// ResBlock3d(c → c): norm1, conv1, norm2, conv2 (identity skip).
    fn resblock(&mut self, p: &str, c: usize, dt: FileDType) {
        self.norm(&format!("{p}.norm1"), c);
        self.conv(&format!("{p}.conv1"), c, c, 3, dt);
        self.norm(&format!("{p}.norm2"), c);
        self.conv(&format!("{p}.conv2"), c, c, 3, dt);
    }
}

/// Every key, shape and dtype of a checkpoint for `cfg` (any size).
pub fn expected_layout(cfg: &ModelConfig) -> Vec<Expected> {
    match cfg {
        ModelConfig::Flow(f) => flow_layout(f),
        ModelConfig::Encoder(v) => vae_layout(v, false),
        ModelConfig::Decoder(v) => vae_layout(v, true),
    }
}

fn flow_layout(f: &FlowConfig) -> Vec<Expected> {
    use FileDType::F32;
    let c = f.model_channels;
    let p3 = f.patch_size.pow(3);
    let bdt = if f.use_fp16 { FileDType::F16 } else { F32 };
    let (h, d) = (f.num_heads, f.head_dim());
    let mut l = L(Vec::new());
    l.linear("t_embedder.mlp.0", c, 256, F32);
    l.linear("t_embedder.mlp.2", c, c, F32);
    if f.pe_mode == "ape" {
        let side = f.resolution / f.patch_size.max(1);
        l.push("pos_emb".into(), &[side * side * side, c], F32);
    }
    l.linear("input_layer", c, f.in_channels * p3, F32);
    for i in 0..f.num_blocks {
        let b = format!("blocks.{i}");
        l.linear(&format!("{b}.adaLN_modulation.1"), 6 * c, c, bdt);
        l.norm(&format!("{b}.norm2"), c);
        l.linear(&format!("{b}.self_attn.to_qkv"), 3 * c, c, bdt);
        if f.qk_rms_norm {
            l.push(format!("{b}.self_attn.q_rms_norm.gamma"), &[h, d], F32);
            l.push(format!("{b}.self_attn.k_rms_norm.gamma"), &[h, d], F32);
        }
        l.linear(&format!("{b}.self_attn.to_out"), c, c, bdt);
        let mut cross = vec!["cross_attn"];
        if f.amodal {
            cross.push("cross_attn_mask");
        }
        for ca in cross {
            l.linear(&format!("{b}.{ca}.to_q"), c, c, bdt);
            l.linear(&format!("{b}.{ca}.to_kv"), 2 * c, f.cond_channels, bdt);
            if f.qk_rms_norm_cross && ca == "cross_attn" {
                l.push(format!("{b}.{ca}.q_rms_norm.gamma"), &[h, d], F32);
                l.push(format!("{b}.{ca}.k_rms_norm.gamma"), &[h, d], F32);
            }
            l.linear(&format!("{b}.{ca}.to_out"), c, c, bdt);
        }
        l.linear(&format!("{b}.mlp.mlp.0"), f.mlp_hidden(), c, bdt);
        l.linear(&format!("{b}.mlp.mlp.2"), c, f.mlp_hidden(), bdt);
    }
    l.linear("out_layer", f.out_channels * p3, c, F32);
    l.0
}

fn vae_layout(v: &VaeConfig, decoder: bool) -> Vec<Expected> {
    use FileDType::F32;
    let bdt = if v.use_fp16 { FileDType::F16 } else { F32 };
    let ch = &v.channels;
    let (first, last) = (ch[0], ch[ch.len() - 1]);
    let mut l = L(Vec::new());
    l.conv("input_layer", first, v.in_channels, 3, F32);
    let mid_c = if decoder { first } else { last };
    for i in 0..v.num_res_blocks_middle {
        l.resblock(&format!("middle_block.{i}"), mid_c, bdt);
    }
    let mut k = 0;
    for (i, &c) in ch.iter().enumerate() {
        for _ in 0..v.num_res_blocks {
            l.resblock(&format!("blocks.{k}"), c, bdt);
            k += 1;
        }
        if let Some(&next) = ch.get(i + 1) {
            if decoder {
                // UpsampleBlock3d: conv k3 c → next·8, then 3D pixel shuffle ×2
                l.conv(&format!("blocks.{k}.conv"), next * 8, c, 3, bdt);
            } else {
                // DownsampleBlock3d: conv k2 s2 c → next
                l.conv(&format!("blocks.{k}.conv"), next, c, 2, bdt);
            }
            k += 1;
        }
    }
    l.norm("out_layer.0", last);
    l.conv("out_layer.2", v.out_channels, last, 3, F32);
    l.0
}

/// The exact size of a safetensors file holding `expected` as written by the reference writer
/// (F32 tensors first, then by name; no `__metadata__`).
pub fn predicted_file_size(expected: &[Expected]) -> u64 {
    let t: Vec<(&str, &[usize], FileDType)> = expected
        .iter()
        .map(|e| (e.key.as_str(), e.shape.as_slice(), e.dtype))
        .collect();
    // Names in a layout are unique, so this cannot fail.
    super::safetensors::file_size(&t).unwrap_or(0)
}
