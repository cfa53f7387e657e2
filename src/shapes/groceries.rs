//! Grocery families of the procedural shapes (issue 15): jars, fruit and vegetables, pouches and
//! squeeze tubes. Each constructor builds in its own units, standing on `z = 0` and centred on
//! the Z axis, closed and outward (lathes, some with their vertices remapped; the remaps keep
//! every ring convex and the order of rings along Z, so the surfaces stay embedded).

use super::build::{lathe, merge};
use super::lathed::cylinder;
use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::Vec3;
use std::f32::consts::PI;

fn check(what: &str, vals: &[(&str, f32)]) -> Result<()> {
    match vals.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some((k, v)) => Err(Error::invalid(format!(
            "{what}: {k} = {v} must be positive"
        ))),
        None => Ok(()),
    }
}

/// A jar: a body of `radius` and `body` height with a chamfered base, a quarter-round shoulder
/// of radius `shoulder` (< radius) narrowing to the mouth, and a lid of `lid_radius`
/// (mouth < lid ≤ radius) and `lid` height with a chamfered top edge.
pub fn jar(
    radius: f32,
    body: f32,
    shoulder: f32,
    lid_radius: f32,
    lid: f32,
    segments: usize,
) -> Result<Mesh> {
    check(
        "jar",
        &[
            ("radius", radius),
            ("body", body),
            ("shoulder", shoulder),
            ("lid_radius", lid_radius),
            ("lid", lid),
        ],
    )?;
    let mouth = radius - shoulder;
    if !(mouth > 0.0 && mouth < lid_radius && lid_radius <= radius) {
        return Err(Error::invalid(format!(
            "jar: need 0 < mouth {mouth} (radius − shoulder) < lid radius {lid_radius} ≤ radius {radius}"
        )));
    }
    let c = (0.05 * radius).min(0.3 * body);
    let mut p = vec![[0.0, 0.0], [radius - c, 0.0], [radius, c], [radius, body]];
    let m = 8;
    for k in 1..=m {
        let a = 0.5 * PI * k as f32 / m as f32;
        p.push([mouth + shoulder * a.cos(), body + shoulder * a.sin()]);
    }
    let z0 = body + shoulder;
    let cc = (0.2 * lid).min(0.1 * lid_radius);
    p.extend_from_slice(&[
        [lid_radius, z0],
        [lid_radius, z0 + lid - cc],
        [lid_radius - cc, z0 + lid],
        [0.0, z0 + lid],
    ]);
    lathe(&p, segments)
}

/// Fruit and vegetables as a surface of revolution of height 1: the radius along the height
/// `u ∈ [0, 1]` is the smooth maximum of one or two lobes `rᵢ·√(1 − ((u − cᵢ)/wᵢ)²)` (an orange
/// or tomato: one round lobe; a pear or gourd: a big low lobe and a small high one; a lemon:
/// `pointed` > 0 sharpens both ends), with a `dimple` depth pressed into the top and bottom
/// (apples). `lobes`: `(r, c, w)` per lobe.
pub fn fruit(
    lobes: &[(f32, f32, f32)],
    pointed: f32,
    dimple: f32,
    segments: usize,
) -> Result<Mesh> {
    if lobes.is_empty() || lobes.iter().any(|&(r, _, w)| !(r > 0.0 && w > 0.0)) {
        return Err(Error::invalid(
            "fruit: need at least one lobe with positive radius and width",
        ));
    }
    let n = 40;
    let radius = |u: f32| -> f32 {
        // smooth maximum (p-norm) of the lobes
        let s: f32 = lobes
            .iter()
            .map(|&(r, c, w)| {
                let q = 1.0 - ((u - c) / w).powi(2);
                if q > 0.0 {
                    (r * q.sqrt()).powi(6)
                } else {
                    0.0
                }
            })
            .sum();
        let edge = (4.0 * u * (1.0 - u)).max(0.0).powf(pointed);
        s.powf(1.0 / 6.0) * edge
    };
    let mut p = vec![[0.0, dimple]];
    for k in 1..n {
        // cosine spacing: finer near the poles
        let u = 0.5 * (1.0 - (PI * k as f32 / n as f32).cos());
        let r = radius(u);
        if r > 1e-4 {
            p.push([r, u]);
        }
    }
    p.push([0.0, 1.0 - dimple]);
    if p.len() < 3 {
        return Err(Error::invalid(
            "fruit: the lobes leave no profile inside [0, 1]",
        ));
    }
    lathe(&p, segments)
}

/// A pouch or pillow pack: an ellipsoid with semi-axes `(half_width, half_thickness,
/// half_height)` whose x and z are pushed towards its box (`x' = a·sign(x)·|x/a|^e`, `e` in
/// (0, 1]: 1 = ellipsoid, smaller = squarer), standing on `z = 0`.
pub fn pouch(
    half_width: f32,
    half_thickness: f32,
    half_height: f32,
    e: f32,
    segments: usize,
) -> Result<Mesh> {
    check(
        "pouch",
        &[
            ("half_width", half_width),
            ("half_thickness", half_thickness),
            ("half_height", half_height),
            ("e", e),
        ],
    )?;
    if e > 1.0 {
        return Err(Error::invalid(format!("pouch: exponent {e} must be ≤ 1")));
    }
    let base = super::lathed::ellipsoid(Vec3::ONE, segments)?;
    let sq = |v: f32| v.signum() * v.abs().powf(e);
    Ok(base.map_vertices(|v| {
        // the unit ellipsoid spans z ∈ [0, 2]: centre it, square x and z, restore
        let (x, y, z) = (v.x, v.y, v.z - 1.0);
        Vec3::new(
            half_width * sq(x),
            half_thickness * y,
            half_height * (sq(z) + 1.0),
        )
    }))
}

/// A squeeze tube standing on its cap: a cap cylinder (`cap_radius`, `cap` tall) under a body of
/// `radius` and `length` that flattens towards its top (at the top its depth is `1 − flatten`
/// of the round body's and its width `1 + 0.5·flatten` of it, `flatten` in [0, 0.9]).
pub fn tube(
    radius: f32,
    length: f32,
    flatten: f32,
    cap_radius: f32,
    cap: f32,
    segments: usize,
) -> Result<Mesh> {
    check(
        "tube",
        &[
            ("radius", radius),
            ("length", length),
            ("cap_radius", cap_radius),
            ("cap", cap),
        ],
    )?;
    if !(0.0..=0.9).contains(&flatten) {
        return Err(Error::invalid(format!(
            "tube: flatten {flatten} must be in [0, 0.9]"
        )));
    }
    // a cylinder with extra rings so the flattening bends smoothly
    let rings = 12;
    let mut p = vec![[0.0, 0.0]];
    for k in 0..=rings {
        p.push([radius, length * k as f32 / rings as f32]);
    }
    p.push([0.0, length]);
    let body = lathe(&p, segments)?.map_vertices(|v| {
        let s = (v.z / length).clamp(0.0, 1.0).powi(2) * flatten;
        Vec3::new(v.x * (1.0 + 0.5 * s), v.y * (1.0 - s), v.z + cap)
    });
    let cap_mesh = cylinder(cap_radius, cap * 1.02, segments)?;
    Ok(merge(&[cap_mesh, body]))
}
