//! Writes household training samples (issue 15) for eyeballing, as one montage:
//!
//! `cargo run --release --example household_gallery -- OUT.png [N=8] [SEED=0] [SCANS_DIR] [view]`
//!
//! One row per sample: the preprocessed 518² model input (visible-part crop or not, occluder and
//! background black), then the target occupancy (`similarity(mesh)`'s surface voxels) projected
//! along x, y and z (dark = occupied somewhere along the ray), each scaled to 259². Prints per
//! sample its source, crop scale and occupied voxel count.

use contactgen::dataset::household::{household_sample, HouseholdConfig, ScanLibrary};
use contactgen::geometry::rng::Rng;
use contactgen::render::Renderer;
use contactgen::vision::image_io::{save_png, Image8};
use std::path::PathBuf;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(args.first().expect("usage: OUT.png [N] [SEED] [SCANS_DIR]"));
    let n: usize = args.get(1).map_or(8, |s| s.parse().expect("N"));
    let seed: u64 = args.get(2).map_or(0, |s| s.parse().expect("SEED"));
    let scans = match args.get(3) {
        Some(d) => {
            ScanLibrary::open(std::path::Path::new(d))
                .expect("scans")
                .train
        }
        None => Vec::new(),
    };
    // FRAME (5th argument): "view" for the camera's view frame (the default model's), else the
    // unit frame
    let cfg = HouseholdConfig {
        frame: match args.get(4).map(String::as_str) {
            Some("view") => contactgen::pipeline::GeneratorFrame::View,
            _ => contactgen::pipeline::GeneratorFrame::Object,
        },
        ..HouseholdConfig::default()
    };
    let (t, r) = (259usize, cfg.res);
    let mut img = Image8::filled(4 * t, n * t, 3, 255);
    let mut rng = Rng::new(seed);
    for row in 0..n {
        let s = household_sample(&mut rng, &cfg, &scans, &Renderer::Cpu).expect("sample");
        let occupied = s.occupancy.iter().filter(|&&o| o > 0.0).count();
        println!(
            "{row}: {} crop scale {:.3} occupied {occupied}",
            s.source, s.similarity.scale
        );
        for y in 0..t {
            for x in 0..t {
                let src = &s.input.image;
                let i = ((y * 2) * src.width + x * 2) * 3;
                let o = ((row * t + y) * 4 * t + x) * 3;
                img.data[o..o + 3].copy_from_slice(&src.data[i..i + 3]);
                // projections: (a, b) image axes → voxel axes
                for p in 0..3 {
                    let (u, v) = (x * r / t, r - 1 - y * r / t);
                    let hit = (0..r).any(|w| {
                        let (i, j, k) = match p {
                            0 => (w, u, v),
                            1 => (u, w, v),
                            _ => (u, r - 1 - v, w),
                        };
                        s.occupancy[(i * r + j) * r + k] > 0.0
                    });
                    let o = ((row * t + y) * 4 * t + (p + 1) * t + x) * 3;
                    let c = if hit { 40 } else { 235 };
                    img.data[o..o + 3].fill(c);
                }
            }
        }
    }
    save_png(&img, &out).expect("png");
}
