//! Finite-difference checks of every parameter gradient of the hand-written `backward_params`
//! passes (flow DiT TRELLIS and Amodal3R, SS VAE encoder and decoder, DINOv2 condition) on tiny
//! random models, CPU reference. For each parameter tensor θ and a random direction u supported
//! on ≤ 16 sampled entries, the central differences D(h) = (J(θ + h·u) − J(θ − h·u)) / 2h at
//! h = 1e-2 and 5e-3 (f64 sums of an f32 forward), Richardson-extrapolated to
//! R = (4·D(5e-3) − D(1e-2))/3, must match ⟨∂J/∂θ, u⟩ within 1 % plus the FD uncertainty
//! |D(1e-2) − D(5e-3)| + 2e-3 (f32 noise floor), where J = ⟨seed, output⟩. Every trainable parameter must get a gradient.
//! The input and condition gradients are checked the same way with a full random direction.

mod common;

use contactgen::backend::Backend;
use contactgen::flow::rng::Rng;
use contactgen::models::dinov2::{Dinov2, Dinov2Config, Dinov2Weights};
use contactgen::models::random::{flow_json, random_checkpoint, vae_json};
use contactgen::models::{Decoder, Encoder, FlowModel, ParamGrads};
use contactgen::ops::CpuBackend;
use contactgen::train::ParamStore;
use std::collections::BTreeMap;

/// Absolute FD noise floor: the f32 forward's rounding noise in J (~1e-5 here) divided by h.
const FD_NOISE: f64 = 2e-3;

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

fn host(be: &CpuBackend, g: ParamGrads<CpuBackend>) -> BTreeMap<String, Vec<f32>> {
    g.into_iter()
        .map(|(k, t)| (k, be.download(&t).unwrap()))
        .collect()
}

/// Directional FD check of every tensor of `model` in `store` (except `skip`), and that the
/// gradient keys are exactly the checked ones.
fn check_params(
    what: &str,
    store: &ParamStore,
    model: &str,
    grads: &BTreeMap<String, Vec<f32>>,
    skip: &[&str],
    j: impl Fn(&ParamStore) -> f64,
) {
    let mut checked = 0;
    let mut seed = 100;
    let keys: Vec<(String, usize)> = store
        .model(model)
        .filter(|(k, p)| p.trainable && !skip.contains(k))
        .map(|(k, p)| (k.to_string(), p.data.len()))
        .collect();
    for (k, n) in &keys {
        let g = grads
            .get(k)
            .unwrap_or_else(|| panic!("{what}: no gradient for {k}"));
        assert_eq!(g.len(), *n, "{what}: gradient {k} length");
        seed += 1;
        // a random direction over at most 16 sampled entries
        let mut rng = Rng::new(seed);
        let mut u = vec![0f32; *n];
        for _ in 0..16.min(*n) {
            let i = (rng.uniform() * *n as f64) as usize;
            u[i.min(n - 1)] = rng.normal() as f32;
        }
        // central differences at h and h/2, Richardson-extrapolated (error O(h⁴))
        let full = format!("{model}/{k}");
        let cd = |h: f32| -> f64 {
            let mut sp = store.clone();
            let mut sm = store.clone();
            for (i, ui) in u.iter().enumerate() {
                sp.params.get_mut(&full).unwrap().data[i] += h * ui;
                sm.params.get_mut(&full).unwrap().data[i] -= h * ui;
            }
            (j(&sp) - j(&sm)) / (2.0 * h as f64)
        };
        let (c1, c2) = (cd(1e-2), cd(5e-3));
        let fd = (4.0 * c2 - c1) / 3.0;
        let an = dot(g, &u);
        assert!(
            an.abs() > 1e-7 || fd.abs() > 1e-5,
            "{what}: {k}: zero gradient"
        );
        assert!(
            (fd - an).abs() <= 1e-2 * fd.abs().max(an.abs()) + (c1 - c2).abs() + FD_NOISE,
            "{what}: {k}: finite difference {fd} (h = 1e-2: {c1}, 5e-3: {c2}) vs backward {an}"
        );
        checked += 1;
    }
    for k in grads.keys() {
        assert!(
            keys.iter().any(|(c, _)| c == k),
            "{what}: gradient for unexpected key {k}"
        );
    }
    assert!(checked > 5, "{what}: only {checked} tensors checked");
}

