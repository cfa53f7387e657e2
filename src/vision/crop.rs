//! The visible-part-based crop (method.md §4), applied to the image and the grayscale mask before
//! the Amodal3R steps.
//!
//! With the visible pixels' bounding box `[x0, x1] × [y0, y1]` (inclusive, mask values in
//! 127..=230) of largest side `m = max(x1 − x0 + 1, y1 − y0 + 1)`:
//! - `s = fraction · out_size / m`; the whole image is resized to `W' = round(W·s)`,
//!   `H' = round(H·s)` (Lanczos for the image, nearest for the mask), so the exact per-axis scales
//!   are `sx = W'/W`, `sy = H'/H`;
//! - it is pasted at the integer offset `(du, dv)` onto an `out_size²` canvas (image black, mask
//!   background 255), chosen so the box centre lands at `(out/2 − left_offset·out, out/2)`, then
//!   shifted so that the whole visible box stays inside the canvas.
//!
//! The map from input to output, in continuous pixel coordinates ((0, 0) = the top-left corner of
//! the top-left pixel), is `u = sx·x + du`, `v = sy·y + dv`.

use super::amodal::{BACKGROUND_ABOVE, MASK_BACKGROUND, OCCLUDED_BELOW};
use super::image_io::Image8;
use super::{lanczos, SIDE};
use crate::{Error, Result};

/// Parameters of the visible-part crop.
#[derive(Clone, Debug, PartialEq)]
pub struct CropParams {
    /// The visible box's largest side as a fraction of the output side (default 0.68: TRELLIS's
    /// framing of a unit object).
    pub fraction: f64,
    /// Horizontal offset of the box centre to the left of the canvas centre, as a fraction of
    /// the output side (default 0; negative moves it right).
    pub left_offset: f64,
    /// Output side in pixels (default 518, the DINOv2 input, so no further resize happens).
    pub out_size: usize,
}

impl Default for CropParams {
    fn default() -> Self {
        CropParams {
            fraction: 0.68,
            left_offset: 0.0,
            out_size: SIDE,
        }
    }
}

/// The crop that was applied: a per-axis scale and an integer shift.
#[derive(Clone, Debug, PartialEq)]
pub struct CropInfo {
    /// The parameters used.
    pub params: CropParams,
    /// Input size (W, H).
    pub input_size: (usize, usize),
    /// Size of the resized image before pasting (W', H').
    pub scaled_size: (usize, usize),
    /// Exact scales `W'/W`, `H'/H`.
    pub scale: (f64, f64),
    /// Paste offset on the canvas, output pixels.
    pub shift: (i64, i64),
    /// Visible bounding box in the input, `[x0, y0, x1, y1]` inclusive pixel indices.
    pub visible_bbox: [usize; 4],
    /// The canvas in input coordinates, `[x_min, y_min, x_max, y_max]` (continuous).
    pub crop_box: [f64; 4],
}

impl CropInfo {
    /// Input continuous pixel coordinates → output ones: `(sx·x + du, sy·y + dv)`.
    pub fn map(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.scale.0 * x + self.shift.0 as f64,
            self.scale.1 * y + self.shift.1 as f64,
        )
    }
}

/// The inclusive bounding box `[x0, y0, x1, y1]` of the visible pixels of a grayscale mask.
pub fn visible_bbox(mask: &Image8) -> Option<[usize; 4]> {
    let mut b: Option<[usize; 4]> = None;
    for y in 0..mask.height {
        for x in 0..mask.width {
            let v = mask.data[y * mask.width + x];
            if (OCCLUDED_BELOW..=BACKGROUND_ABOVE).contains(&v) {
                b = Some(match b {
                    None => [x, y, x, y],
                    Some([a, c, d, e]) => [a.min(x), c.min(y), d.max(x), e.max(y)],
                });
            }
        }
    }
    b
}

/// Place one axis: the paste offset for a box `[lo, hi)` (resized coordinates) so its centre sits
/// at `target`, then shifted to keep the box within `[0, out]`.
fn place(lo: f64, hi: f64, target: f64, out: f64) -> i64 {
    let mut d = (target - 0.5 * (lo + hi)).round() as i64;
    if lo + (d as f64) < 0.0 {
        d = (-lo).ceil() as i64;
    }
    if hi + (d as f64) > out {
        d = (out - hi).floor() as i64;
    }
    d
}

