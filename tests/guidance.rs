//! Contact guidance: each energy's gradient w.r.t. x_t against central finite differences on a
//! tiny random model (CPU reference), GPU against CPU, and the sign contract of method.md §3
//! (guided sampling ends with a lower energy than the unguided reference pass, same seed).

mod common;

use contactgen::backend::Backend;
use contactgen::flow::rng::Rng;
use contactgen::flow::{StepCtx, StepHook};
use contactgen::guidance::energy::{Cached, FeatureGuide, LatentGuide, VoxelGuide};
use contactgen::guidance::sources::neighbourhood_pairs;
use contactgen::guidance::{GuidanceKind, GuidanceParams};
use contactgen::models::random::write_tiny_model_dir;
use contactgen::models::{Decoder, FlowModel};
use contactgen::ops::guidance::{pair_energy, pair_energy_value, PairKind};
use contactgen::ops::CpuBackend;
use contactgen::pipeline::{ModelDir, ReconstructOptions, Reconstructor};
use std::path::PathBuf;

/// Flow at 8³ (32 wide, 2 blocks), decoder 8³ → 32³, TRELLIS class with a 9-token condition.
fn tiny_dir(name: &str) -> PathBuf {
    let d = common::scratch_dir(name);
    write_tiny_model_dir(&d, false, 8, 32, 16, &[16, 8, 8], 7).unwrap();
    d
}

fn cond_host(seed: u64) -> (Vec<f32>, Vec<usize>) {
    (Rng::new(seed).normals(9 * 16), vec![1, 9, 16])
}

#[test]
fn pair_energy_gradients_match_finite_differences() {
    let mut rng = Rng::new(3);
    let (nx, ny, c) = (7, 5, 6);
    let x = rng.normals(nx * c);
    let y = rng.normals(ny * c);
    let pairs = vec![(0u32, 1u32), (3, 0), (3, 4), (6, 2), (1, 1)];
    for kind in [PairKind::InvCos, PairKind::SqDiff] {
        let (j, g) = pair_energy(kind, &x, &y, c, &pairs);
        assert!((j as f64 - pair_energy_value(kind, &x, &y, c, &pairs)).abs() < 1e-6);
        let h = 1e-3f32;
        for i in 0..x.len() {
            let mut xp = x.clone();
            xp[i] += h;
            let mut xm = x.clone();
            xm[i] -= h;
            let fd = (pair_energy_value(kind, &xp, &y, c, &pairs)
                - pair_energy_value(kind, &xm, &y, c, &pairs))
                / (2.0 * h as f64);
            assert!(
                (fd - g[i] as f64).abs() <= 2e-3 * (1.0 + fd.abs()),
                "{kind:?} x[{i}]: fd {fd} vs {}",
                g[i]
            );
        }
    }
}

struct Setup<B: Backend> {
    flow: FlowModel<B>,
    dec: Decoder<B>,
    cond: contactgen::models::flow::PreparedCond<B>,
}

fn setup<B: Backend>(be: &B, dir: &std::path::Path) -> Setup<B> {
    let md = ModelDir::open(dir).unwrap();
    let flow = FlowModel::load(be, &md.flow).unwrap();
    let dec = Decoder::load(be, &md.decoder).unwrap();
    let (c, s) = cond_host(1);
    let cond = flow.prepare_cond(be, &c, &s).unwrap();
    Setup { flow, dec, cond }
}

