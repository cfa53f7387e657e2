//! The stage-1 flow DiTs: TRELLIS `SparseStructureFlowModel` and Amodal3R
//! `SparseStructureFlowModelMaskAsCondWeighted` (facts: `shared/reference/trellis-stage1.md` §1,
//! `amodal3r.md` §2), written once against [`Backend`].
//!
//! Forward, for `x [B, Cin, R, R, R]`, `t [B]` (already ×1000) and a condition:
//! ```text
//! h    = input_layer(tokens(x)) + pos_emb                 tokens: [B, R³, Cin], n = i·R² + j·R + k
//! temb = mlp.2(SiLU(mlp.0(timestep_embedding(t, 256))))
//! per block (adaLN chunks: shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp):
//!   h += gate_msa ⊙ to_out(attn(l2q(q), l2k(k), v))  with q,k,v = to_qkv(LN₁(h)·(1+scale_msa)+shift_msa)
//!   h += cross_to_out(attn(to_q(LN₂(h; w, b)), k_c, v_c, bias))      k_c|v_c = to_kv(cond)
//!   h += mask_to_out(attn(to_q(LN_mask(h)), k_o, v_o))               (Amodal3R only)
//!   h += gate_mlp ⊙ mlp.2(GELU_tanh(mlp.0(LN₃(h)·(1+scale_mlp)+shift_mlp)))
//! v    = untokens(out_layer(LN_final(h)))                LN₁,₃,mask: eps 1e-6 no affine; final: 1e-5
//! ```
//! Amodal3R's condition is `[B, 1374 + 1369 + 1369, C]`: image tokens, visibility ratios (channel 0
//! read, as the additive key bias ln(w + 1e-6), weight 1 for the 5 CLS/register keys) and
//! occlusion-ratio tokens (the context of the extra occlusion cross-attention).
//!
//! [`FlowModel::backward_input`] is the hand-written gradient w.r.t. `x` (t and the condition held
//! constant). It keeps only the block inputs from the forward pass and recomputes each block's
//! intermediates during backward, so memory stays bounded by one block.
//! [`FlowModel::backward_params`] (training) uses the same scheme and also returns dL/dθ for
//! every parameter under its checkpoint key (adaLN: per-sample token sums of dy and dy ⊙ x for
//! shift/scale/gate, q/k RMS gammas via `head_l2_norm_backward_gamma`, `to_kv` through the
//! attention's dk/dv) and dL/d(image-token condition) for the image encoder.

use crate::backend::{Act, Backend, TensorInfo};
use crate::models::{accumulate, ParamGrads};
use crate::weights::config::FlowConfig;
use crate::weights::Checkpoint;
use crate::{Error, Result};

/// Number of DINOv2 tokens (CLS + 4 registers + 37² patches) and of mask-ratio tokens in an
/// Amodal3R condition.
pub const AMODAL_IMAGE_TOKENS: usize = 1374;
pub const AMODAL_MASK_TOKENS: usize = 1369;
/// Keys of the image cross-attention that get weight 1 (CLS + 4 registers).
pub const AMODAL_UNWEIGHTED_KEYS: usize = AMODAL_IMAGE_TOKENS - AMODAL_MASK_TOKENS;
/// Timestep frequency-embedding size.
pub const T_FREQ_DIM: usize = 256;

pub(crate) struct Linear<B: Backend> {
    /// Checkpoint prefix (`blocks.0.self_attn.to_qkv`).
    name: String,
    w: B::Tensor,
    b: Option<B::Tensor>,
}

impl<B: Backend> Linear<B> {
    fn load(be: &B, ck: &Checkpoint, prefix: &str, bias: bool) -> Result<Self> {
        Ok(Linear {
            name: prefix.to_string(),
            w: load_tensor(be, ck, &format!("{prefix}.weight"))?,
            b: if bias {
                Some(load_tensor(be, ck, &format!("{prefix}.bias"))?)
            } else {
                None
            },
        })
    }
    fn fwd(&self, be: &B, x: &B::Tensor) -> Result<B::Tensor> {
        be.linear(x, &self.w, self.b.as_ref())
    }
    /// `act(x·Wᵀ + b)`, forward only ([`Backend::linear_act`]).
    fn fwd_act(&self, be: &B, x: &B::Tensor, act: Act) -> Result<B::Tensor> {
        be.linear_act(x, &self.w, self.b.as_ref(), act)
    }
    /// `x + gate ⊙ (h·Wᵀ + b)`, forward only ([`Backend::linear_gated_residual`]).
    fn fwd_gated(
        &self,
        be: &B,
        x: &B::Tensor,
        gate: &B::Tensor,
        h: &B::Tensor,
    ) -> Result<B::Tensor> {
        be.linear_gated_residual(x, gate, h, &self.w, self.b.as_ref())
    }
    fn bwd(&self, be: &B, dy: &B::Tensor) -> Result<B::Tensor> {
        be.linear_backward(dy, &self.w)
    }
    /// Add `<name>.weight` (and `.bias`) gradients of `y = x·Wᵀ + b` given dy.
    fn grad(&self, be: &B, dy: &B::Tensor, x: &B::Tensor, g: &mut ParamGrads<B>) -> Result<()> {
        let (dw, db) = be.linear_backward_weight(dy, x)?;
        accumulate(be, g, &format!("{}.weight", self.name), dw)?;
        if self.b.is_some() {
            accumulate(be, g, &format!("{}.bias", self.name), db)?;
        }
        Ok(())
    }
}

/// Upload one checkpoint tensor (f16 stays f16).
pub(crate) fn load_tensor<B: Backend>(be: &B, ck: &Checkpoint, key: &str) -> Result<B::Tensor> {
    let view = ck.get(key)?;
    let host = view.to_host();
    let t = be.upload_weight(view.shape, host.as_host_data())?;
    ck.release(key);
    Ok(t)
}

/// A cross-attention (`to_q`, `to_kv`, `to_out`, no q/k norm).
struct CrossAttn<B: Backend> {
    to_q: Linear<B>,
    to_kv: Linear<B>,
    to_out: Linear<B>,
}

impl<B: Backend> CrossAttn<B> {
    fn load(be: &B, ck: &Checkpoint, prefix: &str) -> Result<Self> {
        Ok(CrossAttn {
            to_q: Linear::load(be, ck, &format!("{prefix}.to_q"), true)?,
            to_kv: Linear::load(be, ck, &format!("{prefix}.to_kv"), true)?,
            to_out: Linear::load(be, ck, &format!("{prefix}.to_out"), true)?,
        })
    }
    /// `(k, v)` of a context `[B, M, Cc]`, each `[B, M, C]`.
    fn kv(&self, be: &B, ctx: &B::Tensor, c: usize) -> Result<(B::Tensor, B::Tensor)> {
        let kv = self.to_kv.fwd(be, ctx)?;
        Ok((be.slice_last(&kv, 0, c)?, be.slice_last(&kv, c, c)?))
    }
}

struct Block<B: Backend> {
    ada: Linear<B>,
    to_qkv: Linear<B>,
    q_gamma: Option<B::Tensor>,
    k_gamma: Option<B::Tensor>,
    sa_out: Linear<B>,
    norm2_w: B::Tensor,
    norm2_b: B::Tensor,
    cross: CrossAttn<B>,
    mask: Option<CrossAttn<B>>,
    mlp0: Linear<B>,
    mlp2: Linear<B>,
}

