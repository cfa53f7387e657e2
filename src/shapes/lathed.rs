//! Round families, built as surfaces of revolution about +Z ([`lathe`]): cylinders, cans with
//! rims, bottles, cups (with a torus-segment handle), bowls, ellipsoids and eggs. All stand on
//! `z = 0` and are centred on the Z axis, in the units of their arguments; `segments` is the
//! number of vertices around each ring (curved profiles use `segments / 2` steps per half turn).

use super::build::{lathe, merge, torus_segment};
use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::Vec3;
use std::f32::consts::PI;

fn check_positive(what: &str, vals: &[(&str, f32)]) -> Result<()> {
    for (name, v) in vals {
        if !(v.is_finite() && *v > 0.0) {
            return Err(Error::invalid(format!(
                "{what}: {name} = {v} must be positive and finite"
            )));
        }
    }
    Ok(())
}

fn arc_steps(segments: usize) -> usize {
    (segments / 2).max(4)
}

/// A cylinder of `radius` on `z ∈ [0, height]`. Volume `π·r²·h` (the inscribed `segments`-gon
/// prism: `(segments/2)·r²·sin(2π/segments)·h`).
pub fn cylinder(radius: f32, height: f32, segments: usize) -> Result<Mesh> {
    check_positive("cylinder", &[("radius", radius), ("height", height)])?;
    lathe(
        &[[0.0, 0.0], [radius, 0.0], [radius, height], [0.0, height]],
        segments,
    )
}

/// A drinks / food can of `radius` on `z ∈ [0, height]`: chamfered bottom edge, recessed base,
/// and a raised rim around a recessed lid (rim sizes proportional to `radius`, recess depth to
/// `min(radius, height)`). Needs `height > 0.3·radius`.
pub fn can(radius: f32, height: f32, segments: usize) -> Result<Mesh> {
    check_positive("can", &[("radius", radius), ("height", height)])?;
    if height <= 0.3 * radius {
        return Err(Error::invalid(format!(
            "can: height {height} must exceed 0.3 × radius {radius}"
        )));
    }
    let (r, h) = (radius, height);
    let c = 0.07 * r; // bottom chamfer
    let c2 = 0.04 * r; // rim shoulder inset
    let w = 0.05 * r; // rim lip width
    let e = 0.04 * r.min(h); // base and lid recess
    lathe(
        &[
            [0.0, e],
            [r - c, 0.0],
            [r, c],
            [r, h - c2],
            [r - c2, h],
            [r - c2 - w, h],
            [r - c2 - w, h - e],
            [0.0, h - e],
        ],
        segments,
    )
}

/// Dimensions of a bottle: a straight body (`radius`, `body` tall, chamfered base), a cosine
/// shoulder (`shoulder` tall) narrowing to the neck (`neck_radius`, `neck` tall), and a cap
/// (`cap_radius > neck_radius`, `cap` tall) on top.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BottleDims {
    pub radius: f32,
    pub body: f32,
    pub shoulder: f32,
    pub neck_radius: f32,
    pub neck: f32,
    pub cap_radius: f32,
    pub cap: f32,
}

/// A bottle (see [`BottleDims`]); total height `body + shoulder + neck + cap`.
pub fn bottle(d: &BottleDims, segments: usize) -> Result<Mesh> {
    check_positive(
        "bottle",
        &[
            ("radius", d.radius),
            ("body", d.body),
            ("shoulder", d.shoulder),
            ("neck_radius", d.neck_radius),
            ("neck", d.neck),
            ("cap_radius", d.cap_radius),
            ("cap", d.cap),
        ],
    )?;
    if !(d.neck_radius < d.cap_radius && d.cap_radius < d.radius) {
        return Err(Error::invalid(format!(
            "bottle: need neck radius {} < cap radius {} < radius {}",
            d.neck_radius, d.cap_radius, d.radius
        )));
    }
    let c = (0.06 * d.radius).min(0.5 * d.body);
    let mut p = vec![
        [0.0, 0.0],
        [d.radius - c, 0.0],
        [d.radius, c],
        [d.radius, d.body],
    ];
    let m = arc_steps(segments) / 2;
    for k in 1..=m {
        let u = k as f32 / m as f32;
        let r = d.neck_radius + (d.radius - d.neck_radius) * 0.5 * (1.0 + (PI * u).cos());
        p.push([r, d.body + d.shoulder * u]);
    }
    let zn = d.body + d.shoulder + d.neck;
    let zt = zn + d.cap;
    let cc = (0.15 * d.cap).min(0.3 * d.cap_radius);
    p.extend_from_slice(&[
        [d.neck_radius, zn],
        [d.cap_radius, zn],
        [d.cap_radius, zt - cc],
        [d.cap_radius - cc, zt],
        [0.0, zt],
    ]);
    lathe(&p, segments)
}

