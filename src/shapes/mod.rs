//! Procedural household shapes for training data (issues 6, 15): closed, outward-oriented triangle
//! meshes of boxes, cartons, cylinders, cans, bottles, cups, bowls, ellipsoids, eggs, prisms,
//! jars, fruit, pouches and squeeze tubes ([`groceries`])
//! with seeded random proportions, posed upright (Z up) with a random turn about Z and fitted to
//! the models' unit frame; their solid occupancy on the sparse-structure grid ([`occupancy`]);
//! random image occluders ([`occluders`]); and a plausible colour per object.
//!
//! Frame (as [`crate::geometry::normalize_to_unit`], TRELLIS `normalize_scene`): the posed
//! mesh's axis-aligned box is centred at the origin and its longest side scaled to a length drawn
//! from [`ShapeParams::side_range`] (≤ 1), so the mesh lies in [-0.5, 0.5]³.
//!
//! Family constructors ([`boxes`], [`lathed`], [`groceries`]) build in their own units, standing on `z = 0` and
//! centred on the Z axis; [`random_raw`] draws their dimensions, [`place`] poses and fits.

pub mod boxes;
pub mod build;
pub mod groceries;
pub mod lathed;
pub mod occluders;
pub mod occupancy;

pub use boxes::{carton, carton_parts, cuboid, prism, prism_volume, CartonDims};
pub use build::{convex_polytope, lathe, merge, torus_segment};
pub use lathed::{
    bottle, bowl, can, cup, cup_parts, cylinder, egg, ellipsoid, BottleDims, BowlDims, CupDims,
};
pub use occluders::{occlude, random_occluder, OccluderKind, OccluderParams, Occlusion, PixelBox};
pub use occupancy::{occupancy, occupancy_bool, surface_occupancy, winding_grid};

use crate::geometry::frames::normalize_to_unit;
use crate::geometry::rng::Rng;
use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::{Quat, Vec3};
use std::f32::consts::{FRAC_PI_2, TAU};

/// The shape families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShapeKind {
    /// A box, sharp or (half the time) with chamfered edges.
    Box,
    /// A gable-top carton, usually with a sealing fin.
    Carton,
    Cylinder,
    /// A can with a chamfered base and a rim around a recessed lid.
    Can,
    /// Body, shoulder, neck and cap.
    Bottle,
    /// A hollow tapered cup with a torus-segment handle.
    Cup,
    /// A spherical-shell bowl on a flat foot.
    Bowl,
    Ellipsoid,
    Egg,
    TriPrism,
    HexPrism,
    /// A jar with a shoulder and a lid.
    Jar,
    /// Fruit and vegetables: round, two-lobed (pear), pointed (lemon) or dimpled (apple).
    Fruit,
    /// A squared-off flat pouch standing upright.
    Pouch,
    /// A squeeze tube standing on its cap, flattening towards the top.
    Tube,
}

impl ShapeKind {
    pub const ALL: [ShapeKind; 15] = [
        ShapeKind::Box,
        ShapeKind::Carton,
        ShapeKind::Cylinder,
        ShapeKind::Can,
        ShapeKind::Bottle,
        ShapeKind::Cup,
        ShapeKind::Bowl,
        ShapeKind::Ellipsoid,
        ShapeKind::Egg,
        ShapeKind::TriPrism,
        ShapeKind::HexPrism,
        ShapeKind::Jar,
        ShapeKind::Fruit,
        ShapeKind::Pouch,
        ShapeKind::Tube,
    ];

    /// Lower-case name (`box`, `carton`, …, `tri_prism`, `hex_prism`).
    pub fn name(self) -> &'static str {
        match self {
            ShapeKind::Box => "box",
            ShapeKind::Carton => "carton",
            ShapeKind::Cylinder => "cylinder",
            ShapeKind::Can => "can",
            ShapeKind::Bottle => "bottle",
            ShapeKind::Cup => "cup",
            ShapeKind::Bowl => "bowl",
            ShapeKind::Ellipsoid => "ellipsoid",
            ShapeKind::Egg => "egg",
            ShapeKind::TriPrism => "tri_prism",
            ShapeKind::HexPrism => "hex_prism",
            ShapeKind::Jar => "jar",
            ShapeKind::Fruit => "fruit",
            ShapeKind::Pouch => "pouch",
            ShapeKind::Tube => "tube",
        }
    }

    /// The kind named `name` (as [`ShapeKind::name`]); error listing the names otherwise.
    pub fn from_name(name: &str) -> Result<ShapeKind> {
        ShapeKind::ALL
            .iter()
            .copied()
            .find(|k| k.name() == name)
            .ok_or_else(|| {
                Error::usage(format!(
                    "unknown shape family {name:?} (expected one of {})",
                    ShapeKind::ALL.map(|k| k.name()).join(", ")
                ))
            })
    }
}

