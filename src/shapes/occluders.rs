//! Random occluders for Amodal3R-style conditions, and the visible / occluded masks they make.
//!
//! Masks are row-major `[height, width]` booleans (`mask[y·width + x]`), pixel `(x, y)` sampled
//! at its centre `(x + 0.5, y + 0.5)`. An occluder is one of: a (possibly rotated) rectangle, a
//! half-plane, or a blob (a star-shaped region with a smooth random radial contour
//! `r(θ) = r₀·(1 + Σ_{k=2..5} a_k cos(kθ + φ_k))`, `Σ a_k ≤ 0.45`). Shapes are placed around the
//! object's bounding box so they overlap it, and [`occlude`] rejects draws that hide a fraction
//! of the object's pixels outside [`OccluderParams::hidden_range`].
//!
//! [`Occlusion::gray_mask`] writes the result in the convention the conditioning reads
//! ([`crate::vision::amodal::mask_from_separate`]): occluder pixels 0 (occluded; the occluder is
//! in front, so it wins over the object), other object pixels 188 (visible), the rest 255
//! (background); thresholds `< 127` occluded, `> 230` background, else visible.

use crate::geometry::rng::Rng;
use crate::vision::amodal::mask_from_separate;
use crate::vision::image_io::Image8;
use crate::{Error, Result};
use std::f32::consts::{PI, TAU};

/// The occluder families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum OccluderKind {
    /// A rectangle, axis-aligned half the time, else at a uniform random angle.
    Rect,
    /// A half-plane whose edge passes through the object's bounding box.
    HalfPlane,
    /// A smooth star-shaped blob.
    Blob,
}

impl OccluderKind {
    pub const ALL: [OccluderKind; 3] = [
        OccluderKind::Rect,
        OccluderKind::HalfPlane,
        OccluderKind::Blob,
    ];
    pub fn name(self) -> &'static str {
        match self {
            OccluderKind::Rect => "rect",
            OccluderKind::HalfPlane => "half_plane",
            OccluderKind::Blob => "blob",
        }
    }
}

/// Parameters of [`occlude`].
#[derive(Clone, Debug, PartialEq)]
pub struct OccluderParams {
    /// Families drawn from, uniformly per try.
    pub kinds: Vec<OccluderKind>,
    /// Accepted fraction of the object's pixels hidden by the occluder, `[min, max]` within
    /// [0, 1] (default 0.1–0.7, i.e. 30–90 % of the object stays visible).
    pub hidden_range: (f32, f32),
    /// Draws tried before giving up with an error.
    pub max_tries: usize,
}

impl Default for OccluderParams {
    fn default() -> Self {
        OccluderParams {
            kinds: OccluderKind::ALL.to_vec(),
            hidden_range: (0.1, 0.7),
            max_tries: 200,
        }
    }
}

/// A pixel box `[x0, x1) × [y0, y1)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelBox {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

impl PixelBox {
    /// Bounding box of the set pixels of `mask` (`None` when empty).
    pub fn of_mask(mask: &[bool], width: usize) -> Option<PixelBox> {
        let mut b: Option<PixelBox> = None;
        for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
            let (x, y) = ((i % width) as f32, (i / width) as f32);
            b = Some(match b {
                None => PixelBox {
                    x0: x,
                    y0: y,
                    x1: x + 1.0,
                    y1: y + 1.0,
                },
                Some(b) => PixelBox {
                    x0: b.x0.min(x),
                    y0: b.y0.min(y),
                    x1: b.x1.max(x + 1.0),
                    y1: b.y1.max(y + 1.0),
                },
            });
        }
        b
    }
    fn size(&self) -> (f32, f32) {
        (self.x1 - self.x0, self.y1 - self.y0)
    }
}

fn uniform(rng: &mut Rng, a: f32, b: f32) -> f32 {
    a + (b - a) * rng.next_f64() as f32
}

/// Rasterises `inside(px, py)` at the pixel centres.
fn raster(width: usize, height: usize, inside: impl Fn(f32, f32) -> bool) -> Vec<bool> {
    let mut m = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            m.push(inside(x as f32 + 0.5, y as f32 + 0.5));
        }
    }
    m
}

