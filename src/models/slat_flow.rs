//! Stage 2's structured-latent flow (issue 17): TRELLIS `SLatFlowModel` and Amodal3R
//! `SLatFlowModelMaskAsCondWeighted` (facts: `shared/fixtures/upstream/stage2/README.md` §4.1–4.2,
//! read against `trellis/models/structured_latent_flow.py`). Everything runs on a [`Backend`]:
//! the sparse in/out ResBlocks through its sparse ops (neighbour-table convs, pooling; index
//! data built on the host per level, [`crate::ops::sparse`]), the transformer blocks as stage 1's
//! ([`FlowModel::forward_tokens`], same keys), one sample's token set at a time. Only `x`,
//! `grad_v`, the APE rows and the index tables go up, and only `v` / `grad x` (and the taps)
//! come back.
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

use crate::backend::{Act, Backend, Pooling, TensorInfo};
use crate::models::flow::{load_tensor, PreparedCond, TokensTape};
use crate::models::FlowModel;
use crate::ops::sparse::{Downsample, Neighbours, SparseCoords};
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

/// A sparse level on the backend: its sites, their neighbour table `[N, 27]` and each row's
/// sample `[N]` (the index that spreads per-sample rows of the adaLN onto the sites).
struct Level<B: Backend> {
    coords: SparseCoords,
    nbr: B::Tensor,
    row_sample: B::Tensor,
}

impl<B: Backend> Level<B> {
    fn new(be: &B, coords: SparseCoords) -> Result<Self> {
        let nb = Neighbours::new(&coords);
        let rs: Vec<u32> = coords.coords.iter().map(|c| c[0] as u32).collect();
        Ok(Level {
            nbr: be.upload_neighbours(&nb)?,
            row_sample: be.upload_index(&rs)?,
            coords,
        })
    }
}

/// A `(weight, bias)` pair on the backend.
type Wb<B> = (<B as Backend>::Tensor, <B as Backend>::Tensor);

/// One ResBlock's weights on the backend (F16 where the checkpoint stores F16).
struct ResBlock<B: Backend> {
    co: usize,
    resample: i32,
    norm1: Wb<B>,
    conv1: Wb<B>,
    emb: Wb<B>,
    conv2: Wb<B>,
    skip: Option<Wb<B>>,
}

impl<B: Backend> ResBlock<B> {
    /// Per row `(scale, shift)`, each `[N, co]`: `emb_layers(SiLU(temb))` split scale first,
    /// spread from the samples onto the level's rows.
    fn row_mods(&self, be: &B, silu_temb: &B::Tensor, lv: &Level<B>) -> Result<Wb<B>> {
        let co = self.co;
        let emb = be.linear(silu_temb, &self.emb.0, Some(&self.emb.1))?;
        let rows = be.gather_rows(&emb, &lv.row_sample)?;
        Ok((be.slice_last(&rows, 0, co)?, be.slice_last(&rows, co, co)?))
    }

    /// `h [N, co]·(1 + scale) + shift` row by row ([`Backend::modulate`] with one token per
    /// "batch" row).
    fn modulate(
        &self,
        be: &B,
        h: &B::Tensor,
        scale: &B::Tensor,
        shift: &B::Tensor,
    ) -> Result<B::Tensor> {
        let n = h.shape()[0];
        let y = be.modulate(&be.reshape(h, &[n, 1, self.co])?, shift, scale)?;
        be.reshape(&y, &[n, self.co])
    }

    /// `x [N, ci]` already resampled to `lv`; `silu_temb = SiLU(temb) [B, C]`.
    fn forward(
        &self,
        be: &B,
        x: &B::Tensor,
        lv: &Level<B>,
        silu_temb: &B::Tensor,
    ) -> Result<B::Tensor> {
        let (scale, shift) = self.row_mods(be, silu_temb, lv)?;
        let h = be.layer_norm(x, Some(&self.norm1.0), Some(&self.norm1.1), 1e-6)?;
        let h = be.act(Act::Silu, &h)?;
        let h = be.subm_conv3(&h, &self.conv1.0, Some(&self.conv1.1), &lv.nbr)?;
        let h = be.layer_norm(&h, None, None, 1e-6)?;
        let h = self.modulate(be, &h, &scale, &shift)?;
        let h = be.act(Act::Silu, &h)?;
        let h = be.subm_conv3(&h, &self.conv2.0, Some(&self.conv2.1), &lv.nbr)?;
        match &self.skip {
            Some((w, b)) => be.add(&h, &be.linear(x, w, Some(b))?),
            None => be.add(&h, x),
        }
    }