/// ⟨∇J, u⟩ from the hook against (J(x + h·u) − J(x − h·u)) / 2h.
fn directional_check<B: Backend>(be: &B, s: &Setup<B>, hook: &mut dyn StepHook<B>, what: &str) {
    let shape = [1usize, 8, 8, 8, 8];
    let n = 8 * 512;
    let t = 0.8;
    let x_h = Rng::new(11).normals(n);
    let u_h = Rng::new(12).normals(n);
    let taps = hook.taps();
    let energy_grad = |hook: &mut dyn StepHook<B>, xh: &[f32]| -> (f64, Option<Vec<f32>>) {
        let x = be.upload(&shape, xh).unwrap();
        let out = s
            .flow
            .forward(be, &x, &[(1000.0 * t) as f32], &s.cond, &taps, true)
            .unwrap();
        let ctx = StepCtx {
            k: 0,
            rep: 0,
            t,
            x: &x,
            cond_out: &out,
            cond: &s.cond,
            model: &s.flow,
            sigma_min: 1e-5,
        };
        let g = hook.on_cond(be, &ctx).unwrap().unwrap();
        (
            be.download(&g.energy).unwrap()[0] as f64,
            Some(be.download(&g.grad).unwrap()),
        )
    };
    let (_, g) = energy_grad(hook, &x_h);
    let g = g.unwrap();
    let dot: f64 = g.iter().zip(&u_h).map(|(a, b)| *a as f64 * *b as f64).sum();
    let h = 1e-2f32;
    let xp: Vec<f32> = x_h.iter().zip(&u_h).map(|(a, b)| a + h * b).collect();
    let xm: Vec<f32> = x_h.iter().zip(&u_h).map(|(a, b)| a - h * b).collect();
    let (jp, _) = energy_grad(hook, &xp);
    let (jm, _) = energy_grad(hook, &xm);
    let fd = (jp - jm) / (2.0 * h as f64);
    assert!(dot.abs() > 1e-6, "{what}: gradient is zero");
    assert!(
        (fd - dot).abs() <= 2e-2 * fd.abs().max(dot.abs()),
        "{what}: finite difference {fd} vs ⟨∇J, u⟩ {dot}"
    );
}

fn coarse_pairs() -> Vec<(u32, u32)> {
    let mut p = neighbourhood_pairs([6, 2, 4], [4, 3, 4], 2, 8, 0);
    p.extend(neighbourhood_pairs([1, 6, 1], [2, 5, 3], 2, 8, 0));
    p
}

fn feature_hook<B: Backend>(be: &B, s: &Setup<B>) -> FeatureGuide<B> {
    let blocks = s.flow.feature_blocks().to_vec();
    let x = be
        .upload(&[1, 8, 8, 8, 8], &Rng::new(99).normals(8 * 512))
        .unwrap();
    let out = s
        .flow
        .forward(be, &x, &[800.0], &s.cond, &blocks, false)
        .unwrap();
    let refs: Vec<Cached<B>> = blocks
        .iter()
        .map(|&b| {
            let f = out.block_out[b].as_ref().unwrap();
            Cached::Device(be.reshape(f, &[512, 32]).unwrap())
        })
        .collect();
    FeatureGuide {
        params: GuidanceParams::defaults(GuidanceKind::Feature),
        blocks,
        reference: vec![refs],
        pairs: be.upload_pairs(&coarse_pairs()).unwrap(),
    }
}

fn voxel_hook<'d, B: Backend>(be: &B, s: &'d Setup<B>) -> VoxelGuide<'d, B> {
    let mut pairs = neighbourhood_pairs([20, 9, 15], [14, 12, 15], 4, 32, 0);
    pairs.extend(neighbourhood_pairs([3, 28, 5], [8, 22, 10], 4, 32, 0));
    let refs: Vec<f32> = (0..32 * 32 * 32)
        .map(|i| ((i * 7919) % 13) as f32 / 12.0)
        .collect();
    VoxelGuide {
        params: GuidanceParams::defaults(GuidanceKind::Voxel),
        decoder: &s.dec,
        reference: be.upload(&[32 * 32 * 32, 1], &refs).unwrap(),
        pairs: be.upload_pairs(&pairs).unwrap(),
    }
}

fn latent_hook<B: Backend>(be: &B) -> LatentGuide<B> {
    let mut pairs = neighbourhood_pairs([6, 2, 4], [4, 3, 4], 2, 8, 0);
    pairs.extend(neighbourhood_pairs([1, 6, 1], [2, 5, 3], 2, 8, 512));
    LatentGuide {
        params: GuidanceParams::defaults(GuidanceKind::Latent),
        reference: be
            .upload(&[1024, 8], &Rng::new(5).normals(1024 * 8))
            .unwrap(),
        pairs: be.upload_pairs(&pairs).unwrap(),
    }
}

