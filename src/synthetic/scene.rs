//! The per-object scene of the synthetic protocol: the occluder, the input image and mask, the
//! contact points on the surface the view does not show, and the crop → 3D similarity.

use crate::geometry::sample::sample_surface_with_faces;
use crate::geometry::{Mesh, Similarity};
use crate::render::{Camera, Frame};
use crate::vision::amodal::{MASK_BACKGROUND, MASK_OCCLUDED, MASK_VISIBLE};
use crate::vision::crop::CropInfo;
use crate::vision::Image8;
use crate::{Error, Result};
use glam::{Quat, Vec3};

/// How half of the image is hidden.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Occluder {
    /// Pixels with centre `x + ½ ≥ W/2` (the right half).
    RightHalf,
    /// Pixels whose centre `c` has `(c − centre)·(cos θ, sin θ) > 0` (image axes, y down): a
    /// half-plane through the image centre with normal angle θ (radians).
    HalfPlane { angle: f32 },
}

impl Occluder {
    /// The occluder of `kind` ("right" or "halfplane"); the half-plane's angle is drawn from `seed`.
    pub fn parse(kind: &str, seed: u64) -> Result<Occluder> {
        match kind {
            "right" => Ok(Occluder::RightHalf),
            "halfplane" => {
                let mut r = crate::geometry::rng::Rng::new(seed ^ 0x0CC1_0DE7);
                Ok(Occluder::HalfPlane {
                    angle: (r.next_f64() * std::f64::consts::TAU) as f32,
                })
            }
            o => Err(Error::usage(format!(
                "--occluder {o:?}: expected right or halfplane"
            ))),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Occluder::RightHalf => "right",
            Occluder::HalfPlane { .. } => "halfplane",
        }
    }

    /// Row-major `[h, w]` mask, true = occluded.
    pub fn mask(&self, w: usize, h: usize) -> Vec<bool> {
        let mut m = vec![false; w * h];
        for y in 0..h {
            for x in 0..w {
                let (cx, cy) = (
                    x as f32 + 0.5 - 0.5 * w as f32,
                    y as f32 + 0.5 - 0.5 * h as f32,
                );
                m[y * w + x] = match *self {
                    Occluder::RightHalf => cx >= 0.0,
                    Occluder::HalfPlane { angle } => cx * angle.cos() + cy * angle.sin() > 0.0,
                };
            }
        }
        m
    }
}

/// The input image (the render with the occluder black) and Amodal3R's gray mask (0 occluded,
/// 188 visible, 255 background) of object `id`; also the number of visible pixels.
pub fn input_image(frame: &Frame, occ: &[bool], id: u32) -> (Image8, Image8, usize) {
    let (w, h) = (frame.width, frame.height);
    let mut rgb = frame.image();
    let mut mask = Image8::filled(w, h, 1, MASK_BACKGROUND);
    let mut visible = 0;
    for (i, &o) in occ.iter().enumerate().take(w * h) {
        if o {
            rgb.data[i * 3..i * 3 + 3].fill(0);
            mask.data[i] = MASK_OCCLUDED;
        } else if frame.mask[i] == id {
            mask.data[i] = MASK_VISIBLE;
            visible += 1;
        }
    }
    (rgb, mask, visible)
}

/// Which part of the surface the contacts are drawn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ContactRegion {
    /// Not visible in the rendered view: behind the surface the depth buffer holds (the
    /// default, before the occluder is applied).
    Hidden,
    /// Not observed in the input image: [`Hidden`](Self::Hidden), or seen only behind the
    /// occluder.
    Unobserved,
}

