//! Household training data (issue 15): the crop frame agrees with `bench synthetic`'s back-mapping
//! (the GT's own voxelisation in the generator frame maps back onto the GT within voxel error),
//! draws are deterministic by seed, the split holds scans out, mirroring keeps meshes outward.

mod common;

use contactgen::dataset::household::{
    household_sample, mirror_x, HouseholdConfig, HouseholdDataset, Scan, ScanLibrary, VAL_EVERY,
};
use contactgen::geometry::mc::marching_cubes;
use contactgen::geometry::metrics::evaluate;
use contactgen::geometry::rng::Rng;
use contactgen::geometry::Similarity;
use contactgen::pipeline::GeneratorFrame;
use contactgen::render::camera::{trellis_view, TRELLIS_FOV_DEG, TRELLIS_RADIUS};
use contactgen::render::{Camera, Renderer, SceneObject};
use contactgen::shapes::{occupancy, random_object, surface_occupancy, ShapeKind, ShapeParams};
use contactgen::synthetic::scene::{input_image, visible_crop_similarity, Occluder};
use contactgen::vision::amodal::{preprocess, AmodalParams};
use contactgen::vision::crop::CropParams;
use std::path::Path;

const RES: usize = 32;

/// The synthetic protocol's visible condition on `gt` (TRELLIS view of `seed`, right-half
/// occluder, visible-part crop): the camera and the crop's similarity, through the same
/// functions as `bench synthetic`.
fn protocol_similarity(gt: &contactgen::geometry::Mesh, seed: u64) -> (Camera, Similarity) {
    let (yaw, pitch) = trellis_view(seed);
    let cam = Camera::trellis(yaw, pitch, TRELLIS_RADIUS, TRELLIS_FOV_DEG, 518, 518).unwrap();
    let frame = Renderer::Cpu
        .render(
            &cam,
            &[SceneObject {
                mesh: gt,
                colour: [0.7, 0.2, 0.2],
                id: 1,
            }],
        )
        .unwrap();
    let occ = Occluder::RightHalf.mask(518, 518);
    let (rgb, gray, visible) = input_image(&frame, &occ, 1);
    assert!(visible > 0);
    let input = preprocess(
        &rgb,
        &gray,
        &AmodalParams {
            kernel_size: 3,
            occluder_fill: None,
        },
        Some(&CropParams::default()),
    )
    .unwrap();
    let s = visible_crop_similarity(&cam, input.crop.as_ref().expect("a crop was applied"));
    (cam, s)
}

#[test]
fn gt_voxelised_in_the_crop_frame_maps_back_onto_the_gt() {
    // a perfect prediction in the generator frame is S(GT)'s voxelisation; bench synthetic maps
    // the marching-cubes mesh back with S⁻¹ and must land on the GT within voxel error
    let params = ShapeParams {
        kinds: vec![ShapeKind::Cylinder, ShapeKind::Bottle, ShapeKind::Box],
        ..Default::default()
    };
    let mut rng = Rng::new(3);
    for seed in 0..6u64 {
        let gt = random_object(&mut rng, &params).unwrap().mesh;
        let (cam, crop) = protocol_similarity(&gt, seed);
        // even seeds: the object frame (released models), odd: the view frame (the default)
        let frame = if seed % 2 == 0 {
            GeneratorFrame::Object
        } else {
            GeneratorFrame::View
        };
        let s = frame.similarity(&cam, crop);
        if frame == GeneratorFrame::Object {
            assert_eq!(s, crop);
        } else {
            assert!((s.rotation.angle_between(cam.view_rotation())) < 1e-5);
            assert_eq!(s.scale, crop.scale);
        }
        assert!(s.scale > 0.5 && s.scale < 4.0, "crop scale {}", s.scale);
        let occ = surface_occupancy(&gt.map_vertices(|p| s.apply(p)), RES).unwrap();
        let logits: Vec<f32> = occ.iter().map(|&o| 2.0 * o - 1.0).collect();
        let inv = s.inverse();
        let pred = marching_cubes(&logits, RES, 0.0)
            .unwrap()
            .map_vertices(|p| inv.apply(p));
        let m = evaluate(&pred, &gt, 20_000, 0).unwrap();
        // one voxel of the generator's grid, in the GT frame
        let voxel = 1.0 / (RES as f64 * s.scale as f64);
        eprintln!(
            "seed {seed} ({} frame): crop scale {:.3}, CD-L1 {:.4} (voxel {voxel:.4}), F@0.05 {:.3}",
            frame.name(), s.scale, m.cd_l1, m.f_005
        );
        // where S(GT) leaves the cube the clipped part is missing: only check fitting crops
        let (lo, hi) = gt.map_vertices(|p| s.apply(p)).bounds().unwrap();
        if lo.min_element() >= -0.5 && hi.max_element() <= 0.5 {
            assert!(m.cd_l1 < voxel, "CD-L1 {} ≥ one voxel {voxel}", m.cd_l1);
        } else {
            assert!(m.cd_l1 < 0.1, "CD-L1 {} of a clipped crop", m.cd_l1);
        }
    }
}