#[test]
fn cpu_energy_gradients_match_finite_differences() {
    let be = CpuBackend;
    let dir = tiny_dir("guidance_fd");
    let s = setup(&be, &dir);
    directional_check(&be, &s, &mut feature_hook(&be, &s), "J_feat");
    directional_check(&be, &s, &mut voxel_hook(&be, &s), "J_vox");
    directional_check(&be, &s, &mut latent_hook(&be), "J_lat");
}

#[test]
fn gpu_energy_gradients_match_cpu() {
    let cpu = CpuBackend;
    let gpu = contactgen::gpu::GpuBackend::new().unwrap();
    let dir = tiny_dir("guidance_gpu");
    let sc = setup(&cpu, &dir);
    let sg = setup(&gpu, &dir);
    let x_h = Rng::new(11).normals(8 * 512);
    fn grad<B: Backend>(
        be: &B,
        s: &Setup<B>,
        hook: &mut dyn StepHook<B>,
        xh: &[f32],
    ) -> (f32, Vec<f32>) {
        let x = be.upload(&[1, 8, 8, 8, 8], xh).unwrap();
        let out = s
            .flow
            .forward(be, &x, &[800.0], &s.cond, &hook.taps(), true)
            .unwrap();
        let ctx = StepCtx {
            k: 0,
            rep: 0,
            t: 0.8,
            x: &x,
            cond_out: &out,
            cond: &s.cond,
            model: &s.flow,
            sigma_min: 1e-5,
        };
        let g = hook.on_cond(be, &ctx).unwrap().unwrap();
        (
            be.download(&g.energy).unwrap()[0],
            be.download(&g.grad).unwrap(),
        )
    }
    type EnergyGrad = (f32, Vec<f32>);
    let pairs: [(&str, EnergyGrad, EnergyGrad); 3] = [
        (
            "J_feat",
            grad(&cpu, &sc, &mut feature_hook(&cpu, &sc), &x_h),
            grad(&gpu, &sg, &mut feature_hook(&gpu, &sg), &x_h),
        ),
        (
            "J_vox",
            grad(&cpu, &sc, &mut voxel_hook(&cpu, &sc), &x_h),
            grad(&gpu, &sg, &mut voxel_hook(&gpu, &sg), &x_h),
        ),
        (
            "J_lat",
            grad(&cpu, &sc, &mut latent_hook(&cpu), &x_h),
            grad(&gpu, &sg, &mut latent_hook(&gpu), &x_h),
        ),
    ];
    for (name, c, g) in pairs {
        assert!(
            (c.0 - g.0).abs() <= 1e-3 * c.0.abs().max(1e-3),
            "{name}: energy cpu {} gpu {}",
            c.0,
            g.0
        );
        common::assert_close(&format!("{name} gradient gpu vs cpu"), &g.1, &c.1, 5e-3);
    }
}

#[test]
fn guided_sampling_lowers_each_energy() {
    let be = CpuBackend;
    let dir = tiny_dir("guidance_sign");
    let md = ModelDir::open(&dir).unwrap();
    let (c, s) = cond_host(1);
    let contacts = [[0.3f32, -0.2, 0.1], [-0.25, 0.3, -0.3], [0.1, 0.35, 0.3]];
    for kind in [
        GuidanceKind::Feature,
        GuidanceKind::Voxel,
        GuidanceKind::Latent,
    ] {
        // Energies are means over all (contact, offset) pairs, so on a random tiny model the
        // paper's step sizes barely move x; the sign contract is checked with larger steps
        // (and one recurrent repetition for the latent energy, which exercises re-noising).
        let mut gp = GuidanceParams::defaults(kind);
        gp.fine_radius = 4;
        match kind {
            GuidanceKind::Voxel => (gp.lambda, gp.repetitions) = ([300.0; 3], [1; 3]),
            GuidanceKind::Feature => gp.lambda = [30.0; 3],
            GuidanceKind::Latent => (gp.lambda, gp.repetitions) = ([30.0; 3], [1, 2, 1]),
            _ => {}
        }
        let opts = ReconstructOptions {
            guidance: gp,
            seed: 3,
            ..Default::default()
        };
        let r = Reconstructor::from_dir(&be, &md, opts).unwrap();
        let out = r.reconstruct(&c, &s, &contacts).unwrap();
        let (er, eg) = (
            out.final_energy_reference.unwrap(),
            out.final_energy_guided.unwrap(),
        );
        eprintln!("{kind:?}: reference {er}, guided {eg}");
        assert!(
            eg < er,
            "{kind:?}: guided energy {eg} is not below the reference's {er}"
        );
        assert_eq!(out.guided.energies.len(), 12);
    }
}

