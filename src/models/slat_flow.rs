//! Stage 2's structured-latent flow (issue 17): TRELLIS `SLatFlowModel` and Amodal3R
//! `SLatFlowModelMaskAsCondWeighted` (facts: `shared/fixtures/upstream/stage2/README.md` §4.1–4.2,
//! read against `trellis/models/structured_latent_flow.py`). Forward on the CPU reference path:
//! the sparse in/out ResBlocks run on the host ([`crate::ops::sparse`]); the transformer blocks
//! are stage 1's ([`FlowModel::forward_tokens`], same keys), one sample's token set at a time.
//!
//! Forward, for a sparse `x` (`coords [N, 4]`, `feats [N, in]`), `t [B]` (×1000), `cond [B, L, Cc]`:
//! ```text
//! h     = input_layer(x)                                         [N, io₀]
//! temb  = t_embedder(t)                                          [B, C]
//! per io stage (chs → next): (num_io_res_blocks − 1) × ResBlock(chs → chs), ResBlock(chs → next, ↓2)
//!                            every output kept as a skip
//! h    += APE(coarse coords)                                     (no batch column)
//! h     = blocks(h, temb, cond)                                  per sample
//! per io stage reversed: ResBlock(2·prev → chs, ↑2), (num_io_res_blocks − 1) × ResBlock(2·chs → chs)
//!                        each on concat[h, skip] (skips in reverse order)
//! v     = out_layer(LN(h; eps 1e-5, no affine))                  [N, out], input row order
//! ResBlock(ci → co) on x: x ← resample(x); h = conv1(SiLU(LN₁(x; affine, 1e-6)));
//!   h = LN₂(h; 1e-6)·(1 + scale) + shift  (scale, shift = split(emb_layers(SiLU(temb)))), scale first;
//!   out = conv2(SiLU(h)) + skip(x)        skip: identity (ci = co) or a Linear
//! ```
//! ↓2 is [`Downsample::mean`] (upstream's `Σ/(n + 1)`), ↑2 its nearest upsampling. Amodal3R's
//! condition is the stage-1 one (`[1, 4112, C]`: image tokens, visibility ratios, occlusion
//! tokens); upstream runs it only at batch 1, where per-sample and batched agree.

use crate::backend::{Act, Backend};
use crate::models::flow::{PreparedCond, TokensTape};
use crate::models::FlowModel;
use crate::ops::elementwise::{act, act_backward};
use crate::ops::embeddings::timestep_embedding;
use crate::ops::matmul::{linear, linear_backward_input};
use crate::ops::norms::{layer_norm, layer_norm_backward};
use crate::ops::sparse::{
    subm_conv3, subm_conv3_backward_input, Downsample, Neighbours, SparseCoords,
};
use crate::weights::config::{ArgReader, FlowConfig};
use crate::weights::layout::Expected;
use crate::weights::safetensors::{FileDType, SafeTensors};
use crate::weights::{check_layout, checkpoint_paths, Checkpoint};
use crate::{Error, Result};
use serde_json::Value;
use std::path::Path;

/// Upstream class names.
pub const SLAT_FLOW_CLASS: &str = "SLatFlowModel";
pub const AMODAL_SLAT_FLOW_CLASS: &str = "SLatFlowModelMaskAsCondWeighted";

/// `SLatFlowModel` / `SLatFlowModelMaskAsCondWeighted` arguments.
#[derive(Clone, Debug, PartialEq)]
pub struct SLatFlowConfig {
    /// The transformer's settings (widths, heads, condition layout), as stage 1 reads them.
    pub blocks: FlowConfig,
    pub patch_size: usize,
    pub num_io_res_blocks: usize,
    pub io_block_channels: Vec<usize>,
}

