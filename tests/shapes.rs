//! Procedural shapes: closed outward meshes fitted to the unit frame, analytic volumes, solid
//! occupancy on the models' grid, determinism, occluders and their masks.

use contactgen::geometry::rng::Rng;
use contactgen::geometry::voxelize::inside_centres;
use contactgen::geometry::Mesh;
use contactgen::shapes::*;
use contactgen::vision::amodal::{BACKGROUND_ABOVE, OCCLUDED_BELOW};
use glam::Vec3;
use std::f64::consts::PI;

const SEEDS: u64 = 4;

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn every_family_is_closed_outward_and_fitted() {
    let params = ShapeParams::default();
    for kind in ShapeKind::ALL {
        for seed in 0..SEEDS {
            let mut rng = Rng::new(seed);
            let raw = random_raw(&mut rng, kind, params.segments).unwrap();
            let m = place(&mut rng, &raw, &params).unwrap();
            let what = format!("{} seed {seed}", kind.name());
            m.validate(&what).unwrap();
            assert!(
                m.is_closed(),
                "{what}: not closed / not consistently oriented"
            );
            let v = m.signed_volume();
            assert!(v > 0.0, "{what}: signed volume {v} (inward faces?)");
            // posing is a rotation and uniform scale: the raw mesh must be outward too
            assert!(raw.signed_volume() > 0.0, "{what}: raw volume");
            let (lo, hi) = m.bounds().unwrap();
            let side = (hi - lo).max_element();
            assert!(
                side >= params.side_range.0 - 1e-5 && side <= params.side_range.1 + 1e-5,
                "{what}: longest side {side}"
            );
            assert!(
                lo.min_element() >= -0.5 && hi.max_element() <= 0.5,
                "{what}: bounds {lo:?} {hi:?} leave the unit cube"
            );
            let centre = (lo + hi) * 0.5;
            assert!(
                centre.abs().max_element() < 1e-5,
                "{what}: centre {centre:?}"
            );
        }
    }
}

#[test]
fn lying_shapes_are_turned_onto_their_side() {
    let params = ShapeParams {
        kinds: vec![ShapeKind::Bottle],
        lying_prob: 1.0,
        ..Default::default()
    };
    for seed in 0..3 {
        let (kind, m) = random_shape(&mut Rng::new(seed), &params).unwrap();
        assert_eq!(kind, ShapeKind::Bottle);
        assert!(m.is_closed() && m.signed_volume() > 0.0);
        let (lo, hi) = m.bounds().unwrap();
        let e = hi - lo;
        // a bottle is several times longer than wide: lying, its height is the short side
        assert!(e.z < 0.6 * e.max_element(), "seed {seed}: extents {e:?}");
    }
    let upright = ShapeParams {
        kinds: vec![ShapeKind::Bottle],
        ..Default::default()
    };
    let (_, m) = random_shape(&mut Rng::new(0), &upright).unwrap();
    let (lo, hi) = m.bounds().unwrap();
    assert_eq!((hi - lo).max_element(), hi.z - lo.z);
}

#[test]
fn multi_part_families_are_closed_per_part() {
    let d = CupDims {
        radius_bottom: 0.35,
        radius_top: 0.42,
        height: 1.0,
        wall: 0.06,
        base: 0.08,
        handle_radius: 0.28,
        handle_tube: 0.07,
        handle_height: 0.5,
        handle_reach: 0.25,
    };
    let parts = cup_parts(&d, 48).unwrap();
    assert_eq!(parts.len(), 2);
    for (i, p) in parts.iter().enumerate() {
        assert!(p.is_closed(), "cup part {i} not closed");
        assert!(p.signed_volume() > 0.0, "cup part {i} inward");
    }
    // the handle's tube reaches `reach` beyond the widest outer wall it spans
    let (_, hi) = parts[1].bounds().unwrap();
    let want = outer_at(&d, d.handle_height + d.handle_radius) + d.handle_reach + d.handle_tube;
    assert!(
        (hi.x - want).abs() < 0.01,
        "handle reaches x = {} (want {want})",
        hi.x
    );
    let carton = carton_parts(&CartonDims {
        width: 0.5,
        depth: 0.45,
        body: 1.0,
        gable: 0.2,
        fin_height: 0.08,
        fin_thickness: 0.06,
    })
    .unwrap();
    assert_eq!(carton.len(), 2);
    for (i, p) in carton.iter().enumerate() {
        assert!(p.is_closed() && p.signed_volume() > 0.0, "carton part {i}");
    }
    // body: box 0.5·0.45·1 plus the roof prism ½·0.5·0.2·0.45
    let want = 0.5 * 0.45 * 1.0 + 0.5 * 0.5 * 0.2 * 0.45;
    assert!(rel(carton[0].signed_volume(), want) < 1e-5);
}