/// Richardson-extrapolated directional FD of `f` along `u` at `x` vs `an` (see the module doc).
fn fd_dir(what: &str, f: impl Fn(&[f32]) -> f64, x: &[f32], u: &[f32], an: f64) {
    let cd = |h: f32| -> f64 {
        let xp: Vec<f32> = x.iter().zip(u).map(|(a, b)| a + h * b).collect();
        let xm: Vec<f32> = x.iter().zip(u).map(|(a, b)| a - h * b).collect();
        (f(&xp) - f(&xm)) / (2.0 * h as f64)
    };
    let (c1, c2) = (cd(1e-2), cd(5e-3));
    let fd = (4.0 * c2 - c1) / 3.0;
    assert!(an.abs() > 1e-6, "{what}: zero gradient");
    assert!(
        (fd - an).abs() <= 1e-2 * fd.abs().max(an.abs()) + (c1 - c2).abs() + FD_NOISE,
        "{what}: finite difference {fd} (h = 1e-2: {c1}, 5e-3: {c2}) vs backward {an}"
    );
}

fn flow_case(amodal: bool) {
    let be = CpuBackend;
    let fj = flow_json(amodal, 4, 24, 8, 2, 2);
    let mut store = ParamStore::default();
    store
        .add_checkpoint("f", &random_checkpoint(&fj, 5, "fd_flow").unwrap())
        .unwrap();
    let n_cond = if amodal { 4112 } else { 6 };
    let mut cond = Rng::new(1).normals(n_cond * 8);
    if amodal {
        for r in 1374..2743 {
            let v = ((r * 37) % 11) as f32 / 10.0;
            cond[r * 8..(r + 1) * 8].fill(v);
        }
    }
    let shape = [1usize, 8, 4, 4, 4];
    let x = Rng::new(2).normals(8 * 64);
    let seed_v = Rng::new(3).normals(8 * 64);
    let t = [700.0f32];
    let run = |s: &ParamStore, x: &[f32], cond: &[f32]| -> f64 {
        let m = FlowModel::load(&be, &s.checkpoint("f", &fj).unwrap()).unwrap();
        let pc = m.prepare_cond(&be, cond, &[1, n_cond, 8]).unwrap();
        let xt = be.upload(&shape, x).unwrap();
        let o = m.forward(&be, &xt, &t, &pc, &[], false).unwrap();
        dot(&be.download(&o.v).unwrap(), &seed_v)
    };
    let m = FlowModel::load(&be, &store.checkpoint("f", &fj).unwrap()).unwrap();
    let pc = m.prepare_cond(&be, &cond, &[1, n_cond, 8]).unwrap();
    let xt = be.upload(&shape, &x).unwrap();
    let o = m.forward(&be, &xt, &t, &pc, &[], true).unwrap();
    let gv = be.upload(&shape, &seed_v).unwrap();
    let fg = m
        .backward_params(&be, o.tape.as_ref().unwrap(), &pc, &gv)
        .unwrap();
    let what = if amodal {
        "Amodal3R flow"
    } else {
        "TRELLIS flow"
    };
    // input and condition gradients
    let gx = be.download(&fg.x).unwrap();
    let gc = be.download(&fg.cond).unwrap();
    let u = Rng::new(50).normals(x.len());
    fd_dir(
        &format!("{what} dx"),
        |xh| run(&store, xh, &cond),
        &x,
        &u,
        dot(&gx, &u),
    );
    let m_tok = if amodal { 1374 } else { n_cond };
    assert_eq!(gc.len(), m_tok * 8);
    let mut uc = Rng::new(51).normals(m_tok * 8);
    uc.resize(cond.len(), 0.0);
    let an = dot(&gc, &uc[..m_tok * 8]);
    fd_dir(
        &format!("{what} dcond"),
        |ch| run(&store, &x, ch),
        &cond,
        &uc,
        an,
    );
    let grads = host(&be, fg.params);
    check_params(what, &store, "f", &grads, &[], |s| run(s, &x, &cond));
}

