//! The library API behind `contactgen reconstruct`: a model folder laid out as released
//! (`pipeline.json` + the checkpoints it names), a condition, contact points → a reconstruction.
//!
//! ```no_run
//! # fn main() -> contactgen::Result<()> {
//! use contactgen::pipeline::{Reconstructor, ReconstructOptions};
//! let be = contactgen::ops::CpuBackend;
//! let r = Reconstructor::new(&be, "models/Amodal3R".as_ref(), ReconstructOptions::default())?;
//! # let (cond, shape) = (vec![0f32; 4112 * 1024], [1usize, 4112, 1024]);
//! let out = r.reconstruct(&cond, &shape, &[[0.1, 0.2, -0.3]])?;
//! println!("{} voxels occupied", out.logits.iter().filter(|&&l| l > 0.0).count());
//! # Ok(()) }
//! ```

use crate::backend::{Act, Backend, TensorInfo};
use crate::flow::rng::Rng;
use crate::flow::{sample, NoHook, SampleOutput, SamplerParams, StepHook};
use crate::geometry::contacts::{fit_to_frame, OutsideContact, OutsideFrame};
use crate::gpu::profiler;
use crate::guidance::energy::{FeatureCache, FeatureGuide, LatentGuide, VoxelGuide};
use crate::guidance::sources::{
    drag_sources, latent_shift, neighbourhood_pairs, point_index, shift_grid,
};
use crate::guidance::{GuidanceKind, GuidanceParams};
use crate::models::{Decoder, Encoder, FlowModel};
use crate::ops::guidance::PairKind;
use crate::stage2::{Stage2, Stage2Files, Stage2Mode, Stage2Result};
use crate::weights::Checkpoint;
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A model folder: `pipeline.json` and the checkpoints it names.
pub struct ModelDir {
    pub dir: PathBuf,
    pub pipeline: serde_json::Value,
    pub flow: Checkpoint,
    pub decoder: Checkpoint,
    pub encoder: Option<Checkpoint>,
    pub sampler: SamplerParams,
    /// `image_cond_model` of pipeline.json, if any.
    pub image_cond_model: Option<String>,
    /// The frame the model generates in (`"frame"` of pipeline.json's args).
    pub frame: GeneratorFrame,
    /// `"occluder_fill"` of pipeline.json's args: the colour the Amodal3R preprocessing paints
    /// occluded pixels (`None`, absent: black, as upstream;
    /// [`crate::vision::amodal::AmodalParams::occluder_fill`]).
    pub occluder_fill: Option<[u8; 3]>,
    /// Stage 2's checkpoints and settings, or why there are none.
    pub stage2: Stage2Files,
    /// `"background_carving"` of pipeline.json's args ([`crate::vision::silhouette`]; only for
    /// the view frame): `None` when absent (every released model).
    pub carving: Option<crate::vision::silhouette::CarveParams>,
}

impl ModelDir {
    /// Open and check everything (all checkpoint errors come before any GPU work). The encoder
    /// (needed only by latent guidance) is `models.sparse_structure_encoder` when named, else
    /// `ckpts/ss_enc_conv3d_16l8_fp16` beside when present.
    pub fn open(dir: &Path) -> Result<ModelDir> {
        let pj = dir.join("pipeline.json");
        let text = std::fs::read_to_string(&pj).map_err(|e| Error::io(&pj, e))?;
        let pipeline: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(&pj, format!("not valid JSON: {e}")))?;
        let args = pipeline.get("args").unwrap_or(&pipeline);
        let models = args
            .get("models")
            .ok_or_else(|| Error::format(&pj, "no \"models\" entry"))?;
        let named = |key: &str| -> Option<PathBuf> {
            models
                .get(key)
                .and_then(|v| v.as_str())
                .map(|s| dir.join(s))
        };
        let need = |key: &str| -> Result<Checkpoint> {
            let p =
                named(key).ok_or_else(|| Error::format(&pj, format!("models.{key} is missing")))?;
            Checkpoint::open(&p)
                .map_err(|e| Error::format(&pj, format!("models.{key} names {}: {e}", p.display())))
        };
        let flow = need("sparse_structure_flow_model")?;
        let decoder = need("sparse_structure_decoder")?;
        let enc_path = named("sparse_structure_encoder").or_else(|| {
            let p = dir.join("ckpts/ss_enc_conv3d_16l8_fp16");
            p.with_extension("json").exists().then_some(p)
        });
        let encoder = match enc_path {
            Some(p) => Some(Checkpoint::open(&p)?),
            None => None,
        };
        let sampler = SamplerParams::from_pipeline(args, &pj)?;
        let image_cond_model = args
            .get("image_cond_model")
            .and_then(|v| v.as_str())
            .map(|s| s.to_string());
        let stage2 = Stage2Files::detect(dir, args, &pj)?;
        let frame = GeneratorFrame::from_args(args, &pj)?;
        let carving = match args.get("background_carving") {
            None => None,
            Some(v) => {
                let p = crate::vision::silhouette::CarveParams::from_json(v)
                    .map_err(|e| Error::format(&pj, e))?;
                if frame != GeneratorFrame::View {
                    return Err(Error::format(
                        &pj,
                        "\"background_carving\" needs \"frame\": \"view\" (in the object frame \
                         voxels do not project to fixed pixels)",
                    ));
                }
                Some(p)
            }
        };
        let occluder_fill = crate::vision::amodal::parse_occluder_fill(
            args.get("occluder_fill"),
            &format!("{}: \"occluder_fill\"", pj.display()),
        )?;
        Ok(ModelDir {
            dir: dir.to_path_buf(),
            pipeline,
            flow,
            decoder,
            encoder,
            sampler,
            image_cond_model,
            frame,
            occluder_fill,
            stage2,
            carving,
        })
    }
}

