//! TRELLIS `preprocess_image` for an image that already has an alpha channel (the rembg
//! background removal upstream runs on RGB inputs is not reimplemented: give an RGBA image, or
//! an RGB image and a mask that becomes its alpha, [`rgba_from_mask`]).
//!
//! 1. bounding box `(x_min, y_min, x_max, y_max)` (inclusive) of the pixels with alpha > 0.8·255;
//! 2. `center = ((x_min + x_max)/2, (y_min + y_max)/2)`, `size = trunc(1.2·max(x_max − x_min,
//!    y_max − y_min))`, box `= center ± size//2`, each coordinate rounded half to even (Python
//!    `round`, as Pillow's `crop` does); the part outside the image is transparent black;
//! 3. Lanczos resize to 518² (Pillow's RGBA path: premultiplied round trip, [`lanczos::resize`]);
//! 4. premultiply in f32 as numpy does: `u8(f32(c/255)·f32(α/255)·255)` (truncating) → RGB.

use super::image_io::Image8;
use super::{lanczos, SIDE};
use crate::{Error, Result};

/// Alpha threshold: pixels with α > 0.8·255 define the bounding box.
pub const ALPHA_THRESHOLD: f32 = 0.8 * 255.0;

/// The preprocessed image and the geometry used.
#[derive(Clone, Debug)]
pub struct TrellisInput {
    /// 518² RGB, premultiplied to a black background.
    pub image: Image8,
    /// Alpha bounding box, `[x_min, y_min, x_max, y_max]` inclusive.
    pub alpha_bbox: [usize; 4],
    /// The crop box in input pixels after rounding, `[x0, y0, x1, y1)` (may leave the image).
    pub crop_box: [i64; 4],
}

/// Bounding box `[x_min, y_min, x_max, y_max]` (inclusive) of the pixels with α > 204 of an
/// RGBA image.
pub fn alpha_bbox(rgba: &Image8) -> Option<[usize; 4]> {
    let mut b: Option<[usize; 4]> = None;
    for y in 0..rgba.height {
        for x in 0..rgba.width {
            if rgba.data[(y * rgba.width + x) * 4 + 3] as f32 > ALPHA_THRESHOLD {
                b = Some(match b {
                    None => [x, y, x, y],
                    Some([a, c, d, e]) => [a.min(x), c.min(y), d.max(x), e.max(y)],
                });
            }
        }
    }
    b
}

/// The square crop box of step 2 for an alpha bounding box, rounded as Pillow's `crop`.
pub fn crop_box(bbox: [usize; 4]) -> [i64; 4] {
    let [x0, y0, x1, y1] = bbox.map(|v| v as f64);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let size = ((x1 - x0).max(y1 - y0) * 1.2) as i64;
    let half = (size / 2) as f64;
    [cx - half, cy - half, cx + half, cy + half].map(|v| v.round_ties_even() as i64)
}

/// Pillow's `crop(box)` of an image: `box = [x0, y0, x1, y1)`; pixels outside the source are 0
/// in every channel (transparent black for RGBA).
pub fn crop(img: &Image8, b: [i64; 4]) -> Result<Image8> {
    let (w, h) = (b[2] - b[0], b[3] - b[1]);
    if w <= 0 || h <= 0 || w > 1 << 16 || h > 1 << 16 {
        return Err(Error::invalid(format!(
            "crop: box {b:?} is empty or too large"
        )));
    }
    let (w, h, c) = (w as usize, h as usize, img.channels);
    let mut out = Image8::filled(w, h, c, 0);
    for y in 0..h {
        let sy = y as i64 + b[1];
        if sy < 0 || sy >= img.height as i64 {
            continue;
        }
        for x in 0..w {
            let sx = x as i64 + b[0];
            if sx < 0 || sx >= img.width as i64 {
                continue;
            }
            let s = (sy as usize * img.width + sx as usize) * c;
            out.data[(y * w + x) * c..(y * w + x + 1) * c].copy_from_slice(&img.data[s..s + c]);
        }
    }
    Ok(out)
}

/// An RGBA image from an RGB image and a mask (L, used as alpha). Sizes must match.
pub fn rgba_from_mask(rgb: &Image8, mask: &Image8) -> Result<Image8> {
    if (rgb.width, rgb.height) != (mask.width, mask.height) {
        return Err(Error::shape(
            "trellis alpha mask",
            format!(
                "the mask is {}×{} but the image is {}×{}",
                mask.width, mask.height, rgb.width, rgb.height
            ),
        ));
    }
    let (rgb, m) = (rgb.to_rgb(), mask.to_l());
    let data = rgb
        .data
        .chunks_exact(3)
        .zip(&m.data)
        .flat_map(|(p, &a)| [p[0], p[1], p[2], a])
        .collect();
    Image8::from_vec(rgb.width, rgb.height, 4, data)
}

/// Step 4: `u8(f32(c/255)·f32(α/255)·255)` per colour channel; RGBA → RGB.
pub fn premultiply_to_black(rgba: &Image8) -> Image8 {
    let data = rgba
        .data
        .chunks_exact(4)
        .flat_map(|p| {
            let a = p[3] as f32 / 255.0;
            [0, 1, 2].map(|c| ((p[c] as f32 / 255.0) * a * 255.0) as u8)
        })
        .collect();
    Image8 {
        width: rgba.width,
        height: rgba.height,
        channels: 3,
        data,
    }
}

/// Steps 1–4 on an RGBA image whose alpha is not all 255.
pub fn preprocess(rgba: &Image8) -> Result<TrellisInput> {
    if rgba.channels != 4 || rgba.data.chunks_exact(4).all(|p| p[3] == 255) {
        return Err(Error::invalid(format!(
            "trellis preprocess: the {}×{} image has no transparency; background removal is not \
             built in: give an RGBA image with the background transparent, or a mask",
            rgba.width, rgba.height
        )));
    }
    let Some(bb) = alpha_bbox(rgba) else {
        return Err(Error::invalid(format!(
            "trellis preprocess: no pixel of the {}×{} image has alpha > 204 (empty object)",
            rgba.width, rgba.height
        )));
    };
    let cb = crop_box(bb);
    let cropped = crop(rgba, cb)?;
    let resized = lanczos::resize(&cropped, SIDE, SIDE)?;
    Ok(TrellisInput {
        image: premultiply_to_black(&resized),
        alpha_bbox: bb,
        crop_box: cb,
    })
}
