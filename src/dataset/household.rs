//! The training data of the embedded default model (issue 15): procedural household shapes and
//! the scanned household objects of `../shared/data/train-meshes` (KIT ObjectModels via Dex-Net),
//! augmented, rendered at seeded TRELLIS views, occluded and preprocessed exactly as
//! `reconstruct` and `bench synthetic` preprocess their inputs — including the visible-part crop.
//!
//! **The crop frame.** With the visible-part crop (`method.md` §4) the generator does not see the
//! object at TRELLIS's framing: the crop scales and shifts the image so that the visible part
//! fills [`CropParams::fraction`] of it, and `bench synthetic` maps the prediction back with the
//! inverse of the crop's 3D similarity `S` ([`crate::synthetic::scene::visible_crop_similarity`]).
//! A sample trained with a crop therefore targets the occupancy of `S(mesh)` — the object as the
//! cropped image shows it — clipped to the unit cube, so training and inference agree on the
//! frame. A sample without a crop (`crop_prob`) targets the mesh itself (`S` = identity).
//!
//! **The view frame.** With `frame = View` (the embedded default's `"data_frame": "view"`) the
//! camera's view rotation follows `S` ([`GeneratorFrame::similarity`]): the target is the object
//! as the camera sees it (X = image right, Y = depth, Z = image up). The augmentation turns the
//! objects uniformly about Z and lays them on their sides, so in the unit frame the azimuth and
//! tilt of the target are independent of the image — no network can read them from the picture
//! (the default model trained that way learned less than 1 % from its image); in the view frame
//! every voxel projects to a fixed pixel.
//!
//! **Solid or surface.** The target is the solid occupancy by default (`surface = false`):
//! the default model has no stage 2 and meshes its logits directly, and a barely trained flow
//! decodes to blobs on solids but to fragmented, sponge-like shells on TRELLIS's surface voxels
//! (`docs/training.md`). `surface = true` gives TRELLIS's surface voxels.
//!
//! **Augmentation** per draw: scans stand on their own Z axis or lie on a side (90° about their
//! X or Y axis), turn uniformly about Z, are mirrored (x → −x, faces flipped) half the time and
//! scaled anisotropically (per axis `1 ± aniso`) before being refitted to the unit frame with the
//! longest side uniform in `side_range`; procedural shapes get the same mirror / anisotropy. The
//! albedo is a random colour; the occluder is, with probability `halfplane_prob`, the synthetic
//! protocol's half-plane through the image centre at a random angle, otherwise one of the
//! procedural occluder kinds ([`crate::shapes::occluders`]).
//!
//! **Split.** The scans are sorted by id; every [`VAL_EVERY`]-th one starting at [`VAL_OFFSET`]
//! is held out for validation (10 of 117). The 17 meshes of `../shared/data/meshes` are never read
//! here.