/// The frame a model generates in: `"frame"` of pipeline.json's `args` (absent = `object`).
///
/// - `object`: the object's unit frame, Z up (TRELLIS `normalize_scene`). The released TRELLIS
///   and Amodal3R checkpoints generate in it, taking the object's azimuth from what they learned
///   of Objaverse's canonical orientations.
/// - `view`: the camera's view frame ([`crate::render::Camera::view_rotation`]: X = image
///   right, Y = the viewing direction, Z = image up, about the point the camera looks at). The
///   embedded default model is trained in it: its training objects turn uniformly about Z and lie
///   on their sides, so their unit-frame azimuth and tilt cannot be read from a picture, while in
///   the view frame every voxel projects to a fixed pixel (`docs/training.md`). Contacts are given
///   and results come back in this frame; where the camera's pose in another frame is known
///   (`bench synthetic` renders from a known TRELLIS view), [`GeneratorFrame::similarity`] maps
///   between them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GeneratorFrame {
    #[default]
    Object,
    View,
}

impl GeneratorFrame {
    /// From pipeline.json's `args` (`pj` for messages).
    pub fn from_args(args: &serde_json::Value, pj: &Path) -> Result<GeneratorFrame> {
        match args.get("frame") {
            None => Ok(GeneratorFrame::Object),
            Some(v) => match v.as_str() {
                Some(s) => GeneratorFrame::parse(s).map_err(|e| Error::format(pj, e)),
                None => Err(Error::format(
                    pj,
                    format!("args.frame must be \"object\" or \"view\", got {v}"),
                )),
            },
        }
    }
    /// `"object"` or `"view"`.
    pub fn parse(s: &str) -> std::result::Result<GeneratorFrame, String> {
        match s {
            "object" => Ok(GeneratorFrame::Object),
            "view" => Ok(GeneratorFrame::View),
            o => Err(format!("frame {o:?}: expected \"object\" or \"view\"")),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            GeneratorFrame::Object => "object",
            GeneratorFrame::View => "view",
        }
    }
    /// Unit frame → generator frame for an image taken by `cam` and then cropped with the 3D
    /// similarity `crop` (identity without a crop): `crop` itself in the object frame, the
    /// camera's view rotation after it in the view frame (`R·(s·p + t)`).
    pub fn similarity(
        self,
        cam: &crate::render::Camera,
        crop: crate::geometry::Similarity,
    ) -> crate::geometry::Similarity {
        match self {
            GeneratorFrame::Object => crop,
            GeneratorFrame::View => {
                crop.followed_by(&crate::geometry::Similarity::rotation(cam.view_rotation()))
            }
        }
    }
}