/// Parameters of [`random_shape`].
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeParams {
    /// Families drawn from, uniformly.
    pub kinds: Vec<ShapeKind>,
    /// The longest side of the fitted mesh's box is uniform in `[min, max]`, `0 < min ≤ max ≤ 1`
    /// (default 0.7–0.95).
    pub side_range: (f32, f32),
    /// Vertices around each ring of round shapes (default 48; ≥ 8).
    pub segments: usize,
    /// Probability of laying the shape on its side (a 90° turn about X before the turn about Z;
    /// default 0: always upright).
    pub lying_prob: f32,
    /// Turn about Z uniform in [0, 2π) (default true); false keeps the constructor's orientation.
    pub random_yaw: bool,
}

impl Default for ShapeParams {
    fn default() -> Self {
        ShapeParams {
            kinds: ShapeKind::ALL.to_vec(),
            side_range: (0.7, 0.95),
            segments: 48,
            lying_prob: 0.0,
            random_yaw: true,
        }
    }
}

impl ShapeParams {
    /// Checks the ranges documented on the fields.
    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.side_range;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return Err(Error::invalid(format!(
                "shape params: side range ({lo}, {hi}) must satisfy 0 < min ≤ max ≤ 1"
            )));
        }
        if self.kinds.is_empty() {
            return Err(Error::invalid("shape params: no shape family to draw from"));
        }
        if !(8..=1024).contains(&self.segments) {
            return Err(Error::invalid(format!(
                "shape params: {} segments (expected 8..=1024)",
                self.segments
            )));
        }
        if !(0.0..=1.0).contains(&self.lying_prob) {
            return Err(Error::invalid(format!(
                "shape params: lying probability {} must be in [0, 1]",
                self.lying_prob
            )));
        }
        Ok(())
    }
}

/// A generated object: family, fitted mesh and colour.
#[derive(Clone, Debug, PartialEq)]
pub struct ShapeSample {
    pub kind: ShapeKind,
    pub mesh: Mesh,
    /// sRGB albedo in [0, 1] ([`household_colour`]).
    pub colour: [f32; 3],
}

fn uniform(rng: &mut Rng, a: f32, b: f32) -> f32 {
    a + (b - a) * rng.next_f64() as f32
}