impl SLatFlowConfig {
    /// Parse `{"name", "args"}` (`path` for messages).
    pub fn from_json(path: &Path, v: &Value) -> Result<SLatFlowConfig> {
        let fe = |m: String| Error::format(path, m);
        let class = v["name"]
            .as_str()
            .ok_or_else(|| fe("model config has no string \"name\"".into()))?;
        let amodal = match class {
            SLAT_FLOW_CLASS => false,
            AMODAL_SLAT_FLOW_CLASS => true,
            o => {
                return Err(fe(format!(
                    "model class {o:?} is not a SLat flow ({SLAT_FLOW_CLASS}, {AMODAL_SLAT_FLOW_CLASS})"
                )))
            }
        };
        let args = v["args"]
            .as_object()
            .ok_or_else(|| fe("model config has no \"args\" object".into()))?;
        let known = [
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
            "num_io_res_blocks",
            "io_block_channels",
            "pe_mode",
            "use_fp16",
            "use_checkpoint",
            "use_skip_connection",
            "share_mod",
            "qk_rms_norm",
            "qk_rms_norm_cross",
            "mask_cond_type",
        ];
        let a = ArgReader { path, class, args };
        a.reject_unknown(&known)?;
        let u = |k: &str, d: Option<usize>| -> Result<usize> {
            match d {
                Some(d) => Ok(a.usize_opt(k)?.unwrap_or(d)),
                None => a.usize_req(k),
            }
        };
        let b = |k: &str, d: bool| -> Result<bool> { Ok(a.bool_opt(k)?.unwrap_or(d)) };
        let model_channels = u("model_channels", None)?;
        let num_heads = match args.get("num_heads") {
            Some(_) => u("num_heads", None)?,
            None => model_channels / u("num_head_channels", Some(64))?.max(1),
        };
        let io: Vec<usize> = match args.get("io_block_channels") {
            Some(Value::Array(a)) => a
                .iter()
                .map(|x| x.as_u64().map(|x| x as usize))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| fe(format!("{class}: io_block_channels must be integers")))?,
            _ => {
                return Err(fe(format!(
                    "{class}: needs io_block_channels (as every released SLat flow)"
                )))
            }
        };
        let patch_size = u("patch_size", Some(2))?;
        if io.is_empty() || 1usize << io.len() != patch_size || io.contains(&0) {
            return Err(fe(format!(
                "{class}: patch_size {patch_size} must be 2^(number of io_block_channels {io:?})"
            )));
        }
        if args
            .get("pe_mode")
            .and_then(|x| x.as_str())
            .unwrap_or("ape")
            != "ape"
            || b("share_mod", false)?
            || !b("use_skip_connection", true)?
            || b("qk_rms_norm_cross", false)?
        {
            return Err(fe(format!(
                "{class}: only pe_mode \"ape\", share_mod false, use_skip_connection true and \
                 qk_rms_norm_cross false are supported (the released settings)"
            )));
        }
        let blocks = FlowConfig {
            class: class.to_string(),
            amodal,
            resolution: u("resolution", None)?,
            in_channels: u("in_channels", None)?,
            out_channels: u("out_channels", None)?,
            model_channels,
            cond_channels: u("cond_channels", None)?,
            num_blocks: u("num_blocks", None)?,
            num_heads,
            mlp_ratio: args
                .get("mlp_ratio")
                .and_then(|x| x.as_f64())
                .unwrap_or(4.0),
            patch_size: 1,
            pe_mode: "ape".into(),
            qk_rms_norm: b("qk_rms_norm", false)?,
            qk_rms_norm_cross: false,
            share_mod: false,
            use_fp16: b("use_fp16", false)?,
        };
        if num_heads == 0 || !model_channels.is_multiple_of(num_heads) || blocks.mlp_hidden() == 0 {
            return Err(fe(format!(
                "{class}: model_channels {model_channels} must split into {num_heads} heads and give an MLP"
            )));
        }
        let num_io_res_blocks = u("num_io_res_blocks", Some(2))?;
        if num_io_res_blocks == 0 {
            return Err(fe(format!("{class}: num_io_res_blocks must be ≥ 1")));
        }
        Ok(SLatFlowConfig {
            blocks,
            patch_size,
            num_io_res_blocks,
            io_block_channels: io,
        })
    }

    /// The ResBlocks in order: `(prefix, ci, co, resample)` with resample −1 = down, +1 = up.
    fn res_blocks(&self) -> Vec<(String, usize, usize, i32)> {
        let c = self.blocks.model_channels;
        let io = &self.io_block_channels;
        let mut v = Vec::new();
        let mut k = 0;
        for (s, &chs) in io.iter().enumerate() {
            let next = io.get(s + 1).copied().unwrap_or(c);
            for _ in 1..self.num_io_res_blocks {
                v.push((format!("input_blocks.{k}"), chs, chs, 0));
                k += 1;
            }
            v.push((format!("input_blocks.{k}"), chs, next, -1));
            k += 1;
        }
        let mut k = 0;
        let mut prev = c;
        for &chs in io.iter().rev() {
            v.push((format!("out_blocks.{k}"), 2 * prev, chs, 1));
            k += 1;
            for _ in 1..self.num_io_res_blocks {
                v.push((format!("out_blocks.{k}"), 2 * chs, chs, 0));
                k += 1;
            }
            prev = chs;
        }
        v
    }

    /// Every key, shape and dtype of the checkpoint (fixture README §4.1; `convert_to_fp16`
    /// makes the input/output ResBlocks' convs, `emb_layers` and skips F16, their norms stay F32).
    pub fn expected(&self) -> Vec<Expected> {
        use FileDType::{F16, F32};
        let f = &self.blocks;
        let hdt = if f.use_fp16 { F16 } else { F32 };
        let c = f.model_channels;
        let mut l = Vec::new();
        let mut push = |k: String, s: &[usize], d: FileDType| {
            l.push(Expected {
                key: k,
                shape: s.to_vec(),
                dtype: d,
            })
        };
        // the transformer part as stage 1 lays it out, without pos_emb, input and output layers
        let stage1 = crate::weights::layout::expected_layout(
            &crate::weights::config::ModelConfig::Flow(FlowConfig {
                pe_mode: "none".into(),
                ..f.clone()
            }),
        );
        for e in stage1 {
            if !e.key.starts_with("input_layer") && !e.key.starts_with("out_layer") {
                push(e.key, &e.shape, e.dtype);
            }
        }
        let io0 = self.io_block_channels[0];
        push("input_layer.weight".into(), &[io0, f.in_channels], F32);
        push("input_layer.bias".into(), &[io0], F32);
        push("out_layer.weight".into(), &[f.out_channels, io0], F32);
        push("out_layer.bias".into(), &[f.out_channels], F32);
        for (p, ci, co, _) in self.res_blocks() {
            push(format!("{p}.norm1.weight"), &[ci], F32);
            push(format!("{p}.norm1.bias"), &[ci], F32);
            push(format!("{p}.conv1.conv.weight"), &[co, 3, 3, 3, ci], hdt);
            push(format!("{p}.conv1.conv.bias"), &[co], hdt);
            push(format!("{p}.emb_layers.1.weight"), &[2 * co, c], hdt);
            push(format!("{p}.emb_layers.1.bias"), &[2 * co], hdt);
            push(format!("{p}.conv2.conv.weight"), &[co, 3, 3, 3, co], hdt);
            push(format!("{p}.conv2.conv.bias"), &[co], hdt);
            if ci != co {
                push(format!("{p}.skip_connection.weight"), &[co, ci], hdt);
                push(format!("{p}.skip_connection.bias"), &[co], hdt);
            }
        }
        l
    }
}

