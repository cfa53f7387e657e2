//! The paper's synthetic experiment (Table I; `shared/reference/evaluation.md`), behind
//! `contactgen bench synthetic`.
//!
//! Per object (unit-frame GT mesh `G`, index `i`, seed `s_i = seed + i`):
//! 1. render `G` at `side²` from a seeded TRELLIS view ([`crate::render::trellis_view`]`(s_i)`,
//!    radius 2, fov 40°, Z up), black background;
//! 2. occlude half of the image ([`scene::Occluder`]: the right half, or a half-plane through
//!    the centre at a seeded angle): the input image is the render with the occluder black, the
//!    mask Amodal3R's gray convention (0 occluded, 188 visible, 255 background);
//! 3. draw `contacts` (10) points uniform on the part of `G` not visible in the rendered view,
//!    by the depth buffer ([`scene::sample_contacts`]);
//! 4. per condition build the flow condition from the image (the same front end as
//!    `reconstruct`: [`crate::conditioning::prepare_image_inputs`] + DINOv2):
//!    - `oracle`: the render as it is (Amodal3R preprocessing without a crop; the 3D map is
//!      the identity);
//!    - `visible`: the visible-part crop of method.md §4 ([`crate::vision::crop`]) first; the
//!      crop's image similarity becomes the weak-perspective 3D similarity `S`
//!      ([`scene::crop_similarity`]); contacts go to the generator frame as `S(c)` and
//!      predictions come back as `S⁻¹(P)` (TRELLIS models: TRELLIS's own alpha-box crop, mapped
//!      the same way; they have no oracle condition);
//!    - a model that generates in the camera's view frame (pipeline.json `"frame": "view"`,
//!      [`crate::pipeline::GeneratorFrame`]: the embedded default) has the rendering camera's
//!      view rotation after `S` (`S ← R_view ∘ S`, the oracle's too), so contacts and
//!      predictions cross between the GT frame and the view frame through the same map;
//! 5. reconstruct with each guidance kind ([`crate::pipeline::Reconstructor`], noise seed `s_i`);
//!    the unguided result is the reference pass of a guided run when one ran (same noise, same
//!    sampler: identical), else its own pass;
//! 6. the `box` baseline ([`baseline::box_baseline`]; no network, the same for every condition);
//!    `gt-voxels`: the GT's own solid occupancy in the generator frame `S(G)` at the model's
//!    occupancy resolution (clipped to the unit cube, as a training target is), meshed and mapped
//!    back as a prediction is: the best any generator of that resolution can score under the
//!    condition's frame (it needs a network method beside it, for the frame and resolution);
//! 7. metrics in the GT unit frame against `G`: CD-L1, CD-L2, F@0.01/0.02/0.05
//!    ([`crate::geometry::evaluate`], `samples` points per surface, seed = the run's seed) and the
//!    contact distance (mean, max, signed mean) of the 10 contacts.
//!
//! Outputs under `out/`: `results.json` (options, per object the camera, occluder, contacts and
//! per condition the similarity and preprocessing; `rows`: one per object × method ×
//! condition), `table.md` ([`table::table_md`]), and per object `objects/<id>/`: `input.png`,
//! `mask.png`, `contacts.txt`, the predictions `<condition>_<method>.ply` (GT frame) and one
//! panel per condition `panel_<condition>.png` ([`panel`]).

pub mod baseline;
pub mod panel;
pub mod scene;
pub mod table;

use crate::backend::Backend;
use crate::conditioning::{
    find_dinov2, image_condition, prepare_image_inputs, ImageOptions, MaskSource,
};
use crate::geometry::{contact_distance, evaluate, marching_cubes, read_mesh, write_mesh, Mesh};
use crate::guidance::{GuidanceKind, GuidanceParams};
use crate::models::dinov2::{Dinov2, Dinov2Weights};
use crate::pipeline::{GeneratorFrame, ModelDir, ReconstructOptions, Reconstructor};
use crate::render::{trellis_view, Camera, Renderer, SceneObject};
use crate::vision::crop::CropParams;
use crate::vision::image_io::save_png;
use crate::{Error, Result};
use glam::Vec3;
use scene::{ContactRegion, Occluder};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A method of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// The network with this guidance (`None` = unguided).
    Net(GuidanceKind),
    /// The box baseline.
    Box,
    /// The GT's own occupancy in the generator frame: the frame's and resolution's ceiling.
    GtVoxels,
}

impl Method {
    pub fn parse(s: &str) -> Result<Method> {
        match s {
            "box" => Ok(Method::Box),
            "gt-voxels" => Ok(Method::GtVoxels),
            o => GuidanceKind::parse(o).map(Method::Net).map_err(|_| {
                Error::usage(format!(
                    "--methods: unknown method {o:?}; expected none, voxel, latent, feature, box \
                     or gt-voxels"
                ))
            }),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Method::Net(k) => k.name(),
            Method::Box => "box",
            Method::GtVoxels => "gt-voxels",
        }
    }
}