/// Options of a reconstruction.
#[derive(Clone, Debug)]
pub struct ReconstructOptions {
    pub guidance: GuidanceParams,
    /// `None` = the model folder's `pipeline.json` sampler.
    pub sampler: Option<SamplerParams>,
    pub seed: u64,
    /// Initial noise `[1, 8, R, R, R]` (overrides the seed).
    pub noise: Option<Vec<f32>>,
    pub quiet: bool,
    /// Keep the reference pass's cached DiT features in host memory (`None`: when the backend
    /// accounts device memory, i.e. on GPUs), so peak device memory does not grow with steps.
    pub features_on_host: Option<bool>,
    /// Contacts outside the generator's frame [-0.5, 0.5]³: an error (the default), or clamped
    /// onto the frame / dropped (listed in [`Reconstruction::contacts_outside`]).
    pub contacts_outside: OutsideFrame,
    /// Stage 2 (structured latent → FlexiCubes mesh): `Auto` = when the folder has it.
    pub stage2: Stage2Mode,
    /// `None` = the folder's `slat_sampler`.
    pub stage2_sampler: Option<SamplerParams>,
    /// Background carving of the picture ([`crate::vision::silhouette`]), applied to the
    /// decoded occupancy of every pass (the reference's before its drag sources are found).
    pub background: Option<crate::vision::silhouette::BackgroundPicture>,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        ReconstructOptions {
            guidance: GuidanceParams::defaults(GuidanceKind::Feature),
            sampler: None,
            seed: 42,
            noise: None,
            quiet: true,
            features_on_host: None,
            contacts_outside: OutsideFrame::Error,
            stage2: Stage2Mode::Auto,
            stage2_sampler: None,
            background: None,
        }
    }
}

/// One sampling pass's results on the host.
#[derive(Clone, Debug)]
pub struct PassResult {
    pub latent: Vec<f32>,
    pub logits: Vec<f32>,
    /// J per step (one value per repetition) of a guided pass.
    pub energies: Vec<Vec<f32>>,
    pub seconds: f64,
    /// `[R³]`: the voxels background carving emptied (occupied before it); `None` = no
    /// carving. Meshing picks the largest region with these still in
    /// ([`crate::geometry::keep_largest_component_joined`]), so a region that carving splits
    /// keeps all its pieces.
    pub carved: Option<Vec<bool>>,
}

/// The result of [`Reconstructor::reconstruct`].
#[derive(Clone, Debug)]
pub struct Reconstruction {
    pub latent_shape: Vec<usize>,
    pub logits_shape: Vec<usize>,
    /// The final (guided, when contacts are given) result.
    pub latent: Vec<f32>,
    pub logits: Vec<f32>,
    /// The unguided reference pass (same noise), when guidance ran.
    pub reference: Option<PassResult>,
    pub guided: PassResult,
    /// The contacts guidance used (after [`ReconstructOptions::contacts_outside`]).
    pub contacts: Vec<[f32; 3]>,
    /// The given contacts that were outside the frame (clamped or dropped).
    pub contacts_outside: Vec<OutsideContact>,
    /// Drag sources (unit-frame voxel centres), one per used contact.
    pub sources: Vec<[f32; 3]>,
    /// The energy J evaluated on the final reference and on the final guided result (feature:
    /// the last step's features; voxel/latent: the final latent).
    pub final_energy_reference: Option<f64>,
    pub final_energy_guided: Option<f64>,
    pub sampler: SamplerParams,
    pub guidance: GuidanceParams,
    pub seed: u64,
    pub timings: Vec<(String, f64)>,
    /// What the image preprocessing did (filled by the caller that built the condition).
    pub preprocessing: serde_json::Value,
    /// Stage 2's result when it ran, else why not.
    pub stage2: Option<Stage2Result>,
    pub stage2_skipped: Option<String>,
    /// The voxels background carving emptied in the final result ([`PassResult::carved`]).
    pub carved: Option<Vec<bool>>,
}

/// A loaded model folder on a backend.
pub struct Reconstructor<'b, B: Backend> {
    be: &'b B,
    pub flow: FlowModel<B>,
    pub decoder: Decoder<B>,
    pub encoder: Option<Encoder<B>>,
    pub sampler: SamplerParams,
    pub options: ReconstructOptions,
    pub image_cond_model: Option<String>,
    /// Loaded when [`ReconstructOptions::stage2`] resolves to on; else why it is off.
    pub stage2: Option<Stage2<B>>,
    pub stage2_off: Option<String>,
}

impl<'b, B: Backend> Reconstructor<'b, B> {
    pub fn new(be: &'b B, model_dir: &Path, options: ReconstructOptions) -> Result<Self> {
        let md = ModelDir::open(model_dir)?;
        Self::from_dir(be, &md, options)
    }