/// One ResBlock's weights (f32 on the host).
struct ResBlock {
    ci: usize,
    co: usize,
    resample: i32,
    norm1: (Vec<f32>, Vec<f32>),
    conv1: (Vec<f32>, Vec<f32>),
    emb: (Vec<f32>, Vec<f32>),
    conv2: (Vec<f32>, Vec<f32>),
    skip: Option<(Vec<f32>, Vec<f32>)>,
}

impl ResBlock {
    /// `x [N, ci]` already resampled to `coords`; `row_sample[r]` = sample of row r; `temb
    /// [B, C]`.
    fn forward(
        &self,
        x: &[f32],
        nb: &Neighbours,
        row_sample: &[usize],
        temb: &[f32],
        c: usize,
    ) -> Result<Vec<f32>> {
        let (ci, co) = (self.ci, self.co);
        let n = row_sample.len();
        let batch = temb.len() / c;
        let e = act(Act::Silu, temb);
        let emb = linear(&e, batch, c, &self.emb.0, 2 * co, Some(&self.emb.1));
        let h = act(
            Act::Silu,
            &layer_norm(x, n, ci, Some(&self.norm1.0), Some(&self.norm1.1), 1e-6),
        );
        let h = subm_conv3(&h, ci, &self.conv1.0, Some(&self.conv1.1), co, nb)?;
        let mut h = layer_norm(&h, n, co, None, None, 1e-6);
        for (r, row) in h.chunks_mut(co).enumerate() {
            let m = &emb[row_sample[r] * 2 * co..(row_sample[r] + 1) * 2 * co];
            for (o, v) in row.iter_mut().enumerate() {
                *v = *v * (1.0 + m[o]) + m[co + o];
            }
        }
        let h = act(Act::Silu, &h);
        let mut h = subm_conv3(&h, co, &self.conv2.0, Some(&self.conv2.1), co, nb)?;
        match &self.skip {
            Some((w, b)) => {
                let s = linear(x, n, ci, w, co, Some(b));
                h.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
            }
            None => h.iter_mut().zip(x).for_each(|(a, b)| *a += b),
        }
        Ok(h)
    }

