//! The flow DiT's condition paths: the constant-output zero condition (CFG's negative branch)
//! must give the same velocity as the full cross-attention on an all-zero condition, and
//! recomputing the cross-attention keys/values per block must give the same forward and
//! backward as caching them, and CFG's two branches batched in one forward must give what the
//! two separate forwards give (CPU and GPU).

mod common;

use common::assert_close;
use contactgen::flow::rng::Rng;
use contactgen::models::random::{flow_json, random_checkpoint};
use contactgen::models::FlowModel;
use contactgen::ops::CpuBackend;
use contactgen::{Backend, TensorInfo};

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
    // CFG batched: one forward of batch 2 == the two branches run apart (velocities and taps),
    // for a batch-2 condition too (the halves must not mix)
    for b in [1usize, 2] {
        let (c1, s1) = cond_of(amodal, 3);
        let (c2, _) = cond_of(amodal, 7);
        let c: Vec<f32> = c1.iter().chain(&c2).copied().take(c1.len() * b).collect();
        let s = [b, s1[1], s1[2]];
        let pc = m.prepare_cond(be, &c, &s).unwrap();
        let neg = m.zero_cond(be, b).unwrap();
        let xs = [b, 8, 4, 4, 4];
        let xb = be.upload(&xs, &Rng::new(11).normals(b * 8 * 64)).unwrap();
        let t = vec![700.0; b];
        let oc = m.forward(be, &xb, &t, &pc, &[0, 2], false).unwrap();
        let vu = m.forward(be, &xb, &t, &neg, &[], false).unwrap().v;
        let (ob, vub) = m.forward_cfg(be, &xb, &t, &pc, &neg, &[0, 2]).unwrap();
        let what = format!("amodal {amodal}, batch {b}");
        assert_eq!(ob.v.shape(), &xs[..], "{what}");
        assert_close(
            &format!("v_cond batched vs apart ({what})"),
            &be.download(&ob.v).unwrap(),
            &be.download(&oc.v).unwrap(),
            tol,
        );
        assert_close(
            &format!("v_uncond batched vs apart ({what})"),
            &be.download(&vub).unwrap(),
            &be.download(&vu).unwrap(),
            tol,
        );
        for i in [0, 2] {
            assert_close(
                &format!("block {i} tap batched vs apart ({what})"),
                &be.download(ob.block_out[i].as_ref().unwrap()).unwrap(),
                &be.download(oc.block_out[i].as_ref().unwrap()).unwrap(),
                tol,
            );
        }
        assert!(ob.block_out[1].is_none());
        // the negative must be the constant zero condition
        assert!(m.forward_cfg(be, &xb, &t, &pc, &pc, &[]).is_err());
    }
}

#[test]
fn bad_conditions_are_refused_before_any_forward() {
    let be = CpuBackend;
    for amodal in [false, true] {
        let ck = random_checkpoint(&flow_json(amodal, 4, 24, 8, 1, 2), 5, "bad_cond").unwrap();
        let m = FlowModel::load(&be, &ck).unwrap();
        let (mut c, s) = cond_of(amodal, 1);
        c[8 * 5 + 3] = f32::NAN;
        let e = m
            .prepare_cond(&be, &c, &s)
            .err()
            .expect("NaN condition accepted");
        assert!(
            e.to_string().contains("token 5, channel 3 is not finite"),
            "{e}"
        );
    }
    // Amodal3R: a visibility ratio outside [0, 1] (its key bias ln(w + 1e-6) would be NaN)
    let ck = random_checkpoint(&flow_json(true, 4, 24, 8, 1, 2), 5, "bad_ratio").unwrap();
    let m = FlowModel::load(&be, &ck).unwrap();
    let (mut c, s) = cond_of(true, 1);
    c[1400 * 8] = -0.25;
    let e = m
        .prepare_cond(&be, &c, &s)
        .err()
        .expect("negative ratio accepted");
    assert!(
        e.to_string()
            .contains("visibility ratio -0.25 at batch 0, token 1400"),
        "{e}"
    );
    c[1400 * 8] = 1.0;
    assert!(m.prepare_cond(&be, &c, &s).is_ok());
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