    pub fn from_dir(be: &'b B, md: &ModelDir, options: ReconstructOptions) -> Result<Self> {
        if options.guidance.kind == GuidanceKind::Latent && md.encoder.is_none() {
            return Err(Error::invalid(format!(
                "latent guidance needs the sparse-structure encoder: {} names no \
                 models.sparse_structure_encoder and has no ckpts/ss_enc_conv3d_16l8_fp16",
                md.dir.join("pipeline.json").display()
            )));
        }
        let flow = FlowModel::load(be, &md.flow)?;
        let decoder = Decoder::load(be, &md.decoder)?;
        if decoder.cfg.latent_channels != flow.cfg.out_channels {
            return Err(Error::invalid(format!(
                "decoder latent channels {} ≠ flow out channels {}",
                decoder.cfg.latent_channels, flow.cfg.out_channels
            )));
        }
        let encoder = match (&md.encoder, options.guidance.kind) {
            (Some(e), GuidanceKind::Latent) => Some(Encoder::load(be, e)?),
            _ => None,
        };
        let (stage2, stage2_off) = match (options.stage2, &md.stage2) {
            (Stage2Mode::Off, _) => (None, Some("--stage2 off".to_string())),
            (_, Stage2Files::Present(d)) => (
                Some(Stage2::load(be, d, options.stage2_sampler.clone())?),
                None,
            ),
            (Stage2Mode::On, Stage2Files::Absent(why)) => {
                return Err(Error::invalid(format!("stage 2 requested, but {why}")))
            }
            (Stage2Mode::Auto, Stage2Files::Absent(why)) => (None, Some(why.clone())),
        };
        Ok(Reconstructor {
            be,
            flow,
            decoder,
            encoder,
            stage2,
            stage2_off,
            sampler: options
                .sampler
                .clone()
                .unwrap_or_else(|| md.sampler.clone()),
            options,
            image_cond_model: md.image_cond_model.clone(),
        })
    }

    fn latent_shape(&self) -> Vec<usize> {
        let r = self.flow.cfg.resolution;
        vec![1, self.flow.cfg.in_channels, r, r, r]
    }

    fn noise(&self) -> Result<B::Tensor> {
        let shape = self.latent_shape();
        let n: usize = shape.iter().product();
        let data = match &self.options.noise {
            Some(v) if v.len() == n => v.clone(),
            Some(v) => {
                return Err(Error::shape(
                    "reconstruct noise",
                    format!("{} values given, expected {shape:?}", v.len()),
                ))
            }
            None => Rng::new(self.options.seed).normals(n),
        };
        self.be.upload(&shape, &data)
    }

    fn run_pass(
        &self,
        cond: &crate::models::flow::PreparedCond<B>,
        neg: &crate::models::flow::PreparedCond<B>,
        noise: &B::Tensor,
        hook: &mut dyn StepHook<B>,
        label: &str,
        seed_offset: u64,
    ) -> Result<(SampleOutput<B>, f64)> {
        let t0 = Instant::now();
        let mut rng = Rng::new(self.options.seed.wrapping_add(seed_offset));
        let quiet = self.options.quiet;
        let steps = self.sampler.steps;
        let out = sample(
            self.be,
            &self.flow,
            cond,
            neg,
            noise,
            &self.sampler,
            hook,
            &mut rng,
            false,
            |k, t, e: &[B::Tensor]| {
                if !quiet {
                    // reading J back syncs the device once per step; --quiet avoids it
                    let energy = e
                        .last()
                        .and_then(|j| self.be.download(j).ok())
                        .map(|v| format!(" J={:.6}", v[0]))
                        .unwrap_or_default();
                    eprintln!(
                        "{label} step {}/{steps} t={t:.4}{energy} {:.2}s",
                        k + 1,
                        t0.elapsed().as_secs_f64()
                    );
                }
            },
        )?;
        self.be.sync()?;
        Ok((out, t0.elapsed().as_secs_f64()))
    }

    fn energies(&self, out: &SampleOutput<B>) -> Result<Vec<Vec<f32>>> {
        out.steps
            .iter()
            .map(|s| {
                s.energies
                    .iter()
                    .map(|e| Ok(self.be.download(e)?[0]))
                    .collect::<Result<Vec<f32>>>()
            })
            .collect()
    }

