//! Statistics of the VAE's posterior means over household training samples (issue 15): per
//! latent channel the mean and standard deviation, and the overall second moment, which a flow
//! trained against unit-variance noise assumes to be about 1.
//!
//! `cargo run --release --example latent_stats -- VAE_CKPTS_DIR SCANS_DIR [N=64] [SEED=0]`
//! (the folder holding `ss_enc.json` / `ss_enc.safetensors`).

use contactgen::backend::Backend;
use contactgen::dataset::household::{HouseholdConfig, HouseholdDataset, ScanLibrary};
use contactgen::models::vae::Encoder;
use contactgen::ops::CpuBackend;
use contactgen::pipeline::GeneratorFrame;
use contactgen::weights::Checkpoint;
use contactgen::TensorInfo;
use std::path::Path;

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let ck = Checkpoint::open(&Path::new(&a[0]).join("ss_enc")).expect("ss_enc");
    let scans = ScanLibrary::open(Path::new(&a[1])).expect("scans").train;
    let n: usize = a.get(2).map_or(64, |s| s.parse().unwrap());
    let seed: u64 = a.get(3).map_or(0, |s| s.parse().unwrap());
    let ds = HouseholdDataset {
        cfg: HouseholdConfig {
            frame: GeneratorFrame::View,
            ..Default::default()
        },
        scans,
        occupancy_only: true,
    };
    let be = CpuBackend;
    let enc = Encoder::load(&be, &ck).expect("encoder");
    let mut rng = contactgen::flow::rng::Rng::new(seed);
    let (mut s1, mut s2, mut cnt) = (vec![0f64; 64], vec![0f64; 64], 0usize);
    let mut ch = 0;
    for _ in 0..n.div_ceil(8) {
        let b = ds.draw_batch(&mut rng, 8).expect("batch");
        let r = b.resolution;
        let x = be.upload(&[8, 1, r, r, r], &b.occupancy).unwrap();
        let (mean, _) = enc.forward(&be, &x).unwrap();
        let sh = mean.shape().to_vec();
        ch = sh[1];
        let per = sh[2] * sh[3] * sh[4];
        let m = be.download(&mean).unwrap();
        for (i, v) in m.iter().enumerate() {
            let c = (i / per) % ch;
            s1[c] += *v as f64;
            s2[c] += (*v as f64) * (*v as f64);
        }
        cnt += 8 * per * ch;
    }
    let per_ch = cnt as f64 / ch as f64;
    let mut tot2 = 0.0;
    for c in 0..ch {
        let m = s1[c] / per_ch;
        let sd = (s2[c] / per_ch - m * m).sqrt();
        tot2 += s2[c];
        println!("channel {c}: mean {m:+.3} std {sd:.3}");
    }
    println!(
        "second moment over all: {:.3} ({cnt} values)",
        tot2 / cnt as f64
    );
}