    /// Gradient w.r.t. `x` of [`ResBlock::forward`] given `dy` (intermediates recomputed).
    fn backward(
        &self,
        x: &[f32],
        nb: &Neighbours,
        row_sample: &[usize],
        temb: &[f32],
        c: usize,
        dy: &[f32],
    ) -> Result<Vec<f32>> {
        let (ci, co) = (self.ci, self.co);
        let n = row_sample.len();
        let batch = temb.len() / c;
        let e = act(Act::Silu, temb);
        let emb = linear(&e, batch, c, &self.emb.0, 2 * co, Some(&self.emb.1));
        let a1 = layer_norm(x, n, ci, Some(&self.norm1.0), Some(&self.norm1.1), 1e-6);
        let s1 = act(Act::Silu, &a1);
        let c1 = subm_conv3(&s1, ci, &self.conv1.0, Some(&self.conv1.1), co, nb)?;
        let mut m = layer_norm(&c1, n, co, None, None, 1e-6);
        for (r, row) in m.chunks_mut(co).enumerate() {
            let e = &emb[row_sample[r] * 2 * co..(row_sample[r] + 1) * 2 * co];
            for (o, v) in row.iter_mut().enumerate() {
                *v = *v * (1.0 + e[o]) + e[co + o];
            }
        }
        let ds2 = subm_conv3_backward_input(dy, co, &self.conv2.0, co, nb)?;
        let mut dn2 = act_backward(Act::Silu, &m, &ds2);
        for (r, row) in dn2.chunks_mut(co).enumerate() {
            let e = &emb[row_sample[r] * 2 * co..(row_sample[r] + 1) * 2 * co];
            for (o, v) in row.iter_mut().enumerate() {
                *v *= 1.0 + e[o];
            }
        }
        let dc1 = layer_norm_backward(&c1, n, co, None, &dn2, 1e-6);
        let ds1 = subm_conv3_backward_input(&dc1, ci, &self.conv1.0, co, nb)?;
        let da1 = act_backward(Act::Silu, &a1, &ds1);
        let mut dx = layer_norm_backward(x, n, ci, Some(&self.norm1.0), &da1, 1e-6);
        match &self.skip {
            Some((w, _)) => {
                let d = linear_backward_input(dy, n, co, w, ci);
                dx.iter_mut().zip(&d).for_each(|(a, b)| *a += b);
            }
            None => dx.iter_mut().zip(dy).for_each(|(a, b)| *a += b),
        }
        Ok(dx)
    }
}

