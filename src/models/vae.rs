//! The sparse-structure VAE: `SparseStructureEncoder` (`[B, 1, 64³]` occupancy → mean, logvar
//! `[B, 8, 16³]`) and `SparseStructureDecoder` (`[B, 8, 16³]` → `[B, 1, 64³]` logits), facts in
//! `shared/reference/trellis-stage1.md` §3, written once against [`Backend`].
//!
//! ```text
//! ResBlock3d(C):  y = x + conv2(SiLU(CLN₂(conv1(SiLU(CLN₁(x))))))      conv k3 p1, CLN eps 1e-5 affine
//! Down (enc):     conv k2 s2, C_in → C_out
//! Up (dec):       pixel_shuffle3d(conv k3 p1, C_in → 8·C_out)
//! encoder:  input_layer → per level [res × n, down] (no down after the last) → middle × m
//!           → out_layer (CLN, SiLU, conv → 2·latent) ; mean = channels 0..L, logvar = L..2L
//! decoder:  input_layer → middle × m → per level [res × n, up] (no up after the last)
//!           → out_layer (CLN, SiLU, conv → out)
//! ```
//! [`Decoder::backward_input`] is the hand-written gradient w.r.t. z; it keeps each stage's input
//! and recomputes inside a residual block during backward. [`Decoder::backward_params`] and
//! [`Encoder::backward_params`] also return dL/dθ for every parameter under its checkpoint key
//! (conv: `conv3d_backward_weight`, channel LayerNorm: `channel_layer_norm_backward_weight`).

use crate::backend::{Act, Backend, Conv3dKind, TensorInfo};
use crate::models::flow::load_tensor;
use crate::models::{accumulate, ParamGrads};
use crate::weights::config::{ModelConfig, VaeConfig};
use crate::weights::Checkpoint;
use crate::{Error, Result};

const CLN_EPS: f32 = 1e-5;

struct Conv<B: Backend> {
    name: String,
    w: B::Tensor,
    b: B::Tensor,
}

/// Add `<name>.weight` / `<name>.bias` gradients.
fn add_wb<B: Backend>(
    be: &B,
    g: &mut ParamGrads<B>,
    name: &str,
    (dw, db): (B::Tensor, B::Tensor),
) -> Result<()> {
    accumulate(be, g, &format!("{name}.weight"), dw)?;
    accumulate(be, g, &format!("{name}.bias"), db)
}

impl<B: Backend> Conv<B> {
    /// Weight gradients of this conv given its input `x` and output gradient `dy`.
    fn grad(
        &self,
        be: &B,
        kind: Conv3dKind,
        dy: &B::Tensor,
        x: &B::Tensor,
        g: &mut ParamGrads<B>,
    ) -> Result<()> {
        add_wb(be, g, &self.name, be.conv3d_backward_weight(kind, dy, x)?)
    }

    fn load(be: &B, ck: &Checkpoint, prefix: &str) -> Result<Self> {
        Ok(Conv {
            name: prefix.to_string(),
            w: load_tensor(be, ck, &format!("{prefix}.weight"))?,
            b: load_tensor(be, ck, &format!("{prefix}.bias"))?,
        })
    }
}

struct Norm<B: Backend> {
    name: String,
    w: B::Tensor,
    b: B::Tensor,
}

impl<B: Backend> Norm<B> {
    /// Affine gradients of a channel LayerNorm given its input and output gradient.
    fn grad(&self, be: &B, x: &B::Tensor, dy: &B::Tensor, g: &mut ParamGrads<B>) -> Result<()> {
        add_wb(
            be,
            g,
            &self.name,
            be.channel_layer_norm_backward_weight(x, dy, CLN_EPS)?,
        )
    }

    /// `SiLU(norm(x))`, forward only ([`Backend::channel_layer_norm_act`]).
    fn silu(&self, be: &B, x: &B::Tensor) -> Result<B::Tensor> {
        be.channel_layer_norm_act(x, &self.w, &self.b, CLN_EPS, Act::Silu)
    }

    fn load(be: &B, ck: &Checkpoint, prefix: &str) -> Result<Self> {
        Ok(Norm {
            name: prefix.to_string(),
            w: load_tensor(be, ck, &format!("{prefix}.weight"))?,
            b: load_tensor(be, ck, &format!("{prefix}.bias"))?,
        })
    }
}

