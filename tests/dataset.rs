//! Procedural training samples: deterministic by seed, occupancy consistent with the shape, the
//! occluder hides part of the object and shows up in the Amodal3R ratios, the image is black
//! where the occluder is.

use contactgen::dataset::{draw, DataConfig};
use contactgen::render::Renderer;

#[test]
fn samples_are_deterministic_and_consistent() {
    let cfg = DataConfig::default();
    let t0 = std::time::Instant::now();
    let a = draw(3, 11, &cfg, &Renderer::Cpu).unwrap();
    eprintln!("3 samples in {:.2} s", t0.elapsed().as_secs_f64());
    let b = draw(3, 11, &cfg, &Renderer::Cpu).unwrap();
    for (s, t) in a.iter().zip(&b) {
        assert_eq!(s.occupancy, t.occupancy);
        assert_eq!(s.input.image.data, t.input.image.data);
        assert_eq!(s.input.vis_ratio, t.input.vis_ratio);
    }
    for s in &a {
        let r = cfg.res;
        assert_eq!(s.occupancy.len(), r * r * r);
        let filled = s.occupancy.iter().filter(|&&v| v == 1.0).count();
        assert!(filled > 20, "{:?}: only {filled} surface voxels", s.kind);
        assert!(s.occupancy.iter().all(|&v| v == 0.0 || v == 1.0));
        assert_eq!((s.input.image.width, s.input.image.height), (518, 518));
        assert_eq!(s.input.vis_ratio.len(), 1369);
        let vis = s.input.vis_ratio.iter().filter(|&&v| v > 0.0).count();
        let occ = s.input.occ_ratio.iter().filter(|&&v| v > 0.0).count();
        assert!(
            vis > 0 && occ > 0,
            "{:?}: visible patches {vis}, occluded {occ}",
            s.kind
        );
        // every patch fully inside the occluder is black in the image
        for (p, &o) in s.input.occ_ratio.iter().enumerate() {
            if o == 1.0 {
                let (py, px) = (p / 37, p % 37);
                let (y, x) = (py * 14 + 7, px * 14 + 7);
                let i = (y * 518 + x) * 3;
                assert_eq!(
                    &s.input.image.data[i..i + 3],
                    &[0, 0, 0],
                    "patch {p} occluded but not black"
                );
            }
        }
    }
    let c = draw(3, 12, &cfg, &Renderer::Cpu).unwrap();
    assert_ne!(
        a[0].occupancy, c[0].occupancy,
        "another seed must give another sample"
    );
}