fn outer_at(d: &CupDims, z: f32) -> f32 {
    d.radius_bottom + (d.radius_top - d.radius_bottom) * z / d.height
}

#[test]
fn analytic_volumes() {
    let size = Vec3::new(0.4, 0.7, 0.55);
    let b = cuboid(size, 0.0).unwrap();
    assert!(b.is_closed());
    assert!(rel(b.signed_volume(), 0.4 * 0.7 * 0.55) < 1e-5);
    for sides in [3, 6] {
        let p = prism(sides, 0.45, 0.8).unwrap();
        assert!(p.is_closed(), "prism {sides}");
        let want = 0.5 * sides as f64 * 0.45f64.powi(2) * (2.0 * PI / sides as f64).sin() * 0.8;
        assert!(rel(p.signed_volume(), want) < 1e-5, "prism {sides}");
        assert!(rel(prism_volume(sides, 0.45, 0.8), want) < 1e-6);
    }
    let c = cylinder(0.3, 0.9, 48).unwrap();
    assert!(c.is_closed());
    let want = PI * 0.09 * 0.9;
    assert!(
        rel(c.signed_volume(), want) < 0.01,
        "cylinder {} vs {want}",
        c.signed_volume()
    );
    let semi = Vec3::new(0.4, 0.3, 0.25);
    let e = ellipsoid(semi, 48).unwrap();
    assert!(e.is_closed());
    let want = 4.0 / 3.0 * PI * 0.4 * 0.3 * 0.25;
    assert!(
        rel(e.signed_volume(), want) < 0.02,
        "ellipsoid {} vs {want}",
        e.signed_volume()
    );
    // chamfered box against a Monte Carlo estimate of its defining inequalities:
    // d_a = h_a − |p_a| ≥ 0, d_a + d_b ≥ bevel, d_x + d_y + d_z ≥ 2·bevel
    let bevel = 0.08;
    let m = cuboid(size, bevel).unwrap();
    assert!(m.is_closed() && m.faces.len() == 2 * (6 + 12) + 8);
    let h = size * 0.5;
    let mut rng = Rng::new(3);
    let n = 400_000;
    let mut hit = 0usize;
    for _ in 0..n {
        let p = Vec3::new(
            (rng.next_f64() as f32 * 2.0 - 1.0) * h.x,
            (rng.next_f64() as f32 * 2.0 - 1.0) * h.y,
            (rng.next_f64() as f32 * 2.0 - 1.0) * h.z,
        );
        let d = h - p.abs();
        if d.x + d.y >= bevel
            && d.y + d.z >= bevel
            && d.x + d.z >= bevel
            && d.x + d.y + d.z >= 2.0 * bevel
        {
            hit += 1;
        }
    }
    let mc = hit as f64 / n as f64 * (size.x * size.y * size.z) as f64;
    assert!(
        rel(m.signed_volume(), mc) < 0.01,
        "bevelled box {} vs MC {mc}",
        m.signed_volume()
    );
}