struct ResBlock<B: Backend> {
    norm1: Norm<B>,
    conv1: Conv<B>,
    norm2: Norm<B>,
    conv2: Conv<B>,
}

impl<B: Backend> ResBlock<B> {
    fn load(be: &B, ck: &Checkpoint, p: &str) -> Result<Self> {
        Ok(ResBlock {
            norm1: Norm::load(be, ck, &format!("{p}.norm1"))?,
            conv1: Conv::load(be, ck, &format!("{p}.conv1"))?,
            norm2: Norm::load(be, ck, &format!("{p}.norm2"))?,
            conv2: Conv::load(be, ck, &format!("{p}.conv2"))?,
        })
    }

    /// Forward; returns `(y, [a1, c1, a2])` when `keep` (a = CLN output, c = conv1 output).
    fn fwd(&self, be: &B, x: &B::Tensor, keep: bool) -> Result<(B::Tensor, Vec<B::Tensor>)> {
        if !keep {
            // forward only: SiLU fused into each norm (no normalised volume kept)
            let s1 = self.norm1.silu(be, x)?;
            let c1 = be.conv3d(Conv3dKind::K3P1, &s1, &self.conv1.w, Some(&self.conv1.b))?;
            drop(s1);
            let s2 = self.norm2.silu(be, &c1)?;
            drop(c1);
            let c2 = be.conv3d(Conv3dKind::K3P1, &s2, &self.conv2.w, Some(&self.conv2.b))?;
            return Ok((be.add(&c2, x)?, vec![]));
        }
        let a1 = be.channel_layer_norm(x, &self.norm1.w, &self.norm1.b, CLN_EPS)?;
        let c1 = be.conv3d(
            Conv3dKind::K3P1,
            &be.act(Act::Silu, &a1)?,
            &self.conv1.w,
            Some(&self.conv1.b),
        )?;
        let a2 = be.channel_layer_norm(&c1, &self.norm2.w, &self.norm2.b, CLN_EPS)?;
        let c2 = be.conv3d(
            Conv3dKind::K3P1,
            &be.act(Act::Silu, &a2)?,
            &self.conv2.w,
            Some(&self.conv2.b),
        )?;
        let y = be.add(&c2, x)?;
        Ok((y, vec![a1, c1, a2]))
    }

    fn bwd(
        &self,
        be: &B,
        x: &B::Tensor,
        dy: &B::Tensor,
        grads: Option<&mut ParamGrads<B>>,
    ) -> Result<B::Tensor> {
        let (_, kept) = self.fwd(be, x, true)?;
        let (a1, c1, a2) = (&kept[0], &kept[1], &kept[2]);
        let ds2 = be.conv3d_backward(Conv3dKind::K3P1, dy, &self.conv2.w, a2.shape())?;
        let da2 = be.act_backward(Act::Silu, a2, &ds2)?;
        let dc1 = be.channel_layer_norm_backward(c1, &self.norm2.w, &da2, CLN_EPS)?;
        let ds1 = be.conv3d_backward(Conv3dKind::K3P1, &dc1, &self.conv1.w, a1.shape())?;
        let da1 = be.act_backward(Act::Silu, a1, &ds1)?;
        if let Some(g) = grads {
            let s2 = be.act(Act::Silu, a2)?;
            self.conv2.grad(be, Conv3dKind::K3P1, dy, &s2, g)?;
            self.norm2.grad(be, c1, &da2, g)?;
            let s1 = be.act(Act::Silu, a1)?;
            self.conv1.grad(be, Conv3dKind::K3P1, &dc1, &s1, g)?;
            self.norm1.grad(be, x, &da1, g)?;
        }
        let dx = be.channel_layer_norm_backward(x, &self.norm1.w, &da1, CLN_EPS)?;
        be.add(dy, &dx)
    }
}

enum Stage<B: Backend> {
    Res(ResBlock<B>),
    /// conv k3 p1 to 8·C then pixel shuffle.
    Up(Conv<B>),
    /// conv k2 s2.
    Down(Conv<B>),
}