/// One block's constant cross-attention outputs under the zero condition: image `[C]` and
/// (Amodal3R) occlusion `[C]`.
type ConstantCross<B> = (<B as Backend>::Tensor, Option<<B as Backend>::Tensor>);

/// The condition as the blocks read it: per block the image (and occlusion) cross-attention keys
/// and values, and the visibility key bias. Built once per condition by
/// [`FlowModel::prepare_cond`] and reused for every sampling step.
///
/// Keys and values are cached per block when [`FlowModel::cache_cond_kv`] says so (they cost
/// 2·blocks·M·C floats: 540 MiB for Amodal3R L), else recomputed from the context at each use
/// (one `to_kv` linear per block and pass, ≈ 5% of a block's FLOPs). The all-zero negative
/// condition ([`FlowModel::zero_cond`]) holds neither: with identical keys and identical values
/// every query's softmax average is that value, so each cross-attention's output is the
/// constant `to_out(v(0))`, computed once (`constant`).
pub struct PreparedCond<B: Backend> {
    /// Per block: (k, v) of the image cross-attention, each `[B, M, C]` (empty: recompute).
    cross_kv: Vec<(B::Tensor, B::Tensor)>,
    /// Per block (Amodal3R): (k, v) of the occlusion cross-attention (empty: recompute).
    mask_kv: Vec<(B::Tensor, B::Tensor)>,
    /// Zero condition: per block the image cross-attention output `[C]` and (Amodal3R) the
    /// occlusion cross-attention output `[C]`, the same for every token.
    constant: Option<Vec<ConstantCross<B>>>,
    /// `[B, 1374]` = ln(w + 1e-6) (Amodal3R).
    key_bias: Option<B::Tensor>,
    /// The image-token context the `cross_attn.to_kv` layers read, `[B, M, Cc]` (M = N for
    /// TRELLIS, 1374 for Amodal3R), and the occlusion context `[B, 1369, Cc]` (Amodal3R).
    ctx: B::Tensor,
    occ_ctx: Option<B::Tensor>,
    pub batch: usize,
}

impl<B: Backend> PreparedCond<B> {
    /// Whether this is [`FlowModel::zero_cond`]'s constant zero condition.
    pub fn is_zero_constant(&self) -> bool {
        self.constant.is_some()
    }
}

/// What one block's forward keeps for its backward (recomputed from the block input).
struct BlockTape<B: Backend> {
    x0: B::Tensor,
    h1: B::Tensor,
    m1: B::Tensor,
    a: B::Tensor,
    /// log-sum-exp of the self-attention's scores where the backend keeps it
    /// ([`Backend::attention_lse`]); likewise `ca_lse` (image) and `mo_lse` (occlusion)
    a_lse: Option<B::Tensor>,
    o: B::Tensor,
    h2: B::Tensor,
    ca: B::Tensor,
    ca_lse: Option<B::Tensor>,
    h3: Option<B::Tensor>,
    mo: Option<B::Tensor>,
    mo_lse: Option<B::Tensor>,
    h4: B::Tensor,
    m4: B::Tensor,
    g: B::Tensor,
    f2: B::Tensor,
    q: B::Tensor,
    k: B::Tensor,
    qn: B::Tensor,
    kn: B::Tensor,
    v: B::Tensor,
    x1: B::Tensor,
    cq: B::Tensor,
    x2: B::Tensor,
    mq: Option<B::Tensor>,
    x3: B::Tensor,
    f1: B::Tensor,
}

/// adaLN modulation vectors of one block, each `[B, C]`.
struct Mods<B: Backend> {
    shift_msa: B::Tensor,
    scale_msa: B::Tensor,
    gate_msa: B::Tensor,
    shift_mlp: B::Tensor,
    scale_mlp: B::Tensor,
    gate_mlp: B::Tensor,
}

/// Output of [`FlowModel::forward`].
pub struct FlowOutput<B: Backend> {
    /// Predicted velocity `[B, Cout, R, R, R]`.
    pub v: B::Tensor,
    /// Hidden state after each block `[B, R³, C]` (only the blocks asked for in `taps`; `None`
    /// elsewhere).
    pub block_out: Vec<Option<B::Tensor>>,
    /// What [`FlowModel::backward_input`] needs (present when `record` was set).
    pub tape: Option<FlowTape<B>>,
}

/// Saved state of a forward pass: the block inputs, the final hidden state, the modulations.
pub struct FlowTape<B: Backend> {
    block_in: Vec<B::Tensor>,
    h_final: B::Tensor,
    mods: Vec<Mods<B>>,
    batch: usize,
    /// Input tokens `[B, N, Cin]`, the timesteps, `temb` and SiLU(`temb`) `[B, C]`.
    xt: B::Tensor,
    t: Vec<f32>,
    temb: B::Tensor,
    temb_act: B::Tensor,
}

/// What a parameter backward collects across blocks.
struct TrainAcc<'a, B: Backend> {
    grads: &'a mut ParamGrads<B>,
    temb_act: &'a B::Tensor,
    dctx: Option<B::Tensor>,
    dtemb_act: Option<B::Tensor>,
}

/// Output of [`FlowModel::backward_params`].
pub struct FlowGrads<B: Backend> {
    /// dL/dθ for every trainable parameter under its checkpoint key (all but the fixed
    /// `pos_emb` buffer), f32.
    pub params: ParamGrads<B>,
    /// dL/dx `[B, Cin, R, R, R]`.
    pub x: B::Tensor,
    /// dL/d(image-token context) `[B, M, Cc]`: the condition rows the image cross-attention
    /// reads (M = N for TRELLIS, the first 1374 rows for Amodal3R; the ratio rows are constants).
    pub cond: B::Tensor,
}

/// A loaded flow DiT.
pub struct FlowModel<B: Backend> {
    pub cfg: FlowConfig,
    t_mlp0: Linear<B>,
    t_mlp2: Linear<B>,
    /// The fixed position-embedding buffer (`None` when the blocks are loaded for another token
    /// layout: [`FlowModel::load_blocks`]).
    pos_emb: Option<B::Tensor>,
    input_layer: Linear<B>,
    out_layer: Linear<B>,
    blocks: Vec<Block<B>>,
    /// Whether [`prepare_cond`](Self::prepare_cond) caches the per-block cross-attention keys
    /// and values (default: when they take at most 256 MiB).
    pub cache_cond_kv: bool,
}

/// [`FlowModel::forward_tokens`]' result: the last block's output and the tapped outputs.
pub type TokensOut<B> = (<B as Backend>::Tensor, Vec<Option<<B as Backend>::Tensor>>);

/// What [`FlowModel::backward_tokens`] needs from a recorded token forward.
pub struct TokensTape<B: Backend> {
    block_in: Vec<B::Tensor>,
    mods: Vec<Mods<B>>,
}

/// What [`FlowModel::run_blocks`] hands back: the last block's output, the tapped outputs and,
/// when recording, the block inputs and modulations the backward needs.
struct BlockRun<B: Backend> {
    h: B::Tensor,
    block_out: Vec<Option<B::Tensor>>,
    block_in: Vec<B::Tensor>,
    mods: Vec<Mods<B>>,
    temb: B::Tensor,
    temb_act: B::Tensor,
}