#[test]
fn trellis_flow_parameter_gradients_match_finite_differences() {
    flow_case(false);
}

#[test]
fn amodal_flow_parameter_gradients_match_finite_differences() {
    flow_case(true);
}

#[test]
fn vae_parameter_gradients_match_finite_differences() {
    let be = CpuBackend;
    // decoder: z [1, 8, 2³] → logits [1, 1, 4³]
    let dj = vae_json(true, &[8, 4]);
    let mut store = ParamStore::default();
    store
        .add_checkpoint("d", &random_checkpoint(&dj, 7, "fd_dec").unwrap())
        .unwrap();
    let z = Rng::new(8).normals(64);
    let seed = Rng::new(9).normals(64);
    let run = |s: &ParamStore, z: &[f32]| -> f64 {
        let m = Decoder::load(&be, &s.checkpoint("d", &dj).unwrap()).unwrap();
        let zt = be.upload(&[1, 8, 2, 2, 2], z).unwrap();
        dot(&be.download(&m.forward(&be, &zt).unwrap()).unwrap(), &seed)
    };
    let m = Decoder::load(&be, &store.checkpoint("d", &dj).unwrap()).unwrap();
    let zt = be.upload(&[1, 8, 2, 2, 2], &z).unwrap();
    let (g, dz) = m
        .backward_params(&be, &zt, &be.upload(&[1, 1, 4, 4, 4], &seed).unwrap())
        .unwrap();
    let dz_old = m
        .backward_input(&be, &zt, &be.upload(&[1, 1, 4, 4, 4], &seed).unwrap())
        .unwrap();
    assert_eq!(be.download(&dz).unwrap(), be.download(&dz_old).unwrap());
    check_params("decoder", &store, "d", &host(&be, g), &[], |s| run(s, &z));

    // encoder: occupancy [1, 1, 4³] → mean, logvar [1, 8, 2³]
    let ej = vae_json(false, &[4, 8]);
    let mut store = ParamStore::default();
    store
        .add_checkpoint("e", &random_checkpoint(&ej, 10, "fd_enc").unwrap())
        .unwrap();
    let x: Vec<f32> = (0..64).map(|i| ((i * 7) % 3 == 0) as u8 as f32).collect();
    let (sm, sl) = (Rng::new(11).normals(64), Rng::new(12).normals(64));
    let run = |s: &ParamStore, x: &[f32]| -> f64 {
        let m = Encoder::load(&be, &s.checkpoint("e", &ej).unwrap()).unwrap();
        let xt = be.upload(&[1, 1, 4, 4, 4], x).unwrap();
        let (mu, lv) = m.forward(&be, &xt).unwrap();
        dot(&be.download(&mu).unwrap(), &sm) + dot(&be.download(&lv).unwrap(), &sl)
    };
    let m = Encoder::load(&be, &store.checkpoint("e", &ej).unwrap()).unwrap();
    let xt = be.upload(&[1, 1, 4, 4, 4], &x).unwrap();
    let s5 = [1usize, 8, 2, 2, 2];
    let (g, dx) = m
        .backward_params(
            &be,
            &xt,
            &be.upload(&s5, &sm).unwrap(),
            &be.upload(&s5, &sl).unwrap(),
        )
        .unwrap();
    let u = Rng::new(13).normals(64);
    let an = dot(&be.download(&dx).unwrap(), &u);
    fd_dir("encoder dx", |xh| run(&store, xh), &x, &u, an);
    check_params("encoder", &store, "e", &host(&be, g), &[], |s| run(s, &x));
}