    /// Reconstruct from a host condition `[1, N, C]` and contact points in the generator's frame
    /// [-0.5, 0.5]³. Zero contacts (or guidance `none`) = plain unguided generation. A contact
    /// with a non-finite coordinate is an error; one outside the frame is an error too unless
    /// [`ReconstructOptions::contacts_outside`] says to clamp or drop it. Stage 2, when loaded,
    /// runs on the final (guided) occupancy with the same condition.
    pub fn reconstruct(
        &self,
        cond: &[f32],
        cond_shape: &[usize],
        contacts: &[[f32; 3]],
    ) -> Result<Reconstruction> {
        let mut rec = self.reconstruct_stage1(cond, cond_shape, contacts)?;
        rec.stage2_skipped = self.stage2_off.clone();
        if let Some(s2) = &self.stage2 {
            let res = rec.logits_shape[2];
            if rec.logits.iter().any(|&l| l > 0.0) {
                profiler::set_stage("stage 2");
                self.be.trim_memory();
                let r = s2.run(
                    self.be,
                    &rec.logits,
                    res,
                    cond,
                    cond_shape,
                    self.options.seed.wrapping_add(3),
                    self.options.quiet,
                )?;
                rec.timings.extend(r.timings.iter().cloned());
                rec.stage2 = Some(r);
            } else {
                rec.stage2_skipped = Some("the stage-1 occupancy is empty".to_string());
            }
        }
        Ok(rec)
    }

