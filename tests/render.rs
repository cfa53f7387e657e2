//! The renderer: the wgpu render pipeline against the CPU reference rasteriser (mask agreement
//! except at edge pixels, view depth within 2e-4, colour within one 8-bit step on ≥ 98% of the
//! interior pixels), and both against analytic silhouettes and depths of a sphere and a box.

mod common;
#[path = "geometry_shapes/mod.rs"]
mod shapes;

use contactgen::geometry::{read_mesh, Mesh};
use contactgen::gpu::GpuContext;
use contactgen::render::{
    render_cpu, trellis_view, Camera, Frame, GpuRenderer, Renderer, SceneObject,
};
use glam::Vec3;

fn ctx() -> GpuContext {
    GpuContext::new().expect("a wgpu adapter (lavapipe in CI)")
}

/// True when pixel (x, y)'s 3×3 neighbourhood in `f` holds more than one id.
fn at_edge(f: &Frame, x: usize, y: usize) -> bool {
    let id = f.mask[y * f.width + x];
    for dy in -1i64..=1 {
        for dx in -1i64..=1 {
            let (u, v) = (x as i64 + dx, y as i64 + dy);
            if u < 0 || v < 0 || u >= f.width as i64 || v >= f.height as i64 {
                continue;
            }
            if f.mask[v as usize * f.width + u as usize] != id {
                return true;
            }
        }
    }
    false
}

/// Largest view-depth jump between pixel (x, y) and its 8 neighbours.
fn depth_jump(f: &Frame, x: usize, y: usize) -> f32 {
    let d = f.depth[y * f.width + x];
    let mut m = 0f32;
    for dy in -1i64..=1 {
        for dx in -1i64..=1 {
            let (u, v) = (x as i64 + dx, y as i64 + dy);
            if u < 0 || v < 0 || u >= f.width as i64 || v >= f.height as i64 {
                continue;
            }
            m = m.max((f.depth[v as usize * f.width + u as usize] - d).abs());
        }
    }
    m
}

fn compare(gpu: &Frame, cpu: &Frame, what: &str) {
    assert_eq!((gpu.width, gpu.height), (cpu.width, cpu.height));
    let (w, h) = (cpu.width, cpu.height);
    let mut mismatched = 0;
    let (mut interior, mut colour_ok, mut worst_depth) = (0usize, 0usize, 0f32);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if gpu.mask[i] != cpu.mask[i] {
                assert!(
                    at_edge(cpu, x, y) || at_edge(gpu, x, y),
                    "{what}: pixel ({x}, {y}) is id {} on the GPU, {} on the CPU, away from any edge",
                    gpu.mask[i],
                    cpu.mask[i]
                );
                mismatched += 1;
                continue;
            }
            if cpu.mask[i] == 0 {
                assert_eq!(gpu.rgb[i * 3..i * 3 + 3], [0, 0, 0], "{what}: background");
                continue;
            }
            if at_edge(cpu, x, y) || depth_jump(cpu, x, y) > 0.02 {
                continue;
            }
            interior += 1;
            let dd = (gpu.depth[i] - cpu.depth[i]).abs();
            worst_depth = worst_depth.max(dd);
            assert!(
                dd <= 2e-4,
                "{what}: depth at ({x}, {y}): GPU {} CPU {}",
                gpu.depth[i],
                cpu.depth[i]
            );
            if (0..3).all(|c| (gpu.rgb[i * 3 + c] as i32 - cpu.rgb[i * 3 + c] as i32).abs() <= 1) {
                colour_ok += 1;
            }
        }
    }
    let covered = cpu.mask.iter().filter(|&&m| m != 0).count();
    assert!(covered > 200, "{what}: only {covered} object pixels");
    assert!(
        (mismatched as f64) < 0.02 * covered as f64,
        "{what}: {mismatched} mask mismatches of {covered} object pixels"
    );
    assert!(
        colour_ok as f64 >= 0.98 * interior as f64,
        "{what}: colour within 1 on {colour_ok} of {interior} interior pixels"
    );
    eprintln!(
        "{what}: {covered} px, {mismatched} mask mismatches (edge), worst interior depth diff {worst_depth:.2e}, colour ok {colour_ok}/{interior}"
    );
}