impl<B: Backend> Stage<B> {
    fn fwd(&self, be: &B, x: &B::Tensor) -> Result<B::Tensor> {
        match self {
            Stage::Res(r) => Ok(r.fwd(be, x, false)?.0),
            Stage::Up(c) => {
                be.pixel_shuffle3d(&be.conv3d(Conv3dKind::K3P1, x, &c.w, Some(&c.b))?)
            }
            Stage::Down(c) => be.conv3d(Conv3dKind::K2S2, x, &c.w, Some(&c.b)),
        }
    }
    fn bwd(
        &self,
        be: &B,
        x: &B::Tensor,
        dy: &B::Tensor,
        grads: Option<&mut ParamGrads<B>>,
    ) -> Result<B::Tensor> {
        match self {
            Stage::Res(r) => r.bwd(be, x, dy, grads),
            Stage::Up(c) => {
                let dc = be.pixel_unshuffle3d(dy)?;
                if let Some(g) = grads {
                    c.grad(be, Conv3dKind::K3P1, &dc, x, g)?;
                }
                be.conv3d_backward(Conv3dKind::K3P1, &dc, &c.w, x.shape())
            }
            Stage::Down(c) => {
                if let Some(g) = grads {
                    c.grad(be, Conv3dKind::K2S2, dy, x, g)?;
                }
                be.conv3d_backward(Conv3dKind::K2S2, dy, &c.w, x.shape())
            }
        }
    }
}

/// Shared body of encoder and decoder: input conv, stages, output head.
struct ConvNet<B: Backend> {
    input_layer: Conv<B>,
    stages: Vec<Stage<B>>,
    out_norm: Norm<B>,
    out_conv: Conv<B>,
    in_channels: usize,
}

impl<B: Backend> ConvNet<B> {
    fn forward(&self, be: &B, x: &B::Tensor, keep: bool) -> Result<(B::Tensor, Vec<B::Tensor>)> {
        let mut kept = Vec::new();
        let mut h = be.conv3d(
            Conv3dKind::K3P1,
            x,
            &self.input_layer.w,
            Some(&self.input_layer.b),
        )?;
        for s in &self.stages {
            if keep {
                kept.push(h.clone());
            }
            h = s.fwd(be, &h)?;
        }
        if keep {
            kept.push(h.clone());
        }
        let conv = |s: &B::Tensor| {
            be.conv3d(
                Conv3dKind::K3P1,
                s,
                &self.out_conv.w,
                Some(&self.out_conv.b),
            )
        };
        if !keep {
            return Ok((conv(&self.out_norm.silu(be, &h)?)?, kept));
        }
        let a = be.channel_layer_norm(&h, &self.out_norm.w, &self.out_norm.b, CLN_EPS)?;
        let y = conv(&be.act(Act::Silu, &a)?)?;
        kept.push(a);
        Ok((y, kept))
    }

    /// Gradient w.r.t. the input of `⟨dy, net(x)⟩` (and, with `grads`, every parameter's).
    fn backward(
        &self,
        be: &B,
        x: &B::Tensor,
        dy: &B::Tensor,
        what: &str,
        mut grads: Option<&mut ParamGrads<B>>,
    ) -> Result<B::Tensor> {
        let (y, kept) = self.forward(be, x, true)?;
        if dy.shape() != y.shape() {
            return Err(Error::shape(
                what,
                format!(
                    "gradient on the output has shape {:?}, expected {:?}",
                    dy.shape(),
                    y.shape()
                ),
            ));
        }
        let n = self.stages.len();
        let (h_last, a) = (&kept[n], &kept[n + 1]);
        let ds = be.conv3d_backward(Conv3dKind::K3P1, dy, &self.out_conv.w, a.shape())?;
        let da = be.act_backward(Act::Silu, a, &ds)?;
        if let Some(g) = grads.as_deref_mut() {
            let sa = be.act(Act::Silu, a)?;
            self.out_conv.grad(be, Conv3dKind::K3P1, dy, &sa, g)?;
            self.out_norm.grad(be, h_last, &da, g)?;
        }
        let mut dh = be.channel_layer_norm_backward(h_last, &self.out_norm.w, &da, CLN_EPS)?;
        for (i, s) in self.stages.iter().enumerate().rev() {
            dh = s.bwd(be, &kept[i], &dh, grads.as_deref_mut())?;
        }
        if let Some(g) = grads {
            self.input_layer.grad(be, Conv3dKind::K3P1, &dh, x, g)?;
        }
        be.conv3d_backward(Conv3dKind::K3P1, &dh, &self.input_layer.w, x.shape())
    }