    /// Gradient w.r.t. `x` of [`ResBlock::forward`] given `dy [N, co]` (intermediates
    /// recomputed).
    fn backward(
        &self,
        be: &B,
        x: &B::Tensor,
        lv: &Level<B>,
        silu_temb: &B::Tensor,
        dy: &B::Tensor,
    ) -> Result<B::Tensor> {
        let (n, co) = (lv.coords.len(), self.co);
        let (scale, shift) = self.row_mods(be, silu_temb, lv)?;
        let a1 = be.layer_norm(x, Some(&self.norm1.0), Some(&self.norm1.1), 1e-6)?;
        let s1 = be.act(Act::Silu, &a1)?;
        let c1 = be.subm_conv3(&s1, &self.conv1.0, Some(&self.conv1.1), &lv.nbr)?;
        let n2 = be.layer_norm(&c1, None, None, 1e-6)?;
        let m = self.modulate(be, &n2, &scale, &shift)?;
        let ds2 = be.subm_conv3_backward(dy, &self.conv2.0, &lv.nbr)?;
        let dm = be.act_backward(Act::Silu, &m, &ds2)?;
        let dn2 = be.modulate_backward(&be.reshape(&dm, &[n, 1, co])?, &scale)?;
        let dn2 = be.reshape(&dn2, &[n, co])?;
        let dc1 = be.layer_norm_backward(&c1, None, &dn2, 1e-6)?;
        let ds1 = be.subm_conv3_backward(&dc1, &self.conv1.0, &lv.nbr)?;
        let da1 = be.act_backward(Act::Silu, &a1, &ds1)?;
        let dx = be.layer_norm_backward(x, Some(&self.norm1.0), &da1, 1e-6)?;
        match &self.skip {
            Some((w, _)) => be.add(&dx, &be.linear_backward(dy, w)?),
            None => be.add(&dx, dy),
        }
    }
}