    fn reconstruct_stage1(
        &self,
        cond: &[f32],
        cond_shape: &[usize],
        contacts: &[[f32; 3]],
    ) -> Result<Reconstruction> {
        let be = self.be;
        let mut timings = Vec::new();
        let t0 = Instant::now();
        let given: Vec<glam::Vec3> = contacts.iter().map(|p| glam::Vec3::from(*p)).collect();
        let policy = self.options.contacts_outside;
        let framed = fit_to_frame(&given, policy, |i| format!("contacts[{i}]")).map_err(|m| {
            let hint = if policy == OutsideFrame::Error {
                " (ReconstructOptions::contacts_outside: Clamp or Drop to accept such contacts)"
            } else {
                ""
            };
            Error::invalid(format!("reconstruct: {m}{hint}"))
        })?;
        let contacts_outside = framed.outside;
        let used: Vec<[f32; 3]> = framed.points.iter().map(|p| p.to_array()).collect();
        let contacts = used.as_slice();
        if cond_shape.first() != Some(&1) {
            return Err(Error::shape(
                "reconstruct",
                format!("condition {cond_shape:?}: batch must be 1"),
            ));
        }
        profiler::set_stage("condition");
        let pc = self.flow.prepare_cond(be, cond, cond_shape)?;
        let neg = self.flow.zero_cond(be, 1)?;
        let noise = self.noise()?;
        timings.push(("prepare".to_string(), t0.elapsed().as_secs_f64()));
        let kind = self.options.guidance.kind;
        let guided = kind != GuidanceKind::None && !contacts.is_empty();
        let feat_blocks = self.flow.feature_blocks().to_vec();

        // reference (or only) pass
        profiler::set_stage("reference pass");
        // backends that account device memory keep the reference features on the host
        let on_host = self
            .options
            .features_on_host
            .unwrap_or(be.memory_stats().is_some());
        let mut cache = FeatureCache::<B>::new(feat_blocks.clone(), on_host);
        let mut nohook = NoHook;
        let hook: &mut dyn StepHook<B> = if guided && kind == GuidanceKind::Feature {
            &mut cache
        } else {
            &mut nohook
        };
        let (ref_out, ref_secs) = self.run_pass(
            &pc,
            &neg,
            &noise,
            hook,
            if guided { "reference" } else { "sample" },
            1,
        )?;
        timings.push((
            if guided { "reference_pass" } else { "sample" }.to_string(),
            ref_secs,
        ));
        profiler::set_stage("decoder");
        // stages allocate tensors of different sizes: free the pool between them
        be.trim_memory();
        let t1 = Instant::now();
        let ref_logits = self.decoder.forward(be, &ref_out.x0)?;
        let mut ref_logits_h = be.download(&ref_logits)?;
        check_finite(
            if guided { "reference pass" } else { "sample" },
            &ref_logits_h,
        )?;
        let logits_shape = ref_logits.shape().to_vec();
        // the picture's background at the decoder's grid, once for both passes
        let background = match &self.options.background {
            Some(b) => Some(b.voxels(logits_shape[2])?),
            None => None,
        };
        let carve = |logits: &mut [f32]| background.as_ref().map(|v| v.apply(logits)).transpose();
        let ref_removed = carve(&mut ref_logits_h)?;
        let ref_latent_h = be.download(&ref_out.x0)?;
        timings.push(("decode_reference".to_string(), t1.elapsed().as_secs_f64()));
        let latent_shape = ref_out.x0.shape().to_vec();
        let ref_pass = PassResult {
            latent: ref_latent_h.clone(),
            logits: ref_logits_h.clone(),
            energies: vec![],
            seconds: ref_secs,
            carved: ref_removed.clone(),
        };
        if !guided {
            return Ok(Reconstruction {
                latent_shape,
                logits_shape,
                latent: ref_latent_h,
                logits: ref_logits_h,
                reference: None,
                guided: ref_pass,
                contacts: used,
                contacts_outside,
                sources: vec![],
                final_energy_reference: None,
                final_energy_guided: None,
                sampler: self.sampler.clone(),
                guidance: self.options.guidance.clone(),
                seed: self.options.seed,
                timings,
                preprocessing: serde_json::Value::Null,
                stage2: None,
                stage2_skipped: None,
                carved: ref_removed,
            });
        }

        // drag sources on the binary reference
        profiler::set_stage("guided pass");
        be.trim_memory();
        let fine = logits_shape[2];
        let coarse = self.flow.cfg.resolution;
        let occ: Vec<bool> = ref_logits_h.iter().map(|&l| l > 0.0).collect();
        let src = drag_sources(&occ, fine, contacts)?;
        let sources: Vec<[f32; 3]> = src
            .iter()
            .map(|&s| crate::guidance::sources::voxel_centre(s, fine))
            .collect();
        let gp = self.options.guidance.clone();
        let ratio = (fine / coarse) as i32;
        let (guided_out, secs, e_ref, e_fin);
        match kind {
            GuidanceKind::Feature => {
                let mut pairs = Vec::new();
                for (p, s) in contacts.iter().zip(&src) {
                    let cc = point_index(*p, coarse);
                    let cs = [s[0] / ratio, s[1] / ratio, s[2] / ratio];
                    pairs.extend(neighbourhood_pairs(cc, cs, gp.coarse_radius, coarse, 0));
                }
                let ps = be.upload_pairs(&pairs)?;
                let mut g = FeatureGuide {
                    params: gp.clone(),
                    blocks: feat_blocks.clone(),
                    reference: cache.per_step,
                    pairs: ps,
                };
                let (o, s) = self.run_pass(&pc, &neg, &noise, &mut g, "guided", 2)?;
                // final-step energies: reference features against themselves, guided = last J
                let last = g.reference.last().expect("steps ≥ 1");
                let mut er = 0.0;
                for f in last {
                    let f = f.get(be)?;
                    er += be.download(&be.pair_energy(PairKind::InvCos, &f, &f, &g.pairs)?.0)?[0]
                        as f64;
                }
                let eg = o
                    .steps
                    .last()
                    .and_then(|st| st.energies.last())
                    .map(|e| be.download(e))
                    .transpose()?
                    .map(|v| v[0] as f64);
                (guided_out, secs, e_ref, e_fin) = (o, s, Some(er), eg);
            }
            GuidanceKind::Voxel => {
                let mut pairs = Vec::new();
                for (p, s) in contacts.iter().zip(&src) {
                    pairs.extend(neighbourhood_pairs(
                        point_index(*p, fine),
                        *s,
                        gp.fine_radius,
                        fine,
                        0,
                    ));
                }
                let ps = be.upload_pairs(&pairs)?;
                // s*₀ of the reference as carved (the device logits are not, when carving ran)
                let carved_ref;
                let ref_l = match ref_removed {
                    Some(_) => {
                        carved_ref = be.upload(&logits_shape, &ref_logits_h)?;
                        &carved_ref
                    }
                    None => &ref_logits,
                };
                let soft = be.act(Act::Sigmoid, ref_l)?;
                let reference = be.reshape(&soft, &[soft.numel(), 1])?;
                let mut g = VoxelGuide {
                    params: gp.clone(),
                    decoder: &self.decoder,
                    reference,
                    pairs: ps,
                };
                let (o, s) = self.run_pass(&pc, &neg, &noise, &mut g, "guided", 2)?;
                let er = self.voxel_energy(&ref_out.x0, &g)?;
                let eg = self.voxel_energy(&o.x0, &g)?;
                (guided_out, secs, e_ref, e_fin) = (o, s, Some(er), Some(eg));
            }
            GuidanceKind::Latent => {
                let enc = self.encoder.as_ref().expect("checked in from_dir");
                let n = coarse * coarse * coarse;
                let cl = self.flow.cfg.in_channels;
                let mut refs = Vec::new();
                let mut pairs = Vec::new();
                for (k, (p, s)) in contacts.iter().zip(&src).enumerate() {
                    let fc = point_index(*p, fine);
                    let (r, cc, cs) = latent_shift(fc, *s, point_index(*p, coarse), ratio);
                    let shifted = shift_grid(&occ, fine, r);
                    let occ_t = be.upload(
                        &[1, 1, fine, fine, fine],
                        &shifted.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>(),
                    )?;
                    let (mean, _) = enc.forward(be, &occ_t)?;
                    let rows = be.transpose_last2(&be.reshape(&mean, &[1, cl, n])?)?;
                    refs.push(be.reshape(&rows, &[n, cl])?);
                    pairs.extend(neighbourhood_pairs(cc, cs, gp.coarse_radius, coarse, k * n));
                }
                let rr: Vec<&B::Tensor> = refs.iter().collect();
                let reference = be.reshape(&concat_rows(be, &rr, cl)?, &[refs.len() * n, cl])?;
                let ps = be.upload_pairs(&pairs)?;
                let mut g = LatentGuide {
                    params: gp.clone(),
                    reference,
                    pairs: ps,
                };
                let (o, s) = self.run_pass(&pc, &neg, &noise, &mut g, "guided", 2)?;
                let er = self.latent_energy(&ref_out.x0, &g)?;
                let eg = self.latent_energy(&o.x0, &g)?;
                (guided_out, secs, e_ref, e_fin) = (o, s, Some(er), Some(eg));
            }
            GuidanceKind::None => unreachable!("guided implies a kind"),
        }
        timings.push(("guided_pass".to_string(), secs));
        profiler::set_stage("decoder");
        be.trim_memory();
        let t3 = Instant::now();
        let logits = self.decoder.forward(be, &guided_out.x0)?;
        let mut logits_h = be.download(&logits)?;
        check_finite("guided pass", &logits_h)?;
        let removed = carve(&mut logits_h)?;
        let latent_h = be.download(&guided_out.x0)?;
        timings.push(("decode".to_string(), t3.elapsed().as_secs_f64()));
        let energies = self.energies(&guided_out)?;
        Ok(Reconstruction {
            latent_shape,
            logits_shape,
            latent: latent_h.clone(),
            logits: logits_h.clone(),
            reference: Some(ref_pass),
            guided: PassResult {
                latent: latent_h,
                logits: logits_h,
                energies,
                seconds: secs,
                carved: removed.clone(),
            },
            contacts: used,
            contacts_outside,
            sources,
            final_energy_reference: e_ref,
            final_energy_guided: e_fin,
            sampler: self.sampler.clone(),
            guidance: gp,
            seed: self.options.seed,
            timings,
            preprocessing: serde_json::Value::Null,
            stage2: None,
            stage2_skipped: None,
            carved: removed,
        })
    }

