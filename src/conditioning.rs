//! Image + masks → the flow model's condition tokens (issue 3's pipeline):
//!
//! - Amodal3R models (`SparseStructureFlowModelMaskAsCondWeighted`): the Amodal3R preprocessing
//!   ([`crate::vision::amodal`], optionally after the visible-part crop of method.md §4), DINOv2
//!   tokens (non-affine LayerNorm of `x_prenorm`, eps 1e-5) and the visibility / occlusion ratio
//!   tokens → `[1, 4112, C]`.
//! - TRELLIS models: the visible mask becomes the alpha channel, then TRELLIS's preprocessing
//!   (alpha bbox > 204, ×1.2 square crop, 518² Lanczos, premultiplied to black) → `[1, 1374, C]`.
//!
//! All host-side work (decoding, preprocessing, reading and checking the DINOv2 weights) happens
//! in [`prepare_image_inputs`] before any GPU work.

use crate::backend::Backend;
use crate::models::dinov2::{Dinov2, Dinov2Weights};
use crate::vision::amodal::{self, AmodalInput, AmodalParams};
use crate::vision::crop::CropParams;
use crate::vision::image_io::{load_image, load_l, save_png, Image8};
use crate::vision::{imagenet_normalize, trellis, SIDE};
use crate::{Error, Result};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Where the masks come from.
#[derive(Clone, Debug)]
pub enum MaskSource {
    /// One grayscale mask in Amodal3R's convention: < 127 occluded, > 230 background, else visible.
    Gray(PathBuf),
    /// A visible-part mask (> 127 = visible) and an optional occluder mask (> 127 = occluder).
    Separate {
        visible: PathBuf,
        occluder: Option<PathBuf>,
    },
}

/// Image-side options of `reconstruct`.
#[derive(Clone, Debug)]
pub struct ImageOptions {
    pub image: PathBuf,
    pub masks: MaskSource,
    /// `Some` = the visible-part crop (`--crop visible`, the default); `None` = `--crop none`.
    pub crop: Option<CropParams>,
    /// Dilation kernel of the occluded mask (Amodal3R's `erode_kernel_size`, default 3).
    pub kernel_size: usize,
    /// The model's `"occluder_fill"` ([`AmodalParams::occluder_fill`]; `None` for every released
    /// model).
    pub occluder_fill: Option<[u8; 3]>,
}

/// Host-side preprocessed inputs, ready for DINOv2.
pub struct ImageInputs {
    /// The 518² RGB image fed to DINOv2.
    pub fed: Image8,
    /// The Amodal3R ratios and masks (Amodal3R models).
    pub amodal: Option<AmodalInput>,
    /// What the report records about the preprocessing.
    pub report: serde_json::Value,
}

fn load_mask(path: &Path) -> Result<Image8> {
    load_l(path)
}

/// Binary mask (> 127) as a 0/255 L image.
fn binarise(m: &Image8) -> Result<Image8> {
    let l = m.to_l();
    Image8::from_vec(
        l.width,
        l.height,
        1,
        l.data
            .iter()
            .map(|&v| if v > 127 { 255 } else { 0 })
            .collect(),
    )
}

/// Decode and preprocess (no GPU work). `amodal` selects the Amodal3R path.
pub fn prepare_image_inputs(o: &ImageOptions, amodal: bool) -> Result<ImageInputs> {
    let rgb = load_image(&o.image)?;
    let gray = match &o.masks {
        MaskSource::Gray(p) => load_mask(p)?,
        MaskSource::Separate { visible, occluder } => {
            let v = binarise(&load_mask(visible)?)?;
            let occ = occluder
                .as_ref()
                .map(|p| load_mask(p).and_then(|m| binarise(&m)))
                .transpose()?;
            if (v.width, v.height) != (rgb.width, rgb.height) {
                return Err(Error::format(
                    visible,
                    format!(
                        "mask is {}×{} but the image {} is {}×{}",
                        v.width,
                        v.height,
                        o.image.display(),
                        rgb.width,
                        rgb.height
                    ),
                ));
            }
            amodal::mask_from_separate(&v, occ.as_ref())?
        }
    };
    let mask_path = match &o.masks {
        MaskSource::Gray(p) => p.clone(),
        MaskSource::Separate { visible, .. } => visible.clone(),
    };
    if (gray.width, gray.height) != (rgb.width, rgb.height) {
        return Err(Error::format(
            &mask_path,
            format!(
                "mask is {}×{} but the image {} is {}×{}; they must be the same size",
                gray.width,
                gray.height,
                o.image.display(),
                rgb.width,
                rgb.height
            ),
        ));
    }
    let visible_px = gray
        .to_l()
        .data
        .iter()
        .filter(|&&v| (127..=230).contains(&v))
        .count();
    if visible_px == 0 {
        return Err(Error::format(
            &mask_path,
            "the visible region is empty (no pixel in 127..=230 for a gray mask, or > 127 in the visible mask)",
        ));
    }
    if amodal {
        let params = AmodalParams {
            kernel_size: o.kernel_size,
            occluder_fill: o.occluder_fill,
        };
        let input = amodal::preprocess(&rgb, &gray, &params, o.crop.as_ref())?;
        if input.vis_ratio.iter().all(|&v| v == 0.0) {
            return Err(Error::format(
                &mask_path,
                "no visible pixel is left after dilating the occluded region",
            ));
        }
        let crop = input.crop.as_ref().map(|c| {
            json!({"fraction": c.params.fraction, "left_offset": c.params.left_offset, "out_size": c.params.out_size,
                   "scale": [c.scale.0, c.scale.1], "shift": [c.shift.0, c.shift.1],
                   "visible_bbox": c.visible_bbox, "crop_box": c.crop_box})
        });
        let report = json!({
            "path": "amodal3r",
            "image": o.image.display().to_string(),
            "input_size": [rgb.width, rgb.height],
            "kernel_size": o.kernel_size,
            "occluder_fill": o.occluder_fill,
            "crop": crop,
            "visible_patches": input.vis_ratio.iter().filter(|&&v| v > 0.0).count(),
            "occluded_patches": input.occ_ratio.iter().filter(|&&v| v > 0.0).count(),
        });
        Ok(ImageInputs {
            fed: input.image.clone(),
            amodal: Some(input),
            report,
        })
    } else {
        // TRELLIS: visible mask as alpha (gray convention: visible = 127..=230)
        let l = gray.to_l();
        let alpha = Image8::from_vec(
            l.width,
            l.height,
            1,
            l.data
                .iter()
                .map(|&v| if (127..=230).contains(&v) { 255 } else { 0 })
                .collect(),
        )?;
        let rgba = trellis::rgba_from_mask(&rgb, &alpha)?;
        let t = trellis::preprocess(&rgba)?;
        let report = json!({
            "path": "trellis",
            "image": o.image.display().to_string(),
            "input_size": [rgb.width, rgb.height],
            "alpha_bbox": t.alpha_bbox,
            "crop_box": t.crop_box,
        });
        Ok(ImageInputs {
            fed: t.image,
            amodal: None,
            report,
        })
    }
}

