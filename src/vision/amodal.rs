//! Amodal3R preprocessing (`preprocess_image_w_mask` + `mask_patcher` + `get_cond_w_masks`).
//!
//! Input: an RGB image and one grayscale mask of the same size, Amodal3R's convention
//! (255 background, 188 visible, 0 occluded), thresholded as upstream:
//! `v < 127` → occluded, `v > 230` → background, otherwise visible. Then:
//! 1. `occ` = occluded mask dilated once by the `k×k` elliptical kernel (k = 3: the cross
//!    `[[0,1,0],[1,1,1],[0,1,0]]`; k = 0 disables); pixels outside the image do not dilate inwards;
//! 2. `notvisible = occ ∪ background`;
//! 3. the image is blacked out where `notvisible` (visible pixels are unchanged); with
//!    [`AmodalParams::occluder_fill`] (not upstream: a model's own choice, `"occluder_fill"` of
//!    its pipeline.json) the `occ` pixels are painted that colour instead, the background stays
//!    black;
//! 4. Lanczos resize (Pillow-exact) to 518 × 518, stretched (no aspect handling);
//! 5. `vis_ratio = mask_patcher(1 − notvisible)`, `occ_ratio = mask_patcher(occ)`: 1369 values each.
//!
//! The condition for the flow model is `[4112, C]`: the 1374 DINOv2 tokens, then `vis_ratio`
//! repeated over the C channels (rows 1374..2743), then `occ_ratio` (rows 2743..4112); see
//! [`assemble_condition`].

use super::crop::{self, CropInfo, CropParams};
use super::image_io::{self, Image8};
use super::{lanczos, GRID, NUM_PATCHES, PATCH, SIDE};
use crate::{Error, Result};
use std::path::Path;

/// Mask value below which a pixel is occluded.
pub const OCCLUDED_BELOW: u8 = 127;
/// Mask value above which a pixel is background.
pub const BACKGROUND_ABOVE: u8 = 230;
/// The three values written by [`mask_from_separate`] (Amodal3R's README convention).
pub const MASK_OCCLUDED: u8 = 0;
pub const MASK_VISIBLE: u8 = 188;
pub const MASK_BACKGROUND: u8 = 255;

/// Number of DINOv2 tokens (CLS + 4 registers + 1369 patches).
pub const DINO_TOKENS: usize = 1374;
/// Rows of the Amodal3R condition: 1374 + 1369 + 1369.
pub const COND_TOKENS: usize = DINO_TOKENS + 2 * NUM_PATCHES;

/// Parameters of the Amodal3R preprocessing.
#[derive(Clone, Debug, PartialEq)]
pub struct AmodalParams {
    /// Side of the elliptical dilation kernel of the occluded mask (upstream `erode_kernel_size`,
    /// default 3; 0 disables the dilation).
    pub kernel_size: usize,
    /// `None` (upstream, and every released model): occluded pixels are blacked out like the
    /// background, so the picture does not show which edges of the visible part are occlusion
    /// boundaries. `Some(rgb)`: occluded pixels (the dilated `occ` mask) take this colour
    /// before the resize, for a model trained so (the embedded default's `"occluder_fill"`).
    pub occluder_fill: Option<[u8; 3]>,
}

impl Default for AmodalParams {
    fn default() -> Self {
        AmodalParams {
            kernel_size: 3,
            occluder_fill: None,
        }
    }
}

/// `"occluder_fill"` of a pipeline.json's args or a training config: absent = `None`, else an
/// array of three integers in 0..=255 (the colour of occluded pixels); `what` names the file
/// and key for the error.
pub fn parse_occluder_fill(v: Option<&serde_json::Value>, what: &str) -> Result<Option<[u8; 3]>> {
    let Some(v) = v else { return Ok(None) };
    let bad = || {
        Error::invalid(format!(
            "{what}: expected an array of three integers in 0..=255 (an RGB colour), got {v}"
        ))
    };
    let a = v.as_array().filter(|a| a.len() == 3).ok_or_else(bad)?;
    let mut out = [0u8; 3];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x
            .as_u64()
            .and_then(|x| u8::try_from(x).ok())
            .ok_or_else(bad)?;
    }
    Ok(Some(out))
}

/// The 0/1 masks at the input resolution, row-major `[height, width]`.
#[derive(Clone, Debug, PartialEq)]
pub struct AmodalMasks {
    pub width: usize,
    pub height: usize,
    /// The dilated occluded mask (`info.mask_occ`).
    pub occ: Vec<u8>,
    /// Dilated occluded ∪ background (`info.mask_notvisible`).
    pub notvisible: Vec<u8>,
}