/// Peak device memory of a feature-guided reconstruction (GPU) at `steps`, with the reference
/// features cached on the host or on the device.
fn guided_peak(md: &ModelDir, steps: usize, on_host: bool) -> u64 {
    let be = contactgen::gpu::GpuBackend::new().unwrap();
    let (c, s) = cond_host(1);
    let mut sp = md.sampler.clone();
    sp.steps = steps;
    let opts = ReconstructOptions {
        sampler: Some(sp),
        features_on_host: Some(on_host),
        seed: 3,
        ..Default::default()
    };
    let r = Reconstructor::from_dir(&be, md, opts).unwrap();
    be.reset_peak_memory();
    r.reconstruct(&c, &s, &[[0.3f32, -0.2, 0.1], [-0.25, 0.3, -0.3]])
        .unwrap();
    be.memory_stats().unwrap().1
}

#[test]
fn host_feature_cache_keeps_peak_memory_independent_of_steps() {
    let dir = tiny_dir("guidance_peak");
    let md = ModelDir::open(&dir).unwrap();
    // one step's cached maps: 2 blocks × 512 tokens × 32 channels × 4 bytes = 128 KiB
    let per_step = 2 * 512 * 32 * 4u64;
    let (h2, h8) = (guided_peak(&md, 2, true), guided_peak(&md, 8, true));
    let (d2, d8) = (guided_peak(&md, 2, false), guided_peak(&md, 8, false));
    eprintln!("peak bytes: host cache {h2} / {h8}, device cache {d2} / {d8}");
    assert!(
        h8 <= h2 + per_step / 2,
        "host cache: peak grew from {h2} (2 steps) to {h8} (8 steps)"
    );
    // the measurement can see the growth: on the device the 6 extra steps' maps stay resident
    assert!(
        d8 >= d2 + 5 * per_step,
        "device cache: peak {d2} (2 steps) → {d8} (8 steps) should grow by ≥ 5 steps' maps"
    );
}

#[test]
fn model_folders_can_carry_their_own_guidance_defaults() {
    use serde_json::json;
    let released = json!({"args": {"models": {}}});
    assert_eq!(
        GuidanceParams::for_model(GuidanceKind::Feature, &released).unwrap(),
        GuidanceParams::defaults(GuidanceKind::Feature)
    );
    let own = json!({"args": {"contact_guidance": {"fine_radius": 5, "coarse_radius": 1,
        "lambda": {"feature": [4.0, 2.0, 1.0]}, "repetitions": {"voxel": [1, 2, 1]}}}});
    let f = GuidanceParams::for_model(GuidanceKind::Feature, &own).unwrap();
    assert_eq!(
        (f.fine_radius, f.coarse_radius, f.lambda),
        (5, 1, [4.0, 2.0, 1.0])
    );
    assert_eq!(f.repetitions, [1; 3]);
    let v = GuidanceParams::for_model(GuidanceKind::Voxel, &own).unwrap();
    assert_eq!(
        v.lambda,
        GuidanceParams::defaults(GuidanceKind::Voxel).lambda
    );
    assert_eq!(v.repetitions, [1, 2, 1]);
    for bad in [
        json!({"contact_guidance": {"fine_radius": -1}}),
        json!({"contact_guidance": {"lambda": {"feature": [1.0, 2.0]}}}),
        json!({"contact_guidance": {"lambda": {"feature": [1.0, "x", 2.0]}}}),
    ] {
        let e = GuidanceParams::for_model(GuidanceKind::Feature, &bad).unwrap_err();
        assert!(e.to_string().contains("contact_guidance"), "{e}");
    }
}
