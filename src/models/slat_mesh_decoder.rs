//! Stage 2's mesh decoder (issue 17): TRELLIS `SLatMeshDecoder` (Amodal3R ships the same class),
//! forward on any [`Backend`] up to the raw per-voxel features the mesh extractor reads
//! (facts: `shared/fixtures/upstream/stage2/README.md` §4.3, §7.3–7.4, read against
//! `trellis/models/structured_latent_vae/decoder_mesh.py`).
//!
//! For a sparse latent `x` (`coords [N, 4]` at `resolution`, `feats [N, latent]`):
//! ```text
//! h = input_layer(x) + APE(coords)                                  [N, C]
//! per block i (shift s = (window/2)·(i mod 2)):
//!   h += to_out(swin_attn(to_qkv(LN(h))))        windows ⌊(c + s)/window⌋ per axis and sample
//!   h += mlp.2(GELU_tanh(mlp.0(LN(h))))          LN: eps 1e-6, no affine
//! per upsample block (C → C/4, then C/4 → C/8):
//!   a = SiLU(GN₃₂(h)); a, h ← subdivide(a), subdivide(h)
//!   h = conv₂(SiLU(GN₃₂(conv₁(a)))) + skip(h)    GN: 32 groups, affine, eps 1e-5, per sample;
//!                                                skip: spconv 1×1 (weight memory read [Ci, Co])
//! out_feats = out_layer(h)                                          [64·N, 101] at 4·resolution
//! ```
//! Rows after the two subdivisions are parent-major (`64r + 8k₁ + k₂`).
//!
//! On the backend, the swin attention gathers the qkv rows into window order, runs
//! [`Backend::segment_attention`] over the windows as segments and gathers the result back;
//! subdivision is a [`Backend::gather_rows`] (`idx[r] = r / 8`); the sites, windows and
//! neighbour tables are built on the host.

use crate::backend::{Act, Backend, HostData};
use crate::ops::sparse::{subdivide_coords, subdivide_index, Neighbours, SparseCoords};
use crate::weights::config::ArgReader;
use crate::weights::layout::Expected;
use crate::weights::safetensors::{FileDType, HostTensor, SafeTensors};
use crate::weights::{check_layout, checkpoint_paths};
use crate::{Error, Result};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

pub const MESH_DECODER_CLASS: &str = "SLatMeshDecoder";

/// `SLatMeshDecoder` arguments.
#[derive(Clone, Debug, PartialEq)]
pub struct MeshDecoderConfig {
    pub resolution: usize,
    pub model_channels: usize,
    pub latent_channels: usize,
    pub num_blocks: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub window_size: usize,
    pub use_fp16: bool,
    pub use_color: bool,
}