    fn voxel_energy(&self, x0: &B::Tensor, g: &VoxelGuide<'_, B>) -> Result<f64> {
        let be = self.be;
        let s = be.act(Act::Sigmoid, &self.decoder.forward(be, x0)?)?;
        let (j, _) = be.pair_energy(
            PairKind::SqDiff,
            &be.reshape(&s, &[s.numel(), 1])?,
            &g.reference,
            &g.pairs,
        )?;
        Ok(be.download(&j)?[0] as f64)
    }

    fn latent_energy(&self, x0: &B::Tensor, g: &LatentGuide<B>) -> Result<f64> {
        let be = self.be;
        let s = x0.shape().to_vec();
        let n: usize = s[2..].iter().product();
        let rows = be.transpose_last2(&be.reshape(x0, &[1, s[1], n])?)?;
        let (j, _) = be.pair_energy(
            PairKind::InvCos,
            &be.reshape(&rows, &[n, s[1]])?,
            &g.reference,
            &g.pairs,
        )?;
        Ok(be.download(&j)?[0] as f64)
    }
}

/// Stack `[n, c]` tensors along rows (via a transpose round trip: rows of [c, n] concatenate
/// along the last dim).
fn concat_rows<B: Backend>(be: &B, parts: &[&B::Tensor], c: usize) -> Result<B::Tensor> {
    let ts: Vec<B::Tensor> = parts
        .iter()
        .map(|p| {
            let n = p.numel() / c;
            be.transpose_last2(&be.reshape(p, &[1, n, c])?)
        })
        .collect::<Result<_>>()?;
    let refs: Vec<&B::Tensor> = ts.iter().collect();
    let cat = be.concat_last(&refs)?; // [1, c, K·n]
    be.transpose_last2(&cat)
}