#[test]
fn dinov2_parameter_gradients_match_finite_differences() {
    let be = CpuBackend;
    let cfg = Dinov2Config {
        embed_dim: 16,
        depth: 2,
        num_heads: 2,
        mlp_hidden: 32,
        patch_size: 2,
        num_register_tokens: 2,
        img_size: 4,
        ln_eps: 1e-6,
    };
    let mut store = ParamStore::default();
    store.add_dinov2("i", &Dinov2Weights::random(cfg.clone(), 3));
    let img = Rng::new(4).normals(3 * 16);
    let t = cfg.tokens();
    let seed = Rng::new(5).normals(t * 16);
    let run = |s: &ParamStore| -> f64 {
        let d = Dinov2::load(&be, &s.dinov2("i", &cfg).unwrap()).unwrap();
        dot(
            &be.download(&d.condition(&be, &img, 4).unwrap()).unwrap(),
            &seed,
        )
    };
    let d = Dinov2::load(&be, &store.dinov2("i", &cfg).unwrap()).unwrap();
    let (c, tape) = d.condition_with_tape(&be, &img, 4).unwrap();
    assert_eq!(
        be.download(&c).unwrap(),
        be.download(&d.condition(&be, &img, 4).unwrap()).unwrap()
    );
    let g = d
        .condition_backward_params(&be, &tape, &be.upload(&[1, t, 16], &seed).unwrap())
        .unwrap();
    check_params(
        "dinov2",
        &store,
        "i",
        &host(&be, g),
        &["mask_token", "norm.weight", "norm.bias"],
        run,
    );
}

/// Batching: the parameter gradients of a batch of two (different x, t, condition) equal the
/// sum of the two single-sample gradients, and dx / dcond are the per-sample ones stacked.
#[test]
fn flow_parameter_gradients_of_a_batch_sum_the_samples() {
    let be = CpuBackend;
    let fj = flow_json(false, 4, 24, 8, 2, 2);
    let ck = random_checkpoint(&fj, 6, "batch_flow").unwrap();
    let m = FlowModel::load(&be, &ck).unwrap();
    let (xa, xb) = (Rng::new(1).normals(512), Rng::new(2).normals(512));
    let (ca, cb) = (Rng::new(3).normals(48), Rng::new(4).normals(48));
    let (sa, sb) = (Rng::new(5).normals(512), Rng::new(6).normals(512));
    let grads = |x: &[f32], t: &[f32], c: &[f32], seed: &[f32]| {
        let b = t.len();
        let pc = m.prepare_cond(&be, c, &[b, 6, 8]).unwrap();
        let xt = be.upload(&[b, 8, 4, 4, 4], x).unwrap();
        let o = m.forward(&be, &xt, t, &pc, &[], true).unwrap();
        let gv = be.upload(&[b, 8, 4, 4, 4], seed).unwrap();
        let g = m
            .backward_params(&be, o.tape.as_ref().unwrap(), &pc, &gv)
            .unwrap();
        let dx = be.download(&g.x).unwrap();
        let dc = be.download(&g.cond).unwrap();
        (host(&be, g.params), dx, dc)
    };
    let (ga, dxa, dca) = grads(&xa, &[300.0], &ca, &sa);
    let (gb, dxb, dcb) = grads(&xb, &[800.0], &cb, &sb);
    let cat = |a: &[f32], b: &[f32]| [a, b].concat();
    let (g2, dx2, dc2) = grads(
        &cat(&xa, &xb),
        &[300.0, 800.0],
        &cat(&ca, &cb),
        &cat(&sa, &sb),
    );
    common::assert_close("batched dx", &dx2, &cat(&dxa, &dxb), 1e-5);
    common::assert_close("batched dcond", &dc2, &cat(&dca, &dcb), 1e-5);
    assert_eq!(g2.len(), ga.len());
    for (k, v) in &g2 {
        let sum: Vec<f32> = ga[k].iter().zip(&gb[k]).map(|(a, b)| a + b).collect();
        common::assert_close(&format!("batched {k}"), v, &sum, 1e-4);
    }
}