/// Bytes of cached cross-attention keys + values below which they are cached by default.
pub const COND_KV_CACHE_BYTES: usize = 256 << 20;

impl<B: Backend> FlowModel<B> {
    /// Build the model from a checked checkpoint (layout already validated by
    /// [`Checkpoint::open`]).
    pub fn load(be: &B, ck: &Checkpoint) -> Result<Self> {
        let cfg = match &ck.config {
            crate::weights::config::ModelConfig::Flow(c) => c.clone(),
            _ => {
                return Err(Error::format(
                    &ck.json_path,
                    "not a flow model (expected SparseStructureFlowModel or \
                     SparseStructureFlowModelMaskAsCondWeighted)",
                ))
            }
        };
        Self::load_parts(be, ck, cfg, true)
    }

    /// The timestep embedder, the transformer blocks and `input_layer` / `out_layer` of a
    /// checkpoint whose other parts lay the tokens out differently (stage 2's SLat flow:
    /// [`crate::models::slat_flow`]), read under the same keys; `cfg` gives the blocks' widths,
    /// heads and condition layout (its resolution is not used). No `pos_emb` is read: only
    /// [`FlowModel::forward_tokens`] runs such a model.
    pub fn load_blocks(be: &B, ck: &Checkpoint, cfg: FlowConfig) -> Result<Self> {
        Self::load_parts(be, ck, cfg, false)
    }

    fn load_parts(be: &B, ck: &Checkpoint, cfg: FlowConfig, pos_emb: bool) -> Result<Self> {
        let mut blocks = Vec::with_capacity(cfg.num_blocks);
        for i in 0..cfg.num_blocks {
            let p = format!("blocks.{i}");
            let (q_gamma, k_gamma) = if cfg.qk_rms_norm {
                (
                    Some(load_tensor(
                        be,
                        ck,
                        &format!("{p}.self_attn.q_rms_norm.gamma"),
                    )?),
                    Some(load_tensor(
                        be,
                        ck,
                        &format!("{p}.self_attn.k_rms_norm.gamma"),
                    )?),
                )
            } else {
                (None, None)
            };
            blocks.push(Block {
                ada: Linear::load(be, ck, &format!("{p}.adaLN_modulation.1"), true)?,
                to_qkv: Linear::load(be, ck, &format!("{p}.self_attn.to_qkv"), true)?,
                q_gamma,
                k_gamma,
                sa_out: Linear::load(be, ck, &format!("{p}.self_attn.to_out"), true)?,
                norm2_w: load_tensor(be, ck, &format!("{p}.norm2.weight"))?,
                norm2_b: load_tensor(be, ck, &format!("{p}.norm2.bias"))?,
                cross: CrossAttn::load(be, ck, &format!("{p}.cross_attn"))?,
                mask: if cfg.amodal {
                    Some(CrossAttn::load(be, ck, &format!("{p}.cross_attn_mask"))?)
                } else {
                    None
                },
                mlp0: Linear::load(be, ck, &format!("{p}.mlp.mlp.0"), true)?,
                mlp2: Linear::load(be, ck, &format!("{p}.mlp.mlp.2"), true)?,
            });
        }
        Ok(FlowModel {
            t_mlp0: Linear::load(be, ck, "t_embedder.mlp.0", true)?,
            t_mlp2: Linear::load(be, ck, "t_embedder.mlp.2", true)?,
            pos_emb: if pos_emb {
                Some(load_tensor(be, ck, "pos_emb")?)
            } else {
                None
            },
            input_layer: Linear::load(be, ck, "input_layer", true)?,
            out_layer: Linear::load(be, ck, "out_layer", true)?,
            cache_cond_kv: {
                let keys = if cfg.amodal {
                    AMODAL_IMAGE_TOKENS + AMODAL_MASK_TOKENS
                } else {
                    1374
                };
                2 * blocks.len() * keys * cfg.model_channels * 4 <= COND_KV_CACHE_BYTES
            },
            blocks,
            cfg,
        })
    }

    /// Block `i`'s image cross-attention keys and values for `cond` (cached or recomputed).
    fn cross_kv(&self, be: &B, cond: &PreparedCond<B>, i: usize) -> Result<(B::Tensor, B::Tensor)> {
        match cond.cross_kv.get(i) {
            Some(kv) => Ok(kv.clone()),
            None => self.blocks[i]
                .cross
                .kv(be, &cond.ctx, self.cfg.model_channels),
        }
    }

    /// Block `i`'s occlusion cross-attention keys and values (Amodal3R).
    fn mask_kv(&self, be: &B, cond: &PreparedCond<B>, i: usize) -> Result<(B::Tensor, B::Tensor)> {
        if let Some(kv) = cond.mask_kv.get(i) {
            return Ok(kv.clone());
        }
        let (Some(ma), Some(occ)) = (&self.blocks[i].mask, &cond.occ_ctx) else {
            return Err(Error::invalid(
                "Amodal3R flow block without its occlusion condition",
            ));
        };
        ma.kv(be, occ, self.cfg.model_channels)
    }

    fn tokens(&self) -> usize {
        self.cfg.resolution.pow(3)
    }
    fn head_dim(&self) -> usize {
        self.cfg.model_channels / self.cfg.num_heads
    }

    /// Blocks whose outputs the feature energy reads: mid = ⌊B/2⌋ − 1 and final = B − 1.
    pub fn feature_blocks(&self) -> [usize; 2] {
        let b = self.cfg.num_blocks;
        [(b / 2).saturating_sub(1), b - 1]
    }

    /// The condition length the model expects (`None` = any length, TRELLIS).
    pub fn expected_cond_len(&self) -> Option<usize> {
        self.cfg
            .amodal
            .then_some(AMODAL_IMAGE_TOKENS + 2 * AMODAL_MASK_TOKENS)
    }