/// What the networks are fed.
#[derive(Clone, Debug)]
pub struct AmodalInput {
    /// The 518 × 518 RGB image given to DINOv2 (before `/255` and ImageNet normalisation).
    pub image: Image8,
    /// Visibility ratios per 14 × 14 patch, 1369 values in row-major patch order, each k/196.
    pub vis_ratio: Vec<f32>,
    /// Occlusion ratios, same layout.
    pub occ_ratio: Vec<f32>,
    /// The masks the ratios were made from, at the (cropped) input resolution.
    pub masks: AmodalMasks,
    /// The crop applied before the steps above, if any.
    pub crop: Option<CropInfo>,
}

/// OpenCV's `getStructuringElement(MORPH_ELLIPSE, (k, k))` as a row-major `k × k` 0/1 grid.
pub fn ellipse_kernel(k: usize) -> Vec<u8> {
    let mut out = vec![0u8; k * k];
    if k == 0 {
        return out;
    }
    let r = (k / 2) as i64;
    let c = (k / 2) as i64;
    let inv_r2 = if r != 0 { 1.0 / (r * r) as f64 } else { 0.0 };
    for i in 0..k as i64 {
        let dy = i - r;
        if dy.abs() <= r {
            let dx =
                (c as f64 * (((r * r - dy * dy) as f64) * inv_r2).sqrt()).round_ties_even() as i64;
            let j1 = (c - dx).max(0);
            let j2 = (c + dx + 1).min(k as i64);
            for j in j1..j2 {
                out[(i as usize) * k + j as usize] = 1;
            }
        }
    }
    out
}

/// Binary dilation of a row-major `[h, w]` 0/1 mask by the `k × k` elliptical kernel anchored at
/// its centre `(k/2, k/2)`; pixels outside the image count as 0 (they never dilate inwards).
/// `k ≤ 1` returns the mask unchanged.
pub fn dilate(mask: &[u8], w: usize, h: usize, k: usize) -> Vec<u8> {
    if k <= 1 {
        return mask.to_vec();
    }
    let ker = ellipse_kernel(k);
    let a = (k / 2) as i64;
    let mut out = vec![0u8; w * h];
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let mut on = 0u8;
            'k: for i in 0..k as i64 {
                for j in 0..k as i64 {
                    if ker[(i as usize) * k + j as usize] == 0 {
                        continue;
                    }
                    let (sx, sy) = (x + j - a, y + i - a);
                    if sx >= 0
                        && sy >= 0
                        && sx < w as i64
                        && sy < h as i64
                        && mask[(sy as usize) * w + sx as usize] != 0
                    {
                        on = 1;
                        break 'k;
                    }
                }
            }
            out[(y as usize) * w + x as usize] = on;
        }
    }
    out
}

/// Threshold a grayscale mask (L) and build the dilated masks (steps 1–2).
pub fn masks_from_gray(mask: &Image8, kernel_size: usize) -> Result<AmodalMasks> {
    let m = if mask.channels == 1 {
        std::borrow::Cow::Borrowed(mask)
    } else {
        std::borrow::Cow::Owned(mask.to_l())
    };
    let (w, h) = (m.width, m.height);
    let occ0: Vec<u8> = m.data.iter().map(|&v| (v < OCCLUDED_BELOW) as u8).collect();
    let visible0 = m
        .data
        .iter()
        .filter(|&&v| (OCCLUDED_BELOW..=BACKGROUND_ABOVE).contains(&v))
        .count();
    if visible0 == 0 {
        return Err(Error::invalid(format!(
            "amodal mask {w}×{h}: empty visible region (no pixel with value in \
             {OCCLUDED_BELOW}..={BACKGROUND_ABOVE}; convention: 255 background, 188 visible, \
             0 occluded)"
        )));
    }
    let occ = dilate(&occ0, w, h, kernel_size);
    let notvisible: Vec<u8> = occ
        .iter()
        .zip(&m.data)
        .map(|(&o, &v)| (o != 0 || v > BACKGROUND_ABOVE) as u8)
        .collect();
    if notvisible.iter().all(|&v| v != 0) {
        return Err(Error::invalid(format!(
            "amodal mask {w}×{h}: no visible pixel is left after dilating the occluded region \
             (kernel {kernel_size})"
        )));
    }
    Ok(AmodalMasks {
        width: w,
        height: h,
        occ,
        notvisible,
    })
}

