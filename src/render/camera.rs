//! The pinhole camera of the renderer and TRELLIS's view convention.
//!
//! A camera looks from `eye` at `target` with world up `up_hint`. Its basis (glam's
//! `look_at_rh`): `forward = normalize(target − eye)`, `right = normalize(forward × up_hint)`,
//! `up = right × forward`. A world point `p` has view coordinates
//! `(x, y, z) = ((p − eye)·right, (p − eye)·up, (p − eye)·forward)` (`z` = the *view depth*, the
//! depth the renderer stores), and continuous pixel coordinates ((0, 0) = the top-left corner of
//! the top-left pixel, `v` grows downwards)
//!
//! `u = W/2 · (1 + x / (z·tx))`, `v = H/2 · (1 − y / (z·ty))`,
//!
//! with `tx = tan(fov/2)·W/max(W, H)`, `ty = tan(fov/2)·H/max(W, H)`: `fov` spans the larger image
//! side (Blender's automatic sensor fit; square images have the same field of view on both axes).

use crate::{Error, Result};
use glam::{Mat4, Vec3};

/// TRELLIS's render radius (camera distance to the origin).
pub const TRELLIS_RADIUS: f32 = 2.0;
/// TRELLIS's field of view, degrees.
pub const TRELLIS_FOV_DEG: f32 = 40.0;
/// Near and far planes of [`Camera::trellis`] (the GPU pipeline's clip range).
pub const NEAR: f32 = 0.05;
pub const FAR: f32 = 20.0;

/// A pinhole camera and its image size.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub eye: Vec3,
    pub target: Vec3,
    pub up_hint: Vec3,
    /// Field of view across the larger image side, radians.
    pub fov: f32,
    pub width: usize,
    pub height: usize,
    pub near: f32,
    pub far: f32,
}

impl Camera {
    /// A camera at `eye` looking at `target`; error for a degenerate basis (eye = target or the
    /// view direction parallel to `up_hint`), a field of view outside (0°, 179°) or an empty image.
    pub fn look_at(
        eye: Vec3,
        target: Vec3,
        up_hint: Vec3,
        fov_deg: f32,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        let c = Camera {
            eye,
            target,
            up_hint,
            fov: fov_deg.to_radians(),
            width,
            height,
            near: NEAR,
            far: FAR,
        };
        c.validate()?;
        Ok(c)
    }

    /// The view frame's reference camera ([`Camera::view_rotation`] is the identity): the TRELLIS
    /// camera at yaw −90°, pitch 0, radius 2, fov 40°, on −Y looking along +Y, Z up, over a
    /// `width × height` image. In the view frame ([`crate::pipeline::GeneratorFrame::View`]) it
    /// projects every point as the picture's own camera saw it.
    pub fn view_frame_reference(width: usize, height: usize) -> Result<Camera> {
        Camera::trellis(
            -std::f32::consts::FRAC_PI_2,
            0.0,
            TRELLIS_RADIUS,
            TRELLIS_FOV_DEG,
            width,
            height,
        )
    }

    /// TRELLIS's camera (dataset_toolkits/blender_script/render.py): at
    /// `radius · (cos yaw cos pitch, sin yaw cos pitch, sin pitch)`, looking at the origin, Z up.
    pub fn trellis(
        yaw: f32,
        pitch: f32,
        radius: f32,
        fov_deg: f32,
        width: usize,
        height: usize,
    ) -> Result<Camera> {
        let eye = radius
            * Vec3::new(
                yaw.cos() * pitch.cos(),
                yaw.sin() * pitch.cos(),
                pitch.sin(),
            );
        Camera::look_at(eye, Vec3::ZERO, Vec3::Z, fov_deg, width, height)
    }