/// A mesh of `kind` with random proportions in the constructor's own units (standing on `z = 0`,
/// centred on the Z axis, about unit size), not yet posed or fitted.
pub fn random_raw(rng: &mut Rng, kind: ShapeKind, segments: usize) -> Result<Mesh> {
    let u = |rng: &mut Rng, a: f32, b: f32| uniform(rng, a, b);
    match kind {
        ShapeKind::Box => {
            let size = Vec3::new(u(rng, 0.3, 1.0), u(rng, 0.3, 1.0), u(rng, 0.3, 1.0));
            let bevel = if rng.next_f64() < 0.5 {
                0.0
            } else {
                u(rng, 0.04, 0.15) * size.min_element()
            };
            cuboid(size, bevel)
        }
        ShapeKind::Carton => {
            let width = u(rng, 0.3, 0.6);
            let fin = rng.next_f64() < 0.7;
            carton(&CartonDims {
                width,
                depth: width * u(rng, 0.8, 1.2),
                body: 1.0,
                gable: width * u(rng, 0.25, 0.45),
                fin_height: if fin { u(rng, 0.05, 0.1) } else { 0.0 },
                fin_thickness: u(rng, 0.05, 0.07).min(0.3 * width),
            })
        }
        ShapeKind::Cylinder => cylinder(u(rng, 0.15, 0.8), 1.0, segments),
        ShapeKind::Can => can(u(rng, 0.25, 0.45), 1.0, segments),
        ShapeKind::Bottle => {
            let radius = u(rng, 0.12, 0.22);
            let neck_radius = radius * u(rng, 0.25, 0.45);
            bottle(
                &BottleDims {
                    radius,
                    body: u(rng, 0.45, 0.6),
                    shoulder: u(rng, 0.1, 0.2),
                    neck_radius,
                    neck: u(rng, 0.08, 0.18),
                    cap_radius: neck_radius * u(rng, 1.08, 1.25),
                    cap: u(rng, 0.05, 0.08),
                },
                segments,
            )
        }
        ShapeKind::Cup => {
            let radius_bottom = u(rng, 0.3, 0.45);
            let handle_radius = u(rng, 0.22, 0.32);
            let margin = 0.08;
            cup(
                &CupDims {
                    radius_bottom,
                    radius_top: radius_bottom * u(rng, 1.0, 1.3),
                    height: 1.0,
                    wall: u(rng, 0.05, 0.08),
                    base: u(rng, 0.06, 0.1),
                    handle_radius,
                    handle_tube: handle_radius * u(rng, 0.2, 0.3),
                    handle_height: u(rng, handle_radius + margin, 1.0 - handle_radius - margin),
                    handle_reach: handle_radius * u(rng, 0.7, 1.1),
                },
                segments,
            )
        }
        ShapeKind::Bowl => {
            let wall = u(rng, 0.06, 0.1);
            bowl(
                &BowlDims {
                    radius: 1.0,
                    wall,
                    foot: wall * u(rng, 0.3, 0.6),
                    rim: u(rng, -0.55, 0.1),
                    squash: u(rng, 0.6, 1.1),
                },
                segments,
            )
        }
        ShapeKind::Ellipsoid => ellipsoid(
            Vec3::new(u(rng, 0.5, 1.0), u(rng, 0.5, 1.0), u(rng, 0.4, 1.2)),
            segments,
        ),
        ShapeKind::Egg => egg(u(rng, 0.65, 0.8), 1.0, u(rng, 0.1, 0.25), segments),
        ShapeKind::TriPrism => prism(3, 1.0, u(rng, 0.3, 2.5)),
        ShapeKind::HexPrism => prism(6, 1.0, u(rng, 0.2, 2.5)),
        ShapeKind::Jar => {
            let radius = u(rng, 0.3, 0.55);
            let shoulder = radius * u(rng, 0.1, 0.3);
            let mouth = radius - shoulder;
            groceries::jar(
                radius,
                u(rng, 0.5, 1.0),
                shoulder,
                mouth + (radius - mouth) * u(rng, 0.3, 0.9),
                u(rng, 0.08, 0.2),
                segments,
            )
        }
        ShapeKind::Fruit => {
            let (lobes, pointed, dimple) = match rng.below(4) {
                // round: orange, tomato, melon
                0 => (vec![(u(rng, 0.45, 0.6), 0.5, 0.5)], 0.0, 0.0),
                // apple: round, dimpled
                1 => (vec![(u(rng, 0.5, 0.6), 0.5, 0.5)], 0.0, u(rng, 0.04, 0.1)),
                // pear / gourd: a big low lobe and a small high one
                2 => (
                    vec![
                        (u(rng, 0.3, 0.4), 0.32, 0.32),
                        (u(rng, 0.15, 0.25), 0.72, 0.28),
                    ],
                    0.0,
                    u(rng, 0.0, 0.03),
                ),
                // lemon / pepper-like: pointed ends
                _ => (vec![(u(rng, 0.3, 0.45), 0.5, 0.5)], u(rng, 0.3, 0.7), 0.0),
            };
            groceries::fruit(&lobes, pointed, dimple, segments)
        }
        ShapeKind::Pouch => groceries::pouch(
            u(rng, 0.3, 0.5),
            u(rng, 0.06, 0.15),
            u(rng, 0.4, 0.6),
            u(rng, 0.3, 0.7),
            segments,
        ),
        ShapeKind::Tube => {
            let radius = u(rng, 0.1, 0.18);
            groceries::tube(
                radius,
                u(rng, 0.7, 1.0),
                u(rng, 0.5, 0.9),
                radius * u(rng, 0.4, 0.7),
                u(rng, 0.05, 0.1),
                segments,
            )
        }
    }
}

/// `mesh` with its axis-aligned box centred at the origin and its longest side `side` (the
/// convention of [`normalize_to_unit`], scaled by `side`; `0 < side ≤ 1` keeps it in
/// [-0.5, 0.5]³).
pub fn fit_unit(mesh: &Mesh, side: f32) -> Result<Mesh> {
    if !(side > 0.0 && side <= 1.0) {
        return Err(Error::invalid(format!(
            "fit to the unit frame: longest side {side} must be in (0, 1]"
        )));
    }
    let (unit, _) = normalize_to_unit(mesh)?;
    Ok(unit.map_vertices(|p| p * side))
}

/// Poses `mesh` (lying on its side with probability `lying_prob`: 90° about X; then a uniform
/// turn about Z when `random_yaw`) and fits it ([`fit_unit`], side uniform in `side_range`).
pub fn place(rng: &mut Rng, mesh: &Mesh, params: &ShapeParams) -> Result<Mesh> {
    params.validate()?;
    let lying = params.lying_prob > 0.0 && rng.next_f64() < params.lying_prob as f64;
    let yaw = if params.random_yaw {
        uniform(rng, 0.0, TAU)
    } else {
        0.0
    };
    let side = uniform(rng, params.side_range.0, params.side_range.1);
    let mut rot = Quat::from_rotation_z(yaw);
    if lying {
        rot *= Quat::from_rotation_x(FRAC_PI_2);
    }
    fit_unit(&mesh.map_vertices(|p| rot * p), side)
}