#[test]
fn occupancy_layout_matches_the_grid_convention() {
    // an axis-aligned box off centre: voxel (x, y, z) occupied ⇔ its centre is inside
    let lo = Vec3::new(0.1, -0.4, -0.2);
    let hi = Vec3::new(0.4, -0.1, 0.3);
    let m = cuboid(hi - lo, 0.0)
        .unwrap()
        .map_vertices(|p| p + Vec3::new(0.25, -0.25, -0.2));
    let r = 16;
    let occ = occupancy(&m, r).unwrap();
    assert_eq!(occ.len(), r * r * r);
    let c = |i: usize| (i as f32 + 0.5) / r as f32 - 0.5;
    let mut n = 0;
    for x in 0..r {
        for y in 0..r {
            for z in 0..r {
                let p = Vec3::new(c(x), c(y), c(z));
                let inside = p.cmpgt(lo).all() && p.cmplt(hi).all();
                assert_eq!(
                    occ[x * r * r + y * r + z] == 1.0,
                    inside,
                    "voxel {x} {y} {z}"
                );
                n += inside as usize;
            }
        }
    }
    assert!(n > 0);
    assert!(occupancy(&m, 0).is_err());
    assert!(occupancy(&m, MAX_RES_PLUS).is_err());
}

#[test]
fn a_hole_does_not_fill_its_column() {
    // a box without its bottom face: nothing below the box may be occupied
    let mut m = cuboid(Vec3::new(0.4, 0.4, 0.4), 0.0)
        .unwrap()
        .map_vertices(|p| p - Vec3::new(0.0, 0.0, 0.2));
    m.faces.retain(|f| {
        let c = (m.vertices[f[0] as usize][2]
            + m.vertices[f[1] as usize][2]
            + m.vertices[f[2] as usize][2])
            / 3.0;
        c > -0.2 + 1e-6
    });
    assert!(!m.is_closed());
    let r = 16;
    let occ = occupancy(&m, r).unwrap();
    let below = (0..r * r * r)
        .filter(|&i| occ[i] == 1.0 && ((i % r) as f32 + 0.5) / r as f32 - 0.5 < -0.2)
        .count();
    assert_eq!(below, 0);
}

const MAX_RES_PLUS: usize = contactgen::shapes::occupancy::MAX_RES + 1;

#[test]
fn occupancy_fraction_matches_volume_at_64() {
    let params = ShapeParams::default();
    let res = 64;
    let h = 1.0 / res as f64;
    for kind in ShapeKind::ALL {
        for seed in 0..2 {
            let mut rng = Rng::new(100 + seed);
            let raw = random_raw(&mut rng, kind, params.segments).unwrap();
            let m = place(&mut rng, &raw, &params).unwrap();
            let occ = occupancy(&m, res).unwrap();
            assert!(occ.iter().all(|&v| v == 0.0 || v == 1.0));
            let frac = occ.iter().map(|&v| v as f64).sum::<f64>() / (res * res * res) as f64;
            let what = format!("{} seed {seed}", kind.name());
            // single closed part: the parity test agrees and the fraction is the volume
            // within half a voxel layer over the surface
            let multi = matches!(kind, ShapeKind::Cup | ShapeKind::Carton);
            if !multi {
                let parity = inside_centres(&m, res);
                let diff = parity
                    .iter()
                    .zip(&occ)
                    .filter(|(&p, &o)| p != (o == 1.0))
                    .count();
                assert!(
                    diff <= 2,
                    "{what}: {diff} voxels differ from the parity test"
                );
                let v = m.signed_volume();
                // centre sampling misplaces a face by at most half a voxel: |Δ| ≤ area·h/2
                // (reached by faces on the voxel planes, e.g. upright shapes' flat tops;
                // observed up to 0.23·area·h, and 0.01 for curved shapes)
                let tol = 0.5 * m.area() * h;
                assert!(
                    (frac - v).abs() <= tol,
                    "{what}: occupancy {frac:.5} vs volume {v:.5} (tol {tol:.5})"
                );
            } else {
                assert!(
                    frac > 0.0 && frac <= m.signed_volume() + 0.5 * m.area() * h,
                    "{what}"
                );
            }
        }
    }
}