impl ContactRegion {
    pub fn parse(s: &str) -> Result<ContactRegion> {
        match s {
            "hidden" => Ok(ContactRegion::Hidden),
            "unobserved" => Ok(ContactRegion::Unobserved),
            o => Err(Error::usage(format!(
                "--contacts-on {o:?}: expected hidden or unobserved"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            ContactRegion::Hidden => "hidden",
            ContactRegion::Unobserved => "unobserved",
        }
    }
}

/// Whether surface point `p` of object `id` is hidden in `frame`: it projects outside the image,
/// or every pixel of the 3×3 neighbourhood of its pixel shows object `id` at a view depth more
/// than `tol = 1e-3 + 2 px` (world size of two pixels at its depth) in front of it. A point
/// whose neighbourhood touches the silhouette (another id or the background) is never hidden
/// (ambiguous). With `occ` (Unobserved), a point whose whole neighbourhood is occluded counts as
/// hidden too.
pub fn is_hidden(cam: &Camera, frame: &Frame, p: Vec3, id: u32, occ: Option<&[bool]>) -> bool {
    let Some(q) = cam.project(p) else {
        return true;
    };
    let (w, h) = (frame.width as i64, frame.height as i64);
    let (px, py) = (q.x.floor() as i64, q.y.floor() as i64);
    if px < 0 || py < 0 || px >= w || py >= h {
        return true;
    }
    let tol = 1e-3 + 2.0 * cam.pixel_size_at(q.z);
    let (mut behind, mut silhouette, mut all_occ) = (true, false, true);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let (x, y) = (px + dx, py + dy);
            if x < 0 || y < 0 || x >= w || y >= h {
                continue;
            }
            let i = (y * w + x) as usize;
            if let Some(o) = occ {
                all_occ &= o[i];
            }
            if frame.mask[i] != id {
                silhouette = true;
            } else if q.z <= frame.depth[i] + tol {
                behind = false;
            }
        }
    }
    (occ.is_some() && all_occ) || (!silhouette && behind)
}

/// `n` points uniform by area on the part of `gt` that [`is_hidden`] (or, for
/// [`ContactRegion::Unobserved`], also behind the occluder): uniform surface samples (seeded)
/// filtered by the test, the first `n` kept (rejection sampling, so they stay uniform on that
/// region). Error when fewer than `n` of 200 000 candidates qualify.
#[allow(clippy::too_many_arguments)]
pub fn sample_contacts(
    gt: &Mesh,
    cam: &Camera,
    frame: &Frame,
    id: u32,
    occ: &[bool],
    region: ContactRegion,
    n: usize,
    seed: u64,
) -> Result<Vec<Vec3>> {
    let o = (region == ContactRegion::Unobserved).then_some(occ);
    let mut out = Vec::with_capacity(n);
    for (round, count) in [20_000usize, 200_000].into_iter().enumerate() {
        out.clear();
        for (p, _) in sample_surface_with_faces(gt, count, seed.wrapping_add(round as u64)) {
            if is_hidden(cam, frame, p, id, o) {
                out.push(p);
                if out.len() == n {
                    return Ok(out);
                }
            }
        }
    }
    Err(Error::invalid(format!(
        "synthetic: only {} of 200000 surface samples are {} from the camera; {n} contacts needed",
        out.len(),
        region.name()
    )))
}

/// The 3D similarity a 2D crop implies under weak perspective. A crop maps input pixel `x` to
/// output pixel `u = s·x + d` (per axis); in image fractions (`x_n = x/N`, `u_n = u/M` for an
/// `N`-pixel input and an `M`-pixel output) that is `u_n − ½ = s'(x_n − ½) + t` with
/// `s' = s·N/M`, `t = ½s' + d/M − ½`: a scale about the image centre (the origin's projection)
/// and a shift of `t` image widths. At the camera distance `D` one image width is `2·D·tx`
/// world units, so the 3D map is `P' = s̄'·P + 2D·(tx·t_u·right − ty·t_v·up)` (`v` grows
/// downwards; `s̄'` = the mean of the two axes' `s'`). Rotation is the identity.
pub fn crop_similarity(
    cam: &Camera,
    scale: (f64, f64),
    shift: (f64, f64),
    n: (usize, usize),
    m: usize,
) -> Similarity {
    let (r, u, _) = cam.basis();
    let (tx, ty) = cam.tan_half();
    let dist = (cam.eye - cam.target).length();
    let sx = scale.0 * n.0 as f64 / m as f64;
    let sy = scale.1 * n.1 as f64 / m as f64;
    let tu = 0.5 * sx + shift.0 / m as f64 - 0.5;
    let tv = 0.5 * sy + shift.1 / m as f64 - 0.5;
    Similarity {
        scale: (0.5 * (sx + sy)) as f32,
        rotation: Quat::IDENTITY,
        translation: 2.0 * dist * (tx * tu as f32 * r - ty * tv as f32 * u),
    }
}

/// [`crop_similarity`] of the visible-part crop.
pub fn visible_crop_similarity(cam: &Camera, c: &CropInfo) -> Similarity {
    crop_similarity(
        cam,
        c.scale,
        (c.shift.0 as f64, c.shift.1 as f64),
        c.input_size,
        c.params.out_size,
    )
}

/// [`crop_similarity`] of TRELLIS's square crop box `[x0, y0, x1, y1]` (input pixels) resized
/// to `m`: `s = m/(x1 − x0)`, `d = −s·x0` per axis.
pub fn box_crop_similarity(cam: &Camera, b: [i64; 4], n: (usize, usize), m: usize) -> Similarity {
    let sx = m as f64 / (b[2] - b[0]).max(1) as f64;
    let sy = m as f64 / (b[3] - b[1]).max(1) as f64;
    crop_similarity(cam, (sx, sy), (-sx * b[0] as f64, -sy * b[1] as f64), n, m)
}