/// A random shape: family uniform over `params.kinds`, random proportions, posed and fitted
/// (see [`place`]). Deterministic for the generator's state.
pub fn random_shape(rng: &mut Rng, params: &ShapeParams) -> Result<(ShapeKind, Mesh)> {
    params.validate()?;
    let kind = params.kinds[rng.below(params.kinds.len())];
    let raw = random_raw(rng, kind, params.segments)?;
    Ok((kind, place(rng, &raw, params)?))
}

/// [`random_shape`] plus a colour drawn after it ([`household_colour`]).
pub fn random_object(rng: &mut Rng, params: &ShapeParams) -> Result<ShapeSample> {
    let (kind, mesh) = random_shape(rng, params)?;
    let colour = household_colour(rng, kind);
    Ok(ShapeSample { kind, mesh, colour })
}

/// A plausible sRGB albedo in [0, 1] for an object of `kind`: a base colour from a small
/// per-family palette (cardboard, packaging colours, glass greens and ambers, ceramics, egg
/// shells, …), scaled by a brightness in [0.85, 1.1] and per-channel jitter of ±6 %, clamped to
/// [0.03, 0.95].
pub fn household_colour(rng: &mut Rng, kind: ShapeKind) -> [f32; 3] {
    const CARDBOARD: [f32; 3] = [0.66, 0.50, 0.33];
    const WHITE: [f32; 3] = [0.90, 0.90, 0.88];
    const RED: [f32; 3] = [0.75, 0.12, 0.12];
    const BLUE: [f32; 3] = [0.15, 0.30, 0.70];
    const GREEN: [f32; 3] = [0.20, 0.55, 0.25];
    const YELLOW: [f32; 3] = [0.90, 0.75, 0.20];
    const SILVER: [f32; 3] = [0.72, 0.74, 0.76];
    const BLACK: [f32; 3] = [0.10, 0.10, 0.11];
    const ORANGE: [f32; 3] = [0.90, 0.50, 0.15];
    const GLASS_GREEN: [f32; 3] = [0.20, 0.42, 0.25];
    const AMBER: [f32; 3] = [0.50, 0.28, 0.10];
    const CLEAR_BLUE: [f32; 3] = [0.60, 0.75, 0.85];
    const BEIGE: [f32; 3] = [0.85, 0.78, 0.62];
    const TERRACOTTA: [f32; 3] = [0.70, 0.38, 0.25];
    const PASTEL: [f32; 3] = [0.60, 0.78, 0.80];
    const BROWN_EGG: [f32; 3] = [0.78, 0.58, 0.42];
    const WOOD: [f32; 3] = [0.62, 0.45, 0.28];
    const PURPLE: [f32; 3] = [0.45, 0.25, 0.55];
    let palette: &[[f32; 3]] = match kind {
        ShapeKind::Box => &[CARDBOARD, CARDBOARD, WHITE, RED, BLUE, YELLOW, GREEN],
        ShapeKind::Carton => &[WHITE, RED, BLUE, GREEN, YELLOW, ORANGE],
        ShapeKind::Cylinder => &[WHITE, RED, BLUE, SILVER, WOOD, BLACK, YELLOW],
        ShapeKind::Can => &[SILVER, RED, BLUE, GREEN, BLACK, YELLOW],
        ShapeKind::Bottle => &[GLASS_GREEN, AMBER, CLEAR_BLUE, WHITE, BLUE, RED],
        ShapeKind::Cup => &[WHITE, WHITE, BLACK, RED, BLUE, PASTEL, TERRACOTTA],
        ShapeKind::Bowl => &[WHITE, BEIGE, BLUE, TERRACOTTA, PASTEL, GREEN],
        ShapeKind::Ellipsoid => &[ORANGE, RED, GREEN, YELLOW, PURPLE, BEIGE],
        ShapeKind::Egg => &[WHITE, BROWN_EGG, BEIGE],
        ShapeKind::TriPrism => &[YELLOW, CARDBOARD, WOOD, RED],
        ShapeKind::HexPrism => &[WOOD, YELLOW, SILVER, GREEN, BLUE],
        ShapeKind::Jar => &[CLEAR_BLUE, AMBER, WHITE, TERRACOTTA, GLASS_GREEN],
        ShapeKind::Fruit => &[ORANGE, RED, GREEN, YELLOW, PURPLE, BROWN_EGG],
        ShapeKind::Pouch => &[SILVER, RED, BLUE, GREEN, YELLOW, WHITE, BLACK],
        ShapeKind::Tube => &[WHITE, RED, BLUE, SILVER, GREEN],
    };
    let base = palette[rng.below(palette.len())];
    let bright = uniform(rng, 0.85, 1.1);
    base.map(|c| (c * bright * uniform(rng, 0.94, 1.06)).clamp(0.03, 0.95))
}