impl MeshDecoderConfig {
    /// Parse `{"name", "args"}` (`path` for messages).
    pub fn from_json(path: &Path, v: &Value) -> Result<MeshDecoderConfig> {
        let fe = |m: String| Error::format(path, m);
        if v["name"].as_str() != Some(MESH_DECODER_CLASS) {
            return Err(fe(format!(
                "model class {:?} is not {MESH_DECODER_CLASS}",
                v["name"]
            )));
        }
        let args = v["args"]
            .as_object()
            .ok_or_else(|| fe("model config has no \"args\" object".into()))?;
        let known = [
            "resolution",
            "model_channels",
            "latent_channels",
            "num_blocks",
            "num_heads",
            "num_head_channels",
            "mlp_ratio",
            "attn_mode",
            "window_size",
            "pe_mode",
            "use_fp16",
            "use_checkpoint",
            "qk_rms_norm",
            "representation_config",
        ];
        let a = ArgReader {
            path,
            class: MESH_DECODER_CLASS,
            args,
        };
        a.reject_unknown(&known)?;
        let u = |k: &str, d: Option<usize>| -> Result<usize> {
            match d {
                Some(d) => Ok(a.usize_opt(k)?.unwrap_or(d)),
                None => a.usize_req(k),
            }
        };
        let s = |k: &str, d: &str| {
            args.get(k)
                .and_then(|x| x.as_str())
                .unwrap_or(d)
                .to_string()
        };
        if s("attn_mode", "swin") != "swin"
            || s("pe_mode", "ape") != "ape"
            || args
                .get("qk_rms_norm")
                .and_then(|x| x.as_bool())
                .unwrap_or(false)
        {
            return Err(fe(format!(
                "{MESH_DECODER_CLASS}: only attn_mode \"swin\", pe_mode \"ape\" and qk_rms_norm false are supported (the released settings)"
            )));
        }
        let c = u("model_channels", None)?;
        let num_heads = match args.get("num_heads") {
            Some(_) => u("num_heads", None)?,
            None => c / u("num_head_channels", Some(64))?.max(1),
        };
        let cfg = MeshDecoderConfig {
            resolution: u("resolution", None)?,
            model_channels: c,
            latent_channels: u("latent_channels", None)?,
            num_blocks: u("num_blocks", None)?,
            num_heads,
            mlp_ratio: args
                .get("mlp_ratio")
                .and_then(|x| x.as_f64())
                .unwrap_or(4.0),
            window_size: u("window_size", Some(8))?,
            use_fp16: args
                .get("use_fp16")
                .and_then(|x| x.as_bool())
                .unwrap_or(false),
            use_color: args
                .get("representation_config")
                .and_then(|r| r.get("use_color"))
                .and_then(|x| x.as_bool())
                .unwrap_or(false),
        };
        if num_heads == 0
            || !c.is_multiple_of(num_heads)
            || !c.is_multiple_of(256)
            || cfg.window_size == 0
        {
            return Err(fe(format!(
                "{MESH_DECODER_CLASS}: model_channels {c} must split into {num_heads} heads and be a multiple of 256 (its GroupNorm32 layers need C/8 divisible by 32), window_size > 0"
            )));
        }
        Ok(cfg)
    }

    /// Output channels: sdf 8 + deform 24 + weights 21 (+ colour 48).
    pub fn out_channels(&self) -> usize {
        if self.use_color {
            101
        } else {
            53
        }
    }

    fn mlp_hidden(&self) -> usize {
        (self.model_channels as f64 * self.mlp_ratio) as usize
    }

    /// Every key, shape and dtype (README §4.3).
    pub fn expected(&self) -> Vec<Expected> {
        use FileDType::{F16, F32};
        let c = self.model_channels;
        let hdt = if self.use_fp16 { F16 } else { F32 };
        let mut l = Vec::new();
        let mut push = |k: String, s: &[usize], d: FileDType| {
            l.push(Expected {
                key: k,
                shape: s.to_vec(),
                dtype: d,
            })
        };
        push("input_layer.weight".into(), &[c, self.latent_channels], F32);
        push("input_layer.bias".into(), &[c], F32);
        for i in 0..self.num_blocks {
            for (k, o, inp) in [
                ("attn.to_qkv", 3 * c, c),
                ("attn.to_out", c, c),
                ("mlp.mlp.0", self.mlp_hidden(), c),
                ("mlp.mlp.2", c, self.mlp_hidden()),
            ] {
                push(format!("blocks.{i}.{k}.weight"), &[o, inp], hdt);
                push(format!("blocks.{i}.{k}.bias"), &[o], hdt);
            }
        }
        for (u, ci, co) in [(0, c, c / 4), (1, c / 4, c / 8)] {
            let p = format!("upsample.{u}");
            push(format!("{p}.act_layers.0.weight"), &[ci], F32);
            push(format!("{p}.act_layers.0.bias"), &[ci], F32);
            push(
                format!("{p}.out_layers.0.conv.weight"),
                &[co, 3, 3, 3, ci],
                hdt,
            );
            push(format!("{p}.out_layers.0.conv.bias"), &[co], hdt);
            push(format!("{p}.out_layers.1.weight"), &[co], F32);
            push(format!("{p}.out_layers.1.bias"), &[co], F32);
            push(
                format!("{p}.out_layers.3.conv.weight"),
                &[co, 3, 3, 3, co],
                hdt,
            );
            push(format!("{p}.out_layers.3.conv.bias"), &[co], hdt);
            push(
                format!("{p}.skip_connection.conv.weight"),
                &[co, 1, 1, 1, ci],
                hdt,
            );
            push(format!("{p}.skip_connection.conv.bias"), &[co], hdt);
        }
        push(
            "out_layer.weight".into(),
            &[self.out_channels(), c / 8],
            F32,
        );
        push("out_layer.bias".into(), &[self.out_channels()], F32);
        l
    }
}

