//! Sampler parity with upstream `FlowEulerGuidanceIntervalSampler` (`tiny_sampler_io`: tiny_flow,
//! 12 steps, CFG 7.5 on [0.5, 1], rescale 3, σ_min 1e-5, given noise): every `x_step.k`,
//! `pred_x0.k` and `x0` within normalised error 5e-4 (CPU) / 2e-3 (GPU), the same warped times,
//! model times and CFG steps (step 9 sits exactly on t = 0.5 and is guided: inclusive interval).

mod common;

use common::{assert_close, fixture};
use contactgen::flow::rng::Rng;
use contactgen::flow::{sample, NoHook, SamplerParams};
use contactgen::models::FlowModel;
use contactgen::ops::CpuBackend;
use contactgen::weights::safetensors::SafeTensors;
use contactgen::weights::Checkpoint;
use contactgen::Backend;

fn run<B: Backend>(be: &B, tol: f32) {
    let io = SafeTensors::open(&fixture("tiny_sampler_io.safetensors")).unwrap();
    let ck = Checkpoint::open(&fixture("tiny_flow")).unwrap();
    let model = FlowModel::load(be, &ck).unwrap();
    let p = SamplerParams::amodal3r();
    // schedule and CFG steps
    let t_seq = io.to_f64("t_seq").unwrap();
    let ours = p.schedule();
    assert_eq!(t_seq.len(), ours.len());
    for (a, b) in ours.iter().zip(&t_seq) {
        assert!((a - b).abs() <= 1e-15, "t {a} vs upstream {b}");
    }
    let cfg_up = io.raw("cfg_applied").unwrap().2.to_vec();
    let cfg_ours: Vec<u8> = ours[..12].iter().map(|&t| p.cfg_applies(t) as u8).collect();
    assert_eq!(cfg_ours, cfg_up, "CFG steps");
    assert_eq!(cfg_up[9], 1, "step 9 (t = 0.5) is guided");
    let model_t = io.tensor("model_t").unwrap().to_f32();
    // sampling
    let noise_v = io.tensor("noise").unwrap();
    let noise = be.upload(noise_v.shape, &noise_v.to_f32()).unwrap();
    let cond_v = io.tensor("cond").unwrap();
    let cond = model
        .prepare_cond(be, &cond_v.to_f32(), cond_v.shape)
        .unwrap();
    let neg = model.zero_cond(be, 1).unwrap();
    let out = sample(
        be,
        &model,
        &cond,
        &neg,
        &noise,
        &p,
        &mut NoHook,
        &mut Rng::new(0),
        true,
        |_, _, _| {},
    )
    .unwrap();
    for (k, s) in out.steps.iter().enumerate() {
        assert_eq!(s.model_t, model_t[k], "model t at step {k}");
        let x = be.download(s.x.as_ref().unwrap()).unwrap();
        assert_close(
            &format!("[{}] x_step.{k}", be.name()),
            &x,
            &io.tensor(&format!("x_step.{k}")).unwrap().to_f32(),
            tol,
        );
        let x0 = be.download(s.pred_x0.as_ref().unwrap()).unwrap();
        assert_close(
            &format!("[{}] pred_x0.{k}", be.name()),
            &x0,
            &io.tensor(&format!("pred_x0.{k}")).unwrap().to_f32(),
            tol,
        );
    }
    let x0 = be.download(&out.x0).unwrap();
    assert_close("x0", &x0, &io.tensor("x0").unwrap().to_f32(), tol);
}

#[test]
fn cpu_sampler_matches_upstream() {
    run(&CpuBackend, 5e-4);
}

#[test]
fn gpu_sampler_matches_upstream() {
    run(&contactgen::gpu::GpuBackend::new().unwrap(), 2e-3);
}