/// Combine a visible-object mask and an optional occluder mask (binary L images, value ≥ 128 =
/// on) into Amodal3R's single grayscale mask: occluder pixels → 0 (occluded; the occluder is in
/// front, so it wins where both are on), other visible pixels → 188, the rest → 255 (background).
pub fn mask_from_separate(visible: &Image8, occluder: Option<&Image8>) -> Result<Image8> {
    let v = visible.to_l();
    let o = occluder.map(|o| o.to_l());
    if let Some(o) = &o {
        if (o.width, o.height) != (v.width, v.height) {
            return Err(Error::shape(
                "amodal masks",
                format!(
                    "occluder mask is {}×{} but the visible mask is {}×{}",
                    o.width, o.height, v.width, v.height
                ),
            ));
        }
    }
    let data = (0..v.data.len())
        .map(|i| {
            if o.as_ref().is_some_and(|o| o.data[i] >= 128) {
                MASK_OCCLUDED
            } else if v.data[i] >= 128 {
                MASK_VISIBLE
            } else {
                MASK_BACKGROUND
            }
        })
        .collect();
    Image8::from_vec(v.width, v.height, 1, data)
}

/// Source index of torch's `interpolate(mode='nearest')` for output index `dst` of `n_out` from
/// `n_in` samples: `min(floor(dst·s), n_in − 1)` with `s = f32(n_in)/f32(n_out)` in f32.
pub fn nearest_index(dst: usize, n_in: usize, n_out: usize) -> usize {
    if n_in == n_out {
        return dst;
    }
    let s = n_in as f32 / n_out as f32;
    ((dst as f32 * s).floor() as usize).min(n_in - 1)
}

/// Upstream `mask_patcher` of a row-major `[h, w]` 0/1 mask: nearest resize to 518² (torch
/// floor mapping, [`nearest_index`]), then the mean of each 14 × 14 patch, 1369 values row-major
/// (patch row, then column), each exactly `f32(k)/196`.
pub fn mask_patcher(mask: &[u8], w: usize, h: usize) -> Vec<f32> {
    let cols: Vec<usize> = (0..SIDE).map(|j| nearest_index(j, w, SIDE)).collect();
    let rows: Vec<usize> = (0..SIDE).map(|i| nearest_index(i, h, SIDE)).collect();
    let mut counts = vec![0u32; NUM_PATCHES];
    for (i, &sy) in rows.iter().enumerate() {
        for (j, &sx) in cols.iter().enumerate() {
            if mask[sy * w + sx] != 0 {
                counts[(i / PATCH) * GRID + j / PATCH] += 1;
            }
        }
    }
    counts
        .iter()
        .map(|&k| k as f32 / (PATCH * PATCH) as f32)
        .collect()
}

/// Steps 1–5 on an RGB image (L is converted as Pillow's `convert('RGB')`; RGBA is processed in
/// four channels as upstream does, then converted, except with a crop, which drops alpha first)
/// and a grayscale mask of the same size; `crop_params`: the visible-part crop applied first
/// (see [`crop`]).
pub fn preprocess(
    rgb: &Image8,
    mask: &Image8,
    params: &AmodalParams,
    crop_params: Option<&CropParams>,
) -> Result<AmodalInput> {
    if (rgb.width, rgb.height) != (mask.width, mask.height) {
        return Err(Error::shape(
            "amodal preprocess",
            format!(
                "the mask is {}×{} but the image is {}×{} (W×H); they must be the same size",
                mask.width, mask.height, rgb.width, rgb.height
            ),
        ));
    }
    let mask = mask.to_l();
    let (img, mask, crop_info) = match crop_params {
        Some(p) => {
            let (r, m, info) = crop::visible_crop(&rgb.to_rgb(), &mask, p)?;
            (r, m, Some(info))
        }
        // RGBA is kept as upstream keeps it: blacked out in all four channels, resized through
        // Pillow's premultiplied round trip, then `convert('RGB')`. L becomes RGB.
        None if rgb.channels == 4 => (rgb.clone(), mask, None),
        None => (rgb.to_rgb(), mask, None),
    };
    let masks = masks_from_gray(&mask, params.kernel_size)?;
    let mut black = img;
    let c = black.channels;
    for ((p, &nv), &occ) in black
        .data
        .chunks_exact_mut(c)
        .zip(&masks.notvisible)
        .zip(&masks.occ)
    {
        if nv != 0 {
            match params.occluder_fill {
                // the image is RGB or RGBA here (L was converted above): alpha opaque
                Some(rgb) if occ != 0 => {
                    p[..3].copy_from_slice(&rgb);
                    p[3..].fill(255);
                }
                _ => p.fill(0),
            }
        }
    }
    let image = lanczos::resize(&black, SIDE, SIDE)?.to_rgb();
    let visible: Vec<u8> = masks.notvisible.iter().map(|&v| 1 - v).collect();
    let vis_ratio = mask_patcher(&visible, masks.width, masks.height);
    let occ_ratio = mask_patcher(&masks.occ, masks.width, masks.height);
    Ok(AmodalInput {
        image,
        vis_ratio,
        occ_ratio,
        masks,
        crop: crop_info,
    })
}

