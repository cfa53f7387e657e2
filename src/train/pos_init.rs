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

use crate::render::camera::{Camera, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
use crate::{Error, Result};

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
    let cam = Camera::trellis(
        -std::f32::consts::FRAC_PI_2,
        0.0,
        TRELLIS_RADIUS,
        TRELLIS_FOV_DEG,
        grid,
        grid,
    )?;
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
