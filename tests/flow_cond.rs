//! The flow DiT's condition paths: the constant-output zero condition (CFG's negative branch)
//! must give the same velocity as the full cross-attention on an all-zero condition, and
//! recomputing the cross-attention keys/values per block must give the same forward and
//! backward as caching them (CPU and GPU).

mod common;

use common::assert_close;
use contactgen::flow::rng::Rng;
use contactgen::models::random::{flow_json, random_checkpoint};
use contactgen::models::FlowModel;
use contactgen::ops::CpuBackend;
use contactgen::Backend;

fn cond_of(amodal: bool, seed: u64) -> (Vec<f32>, Vec<usize>) {
    let n = if amodal { 4112 } else { 6 };
    let mut c = Rng::new(seed).normals(n * 8);
    if amodal {
        for r in 1374..2743 {
            c[r * 8..(r + 1) * 8].fill(((r * 37) % 11) as f32 / 10.0);
        }
    }
    (c, vec![1, n, 8])
}

fn check<B: Backend>(be: &B, amodal: bool, tol: f32) {
    let ck = random_checkpoint(&flow_json(amodal, 4, 24, 8, 3, 2), 5, "cond_flow").unwrap();
    let mut m = FlowModel::load(be, &ck).unwrap();
    let shape = [1usize, 8, 4, 4, 4];
    let x = be.upload(&shape, &Rng::new(2).normals(8 * 64)).unwrap();
    // zero condition: constant shortcut vs the full path on zeros
    let (zc, zs) = {
        let (c, s) = cond_of(amodal, 1);
        (vec![0.0; c.len()], s)
    };
    let full = m.prepare_cond(be, &zc, &zs).unwrap();
    let fast = m.zero_cond(be, 1).unwrap();
    let vf = m.forward(be, &x, &[600.0], &full, &[], false).unwrap().v;
    let vz = m.forward(be, &x, &[600.0], &fast, &[], false).unwrap().v;
    assert_close(
        &format!("zero condition constant vs full (amodal {amodal})"),
        &be.download(&vz).unwrap(),
        &be.download(&vf).unwrap(),
        tol,
    );
    let o = m.forward(be, &x, &[600.0], &fast, &[], true).unwrap();
    assert!(
        m.backward_input(be, o.tape.as_ref().unwrap(), &fast, Some(&vz), &[])
            .is_err(),
        "a backward through the constant zero condition must be refused"
    );
    // cached vs recomputed keys/values: forward and input gradient
    let (c, s) = cond_of(amodal, 3);
    let gv = be.upload(&shape, &Rng::new(4).normals(8 * 64)).unwrap();
    let mut outs = Vec::new();
    for cache in [true, false] {
        m.cache_cond_kv = cache;
        let pc = m.prepare_cond(be, &c, &s).unwrap();
        let o = m.forward(be, &x, &[600.0], &pc, &[], true).unwrap();
        let g = m
            .backward_input(be, o.tape.as_ref().unwrap(), &pc, Some(&gv), &[])
            .unwrap();
        outs.push((be.download(&o.v).unwrap(), be.download(&g).unwrap()));
    }
    assert_close("v, kv recomputed vs cached", &outs[1].0, &outs[0].0, tol);
    assert_close("dx, kv recomputed vs cached", &outs[1].1, &outs[0].1, tol);
}

#[test]
fn zero_condition_and_kv_recompute_match_the_full_path_cpu() {
    check(&CpuBackend, false, 1e-5);
    check(&CpuBackend, true, 1e-5);
}

#[test]
fn zero_condition_and_kv_recompute_match_the_full_path_gpu() {
    let be = contactgen::gpu::GpuBackend::new().unwrap();
    check(&be, false, 2e-3);
    check(&be, true, 2e-3);
}