#[test]
fn household_samples_are_deterministic_and_in_the_crop_frame() {
    let cfg = HouseholdConfig {
        crop_prob: 0.5,
        ..Default::default()
    };
    let draw = |seed| household_sample(&mut Rng::new(seed), &cfg, &[], &Renderer::Cpu).unwrap();
    let mut cropped = 0;
    for seed in 0..4u64 {
        let a = draw(seed);
        let b = draw(seed);
        assert_eq!(a.occupancy, b.occupancy);
        assert_eq!(a.input.image.data, b.input.image.data);
        assert_eq!(a.occupancy.len(), RES * RES * RES);
        assert_eq!(a.input.vis_ratio.len(), 1369);
        // the target is the (solid, by default) occupancy of S(mesh), not of the mesh
        let want = occupancy(&a.mesh.map_vertices(|p| a.similarity.apply(p)), RES).unwrap();
        assert_eq!(a.occupancy, want);
        let surf = household_sample(
            &mut Rng::new(seed),
            &HouseholdConfig {
                surface: true,
                ..cfg.clone()
            },
            &[],
            &Renderer::Cpu,
        )
        .unwrap();
        let want =
            surface_occupancy(&surf.mesh.map_vertices(|p| surf.similarity.apply(p)), RES).unwrap();
        assert_eq!(surf.occupancy, want);
        // the view frame: the same draw (image, crop), the target turned by the camera's view
        // rotation after the crop's similarity
        let view = household_sample(
            &mut Rng::new(seed),
            &HouseholdConfig {
                frame: GeneratorFrame::View,
                ..cfg.clone()
            },
            &[],
            &Renderer::Cpu,
        )
        .unwrap();
        assert_eq!(view.input.image.data, a.input.image.data);
        assert_eq!(view.similarity.scale, a.similarity.scale);
        let turned = a.similarity.translation.length() - view.similarity.translation.length();
        assert!(turned.abs() < 1e-5, "a rotation keeps |t|");
        assert!(view.similarity.rotation.angle_between(glam::Quat::IDENTITY) > 1e-3);
        let want = occupancy(&view.mesh.map_vertices(|p| view.similarity.apply(p)), RES).unwrap();
        assert_eq!(view.occupancy, want);
        assert_ne!(view.occupancy, a.occupancy);
        match &a.input.crop {
            Some(_) => {
                cropped += 1;
                assert!(
                    (a.similarity.scale - 1.0).abs() > 1e-4
                        || a.similarity.translation.length() > 1e-4
                );
            }
            None => assert_eq!(a.similarity, Similarity::IDENTITY),
        }
        let (lo, hi) = a.mesh.bounds().unwrap();
        let side = (hi - lo).max_element();
        assert!((0.79..=1.001).contains(&side), "longest side {side}");
    }
    assert!(
        cropped > 0 && cropped < 4,
        "{cropped} of 4 cropped at crop_prob 0.5"
    );
}

#[test]
fn mirroring_keeps_the_mesh_closed_and_outward() {
    let mut rng = Rng::new(5);
    let m = random_object(&mut rng, &ShapeParams::default())
        .unwrap()
        .mesh;
    let r = mirror_x(&m);
    assert!(r.is_closed());
    assert!(
        (r.signed_volume() - m.signed_volume()).abs() < 1e-6 * m.signed_volume().abs().max(1.0)
    );
    assert!(r.signed_volume() > 0.0);
}

#[test]
fn the_scan_library_holds_scans_out_and_batches_use_them() {
    // ../shared (or $CONTACTGEN_SHARED) must be there: the test fails rather than skips
    let dir = common::shared_dir().join("data/train-meshes");
    let lib = ScanLibrary::open(&dir).unwrap();
    let n = lib.train.len() + lib.val.len();
    assert_eq!(
        lib.val.len(),
        (n + VAL_EVERY - 1 - contactgen::dataset::household::VAL_OFFSET) / VAL_EVERY
    );
    for v in &lib.val {
        assert!(lib.train.iter().all(|t| t.id != v.id));
    }
    // inward-stored scans are turned outward (the solid occupancy is a winding number)
    for s in lib.train.iter().chain(&lib.val) {
        assert!(s.mesh.signed_volume() > 0.0, "{} is inward-facing", s.id);
    }
    let scans: Vec<Scan> = lib.train.into_iter().take(4).collect();
    let ds = HouseholdDataset {
        cfg: HouseholdConfig {
            scan_prob: 1.0,
            ..Default::default()
        },
        scans: scans.clone(),
        occupancy_only: false,
    };
    let b = ds
        .draw_batch(&mut contactgen::flow::rng::Rng::new(1), 2)
        .unwrap();
    assert_eq!(b.occupancy.len(), 2 * RES * RES * RES);
    assert_eq!(b.images.len(), 2 * 3 * 518 * 518);
    assert_eq!(b.vis_ratio.len(), 2 * 1369);
    let again = ds
        .draw_batch(&mut contactgen::flow::rng::Rng::new(1), 2)
        .unwrap();
    assert_eq!(b, again);
}

