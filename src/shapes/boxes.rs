//! Flat-faced families: boxes (optionally with chamfered edges), gable-top cartons and regular
//! prisms. All stand on `z = 0` and are centred on the Z axis, in the units of their arguments.

use super::build::{convex_polytope, merge};
use crate::geometry::Mesh;
use crate::{Error, Result};
use glam::Vec3;
use std::f32::consts::{PI, TAU};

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

/// A box of full sides `size` = (x, y, z) on `z ∈ [0, size.z]`, centred on the Z axis, with every
/// edge chamfered by `bevel` (distance cut along each adjacent face; `0` = sharp box, 8
/// vertices; `> 0`: 24 vertices, 6 + 12 + 8 faces). Needs `0 ≤ bevel < min(size)/2`.
/// Volume (sharp): `x·y·z`.
pub fn cuboid(size: Vec3, bevel: f32) -> Result<Mesh> {
    check_positive("box", &[("x", size.x), ("y", size.y), ("z", size.z)])?;
    if !(bevel >= 0.0 && bevel < 0.5 * size.min_element()) {
        return Err(Error::invalid(format!(
            "box: bevel {bevel} must be in [0, {}) for sides {size:?}",
            0.5 * size.min_element()
        )));
    }
    let h = size * 0.5;
    let lift = Vec3::new(0.0, 0.0, h.z);
    let sign = |c: usize, a: usize| if (c >> a) & 1 == 1 { 1.0 } else { -1.0 };
    let corner = |c: usize| Vec3::new(sign(c, 0), sign(c, 1), sign(c, 2));
    if bevel == 0.0 {
        let verts: Vec<Vec3> = (0..8).map(|c| corner(c) * h + lift).collect();
        let mut faces = Vec::new();
        for a in 0..3 {
            for s in [-1.0, 1.0] {
                faces.push(
                    (0..8u32)
                        .filter(|&c| sign(c as usize, a) == s)
                        .collect::<Vec<_>>(),
                );
            }
        }
        return convex_polytope(&verts, &faces);
    }
    // vertex 3c + a: corner c pushed out fully along axis a, pulled in by `bevel` along the others
    let mut verts = Vec::with_capacity(24);
    for c in 0..8 {
        let s = corner(c);
        for a in 0..3 {
            let mut p = s * (h - Vec3::splat(bevel));
            p[a] = s[a] * h[a];
            verts.push(p + lift);
        }
    }
    let vid = |c: usize, a: usize| (3 * c + a) as u32;
    let mut faces: Vec<Vec<u32>> = Vec::new();
    for a in 0..3 {
        for s in [-1.0, 1.0] {
            faces.push(
                (0..8)
                    .filter(|&c| sign(c, a) == s)
                    .map(|c| vid(c, a))
                    .collect(),
            );
        }
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        for sa in [-1.0, 1.0] {
            for sb in [-1.0, 1.0] {
                let mut f = Vec::new();
                for c in (0..8).filter(|&c| sign(c, a) == sa && sign(c, b) == sb) {
                    f.push(vid(c, a));
                    f.push(vid(c, b));
                }
                faces.push(f);
            }
        }
    }
    for c in 0..8 {
        faces.push(vec![vid(c, 0), vid(c, 1), vid(c, 2)]);
    }
    convex_polytope(&verts, &faces)
}

/// Dimensions of a gable-top carton (milk / juice): a box `width` (x) × `depth` (y) × `body`
/// (z) with a roof rising by `gable` to a ridge along y, and a sealing fin on the ridge
/// (`fin_height` tall, `fin_thickness` thick in x, full depth; `fin_height = 0`: no fin). The
/// fin is a separate closed part overlapping the roof.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CartonDims {
    pub width: f32,
    pub depth: f32,
    pub body: f32,
    pub gable: f32,
    pub fin_height: f32,
    pub fin_thickness: f32,
}