/// Dimensions of a cup: a tapered body (`radius_bottom` at z = 0, `radius_top` at `height`) with
/// walls `wall` thick (measured horizontally) and a base `base` thick, and a handle: a tube of
/// radius `handle_tube` along a circular arc of radius `handle_radius` in the +x half of the XZ
/// plane, centred at height `handle_height`, bulging `handle_reach` beyond the body's outer wall;
/// the arc's ends stop in the middle of the wall.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CupDims {
    pub radius_bottom: f32,
    pub radius_top: f32,
    pub height: f32,
    pub wall: f32,
    pub base: f32,
    pub handle_radius: f32,
    pub handle_tube: f32,
    pub handle_height: f32,
    pub handle_reach: f32,
}

/// The two closed parts of a cup: `[body, handle]` (the handle's ends are buried in the wall,
/// so the parts overlap; see [`super::occupancy`] for their union).
pub fn cup_parts(d: &CupDims, segments: usize) -> Result<Vec<Mesh>> {
    check_positive(
        "cup",
        &[
            ("radius_bottom", d.radius_bottom),
            ("radius_top", d.radius_top),
            ("height", d.height),
            ("wall", d.wall),
            ("base", d.base),
            ("handle_radius", d.handle_radius),
            ("handle_tube", d.handle_tube),
            ("handle_reach", d.handle_reach),
        ],
    )?;
    let outer = |z: f32| d.radius_bottom + (d.radius_top - d.radius_bottom) * z / d.height;
    let inner_base = outer(d.base) - d.wall;
    if !(inner_base > 0.0 && d.radius_top - d.wall > 0.0 && d.base < 0.5 * d.height) {
        return Err(Error::invalid(format!(
            "cup: wall {} and base {} leave no cavity in a body of radii {}..{} and height {}",
            d.wall, d.base, d.radius_bottom, d.radius_top, d.height
        )));
    }
    let body = lathe(
        &[
            [0.0, 0.0],
            [d.radius_bottom, 0.0],
            [d.radius_top, d.height],
            [d.radius_top - d.wall, d.height],
            [inner_base, d.base],
            [0.0, d.base],
        ],
        segments,
    )?;
    let (rho, zc) = (d.handle_radius, d.handle_height);
    if !(zc - rho > 0.0 && zc + rho < d.height && d.handle_tube < 0.5 * rho) {
        return Err(Error::invalid(format!(
            "cup: the handle arc (radius {rho}, tube {}) at height {zc} must fit within the \
             body's height {} and have tube < radius / 2",
            d.handle_tube, d.height
        )));
    }
    let cx = outer(zc - rho).max(outer(zc + rho)) + d.handle_reach - rho;
    // f(φ) > 0 where the arc point is outside the wall's mid-surface
    let f = |phi: f32| cx + rho * phi.cos() - (outer(zc + rho * phi.sin()) - 0.5 * d.wall);
    let solve = |mut out: f32, mut inside: f32| -> Result<f32> {
        if !(f(out) > 0.0 && f(inside) < 0.0) {
            return Err(Error::invalid(format!(
                "cup: the handle arc (radius {rho}, reach {}) does not cross the wall's \
                 mid-surface (need 0 < reach < 2·radius − wall/2 − taper)",
                d.handle_reach
            )));
        }
        for _ in 0..40 {
            let mid = 0.5 * (out + inside);
            if f(mid) > 0.0 {
                out = mid;
            } else {
                inside = mid;
            }
        }
        Ok(0.5 * (out + inside))
    };
    let phi1 = solve(0.0, PI)?;
    let phi0 = solve(0.0, -PI)?;
    let handle = torus_segment(
        Vec3::new(cx, 0.0, zc),
        rho,
        d.handle_tube,
        phi0,
        phi1,
        arc_steps(segments),
        (segments / 3).max(8),
    )?;
    Ok(vec![body, handle])
}

