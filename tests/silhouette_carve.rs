//! Background carving (`contactgen::vision::silhouette`): on view-frame training samples (the
//! picture and the target made together, crop or no crop), no voxel of the target's own
//! voxelisation is carved, a large share of the grid is, and every visible pixel's ray meets the
//! target; capping the logits leaves the target's mesh where it was.

use contactgen::dataset::household::{household_sample, HouseholdConfig};
use contactgen::geometry::rng::Rng;
use contactgen::pipeline::GeneratorFrame;
use contactgen::render::Renderer;
use contactgen::vision::silhouette::{BackgroundPicture, CarveMode, CarveParams};
use std::path::Path;

const RES: usize = 32;

fn sample(seed: u64, crop_prob: f64) -> contactgen::dataset::household::HouseholdSample {
    let cfg = HouseholdConfig {
        frame: GeneratorFrame::View,
        crop_prob,
        res: RES,
        ..Default::default()
    };
    household_sample(&mut Rng::new(seed), &cfg, &[], &Renderer::Cpu).unwrap()
}

#[test]
fn the_targets_own_voxels_are_never_carved_and_the_background_is() {
    let (mut total_carved, mut fitting) = (0, 0);
    for seed in 0..8u64 {
        // even seeds with the visible-part crop, odd ones without
        let s = sample(seed, if seed % 2 == 0 { 1.0 } else { 0.0 });
        assert_eq!(s.input.crop.is_some(), seed % 2 == 0);
        let pic = BackgroundPicture::new(&s.input, CarveParams::default()).unwrap();
        let bg = pic.voxels(RES).unwrap();
        let occupied = s.occupancy.iter().filter(|&&o| o > 0.0).count();
        let wrong = bg
            .carved
            .iter()
            .zip(&s.occupancy)
            .filter(|(&c, &o)| c && o > 0.0)
            .count();
        let carved = bg.count();
        eprintln!(
            "seed {seed} ({}): {carved} of {} voxels carved, {wrong} of {occupied} target voxels among them",
            s.source,
            RES * RES * RES
        );
        assert!(occupied > 0);
        assert_eq!(wrong, 0, "seed {seed}: carved voxels of the target");
        assert!(carved > 0, "seed {seed}: nothing carved");
        total_carved += carved;
        // every visible pixel's ray meets the target
        let before: Vec<f32> = s.occupancy.iter().map(|&o| 2.0 * o - 1.0).collect();
        let (rays, empty) = pic.visible_rays_missed(&before, 2).unwrap();
        eprintln!("  {empty} of {rays} visible rays miss the target");
        assert!(rays > 100);
        // where the object leaves the cube the target is clipped and rays through the clipped
        // part find nothing: only fitting samples must cover every visible ray
        let sim = s.similarity;
        let (lo, hi) = s.mesh.map_vertices(|p| sim.apply(p)).bounds().unwrap();
        if lo.min_element() >= -0.5 && hi.max_element() <= 0.5 {
            fitting += 1;
            assert!(
                (empty as f64) < 0.02 * rays as f64,
                "seed {seed}: {empty} of {rays} visible rays miss the target"
            );
        }
        // capping changes no occupied voxel of the target
        let mut capped = before.clone();
        assert!(bg.apply(&mut capped).unwrap().iter().all(|&r| !r));
        assert!(capped
            .iter()
            .zip(&before)
            .all(|(a, b)| (a > &0.0) == (b > &0.0)));
        // a full grid loses exactly the carved voxels
        let mut full = vec![1.0f32; RES * RES * RES];
        assert_eq!(bg.apply(&mut full).unwrap(), bg.carved);
        assert!(full.iter().zip(&bg.carved).all(|(&l, &c)| if c {
            l == -CarveParams::default().logit
        } else {
            l == 1.0
        }));
    }
    assert!(fitting >= 3, "only {fitting} of 8 samples fit the cube");
    // the background is a large share of the grid (the first eight draws: about a third)
    assert!(
        total_carved > 8 * RES * RES * RES / 5,
        "{total_carved} voxels carved over 8 samples"
    );
}

#[test]
fn a_grid_of_another_size_is_refused() {
    let s = sample(1, 1.0);
    let pic = BackgroundPicture::new(&s.input, CarveParams::default()).unwrap();
    let bg = pic.voxels(16).unwrap();
    let err = bg.apply(&mut [0.0; 32 * 32 * 32]).unwrap_err().to_string();
    assert!(err.contains("16³"), "{err}");
    let bad = CarveParams {
        margin: 1,
        logit: f32::NAN,
    };
    let err = BackgroundPicture::new(&s.input, bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("logit cap"), "{err}");
}

#[test]
fn carving_settings_parse_and_need_the_view_frame() {
    let p = CarveParams::from_json(&serde_json::json!({"margin": 2})).unwrap();
    assert_eq!((p.margin, p.logit), (2, CarveParams::default().logit));
    for bad in [
        serde_json::json!({"margin": -1}),
        serde_json::json!({"logit": "x"}),
        serde_json::json!({"radius": 1}),
        serde_json::json!(true),
    ] {
        assert!(CarveParams::from_json(&bad).is_err(), "{bad} accepted");
    }
    let pj = Path::new("m/pipeline.json");
    let folder = Some(p);
    assert_eq!(CarveMode::Auto.resolve(folder, true, pj).unwrap(), folder);
    assert_eq!(CarveMode::Auto.resolve(None, true, pj).unwrap(), None);
    assert_eq!(CarveMode::Off.resolve(folder, true, pj).unwrap(), None);
    assert_eq!(
        CarveMode::On.resolve(None, true, pj).unwrap(),
        Some(CarveParams::default())
    );
    let err = CarveMode::On
        .resolve(None, false, pj)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("object frame") && err.contains("m/pipeline.json"),
        "{err}"
    );
    assert!(CarveMode::parse("maybe").is_err());
}