/// What [`SLatFlowModel::backward_input`] keeps from its forward pass.
struct SLatTape<B: Backend> {
    /// `levels[0]` = the input sites, `levels[i + 1]` = `downs[i].coarse`, with neighbours.
    levels: Vec<(SparseCoords, Neighbours)>,
    downs: Vec<Downsample>,
    /// Per ResBlock: its input after resampling and the level it runs at.
    res_in: Vec<Vec<f32>>,
    res_level: Vec<usize>,
    /// Per output block: the widths of `h` and of the skip in its concatenated input.
    cat_split: Vec<(usize, usize)>,
    /// Per sample: the transformer tape and the prepared condition.
    tokens: Vec<(TokensTape<B>, PreparedCond<B>)>,
    /// The last ResBlock's output (the final layer norm's input).
    h_last: Vec<f32>,
}

/// What a forward pass returns.
pub struct SLatFlowOutput {
    /// `[N, out_channels]`, rows in input order.
    pub v: Vec<f32>,
    /// Per tapped block: `[M, model_channels]`, one row per coarse token (sorted coarse order).
    pub block_out: Vec<Option<Vec<f32>>>,
    /// The coarse token sites.
    pub coarse: SparseCoords,
}

/// A loaded SLat flow (see the module docs).
pub struct SLatFlowModel<B: Backend> {
    pub cfg: SLatFlowConfig,
    blocks: FlowModel<B>,
    t_mlp: [(Vec<f32>, Vec<f32>); 2],
    input_layer: (Vec<f32>, Vec<f32>),
    out_layer: (Vec<f32>, Vec<f32>),
    res: Vec<ResBlock>,
}