#[test]
fn a_missing_scan_folder_is_an_error_naming_it() {
    let e = ScanLibrary::open(Path::new("/nonexistent/scans"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/scans/manifest.json"), "{e}");
}

/// The view frame puts every target voxel where the image shows it: a view-frame sample's
/// occupied voxels, projected by the view frame's reference camera (TRELLIS camera at yaw −90°,
/// pitch 0, radius 2, fov 40°, the identity view rotation) onto the 37 × 37 patch grid, cover
/// the patches the visibility ratios call mostly visible, and at least 90 % of what they cover is
/// visible or occluded, not background.
#[test]
fn view_frame_targets_project_onto_the_visible_patches() {
    let cfg = HouseholdConfig {
        frame: GeneratorFrame::View,
        ..Default::default()
    };
    let cam = Camera::trellis(
        -std::f32::consts::FRAC_PI_2,
        0.0,
        TRELLIS_RADIUS,
        TRELLIS_FOV_DEG,
        518,
        518,
    )
    .unwrap();
    for seed in 0..6u64 {
        let s = household_sample(&mut Rng::new(seed), &cfg, &[], &Renderer::Cpu).unwrap();
        let mut hit = vec![false; 1369];
        for i in 0..RES {
            for j in 0..RES {
                for k in 0..RES {
                    if s.occupancy[(i * RES + j) * RES + k] <= 0.0 {
                        continue;
                    }
                    // the voxel's 8 corners: the patches its footprint touches
                    for c in 0..8 {
                        let at =
                            |n: usize, bit: usize| (n + (c >> bit & 1)) as f32 / RES as f32 - 0.5;
                        let p = glam::Vec3::new(at(i, 0), at(j, 1), at(k, 2));
                        if let Some(px) = cam.project(p) {
                            let (u, v) = (px.x / 14.0, px.y / 14.0);
                            if (0.0..37.0).contains(&u) && (0.0..37.0).contains(&v) {
                                hit[v as usize * 37 + u as usize] = true;
                            }
                        }
                    }
                }
            }
        }
        let vis: Vec<usize> = (0..1369).filter(|&t| s.input.vis_ratio[t] > 0.5).collect();
        let covered = vis.iter().filter(|&&t| hit[t]).count();
        let object = (0..1369)
            .filter(|&t| hit[t] && s.input.vis_ratio[t] + s.input.occ_ratio[t] > 0.0)
            .count();
        let n_hit = hit.iter().filter(|&&h| h).count();
        assert!(
            covered as f64 >= 0.95 * vis.len() as f64,
            "seed {seed} ({}): {covered} of {} visible patches under the target",
            s.source,
            vis.len()
        );
        // (the occlusion ratio counts the occluder's whole area, so this only bounds the
        // background: 96–98 % on the first six seeds)
        assert!(
            object as f64 >= 0.9 * n_hit as f64,
            "seed {seed} ({}): only {object} of the {n_hit} patches under the target show the object",
            s.source
        );
    }
}

/// `"data_occluder_fill"`: the same draw, with the occluded pixels of the network's picture
/// painted the colour instead of black. Target, masks and ratios are unchanged; every fully
/// occluded patch is the colour in the filled picture and black in the plain one.
#[test]
fn occluder_fill_changes_only_the_occluded_pixels_of_the_picture() {
    let grey = [128u8, 128, 128];
    let plain = HouseholdConfig::default();
    let filled = HouseholdConfig {
        occluder_fill: Some(grey),
        ..plain.clone()
    };
    let mut full_patches = 0;
    for seed in 0..3u64 {
        let a = household_sample(&mut Rng::new(seed), &plain, &[], &Renderer::Cpu).unwrap();
        let b = household_sample(&mut Rng::new(seed), &filled, &[], &Renderer::Cpu).unwrap();
        assert_eq!(a.occupancy, b.occupancy);
        assert_eq!(a.input.vis_ratio, b.input.vis_ratio);
        assert_eq!(a.input.occ_ratio, b.input.occ_ratio);
        let (ia, ib) = (&a.input.image, &b.input.image);
        for (p, &r) in b.input.occ_ratio.iter().enumerate() {
            if r < 1.0 {
                continue;
            }
            full_patches += 1;
            // the patch's centre pixel in the 518² picture
            let (y, x) = ((p / 37) * 14 + 7, (p % 37) * 14 + 7);
            let i = (y * ia.width + x) * 3;
            assert_eq!(&ia.data[i..i + 3], &[0, 0, 0], "seed {seed} patch {p}");
            assert_eq!(&ib.data[i..i + 3], &grey, "seed {seed} patch {p}");
        }
    }
    assert!(full_patches > 0, "no fully occluded patch in the draws");
}