#[test]
fn overlapping_parts_occupy_their_union() {
    let d = CupDims {
        radius_bottom: 0.3,
        radius_top: 0.36,
        height: 0.8,
        wall: 0.05,
        base: 0.06,
        handle_radius: 0.2,
        handle_tube: 0.05,
        handle_height: 0.4,
        handle_reach: 0.2,
    };
    let parts = cup_parts(&d, 48).unwrap();
    // into the unit frame with one common transform
    let shift = Vec3::new(-0.15, 0.0, -0.4);
    let parts: Vec<Mesh> = parts
        .iter()
        .map(|p| p.map_vertices(|v| v + shift))
        .collect();
    let whole = merge(&parts);
    let res = 64;
    let occ = occupancy_bool(&whole, res).unwrap();
    let a = inside_centres(&parts[0], res);
    let b = inside_centres(&parts[1], res);
    let both = a.iter().zip(&b).filter(|(&x, &y)| x && y).count();
    assert!(both > 0, "the handle's ends should be buried in the wall");
    let diff = (0..occ.len()).filter(|&i| occ[i] != (a[i] || b[i])).count();
    assert!(
        diff <= 4,
        "{diff} voxels differ from the union of the parts"
    );
    // the parity of the merged mesh would cut the overlap out; the winding number does not
    let parity = inside_centres(&whole, res);
    let holes = (0..occ.len()).filter(|&i| occ[i] && !parity[i]).count();
    assert!(
        holes >= both / 2,
        "parity should lose the overlap ({holes} vs {both})"
    );
    // the cavity is empty: the voxel at the cup's axis half way up
    let idx = |p: Vec3| {
        let i = |c: f32| ((c + 0.5) * res as f32).floor() as usize;
        (i(p.x) * res + i(p.y)) * res + i(p.z)
    };
    assert!(!occ[idx(Vec3::new(0.0, 0.0, 0.4) + shift)], "cavity filled");
    assert!(occ[idx(Vec3::new(0.0, 0.0, 0.02) + shift)], "base empty");
}

#[test]
fn deterministic_by_seed() {
    let params = ShapeParams::default();
    let a: Vec<ShapeSample> = (0..6)
        .map(|i| random_object(&mut Rng::new(40 + i), &params).unwrap())
        .collect();
    let b: Vec<ShapeSample> = (0..6)
        .map(|i| random_object(&mut Rng::new(40 + i), &params).unwrap())
        .collect();
    assert_eq!(a, b);
    let c = random_object(&mut Rng::new(1000), &params).unwrap();
    assert!(a.iter().all(|s| s.mesh != c.mesh));
    for s in &a {
        assert!(
            s.colour.iter().all(|&c| (0.03..=0.95).contains(&c)),
            "{:?}",
            s.colour
        );
    }
    // a stream of draws covers several families
    let mut rng = Rng::new(5);
    let kinds: std::collections::HashSet<ShapeKind> = (0..40)
        .map(|_| random_shape(&mut rng, &params).unwrap().0)
        .collect();
    assert!(
        kinds.len() >= 8,
        "only {} families in 40 draws",
        kinds.len()
    );
}

#[test]
fn invalid_inputs_are_errors() {
    let mut rng = Rng::new(0);
    let bad = [
        ShapeParams {
            side_range: (0.5, 1.2),
            ..Default::default()
        },
        ShapeParams {
            side_range: (0.0, 0.9),
            ..Default::default()
        },
        ShapeParams {
            kinds: vec![],
            ..Default::default()
        },
        ShapeParams {
            segments: 2,
            ..Default::default()
        },
    ];
    for p in &bad {
        assert!(random_shape(&mut rng, p).is_err(), "{p:?}");
    }
    assert!(lathe(&[[0.0, 0.0], [1.0, 0.0]], 16).is_err());
    assert!(lathe(&[[0.1, 0.0], [1.0, 0.0], [0.0, 1.0]], 16).is_err());
    assert!(cuboid(Vec3::new(1.0, 1.0, 1.0), 0.6).is_err());
    assert!(cylinder(-1.0, 1.0, 16).is_err());
    assert!(prism(2, 1.0, 1.0).is_err());
    assert!(egg(1.0, 1.0, 0.7, 16).is_err());
    let mut cup = CupDims {
        radius_bottom: 0.3,
        radius_top: 0.36,
        height: 0.8,
        wall: 0.4,
        base: 0.06,
        handle_radius: 0.2,
        handle_tube: 0.05,
        handle_height: 0.4,
        handle_reach: 0.2,
    };
    assert!(cup_parts(&cup, 32).is_err(), "wall thicker than the radius");
    cup.wall = 0.05;
    cup.handle_reach = 0.5;
    assert!(
        cup_parts(&cup, 32).is_err(),
        "handle too far out to reach the wall"
    );
    assert!(ShapeKind::from_name("cup").is_ok() && ShapeKind::from_name("mug").is_err());
    assert!(fit_unit(&Mesh::default(), 0.9).is_err());
}