    fn check_input(&self, x: &B::Tensor, what: &str, res: Option<usize>) -> Result<()> {
        let s = x.shape();
        let ok = s.len() == 5
            && s[1] == self.in_channels
            && s[2] == s[3]
            && s[3] == s[4]
            && res.is_none_or(|r| s[2] == r);
        if !ok {
            return Err(Error::shape(
                what,
                format!(
                    "input has shape {s:?}, expected [B, {}, R, R, R]{}",
                    self.in_channels,
                    res.map(|r| format!(" with R = {r}")).unwrap_or_default()
                ),
            ));
        }
        Ok(())
    }
}

fn vae_config(ck: &Checkpoint, want_decoder: bool) -> Result<VaeConfig> {
    match (&ck.config, want_decoder) {
        (ModelConfig::Decoder(c), true) | (ModelConfig::Encoder(c), false) => Ok(c.clone()),
        _ => Err(Error::format(
            &ck.json_path,
            if want_decoder {
                "not a SparseStructureDecoder checkpoint"
            } else {
                "not a SparseStructureEncoder checkpoint"
            },
        )),
    }
}

/// `SparseStructureDecoder`.
pub struct Decoder<B: Backend> {
    pub cfg: VaeConfig,
    net: ConvNet<B>,
}

impl<B: Backend> Decoder<B> {
    pub fn load(be: &B, ck: &Checkpoint) -> Result<Self> {
        let cfg = vae_config(ck, true)?;
        let mut stages = Vec::new();
        for i in 0..cfg.num_res_blocks_middle {
            stages.push(Stage::Res(ResBlock::load(
                be,
                ck,
                &format!("middle_block.{i}"),
            )?));
        }
        let mut idx = 0;
        for (level, _) in cfg.channels.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                stages.push(Stage::Res(ResBlock::load(
                    be,
                    ck,
                    &format!("blocks.{idx}"),
                )?));
                idx += 1;
            }
            if level + 1 < cfg.channels.len() {
                stages.push(Stage::Up(Conv::load(
                    be,
                    ck,
                    &format!("blocks.{idx}.conv"),
                )?));
                idx += 1;
            }
        }
        let net = ConvNet {
            input_layer: Conv::load(be, ck, "input_layer")?,
            stages,
            out_norm: Norm::load(be, ck, "out_layer.0")?,
            out_conv: Conv::load(be, ck, "out_layer.2")?,
            in_channels: cfg.latent_channels,
        };
        Ok(Decoder { cfg, net })
    }

    /// `z [B, L, r, r, r]` → logits `[B, out, 4r, 4r, 4r]` (×2 per up level).
    pub fn forward(&self, be: &B, z: &B::Tensor) -> Result<B::Tensor> {
        self.net.check_input(z, "decoder forward", None)?;
        Ok(self.net.forward(be, z, false)?.0)
    }

    /// Gradient of `⟨grad_logits, D(z)⟩` w.r.t. z.
    pub fn backward_input(
        &self,
        be: &B,
        z: &B::Tensor,
        grad_logits: &B::Tensor,
    ) -> Result<B::Tensor> {
        self.net.check_input(z, "decoder backward", None)?;
        self.net
            .backward(be, z, grad_logits, "decoder backward", None)
    }

    /// Gradients of `L` with `dL/dlogits = grad_logits` w.r.t. every parameter (checkpoint
    /// keys) and w.r.t. z.
    pub fn backward_params(
        &self,
        be: &B,
        z: &B::Tensor,
        grad_logits: &B::Tensor,
    ) -> Result<(ParamGrads<B>, B::Tensor)> {
        self.net.check_input(z, "decoder backward_params", None)?;
        let mut g = ParamGrads::<B>::new();
        let dz = self
            .net
            .backward(be, z, grad_logits, "decoder backward_params", Some(&mut g))?;
        Ok((g, dz))
    }
}

/// `SparseStructureEncoder`.
pub struct Encoder<B: Backend> {
    pub cfg: VaeConfig,
    net: ConvNet<B>,
}