#[test]
fn gpu_matches_cpu_reference_on_shared_meshes_and_a_sphere() {
    let c = ctx();
    let gpu = GpuRenderer::new(&c).unwrap();
    let meshes = common::shared_dir().join("data/meshes/unit");
    let bowl = read_mesh(meshes.join("drake_evo_bowl.ply")).unwrap();
    let duck = read_mesh(meshes.join("pybullet_duck.ply")).unwrap();
    let ball = shapes::icosphere(0.2, [0.3, -0.2, 0.25], 3);
    for seed in 0..3u64 {
        let (yaw, pitch) = trellis_view(seed);
        let cam = Camera::trellis(yaw, pitch, 2.0, 40.0, 96, 80).unwrap();
        let scene = [
            SceneObject {
                mesh: &bowl,
                colour: [0.8, 0.5, 0.3],
                id: 1,
            },
            SceneObject {
                mesh: &duck,
                colour: [0.9, 0.9, 0.2],
                id: 2,
            },
            SceneObject {
                mesh: &ball,
                colour: [0.2, 0.6, 1.0],
                id: 7,
            },
        ];
        let g = gpu.render(&cam, &scene).unwrap();
        let r = render_cpu(&cam, &scene).unwrap();
        compare(
            &g,
            &r,
            &format!("view {seed} (yaw {yaw:.3}, pitch {pitch:.3})"),
        );
        assert!(g.count(7) > 0 && r.count(1) > 0);
    }
}

fn both(cam: &Camera, mesh: &Mesh) -> Vec<(&'static str, Frame)> {
    let c = ctx();
    let gpu = Renderer::Gpu(GpuRenderer::new(&c).unwrap());
    let scene = [SceneObject {
        mesh,
        colour: [1.0, 1.0, 1.0],
        id: 1,
    }];
    [Renderer::Cpu, gpu]
        .iter()
        .map(|r| (r.name(), r.render(cam, &scene).unwrap()))
        .collect()
}

/// A sphere of radius ρ at distance D: its silhouette is the cone of half-angle asin(ρ/D), a disc
/// of radius tan(asin(ρ/D)) on the image plane at depth 1, i.e. π·(tan α · W/(2 tx))² pixels
/// (within 1.5%: the icosphere's faces lie inside the sphere, and pixels quantise the rim); the
/// centre pixel sees the sphere at depth D − ρ (within 2e-3: faces and the half-pixel offset).
#[test]
fn sphere_silhouette_area_and_centre_depth_are_analytic() {
    let (rho, d, side) = (0.5f32, 2.0f32, 128usize);
    let sphere = shapes::icosphere(rho, [0.0; 3], 4);
    let cam = Camera::trellis(0.7, 0.3, d, 40.0, side, side).unwrap();
    let alpha = (rho / d).asin();
    let (tx, _) = cam.tan_half();
    let r_px = alpha.tan() / tx * side as f32 / 2.0;
    let area = std::f32::consts::PI * r_px * r_px;
    for (name, f) in both(&cam, &sphere) {
        let got = f.count(1) as f32;
        assert!(
            (got - area).abs() <= 0.015 * area,
            "{name}: silhouette {got} px, analytic {area:.1}"
        );
        let c = f.depth[(side / 2) * side + side / 2];
        assert!(
            (c - (d - rho)).abs() <= 2e-3,
            "{name}: centre depth {c}, analytic {}",
            d - rho
        );
        // the centre pixel's surface point lies on the sphere
        let p = f.point(&cam, side / 2, side / 2).unwrap();
        assert!(
            (p.length() - rho).abs() < 2e-3,
            "{name}: |p| = {}",
            p.length()
        );
    }
}

