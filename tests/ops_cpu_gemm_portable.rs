//! The CPU backend's GEMM as a CPU without AVX2 + FMA runs it (an aarch64 robot's; forced with
//! `gemm::force_portable`, process-wide, so this binary holds only these tests): the threaded
//! job layouts (row jobs, and column-split jobs that start past panel 0), the fused epilogues
//! and the attention's packed products against direct f64 forms, and whole models against the
//! upstream fixtures. x86 CI otherwise never runs the portable kernel through the thread pool.

mod common;
mod ops_cpu_support;

use contactgen::backend::Act;
use contactgen::models::Taps;
use contactgen::ops::attention::{attention, AttnDims};
use contactgen::ops::matmul::{self, gemm};
use contactgen::ops::CpuBackend;
use contactgen::Backend;
use ops_cpu_support::*;

#[test]
fn portable_gemm_paths_and_fusions_match_direct_forms() {
    gemm::force_portable(true);
    // (301 × 300 × 403): row jobs; (10 × 300 × 1003) and (2 × 64 × 6144): column-split jobs,
    // most of which start past panel 0
    for (seed, (rows, inp, out)) in [
        (1, (301, 300, 403)),
        (4, (10, 300, 1003)),
        (7, (2, 64, 6144)),
    ] {
        let x = rand_vec(seed, rows * inp);
        let w = rand_vec(seed + 1, out * inp);
        let b = rand_vec(seed + 2, out);
        let want = naive_linear(&x, rows, inp, &w, out, Some(&b));
        let y = matmul::linear(&x, rows, inp, &w, out, Some(&b));
        let e = max_rel(&y, &want);
        assert!(e < 1e-5, "linear {rows}x{inp}x{out}: error {e:e}");
        // the fused form against the separate ops, on the same path
        let be = CpuBackend;
        let (xt, wt, bt) = (up(&[1, rows, inp], &x), up(&[out, inp], &w), up(&[out], &b));
        let sep = be
            .act(Act::GeluErf, &be.linear(&xt, &wt, Some(&bt)).unwrap())
            .unwrap();
        let fused = be.linear_act(&xt, &wt, Some(&bt), Act::GeluErf).unwrap();
        assert_eq!(be.download(&fused).unwrap(), be.download(&sep).unwrap());
    }
    // attention: its packed products go through the same kernel
    let dims = AttnDims {
        b: 1,
        lq: 77,
        lk: 300,
        heads: 2,
        d: 16,
    };
    let q = rand_vec(20, 77 * 32);
    let k = rand_vec(21, 300 * 32);
    let v = rand_vec(22, 300 * 32);
    let got = attention(&q, &k, &v, dims, None, 0.25);
    let e = max_rel(&got, &naive_attention(&q, &k, &v, dims, None, 0.25));
    assert!(e < 1e-5, "attention: error {e:e}");
}

/// The tiny Amodal3R flow (its velocity and the gradient w.r.t. x) and the tiny decoder
/// against the upstream PyTorch fixtures, on the portable path, at models_upstream.rs's
/// tolerances (1e-4 normalised for values, 1e-3 for gradients).
#[test]
fn portable_path_matches_upstream_models() {
    gemm::force_portable(true);
    let case = |model, case| common::check_case(&CpuBackend, model, case, Taps::None, 1e-4, 1e-3);
    case("tiny_amodal_flow", "tiny_amodal_flow_v");
    case("tiny_dec", "tiny_dec");
}