/// One random occluder of `kind` placed to overlap `around` (e.g. the object's bounding box; use
/// the whole image for an unconditioned occluder), as a `[height, width]` mask.
pub fn random_occluder(
    rng: &mut Rng,
    kind: OccluderKind,
    width: usize,
    height: usize,
    around: PixelBox,
) -> Vec<bool> {
    let (bw, bh) = around.size();
    let big = bw.max(bh).max(1.0);
    // a point in the box
    let point = |rng: &mut Rng| {
        (
            uniform(rng, around.x0, around.x1),
            uniform(rng, around.y0, around.y1),
        )
    };
    match kind {
        OccluderKind::Rect => {
            let (cx, cy) = point(rng);
            let hw = 0.5 * big * uniform(rng, 0.2, 1.0);
            let hh = 0.5 * big * uniform(rng, 0.2, 1.0);
            let ang = if rng.next_f64() < 0.5 {
                0.0
            } else {
                uniform(rng, 0.0, PI)
            };
            let (s, c) = ang.sin_cos();
            raster(width, height, |px, py| {
                let (dx, dy) = (px - cx, py - cy);
                let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
                u.abs() <= hw && v.abs() <= hh
            })
        }
        OccluderKind::HalfPlane => {
            let (qx, qy) = point(rng);
            let (s, c) = uniform(rng, 0.0, TAU).sin_cos();
            raster(width, height, |px, py| (px - qx) * c + (py - qy) * s > 0.0)
        }
        OccluderKind::Blob => {
            let (cx, cy) = point(rng);
            let r0 = big * uniform(rng, 0.2, 0.6);
            let mut terms = Vec::with_capacity(4);
            let mut budget = 0.45f32;
            for k in 2..=5 {
                let a = uniform(rng, 0.0, budget.min(0.3 / (k as f32 - 1.0)));
                budget -= a;
                terms.push((k as f32, a, uniform(rng, 0.0, TAU)));
            }
            raster(width, height, |px, py| {
                let (dx, dy) = (px - cx, py - cy);
                let th = dy.atan2(dx);
                let r = r0
                    * (1.0
                        + terms
                            .iter()
                            .map(|(k, a, ph)| a * (k * th + ph).cos())
                            .sum::<f32>());
                dx * dx + dy * dy < r * r
            })
        }
    }
}

/// An object mask split by an occluder.
#[derive(Clone, Debug, PartialEq)]
pub struct Occlusion {
    pub width: usize,
    pub height: usize,
    pub kind: OccluderKind,
    /// The occluder, `[height, width]`.
    pub occluder: Vec<bool>,
    /// Object pixels not covered by the occluder.
    pub visible: Vec<bool>,
    /// Object pixels covered by the occluder (what Amodal3R must complete).
    pub occluded: Vec<bool>,
    /// `occluded / object` pixel count.
    pub hidden_fraction: f32,
}

impl Occlusion {
    /// The single grayscale mask the conditioning reads: 0 on the occluder, 188 on visible object
    /// pixels, 255 elsewhere (see the module docs).
    pub fn gray_mask(&self) -> Result<Image8> {
        let to_img = |m: &[bool]| {
            Image8::from_vec(
                self.width,
                self.height,
                1,
                m.iter().map(|&b| if b { 255 } else { 0 }).collect(),
            )
        };
        mask_from_separate(&to_img(&self.visible)?, Some(&to_img(&self.occluder)?))
    }
}

/// Splits `object` (`[height, width]`, true = object pixel, e.g. a render's coverage) with
/// seeded random occluders of `params.kinds` placed around the object's bounding box, redrawing
/// until the hidden fraction of object pixels is within `params.hidden_range`. Errors for a mask
/// of the wrong length, an empty object, invalid parameters, or no acceptable draw in
/// `params.max_tries` tries.
pub fn occlude(
    rng: &mut Rng,
    object: &[bool],
    width: usize,
    height: usize,
    params: &OccluderParams,
) -> Result<Occlusion> {
    if object.len() != width * height {
        return Err(Error::shape(
            "occlude",
            format!(
                "object mask has {} pixels, expected {width}×{height} = {}",
                object.len(),
                width * height
            ),
        ));
    }
    let (lo, hi) = params.hidden_range;
    if !(0.0..=1.0).contains(&lo) || !(0.0..=1.0).contains(&hi) || lo > hi {
        return Err(Error::invalid(format!(
            "occlude: hidden fraction range ({lo}, {hi}) must satisfy 0 ≤ min ≤ max ≤ 1"
        )));
    }
    if params.kinds.is_empty() || params.max_tries == 0 {
        return Err(Error::invalid(
            "occlude: need at least one occluder kind and one try",
        ));
    }
    let bbox = PixelBox::of_mask(object, width)
        .ok_or_else(|| Error::invalid("occlude: the object mask is empty"))?;
    let total = object.iter().filter(|&&b| b).count();
    let mut last = f32::NAN;
    for _ in 0..params.max_tries {
        let kind = params.kinds[rng.below(params.kinds.len())];
        let occluder = random_occluder(rng, kind, width, height, bbox);
        let hidden = object
            .iter()
            .zip(&occluder)
            .filter(|(&o, &c)| o && c)
            .count();
        let frac = hidden as f32 / total as f32;
        last = frac;
        if frac >= lo && frac <= hi {
            let visible = object
                .iter()
                .zip(&occluder)
                .map(|(&o, &c)| o && !c)
                .collect();
            let occluded = object
                .iter()
                .zip(&occluder)
                .map(|(&o, &c)| o && c)
                .collect();
            return Ok(Occlusion {
                width,
                height,
                kind,
                occluder,
                visible,
                occluded,
                hidden_fraction: frac,
            });
        }
    }
    Err(Error::invalid(format!(
        "occlude: no occluder hid a fraction of the object's {total} pixels within \
         [{lo}, {hi}] in {} tries (last {last})",
        params.max_tries
    )))
}
