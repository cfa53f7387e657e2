//! **Background carving** for models that generate in the view frame
//! ([`crate::pipeline::GeneratorFrame::View`]): the voxels that the picture shows as background
//! cannot hold the object, so their occupancy logits are pushed below the meshing level.
//!
//! In the view frame every voxel projects to a fixed pixel. A voxel centre `q` (voxel
//! `(i, j, k)` of an `R³` grid: `q = ((i + ½)/R − ½, (j + ½)/R − ½, (k + ½)/R − ½)`, x = image
//! right, y = depth, z = image up) maps back through the visible-part crop's 3D similarity `S`
//! ([`crate::synthetic::scene::visible_crop_similarity`], the identity without a crop) to
//! `p = S⁻¹(q)`, which the view frame's reference camera (TRELLIS camera at yaw −90°, pitch 0,
//! radius 2, FoV 40°, over the input image's `W × H`; identity view rotation) projects to the
//! input pixel `x`; the crop maps `x` to the canvas pixel `u = s·x + d` where the masks live
//! ([`AmodalMasks`]: dilated occluded mask `occ`, `notvisible` = occluded ∪ background).
//!
//! Along the ray through a background pixel (`notvisible ∧ ¬occ`) the camera sees nothing, so
//! an object there would have shown. A voxel is carved when every canvas pixel within `margin`
//! of `u` (a `(2·margin + 1)²` box; the margin absorbs the masks' resampling and edge pixels) is
//! background **and** `x` lies inside the input image (outside it, or outside the canvas, the
//! picture says nothing). The test is at the voxel's centre, as the training targets'
//! voxelisation is (a voxel is occupied when its centre is inside the mesh, and every point
//! inside projects into the amodal silhouette ⊂ visible ∪ occluded).
//!
//! `S` is the similarity the training targets and `bench synthetic` use (a weak-perspective
//! model of the 2D crop), so `S⁻¹(q)` is the point as the camera saw it, and projecting it with
//! the perspective camera into the input image and then through the 2D crop is exact. Projecting
//! `q` straight onto the canvas would carry the crop's weak-perspective error (a few voxels for
//! large crop shifts). The GT voxelised in the generator frame is never carved (tested in
//! `tests/silhouette_carve.rs`).

use super::amodal::{AmodalInput, AmodalMasks};
use super::crop::CropInfo;
use crate::geometry::Similarity;
use crate::render::camera::{Camera, TRELLIS_RADIUS};
use crate::{Error, Result};

/// Logit a carved voxel is capped at by default (`min(logit, −CARVE_LOGIT)`).
pub const CARVE_LOGIT: f32 = 2.0;
/// Default margin in canvas pixels.
pub const CARVE_MARGIN: usize = 1;

/// The settings of background carving: pipeline.json's `args.background_carving`
/// (`{"margin": 1, "logit": 2.0}`, both optional) or [`CarveParams::default`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarveParams {
    /// Half-width in canvas pixels of the box that must be all background.
    pub margin: usize,
    /// Carved logits become `min(logit, −logit_cap)`.
    pub logit: f32,
}

impl Default for CarveParams {
    fn default() -> Self {
        CarveParams {
            margin: CARVE_MARGIN,
            logit: CARVE_LOGIT,
        }
    }
}

impl CarveParams {
    /// Check the values (margin ≤ 64 pixels, cap finite and ≥ 0).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.margin > 64 {
            return Err(format!(
                "background carving: margin {} pixels (at most 64)",
                self.margin
            ));
        }
        if !(self.logit.is_finite() && self.logit >= 0.0) {
            return Err(format!(
                "background carving: the logit cap must be finite and ≥ 0, got {}",
                self.logit
            ));
        }
        Ok(())
    }

    /// From `args.background_carving` of a pipeline.json: an object with optional `margin`
    /// (integer) and `logit` (number); other keys are refused.
    pub fn from_json(v: &serde_json::Value) -> std::result::Result<CarveParams, String> {
        let obj = v.as_object().ok_or_else(|| {
            format!("\"background_carving\" must be an object like {{\"margin\": 1, \"logit\": 2.0}}, got {v}")
        })?;
        let mut p = CarveParams::default();
        for (k, x) in obj {
            match k.as_str() {
                "margin" => {
                    p.margin = x.as_u64().ok_or_else(|| {
                        format!(
                            "background_carving.margin must be a whole number of pixels, got {x}"
                        )
                    })? as usize
                }
                "logit" => {
                    p.logit = x.as_f64().ok_or_else(|| {
                        format!("background_carving.logit must be a number, got {x}")
                    })? as f32
                }
                o => {
                    return Err(format!(
                        "background_carving: unknown key {o:?} (margin, logit)"
                    ))
                }
            }
        }
        p.validate()?;
        Ok(p)
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({"margin": self.margin, "logit": self.logit})
    }
}