    /// Check the parameters (finite, non-degenerate basis, image size 1..=16384).
    pub fn validate(&self) -> Result<()> {
        let fin = |v: Vec3| v.is_finite();
        if !(fin(self.eye) && fin(self.target) && fin(self.up_hint)) {
            return Err(Error::invalid(format!(
                "camera: non-finite eye {:?} / target {:?} / up {:?}",
                self.eye, self.target, self.up_hint
            )));
        }
        let f = self.target - self.eye;
        if f.length() < 1e-6 || f.normalize().cross(self.up_hint).length() < 1e-4 {
            return Err(Error::invalid(format!(
                "camera: eye {:?} and target {:?} give no view basis with up {:?} (coincident or looking along up)",
                self.eye, self.target, self.up_hint
            )));
        }
        if !(self.fov > 0.0 && self.fov < 179f32.to_radians()) {
            return Err(Error::invalid(format!(
                "camera: field of view {}° must be in (0, 179)",
                self.fov.to_degrees()
            )));
        }
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(Error::invalid(format!(
                "camera: image size {}×{} must be 1..=16384 on each side",
                self.width, self.height
            )));
        }
        if !(self.near > 0.0 && self.far > self.near) {
            return Err(Error::invalid(format!(
                "camera: near {} / far {} must satisfy 0 < near < far",
                self.near, self.far
            )));
        }
        Ok(())
    }

    /// `(right, up, forward)`, unit and orthogonal.
    pub fn basis(&self) -> (Vec3, Vec3, Vec3) {
        let f = (self.target - self.eye).normalize();
        let r = f.cross(self.up_hint).normalize();
        (r, r.cross(f), f)
    }

    /// The rotation from the world to this camera's **view frame** (the generator frame of
    /// models trained with `"frame": "view"`, see [`crate::pipeline::GeneratorFrame`]):
    /// `p' = (p·right, p·forward, p·up)`, i.e. X = image right, Y = the viewing direction (depth),
    /// Z = image up, about the world origin (the point TRELLIS cameras look at). The TRELLIS
    /// camera at yaw −90°, pitch 0 (on −Y, looking along +Y, Z up) has the identity; at any view
    /// the eye maps to `(0, −|eye − target|, 0)` when the camera looks at the origin.
    pub fn view_rotation(&self) -> glam::Quat {
        let (r, u, f) = self.basis();
        // rows r, f, u: p' = M·p
        glam::Quat::from_mat3(&glam::Mat3::from_cols(r, f, u).transpose()).normalize()
    }

    /// `(tx, ty)`: the half extents of the image plane at view depth 1.
    pub fn tan_half(&self) -> (f32, f32) {
        let t = (0.5 * self.fov).tan();
        let m = self.width.max(self.height) as f32;
        (t * self.width as f32 / m, t * self.height as f32 / m)
    }

    /// View coordinates `(x, y, z)` of a world point.
    pub fn to_view(&self, p: Vec3) -> Vec3 {
        let (r, u, f) = self.basis();
        let d = p - self.eye;
        Vec3::new(d.dot(r), d.dot(u), d.dot(f))
    }

    /// Continuous pixel coordinates and view depth `(u, v, z)` of a world point; `None` when it is
    /// not in front of the near plane.
    pub fn project(&self, p: Vec3) -> Option<Vec3> {
        let q = self.to_view(p);
        if q.z <= self.near {
            return None;
        }
        let (tx, ty) = self.tan_half();
        Some(Vec3::new(
            0.5 * self.width as f32 * (1.0 + q.x / (q.z * tx)),
            0.5 * self.height as f32 * (1.0 - q.y / (q.z * ty)),
            q.z,
        ))
    }

    /// The world point at continuous pixel `(u, v)` and view depth `z` (inverse of [`project`](Self::project)).
    pub fn unproject(&self, u: f32, v: f32, z: f32) -> Vec3 {
        let (r, up, f) = self.basis();
        let (tx, ty) = self.tan_half();
        let x = (2.0 * u / self.width as f32 - 1.0) * z * tx;
        let y = (1.0 - 2.0 * v / self.height as f32) * z * ty;
        self.eye + x * r + y * up + z * f
    }

    /// World length of one pixel (horizontally) at view depth `z`: `2·z·tx / W`.
    pub fn pixel_size_at(&self, z: f32) -> f32 {
        2.0 * z * self.tan_half().0 / self.width as f32
    }

    /// The clip transform of the GPU pipeline (right-handed, wgpu depth range [0, 1]): with the
    /// view coordinates `(x, y, z)` of [`to_view`](Self::to_view),
    /// `clip = (x/tx, y/ty, A·z + B, z)`, `A = far/(far − near)`, `B = −near·far/(far − near)`,
    /// so NDC depth `A + B/z` is 0 at `near` and 1 at `far`, and NDC `(x, y)` match
    /// [`project`](Self::project) (NDC y = +1 is the top image row).
    pub fn view_proj(&self) -> Mat4 {
        let (r, u, f) = self.basis();
        let (tx, ty) = self.tan_half();
        let a = self.far / (self.far - self.near);
        let b = -self.near * self.far / (self.far - self.near);
        let e = self.eye;
        let rows = [
            (r / tx).extend(-r.dot(e) / tx),
            (u / ty).extend(-u.dot(e) / ty),
            (a * f).extend(-a * f.dot(e) + b),
            f.extend(-f.dot(e)),
        ];
        Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose()
    }
}

/// A seeded TRELLIS view `(yaw, pitch)` in radians: yaw uniform in [0, 2π); pitch drawn as
/// `sphere_hammersley_sequence` maps its second coordinate (`u' = 2u` for `u < ¼`, else
/// `⅔u + ⅓`; `pitch = arccos(1 − 2u') − π/2`: uniform on the sphere, ¼ of the views below the
/// horizon), clamped to ±85° so the Z-up basis stays defined.
pub fn trellis_view(seed: u64) -> (f32, f32) {
    let mut rng = crate::geometry::rng::Rng::new(seed ^ 0x7EE1_15CA_3E7A);
    let yaw = (rng.next_f64() * std::f64::consts::TAU) as f32;
    let u = rng.next_f64();
    let u2 = if u < 0.25 {
        2.0 * u
    } else {
        u * 2.0 / 3.0 + 1.0 / 3.0
    };
    let pitch = ((1.0 - 2.0 * u2).clamp(-1.0, 1.0).acos() - std::f64::consts::FRAC_PI_2) as f32;
    let lim = 85f32.to_radians();
    (yaw, pitch.clamp(-lim, lim))
}