/// A training batch is its items side by side: the Amodal3R flow's forward on a batch of two
/// (different latents, times, image tokens and visibility / occlusion ratios) gives each item's
/// velocity as a batch of one does, and its parameter backward gives each item's condition
/// gradient and the sum of the items' parameter gradients. The finite-difference checks above
/// run batches of one, so an item reading another item's condition (keys, values, key bias)
/// would pass them.
#[test]
fn amodal_flow_batch_of_two_is_its_items_side_by_side() {
    let be = CpuBackend;
    let fj = flow_json(true, 4, 24, 8, 2, 2);
    let ck = random_checkpoint(&fj, 5, "batch_flow").unwrap();
    let m = FlowModel::load(&be, &ck).unwrap();
    let n_cond = 4112;
    let conds: Vec<Vec<f32>> = (0..2u64)
        .map(|s| {
            let mut c = Rng::new(20 + s).normals(n_cond * 8);
            let mut r = Rng::new(30 + s);
            for row in 1374..n_cond {
                c[row * 8..(row + 1) * 8].fill(r.uniform() as f32);
            }
            c
        })
        .collect();
    let xs: Vec<Vec<f32>> = (0..2u64)
        .map(|s| Rng::new(40 + s).normals(8 * 64))
        .collect();
    let ts = [700.0f32, 250.0];
    let gvs: Vec<Vec<f32>> = (0..2u64)
        .map(|s| Rng::new(60 + s).normals(8 * 64))
        .collect();
    let run = |idx: &[usize]| {
        let b = idx.len();
        let cond: Vec<f32> = idx.iter().flat_map(|&i| conds[i].clone()).collect();
        let x: Vec<f32> = idx.iter().flat_map(|&i| xs[i].clone()).collect();
        let t: Vec<f32> = idx.iter().map(|&i| ts[i]).collect();
        let gv: Vec<f32> = idx.iter().flat_map(|&i| gvs[i].clone()).collect();
        let pc = m.prepare_cond(&be, &cond, &[b, n_cond, 8]).unwrap();
        let shape = [b, 8, 4, 4, 4];
        let o = m
            .forward(&be, &be.upload(&shape, &x).unwrap(), &t, &pc, &[], true)
            .unwrap();
        let v = be.download(&o.v).unwrap();
        let fg = m
            .backward_params(
                &be,
                o.tape.as_ref().unwrap(),
                &pc,
                &be.upload(&shape, &gv).unwrap(),
            )
            .unwrap();
        let dc = be.download(&fg.cond).unwrap();
        (v, dc, host(&be, fg.params))
    };
    let (v2, dc2, g2) = run(&[0, 1]);
    let per_v = 8 * 64;
    let per_c = dc2.len() / 2;
    let close = |a: &[f32], b: &[f32], what: &str| {
        let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
        let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            err <= 1e-4 * scale,
            "{what}: max error {err} (scale {scale})"
        );
    };
    let mut sum: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    for i in 0..2 {
        let (v1, dc1, g1) = run(&[i]);
        close(
            &v2[i * per_v..(i + 1) * per_v],
            &v1,
            &format!("item {i} velocity"),
        );
        close(
            &dc2[i * per_c..(i + 1) * per_c],
            &dc1,
            &format!("item {i} dcond"),
        );
        for (k, g) in g1 {
            let e = sum.entry(k).or_insert_with(|| vec![0.0; g.len()]);
            e.iter_mut().zip(&g).for_each(|(a, b)| *a += b);
        }
    }
    for (k, g) in &g2 {
        close(g, &sum[k], &format!("parameter gradient {k}"));
    }
}