/// The background voxels of one picture at one grid resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct BackgroundVoxels {
    /// Grid side `R`.
    pub res: usize,
    /// `[R³]`, row `(i·R + j)·R + k`: true = the picture shows background along the voxel's ray.
    pub carved: Vec<bool>,
    /// Logits of carved voxels become `min(logit, −cap)`.
    pub cap: f32,
}

impl BackgroundVoxels {
    /// How many voxels are carved.
    pub fn count(&self) -> usize {
        self.carved.iter().filter(|&&c| c).count()
    }

    /// Cap the carved voxels of `logits` (`[R³]`, same layout); returns the voxels it emptied
    /// (carved and occupied, logit > 0, before).
    pub fn apply(&self, logits: &mut [f32]) -> Result<Vec<bool>> {
        if logits.len() != self.carved.len() {
            return Err(Error::shape(
                "background carving",
                format!(
                    "{} occupancy logits, but the carving grid is {}³ = {}",
                    logits.len(),
                    self.res,
                    self.carved.len()
                ),
            ));
        }
        let mut removed = vec![false; logits.len()];
        for ((l, &c), r) in logits.iter_mut().zip(&self.carved).zip(&mut removed) {
            if c {
                *r = *l > 0.0;
                *l = l.min(-self.cap);
            }
        }
        Ok(removed)
    }
}

/// What background carving needs of one picture: its masks on the canvas, the crop that made
/// the canvas, the input image's size, the margin (canvas pixels) and the logit cap.
#[derive(Clone, Debug, PartialEq)]
pub struct BackgroundPicture {
    pub masks: AmodalMasks,
    pub crop: Option<CropInfo>,
    /// `(W, H)` of the input image.
    pub input_size: (usize, usize),
    pub margin: usize,
    pub cap: f32,
}

impl BackgroundPicture {
    /// From a preprocessed Amodal3R input (the input image's size is the crop's input size, or
    /// the masks' without a crop) and the carving settings.
    pub fn new(a: &AmodalInput, p: CarveParams) -> Result<BackgroundPicture> {
        let m = &a.masks;
        if m.occ.len() != m.width * m.height || m.notvisible.len() != m.occ.len() {
            return Err(Error::invalid(format!(
                "background carving: masks {}×{} with {} / {} values",
                m.width,
                m.height,
                m.occ.len(),
                m.notvisible.len()
            )));
        }
        p.validate().map_err(Error::invalid)?;
        let input_size = match &a.crop {
            Some(ci) => ci.input_size,
            None => (m.width, m.height),
        };
        Ok(BackgroundPicture {
            masks: m.clone(),
            crop: a.crop.clone(),
            input_size,
            margin: p.margin,
            cap: p.logit,
        })
    }

    /// The reference camera over the input image and the crop's 3D similarity `S` (the
    /// identity without a crop): generator frame = `S(camera's view frame)`.
    fn camera_and_crop(&self) -> Result<(Camera, Similarity)> {
        let cam = Camera::view_frame_reference(self.input_size.0, self.input_size.1)?;
        let sim = match &self.crop {
            Some(ci) => crate::synthetic::scene::visible_crop_similarity(&cam, ci),
            None => Similarity::IDENTITY,
        };
        Ok((cam, sim))
    }

    /// The background voxels of the module doc at grid side `res`.
    pub fn voxels(&self, res: usize) -> Result<BackgroundVoxels> {
        let (m, margin, cap) = (&self.masks, self.margin, self.cap);
        let (w, h) = self.input_size;
        if res == 0 || res > 512 {
            return Err(Error::invalid(format!(
                "background carving: grid side {res} must be in 1..=512"
            )));
        }
        let (cam, sim) = self.camera_and_crop()?;
        let canvas_of = self.crop.as_ref();
        let inv = sim.inverse();
        // summed-area table of the pixels that may show the object (not background)
        let (mw, mh) = (m.width, m.height);
        let mut sat = vec![0u32; (mw + 1) * (mh + 1)];
        for y in 0..mh {
            let mut row = 0u32;
            for x in 0..mw {
                let i = y * mw + x;
                let background = m.notvisible[i] != 0 && m.occ[i] == 0;
                row += u32::from(!background);
                sat[(y + 1) * (mw + 1) + x + 1] = sat[y * (mw + 1) + x + 1] + row;
            }
        }
        let possible_in = |x0: usize, y0: usize, x1: usize, y1: usize| -> u32 {
            // inclusive box
            let s = |x: usize, y: usize| sat[y * (mw + 1) + x];
            s(x1 + 1, y1 + 1) + s(x0, y0) - s(x0, y1 + 1) - s(x1 + 1, y0)
        };
        let rf = res as f32;
        let mut carved = vec![false; res * res * res];
        for i in 0..res {
            for j in 0..res {
                for k in 0..res {
                    let c = |v: usize| (v as f32 + 0.5) / rf - 0.5;
                    let q = glam::Vec3::new(c(i), c(j), c(k));
                    let Some(px) = cam.project(inv.apply(q)) else {
                        continue;
                    };
                    let (x, y) = (px.x as f64, px.y as f64);
                    if !(x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64) {
                        continue;
                    }
                    let (u, v) = match canvas_of {
                        Some(ci) => ci.map(x, y),
                        None => (x, y),
                    };
                    let (u, v) = (u.floor(), v.floor());
                    let mg = margin as f64;
                    if !(u - mg >= 0.0 && v - mg >= 0.0 && u + mg < mw as f64 && v + mg < mh as f64)
                    {
                        continue;
                    }
                    let (u, v) = (u as usize, v as usize);
                    if possible_in(u - margin, v - margin, u + margin, v + margin) == 0 {
                        carved[(i * res + j) * res + k] = true;
                    }
                }
            }
        }
        Ok(BackgroundVoxels { res, carved, cap })
    }
}

