//! The image encoder's **view-aligned position embedding** (`"image_pos_init": "view"`), an
//! initial value of `pos_embed` for flow models trained in the view frame
//! ([`crate::pipeline::GeneratorFrame::View`]).
//!
//! The flow's cross-attention must learn, for each voxel, which image patches show it. Its
//! queries carry the DiT's fixed sinusoidal `pos_emb` of the voxel `(i, j, k)`
//! ([`crate::ops::embeddings::abs_pos_embedding`]: `freq_dim = C/3/2`, per axis
//! `[sin(p·f_j), cos(p·f_j)]`, `f_j = 10000^(−j/freq_dim)`, axes x, y, z, zeros up to C). With
//! DINOv2's random `pos_embed` the keys carry an unrelated random code per patch, and no linear
//! map of the queries' sinusoids can point at it: the default model trained that way learned
//! less than 1 % of its loss from the image (`docs/training.md`). Here patch `(r, c)` of the
//! `g × g` grid starts from the same sinusoidal code at the continuous voxel coordinates of the
//! ray through its centre at the depth of the origin, under the reference view of the view frame
//! (TRELLIS camera at yaw −90°, pitch 0, radius 2, fov 40°: identity view rotation):
//! `x` from the column, `z` from the row (up = +Z), the depth axis `y` left at zero (the ray
//! crosses every depth), so that `q·k` of a voxel and a patch is largest where the voxel's column
//! meets the patch. `voxel = (p + ½)·R − ½` for a unit-frame coordinate `p` and the flow's
//! resolution `R`. The class token keeps its random start; the weights are trained from there.

use crate::render::camera::{Camera, TRELLIS_RADIUS};
use crate::{Error, Result};

/// The view frame's reference camera (TRELLIS camera at yaw −90°, pitch 0, radius 2, fov 40°:
/// identity view rotation) over a `grid × grid` image, one pixel per patch.
pub fn reference_camera(grid: usize) -> Result<Camera> {
    Camera::view_frame_reference(grid, grid)
}

/// `pos_embed [1, 1 + g², channels]` as described in the module doc, the class token's row
/// taken from `cls_row` (`channels` values).
pub fn view_aligned_pos_embed(
    grid: usize,
    channels: usize,
    flow_resolution: usize,
    cls_row: &[f32],
) -> Result<Vec<f32>> {
    if cls_row.len() != channels || channels < 6 || grid == 0 || flow_resolution == 0 {
        return Err(Error::invalid(format!(
            "view-aligned pos_embed: grid {grid}, {channels} channels (≥ 6), flow resolution \
             {flow_resolution}, class row of {} values",
            cls_row.len()
        )));
    }
    let cam = reference_camera(grid)?;
    let fd = channels / 3 / 2;
    let freqs: Vec<f32> = (0..fd)
        .map(|j| 1.0 / 10000f32.powf(j as f32 / fd as f32))
        .collect();
    let res = flow_resolution as f32;
    let mut out = vec![0f32; (1 + grid * grid) * channels];
    out[..channels].copy_from_slice(cls_row);
    for r in 0..grid {
        for c in 0..grid {
            // the patch centre's ray at the origin's depth (the world point with y = 0)
            let p = cam.unproject(c as f32 + 0.5, r as f32 + 0.5, TRELLIS_RADIUS);
            let row = &mut out[(1 + r * grid + c) * channels..][..channels];
            for (axis, coord) in [(0usize, p.x), (2, p.z)] {
                let v = (coord + 0.5) * res - 0.5;
                let base = axis * 2 * fd;
                for (j, &f) in freqs.iter().enumerate() {
                    row[base + j] = (v * f).sin();
                    row[base + fd + j] = (v * f).cos();
                }
            }
        }
    }
    Ok(out)
}

/// Scale `β` of [`view_aligned_cross_attn`]: the first head's logits are `β²/√d · Σ` over its
/// selected channels of `LN(h)·LN(e)`. With position codes alone (content ignored), `β = 5` puts
/// 98 % of a central voxel's attention on the patches its column projects into (79 % near a
/// corner), where `β = 3` spreads it to 79 % (48 %): worked out for the 8³, width-64 default
/// with a one-off script, not a committed benchmark.
pub const CROSS_ATTN_INIT_SCALE: f32 = 5.0;

/// The flow's cross-attention started **position-matching** (`"cross_attn_init": "view"`, with
/// `"image_pos_init": "view"`): in every block, head 0 of `cross_attn` gets
/// `to_q.weight[o, s(o)] = β` and `to_kv.weight[o, s(o)] = β` (its key rows, the first `C` of
/// `[k|v]`) for `o < d` (head dim `d`), zero elsewhere in those rows and their biases, where
/// `s` picks the `d/4` highest frequencies of the x and z axes, sin and cos, of the sinusoidal
/// code ([`view_aligned_pos_embed`]'s layout: axis `a` at `a·2·fd`, sin then cos). So at
/// the start `q·k` of a voxel and a patch is `β²·Σ_j cos(f_j·Δx) + cos(f_j·Δz)` of their position
/// codes (after the LayerNorms): each voxel reads the patches of its own column, as the
/// visibility bias allows. With random projections it has to find that map from the denoising
/// loss alone. Only starting values: the layout and the loaders do not change. The other heads,
/// the values, `to_out` and the occlusion attention keep their random start.
pub fn view_aligned_cross_attn(
    store: &mut super::store::ParamStore,
    model: &str,
    cfg: &crate::weights::config::FlowConfig,
    beta: f32,
) -> Result<()> {
    let c = cfg.model_channels;
    let cc = cfg.cond_channels;
    let d = cfg.head_dim();
    let fd = c / 3 / 2;
    if cc != c || d == 0 || !d.is_multiple_of(4) || d / 4 > fd {
        return Err(Error::invalid(format!(
            "\"cross_attn_init\": \"view\" needs cond_channels = model_channels (got {cc}, {c}) \
             and a head dim divisible by 4 with head_dim/4 ≤ {fd} frequencies (got {d})"
        )));
    }
    let n = d / 4;
    let sel: Vec<usize> = [0usize, 2]
        .iter()
        .flat_map(|&axis| {
            let base = axis * 2 * fd;
            (0..n)
                .map(move |j| base + j)
                .chain((0..n).map(move |j| base + fd + j))
        })
        .collect();
    for b in 0..cfg.num_blocks {
        for (name, cols) in [("to_q", c), ("to_kv", cc)] {
            let pre = format!("{model}/blocks.{b}.cross_attn.{name}");
            for (suffix, width) in [("weight", cols), ("bias", 1)] {
                let key = format!("{pre}.{suffix}");
                let p = store
                    .params
                    .get_mut(&key)
                    .ok_or_else(|| Error::invalid(format!("cross_attn_init: no tensor {key}")))?;
                for (o, &s) in sel.iter().enumerate() {
                    let row = &mut p.data[o * width..(o + 1) * width];
                    row.fill(0.0);
                    if suffix == "weight" {
                        row[s] = beta;
                    }
                }
            }
        }
    }
    Ok(())
}