/// The DINOv2 weights for a model folder: `override_path`, else the first of
/// `<dir>/dinov2_vitl14_reg4_pretrain.pth`, `<dir>/dinov2_vitl14_reg4_pretrain.safetensors`,
/// `<dir>/<image_cond_model>.safetensors`, `<dir>/<image_cond_model>.pth`,
/// `<dir>/dinov2-with-registers-large/` (Hugging Face layout).
pub fn find_dinov2(
    model_dir: &Path,
    image_cond_model: Option<&str>,
    override_path: Option<&Path>,
) -> Result<PathBuf> {
    if let Some(p) = override_path {
        return Ok(p.to_path_buf());
    }
    let name = image_cond_model.unwrap_or("dinov2_vitl14_reg");
    let cands = [
        model_dir.join("dinov2_vitl14_reg4_pretrain.pth"),
        model_dir.join("dinov2_vitl14_reg4_pretrain.safetensors"),
        model_dir.join(format!("{name}.safetensors")),
        model_dir.join(format!("{name}.pth")),
        model_dir.join("dinov2-with-registers-large"),
    ];
    cands.iter().find(|p| p.exists()).cloned().ok_or_else(|| {
        Error::invalid(format!(
            "no DINOv2 weights for image_cond_model {name:?} in {}: looked for {}; pass --dinov2 PATH \
             (the torch-hub .pth, a converted .safetensors, or a Hugging Face folder)",
            model_dir.display(),
            cands.iter().map(|p| p.file_name().unwrap_or_default().to_string_lossy().to_string()).collect::<Vec<_>>().join(", ")
        ))
    })
}

/// DINOv2 tokens and, for Amodal3R, the mask tokens → `(cond, [1, N, C])`.
pub fn image_condition<B: Backend>(
    be: &B,
    dino: &Dinov2<B>,
    inputs: &ImageInputs,
) -> Result<(Vec<f32>, Vec<usize>)> {
    if dino.cfg.img_size != SIDE {
        return Err(Error::invalid(format!(
            "DINOv2 weights are for {}² images; the pipeline feeds {SIDE}²",
            dino.cfg.img_size
        )));
    }
    let img = imagenet_normalize(&inputs.fed);
    let c = dino.cfg.embed_dim;
    let tokens = be.download(&dino.condition(be, &img, SIDE)?)?;
    match &inputs.amodal {
        Some(a) => {
            let cond = amodal::assemble_condition(&tokens, &a.vis_ratio, &a.occ_ratio, c)?;
            let n = cond.len() / c;
            Ok((cond, vec![1, n, c]))
        }
        None => {
            let n = tokens.len() / c;
            Ok((tokens, vec![1, n, c]))
        }
    }
}

/// Write what the networks saw: the 518² image and, for Amodal3R, the masks.
pub fn save_inputs(inputs: &ImageInputs, dir: &Path) -> Result<Vec<PathBuf>> {
    match &inputs.amodal {
        Some(a) => amodal::save_inputs(a, dir),
        None => {
            let p = dir.join("input_image.png");
            save_png(&inputs.fed, &p)?;
            Ok(vec![p])
        }
    }
}

/// Open and check DINOv2 weights (host only).
pub fn open_dinov2(path: &Path) -> Result<Dinov2Weights> {
    Dinov2Weights::open(path)
}