impl<B: Backend> Encoder<B> {
    pub fn load(be: &B, ck: &Checkpoint) -> Result<Self> {
        let cfg = vae_config(ck, false)?;
        let mut stages = Vec::new();
        let mut idx = 0;
        for (level, _) in cfg.channels.iter().enumerate() {
            for _ in 0..cfg.num_res_blocks {
                stages.push(Stage::Res(ResBlock::load(
                    be,
                    ck,
                    &format!("blocks.{idx}"),
                )?));
                idx += 1;
            }
            if level + 1 < cfg.channels.len() {
                stages.push(Stage::Down(Conv::load(
                    be,
                    ck,
                    &format!("blocks.{idx}.conv"),
                )?));
                idx += 1;
            }
        }
        for i in 0..cfg.num_res_blocks_middle {
            stages.push(Stage::Res(ResBlock::load(
                be,
                ck,
                &format!("middle_block.{i}"),
            )?));
        }
        let net = ConvNet {
            input_layer: Conv::load(be, ck, "input_layer")?,
            stages,
            out_norm: Norm::load(be, ck, "out_layer.0")?,
            out_conv: Conv::load(be, ck, "out_layer.2")?,
            in_channels: cfg.in_channels,
        };
        Ok(Encoder { cfg, net })
    }

    /// Occupancy `[B, 1, R, R, R]` (R divisible by 2^(levels−1)) → `(mean, logvar)`, each
    /// `[B, L, R', R', R']`.
    pub fn forward(&self, be: &B, x: &B::Tensor) -> Result<(B::Tensor, B::Tensor)> {
        self.net.check_input(x, "encoder forward", None)?;
        let div = 1usize << (self.cfg.channels.len().saturating_sub(1));
        if x.shape()[2] % div != 0 {
            return Err(Error::shape(
                "encoder forward",
                format!("resolution {} is not divisible by {div}", x.shape()[2]),
            ));
        }
        let y = self.net.forward(be, x, false)?.0;
        split_mean_logvar(be, &y)
    }

    /// Gradients of `L` with `dL/dmean`, `dL/dlogvar` (each `[B, L, r, r, r]`) w.r.t. every
    /// parameter (checkpoint keys) and w.r.t. the occupancy input.
    pub fn backward_params(
        &self,
        be: &B,
        x: &B::Tensor,
        grad_mean: &B::Tensor,
        grad_logvar: &B::Tensor,
    ) -> Result<(ParamGrads<B>, B::Tensor)> {
        self.net.check_input(x, "encoder backward_params", None)?;
        let s = grad_mean.shape().to_vec();
        if s.len() != 5 || grad_logvar.shape() != s.as_slice() {
            return Err(Error::shape(
                "encoder backward_params",
                format!(
                    "gradients on mean {s:?} and logvar {:?} must be equal [B, L, r, r, r]",
                    grad_logvar.shape()
                ),
            ));
        }
        let lv = s[1] * s[2] * s[3] * s[4];
        let dm = be.reshape(grad_mean, &[s[0], lv])?;
        let dl = be.reshape(grad_logvar, &[s[0], lv])?;
        let dy = be.reshape(
            &be.concat_last(&[&dm, &dl])?,
            &[s[0], 2 * s[1], s[2], s[3], s[4]],
        )?;
        let mut g = ParamGrads::<B>::new();
        let dx = self
            .net
            .backward(be, x, &dy, "encoder backward_params", Some(&mut g))?;
        Ok((g, dx))
    }
}

/// `[B, 2L, r, r, r]` → (mean, logvar), the first and last L channels.
fn split_mean_logvar<B: Backend>(be: &B, y: &B::Tensor) -> Result<(B::Tensor, B::Tensor)> {
    let s = y.shape().to_vec();
    let (b, l2) = (s[0], s[1]);
    let l = l2 / 2;
    let vox: usize = s[2..].iter().product();
    let flat = be.reshape(y, &[b, l2 * vox])?;
    let out_shape = [b, l, s[2], s[3], s[4]];
    let mean = be.reshape(&be.slice_last(&flat, 0, l * vox)?, &out_shape)?;
    let logvar = be.reshape(&be.slice_last(&flat, l * vox, l * vox)?, &out_shape)?;
    Ok((mean, logvar))
}