    /// Split and project a host-side condition `[B, N, Cc]` once: per-block cross-attention keys
    /// and values (and, for Amodal3R, the visibility key bias and occlusion keys/values).
    pub fn prepare_cond(&self, be: &B, cond: &[f32], shape: &[usize]) -> Result<PreparedCond<B>> {
        let cc = self.cfg.cond_channels;
        if shape.len() != 3 || shape[2] != cc {
            return Err(Error::shape(
                "flow condition",
                format!("cond has shape {shape:?}, expected [B, N, {cc}]"),
            ));
        }
        if cond.len() != shape.iter().product::<usize>() {
            return Err(Error::shape(
                "flow condition",
                format!("{} values for shape {shape:?}", cond.len()),
            ));
        }
        let (b, n) = (shape[0], shape[1]);
        if let Some(i) = cond.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(format!(
                "flow condition: value {} at batch {}, token {}, channel {} is not finite",
                cond[i],
                i / (n * cc),
                (i / cc) % n,
                i % cc
            )));
        }
        let c = self.cfg.model_channels;
        let mut cross_kv = Vec::new();
        let mut mask_kv = Vec::new();
        let mut key_bias = None;
        let ctx;
        let mut occ_ctx = None;
        if self.cfg.amodal {
            let want = AMODAL_IMAGE_TOKENS + 2 * AMODAL_MASK_TOKENS;
            if n != want {
                return Err(Error::shape(
                    "flow condition",
                    format!(
                        "Amodal3R condition has {n} tokens, expected {want} = {AMODAL_IMAGE_TOKENS} \
                         image + {AMODAL_MASK_TOKENS} visibility + {AMODAL_MASK_TOKENS} occlusion"
                    ),
                ));
            }
            let mut img = Vec::with_capacity(b * AMODAL_IMAGE_TOKENS * cc);
            let mut occ = Vec::with_capacity(b * AMODAL_MASK_TOKENS * cc);
            let mut bias = Vec::with_capacity(b * AMODAL_IMAGE_TOKENS);
            for bi in 0..b {
                let base = bi * n * cc;
                img.extend_from_slice(&cond[base..base + AMODAL_IMAGE_TOKENS * cc]);
                let occ0 = base + (AMODAL_IMAGE_TOKENS + AMODAL_MASK_TOKENS) * cc;
                occ.extend_from_slice(&cond[occ0..occ0 + AMODAL_MASK_TOKENS * cc]);
                for _ in 0..AMODAL_UNWEIGHTED_KEYS {
                    bias.push((1.0f32 + 1e-6).ln());
                }
                for j in 0..AMODAL_MASK_TOKENS {
                    let w = cond[base + (AMODAL_IMAGE_TOKENS + j) * cc];
                    // a ratio of mask pixels; ln(w + 1e-6) of a negative w would be NaN and
                    // poison every cross-attention silently
                    if !(0.0..=1.0).contains(&w) {
                        return Err(Error::invalid(format!(
                            "Amodal3R condition: visibility ratio {w} at batch {bi}, token {} \
                             (channel 0 of rows {AMODAL_IMAGE_TOKENS}..{}) is outside [0, 1]",
                            AMODAL_IMAGE_TOKENS + j,
                            AMODAL_IMAGE_TOKENS + AMODAL_MASK_TOKENS
                        )));
                    }
                    bias.push((w + 1e-6).ln());
                }
            }
            let img = be.upload(&[b, AMODAL_IMAGE_TOKENS, cc], &img)?;
            let occ = be.upload(&[b, AMODAL_MASK_TOKENS, cc], &occ)?;
            key_bias = Some(be.upload(&[b, AMODAL_IMAGE_TOKENS], &bias)?);
            for blk in &self.blocks {
                let m = blk
                    .mask
                    .as_ref()
                    .ok_or_else(|| Error::invalid("Amodal3R flow block without cross_attn_mask"))?;
                if self.cache_cond_kv {
                    cross_kv.push(blk.cross.kv(be, &img, c)?);
                    mask_kv.push(m.kv(be, &occ, c)?);
                }
            }
            ctx = img;
            occ_ctx = Some(occ);
        } else {
            let t = be.upload(shape, cond)?;
            if self.cache_cond_kv {
                for blk in &self.blocks {
                    cross_kv.push(blk.cross.kv(be, &t, c)?);
                }
            }
            ctx = t;
        }
        Ok(PreparedCond {
            cross_kv,
            mask_kv,
            constant: None,
            key_bias,
            ctx,
            occ_ctx,
            batch: b,
        })
    }

    /// The all-zero negative condition of the same batch (CFG's unconditional branch), with
    /// every cross-attention replaced by its constant output `to_out(v(0))` (see
    /// [`PreparedCond`]). Forward only: a backward through it is refused (its gradient w.r.t.
    /// x through the cross-attention is zero, and training uses [`prepare_cond`] on zeros).
    pub fn zero_cond(&self, be: &B, batch: usize) -> Result<PreparedCond<B>> {
        let cc = self.cfg.cond_channels;
        let c = self.cfg.model_channels;
        let zero = be.zeros(&[1, 1, cc])?;
        let mut constant = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            // keys all equal, values all equal: attention output = v(0) for every query
            let cross = blk.cross.to_out.fwd(be, &blk.cross.kv(be, &zero, c)?.1)?;
            let mask = match &blk.mask {
                Some(ma) => Some(be.reshape(&ma.to_out.fwd(be, &ma.kv(be, &zero, c)?.1)?, &[c])?),
                None => None,
            };
            constant.push((be.reshape(&cross, &[c])?, mask));
        }
        Ok(PreparedCond {
            cross_kv: Vec::new(),
            mask_kv: Vec::new(),
            constant: Some(constant),
            key_bias: None,
            ctx: zero.clone(),
            occ_ctx: self.cfg.amodal.then_some(zero),
            batch,
        })
    }

    fn mods(&self, be: &B, temb_act: &B::Tensor, blk: &Block<B>) -> Result<Mods<B>> {
        let c = self.cfg.model_channels;
        let m = blk.ada.fwd(be, temb_act)?;
        Ok(Mods {
            shift_msa: be.slice_last(&m, 0, c)?,
            scale_msa: be.slice_last(&m, c, c)?,
            gate_msa: be.slice_last(&m, 2 * c, c)?,
            shift_mlp: be.slice_last(&m, 3 * c, c)?,
            scale_mlp: be.slice_last(&m, 4 * c, c)?,
            gate_mlp: be.slice_last(&m, 5 * c, c)?,
        })
    }

    /// The MLP half of block `i`, forward only: `x3 + gate_mlp ⊙ mlp(modulate(LN(x3)))`.
    fn mlp_residual(&self, be: &B, i: usize, x3: &B::Tensor, m: &Mods<B>) -> Result<B::Tensor> {
        let blk = &self.blocks[i];
        let m4 = be.modulate(
            &be.layer_norm(x3, None, None, 1e-6)?,
            &m.shift_mlp,
            &m.scale_mlp,
        )?;
        let g = blk.mlp0.fwd_act(be, &m4, Act::GeluTanh)?;
        drop(m4);
        blk.mlp2.fwd_gated(be, x3, &m.gate_mlp, &g)
    }

    /// The cross-attentions of the zero condition: `x + to_out(v(0))` (+ the occlusion one).
    fn constant_cross(&self, be: &B, x1: &B::Tensor, cst: &ConstantCross<B>) -> Result<B::Tensor> {
        let (cross, mask) = cst;
        let x3 = be.add(x1, cross)?;
        match mask {
            Some(mk) => be.add(&x3, mk),
            None => Ok(x3),
        }
    }

    /// One block forward; with `keep`, returns what its backward needs. With `neg` (CFG
    /// batched, forward only), `x0` holds `cond.batch` conditional rows followed by the same
    /// number of rows for the zero condition `neg`: self-attention and MLP run on the whole
    /// batch, each half gets its own cross-attentions.
    #[allow(clippy::too_many_arguments)]
    fn block_fwd(
        &self,
        be: &B,
        i: usize,
        x0: &B::Tensor,
        m: &Mods<B>,
        cond: &PreparedCond<B>,
        neg: Option<&PreparedCond<B>>,
        keep: bool,
    ) -> Result<(B::Tensor, Option<BlockTape<B>>)> {
        let blk = &self.blocks[i];
        let c = self.cfg.model_channels;
        let heads = self.cfg.num_heads;
        let scale = 1.0 / (self.head_dim() as f32).sqrt();
        if (neg.is_some() || cond.constant.is_some()) && keep {
            return Err(Error::invalid(
                "flow forward: the constant zero condition cannot record a backward tape",
            ));
        }
        // Each part below runs in its own scope and hands on only its output (and, with
        // `keep`, what the tape needs), so a forward-only pass holds one part's intermediates at
        // a time, not the whole block's.
        // attention, keeping the log-sum-exp for the backward when recording
        let attend = |q: &B::Tensor, k: &B::Tensor, v: &B::Tensor, bias: Option<&B::Tensor>| {
            if keep {
                be.attention_lse(q, k, v, heads, bias, scale)
            } else {
                Ok((be.attention(q, k, v, heads, bias, scale)?, None))
            }
        };
        // self-attention
        let (x1_all, sa) = {
            let h1 = be.layer_norm(x0, None, None, 1e-6)?;
            let m1 = be.modulate(&h1, &m.shift_msa, &m.scale_msa)?;
            let qkv = blk.to_qkv.fwd(be, &m1)?;
            let q = be.slice_last(&qkv, 0, c)?;
            let k = be.slice_last(&qkv, c, c)?;
            let v = be.slice_last(&qkv, 2 * c, c)?;
            drop(qkv);
            let (qn, kn) = match (&blk.q_gamma, &blk.k_gamma) {
                (Some(gq), Some(gk)) => (be.head_l2_norm(&q, gq)?, be.head_l2_norm(&k, gk)?),
                _ => (q.clone(), k.clone()),
            };
            let (a, a_lse) = attend(&qn, &kn, &v, None)?;
            let o = blk.sa_out.fwd(be, &a)?;
            let x1 = be.gated_residual(x0, &m.gate_msa, &o)?;
            (x1, keep.then_some((h1, m1, a, a_lse, o, q, k, qn, kn, v)))
        };
        // CFG batched: the zero condition's half gets its constant cross-attention outputs
        let (x1, x3_neg) = match neg {
            Some(ng) => {
                let cst = ng.constant.as_ref().ok_or_else(|| {
                    Error::invalid("flow forward_cfg: the negative condition is not zero_cond")
                })?;
                let b = cond.batch;
                let x1u = be.slice_batch(&x1_all, b, b)?;
                (
                    be.slice_batch(&x1_all, 0, b)?,
                    Some(self.constant_cross(be, &x1u, &cst[i])?),
                )
            }
            None => (x1_all, None),
        };
        // image cross-attention (no modulation, no gate), then the occlusion cross-attention
        // (Amodal3R); the zero condition's are constants. `parts`: x2 and the tape's tensors.
        let (x3, parts) = match &cond.constant {
            Some(cst) => (self.constant_cross(be, &x1, &cst[i])?, None),
            None => {
                let (x2, ct) = {
                    let h2 = be.layer_norm(&x1, Some(&blk.norm2_w), Some(&blk.norm2_b), 1e-6)?;
                    let cq = blk.cross.to_q.fwd(be, &h2)?;
                    let (ck, cv) = self.cross_kv(be, cond, i)?;
                    let (ca, ca_lse) = attend(&cq, &ck, &cv, cond.key_bias.as_ref())?;
                    let x2 = be.add(&x1, &blk.cross.to_out.fwd(be, &ca)?)?;
                    (x2, keep.then_some((h2, cq, ca, ca_lse)))
                };
                let (x3, mt) = match &blk.mask {
                    Some(ma) => {
                        let h3 = be.layer_norm(&x2, None, None, 1e-6)?;
                        let mq = ma.to_q.fwd(be, &h3)?;
                        let (mk, mv) = self.mask_kv(be, cond, i)?;
                        let (mo, mo_lse) = attend(&mq, &mk, &mv, None)?;
                        let x3 = be.add(&x2, &ma.to_out.fwd(be, &mo)?)?;
                        (x3, keep.then_some((Some(mq), Some(h3), Some(mo), mo_lse)))
                    }
                    None => (x2.clone(), keep.then_some((None, None, None, None))),
                };
                (x3, Some((x2, ct, mt)))
            }
        };
        if !keep {
            // forward only: the MLP, on both halves when CFG is batched
            drop((x1, parts));
            let x3 = match &x3_neg {
                Some(u) => be.concat_batch(&[&x3, u])?,
                None => x3,
            };
            return Ok((self.mlp_residual(be, i, &x3, m)?, None));
        }
        // MLP, keeping its intermediates for the tape
        let h4 = be.layer_norm(&x3, None, None, 1e-6)?;
        let m4 = be.modulate(&h4, &m.shift_mlp, &m.scale_mlp)?;
        let f1 = blk.mlp0.fwd(be, &m4)?;
        let g = be.act(Act::GeluTanh, &f1)?;
        let f2 = blk.mlp2.fwd(be, &g)?;
        let x4 = be.gated_residual(&x3, &m.gate_mlp, &f2)?;
        // with `keep` every part recorded its tensors (a constant condition was refused above)
        let missing = || Error::invalid("flow forward: block tape parts missing");
        let (x2, ct, mt) = parts.ok_or_else(missing)?;
        let (h1, m1, a, a_lse, o, q, k, qn, kn, v) = sa.ok_or_else(missing)?;
        let (h2, cq, ca, ca_lse) = ct.ok_or_else(missing)?;
        let (mq, h3, mo, mo_lse) = mt.ok_or_else(missing)?;
        let tape = BlockTape {
            x0: x0.clone(),
            h1,
            m1,
            a,
            a_lse,
            o,
            h2,
            ca,
            ca_lse,
            h3,
            mo,
            mo_lse,
            h4,
            m4,
            g,
            f2,
            q,
            k,
            qn,
            kn,
            v,
            x1,
            cq,
            x2,
            mq,
            x3,
            f1,
        };
        Ok((x4, Some(tape)))
    }

    /// Gradient of one block w.r.t. its input, given the gradient on its output. With `acc`,
    /// also adds the block's parameter gradients, the gradient on the image context (`dctx`)
    /// and on the SiLU'd timestep embedding (`dtemb_act`, through adaLN).
    #[allow(clippy::too_many_arguments)]
    fn block_bwd(
        &self,
        be: &B,
        i: usize,
        tp: &BlockTape<B>,
        m: &Mods<B>,
        cond: &PreparedCond<B>,
        dx4: &B::Tensor,
        mut acc: Option<&mut TrainAcc<'_, B>>,
    ) -> Result<B::Tensor> {
        let blk = &self.blocks[i];
        let heads = self.cfg.num_heads;
        let scale = 1.0 / (self.head_dim() as f32).sqrt();
        let p = format!("blocks.{i}");
        // MLP
        let df2 = be.gate_backward(dx4, &m.gate_mlp)?;
        let dg = blk.mlp2.bwd(be, &df2)?;
        let df1 = be.act_backward(Act::GeluTanh, &tp.f1, &dg)?;
        let dm4 = blk.mlp0.bwd(be, &df1)?;
        let dh4 = be.modulate_backward(&dm4, &m.scale_mlp)?;
        let mut dmod_mlp = None;
        if let Some(a) = acc.as_deref_mut() {
            blk.mlp2.grad(be, &df2, &tp.g, a.grads)?;
            blk.mlp0.grad(be, &df1, &tp.m4, a.grads)?;
            let (_, dgate) = be.token_sums(&tp.f2, dx4)?;
            let (dshift, dscale) = be.token_sums(&tp.h4, &dm4)?;
            dmod_mlp = Some((dshift, dscale, dgate));
        }
        let mut dx = be.add(dx4, &be.layer_norm_backward(&tp.x3, None, &dh4, 1e-6)?)?;
        // occlusion cross-attention
        if let (Some(ma), Some(mq)) = (&blk.mask, &tp.mq) {
            let dmo = ma.to_out.bwd(be, &dx)?;
            let (mk, mv) = &self.mask_kv(be, cond, i)?;
            // the condition's keys and values need no gradient unless the parameters do
            let saved = tp.mo.as_ref().zip(tp.mo_lse.as_ref());
            let (dmq, dmkv) = if acc.is_some() {
                let (dq, dk, dv) =
                    be.attention_backward_saved(mq, mk, mv, heads, None, scale, &dmo, saved)?;
                (dq, Some((dk, dv)))
            } else {
                let dq = be.attention_backward_q(mq, mk, mv, heads, None, scale, &dmo, saved)?;
                (dq, None)
            };
            let dh3 = ma.to_q.bwd(be, &dmq)?;
            if let (Some(a), Some((dmk, dmv))) = (acc.as_deref_mut(), &dmkv) {
                let (Some(mo), Some(h3), Some(occ)) = (&tp.mo, &tp.h3, &cond.occ_ctx) else {
                    return Err(Error::invalid(
                        "flow backward: Amodal3R block without its occlusion tape",
                    ));
                };
                ma.to_out.grad(be, &dx, mo, a.grads)?;
                ma.to_q.grad(be, &dmq, h3, a.grads)?;
                let dkv = be.concat_last(&[dmk, dmv])?;
                ma.to_kv.grad(be, &dkv, occ, a.grads)?;
            }
            dx = be.add(&dx, &be.layer_norm_backward(&tp.x2, None, &dh3, 1e-6)?)?;
        }
        // image cross-attention
        let dca = blk.cross.to_out.bwd(be, &dx)?;
        let (ck, cv) = &self.cross_kv(be, cond, i)?;
        let bias = cond.key_bias.as_ref();
        let saved = tp.ca_lse.as_ref().map(|l| (&tp.ca, l));
        let (dcq, dckv) = if acc.is_some() {
            let (dq, dk, dv) =
                be.attention_backward_saved(&tp.cq, ck, cv, heads, bias, scale, &dca, saved)?;
            (dq, Some((dk, dv)))
        } else {
            let dq = be.attention_backward_q(&tp.cq, ck, cv, heads, bias, scale, &dca, saved)?;
            (dq, None)
        };
        let dh2 = blk.cross.to_q.bwd(be, &dcq)?;
        if let (Some(a), Some((dck, dcv))) = (acc.as_deref_mut(), &dckv) {
            blk.cross.to_out.grad(be, &dx, &tp.ca, a.grads)?;
            blk.cross.to_q.grad(be, &dcq, &tp.h2, a.grads)?;
            let dkv = be.concat_last(&[dck, dcv])?;
            blk.cross.to_kv.grad(be, &dkv, &cond.ctx, a.grads)?;
            let dctx = blk.cross.to_kv.bwd(be, &dkv)?;
            a.dctx = Some(match a.dctx.take() {
                Some(d) => be.add(&d, &dctx)?,
                None => dctx,
            });
            let (dw, db) = be.layer_norm_backward_weight(&tp.x1, &dh2, 1e-6)?;
            accumulate(be, a.grads, &format!("{p}.norm2.weight"), dw)?;
            accumulate(be, a.grads, &format!("{p}.norm2.bias"), db)?;
        }
        dx = be.add(
            &dx,
            &be.layer_norm_backward(&tp.x1, Some(&blk.norm2_w), &dh2, 1e-6)?,
        )?;
        // self-attention
        let do_ = be.gate_backward(&dx, &m.gate_msa)?;
        let da = blk.sa_out.bwd(be, &do_)?;
        let saved = tp.a_lse.as_ref().map(|l| (&tp.a, l));
        let (dqn, dkn, dv) =
            be.attention_backward_saved(&tp.qn, &tp.kn, &tp.v, heads, None, scale, &da, saved)?;
        let (dq, dk) = match (&blk.q_gamma, &blk.k_gamma) {
            (Some(gq), Some(gk)) => {
                if let Some(a) = acc.as_deref_mut() {
                    let dgq = be.head_l2_norm_backward_gamma(&tp.q, gq, &dqn)?;
                    let dgk = be.head_l2_norm_backward_gamma(&tp.k, gk, &dkn)?;
                    accumulate(be, a.grads, &format!("{p}.self_attn.q_rms_norm.gamma"), dgq)?;
                    accumulate(be, a.grads, &format!("{p}.self_attn.k_rms_norm.gamma"), dgk)?;
                }
                (
                    be.head_l2_norm_backward(&tp.q, gq, &dqn)?,
                    be.head_l2_norm_backward(&tp.k, gk, &dkn)?,
                )
            }
            _ => (dqn, dkn),
        };
        let dqkv = be.concat_last(&[&dq, &dk, &dv])?;
        let dm1 = blk.to_qkv.bwd(be, &dqkv)?;
        let dh1 = be.modulate_backward(&dm1, &m.scale_msa)?;
        if let Some(a) = acc {
            blk.sa_out.grad(be, &do_, &tp.a, a.grads)?;
            blk.to_qkv.grad(be, &dqkv, &tp.m1, a.grads)?;
            let (_, dgate_msa) = be.token_sums(&tp.o, &dx)?;
            let (dshift_msa, dscale_msa) = be.token_sums(&tp.h1, &dm1)?;
            let (dshift_mlp, dscale_mlp, dgate_mlp) =
                dmod_mlp.ok_or_else(|| Error::invalid("flow backward: missing MLP gradients"))?;
            let dmods = be.concat_last(&[
                &dshift_msa,
                &dscale_msa,
                &dgate_msa,
                &dshift_mlp,
                &dscale_mlp,
                &dgate_mlp,
            ])?;
            blk.ada.grad(be, &dmods, a.temb_act, a.grads)?;
            let dt = blk.ada.bwd(be, &dmods)?;
            a.dtemb_act = Some(match a.dtemb_act.take() {
                Some(d) => be.add(&d, &dt)?,
                None => dt,
            });
        }
        be.add(&dx, &be.layer_norm_backward(&tp.x0, None, &dh1, 1e-6)?)
    }

    /// Forward pass. `x [B, Cin, R, R, R]`, `t` the B timesteps (×1000), `cond` prepared by
    /// [`FlowModel::prepare_cond`]. `taps[i]` asks for the output of block i; `record` keeps what
    /// [`FlowModel::backward_input`] needs.
    pub fn forward(
        &self,
        be: &B,
        x: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        taps: &[usize],
        record: bool,
    ) -> Result<FlowOutput<B>> {
        self.forward_impl(be, x, t, cond, None, taps, record)
    }

    /// Both CFG branches in one batched forward pass (no tape): `x [B, ...]` runs once with
    /// `cond` and once with the zero condition `neg` (from [`zero_cond`](Self::zero_cond)) as
    /// one batch of 2B, sharing every self-attention, MLP and adaLN dispatch; each half gets its
    /// own cross-attentions. Returns the conditional output (velocity and `taps`, batch B) and
    /// the unconditional velocity. Same values as two [`forward`](Self::forward) calls.
    pub fn forward_cfg(
        &self,
        be: &B,
        x: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        neg: &PreparedCond<B>,
        taps: &[usize],
    ) -> Result<(FlowOutput<B>, B::Tensor)> {
        let b = x.shape().first().copied().unwrap_or(0);
        if neg.batch != cond.batch || !neg.is_zero_constant() || cond.is_zero_constant() {
            return Err(Error::invalid(
                "flow forward_cfg: needs a prepared condition and the zero condition of its batch",
            ));
        }
        let xx = be.concat_batch(&[x, x])?;
        let tt: Vec<f32> = t.iter().chain(t).copied().collect();
        let out = self.forward_impl(be, &xx, &tt, cond, Some(neg), taps, false)?;
        let vc = be.slice_batch(&out.v, 0, b)?;
        let vu = be.slice_batch(&out.v, b, b)?;
        let block_out = out
            .block_out
            .iter()
            .map(|o| o.as_ref().map(|h| be.slice_batch(h, 0, b)).transpose())
            .collect::<Result<Vec<_>>>()?;
        Ok((
            FlowOutput {
                v: vc,
                block_out,
                tape: None,
            },
            vu,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_impl(
        &self,
        be: &B,
        x: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        neg: Option<&PreparedCond<B>>,
        taps: &[usize],
        record: bool,
    ) -> Result<FlowOutput<B>> {
        let r = self.cfg.resolution;
        let n = self.tokens();
        let cin = self.cfg.in_channels;
        let s = x.shape();
        if s.len() != 5 || s[1] != cin || s[2] != r || s[3] != r || s[4] != r {
            return Err(Error::shape(
                "flow forward",
                format!("x has shape {s:?}, expected [B, {cin}, {r}, {r}, {r}]"),
            ));
        }
        let b = s[0];
        if t.len() != b {
            return Err(Error::shape(
                "flow forward",
                format!("t has {} values for batch {b}", t.len()),
            ));
        }
        let cond_rows = cond.batch * if neg.is_some() { 2 } else { 1 };
        if cond_rows != b {
            return Err(Error::shape(
                "flow forward",
                format!("condition batch {cond_rows} for x batch {b}"),
            ));
        }
        if let Some(&bad) = taps.iter().find(|&&i| i >= self.cfg.num_blocks) {
            return Err(Error::invalid(format!(
                "tap block {bad} out of range (model has {} blocks)",
                self.cfg.num_blocks
            )));
        }
        let xt = be.transpose_last2(&be.reshape(x, &[b, cin, n])?)?;
        let pos_emb = self.pos_emb.as_ref().ok_or_else(|| {
            Error::invalid("flow forward: these blocks were loaded without a position embedding")
        })?;
        let h = be.add(&self.input_layer.fwd(be, &xt)?, pos_emb)?;
        let run = self.run_blocks(be, h, t, cond, neg, taps, record)?;
        let v = self.head(be, &run.h, b)?;
        let tape = record.then(|| FlowTape {
            block_in: run.block_in,
            h_final: run.h,
            mods: run.mods,
            batch: b,
            xt,
            t: t.to_vec(),
            temb: run.temb,
            temb_act: run.temb_act,
        });
        Ok(FlowOutput {
            v,
            block_out: run.block_out,
            tape,
        })
    }

    /// The transformer part alone, forward only: `h [B, N, model_channels]` (embedded tokens of
    /// any count N) through every block with timesteps `t` (×1000) and `cond`; returns the last
    /// block's output and the `taps` outputs. Stage 2's SLat flow runs its sparse token sets
    /// through this, one sample at a time.
    pub fn forward_tokens(
        &self,
        be: &B,
        h: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        taps: &[usize],
    ) -> Result<TokensOut<B>> {
        self.check_tokens(h, t, cond, taps)?;
        let run = self.run_blocks(be, h.clone(), t, cond, None, taps, false)?;
        Ok((run.h, run.block_out))
    }

    /// The shape checks of the token entry points.
    fn check_tokens(
        &self,
        h: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        taps: &[usize],
    ) -> Result<()> {
        let s = h.shape();
        let c = self.cfg.model_channels;
        if s.len() != 3 || s[2] != c || s[0] != t.len() || s[0] != cond.batch {
            return Err(Error::shape(
                "flow forward_tokens",
                format!(
                    "h has shape {s:?}, expected [B, N, {c}] with B = {} timesteps = condition batch {}",
                    t.len(),
                    cond.batch
                ),
            ));
        }
        if let Some(&bad) = taps.iter().find(|&&i| i >= self.cfg.num_blocks) {
            return Err(Error::invalid(format!(
                "tap block {bad} out of range (model has {} blocks)",
                self.cfg.num_blocks
            )));
        }
        Ok(())
    }

    /// [`FlowModel::forward_tokens`] keeping what [`FlowModel::backward_tokens`] needs (each
    /// block's input and modulations; the block intermediates are recomputed in the backward).
    pub fn forward_tokens_recorded(
        &self,
        be: &B,
        h: &B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
    ) -> Result<(B::Tensor, TokensTape<B>)> {
        self.check_tokens(h, t, cond, &[])?;
        let run = self.run_blocks(be, h.clone(), t, cond, None, &[], true)?;
        Ok((
            run.h,
            TokensTape {
                block_in: run.block_in,
                mods: run.mods,
            },
        ))
    }

    /// Gradient w.r.t. the tokens `h` of [`FlowModel::forward_tokens_recorded`] given the
    /// gradient `dh` on the last block's output (t and the condition held constant).
    pub fn backward_tokens(
        &self,
        be: &B,
        tape: &TokensTape<B>,
        cond: &PreparedCond<B>,
        dh: &B::Tensor,
    ) -> Result<B::Tensor> {
        let mut d = dh.clone();
        for i in (0..self.cfg.num_blocks).rev() {
            let (_, tp) =
                self.block_fwd(be, i, &tape.block_in[i], &tape.mods[i], cond, None, true)?;
            let tp = tp.ok_or_else(|| Error::invalid("flow backward: block kept no tape"))?;
            d = self.block_bwd(be, i, &tp, &tape.mods[i], cond, &d, None)?;
        }
        Ok(d)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_blocks(
        &self,
        be: &B,
        mut h: B::Tensor,
        t: &[f32],
        cond: &PreparedCond<B>,
        neg: Option<&PreparedCond<B>>,
        taps: &[usize],
        record: bool,
    ) -> Result<BlockRun<B>> {
        let temb = self.t_embed(be, t)?;
        let temb_act = be.act(Act::Silu, &temb)?;
        let mut block_out = vec![None; self.cfg.num_blocks];
        let mut block_in = Vec::new();
        let mut mods = Vec::new();
        for (i, out) in block_out.iter_mut().enumerate() {
            let m = self.mods(be, &temb_act, &self.blocks[i])?;
            if record {
                block_in.push(h.clone());
            }
            let (h_next, _) = self.block_fwd(be, i, &h, &m, cond, neg, false)?;
            h = h_next;
            if taps.contains(&i) {
                *out = Some(h.clone());
            }
            if record {
                mods.push(m);
            }
        }
        Ok(BlockRun {
            h,
            block_out,
            block_in,
            mods,
            temb,
            temb_act,
        })
    }

    fn t_embed(&self, be: &B, t: &[f32]) -> Result<B::Tensor> {
        let f = be.timestep_embedding(t, T_FREQ_DIM)?;
        let h = self.t_mlp0.fwd_act(be, &f, Act::Silu)?;
        self.t_mlp2.fwd(be, &h)
    }

    fn head(&self, be: &B, h: &B::Tensor, b: usize) -> Result<B::Tensor> {
        let r = self.cfg.resolution;
        let cout = self.cfg.out_channels;
        let y = self
            .out_layer
            .fwd(be, &be.layer_norm(h, None, None, 1e-5)?)?;
        let y = be.transpose_last2(&y)?;
        be.reshape(&y, &[b, cout, r, r, r])
    }

    /// Hand-written gradient of `L` with `dL/dv = grad_v` `[B, Cout, R, R, R]` w.r.t. every
    /// parameter, the input `x` and the image-token context (see [`FlowGrads`]); t is constant.
    /// Same recomputation scheme as [`FlowModel::backward_input`].
    pub fn backward_params(
        &self,
        be: &B,
        tape: &FlowTape<B>,
        cond: &PreparedCond<B>,
        grad_v: &B::Tensor,
    ) -> Result<FlowGrads<B>> {
        let r = self.cfg.resolution;
        let n = self.tokens();
        let b = tape.batch;
        let cout = self.cfg.out_channels;
        let cin = self.cfg.in_channels;
        if grad_v.shape() != [b, cout, r, r, r] {
            return Err(Error::shape(
                "flow backward_params",
                format!(
                    "gradient on v has shape {:?}, expected [{b}, {cout}, {r}, {r}, {r}]",
                    grad_v.shape()
                ),
            ));
        }
        let mut grads = ParamGrads::<B>::new();
        // head
        let gt = be.transpose_last2(&be.reshape(grad_v, &[b, cout, n])?)?;
        let hn = be.layer_norm(&tape.h_final, None, None, 1e-5)?;
        self.out_layer.grad(be, &gt, &hn, &mut grads)?;
        let d = self.out_layer.bwd(be, &gt)?;
        let mut dh = be.layer_norm_backward(&tape.h_final, None, &d, 1e-5)?;
        let mut acc = TrainAcc {
            grads: &mut grads,
            temb_act: &tape.temb_act,
            dctx: None,
            dtemb_act: None,
        };
        for i in (0..self.cfg.num_blocks).rev() {
            let (_, tp) =
                self.block_fwd(be, i, &tape.block_in[i], &tape.mods[i], cond, None, true)?;
            let tp = tp.ok_or_else(|| Error::invalid("flow backward: block tape missing"))?;
            dh = self.block_bwd(be, i, &tp, &tape.mods[i], cond, &dh, Some(&mut acc))?;
        }
        let (dctx, dtemb_act) = (acc.dctx.take(), acc.dtemb_act.take());
        // input layer (pos_emb is a fixed buffer)
        self.input_layer.grad(be, &dh, &tape.xt, &mut grads)?;
        let dxt = self.input_layer.bwd(be, &dh)?;
        let dx = be.reshape(&be.transpose_last2(&dxt)?, &[b, cin, r, r, r])?;
        // timestep embedder
        if let Some(dta) = dtemb_act {
            let dtemb = be.act_backward(Act::Silu, &tape.temb, &dta)?;
            let f = be.timestep_embedding(&tape.t, T_FREQ_DIM)?;
            let h0 = self.t_mlp0.fwd(be, &f)?;
            let h0a = be.act(Act::Silu, &h0)?;
            self.t_mlp2.grad(be, &dtemb, &h0a, &mut grads)?;
            let dh0a = self.t_mlp2.bwd(be, &dtemb)?;
            let dh0 = be.act_backward(Act::Silu, &h0, &dh0a)?;
            self.t_mlp0.grad(be, &dh0, &f, &mut grads)?;
        }
        let cond_grad = match dctx {
            Some(d) => d,
            None => be.zeros(cond.ctx.shape())?,
        };
        Ok(FlowGrads {
            params: grads,
            x: dx,
            cond: cond_grad,
        })
    }

    /// Hand-written gradient w.r.t. `x` of `Σ ⟨grad_v, v⟩ + Σ_i ⟨grad_block[i], block_out[i]⟩`
    /// (t and the condition constant). `grad_v` is `[B, Cout, R, R, R]`; each block gradient
    /// `[B, R³, C]`. Returns `[B, Cin, R, R, R]`.
    pub fn backward_input(
        &self,
        be: &B,
        tape: &FlowTape<B>,
        cond: &PreparedCond<B>,
        grad_v: Option<&B::Tensor>,
        grad_blocks: &[(usize, B::Tensor)],
    ) -> Result<B::Tensor> {
        let r = self.cfg.resolution;
        let n = self.tokens();
        let c = self.cfg.model_channels;
        let b = tape.batch;
        let nb = self.cfg.num_blocks;
        for (i, g) in grad_blocks {
            if *i >= nb || g.shape() != [b, n, c] {
                return Err(Error::shape(
                    "flow backward",
                    format!(
                        "gradient on block {i} has shape {:?}, expected [{b}, {n}, {c}] for one of \
                         {nb} blocks",
                        g.shape()
                    ),
                ));
            }
        }
        // gradient on the final hidden state
        let mut dh: Option<B::Tensor> = None;
        if let Some(gv) = grad_v {
            let cout = self.cfg.out_channels;
            if gv.shape() != [b, cout, r, r, r] {
                return Err(Error::shape(
                    "flow backward",
                    format!(
                        "gradient on v has shape {:?}, expected [{b}, {cout}, {r}, {r}, {r}]",
                        gv.shape()
                    ),
                ));
            }
            let gt = be.transpose_last2(&be.reshape(gv, &[b, cout, n])?)?;
            let d = self.out_layer.bwd(be, &gt)?;
            dh = Some(be.layer_norm_backward(&tape.h_final, None, &d, 1e-5)?);
        }
        let acc = |be: &B, dh: Option<B::Tensor>, g: &B::Tensor| -> Result<B::Tensor> {
            match dh {
                Some(d) => be.add(&d, g),
                None => Ok(g.clone()),
            }
        };
        for i in (0..nb).rev() {
            for (j, g) in grad_blocks {
                if *j == i {
                    dh = Some(acc(be, dh.take(), g)?);
                }
            }
            let Some(d) = dh.take() else { continue };
            let (_, tp) =
                self.block_fwd(be, i, &tape.block_in[i], &tape.mods[i], cond, None, true)?;
            let tp = tp.expect("kept");
            dh = Some(self.block_bwd(be, i, &tp, &tape.mods[i], cond, &d, None)?);
        }
        let cin = self.cfg.in_channels;
        let d = match dh {
            Some(d) => d,
            None => return be.zeros(&[b, cin, r, r, r]),
        };
        let dxt = self.input_layer.bwd(be, &d)?;
        let dx = be.transpose_last2(&dxt)?;
        be.reshape(&dx, &[b, cin, r, r, r])
    }
}
