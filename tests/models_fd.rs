//! Finite-difference checks of the hand-written `backward_input` of the flow DiTs (TRELLIS and
//! Amodal3R classes) and of the VAE decoder on tiny random models (CPU reference): the directional
//! derivative (J(x + h·u) − J(x − h·u)) / 2h of J = ⟨seed_v, v⟩ + ⟨seed_b, block_out[b]⟩ (resp.
//! ⟨seed, logits⟩) must match ⟨∇J, u⟩ within 1 % (f32 forward, h = 1e-2).

mod common;

use contactgen::backend::Backend;
use contactgen::flow::rng::Rng;
use contactgen::models::random::{flow_json, random_checkpoint, vae_json};
use contactgen::models::{Decoder, FlowModel};
use contactgen::ops::CpuBackend;

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

fn fd_check(what: &str, f: impl Fn(&[f32]) -> f64, x: &[f32], grad: &[f32], seed: u64) {
    let u = Rng::new(seed).normals(x.len());
    let h = 1e-2f32;
    let xp: Vec<f32> = x.iter().zip(&u).map(|(a, b)| a + h * b).collect();
    let xm: Vec<f32> = x.iter().zip(&u).map(|(a, b)| a - h * b).collect();
    let fd = (f(&xp) - f(&xm)) / (2.0 * h as f64);
    let an = dot(grad, &u);
    assert!(an.abs() > 1e-6, "{what}: zero gradient");
    assert!(
        (fd - an).abs() <= 1e-2 * fd.abs().max(an.abs()),
        "{what}: finite difference {fd} vs backward {an}"
    );
}

fn flow_case(amodal: bool) {
    let be = CpuBackend;
    let ck = random_checkpoint(&flow_json(amodal, 4, 24, 8, 3, 2), 5, "fd_flow").unwrap();
    let m = FlowModel::load(&be, &ck).unwrap();
    let n_cond = if amodal { 4112 } else { 6 };
    let mut cond = Rng::new(1).normals(n_cond * 8);
    if amodal {
        // visibility ratios in [0, 1] (rows 1374..2743, all channels)
        for r in 1374..2743 {
            let v = ((r * 37) % 11) as f32 / 10.0;
            cond[r * 8..(r + 1) * 8].fill(v);
        }
    }
    let pc = m.prepare_cond(&be, &cond, &[1, n_cond, 8]).unwrap();
    let shape = [1usize, 8, 4, 4, 4];
    let x = Rng::new(2).normals(8 * 64);
    let seed_v = Rng::new(3).normals(8 * 64);
    let seed_b = Rng::new(4).normals(64 * 24);
    let j = |xh: &[f32]| -> f64 {
        let xt = be.upload(&shape, xh).unwrap();
        let o = m.forward(&be, &xt, &[700.0], &pc, &[1], false).unwrap();
        dot(&be.download(&o.v).unwrap(), &seed_v)
            + dot(
                &be.download(o.block_out[1].as_ref().unwrap()).unwrap(),
                &seed_b,
            )
    };
    let xt = be.upload(&shape, &x).unwrap();
    let o = m.forward(&be, &xt, &[700.0], &pc, &[1], true).unwrap();
    let gv = be.upload(&shape, &seed_v).unwrap();
    let gb = be.upload(&[1, 64, 24], &seed_b).unwrap();
    let g = m
        .backward_input(&be, o.tape.as_ref().unwrap(), &pc, Some(&gv), &[(1, gb)])
        .unwrap();
    fd_check(
        if amodal {
            "Amodal3R flow backward_input"
        } else {
            "TRELLIS flow backward_input"
        },
        j,
        &x,
        &be.download(&g).unwrap(),
        9,
    );
}

#[test]
fn trellis_flow_backward_input_matches_finite_differences() {
    flow_case(false);
}

#[test]
fn amodal_flow_backward_input_matches_finite_differences() {
    flow_case(true);
}

#[test]
fn decoder_backward_input_matches_finite_differences() {
    let be = CpuBackend;
    let ck = random_checkpoint(&vae_json(true, &[16, 16, 16]), 6, "fd_dec").unwrap();
    let d = Decoder::load(&be, &ck).unwrap();
    let shape = [1usize, 8, 4, 4, 4];
    let z = Rng::new(7).normals(8 * 64);
    let seed = Rng::new(8).normals(16 * 16 * 16);
    let j = |zh: &[f32]| -> f64 {
        let t = be.upload(&shape, zh).unwrap();
        dot(&be.download(&d.forward(&be, &t).unwrap()).unwrap(), &seed)
    };
    let zt = be.upload(&shape, &z).unwrap();
    let gs = be.upload(&[1, 1, 16, 16, 16], &seed).unwrap();
    let g = d.backward_input(&be, &zt, &gs).unwrap();
    fd_check(
        "decoder backward_input",
        j,
        &z,
        &be.download(&g).unwrap(),
        10,
    );
}