use crate::geometry::rng::Rng;
use crate::geometry::{read_mesh, Mesh, Similarity};
use crate::pipeline::GeneratorFrame;
use crate::render::camera::{trellis_view, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
use crate::render::{Camera, Renderer, SceneObject};
use crate::shapes::occluders::{occlude, OccluderParams};
use crate::shapes::{fit_unit, occupancy, random_object, surface_occupancy, ShapeParams};
use crate::synthetic::scene::{input_image, visible_crop_similarity, Occluder};
use crate::vision::amodal::{self, AmodalInput, AmodalParams};
use crate::vision::crop::CropParams;
use crate::{Error, Result};
use glam::{Quat, Vec3};
use serde_json::Value;
use std::f32::consts::{FRAC_PI_2, TAU};
use std::path::{Path, PathBuf};

/// Every `VAL_EVERY`-th scan (by sorted id), starting at `VAL_OFFSET`, is held out.
pub const VAL_EVERY: usize = 12;
pub const VAL_OFFSET: usize = 5;

/// One scanned mesh of the library.
#[derive(Clone, Debug)]
pub struct Scan {
    pub id: String,
    pub path: PathBuf,
    pub mesh: Mesh,
}

/// The scanned objects of a `manifest.json` folder (`id`, `unit_ply` per entry), split into
/// training and validation scans.
#[derive(Clone, Debug, Default)]
pub struct ScanLibrary {
    pub train: Vec<Scan>,
    pub val: Vec<Scan>,
}

impl ScanLibrary {
    /// Read every scan listed by `dir/manifest.json`. Errors name the file and the entry.
    pub fn open(dir: &Path) -> Result<ScanLibrary> {
        let manifest = dir.join("manifest.json");
        let text = std::fs::read_to_string(&manifest).map_err(|e| Error::io(&manifest, e))?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(&manifest, format!("not valid JSON: {e}")))?;
        let arr = v
            .as_array()
            .ok_or_else(|| Error::format(&manifest, "expected a JSON array of objects"))?;
        let mut entries = Vec::with_capacity(arr.len());
        for (k, e) in arr.iter().enumerate() {
            match (e["id"].as_str(), e["unit_ply"].as_str()) {
                (Some(id), Some(p)) => entries.push((id.to_string(), dir.join(p))),
                _ => {
                    return Err(Error::format(
                        &manifest,
                        format!("entry {k} lacks a string \"id\" or \"unit_ply\""),
                    ))
                }
            }
        }
        if entries.is_empty() {
            return Err(Error::format(&manifest, "lists no scans"));
        }
        entries.sort();
        let mut lib = ScanLibrary::default();
        for (i, (id, path)) in entries.into_iter().enumerate() {
            let mut mesh = read_mesh(&path)?;
            mesh.validate(&format!("scan {id} ({})", path.display()))?;
            // some scans are stored inward-facing: the solid occupancy (a winding number) needs
            // them outward
            if mesh.signed_volume() < 0.0 {
                mesh.faces.iter_mut().for_each(|f| f.swap(1, 2));
            }
            let scan = Scan { id, path, mesh };
            if i % VAL_EVERY == VAL_OFFSET {
                lib.val.push(scan);
            } else {
                lib.train.push(scan);
            }
        }
        Ok(lib)
    }

    /// A `manifest.json` of the validation scans (absolute paths), so that
    /// `bench synthetic --meshes DIR` reconstructs them.
    pub fn write_val_manifest(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let list: Vec<Value> = self
            .val
            .iter()
            .map(|s| {
                let p = std::fs::canonicalize(&s.path).unwrap_or_else(|_| s.path.clone());
                serde_json::json!({"id": s.id, "unit_ply": p.display().to_string()})
            })
            .collect();
        let path = dir.join("manifest.json");
        let text = serde_json::to_string_pretty(&list).expect("json");
        std::fs::write(&path, text).map_err(|e| Error::io(&path, e))
    }
}

/// What a household sample looks like.
#[derive(Clone, Debug)]
pub struct HouseholdConfig {
    /// Occupancy grid side.
    pub res: usize,
    /// Render side (518: the DINOv2 input).
    pub side: usize,
    /// Probability of a scan (when the library has training scans) over a procedural shape.
    pub scan_prob: f64,
    /// Probability of the visible-part crop (else the image as rendered).
    pub crop_prob: f64,
    pub crop: CropParams,
    /// Probability of the synthetic protocol's half-plane occluder (else a procedural one).
    pub halfplane_prob: f64,
    pub occluders: OccluderParams,
    pub shapes: ShapeParams,
    /// Longest side of the refitted mesh, uniform in the range.
    pub side_range: (f32, f32),
    /// Per-axis scale `1 ± aniso` before refitting.
    pub aniso: f32,
    /// Probability of laying a scan on a side.
    pub lying_prob: f64,
    /// Amodal3R's dilation kernel of the occluded mask.
    pub kernel_size: usize,
    /// A draw is retried when fewer object pixels stay visible.
    pub min_visible_pixels: usize,
    /// Target occupancy: the voxels the surface passes through (TRELLIS's sparse-structure
    /// data) or the solid (winding number inside the closed mesh).
    pub surface: bool,
    /// The generator frame of the targets: the unit frame (`Object`, with the crop's
    /// similarity) or the camera's view frame (`View`: the view rotation after it).
    pub frame: GeneratorFrame,
    /// The colour of occluded pixels in the network's picture (`None`: black, as upstream;
    /// [`AmodalParams::occluder_fill`]); the exported pipeline.json carries it.
    pub occluder_fill: Option<[u8; 3]>,
}