/// The decoder's output (downloaded to the host).
pub struct MeshDecoderOutput {
    /// Sites at `4·resolution`, parent-major.
    pub coords: SparseCoords,
    /// `[N_out, out_channels]` raw features (before the extractor's sdf bias).
    pub feats: Vec<f32>,
    /// Per transformer block, `[N, C]` in input row order.
    pub block_out: Vec<Vec<f32>>,
    /// The first subdivide block's output `[8N, C/4]`.
    pub upsample0: Vec<f32>,
}

/// A loaded mesh decoder: every weight on the backend as the checkpoint stores it (F16 stays
/// F16), except that the kernel-size-1 skip weights are uploaded transposed (their
/// `[Co, 1, 1, 1, Ci]` memory read as `[Ci, Co]`, README §7.2, is `[Co, Ci]` for
/// [`Backend::linear`]).
pub struct SLatMeshDecoder<B: Backend> {
    pub cfg: MeshDecoderConfig,
    w: BTreeMap<String, B::Tensor>,
}

/// The windows of one swin block: per non-empty window (in increasing window-code order) its
/// rows. Code = `b·Wx·Wy·Wz + wx·Wy·Wz + wy·Wz + wz`, `w = ⌊(c + shift)/window⌋`, `W_* =
/// ⌈(max shifted coord + 1)/window⌉` over the whole batch.
pub fn swin_windows(coords: &SparseCoords, window: usize, shift: usize) -> Vec<Vec<usize>> {
    let (win, sh) = (window as i64, shift as i64);
    let mut dims = [1i64; 3];
    for c in &coords.coords {
        for a in 0..3 {
            dims[a] = dims[a].max((c[a + 1] as i64 + sh + 1 + win - 1) / win);
        }
    }
    let mut by_code: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (r, c) in coords.coords.iter().enumerate() {
        let w: Vec<i64> = (0..3).map(|a| (c[a + 1] as i64 + sh) / win).collect();
        let code = ((c[0] as i64 * dims[0] + w[0]) * dims[1] + w[1]) * dims[2] + w[2];
        by_code.entry(code).or_default().push(r);
    }
    by_code.into_values().collect()
}

/// One swin layout on the backend: the rows in window order (`order [N]`), its inverse
/// (`back [N]`) and the windows as segments of the reordered rows (`offsets [S + 1]`).
struct Windows<T> {
    order: T,
    back: T,
    offsets: T,
}

impl<T> Windows<T> {
    fn new<B: Backend<Tensor = T>>(
        be: &B,
        coords: &SparseCoords,
        window: usize,
        shift: usize,
    ) -> Result<Self> {
        let wins = swin_windows(coords, window, shift);
        let mut order = Vec::with_capacity(coords.len());
        let mut offsets = vec![0usize];
        for w in &wins {
            order.extend(w.iter().map(|&r| r as u32));
            offsets.push(order.len());
        }
        let mut back = vec![0u32; order.len()];
        for (i, &r) in order.iter().enumerate() {
            back[r as usize] = i as u32;
        }
        Ok(Windows {
            order: be.upload_index(&order)?,
            back: be.upload_index(&back)?,
            offsets: be.upload_offsets(&offsets)?,
        })
    }
}

/// `M [Ci, Co]` (row-major) → `Mᵀ [Co, Ci]`.
fn transpose_ci_co<T: Copy>(m: &[T], co: usize, ci: usize) -> Vec<T> {
    (0..co * ci).map(|k| m[(k % ci) * co + k / ci]).collect()
}