fn disc_mask(w: usize, h: usize, cx: f32, cy: f32, r: f32) -> Vec<bool> {
    let mut m = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            m[y * w + x] = dx * dx + dy * dy < r * r;
        }
    }
    m
}

#[test]
fn occluders_respect_the_hidden_range_and_the_mask_convention() {
    let (w, h) = (96, 80);
    let object = disc_mask(w, h, 50.0, 38.0, 22.0);
    let total = object.iter().filter(|&&b| b).count();
    let params = OccluderParams::default();
    let mut seen = std::collections::HashSet::new();
    for seed in 0..40 {
        let mut rng = Rng::new(seed);
        let o = occlude(&mut rng, &object, w, h, &params).unwrap();
        seen.insert(o.kind);
        let hidden = o.occluded.iter().filter(|&&b| b).count();
        let visible = o.visible.iter().filter(|&&b| b).count();
        assert_eq!(hidden + visible, total);
        assert!((o.hidden_fraction - hidden as f32 / total as f32).abs() < 1e-6);
        assert!(
            o.hidden_fraction >= params.hidden_range.0
                && o.hidden_fraction <= params.hidden_range.1,
            "seed {seed}: hidden {}",
            o.hidden_fraction
        );
        for (i, &ob) in object.iter().enumerate() {
            assert_eq!(o.visible[i], ob && !o.occluder[i]);
            assert_eq!(o.occluded[i], ob && o.occluder[i]);
        }
        let g = o.gray_mask().unwrap();
        assert_eq!((g.width, g.height, g.channels), (w, h, 1));
        for i in 0..w * h {
            let v = g.data[i];
            let (occ, bg) = (v < OCCLUDED_BELOW, v > BACKGROUND_ABOVE);
            assert_eq!(occ, o.occluder[i], "pixel {i}: value {v}");
            assert_eq!(!occ && !bg, o.visible[i], "pixel {i}: value {v}");
        }
        // same seed, same draw
        assert_eq!(
            occlude(&mut Rng::new(seed), &object, w, h, &params).unwrap(),
            o
        );
    }
    assert_eq!(seen.len(), 3, "kinds drawn: {seen:?}");
    // a narrow range is honoured too
    let narrow = OccluderParams {
        hidden_range: (0.3, 0.4),
        max_tries: 2000,
        ..Default::default()
    };
    for seed in 0..10 {
        let o = occlude(&mut Rng::new(seed), &object, w, h, &narrow).unwrap();
        assert!((0.3..=0.4).contains(&o.hidden_fraction));
    }
}

#[test]
fn occluder_errors() {
    let (w, h) = (32, 32);
    let object = disc_mask(w, h, 16.0, 16.0, 8.0);
    let mut rng = Rng::new(1);
    let p = OccluderParams::default();
    assert!(occlude(&mut rng, &object[1..], w, h, &p).is_err());
    assert!(occlude(&mut rng, &vec![false; w * h], w, h, &p).is_err());
    let bad = OccluderParams {
        hidden_range: (0.6, 0.2),
        ..Default::default()
    };
    assert!(occlude(&mut rng, &object, w, h, &bad).is_err());
    let none = OccluderParams {
        kinds: vec![],
        ..Default::default()
    };
    assert!(occlude(&mut rng, &object, w, h, &none).is_err());
    // a rectangle at most the object's box in size cannot hide ≥ 99.9 % of a disc: an error
    // after max_tries, not a panic
    let narrow = OccluderParams {
        kinds: vec![OccluderKind::Rect],
        hidden_range: (0.999, 1.0),
        max_tries: 3,
    };
    let small = disc_mask(w, h, 16.0, 16.0, 15.0);
    assert!(occlude(&mut Rng::new(2), &small, w, h, &narrow).is_err());
}