/// A cup as one mesh ([`cup_parts`] merged).
pub fn cup(d: &CupDims, segments: usize) -> Result<Mesh> {
    Ok(merge(&cup_parts(d, segments)?))
}

/// Dimensions of a bowl: the shell between two concentric spheres (outer `radius`, inner
/// `radius − wall`), standing on a flat foot cut `foot` deep into the outer sphere
/// (`0 < foot < wall`, so the base is `wall − foot` thick), with a flat rim at height `rim`
/// above the spheres' centre (`−(radius − wall) < rim < radius − wall`; negative = shallower than
/// a hemisphere), all heights then scaled by `squash`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BowlDims {
    pub radius: f32,
    pub wall: f32,
    pub foot: f32,
    pub rim: f32,
    pub squash: f32,
}

/// A bowl (see [`BowlDims`]).
pub fn bowl(d: &BowlDims, segments: usize) -> Result<Mesh> {
    check_positive(
        "bowl",
        &[
            ("radius", d.radius),
            ("wall", d.wall),
            ("foot", d.foot),
            ("squash", d.squash),
        ],
    )?;
    let (rho, t) = (d.radius, d.wall);
    let ri = rho - t;
    if !(d.foot < t && ri > 0.0 && d.rim.abs() < ri) {
        return Err(Error::invalid(format!(
            "bowl: need 0 < foot {} < wall {t} < radius {rho} and |rim| {} < radius − wall",
            d.foot, d.rim
        )));
    }
    let cz = rho - d.foot;
    let beta_foot = (cz / rho).acos();
    let beta_rim = (-d.rim / rho).acos();
    let beta_rim_in = (-d.rim / ri).acos();
    let n = arc_steps(segments);
    let mut p = vec![[0.0, 0.0]];
    for k in 0..=n {
        let b = beta_foot + (beta_rim - beta_foot) * k as f32 / n as f32;
        p.push([rho * b.sin(), if k == 0 { 0.0 } else { cz - rho * b.cos() }]);
    }
    let h = cz + d.rim;
    if let Some(last) = p.last_mut() {
        last[1] = h;
    }
    for k in 0..n {
        let b = beta_rim_in * (1.0 - k as f32 / n as f32);
        p.push([ri * b.sin(), if k == 0 { h } else { cz - ri * b.cos() }]);
    }
    p.push([0.0, cz - ri]);
    for q in p.iter_mut() {
        q[1] *= d.squash;
    }
    lathe(&p, segments)
}

/// An ellipsoid with semi-axes `semi` = (a, b, c) on `z ∈ [0, 2c]` (a sphere lathed with
/// `segments / 2` steps pole to pole, scaled). Volume `4/3·π·a·b·c`.
pub fn ellipsoid(semi: Vec3, segments: usize) -> Result<Mesh> {
    check_positive("ellipsoid", &[("a", semi.x), ("b", semi.y), ("c", semi.z)])?;
    let n = arc_steps(segments);
    let p: Vec<[f32; 2]> = (0..=n)
        .map(|k| {
            let b = PI * k as f32 / n as f32;
            [if k == 0 || k == n { 0.0 } else { b.sin() }, 1.0 - b.cos()]
        })
        .collect();
    Ok(lathe(&p, segments)?.map_vertices(|v| v * semi))
}

/// An egg of equatorial `radius` and length `2·half_length` on `z ∈ [0, 2·half_length]`: the
/// profile `r(β) = radius·sin β·(1 + k·cos β)`, `z(β) = half_length·(1 − cos β)`, `β ∈ [0, π]`,
/// so `k > 0` makes the bottom end blunter (`0 ≤ k < 0.5`).
pub fn egg(radius: f32, half_length: f32, k: f32, segments: usize) -> Result<Mesh> {
    check_positive("egg", &[("radius", radius), ("half_length", half_length)])?;
    if !(0.0..0.5).contains(&k) {
        return Err(Error::invalid(format!("egg: k = {k} must be in [0, 0.5)")));
    }
    let n = arc_steps(segments);
    let p: Vec<[f32; 2]> = (0..=n)
        .map(|i| {
            let b = PI * i as f32 / n as f32;
            let r = if i == 0 || i == n {
                0.0
            } else {
                radius * b.sin() * (1.0 + k * b.cos())
            };
            [r, half_length * (1.0 - b.cos())]
        })
        .collect();
    lathe(&p, segments)
}