/// Crop an RGB image and its grayscale mask (same size) around the visible part; returns the
/// `out_size²` image, mask and the [`CropInfo`].
pub fn visible_crop(
    rgb: &Image8,
    mask: &Image8,
    p: &CropParams,
) -> Result<(Image8, Image8, CropInfo)> {
    if !(p.fraction > 0.0 && p.fraction <= 1.0) {
        return Err(Error::invalid(format!(
            "crop: fraction {} must be in (0, 1]",
            p.fraction
        )));
    }
    if !p.left_offset.is_finite() || p.out_size == 0 || p.out_size > 16384 {
        return Err(Error::invalid(format!(
            "crop: left offset {} / output size {} invalid",
            p.left_offset, p.out_size
        )));
    }
    if rgb.channels != 3
        || mask.channels != 1
        || (rgb.width, rgb.height) != (mask.width, mask.height)
    {
        return Err(Error::shape(
            "visible crop",
            format!(
                "image {}×{}×{} and mask {}×{}×{} (need RGB and L of the same size)",
                rgb.width, rgb.height, rgb.channels, mask.width, mask.height, mask.channels
            ),
        ));
    }
    let Some(bb) = visible_bbox(mask) else {
        return Err(Error::invalid(format!(
            "crop: the mask ({}×{}) has an empty visible region (no value in {OCCLUDED_BELOW}..={BACKGROUND_ABOVE})",
            mask.width, mask.height
        )));
    };
    let (w, h) = (rgb.width, rgb.height);
    let out = p.out_size;
    let side = (bb[2] - bb[0] + 1).max(bb[3] - bb[1] + 1) as f64;
    let s = p.fraction * out as f64 / side;
    let w2 = ((w as f64 * s).round() as usize).max(1);
    let h2 = ((h as f64 * s).round() as usize).max(1);
    if w2 > 1 << 20 || h2 > 1 << 20 {
        return Err(Error::invalid(format!(
            "crop: the visible region ({side} px) is too small to scale to {} px",
            p.fraction * out as f64
        )));
    }
    let (sx, sy) = (w2 as f64 / w as f64, h2 as f64 / h as f64);
    let o = out as f64;
    let du = place(
        bb[0] as f64 * sx,
        (bb[2] + 1) as f64 * sx,
        o / 2.0 - p.left_offset * o,
        o,
    );
    let dv = place(bb[1] as f64 * sy, (bb[3] + 1) as f64 * sy, o / 2.0, o);
    // The window of the resized image that lands on the canvas: resized x = u − du.
    let win = |d: i64, n2: usize| -> (usize, usize) {
        let lo = (-d).clamp(0, n2 as i64) as usize;
        let hi = (out as i64 - d).clamp(lo as i64, n2 as i64) as usize;
        (lo, hi)
    };
    let (x0, x1) = win(du, w2);
    let (y0, y1) = win(dv, h2);
    let mut img_out = Image8::filled(out, out, 3, 0);
    let mut mask_out = Image8::filled(out, out, 1, MASK_BACKGROUND);
    if x1 > x0 && y1 > y0 {
        let part = lanczos::resize_window(rgb, w2, h2, x0..x1, y0..y1)?;
        for ry in y0..y1 {
            let v = (ry as i64 + dv) as usize;
            let sy_src = (((ry as f64 + 0.5) / sy) as usize).min(h - 1);
            for rx in x0..x1 {
                let u = (rx as i64 + du) as usize;
                let k = (ry - y0) * part.width + (rx - x0);
                img_out.data[(v * out + u) * 3..(v * out + u) * 3 + 3]
                    .copy_from_slice(&part.data[k * 3..k * 3 + 3]);
                let sx_src = (((rx as f64 + 0.5) / sx) as usize).min(w - 1);
                mask_out.data[v * out + u] = mask.data[sy_src * w + sx_src];
            }
        }
    }
    let info = CropInfo {
        params: p.clone(),
        input_size: (w, h),
        scaled_size: (w2, h2),
        scale: (sx, sy),
        shift: (du, dv),
        visible_bbox: bb,
        crop_box: [
            -du as f64 / sx,
            -dv as f64 / sy,
            (o - du as f64) / sx,
            (o - dv as f64) / sy,
        ],
    };
    Ok((img_out, mask_out, info))
}