impl Default for HouseholdConfig {
    fn default() -> Self {
        HouseholdConfig {
            res: 32,
            side: 518,
            scan_prob: 0.6,
            crop_prob: 0.85,
            crop: CropParams::default(),
            halfplane_prob: 0.6,
            occluders: OccluderParams::default(),
            shapes: ShapeParams::default(),
            side_range: (0.8, 1.0),
            aniso: 0.2,
            lying_prob: 0.25,
            kernel_size: 3,
            min_visible_pixels: 400,
            surface: false,
            frame: GeneratorFrame::Object,
            occluder_fill: None,
        }
    }
}

/// One sample.
#[derive(Clone, Debug)]
pub struct HouseholdSample {
    /// Scan id or procedural family name.
    pub source: String,
    /// The augmented mesh in the unit frame (the GT of a reconstruction).
    pub mesh: Mesh,
    /// `[res³]` occupancy (solid or surface voxels) of `similarity(mesh)` (index `x·R² + y·R + z`).
    pub occupancy: Vec<f32>,
    /// The preprocessed image and patch ratios, as at inference.
    pub input: AmodalInput,
    /// Unit frame → generator frame (identity without a crop in the object frame).
    pub similarity: Similarity,
}

fn uniform(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.next_f64() as f32
}

/// `mesh` mirrored through the plane x = 0 (faces flipped so it stays outward-oriented).
pub fn mirror_x(mesh: &Mesh) -> Mesh {
    Mesh::new(
        mesh.vertices.iter().map(|v| [-v[0], v[1], v[2]]).collect(),
        mesh.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
    )
}

/// The augmented unit-frame mesh and its albedo (see the module docs).
fn draw_mesh(
    rng: &mut Rng,
    cfg: &HouseholdConfig,
    scans: &[Scan],
) -> Result<(String, Mesh, [f32; 3])> {
    let (source, mut mesh, colour) = if !scans.is_empty() && rng.next_f64() < cfg.scan_prob {
        let s = &scans[rng.below(scans.len())];
        let mut rot = Quat::from_rotation_z(uniform(rng, 0.0, TAU));
        if rng.next_f64() < cfg.lying_prob {
            rot *= if rng.next_f64() < 0.5 {
                Quat::from_rotation_x(FRAC_PI_2)
            } else {
                Quat::from_rotation_y(FRAC_PI_2)
            };
        }
        let colour = [0; 3].map(|_| uniform(rng, 0.08, 0.92));
        (s.id.clone(), s.mesh.map_vertices(|p| rot * p), colour)
    } else {
        let o = random_object(rng, &cfg.shapes)?;
        (o.kind.name().to_string(), o.mesh, o.colour)
    };
    if rng.next_f64() < 0.5 {
        mesh = mirror_x(&mesh);
    }
    let a = cfg.aniso;
    let k = Vec3::new(
        uniform(rng, 1.0 - a, 1.0 + a),
        uniform(rng, 1.0 - a, 1.0 + a),
        uniform(rng, 1.0 - a, 1.0 + a),
    );
    let side = uniform(rng, cfg.side_range.0, cfg.side_range.1);
    let mesh = fit_unit(&mesh.map_vertices(|p| p * k), side)?;
    Ok((source, mesh, colour))
}