/// The closed parts of a carton (body with gable roof; the fin when `fin_height > 0`).
pub fn carton_parts(d: &CartonDims) -> Result<Vec<Mesh>> {
    check_positive(
        "carton",
        &[
            ("width", d.width),
            ("depth", d.depth),
            ("body", d.body),
            ("gable", d.gable),
        ],
    )?;
    let (w, dp) = (0.5 * d.width, 0.5 * d.depth);
    let mut verts = Vec::with_capacity(10);
    for y in [-dp, dp] {
        verts.push(Vec3::new(-w, y, 0.0)); // 0 / 5
        verts.push(Vec3::new(w, y, 0.0)); // 1 / 6
        verts.push(Vec3::new(w, y, d.body)); // 2 / 7
        verts.push(Vec3::new(0.0, y, d.body + d.gable)); // 3 / 8 ridge
        verts.push(Vec3::new(-w, y, d.body)); // 4 / 9
    }
    let faces = vec![
        vec![0, 1, 2, 3, 4],
        vec![5, 6, 7, 8, 9],
        vec![0, 1, 6, 5],
        vec![1, 2, 7, 6],
        vec![2, 3, 8, 7],
        vec![3, 4, 9, 8],
        vec![4, 0, 5, 9],
    ];
    let mut parts = vec![convex_polytope(&verts, &faces)?];
    if d.fin_height > 0.0 {
        check_positive("carton fin", &[("fin_thickness", d.fin_thickness)])?;
        if d.fin_thickness >= d.width {
            return Err(Error::invalid(format!(
                "carton: fin thickness {} must be below the width {}",
                d.fin_thickness, d.width
            )));
        }
        // sink the fin into the roof by the roof's drop at the fin's half thickness, plus a margin
        let sink = d.gable * d.fin_thickness / d.width + 0.25 * d.fin_height;
        let fin = cuboid(
            Vec3::new(d.fin_thickness, d.depth, d.fin_height + sink),
            0.0,
        )?;
        let z0 = d.body + d.gable - sink;
        parts.push(fin.map_vertices(|p| p + Vec3::new(0.0, 0.0, z0)));
    }
    Ok(parts)
}

/// A gable-top carton as one mesh ([`carton_parts`] merged).
pub fn carton(d: &CartonDims) -> Result<Mesh> {
    Ok(merge(&carton_parts(d)?))
}

/// A right prism over the regular `sides`-gon of circumradius `radius` (vertices at angles
/// `π/sides + 2πk/sides` about +Z), `z ∈ [0, height]`.
/// Volume: `(sides/2)·radius²·sin(2π/sides)·height`.
pub fn prism(sides: usize, radius: f32, height: f32) -> Result<Mesh> {
    check_positive("prism", &[("radius", radius), ("height", height)])?;
    if !(3..=64).contains(&sides) {
        return Err(Error::invalid(format!(
            "prism: {sides} sides (expected 3..=64)"
        )));
    }
    let mut verts = Vec::with_capacity(2 * sides);
    for z in [0.0, height] {
        for k in 0..sides {
            let t = PI / sides as f32 + TAU * k as f32 / sides as f32;
            verts.push(Vec3::new(radius * t.cos(), radius * t.sin(), z));
        }
    }
    let n = sides as u32;
    let mut faces: Vec<Vec<u32>> = vec![(0..n).collect(), (n..2 * n).collect()];
    for k in 0..n {
        let k1 = (k + 1) % n;
        faces.push(vec![k, k1, n + k1, n + k]);
    }
    convex_polytope(&verts, &faces)
}

/// Volume of [`prism`]: `(sides/2)·radius²·sin(2π/sides)·height`.
pub fn prism_volume(sides: usize, radius: f32, height: f32) -> f64 {
    let (r, h) = (radius as f64, height as f64);
    0.5 * sides as f64 * r * r * (std::f64::consts::TAU / sides as f64).sin() * h
}
