//! A small triangle renderer: a scene of meshes (each with a colour and an object id) seen by a
//! [`Camera`] → an RGB image, a view-depth buffer and an object mask ([`Frame`]). Two
//! implementations with the same output: a wgpu *render* pipeline ([`gpu::GpuRenderer`],
//! `kernels/render.wgsl`; runs on lavapipe and on GPUs) and the CPU reference rasteriser
//! [`cpu::render_cpu`].
//!
//! # TRELLIS's render conventions (read from microsoft/TRELLIS)
//! - `dataset_toolkits/blender_script/render.py`: the scene is normalised (`normalize_scene`:
//!   scale = 1 / the longest side of the bounding box, then the box centre moved to the origin,
//!   i.e. the unit frame [-0.5, 0.5]³); the camera sits at
//!   `radius · (cos yaw · cos pitch, sin yaw · cos pitch, sin pitch)` with a TRACK_TO constraint on
//!   an empty at the origin (`TRACK_NEGATIVE_Z`, `UP_Y`: the camera looks at the origin with world
//!   Z up), `lens = 16 / tan(fov/2)` on a 32 mm square sensor (so `fov` is the full field of view
//!   of each side); the stored depth range is `radius ± √3/2`.
//! - `dataset_toolkits/render.py`: `radius = 2`, `fov = 40°`, 512² renders, yaw/pitch from
//!   `sphere_hammersley_sequence` (`utils.py`: `u' = 2u` for `u < ¼` else `⅔u + ⅓`,
//!   `pitch = arccos(1 − 2u') − π/2`, `yaw = 2πv`).
//! - `trellis/utils/render_utils.py` (`yaw_pitch_r_fov_to_extrinsics_intrinsics`, for viewing
//!   results) uses `(sin yaw cos pitch, cos yaw cos pitch, sin pitch)` instead, i.e. yaw measured
//!   from +Y; same look-at with Z up and the same fov on both axes. We follow the dataset
//!   (Blender) convention, [`Camera::trellis`]; [`camera::trellis_view`] draws seeded views.
//! - Backgrounds are black in the conditioning images (premultiplied alpha).
//!
//! # Shading
//! Flat Lambertian: each face's normal `n = normalize((b − a) × (c − a))` is flipped to face the
//! camera (`n·(eye − a) < 0` → `−n`; faces are drawn from both sides), and the face is coloured
//! `colour · (AMBIENT + DIFFUSE · max(0, n·L))` with the light direction `L` fixed in the camera
//! frame ([`LIGHT_CAMERA`], from upper left, in front of the object); the background is black.
//! Both renderers compute the normal on the host; the GPU quantises the colour to 8 bits itself
//! (values may differ from the CPU's `round(255·x)` by one).

pub mod camera;
pub mod cpu;
pub mod gpu;

pub use camera::{trellis_view, Camera};
pub use cpu::render_cpu;
pub use gpu::GpuRenderer;

use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::Vec3;

/// Ambient term of the shading.
pub const AMBIENT: f32 = 0.25;
/// Diffuse weight.
pub const DIFFUSE: f32 = 0.75;
/// Light direction (towards the light) in camera coordinates `(right, up, towards the camera)`,
/// before normalisation.
pub const LIGHT_CAMERA: [f32; 3] = [-0.4, 0.6, 0.7];

/// One mesh of a scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneObject<'a> {
    pub mesh: &'a Mesh,
    /// Linear RGB in [0, 1].
    pub colour: [f32; 3],
    /// Written into [`Frame::mask`]; must be ≥ 1 (0 is the background).
    pub id: u32,
}

/// What a render produces, row-major, `width × height` pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// Interleaved RGB8, black background.
    pub rgb: Vec<u8>,
    /// View depth `(p − eye)·forward` of the nearest surface; `f32::INFINITY` on the background.
    pub depth: Vec<f32>,
    /// Object id of the nearest surface; 0 on the background.
    pub mask: Vec<u32>,
}

impl Frame {
    /// An empty (background) frame.
    pub fn empty(width: usize, height: usize) -> Frame {
        Frame {
            width,
            height,
            rgb: vec![0; width * height * 3],
            depth: vec![f32::INFINITY; width * height],
            mask: vec![0; width * height],
        }
    }

    /// The RGB image as an [`Image8`](crate::vision::Image8).
    pub fn image(&self) -> crate::vision::Image8 {
        crate::vision::Image8 {
            width: self.width,
            height: self.height,
            channels: 3,
            data: self.rgb.clone(),
        }
    }

    /// The surface point seen at the centre of pixel `(x, y)`, `None` on the background.
    pub fn point(&self, cam: &Camera, x: usize, y: usize) -> Option<Vec3> {
        let i = y * self.width + x;
        let z = self.depth[i];
        (self.mask[i] != 0 && z.is_finite())
            .then(|| cam.unproject(x as f32 + 0.5, y as f32 + 0.5, z))
    }

    /// Number of pixels whose mask is `id`.
    pub fn count(&self, id: u32) -> usize {
        self.mask.iter().filter(|&&m| m == id).count()
    }
}

/// A face ready to draw: world corners, the camera-facing unit normal and the shaded colour.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PreparedFace {
    pub corners: [Vec3; 3],
    pub normal: Vec3,
    pub colour: [f32; 3],
    pub id: u32,
}

/// The world light direction of a camera (unit).
pub fn light_direction(cam: &Camera) -> Vec3 {
    let (r, u, f) = cam.basis();
    let [a, b, c] = LIGHT_CAMERA;
    (a * r + b * u - c * f).normalize()
}

/// Shade factor `AMBIENT + DIFFUSE · max(0, n·L)`.
#[inline]
pub fn shade(normal: Vec3, light: Vec3) -> f32 {
    AMBIENT + DIFFUSE * normal.dot(light).max(0.0)
}

/// Check the scene and prepare its faces (degenerate faces are dropped).
pub(crate) fn prepare(cam: &Camera, objects: &[SceneObject<'_>]) -> Result<Vec<PreparedFace>> {
    cam.validate()?;
    let mut out = Vec::new();
    for (k, o) in objects.iter().enumerate() {
        if o.id == 0 {
            return Err(Error::invalid(format!(
                "render: scene object {k} has id 0 (reserved for the background)"
            )));
        }
        if !o.colour.iter().all(|c| c.is_finite()) {
            return Err(Error::invalid(format!(
                "render: scene object {k} has a non-finite colour {:?}",
                o.colour
            )));
        }
        o.mesh.validate(&format!("render: scene object {k}"))?;
        for f in 0..o.mesh.faces.len() {
            let [a, b, c] = o.mesh.tri(f);
            let n = (b - a).cross(c - a);
            let len = n.length();
            if len.is_nan() || len <= 0.0 {
                continue;
            }
            let mut n = n / len;
            if n.dot(cam.eye - a) < 0.0 {
                n = -n;
            }
            out.push(PreparedFace {
                corners: [a, b, c],
                normal: n,
                colour: o.colour,
                id: o.id,
            });
        }
    }
    Ok(out)
}

/// Which renderer to use.
pub enum Renderer<'c> {
    Cpu,
    Gpu(GpuRenderer<'c>),
}

impl Renderer<'_> {
    /// Render `objects` seen by `cam`.
    pub fn render(&self, cam: &Camera, objects: &[SceneObject<'_>]) -> Result<Frame> {
        match self {
            Renderer::Cpu => render_cpu(cam, objects),
            Renderer::Gpu(g) => g.render(cam, objects),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Renderer::Cpu => "cpu",
            Renderer::Gpu(_) => "gpu",
        }
    }
}