/// [`preprocess`] from files: the image (`Image.open(rgb)`: L, RGB or RGBA as stored) and the mask
/// (`convert('L')`); errors name the files.
pub fn preprocess_files(
    rgb_path: &Path,
    mask_path: &Path,
    params: &AmodalParams,
    crop_params: Option<&CropParams>,
) -> Result<AmodalInput> {
    let rgb = image_io::load_image(rgb_path)?;
    let mask = image_io::load_l(mask_path)?;
    preprocess(&rgb, &mask, params, crop_params).map_err(|e| {
        Error::invalid(format!(
            "{} + mask {}: {e}",
            rgb_path.display(),
            mask_path.display()
        ))
    })
}

/// The Amodal3R condition `[4112, C]` row-major: rows 0..1374 = `dino_tokens` (`[1374, C]`, the
/// layer-normed DINOv2 tokens), rows 1374..2743 = `vis[r]` in every channel, rows 2743..4112 =
/// `occ[r]` in every channel.
pub fn assemble_condition(
    dino_tokens: &[f32],
    vis: &[f32],
    occ: &[f32],
    channels: usize,
) -> Result<Vec<f32>> {
    if channels == 0 || dino_tokens.len() != DINO_TOKENS * channels {
        return Err(Error::shape(
            "assemble_condition",
            format!(
                "dino tokens have {} values, expected [{DINO_TOKENS}, {channels}]",
                dino_tokens.len()
            ),
        ));
    }
    if vis.len() != NUM_PATCHES || occ.len() != NUM_PATCHES {
        return Err(Error::shape(
            "assemble_condition",
            format!(
                "vis {} / occ {} ratios, expected {NUM_PATCHES} each",
                vis.len(),
                occ.len()
            ),
        ));
    }
    let mut out = Vec::with_capacity(COND_TOKENS * channels);
    out.extend_from_slice(dino_tokens);
    for &r in vis.iter().chain(occ) {
        out.extend(std::iter::repeat_n(r, channels));
    }
    Ok(out)
}

/// Write what the networks see into `dir`: `input_image.png` (the 518² RGB image),
/// `input_visible.png` and `input_occluded.png` (the 0/1 masks nearest-resized to 518² as the
/// patcher sees them, written 0/255) and `input_mask.png` (the cropped grayscale mask at its own
/// resolution: 0 occluded, 188 visible, 255 background, after dilation). Returns the paths.
pub fn save_inputs(input: &AmodalInput, dir: &Path) -> Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let m = &input.masks;
    let resized = |src: &dyn Fn(usize) -> bool| -> Image8 {
        let mut data = vec![0u8; SIDE * SIDE];
        for i in 0..SIDE {
            let sy = nearest_index(i, m.height, SIDE);
            for j in 0..SIDE {
                let sx = nearest_index(j, m.width, SIDE);
                data[i * SIDE + j] = if src(sy * m.width + sx) { 255 } else { 0 };
            }
        }
        Image8 {
            width: SIDE,
            height: SIDE,
            channels: 1,
            data,
        }
    };
    let vis = resized(&|k| m.notvisible[k] == 0);
    let occ = resized(&|k| m.occ[k] != 0);
    let gray = Image8 {
        width: m.width,
        height: m.height,
        channels: 1,
        data: (0..m.width * m.height)
            .map(|k| {
                if m.occ[k] != 0 {
                    MASK_OCCLUDED
                } else if m.notvisible[k] != 0 {
                    MASK_BACKGROUND
                } else {
                    MASK_VISIBLE
                }
            })
            .collect(),
    };
    let mut paths = Vec::new();
    for (name, img) in [
        ("input_image.png", &input.image),
        ("input_visible.png", &vis),
        ("input_occluded.png", &occ),
        ("input_mask.png", &gray),
    ] {
        let p = dir.join(name);
        image_io::save_png(img, &p)?;
        paths.push(p);
    }
    Ok(paths)
}