/// Per-sample row offsets `[B + 1]` of a coordinate set (for the GroupNorms).
fn sample_offsets<B: Backend>(be: &B, c: &SparseCoords) -> Result<B::Tensor> {
    let mut off = vec![0usize];
    off.extend(c.ranges.iter().map(|r| r.end));
    // a sample without rows has an empty range at the previous end
    for i in 1..off.len() {
        off[i] = off[i].max(off[i - 1]);
    }
    be.upload_offsets(&off)
}

impl<B: Backend> SLatMeshDecoder<B> {
    /// FlexiCubes on this decoder's output ([`crate::geometry::flexicubes`]) at 4 × its
    /// resolution, with colour when the decoder has it; one sample (upstream drops the batch
    /// column, so a batch of several is refused rather than merged).
    pub fn extract(
        &self,
        out: &MeshDecoderOutput,
    ) -> Result<crate::geometry::flexicubes::FlexiMesh> {
        if out.coords.batch() > 1 {
            return Err(Error::invalid(format!(
                "mesh extraction: {} samples in one decoder output; extract one at a time",
                out.coords.batch()
            )));
        }
        let fine: Vec<[i32; 3]> = out
            .coords
            .coords
            .iter()
            .map(|c| [c[1], c[2], c[3]])
            .collect();
        crate::geometry::flexicubes::sparse_features_to_mesh(
            &fine,
            &out.feats,
            4 * self.cfg.resolution,
            self.cfg.use_color,
        )
    }

    /// Open `<ckpt>.json` + `.safetensors`, checking every key, shape and dtype first.
    pub fn open(be: &B, ckpt: &Path) -> Result<Self> {
        let (_, json_path, st_path) = checkpoint_paths(ckpt);
        let text = std::fs::read_to_string(&json_path).map_err(|e| Error::io(&json_path, e))?;
        let raw: Value = serde_json::from_str(&text).map_err(|e| {
            Error::format(&json_path, format!("model config is not valid JSON: {e}"))
        })?;
        let cfg = MeshDecoderConfig::from_json(&json_path, &raw)?;
        let st = SafeTensors::open(&st_path)?;
        let expected = cfg.expected();
        check_layout(&st, &expected)?;
        let mut w = BTreeMap::new();
        for e in &expected {
            let view = st.tensor(&e.key)?;
            let host = view.to_host();
            let t = if e.key.ends_with("skip_connection.conv.weight") {
                // [Co, 1, 1, 1, Ci] memory = M [Ci, Co]; linear wants Mᵀ [Co, Ci]
                let (co, ci) = (e.shape[0], e.shape[4]);
                match host {
                    HostTensor::F32(v) => {
                        be.upload_weight(&[co, ci], HostData::F32(&transpose_ci_co(&v, co, ci)))?
                    }
                    HostTensor::F16(v) => {
                        be.upload_weight(&[co, ci], HostData::F16(&transpose_ci_co(&v, co, ci)))?
                    }
                }
            } else {
                be.upload_weight(view.shape, host.as_host_data())?
            };
            w.insert(e.key.clone(), t);
        }
        Ok(SLatMeshDecoder { cfg, w })
    }

    fn p(&self, k: &str) -> Result<&B::Tensor> {
        self.w
            .get(k)
            .ok_or_else(|| Error::invalid(format!("mesh decoder: no weight {k}")))
    }

    fn lin(&self, be: &B, x: &B::Tensor, p: &str) -> Result<B::Tensor> {
        be.linear(
            x,
            self.p(&format!("{p}.weight"))?,
            Some(self.p(&format!("{p}.bias"))?),
        )
    }