impl<B: Backend> SLatFlowModel<B> {
    /// Open `<ckpt>.json` + `<ckpt>.safetensors` and check every key, shape and dtype before
    /// anything is uploaded (errors name the file and the tensor).
    pub fn open(be: &B, ckpt: &Path) -> Result<Self> {
        let (_, json_path, st_path) = checkpoint_paths(ckpt);
        let text = std::fs::read_to_string(&json_path).map_err(|e| Error::io(&json_path, e))?;
        let raw: Value = serde_json::from_str(&text).map_err(|e| {
            Error::format(&json_path, format!("model config is not valid JSON: {e}"))
        })?;
        let cfg = SLatFlowConfig::from_json(&json_path, &raw)?;
        let st = SafeTensors::open(&st_path)?;
        check_layout(&st, &cfg.expected())?;
        let ck = Checkpoint {
            json_path,
            st,
            config: crate::weights::config::ModelConfig::Flow(cfg.blocks.clone()),
            raw_args: raw,
        };
        let f = |k: &str| -> Result<Vec<f32>> { Ok(ck.get(k)?.to_f32()) };
        let pair = |p: &str| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((f(&format!("{p}.weight"))?, f(&format!("{p}.bias"))?))
        };
        let mut res = Vec::new();
        for (p, ci, co, resample) in cfg.res_blocks() {
            res.push(ResBlock {
                ci,
                co,
                resample,
                norm1: pair(&format!("{p}.norm1"))?,
                conv1: pair(&format!("{p}.conv1.conv"))?,
                emb: pair(&format!("{p}.emb_layers.1"))?,
                conv2: pair(&format!("{p}.conv2.conv"))?,
                skip: if ci != co {
                    Some(pair(&format!("{p}.skip_connection"))?)
                } else {
                    None
                },
            });
        }
        Ok(SLatFlowModel {
            blocks: FlowModel::load_blocks(be, &ck, cfg.blocks.clone())?,
            t_mlp: [pair("t_embedder.mlp.0")?, pair("t_embedder.mlp.2")?],
            input_layer: pair("input_layer")?,
            out_layer: pair("out_layer")?,
            res,
            cfg,
        })
    }

    /// `t_embedder(t)`: 256 frequencies → C → SiLU → C, `[B, C]`.
    fn t_embed(&self, t: &[f32]) -> Vec<f32> {
        let c = self.cfg.blocks.model_channels;
        let te = timestep_embedding(t, crate::models::flow::T_FREQ_DIM);
        let (w0, b0) = &self.t_mlp[0];
        let h = linear(
            &te,
            t.len(),
            crate::models::flow::T_FREQ_DIM,
            w0,
            c,
            Some(b0),
        );
        let h = act(Act::Silu, &h);
        let (w2, b2) = &self.t_mlp[1];
        linear(&h, t.len(), c, w2, c, Some(b2))
    }

    /// Forward pass (see the module docs): `coords` (batch-contiguous), `x [N, in]`, `t [B]`
    /// (×1000), `cond [B, L, Cc]`; `taps` = blocks whose outputs to return.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        be: &B,
        coords: &SparseCoords,
        x: &[f32],
        t: &[f32],
        cond: &[f32],
        cond_shape: &[usize],
        taps: &[usize],
    ) -> Result<SLatFlowOutput> {
        Ok(self.run(be, coords, x, t, cond, cond_shape, taps, false)?.0)
    }

    /// Hand-written gradient of `Σ grad_v ⊙ v` w.r.t. `x` (t and the condition held constant):
    /// the forward is run once recording each ResBlock's input and each sample's transformer
    /// tape, then every layer is differentiated in reverse (ResBlock intermediates recomputed).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input(
        &self,
        be: &B,
        coords: &SparseCoords,
        x: &[f32],
        t: &[f32],
        cond: &[f32],
        cond_shape: &[usize],
        grad_v: &[f32],
    ) -> Result<Vec<f32>> {
        let f = &self.cfg.blocks;
        let (n, c, io0) = (
            coords.len(),
            f.model_channels,
            self.cfg.io_block_channels[0],
        );
        if grad_v.len() != n * f.out_channels {
            return Err(Error::shape(
                "slat flow backward",
                format!(
                    "grad_v has {} values for {n} sites × {} channels",
                    grad_v.len(),
                    f.out_channels
                ),
            ));
        }
        let (_, tape) = self.run(be, coords, x, t, cond, cond_shape, &[], true)?;
        let tape = tape.ok_or_else(|| Error::invalid("slat flow: no tape recorded"))?;
        let temb = self.t_embed(t);
        let dhn = linear_backward_input(grad_v, n, f.out_channels, &self.out_layer.0, io0);
        let mut dh = layer_norm_backward(&tape.h_last, n, io0, None, &dhn, 1e-5);
        let n_in = self.cfg.io_block_channels.len() * self.cfg.num_io_res_blocks;
        let mut dskips: Vec<Option<Vec<f32>>> = vec![None; n_in];
        // output blocks, last first
        for k in (n_in..self.res.len()).rev() {
            let rb = &self.res[k];
            let (lc, nb) = &tape.levels[tape.res_level[k]];
            let mut dcat = rb.backward(&tape.res_in[k], nb, &lc.sample_of_rows(), &temb, c, &dh)?;
            if rb.resample == 1 {
                // this block runs at the fine level l; the coarse level l + 1 came from downs[l]
                dcat = tape.downs[tape.res_level[k]].upsample_backward(&dcat, rb.ci)?;
            }
            let (hc, sc) = tape.cat_split[k - n_in];
            let rows = dcat.len() / (hc + sc);
            let (mut dprev, mut dskip) =
                (Vec::with_capacity(rows * hc), Vec::with_capacity(rows * sc));
            for r in 0..rows {
                let row = &dcat[r * (hc + sc)..(r + 1) * (hc + sc)];
                dprev.extend_from_slice(&row[..hc]);
                dskip.extend_from_slice(&row[hc..]);
            }
            dskips[n_in - 1 - (k - n_in)] = Some(dskip);
            dh = dprev;
        }
        // the transformer, per sample
        let coarse = &tape.levels[tape.levels.len() - 1].0;
        let mut dtok = vec![0f32; dh.len()];
        for (b, r) in coarse.ranges.iter().enumerate() {
            let (tt, pc) = &tape.tokens[b];
            let d = be.upload(&[1, r.len(), c], &dh[r.start * c..r.end * c])?;
            let g = self.blocks.backward_tokens(be, tt, pc, &d)?;
            dtok[r.start * c..r.end * c].copy_from_slice(&be.download(&g)?);
        }
        let mut dh = dtok;
        // input blocks, last first: each output's gradient = the next part's + its skip's
        for k in (0..n_in).rev() {
            let rb = &self.res[k];
            if let Some(ds) = &dskips[k] {
                dh.iter_mut().zip(ds).for_each(|(a, b)| *a += b);
            }
            let (lc, nb) = &tape.levels[tape.res_level[k]];
            let mut dx = rb.backward(&tape.res_in[k], nb, &lc.sample_of_rows(), &temb, c, &dh)?;
            if rb.resample == -1 {
                dx = tape.downs[tape.res_level[k] - 1].mean_backward(&dx, rb.ci)?;
            }
            dh = dx;
        }
        Ok(linear_backward_input(
            &dh,
            n,
            io0,
            &self.input_layer.0,
            f.in_channels,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        be: &B,
        coords: &SparseCoords,
        x: &[f32],
        t: &[f32],
        cond: &[f32],
        cond_shape: &[usize],
        taps: &[usize],
        record: bool,
    ) -> Result<(SLatFlowOutput, Option<SLatTape<B>>)> {
        let f = &self.cfg.blocks;
        let (n, c) = (coords.len(), f.model_channels);
        let batch = coords.batch();
        if x.len() != n * f.in_channels {
            return Err(Error::shape(
                "slat flow forward",
                format!(
                    "x has {} values for {n} sites × {} channels",
                    x.len(),
                    f.in_channels
                ),
            ));
        }
        if t.len() != batch
            || cond_shape.len() != 3
            || cond_shape[0] != batch
            || cond.len() != cond_shape.iter().product::<usize>()
        {
            return Err(Error::shape(
                "slat flow forward",
                format!(
                    "{batch} samples in the coords, t has {} values, cond shape {cond_shape:?} ({} values)",
                    t.len(),
                    cond.len()
                ),
            ));
        }
        if coords.ranges.iter().any(|r| r.is_empty()) {
            return Err(Error::shape(
                "slat flow forward",
                "every sample needs at least one site",
            ));
        }
        for &i in taps {
            if i >= f.num_blocks {
                return Err(Error::invalid(format!(
                    "tap block {i} out of range ({} blocks)",
                    f.num_blocks
                )));
            }
        }
        let temb = self.t_embed(t);
        let io0 = self.cfg.io_block_channels[0];
        let mut h = linear(
            x,
            n,
            f.in_channels,
            &self.input_layer.0,
            io0,
            Some(&self.input_layer.1),
        );
        // levels[0] = the input sites; levels[i + 1] = downs[i].coarse
        let mut levels: Vec<(SparseCoords, Neighbours)> =
            vec![(coords.clone(), Neighbours::new(coords))];
        let mut downs: Vec<Downsample> = Vec::new();
        let mut cur = 0usize;
        let mut skips: Vec<Vec<f32>> = Vec::new();
        let (mut res_in, mut res_level, mut cat_split) = (Vec::new(), Vec::new(), Vec::new());
        let mut k = 0;
        while k < self.res.len() && self.is_input(k) {
            let rb = &self.res[k];
            let mut xin = h;
            if rb.resample == -1 {
                let ds = Downsample::new(&levels[cur].0, 2)?;
                xin = ds.mean(&xin, rb.ci)?;
                let nb = Neighbours::new(&ds.coarse);
                levels.push((ds.coarse.clone(), nb));
                downs.push(ds);
                cur = levels.len() - 1;
            }
            let (lc, nb) = &levels[cur];
            h = rb.forward(&xin, nb, &lc.sample_of_rows(), &temb, c)?;
            if record {
                res_in.push(xin);
                res_level.push(cur);
            }
            skips.push(h.clone());
            k += 1;
        }
        // transformer on the coarse tokens, one sample at a time
        let coarse = levels[cur].0.clone();
        let ape = ape_rows(&coarse, c);
        h.iter_mut().zip(&ape).for_each(|(a, b)| *a += b);
        let per_cond = cond_shape[1] * cond_shape[2];
        let mut block_out: Vec<Option<Vec<f32>>> = vec![None; f.num_blocks];
        for &i in taps {
            block_out[i] = Some(vec![0f32; coarse.len() * c]);
        }
        let mut out_h = vec![0f32; h.len()];
        let mut tokens = Vec::new();
        for (b, r) in coarse.ranges.iter().enumerate() {
            let hb = be.upload(&[1, r.len(), c], &h[r.start * c..r.end * c])?;
            let pc = self.blocks.prepare_cond(
                be,
                &cond[b * per_cond..(b + 1) * per_cond],
                &[1, cond_shape[1], cond_shape[2]],
            )?;
            let y = if record {
                let (y, tt) = self
                    .blocks
                    .forward_tokens_recorded(be, &hb, &t[b..b + 1], &pc)?;
                tokens.push((tt, pc));
                y
            } else {
                let (y, taps_b) = self
                    .blocks
                    .forward_tokens(be, &hb, &t[b..b + 1], &pc, taps)?;
                for (i, tb) in taps_b.into_iter().enumerate() {
                    if let (Some(tb), Some(dst)) = (tb, block_out[i].as_mut()) {
                        dst[r.start * c..r.end * c].copy_from_slice(&be.download(&tb)?);
                    }
                }
                y
            };
            out_h[r.start * c..r.end * c].copy_from_slice(&be.download(&y)?);
        }
        let mut h = out_h;
        let mut hc = c;
        // output blocks on concat[h, skip], skips in reverse order
        while k < self.res.len() {
            let rb = &self.res[k];
            let skip = skips
                .pop()
                .ok_or_else(|| Error::invalid("slat flow: skip stack empty"))?;
            let rows = h.len() / hc;
            let sc = skip.len() / rows;
            let mut cat = Vec::with_capacity(rows * (hc + sc));
            for r in 0..rows {
                cat.extend_from_slice(&h[r * hc..(r + 1) * hc]);
                cat.extend_from_slice(&skip[r * sc..(r + 1) * sc]);
            }
            if rb.resample == 1 {
                cat = downs[cur - 1].upsample(&cat, rb.ci)?;
                cur -= 1;
            }
            let (lc, nb) = &levels[cur];
            h = rb.forward(&cat, nb, &lc.sample_of_rows(), &temb, c)?;
            if record {
                res_in.push(cat);
                res_level.push(cur);
                cat_split.push((hc, sc));
            }
            hc = rb.co;
            k += 1;
        }
        let hn = layer_norm(&h, n, io0, None, None, 1e-5);
        let v = linear(
            &hn,
            n,
            io0,
            &self.out_layer.0,
            f.out_channels,
            Some(&self.out_layer.1),
        );
        let tape = record.then(|| SLatTape {
            levels,
            downs,
            res_in,
            res_level,
            cat_split,
            tokens,
            h_last: h,
        });
        Ok((
            SLatFlowOutput {
                v,
                block_out,
                coarse,
            },
            tape,
        ))
    }

    /// Whether ResBlock `k` is an input block (they come first: io stages × num_io_res_blocks).
    fn is_input(&self, k: usize) -> bool {
        k < self.cfg.io_block_channels.len() * self.cfg.num_io_res_blocks
    }
}

/// TRELLIS `AbsolutePositionEmbedder(C)` of each site's integer `(x, y, z)` (no batch column):
/// `freq_dim = C/3/2`, `f_j = 1/10000^(j/freq_dim)`, per axis `[sin(p·f), cos(p·f)]`, the three
/// axes concatenated, zeros up to C. `[N, C]`.
pub fn ape_rows(c: &SparseCoords, channels: usize) -> Vec<f32> {
    let fd = channels / 3 / 2;
    let freqs: Vec<f32> = (0..fd)
        .map(|j| 1.0 / 10000f32.powf(j as f32 / fd as f32))
        .collect();
    let mut y = vec![0f32; c.len() * channels];
    for (r, p) in c.coords.iter().enumerate() {
        let row = &mut y[r * channels..(r + 1) * channels];
        for axis in 0..3 {
            let base = axis * 2 * fd;
            for (j, &f) in freqs.iter().enumerate() {
                let a = p[axis + 1] as f32 * f;
                row[base + j] = a.sin();
                row[base + fd + j] = a.cos();
            }
        }
    }
    y
}