/// What [`SLatFlowModel::backward_input`] keeps from its forward pass.
struct SLatTape<B: Backend> {
    /// `levels[0]` = the input sites, `levels[i + 1]` = the coarse sites of `downs[i]`.
    levels: Vec<Level<B>>,
    downs: Vec<Pooling<B::Tensor>>,
    /// `SiLU(t_embedder(t))`, `[B, C]`.
    silu_temb: B::Tensor,
    /// Per ResBlock: its input after resampling and the level it runs at.
    res_in: Vec<B::Tensor>,
    res_level: Vec<usize>,
    /// Per output block: the widths of `h` and of the skip in its concatenated input.
    cat_split: Vec<(usize, usize)>,
    /// Per sample: the transformer tape and the prepared condition.
    tokens: Vec<(TokensTape<B>, PreparedCond<B>)>,
    /// The last ResBlock's output (the final layer norm's input).
    h_last: B::Tensor,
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
    t_mlp: [Wb<B>; 2],
    input_layer: Wb<B>,
    out_layer: Wb<B>,
    res: Vec<ResBlock<B>>,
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
        let pair = |p: &str| -> Result<Wb<B>> {
            Ok((
                load_tensor(be, &ck, &format!("{p}.weight"))?,
                load_tensor(be, &ck, &format!("{p}.bias"))?,
            ))
        };
        let mut res = Vec::new();
        for (p, ci, co, resample) in cfg.res_blocks() {
            res.push(ResBlock {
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
    fn t_embed(&self, be: &B, t: &[f32]) -> Result<B::Tensor> {
        let te = be.timestep_embedding(t, crate::models::flow::T_FREQ_DIM)?;
        let (w0, b0) = &self.t_mlp[0];
        let h = be.act(Act::Silu, &be.linear(&te, w0, Some(b0))?)?;
        let (w2, b2) = &self.t_mlp[1];
        be.linear(&h, w2, Some(b2))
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
        let (n, c) = (coords.len(), f.model_channels);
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
        let gv = be.upload(&[n, f.out_channels], grad_v)?;
        let dhn = be.linear_backward(&gv, &self.out_layer.0)?;
        let mut dh = be.layer_norm_backward(&tape.h_last, None, &dhn, 1e-5)?;
        let n_in = self.cfg.io_block_channels.len() * self.cfg.num_io_res_blocks;
        let mut dskips: Vec<Option<B::Tensor>> = vec![None; n_in];
        // output blocks, last first
        for k in (n_in..self.res.len()).rev() {
            let rb = &self.res[k];
            let lv = &tape.levels[tape.res_level[k]];
            let mut dcat = rb.backward(be, &tape.res_in[k], lv, &tape.silu_temb, &dh)?;
            if rb.resample == 1 {
                // this block runs at the fine level l; the coarse level l + 1 came from downs[l]
                dcat = be.sparse_pool(&dcat, &tape.downs[tape.res_level[k]], false)?;
            }
            let (hc, sc) = tape.cat_split[k - n_in];
            dskips[n_in - 1 - (k - n_in)] = Some(be.slice_last(&dcat, hc, sc)?);
            dh = be.slice_last(&dcat, 0, hc)?;
        }
        // the transformer, per sample
        let coarse = &tape.levels[tape.levels.len() - 1].coords;
        let mut parts = Vec::with_capacity(coarse.batch());
        for (b, r) in coarse.ranges.iter().enumerate() {
            let (tt, pc) = &tape.tokens[b];
            let d = be.reshape(&be.slice_batch(&dh, r.start, r.len())?, &[1, r.len(), c])?;
            let g = self.blocks.backward_tokens(be, tt, pc, &d)?;
            parts.push(be.reshape(&g, &[r.len(), c])?);
        }
        let mut dh = concat_rows(be, parts)?;
        // input blocks, last first: each output's gradient = the next part's + its skip's
        for k in (0..n_in).rev() {
            let rb = &self.res[k];
            if let Some(ds) = &dskips[k] {
                dh = be.add(&dh, ds)?;
            }
            let lv = &tape.levels[tape.res_level[k]];
            let mut dx = rb.backward(be, &tape.res_in[k], lv, &tape.silu_temb, &dh)?;
            if rb.resample == -1 {
                dx = be.sparse_unpool(&dx, &tape.downs[tape.res_level[k] - 1], true)?;
            }
            dh = dx;
        }
        be.download(&be.linear_backward(&dh, &self.input_layer.0)?)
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
        let silu_temb = be.act(Act::Silu, &self.t_embed(be, t)?)?;
        let xt = be.upload(&[n, f.in_channels], x)?;
        let mut h = be.linear(&xt, &self.input_layer.0, Some(&self.input_layer.1))?;
        // levels[0] = the input sites; levels[i + 1] = the coarse sites of downs[i]
        let mut levels: Vec<Level<B>> = vec![Level::new(be, coords.clone())?];
        let mut downs: Vec<Pooling<B::Tensor>> = Vec::new();
        let mut cur = 0usize;
        let mut skips: Vec<B::Tensor> = Vec::new();
        let (mut res_in, mut res_level, mut cat_split) = (Vec::new(), Vec::new(), Vec::new());
        let mut k = 0;
        while k < self.res.len() && self.is_input(k) {
            let rb = &self.res[k];
            let mut xin = h;
            if rb.resample == -1 {
                let ds = Downsample::new(&levels[cur].coords, 2)?;
                let pool = be.upload_pooling(&ds)?;
                xin = be.sparse_pool(&xin, &pool, true)?;
                levels.push(Level::new(be, ds.coarse)?);
                downs.push(pool);
                cur = levels.len() - 1;
            }
            h = rb.forward(be, &xin, &levels[cur], &silu_temb)?;
            if record {
                res_in.push(xin);
                res_level.push(cur);
            }
            skips.push(h.clone());
            k += 1;
        }
        // transformer on the coarse tokens, one sample at a time
        let coarse = levels[cur].coords.clone();
        let ape = be.upload(&[coarse.len(), c], &ape_rows(&coarse, c))?;
        h = be.add(&h, &ape)?;
        let per_cond = cond_shape[1] * cond_shape[2];
        let mut block_out: Vec<Option<Vec<f32>>> = vec![None; f.num_blocks];
        for &i in taps {
            block_out[i] = Some(vec![0f32; coarse.len() * c]);
        }
        let mut parts = Vec::with_capacity(batch);
        let mut tokens = Vec::new();
        for (b, r) in coarse.ranges.iter().enumerate() {
            let hb = be.reshape(&be.slice_batch(&h, r.start, r.len())?, &[1, r.len(), c])?;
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
            parts.push(be.reshape(&y, &[r.len(), c])?);
        }
        let mut h = concat_rows(be, parts)?;
        // output blocks on concat[h, skip], skips in reverse order
        while k < self.res.len() {
            let rb = &self.res[k];
            let skip = skips
                .pop()
                .ok_or_else(|| Error::invalid("slat flow: skip stack empty"))?;
            let (hc, sc) = (h.shape()[1], skip.shape()[1]);
            let mut cat = be.concat_last(&[&h, &skip])?;
            if rb.resample == 1 {
                cat = be.sparse_unpool(&cat, &downs[cur - 1], false)?;
                cur -= 1;
            }
            h = rb.forward(be, &cat, &levels[cur], &silu_temb)?;
            if record {
                res_in.push(cat);
                res_level.push(cur);
                cat_split.push((hc, sc));
            }
            k += 1;
        }
        let hn = be.layer_norm(&h, None, None, 1e-5)?;
        let v = be.download(&be.linear(&hn, &self.out_layer.0, Some(&self.out_layer.1))?)?;
        let tape = record.then(|| SLatTape {
            levels,
            downs,
            silu_temb,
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

/// The per-sample row blocks `[n_b, C]` stacked back into `[N, C]` (no copy for one sample).
fn concat_rows<B: Backend>(be: &B, mut parts: Vec<B::Tensor>) -> Result<B::Tensor> {
    if parts.len() == 1 {
        return parts
            .pop()
            .ok_or_else(|| Error::invalid("slat flow: no samples"));
    }
    be.concat_batch(&parts.iter().collect::<Vec<_>>())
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
