//! Procedural training samples for the embedded default model (issue 6): a random household
//! shape ([`crate::shapes`]), its occupancy grid, one render at a seeded TRELLIS view
//! ([`crate::render`]: radius 2, FoV 40°, Z up, black background), a random occluder painted
//! black, and Amodal3R's preprocessing of image + gray mask ([`crate::vision::amodal`]) — i.e.
//! exactly what `reconstruct` feeds the image encoder and the flow model at inference.
//!
//! Occupancy follows TRELLIS's sparse-structure data by default: the voxels the surface passes
//! through (`surface = true`; TRELLIS voxelises the mesh surface into its 64³ grid), indexed
//! `x·R² + y·R + z` with voxel centres `(i + 0.5)/R − 0.5`. `surface = false` gives solid grids.

pub mod household;

use crate::geometry::rng::Rng;
use crate::render::camera::{trellis_view, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
use crate::render::{Camera, Renderer, SceneObject};
use crate::shapes::occluders::{occlude, OccluderParams};
use crate::shapes::{occupancy, random_object, surface_occupancy, ShapeKind, ShapeParams};
use crate::vision::amodal::{self, AmodalInput, AmodalParams};
use crate::vision::Image8;
use crate::{Error, Result};

/// What a sample looks like.
#[derive(Clone, Debug)]
pub struct DataConfig {
    /// Occupancy resolution (the VAE decoder's output side).
    pub res: usize,
    /// Render side in pixels (518 = the DINOv2 input, no resize).
    pub side: usize,
    /// Surface voxels (TRELLIS) or solid occupancy.
    pub surface: bool,
    pub shapes: ShapeParams,
    pub occluders: OccluderParams,
    /// Amodal3R's dilation kernel of the occluded mask.
    pub kernel_size: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            res: 32,
            side: 518,
            surface: true,
            shapes: ShapeParams::default(),
            occluders: OccluderParams::default(),
            kernel_size: 3,
        }
    }
}

/// One training sample.
#[derive(Clone, Debug)]
pub struct Sample {
    pub kind: ShapeKind,
    /// `[res³]` 0/1.
    pub occupancy: Vec<f32>,
    /// The preprocessed image (518², occluder black) and the per-patch visibility/occlusion
    /// ratios, as at inference.
    pub input: AmodalInput,
    /// Camera yaw and pitch (radians).
    pub view: (f32, f32),
}

/// Draw one sample: shape, occupancy, render, occluder, Amodal3R preprocessing. Retries a few
/// views when a draw leaves nothing usable (e.g. an occluder the visible-fraction rule rejects).
pub fn sample(rng: &mut Rng, cfg: &DataConfig, renderer: &Renderer<'_>) -> Result<Sample> {
    let obj = random_object(rng, &cfg.shapes)?;
    let occ = if cfg.surface {
        surface_occupancy(&obj.mesh, cfg.res)?
    } else {
        occupancy(&obj.mesh, cfg.res)?
    };
    let mut last = None;
    for _ in 0..8 {
        let view = trellis_view(rng.next_u64());
        let cam = Camera::trellis(
            view.0,
            view.1,
            TRELLIS_RADIUS,
            TRELLIS_FOV_DEG,
            cfg.side,
            cfg.side,
        )?;
        let frame = renderer.render(
            &cam,
            &[SceneObject {
                mesh: &obj.mesh,
                colour: obj.colour,
                id: 1,
            }],
        )?;
        let object: Vec<bool> = frame.mask.iter().map(|&m| m != 0).collect();
        let o = match occlude(rng, &object, cfg.side, cfg.side, &cfg.occluders) {
            Ok(o) => o,
            Err(e) => {
                last = Some(e);
                continue;
            }
        };
        let mut rgb = frame.rgb.clone();
        for (i, &hidden) in o.occluder.iter().enumerate() {
            if hidden {
                rgb[3 * i..3 * i + 3].fill(0);
            }
        }
        let img = Image8::from_vec(cfg.side, cfg.side, 3, rgb)?;
        let gray = o.gray_mask()?;
        let params = AmodalParams {
            kernel_size: cfg.kernel_size,
            ..Default::default()
        };
        match amodal::preprocess(&img, &gray, &params, None) {
            Ok(input) if input.vis_ratio.iter().any(|&v| v > 0.0) => {
                return Ok(Sample {
                    kind: obj.kind,
                    occupancy: occ,
                    input,
                    view,
                })
            }
            Ok(_) => last = Some(Error::invalid("no visible patch after dilation")),
            Err(e) => last = Some(e),
        }
    }
    Err(Error::invalid(format!(
        "dataset: no usable view of a {} in 8 tries ({})",
        obj.kind.name(),
        last.map(|e| e.to_string()).unwrap_or_default()
    )))
}

/// A fixed set of samples drawn once (rendering and preprocessing cost far more than a tiny
/// model's training step, so epochs reuse them).
pub fn draw(n: usize, seed: u64, cfg: &DataConfig, renderer: &Renderer<'_>) -> Result<Vec<Sample>> {
    let mut rng = Rng::new(seed);
    (0..n).map(|_| sample(&mut rng, cfg, renderer)).collect()
}

/// [`crate::train::Dataset`] over procedural household shapes: for VAE training (no images)
/// every batch draws fresh shapes; for flow training the samples come from a pool drawn once
/// ([`draw`]: rendering and preprocessing cost far more than a tiny model's step).
pub struct ProceduralDataset {
    pub cfg: DataConfig,
    /// Pre-drawn samples (flow); empty for occupancy-only batches.
    pub pool: Vec<Sample>,
}

impl ProceduralDataset {
    /// Occupancy-only batches (VAE training).
    pub fn occupancy_only(cfg: DataConfig) -> Self {
        ProceduralDataset {
            cfg,
            pool: Vec::new(),
        }
    }

    /// A pool of `n` rendered samples drawn with `seed` (flow training).
    pub fn with_images(
        cfg: DataConfig,
        n: usize,
        seed: u64,
        renderer: &Renderer<'_>,
    ) -> Result<Self> {
        let pool = draw(n, seed, &cfg, renderer)?;
        Ok(ProceduralDataset { cfg, pool })
    }
}

impl crate::train::Dataset for ProceduralDataset {
    fn sample(
        &mut self,
        rng: &mut crate::flow::rng::Rng,
        batch: usize,
    ) -> Result<crate::train::Batch> {
        let r = self.cfg.res;
        let mut b = crate::train::Batch {
            batch,
            resolution: r,
            image_size: if self.pool.is_empty() { 0 } else { 518 },
            ..Default::default()
        };
        for _ in 0..batch {
            if self.pool.is_empty() {
                let mut g = Rng::new((rng.uniform() * (1u64 << 53) as f64) as u64);
                let obj = random_object(&mut g, &self.cfg.shapes)?;
                b.occupancy.extend(if self.cfg.surface {
                    surface_occupancy(&obj.mesh, r)?
                } else {
                    occupancy(&obj.mesh, r)?
                });
            } else {
                let i =
                    ((rng.uniform() * self.pool.len() as f64) as usize).min(self.pool.len() - 1);
                let s = &self.pool[i];
                b.occupancy.extend_from_slice(&s.occupancy);
                b.images
                    .extend(crate::vision::imagenet_normalize(&s.input.image));
                b.vis_ratio.extend_from_slice(&s.input.vis_ratio);
                b.occ_ratio.extend_from_slice(&s.input.occ_ratio);
            }
        }
        Ok(b)
    }
}