/// Refuse a NaN / infinite occupancy field instead of meshing it (every comparison with NaN is
/// false, so it would silently read as empty space).
fn check_finite(pass: &str, logits: &[f32]) -> Result<()> {
    let bad = logits.iter().filter(|v| !v.is_finite()).count();
    if bad > 0 {
        return Err(Error::invalid(format!(
            "{pass}: {bad} of {} occupancy logits are not finite (NaN or infinite): the flow \
             model or the decoder diverged on this input",
            logits.len()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::CpuBackend;

    /// A tiny random model folder (object frame) in a fresh temp folder named by `tag`.
    fn tiny_model_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("contactgen-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        crate::models::random::write_tiny_model_dir(&dir, false, 8, 32, 16, &[16, 8, 8], 3)
            .unwrap();
        dir
    }

    /// `args.background_carving` is read from pipeline.json, and refused (naming the file) with
    /// unknown keys or a model that does not generate in the view frame.
    #[test]
    fn background_carving_is_read_and_needs_the_view_frame() {
        let dir = tiny_model_dir("carve");
        let pj = dir.join("pipeline.json");
        let base: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&pj).unwrap()).unwrap();
        assert!(ModelDir::open(&dir).unwrap().carving.is_none());
        let with = |frame: Option<&str>, carving: serde_json::Value| {
            let mut v = base.clone();
            let args = if v.get("args").is_some() {
                v["args"].as_object_mut().unwrap()
            } else {
                v.as_object_mut().unwrap()
            };
            if let Some(f) = frame {
                args.insert("frame".into(), serde_json::json!(f));
            }
            args.insert("background_carving".into(), carving);
            std::fs::write(&pj, serde_json::to_string(&v).unwrap()).unwrap();
            ModelDir::open(&dir)
        };
        let md = with(Some("view"), serde_json::json!({"margin": 2, "logit": 8.0})).unwrap();
        let c = md.carving.unwrap();
        assert_eq!((c.margin, c.logit), (2, 8.0));
        let e = with(None, serde_json::json!({})).err().unwrap().to_string();
        assert!(e.contains("pipeline.json") && e.contains("\"view\""), "{e}");
        let e = with(Some("view"), serde_json::json!({"radius": 1}))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("pipeline.json") && e.contains("radius"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The library refuses out-of-frame and non-finite contacts with a clear error, and clamps /
    /// drops them only when the options say so (listing them in the result).
    #[test]
    fn reconstruct_checks_contacts_against_the_frame() {
        let dir = tiny_model_dir("frame");
        let md = ModelDir::open(&dir).unwrap();
        let be = CpuBackend;
        let cond = Rng::new(1).normals(9 * 16);
        let shape = [1usize, 9, 16];
        let mut sampler = md.sampler.clone();
        sampler.steps = 1;
        let opts = |policy| ReconstructOptions {
            guidance: GuidanceParams::defaults(GuidanceKind::Voxel),
            sampler: Some(sampler.clone()),
            contacts_outside: policy,
            ..Default::default()
        };
        let pts = [[0.1f32, 0.2, 0.3], [0.0, 0.7, 0.0]];
        let r = Reconstructor::from_dir(&be, &md, opts(OutsideFrame::Error)).unwrap();
        let e = r.reconstruct(&cond, &shape, &pts).unwrap_err().to_string();
        for want in [
            "contacts[1]",
            "(0, 0.7, 0)",
            "[-0.5, 0.5]³",
            "contacts_outside",
        ] {
            assert!(e.contains(want), "{want:?} missing in {e}");
        }
        for policy in [OutsideFrame::Error, OutsideFrame::Clamp, OutsideFrame::Drop] {
            let r = Reconstructor::from_dir(&be, &md, opts(policy)).unwrap();
            let e = r
                .reconstruct(&cond, &shape, &[[0.0, f32::NAN, 0.0]])
                .unwrap_err()
                .to_string();
            assert!(e.contains("contacts[0]") && e.contains("non-finite"), "{e}");
        }
        let r = Reconstructor::from_dir(&be, &md, opts(OutsideFrame::Clamp)).unwrap();
        let out = r.reconstruct(&cond, &shape, &pts).unwrap();
        assert_eq!(out.contacts, vec![[0.1, 0.2, 0.3], [0.0, 0.5, 0.0]]);
        assert_eq!(out.contacts_outside.len(), 1);
        assert_eq!(out.contacts_outside[0].at, "contacts[1]");
        assert_eq!(out.sources.len(), 2);
        let r = Reconstructor::from_dir(&be, &md, opts(OutsideFrame::Drop)).unwrap();
        let out = r.reconstruct(&cond, &shape, &pts).unwrap();
        assert_eq!(out.contacts, vec![[0.1, 0.2, 0.3]]);
        assert_eq!(out.contacts_outside.len(), 1);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