/// A cube of half side h seen head-on from distance D along +x: a square of side
/// 2·h/(D − h)/tx · W/2 pixels (area within 2 rim rows: ±4·side px) at depth D − h (exact on the
/// flat front face, within 1e-5).
#[test]
fn box_silhouette_area_and_centre_depth_are_analytic() {
    let (h, d, side) = (0.3f32, 2.0f32, 128usize);
    let cube = shapes::box_mesh([-h; 3], [h; 3]);
    let cam = Camera::look_at(
        Vec3::new(d, 0.0, 0.0),
        Vec3::ZERO,
        Vec3::Z,
        40.0,
        side,
        side,
    )
    .unwrap();
    let (tx, _) = cam.tan_half();
    let half = h / (d - h) / tx * side as f32 / 2.0;
    let area = (2.0 * half) * (2.0 * half);
    for (name, f) in both(&cam, &cube) {
        let got = f.count(1) as f32;
        assert!(
            (got - area).abs() <= 4.0 * 2.0 * half,
            "{name}: silhouette {got} px, analytic {area:.1}"
        );
        let c = f.depth[(side / 2) * side + side / 2];
        assert!((c - (d - h)).abs() <= 1e-5, "{name}: centre depth {c}");
        // every covered pixel sees the front face x = h
        for y in 0..side {
            for x in 0..side {
                if let Some(p) = f.point(&cam, x, y) {
                    assert!((p.x - h).abs() < 1e-4, "{name}: ({x}, {y}) sees {p}");
                }
            }
        }
    }
}

#[test]
fn bad_scenes_are_errors() {
    let cube = shapes::box_mesh([-0.1; 3], [0.1; 3]);
    let cam = Camera::trellis(0.0, 0.0, 2.0, 40.0, 16, 16).unwrap();
    let e = render_cpu(
        &cam,
        &[SceneObject {
            mesh: &cube,
            colour: [1.0; 3],
            id: 0,
        }],
    )
    .unwrap_err();
    assert!(e.to_string().contains("id 0"), "{e}");
    assert!(Camera::look_at(Vec3::Z, Vec3::ZERO, Vec3::Z, 40.0, 8, 8).is_err());
    assert!(Camera::trellis(0.0, 0.0, 2.0, 40.0, 0, 8).is_err());
    let bad = Mesh::new(vec![[0.0; 3]], vec![[0, 1, 2]]);
    assert!(render_cpu(
        &cam,
        &[SceneObject {
            mesh: &bad,
            colour: [1.0; 3],
            id: 1
        }]
    )
    .is_err());
}

/// The view frame ([`Camera::view_rotation`]): a point of the view frame projects to the same
/// pixel and depth from every TRELLIS view (what makes the view frame learnable from a picture),
/// the reference view (yaw −90°, pitch 0) is the identity, and image right / depth / image up
/// are X / Y / Z.
#[test]
fn view_frame_points_project_to_the_same_pixel_from_every_view() {
    use contactgen::geometry::Similarity;
    use contactgen::render::camera::{trellis_view, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
    let cam_at = |yaw: f32, pitch: f32| {
        Camera::trellis(yaw, pitch, TRELLIS_RADIUS, TRELLIS_FOV_DEG, 518, 518).unwrap()
    };
    let reference = cam_at(-std::f32::consts::FRAC_PI_2, 0.0);
    let q = reference.view_rotation();
    assert!(q.angle_between(glam::Quat::IDENTITY) < 1e-5, "{q:?}");
    let pts = [
        Vec3::new(0.3, -0.2, 0.1),
        Vec3::new(-0.45, 0.4, -0.35),
        Vec3::new(0.0, 0.0, 0.49),
    ];
    for seed in 0..12u64 {
        let (yaw, pitch) = trellis_view(seed);
        let cam = cam_at(yaw, pitch);
        let to_world = Similarity::rotation(cam.view_rotation()).inverse();
        for p in pts {
            let a = reference.project(p).unwrap();
            let b = cam.project(to_world.apply(p)).unwrap();
            assert!(
                (a - b).abs().max_element() < 1e-3,
                "seed {seed}: {a} vs {b}"
            );
        }
        let (r, u, f) = cam.basis();
        let v = Similarity::rotation(cam.view_rotation());
        assert!((v.apply(r) - Vec3::X).length() < 1e-5);
        assert!((v.apply(f) - Vec3::Y).length() < 1e-5);
        assert!((v.apply(u) - Vec3::Z).length() < 1e-5);
        assert!((v.apply(cam.eye) - Vec3::new(0.0, -TRELLIS_RADIUS, 0.0)).length() < 1e-4);
    }
}