/// Draw one sample (see the module docs). Retries the view and occluder a few times when too
/// little of the object stays visible; errors after 8 tries.
pub fn household_sample(
    rng: &mut Rng,
    cfg: &HouseholdConfig,
    scans: &[Scan],
    renderer: &Renderer<'_>,
) -> Result<HouseholdSample> {
    let (source, mesh, colour) = draw_mesh(rng, cfg, scans)?;
    let mut last = String::new();
    for _ in 0..8 {
        let (yaw, pitch) = trellis_view(rng.next_u64());
        let cam = Camera::trellis(
            yaw,
            pitch,
            TRELLIS_RADIUS,
            TRELLIS_FOV_DEG,
            cfg.side,
            cfg.side,
        )?;
        let frame = renderer.render(
            &cam,
            &[SceneObject {
                mesh: &mesh,
                colour,
                id: 1,
            }],
        )?;
        let occ = if rng.next_f64() < cfg.halfplane_prob {
            Occluder::HalfPlane {
                angle: uniform(rng, 0.0, TAU),
            }
            .mask(cfg.side, cfg.side)
        } else {
            let object: Vec<bool> = frame.mask.iter().map(|&m| m == 1).collect();
            match occlude(rng, &object, cfg.side, cfg.side, &cfg.occluders) {
                Ok(o) => o.occluder,
                Err(e) => {
                    last = e.to_string();
                    continue;
                }
            }
        };
        let (rgb, gray, visible) = input_image(&frame, &occ, 1);
        if visible < cfg.min_visible_pixels {
            last = format!("{visible} visible pixels");
            continue;
        }
        let crop = (rng.next_f64() < cfg.crop_prob).then_some(&cfg.crop);
        let params = AmodalParams {
            kernel_size: cfg.kernel_size,
            occluder_fill: cfg.occluder_fill,
        };
        let input = match amodal::preprocess(&rgb, &gray, &params, crop) {
            Ok(i) if i.vis_ratio.iter().any(|&v| v > 0.0) => i,
            Ok(_) => {
                last = "no visible patch after dilation".into();
                continue;
            }
            Err(e) => {
                last = e.to_string();
                continue;
            }
        };
        let crop = match &input.crop {
            Some(ci) => visible_crop_similarity(&cam, ci),
            None => Similarity::IDENTITY,
        };
        let similarity = cfg.frame.similarity(&cam, crop);
        let framed = mesh.map_vertices(|p| similarity.apply(p));
        let occupancy = if cfg.surface {
            surface_occupancy(&framed, cfg.res)?
        } else {
            occupancy(&framed, cfg.res)?
        };
        if !occupancy.iter().any(|&o| o > 0.0) {
            last = "the cropped object leaves the cube".into();
            continue;
        }
        return Ok(HouseholdSample {
            source,
            mesh,
            occupancy,
            input,
            similarity,
        });
    }
    Err(Error::invalid(format!(
        "household data: no usable view of {source} in 8 tries ({last})"
    )))
}

/// [`crate::train::Dataset`] drawing fresh household samples every batch (a sample costs a few
/// milliseconds against a training step's second, so nothing is pooled and nothing repeats).
/// Each batch item's draws come from its own seed taken from the step's RNG, so a resumed run
/// sees the same data as an uninterrupted one; items are drawn in parallel.
#[derive(Clone, Debug)]
pub struct HouseholdDataset {
    pub cfg: HouseholdConfig,
    pub scans: Vec<Scan>,
    /// Occupancy only (VAE training): no image in the batch.
    pub occupancy_only: bool,
}

impl HouseholdDataset {
    /// A batch of `batch` samples, item seeds drawn from `rng` (see the type docs).
    pub fn draw_batch(
        &self,
        rng: &mut crate::flow::rng::Rng,
        batch: usize,
    ) -> Result<crate::train::Batch> {
        use rayon::prelude::*;
        let seeds: Vec<u64> = (0..batch).map(|_| rng.next_u64()).collect();
        // a draw that finds no usable view (e.g. a crop that leaves nothing of the object in the
        // cube) is redrawn from a derived seed, a few times, before the batch fails
        let samples: Vec<HouseholdSample> = seeds
            .par_iter()
            .map(|&s| {
                let mut last = None;
                for k in 0..4u64 {
                    let mut rng = Rng::new(s ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                    match household_sample(&mut rng, &self.cfg, &self.scans, &Renderer::Cpu) {
                        Ok(x) => return Ok(x),
                        Err(e) => last = Some(e),
                    }
                }
                Err(last.expect("four tries"))
            })
            .collect::<Result<_>>()?;
        let mut b = crate::train::Batch {
            batch,
            resolution: self.cfg.res,
            image_size: if self.occupancy_only {
                0
            } else {
                self.cfg.side
            },
            ..Default::default()
        };
        for s in samples {
            b.occupancy.extend_from_slice(&s.occupancy);
            if !self.occupancy_only {
                b.images
                    .extend(crate::vision::imagenet_normalize(&s.input.image));
                b.vis_ratio.extend_from_slice(&s.input.vis_ratio);
                b.occ_ratio.extend_from_slice(&s.input.occ_ratio);
            }
        }
        Ok(b)
    }
}

impl crate::train::Dataset for HouseholdDataset {
    fn sample(
        &mut self,
        rng: &mut crate::flow::rng::Rng,
        batch: usize,
    ) -> Result<crate::train::Batch> {
        self.draw_batch(rng, batch)
    }
}
