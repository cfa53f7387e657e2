//! Image front end: image and mask loading, TRELLIS / Amodal3R preprocessing, the visible-part
//! crop, patch ratios.
//!
//! - [`image_io`]: [`Image8`] (interleaved u8 L/RGB/RGBA), PNG load/save with Pillow's conversions;
//! - [`lanczos`]: Pillow-exact 8-bit Lanczos resize;
//! - [`trellis`]: TRELLIS `preprocess_image` (alpha bbox crop ×1.2, 518², premultiplied to black);
//! - [`amodal`]: Amodal3R `preprocess_image_w_mask` + `mask_patcher` + the 4112-token condition;
//! - [`crop`]: the visible-part-based crop (method.md §4), applied before the Amodal3R steps.
//!
//! The image fed to DINOv2 is then [`imagenet_normalize`]d: `[3, 518, 518]` f32.

pub mod amodal;
pub mod crop;
pub mod image_io;
pub mod lanczos;
pub mod silhouette;
pub mod trellis;

pub use image_io::Image8;

/// The side of the image DINOv2 receives (37 patches of 14).
pub const SIDE: usize = 518;
/// DINOv2 patch size.
pub const PATCH: usize = 14;
/// Patches per side: 518 / 14.
pub const GRID: usize = SIDE / PATCH;
/// Number of patch tokens: 37².
pub const NUM_PATCHES: usize = GRID * GRID;

/// ImageNet mean (R, G, B) used by TRELLIS / Amodal3R `encode_image`.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet std (R, G, B).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// An RGB (or L / RGBA: converted as Pillow's `convert('RGB')`) image as planar CHW f32 in
/// [0, 1]: `out[c·H·W + y·W + x] = f32(v)/255`. Shape `[3, H, W]`.
pub fn to_chw_unit(img: &Image8) -> Vec<f32> {
    let rgb = if img.channels == 3 {
        std::borrow::Cow::Borrowed(img)
    } else {
        std::borrow::Cow::Owned(img.to_rgb())
    };
    let n = rgb.width * rgb.height;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in rgb.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * n + i] = p[c] as f32 / 255.0;
        }
    }
    out
}

/// [`to_chw_unit`] then torchvision `Normalize(IMAGENET_MEAN, IMAGENET_STD)`:
/// `(f32(v)/255 − mean_c) / std_c`, shape `[3, H, W]`: what DINOv2 receives.
pub fn imagenet_normalize(img: &Image8) -> Vec<f32> {
    let mut x = to_chw_unit(img);
    let n = img.width * img.height;
    for c in 0..3 {
        for v in &mut x[c * n..(c + 1) * n] {
            *v = (*v - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    x
}