    /// Decode (see the module docs).
    pub fn forward(&self, be: &B, coords: &SparseCoords, x: &[f32]) -> Result<MeshDecoderOutput> {
        let cfg = &self.cfg;
        let (n, c, heads) = (coords.len(), cfg.model_channels, cfg.num_heads);
        if x.len() != n * cfg.latent_channels {
            return Err(Error::shape(
                "mesh decoder forward",
                format!(
                    "x has {} values for {n} sites × {} channels",
                    x.len(),
                    cfg.latent_channels
                ),
            ));
        }
        if n == 0 {
            return Err(Error::shape("mesh decoder forward", "no sites to decode"));
        }
        let xt = be.upload(&[n, cfg.latent_channels], x)?;
        let ape = be.upload(&[n, c], &super::slat_flow::ape_rows(coords, c))?;
        let mut h = be.add(&self.lin(be, &xt, "input_layer")?, &ape)?;
        let scale = 1.0 / ((c / heads) as f32).sqrt();
        // the two window layouts (shift 0 and window/2), built once
        let mut windows: Vec<Option<Windows<B::Tensor>>> = vec![None, None];
        let mut block_out = Vec::new();
        for i in 0..cfg.num_blocks {
            let p = format!("blocks.{i}");
            if windows[i % 2].is_none() {
                let shift = (cfg.window_size / 2) * (i % 2);
                windows[i % 2] = Some(Windows::new(be, coords, cfg.window_size, shift)?);
            }
            let win = windows[i % 2]
                .as_ref()
                .ok_or_else(|| Error::invalid("mesh decoder: windows missing"))?;
            let h1 = be.layer_norm(&h, None, None, 1e-6)?;
            let qkv = self.lin(be, &h1, &format!("{p}.attn.to_qkv"))?;
            let qkv = be.gather_rows(&qkv, &win.order)?;
            let a = be.segment_attention(
                &be.slice_last(&qkv, 0, c)?,
                &be.slice_last(&qkv, c, c)?,
                &be.slice_last(&qkv, 2 * c, c)?,
                &win.offsets,
                heads,
                scale,
            )?;
            let a = be.gather_rows(&a, &win.back)?;
            h = be.add(&h, &self.lin(be, &a, &format!("{p}.attn.to_out"))?)?;
            let h2 = be.layer_norm(&h, None, None, 1e-6)?;
            let g = be.linear_act(
                &h2,
                self.p(&format!("{p}.mlp.mlp.0.weight"))?,
                Some(self.p(&format!("{p}.mlp.mlp.0.bias"))?),
                Act::GeluTanh,
            )?;
            h = be.add(&h, &self.lin(be, &g, &format!("{p}.mlp.mlp.2"))?)?;
            block_out.push(be.download(&h)?);
        }
        let mut sites = coords.clone();
        let mut upsample0 = Vec::new();
        for u in 0..2 {
            let p = format!("upsample.{u}");
            let offsets = sample_offsets(be, &sites)?;
            let a = be.sparse_group_norm(
                &h,
                &offsets,
                32,
                Some(self.p(&format!("{p}.act_layers.0.weight"))?),
                Some(self.p(&format!("{p}.act_layers.0.bias"))?),
                1e-5,
            )?;
            let a = be.act(Act::Silu, &a)?;
            let fine = subdivide_coords(&sites)?;
            let idx = be.upload_index(&subdivide_index(sites.len()))?;
            let a = be.gather_rows(&a, &idx)?;
            let xs = be.gather_rows(&h, &idx)?;
            let nbr = be.upload_neighbours(&Neighbours::new(&fine))?;
            let conv = |x: &B::Tensor, k: &str| -> Result<B::Tensor> {
                be.subm_conv3(
                    x,
                    self.p(&format!("{p}.{k}.conv.weight"))?,
                    Some(self.p(&format!("{p}.{k}.conv.bias"))?),
                    &nbr,
                )
            };
            let y = conv(&a, "out_layers.0")?;
            let y = be.sparse_group_norm(
                &y,
                &sample_offsets(be, &fine)?,
                32,
                Some(self.p(&format!("{p}.out_layers.1.weight"))?),
                Some(self.p(&format!("{p}.out_layers.1.bias"))?),
                1e-5,
            )?;
            let y = be.act(Act::Silu, &y)?;
            let y = conv(&y, "out_layers.3")?;
            h = be.add(
                &y,
                &self.lin(be, &xs, &format!("{p}.skip_connection.conv"))?,
            )?;
            sites = fine;
            if u == 0 {
                upsample0 = be.download(&h)?;
            }
        }
        let feats = be.download(&self.lin(be, &h, "out_layer")?)?;
        Ok(MeshDecoderOutput {
            coords: sites,
            feats,
            block_out,
            upsample0,
        })
    }
}