impl BackgroundPicture {
    /// How well `logits` (`[R³]` in the generator frame) cover the visible part of the
    /// picture: of every `stride`-th visible canvas pixel (rows and columns), how many there
    /// are and how many have a ray (from the reference camera through the pixel's centre,
    /// depth 2 ± 1.2, 192 samples, mapped through the crop's `S`) that meets no occupied voxel
    /// (logit > 0). A complete object leaves none.
    pub fn visible_rays_missed(&self, logits: &[f32], stride: usize) -> Result<(usize, usize)> {
        let res = (logits.len() as f64).cbrt().round() as usize;
        if res * res * res != logits.len() || res == 0 {
            return Err(Error::shape(
                "visible rays",
                format!("{} logits are not a cubic grid", logits.len()),
            ));
        }
        let (cam, sim) = self.camera_and_crop()?;
        let m = &self.masks;
        let rf = res as f32;
        let idx = |c: f32| {
            let t = ((c + 0.5) * rf).floor();
            (t >= 0.0 && t < rf).then_some(t as usize)
        };
        let (mut rays, mut missed) = (0, 0);
        for v in (0..m.height).step_by(stride.max(1)) {
            for u in (0..m.width).step_by(stride.max(1)) {
                if m.notvisible[v * m.width + u] != 0 {
                    continue;
                }
                let (x, y) = match &self.crop {
                    Some(ci) => (
                        ((u as f64 + 0.5) - ci.shift.0 as f64) / ci.scale.0,
                        ((v as f64 + 0.5) - ci.shift.1 as f64) / ci.scale.1,
                    ),
                    None => (u as f64 + 0.5, v as f64 + 0.5),
                };
                rays += 1;
                let hit = (0..192).any(|s| {
                    let z = TRELLIS_RADIUS - 1.2 + 2.4 * (s as f32 + 0.5) / 192.0;
                    let q = sim.apply(cam.unproject(x as f32, y as f32, z));
                    matches!((idx(q.x), idx(q.y), idx(q.z)),
                        (Some(i), Some(j), Some(k)) if logits[(i * res + j) * res + k] > 0.0)
                });
                if !hit {
                    missed += 1;
                }
            }
        }
        Ok((rays, missed))
    }
}

/// `--carve auto|on|off` of `reconstruct` and `bench synthetic`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum CarveMode {
    /// As the model folder says (`args.background_carving` present = on).
    #[default]
    Auto,
    /// On, with the folder's settings or the defaults; the model must generate in the view frame.
    On,
    Off,
}

impl CarveMode {
    pub fn parse(s: &str) -> Result<CarveMode> {
        match s {
            "auto" => Ok(CarveMode::Auto),
            "on" => Ok(CarveMode::On),
            "off" => Ok(CarveMode::Off),
            o => Err(Error::usage(format!(
                "--carve {o:?}: expected auto, on or off"
            ))),
        }
    }

    /// The settings to carve with, for a model folder whose pipeline.json (`pj`, for messages)
    /// gives `folder` and whose generator frame is `view` or not; `None` = no carving.
    pub fn resolve(
        self,
        folder: Option<CarveParams>,
        view_frame: bool,
        pj: &std::path::Path,
    ) -> Result<Option<CarveParams>> {
        match self {
            CarveMode::Off => Ok(None),
            CarveMode::Auto => Ok(folder),
            CarveMode::On if !view_frame => Err(Error::usage(format!(
                "--carve on: the model generates in the object frame ({} has no \"frame\": \
                 \"view\"), where voxels do not project to fixed pixels",
                pj.display()
            ))),
            CarveMode::On => Ok(Some(folder.unwrap_or_default())),
        }
    }
}
