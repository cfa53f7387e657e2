//! How much of the patch-geometry head's targets (`contactgen::train::aux_head`) a flow run's
//! image encoder explains (issue 15): on N household samples in the view frame (training scans
//! and procedural shapes, as training draws them) the head's loss, split into its coverage and
//! depth terms, of
//! - `constant`: each patch's mean target over the N samples (the best picture-blind guess,
//!   fitted on the samples it is scored on);
//! - `visible`: coverage 1 where the patch shows any of the object (visibility ratio > 0), else
//!   as `constant`, depths as `constant` (what the visibility mask alone gives);
//! - `head`: the run's EMA image encoder and head (a state with `"aux_head"`; its per-patch bias
//!   too, where it has one).
//!
//! `cargo run --release --example aux_stats -- STATE_DIR SCANS_DIR [N=32] [SEED=1]`

use contactgen::backend::Backend;
use contactgen::dataset::household::{HouseholdConfig, HouseholdDataset, ScanLibrary};
use contactgen::models::dinov2::Dinov2;
use contactgen::ops::CpuBackend;
use contactgen::pipeline::GeneratorFrame;
use contactgen::train::aux_head::{patch_targets, AuxHead, AUX_OUT};
use contactgen::train::optim::TrainState;
use contactgen::train::run::{Kind, TrainConfig};
use std::path::Path;

/// (coverage term, depth term) of the head's loss for predictions `pred` [P, 3].
fn terms(pred: &[f32], y: &[f32]) -> (f64, f64) {
    let p = y.len() / AUX_OUT;
    let cover: f64 = (0..p).map(|i| y[i * AUX_OUT] as f64).sum();
    let (mut lc, mut ld) = (0.0, 0.0);
    for i in 0..p {
        let e = |k: usize| (pred[i * AUX_OUT + k] - y[i * AUX_OUT + k]) as f64;
        lc += e(0) * e(0) / p as f64;
        ld += y[i * AUX_OUT] as f64 * (e(1) * e(1) + e(2) * e(2)) / cover.max(1.0);
    }
    (lc, ld)
}

fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let state_dir = Path::new(&a[0]);
    let scans = ScanLibrary::open(Path::new(&a[1])).expect("scans").train;
    let n: usize = a.get(2).map_or(32, |s| s.parse().unwrap());
    let seed: u64 = a.get(3).map_or(1, |s| s.parse().unwrap());
    let state = TrainState::load(&state_dir.join("train_state")).expect("train state");
    let cfg = TrainConfig::from_json(Kind::Flow, &state.config, &state_dir.join("cfg.json"))
        .expect("the state's config");
    let ie = cfg.image_encoder.clone().expect("image_encoder");
    let ema = state.ema_store();
    let be = CpuBackend;
    let dino = Dinov2::load(&be, &ema.dinov2("image_encoder", &ie).unwrap()).unwrap();
    let head = AuxHead::from_store(&ema).ok();
    let ds = HouseholdDataset {
        cfg: HouseholdConfig {
            frame: GeneratorFrame::View,
            ..Default::default()
        },
        scans,
        occupancy_only: false,
    };
    let mut rng = contactgen::flow::rng::Rng::new(seed);
    let (g, c, p0) = (ie.grid(), ie.embed_dim, 1 + ie.num_register_tokens);
    let mut items = Vec::new();
    for _ in 0..n.div_ceil(4) {
        let b = ds.draw_batch(&mut rng, 4).expect("batch");
        let (r, s) = (b.resolution, b.image_size);
        for i in 0..b.batch {
            let y = patch_targets(&b.occupancy[i * r * r * r..(i + 1) * r * r * r], r, g).unwrap();
            let img = &b.images[i * 3 * s * s..(i + 1) * 3 * s * s];
            let tok = be.download(&dino.condition(&be, img, s).unwrap()).unwrap();
            let np = g * g;
            items.push((
                y,
                tok[p0 * c..(p0 + np) * c].to_vec(),
                b.vis_ratio[i * np..(i + 1) * np].to_vec(),
            ));
        }
    }
    let np = g * g;
    let mut mean = vec![0f32; np * AUX_OUT];
    for (y, ..) in &items {
        mean.iter_mut()
            .zip(y)
            .for_each(|(m, v)| *m += v / items.len() as f32);
    }
    let mut sums = [[0f64; 2]; 3];
    for (y, tok, vis) in &items {
        let (lc, ld) = terms(&mean, y);
        sums[0][0] += lc;
        sums[0][1] += ld;
        let mut pv = mean.clone();
        for t in 0..np {
            if vis[t] > 0.0 {
                pv[t * AUX_OUT] = 1.0;
            }
        }
        let (lc, ld) = terms(&pv, y);
        sums[1][0] += lc;
        sums[1][1] += ld;
        if let Some(h) = &head {
            let mut ph = vec![0f32; np * AUX_OUT];
            for t in 0..np {
                for k in 0..AUX_OUT {
                    ph[t * AUX_OUT + k] = h.bias[k]
                        + h.patch_bias.as_ref().map_or(0.0, |d| d[t * AUX_OUT + k])
                        + (0..c)
                            .map(|j| h.weight[k * c + j] * tok[t * c + j])
                            .sum::<f32>();
                }
            }
            let (lc, ld) = terms(&ph, y);
            sums[2][0] += lc;
            sums[2][1] += ld;
        }
    }
    // alignment of the targets with the picture: mean coverage where the patch is mostly visible
    let (mut cv, mut nv, mut cb, mut nb) = (0f64, 0usize, 0f64, 0usize);
    for (y, _, vis) in &items {
        for t in 0..np {
            if vis[t] > 0.5 {
                cv += y[t * AUX_OUT] as f64;
                nv += 1;
            } else if vis[t] == 0.0 {
                cb += y[t * AUX_OUT] as f64;
                nb += 1;
            }
        }
    }
    println!(
        "mean coverage: {:.3} over {nv} patches with visibility > 0.5, {:.3} over {nb} with none",
        cv / nv.max(1) as f64,
        cb / nb.max(1) as f64
    );
    // the best linear readout of coverage from these tokens (least squares, fitted on the
    // samples it is scored on): what a trained head could reach on this encoder
    let d = c + 1;
    let (mut ata, mut aty) = (vec![0f64; d * d], vec![0f64; d]);
    for (y, tok, _) in &items {
        for t in 0..np {
            let row: Vec<f64> = (0..d)
                .map(|j| if j < c { tok[t * c + j] as f64 } else { 1.0 })
                .collect();
            for i in 0..d {
                aty[i] += row[i] * y[t * AUX_OUT] as f64;
                for j in 0..d {
                    ata[i * d + j] += row[i] * row[j];
                }
            }
        }
    }
    for i in 0..d {
        ata[i * d + i] += 1e-6;
    }
    // Gaussian elimination (symmetric positive definite)
    for k in 0..d {
        let piv = ata[k * d + k];
        for i in k + 1..d {
            let f = ata[i * d + k] / piv;
            for j in k..d {
                ata[i * d + j] -= f * ata[k * d + j];
            }
            aty[i] -= f * aty[k];
        }
    }
    let mut wls = vec![0f64; d];
    for k in (0..d).rev() {
        let s: f64 = (k + 1..d).map(|j| ata[k * d + j] * wls[j]).sum();
        wls[k] = (aty[k] - s) / ata[k * d + k];
    }
    let mut lls = 0f64;
    for (y, tok, _) in &items {
        for t in 0..np {
            let pred = wls[c] + (0..c).map(|j| wls[j] * tok[t * c + j] as f64).sum::<f64>();
            let e = pred - y[t * AUX_OUT] as f64;
            lls += e * e / np as f64;
        }
    }
    println!(
        "least-squares coverage readout: {:.4}",
        lls / items.len() as f64
    );
    let m = items.len() as f64;
    println!("{} samples, state step {}", items.len(), state.step);
    for (name, s) in ["constant", "visible", "head"].iter().zip(sums) {
        if *name == "head" && head.is_none() {
            continue;
        }
        println!(
            "{name:9} coverage {:.4} depth {:.4} total {:.4}",
            s[0] / m,
            s[1] / m,
            (s[0] + s[1]) / m
        );
    }
}
