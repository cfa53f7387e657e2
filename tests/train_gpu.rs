//! GPU (wgpu; lavapipe in CI) vs CPU reference for the parameter backward of one tiny model of
//! each kind: every parameter gradient, dx and the condition gradient must agree within 2e-3
//! (error normalised by the CPU tensor's max).

mod common;
mod gpu_support;

use contactgen::backend::Backend;
use contactgen::flow::rng::Rng;
use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use contactgen::models::random::{flow_json, random_checkpoint, vae_json};
use contactgen::models::{Decoder, FlowModel};
use contactgen::ops::CpuBackend;
use std::collections::BTreeMap;

/// Every gradient (downloaded) of the flow, decoder and DINOv2 backward on `be`.
fn all_grads<B: Backend>(be: &B) -> BTreeMap<String, Vec<f32>> {
    let mut out = BTreeMap::new();
    let mut put = |pre: &str, g: contactgen::models::ParamGrads<B>| {
        for (k, t) in g {
            out.insert(format!("{pre}/{k}"), be.download(&t).unwrap());
        }
    };
    // flow (TRELLIS)
    let ck = random_checkpoint(&flow_json(false, 4, 32, 16, 2, 2), 5, "gpu_flow").unwrap();
    let m = FlowModel::load(be, &ck).unwrap();
    let cond = Rng::new(1).normals(6 * 16);
    let pc = m.prepare_cond(be, &cond, &[1, 6, 16]).unwrap();
    let shape = [1usize, 8, 4, 4, 4];
    let x = be.upload(&shape, &Rng::new(2).normals(512)).unwrap();
    let o = m.forward(be, &x, &[600.0], &pc, &[], true).unwrap();
    let gv = be.upload(&shape, &Rng::new(3).normals(512)).unwrap();
    let fg = m
        .backward_params(be, o.tape.as_ref().unwrap(), &pc, &gv)
        .unwrap();
    let (dx, dc) = (be.download(&fg.x).unwrap(), be.download(&fg.cond).unwrap());
    put("flow", fg.params);
    // decoder
    let dk = random_checkpoint(&vae_json(true, &[8, 4]), 6, "gpu_dec").unwrap();
    let d = Decoder::load(be, &dk).unwrap();
    let z = be
        .upload(&[1, 8, 2, 2, 2], &Rng::new(4).normals(64))
        .unwrap();
    let gl = be
        .upload(&[1, 1, 4, 4, 4], &Rng::new(5).normals(64))
        .unwrap();
    let (g, dz) = d.backward_params(be, &z, &gl).unwrap();
    let dz = be.download(&dz).unwrap();
    put("dec", g);
    // DINOv2
    let cfg = Dinov2Config {
        embed_dim: 16,
        depth: 1,
        num_heads: 2,
        mlp_hidden: 32,
        patch_size: 2,
        num_register_tokens: 2,
        img_size: 4,
        ln_eps: 1e-6,
    };
    let dn = Dinov2::load(be, &Dinov2Weights::random(cfg.clone(), 3)).unwrap();
    let (_, tape) = dn
        .condition_with_tape(be, &Rng::new(6).normals(48), 4)
        .unwrap();
    let gc = be
        .upload(
            &[1, cfg.tokens(), 16],
            &Rng::new(7).normals(cfg.tokens() * 16),
        )
        .unwrap();
    put(
        "dino",
        dn.condition_backward_params(be, &tape, &gc).unwrap(),
    );
    out.insert("flow dx".into(), dx);
    out.insert("flow dcond".into(), dc);
    out.insert("dec dz".into(), dz);
    out
}

#[test]
fn gpu_parameter_gradients_match_cpu() {
    let gpu = gpu_support::gpu();
    let g = all_grads(&*gpu);
    let c = all_grads(&CpuBackend);
    assert_eq!(g.keys().collect::<Vec<_>>(), c.keys().collect::<Vec<_>>());
    for (k, cv) in &c {
        common::assert_close(k, &g[k], cv, 2e-3);
    }
}