/// An input condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Condition {
    Oracle,
    Visible,
}

impl Condition {
    pub fn parse(s: &str) -> Result<Condition> {
        match s {
            "oracle" => Ok(Condition::Oracle),
            "visible" => Ok(Condition::Visible),
            o => Err(Error::usage(format!(
                "--conditions: unknown condition {o:?}; expected oracle or visible"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Condition::Oracle => "oracle",
            Condition::Visible => "visible",
        }
    }
}

/// Options of [`run`].
#[derive(Clone, Debug)]
pub struct SyntheticOptions {
    pub model: PathBuf,
    /// The shared layout (`manifest.json` + `unit/*.ply`), a folder with `unit/`, or a flat
    /// folder of meshes (.ply/.obj/.glb/.gltf).
    pub meshes: PathBuf,
    /// The first N objects (manifest or file-name order); `None` = all.
    pub objects: Option<usize>,
    pub seed: u64,
    pub out: PathBuf,
    /// `"right"` or `"halfplane"`.
    pub occluder: String,
    pub methods: Vec<Method>,
    pub conditions: Vec<Condition>,
    /// Sampler steps override.
    pub steps: Option<usize>,
    /// CFG strength override (default: the model's pipeline.json).
    pub cfg: Option<f64>,
    /// Time-warp override (`rescale_t`; default: the model's pipeline.json).
    pub rescale_t: Option<f64>,
    /// Render side in pixels (default 518).
    pub side: usize,
    /// Surface samples per mesh for the Chamfer / F-score (default 100 000).
    pub samples: usize,
    /// Contacts per object (default 10).
    pub contacts: usize,
    pub contacts_on: ContactRegion,
    pub crop: CropParams,
    /// Dilation kernel of the occluded mask (default 3).
    pub kernel_size: usize,
    pub dinov2: Option<PathBuf>,
    pub quiet: bool,
    /// Mesh only the largest connected occupied region of each prediction (as `reconstruct`).
    pub largest_only: bool,
    /// Background carving of the network's predictions ([`crate::vision::silhouette`]).
    pub carve: crate::vision::silhouette::CarveMode,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        SyntheticOptions {
            model: PathBuf::new(),
            meshes: PathBuf::new(),
            objects: None,
            seed: 0,
            out: PathBuf::new(),
            occluder: "right".to_string(),
            methods: vec![
                Method::Net(GuidanceKind::None),
                Method::Net(GuidanceKind::Voxel),
                Method::Net(GuidanceKind::Latent),
                Method::Net(GuidanceKind::Feature),
                Method::Box,
            ],
            conditions: vec![Condition::Oracle, Condition::Visible],
            steps: None,
            cfg: None,
            rescale_t: None,
            side: crate::vision::SIDE,
            samples: 100_000,
            contacts: 10,
            contacts_on: ContactRegion::Hidden,
            crop: CropParams::default(),
            kernel_size: 3,
            dinov2: None,
            quiet: false,
            largest_only: true,
            carve: crate::vision::silhouette::CarveMode::Auto,
        }
    }
}

/// `(id, path)` of the meshes of `dir` (see [`SyntheticOptions::meshes`]), in order.
pub fn list_meshes(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let manifest = dir.join("manifest.json");
    if manifest.is_file() {
        let text = std::fs::read_to_string(&manifest).map_err(|e| Error::io(&manifest, e))?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| Error::format(&manifest, format!("not valid JSON: {e}")))?;
        let arr = v
            .as_array()
            .ok_or_else(|| Error::format(&manifest, "expected a JSON array of objects"))?;
        return arr
            .iter()
            .enumerate()
            .map(|(k, e)| {
                let id = e["id"].as_str();
                let p = e["unit_ply"].as_str();
                match (id, p) {
                    (Some(id), Some(p)) => Ok((id.to_string(), dir.join(p))),
                    _ => Err(Error::format(
                        &manifest,
                        format!("entry {k} lacks a string \"id\" or \"unit_ply\""),
                    )),
                }
            })
            .collect();
    }
    let d = if dir.join("unit").is_dir() {
        dir.join("unit")
    } else {
        dir.to_path_buf()
    };
    let rd = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
    let mut out = Vec::new();
    for e in rd {
        let p = e.map_err(|e| Error::io(&d, e))?.path();
        let ext = p
            .extension()
            .and_then(|x| x.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        if p.is_file() && ["ply", "obj", "glb", "gltf"].contains(&ext.as_str()) {
            let id = p
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            out.push((id, p));
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(Error::invalid(format!(
            "{}: no manifest.json and no .ply/.obj/.glb/.gltf meshes",
            d.display()
        )));
    }
    Ok(out)
}

/// Whether a mesh already lies in the unit frame (bounding box centred within 1e-3, longest side
/// within 1% of 1).
fn is_unit(m: &Mesh) -> bool {
    match m.bounds() {
        Some((lo, hi)) => {
            let side = (hi - lo).max_element();
            (side - 1.0).abs() < 0.01 && ((lo + hi) * 0.5).abs().max_element() < 1e-3
        }
        None => false,
    }
}

/// Object colours (linear RGB), by object index.
const PALETTE: [[f32; 3]; 6] = [
    [0.85, 0.55, 0.35],
    [0.45, 0.65, 0.90],
    [0.60, 0.80, 0.45],
    [0.90, 0.75, 0.40],
    [0.75, 0.50, 0.80],
    [0.50, 0.80, 0.80],
];

/// Metrics of `pred` (GT frame) against `gt` and the contacts, as a JSON object (an `error` key
/// instead when the prediction is empty).
pub fn score(pred: &Mesh, gt: &Mesh, contacts: &[Vec3], samples: usize, seed: u64) -> Value {
    if pred.faces.is_empty() {
        return json!({"error": "empty prediction (no occupied voxel)"});
    }
    let m = match evaluate(pred, gt, samples, seed) {
        Ok(m) => m,
        Err(e) => return json!({"error": e.to_string()}),
    };
    let c = match contact_distance(pred, contacts) {
        Ok(c) => c,
        Err(e) => return json!({"error": e.to_string()}),
    };
    json!({
        "cd_l1": m.cd_l1, "cd_l2": m.cd_l2, "f_001": m.f_001, "f_002": m.f_002, "f_005": m.f_005,
        "precision": m.precision, "recall": m.recall,
        "contact_mean": c.mean, "contact_max": c.max, "contact_signed_mean": c.signed_mean,
        "contact_distances": c.distances,
        "faces": pred.faces.len(),
    })
}

fn v3(v: Vec3) -> Value {
    json!([v.x, v.y, v.z])
}

struct Progress {
    t0: Instant,
    done: usize,
    total: usize,
    quiet: bool,
}

impl Progress {
    fn step(&mut self, what: &str) {
        self.done += 1;
        if self.quiet {
            return;
        }
        let el = self.t0.elapsed().as_secs_f64();
        let left = el / self.done as f64 * (self.total - self.done) as f64;
        eprintln!(
            "[synthetic {}/{}] {what}: {el:.1}s elapsed, ~{left:.0}s left",
            self.done, self.total
        );
    }
}

/// Run the protocol with backend `be` and `renderer`; writes the outputs and returns
/// `results.json`'s content. All files and options are checked before any GPU work.
pub fn run<B: Backend>(be: &B, renderer: &Renderer<'_>, o: &SyntheticOptions) -> Result<Value> {
    if o.methods.is_empty() || o.conditions.is_empty() {
        return Err(Error::usage(
            "synthetic: --methods and --conditions must not be empty",
        ));
    }
    if o.side < 16 || o.side > 4096 {
        return Err(Error::usage(format!(
            "synthetic: --side {} must be in 16..=4096",
            o.side
        )));
    }
    if o.contacts == 0 || o.samples == 0 {
        return Err(Error::usage(
            "synthetic: --contacts and --samples must be ≥ 1",
        ));
    }
    Occluder::parse(&o.occluder, 0)?;
    let kinds: Vec<GuidanceKind> = o
        .methods
        .iter()
        .filter_map(|m| match m {
            Method::Net(k) => Some(*k),
            Method::Box | Method::GtVoxels => None,
        })
        .collect();
    let gt_voxels = o.methods.contains(&Method::GtVoxels);
    if gt_voxels && kinds.is_empty() {
        return Err(Error::usage(
            "synthetic: --methods gt-voxels needs a network method beside it (none, voxel, latent \
             or feature): it takes the model's frame and occupancy resolution",
        ));
    }
    let mut list = list_meshes(&o.meshes)?;
    if let Some(n) = o.objects {
        if n == 0 {
            return Err(Error::usage("synthetic: --objects must be ≥ 1"));
        }
        list.truncate(n);
    }
    let mut gts = Vec::new();
    for (id, p) in &list {
        let m = read_mesh(p)?;
        if m.faces.is_empty() {
            return Err(Error::format(p, "the mesh has no faces"));
        }
        let unit = is_unit(&m);
        let m = if unit {
            m
        } else {
            crate::geometry::normalize_to_unit(&m)
                .map_err(|e| Error::format(p, e.to_string()))?
                .0
        };
        gts.push((id.clone(), p.clone(), m, !unit));
    }
    // the model, DINOv2 and the sampler (host checks first)
    let mut net = None;
    let mut amodal = true;
    if !kinds.is_empty() {
        let md = ModelDir::open(&o.model)?;
        let (want_c, am) = match &md.flow.config {
            crate::weights::config::ModelConfig::Flow(f) => (f.cond_channels, f.amodal),
            _ => {
                return Err(Error::invalid(
                    "pipeline.json's sparse_structure_flow_model is not a flow model",
                ))
            }
        };
        amodal = am;
        if !amodal && o.conditions.contains(&Condition::Oracle) {
            return Err(Error::invalid(format!(
                "{}: a TRELLIS (non-amodal) model re-crops every image from its alpha mask, so it \
                 has no oracle condition; use --conditions visible",
                o.model.display()
            )));
        }
        let dpath = find_dinov2(
            &o.model,
            md.image_cond_model.as_deref(),
            o.dinov2.as_deref(),
        )?;
        let w = Dinov2Weights::open(&dpath)?;
        if w.config.embed_dim != want_c {
            return Err(Error::format(
                &dpath,
                format!(
                    "DINOv2 width {} does not match the flow model's cond_channels {want_c}",
                    w.config.embed_dim
                ),
            ));
        }
        let mut sampler = md.sampler.clone();
        if let Some(s) = o.steps {
            sampler.steps = s;
        }
        if let Some(w) = o.cfg {
            sampler.cfg_strength = w;
        }
        if let Some(r) = o.rescale_t {
            sampler.rescale_t = r;
        }
        sampler.validate()?;
        net = Some((md, w, sampler));
    }
    std::fs::create_dir_all(&o.out).map_err(|e| Error::io(&o.out, e))?;
    // each kind's guidance parameters: the paper's, or the model folder's own
    // (pipeline.json contact_guidance)
    let mut guidance = Vec::new();
    if let Some((md, _, _)) = &net {
        for &k in &kinds {
            guidance.push((k, GuidanceParams::for_model(k, &md.pipeline)?));
        }
    }
    let params_of = |k: GuidanceKind| {
        guidance
            .iter()
            .find(|(g, _)| *g == k)
            .map(|(_, p)| p.clone())
            .unwrap_or_else(|| GuidanceParams::defaults(k))
    };
    let gen_frame = net
        .as_ref()
        .map_or(GeneratorFrame::Object, |(md, _, _)| md.frame);
    let occluder_fill = net.as_ref().and_then(|(md, _, _)| md.occluder_fill);
    let carving = match &net {
        Some((md, _, _)) => o.carve.resolve(
            md.carving,
            md.frame == GeneratorFrame::View,
            &o.model.join("pipeline.json"),
        )?,
        None => None,
    };
    let mut loaded = match &net {
        Some((md, w, sampler)) => {
            let dino = Dinov2::load(be, w)?;
            let init = if kinds.contains(&GuidanceKind::Latent) {
                GuidanceKind::Latent
            } else {
                GuidanceKind::Feature
            };
            let opts = ReconstructOptions {
                guidance: GuidanceParams::for_model(init, &md.pipeline)?,
                sampler: Some(sampler.clone()),
                seed: o.seed,
                noise: None,
                quiet: true,
                features_on_host: None,
                // hidden-side contacts mapped by a visible-part crop can leave the frame: they
                // are clamped onto it (recorded per row) instead of failing the row
                contacts_outside: crate::geometry::OutsideFrame::Clamp,
                // the benchmark scores the stage-1 occupancy
                stage2: crate::stage2::Stage2Mode::Off,
                stage2_sampler: None,
                background: None,
            };
            Some((dino, Reconstructor::from_dir(be, md, opts)?))
        }
        None => None,
    };
    let per_obj = o.conditions.len() * (kinds.len() + usize::from(gt_voxels))
        + usize::from(o.methods.contains(&Method::Box));
    let mut prog = Progress {
        t0: Instant::now(),
        done: 0,
        total: per_obj * gts.len(),
        quiet: o.quiet,
    };
    let mut rows: Vec<Value> = Vec::new();
    let mut objects: Vec<Value> = Vec::new();
    let n_obj = gts.len();
    for (i, (id, path, gt, normalized)) in gts.iter().enumerate() {
        let si = o.seed.wrapping_add(i as u64);
        let dir = o.out.join("objects").join(id);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let (yaw, pitch) = trellis_view(si);
        let cam = Camera::trellis(
            yaw,
            pitch,
            crate::render::camera::TRELLIS_RADIUS,
            crate::render::camera::TRELLIS_FOV_DEG,
            o.side,
            o.side,
        )?;
        let frame = renderer.render(
            &cam,
            &[SceneObject {
                mesh: gt,
                colour: PALETTE[i % PALETTE.len()],
                id: 1,
            }],
        )?;
        let occluder = Occluder::parse(&o.occluder, si)?;
        let occ = occluder.mask(o.side, o.side);
        let (rgb, mask, visible) = scene::input_image(&frame, &occ, 1);
        let (r, u, f) = cam.basis();
        let mut obj = json!({
            "id": id, "index": i, "mesh": path.display().to_string(), "normalized": normalized,
            "camera": {"yaw": yaw, "pitch": pitch, "radius": crate::render::camera::TRELLIS_RADIUS,
                       "fov_deg": crate::render::camera::TRELLIS_FOV_DEG, "side": o.side,
                       "eye": v3(cam.eye), "right": v3(r), "up": v3(u), "forward": v3(f),
                       "renderer": renderer.name()},
            "occluder": match occluder { Occluder::RightHalf => json!({"kind": "right"}),
                                         Occluder::HalfPlane { angle } => json!({"kind": "halfplane", "angle": angle}) },
            "object_pixels": frame.count(1), "visible_pixels": visible,
        });
        let skip = |obj: &mut Value, why: String, objects: &mut Vec<Value>, prog: &mut Progress| {
            if !o.quiet {
                eprintln!("[synthetic] object {}/{n_obj} {id}: skipped: {why}", i + 1);
            }
            obj["skipped"] = json!(why);
            objects.push(obj.clone());
            for _ in 0..per_obj {
                prog.step(&format!("object {}/{n_obj} {id} (skipped)", i + 1));
            }
        };
        if visible == 0 {
            skip(
                &mut obj,
                "no visible pixel after occlusion".into(),
                &mut objects,
                &mut prog,
            );
            continue;
        }
        let contacts = match scene::sample_contacts(
            gt,
            &cam,
            &frame,
            1,
            &occ,
            o.contacts_on,
            o.contacts,
            si,
        ) {
            Ok(c) => c,
            Err(e) => {
                skip(&mut obj, e.to_string(), &mut objects, &mut prog);
                continue;
            }
        };
        obj["contacts"] = json!(contacts.iter().map(|c| [c.x, c.y, c.z]).collect::<Vec<_>>());
        let img_path = dir.join("input.png");
        let mask_path = dir.join("mask.png");
        save_png(&rgb, &img_path)?;
        save_png(&mask, &mask_path)?;
        crate::geometry::write_contacts(
            dir.join("contacts.txt"),
            &contacts,
            &format!(
                "{id}: contacts ({}) in the unit frame",
                o.contacts_on.name()
            ),
        )?;
        // the box baseline, shared by every condition
        let box_row = if o.methods.contains(&Method::Box) {
            let t = Instant::now();
            let v = match baseline::box_baseline(&cam, &frame, &occ, 1) {
                Ok((m, e)) => {
                    write_mesh(dir.join("box.ply"), &m)?;
                    let mut v = score(&m, gt, &contacts, o.samples, o.seed);
                    v["box_depth"] = json!(e);
                    v
                }
                Err(e) => json!({"error": e.to_string()}),
            };
            prog.step(&format!("object {}/{n_obj} {id} · box", i + 1));
            Some((v, t.elapsed().as_secs_f64()))
        } else {
            None
        };
        let mut conds = serde_json::Map::new();
        for &c in &o.conditions {
            let mut preds: Vec<(Method, Mesh)> = Vec::new();
            let mut cinfo = json!({});
            'net: {
                if let Some((dino, rec)) = loaded.as_mut() {
                    let opts = ImageOptions {
                        image: img_path.clone(),
                        masks: MaskSource::Gray(mask_path.clone()),
                        crop: (c == Condition::Visible).then(|| o.crop.clone()),
                        kernel_size: o.kernel_size,
                        occluder_fill,
                    };
                    let side = GeneratorSide {
                        frame: gen_frame,
                        carving,
                    };
                    let ConditionInputs {
                        report,
                        sim,
                        cond,
                        cond_shape,
                        background,
                    } = match condition_inputs(be, dino, &opts, amodal, c, &cam, side) {
                        Ok(v) => v,
                        Err(e) => {
                            // this object's condition fails (e.g. nothing visible is left after
                            // dilating the occluded mask): error rows, the run goes on
                            let msg = e.to_string();
                            if !o.quiet {
                                eprintln!("[synthetic] {id} · {}: {msg}", c.name());
                            }
                            cinfo = json!({"error": msg});
                            for k in &kinds {
                                rows.push(row(id, i, k.name(), c.name(), json!({"error": msg})));
                                prog.step(&format!(
                                    "object {}/{n_obj} {id} · {} · {} (failed)",
                                    i + 1,
                                    c.name(),
                                    k.name()
                                ));
                            }
                            break 'net;
                        }
                    };
                    cinfo = json!({"similarity": {"scale": sim.scale, "translation": v3(sim.translation),
                                                  "rotation_xyzw": sim.rotation.to_array(),
                                                  "frame": gen_frame.name()},
                               "preprocessing": report});
                    let gen_contacts: Vec<[f32; 3]> =
                        contacts.iter().map(|p| sim.apply(*p).to_array()).collect();
                    // how many the reconstructor clamps onto the generator's frame
                    cinfo["contacts_clamped"] = json!(gen_contacts
                        .iter()
                        .filter(|p| !crate::geometry::contacts::in_frame(Vec3::from(**p)))
                        .count());
                    rec.options.seed = si;
                    rec.options.background = background;
                    // guided kinds first: their reference pass is the unguided result
                    let mut order: Vec<GuidanceKind> = kinds
                        .iter()
                        .copied()
                        .filter(|k| *k != GuidanceKind::None)
                        .collect();
                    if kinds.contains(&GuidanceKind::None) {
                        order.push(GuidanceKind::None);
                    }
                    // (logits, carved voxels) of the unguided reference pass
                    let mut reference: Option<(Vec<f32>, Option<Vec<bool>>)> = None;
                    // the occupancy resolution of the predictions (for gt-voxels)
                    let mut out_res: Option<usize> = None;
                    for k in order {
                        let t = Instant::now();
                        rec.options.guidance = params_of(k);
                        let logits = if k == GuidanceKind::None {
                            match reference.take() {
                                Some(l) => Ok(l),
                                None => rec
                                    .reconstruct(&cond, &cond_shape, &[])
                                    .map(|r| (r.logits, r.carved)),
                            }
                        } else {
                            rec.reconstruct(&cond, &cond_shape, &gen_contacts).map(|r| {
                                if reference.is_none() {
                                    if let Some(p) = &r.reference {
                                        reference = Some((p.logits.clone(), p.carved.clone()));
                                    }
                                }
                                (r.logits, r.carved)
                            })
                        };
                        let mut v = match logits {
                            Ok((l, carved)) => {
                                let res = (l.len() as f64).cbrt().round() as usize;
                                out_res = Some(res);
                                let m = mesh_back(l, res, o.largest_only, &sim, carved.as_deref())?;
                                if !m.faces.is_empty() {
                                    write_mesh(
                                        dir.join(format!("{}_{}.ply", c.name(), k.name())),
                                        &m,
                                    )?;
                                }
                                let v = score(&m, gt, &contacts, o.samples, o.seed);
                                preds.push((Method::Net(k), m));
                                v
                            }
                            Err(e) => json!({"error": e.to_string()}),
                        };
                        v["seconds"] = json!(t.elapsed().as_secs_f64());
                        rows.push(row(id, i, Method::Net(k).name(), c.name(), v));
                        prog.step(&format!(
                            "object {}/{n_obj} {id} · {} · {}",
                            i + 1,
                            c.name(),
                            k.name()
                        ));
                    }
                    if gt_voxels {
                        let t = Instant::now();
                        let mut v = match out_res {
                            Some(r) => {
                                let m = gt_voxels_mesh(gt, &sim, r, o.largest_only)?;
                                if !m.faces.is_empty() {
                                    write_mesh(
                                        dir.join(format!("{}_gt-voxels.ply", c.name())),
                                        &m,
                                    )?;
                                }
                                let mut v = score(&m, gt, &contacts, o.samples, o.seed);
                                v["resolution"] = json!(r);
                                v
                            }
                            None => json!({"error": "no network prediction gave the resolution"}),
                        };
                        v["seconds"] = json!(t.elapsed().as_secs_f64());
                        rows.push(row(id, i, Method::GtVoxels.name(), c.name(), v));
                        prog.step(&format!(
                            "object {}/{n_obj} {id} · {} · gt-voxels",
                            i + 1,
                            c.name()
                        ));
                    }
                }
            }
            if let Some((v, secs)) = &box_row {
                let mut v = v.clone();
                v["seconds"] = json!(secs);
                rows.push(row(id, i, "box", c.name(), v));
            }
            // the panel
            let pick = |k: GuidanceKind| {
                preds
                    .iter()
                    .find(|(m, _)| *m == Method::Net(k))
                    .map(|(_, m)| m)
            };
            // the occluder in the colour the model was given it in (its "occluder_fill"; black,
            // as rendered, for the released models); the picture uncropped, the mask undilated
            let mut input_tile = rgb.clone();
            if let Some(fill) = occluder_fill {
                for (px, _) in input_tile
                    .data
                    .chunks_exact_mut(3)
                    .zip(&occ)
                    .filter(|(_, &o)| o)
                {
                    px.copy_from_slice(&fill);
                }
            }
            panel::draw_contacts(&mut input_tile, &cam, &contacts);
            let mut tiles = vec![input_tile];
            let mut heats = Vec::new();
            for k in [GuidanceKind::None, GuidanceKind::Feature] {
                match pick(k).filter(|m| !m.faces.is_empty()) {
                    Some(m) => {
                        let (mut h, mean) = panel::heatmap(renderer, &cam, m, gt)?;
                        heats.push((k, h.clone(), m));
                        panel::draw_contacts(&mut h, &cam, &contacts);
                        cinfo[format!("heatmap_mean_{}", k.name())] = json!(mean);
                        tiles.push(h);
                    }
                    None => tiles.push(panel::blank(o.side)),
                }
            }
            let zoom = match heats.last() {
                Some((_, h, m)) => panel::zoom_tile(h, &cam, m, contacts[0])?,
                None => panel::blank(o.side),
            };
            tiles.push(zoom);
            tiles.push(panel::mesh_view(
                renderer,
                &cam,
                gt,
                pick(GuidanceKind::None),
                pick(GuidanceKind::Feature),
                &contacts,
            )?);
            let pp = dir.join(format!("panel_{}.png", c.name()));
            save_png(&panel::compose(&tiles), &pp)?;
            cinfo["panel"] = json!(pp.display().to_string());
            conds.insert(c.name().to_string(), cinfo);
        }
        obj["conditions"] = Value::Object(conds);
        objects.push(obj);
    }
    // rows in the requested method order
    let names: Vec<&str> = o.methods.iter().map(|m| m.name()).collect();
    rows.sort_by_key(|r| {
        let m = r["method"].as_str().unwrap_or("");
        let c = r["condition"].as_str().unwrap_or("");
        (
            r["object_index"].as_u64().unwrap_or(0),
            o.conditions.iter().position(|x| x.name() == c),
            names.iter().position(|x| *x == m),
        )
    });
    let cond_names: Vec<&str> = o.conditions.iter().map(|c| c.name()).collect();
    let notes = vec![
        format!("{} objects from {}, seed {}, render side {} ({} renderer)", n_obj, o.meshes.display(), o.seed, o.side, renderer.name()),
        format!("camera: TRELLIS framing (radius 2, fov 40°, looking at the origin, Z up), seeded yaw/pitch; occluder: {}", o.occluder),
        format!("{} contacts per object on the surface {} from the camera (depth buffer)", o.contacts, o.contacts_on.name()),
        format!("metrics in the GT unit frame, {} surface samples per mesh; visible condition: crop fraction {}, left offset {}", o.samples, o.crop.fraction, o.crop.left_offset),
        "box: the visible pixels' depths back-projected, the box they span in camera axes, extruded along the view to the median of its three sides (no network; the same under every condition)".to_string(),
        "gt-voxels (when run): the GT's own solid occupancy in the generator frame at the model's resolution, clipped to the unit cube and mapped back as predictions are (the best a generator can score in that frame)".to_string(),
        match &net {
            Some((_, _, sp)) => format!("sampler steps: {}, cfg {}, rescale_t {}", sp.steps, sp.cfg_strength, sp.rescale_t),
            None => "sampler steps: –, cfg –, rescale_t –".to_string(),
        },
        format!("meshes: {}", if o.largest_only { "the largest connected occupied region of each prediction" } else { "every occupied region" }),
        match carving {
            Some(p) => format!("background carving: on (margin {} px, logit cap {})", p.margin, p.logit),
            None => "background carving: off".to_string(),
        },
    ];
    let md = table::table_md(&rows, &names, &cond_names, &notes);
    let tp = o.out.join("table.md");
    std::fs::write(&tp, &md).map_err(|e| Error::io(&tp, e))?;
    let results = json!({
        "protocol": {
            "model": o.model.display().to_string(), "meshes": o.meshes.display().to_string(),
            "seed": o.seed, "side": o.side, "samples": o.samples, "contacts": o.contacts,
            "contacts_on": o.contacts_on.name(), "occluder": o.occluder,
            "methods": names, "conditions": cond_names,
            "steps": net.as_ref().map(|n| n.2.steps),
            "cfg_strength": net.as_ref().map(|n| n.2.cfg_strength),
            "rescale_t": net.as_ref().map(|n| n.2.rescale_t),
            "crop": {"fraction": o.crop.fraction, "left_offset": o.crop.left_offset, "out_size": o.crop.out_size},
            "kernel_size": o.kernel_size, "renderer": renderer.name(),
            "regions": if o.largest_only { "largest" } else { "all" },
            "background_carving": carving.map(|p| p.json()),
            "seconds": prog.t0.elapsed().as_secs_f64(),
            "notes": notes,
        },
        "objects": objects,
        "rows": rows,
    });
    let rp = o.out.join("results.json");
    std::fs::write(&rp, serde_json::to_string_pretty(&results).expect("json"))
        .map_err(|e| Error::io(&rp, e))?;
    Ok(results)
}

/// What the network is given for one input condition.
struct ConditionInputs {
    /// The preprocessing report.
    report: Value,
    /// GT frame → generator frame (`S(GT frame)`: the crop's, then the camera's view rotation
    /// for a model that generates in the view frame).
    sim: crate::geometry::Similarity,
    cond: Vec<f32>,
    cond_shape: Vec<usize>,
    /// The picture's background, when the predictions are carved.
    background: Option<crate::vision::silhouette::BackgroundPicture>,
}

/// The frame a model generates in and how its predictions are carved.
#[derive(Clone, Copy)]
struct GeneratorSide {
    frame: GeneratorFrame,
    carving: Option<crate::vision::silhouette::CarveParams>,
}

/// The flow condition of one input condition ([`ConditionInputs`]).
fn condition_inputs<B: Backend>(
    be: &B,
    dino: &Dinov2<B>,
    opts: &ImageOptions,
    amodal: bool,
    c: Condition,
    cam: &Camera,
    side: GeneratorSide,
) -> Result<ConditionInputs> {
    let GeneratorSide { frame, carving } = side;
    let inputs = prepare_image_inputs(opts, amodal)?;
    let background = match (&inputs.amodal, carving) {
        (Some(a), Some(p)) => Some(crate::vision::silhouette::BackgroundPicture::new(a, p)?),
        _ => None,
    };
    let crop = match (c, &inputs.amodal) {
        (Condition::Oracle, _) => crate::geometry::Similarity::IDENTITY,
        (Condition::Visible, Some(a)) => match &a.crop {
            Some(ci) => scene::visible_crop_similarity(cam, ci),
            None => crate::geometry::Similarity::IDENTITY,
        },
        (Condition::Visible, None) => {
            let b = inputs.report["crop_box"]
                .as_array()
                .map(|a| a.iter().filter_map(|x| x.as_i64()).collect::<Vec<_>>())
                .filter(|a| a.len() == 4)
                .ok_or_else(|| Error::invalid("TRELLIS preprocessing reported no crop box"))?;
            scene::box_crop_similarity(
                cam,
                [b[0], b[1], b[2], b[3]],
                (cam.width, cam.height),
                crate::vision::SIDE,
            )
        }
    };
    let sim = frame.similarity(cam, crop);
    let (cond, cond_shape) = image_condition(be, dino, &inputs)?;
    Ok(ConditionInputs {
        report: inputs.report,
        sim,
        cond,
        cond_shape,
        background,
    })
}

/// The `gt-voxels` prediction: `gt`'s solid occupancy in the generator frame `sim(gt)` at `res`³
/// (the unit cube's grid, so whatever leaves the cube is clipped, as in a training target), as
/// ±1 logits, through [`mesh_back`] as a prediction goes.
pub fn gt_voxels_mesh(
    gt: &Mesh,
    sim: &crate::geometry::Similarity,
    res: usize,
    largest_only: bool,
) -> Result<Mesh> {
    let occ = crate::shapes::occupancy::occupancy(&gt.map_vertices(|p| sim.apply(p)), res)?;
    let logits: Vec<f32> = occ.iter().map(|&o| 2.0 * o - 1.0).collect();
    mesh_back(logits, res, largest_only, sim, None)
}

/// A prediction's mesh in the GT frame: `logits` (`res`³ in the generator frame), their largest
/// occupied region when `largest_only`, meshed at 0 and mapped back by `sim⁻¹`.
/// `carved`: the voxels background carving emptied (counted into the regions, as
/// `reconstruct` meshes).
fn mesh_back(
    mut logits: Vec<f32>,
    res: usize,
    largest_only: bool,
    sim: &crate::geometry::Similarity,
    carved: Option<&[bool]>,
) -> Result<Mesh> {
    if largest_only {
        crate::geometry::keep_largest_component_joined(
            &mut logits,
            res,
            0.0,
            carved.unwrap_or(&[]),
        );
    }
    let inv = sim.inverse();
    Ok(marching_cubes(&logits, res, 0.0)?.map_vertices(|p| inv.apply(p)))
}

fn row(object: &str, index: usize, method: &str, condition: &str, v: Value) -> Value {
    let mut r =
        json!({"object": object, "object_index": index, "method": method, "condition": condition});
    if let (Some(m), Value::Object(extra)) = (r.as_object_mut(), v) {
        m.extend(extra);
    }
    r
}
