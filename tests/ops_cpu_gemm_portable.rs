//! The CPU backend's GEMM as a CPU without AVX2 + FMA runs it (an aarch64 robot's; forced with
//! `gemm::force_portable`, process-wide, so this binary holds only these tests): the threaded
//! job layouts (row jobs, and column-split jobs that start past panel 0), the fused epilogues
//! and the attention's packed products against direct f64 forms, and whole models against the
//! upstream fixtures. x86 CI otherwise never runs the portable kernel through the thread pool.

mod common;
mod ops_cpu_support;

use contactgen::backend::Act;
use contactgen::ops::attention::{attention, AttnDims};
use contactgen::ops::matmul::{self, gemm};
use contactgen::ops::CpuBackend;
use contactgen::Backend;
use ops_cpu_support::*;

fn naive_linear(x: &[f32], rows: usize, inp: usize, w: &[f32], out: usize, b: &[f32]) -> Vec<f32> {
    let mut y = vec![0f32; rows * out];
    for r in 0..rows {
        for o in 0..out {
            let mut s = b[o] as f64;
            for i in 0..inp {
                s += x[r * inp + i] as f64 * w[o * inp + i] as f64;
            }
            y[r * out + o] = s as f32;
        }
    }
    y
}

fn max_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0, f32::max)
}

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
        let want = naive_linear(&x, rows, inp, &w, out, &b);
        let y = matmul::linear(&x, rows, inp, &w, out, Some(&b));
        let e = max_err(&y, &want);
        assert!(e < 1e-5, "linear {rows}x{inp}x{out}: error {e:e}");
        // the fused forms against the separate ops, on the same path
        let be = CpuBackend;
        let (xt, wt, bt) = (
            be.upload(&[1, rows, inp], &x).unwrap(),
            be.upload(&[out, inp], &w).unwrap(),
            be.upload(&[out], &b).unwrap(),
        );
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
    let mut want = vec![0f32; 77 * 32];
    for h in 0..2 {
        for i in 0..77 {
            let s: Vec<f64> = (0..300)
                .map(|j| {
                    (0..16)
                        .map(|c| q[i * 32 + h * 16 + c] as f64 * k[j * 32 + h * 16 + c] as f64)
                        .sum::<f64>()
                        * 0.25
                })
                .collect();
            let m = s.iter().cloned().fold(f64::MIN, f64::max);
            let p: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = p.iter().sum();
            for c in 0..16 {
                let o: f64 = (0..300).map(|j| p[j] * v[j * 32 + h * 16 + c] as f64).sum();
                want[i * 32 + h * 16 + c] = (o / z) as f32;
            }
        }
    }
    let e = max_err(&got, &want);
    assert!(e < 1e-5, "attention: error {e:e}");
}

fn read(path: &std::path::Path) -> Vec<contactgen::models::Named> {
    use contactgen::weights::safetensors::SafeTensors;
    let st = SafeTensors::open(path).unwrap();
    let names: Vec<String> = st.names().map(|s| s.to_string()).collect();
    names
        .into_iter()
        .map(|n| contactgen::models::Named {
            shape: st.tensor(&n).unwrap().shape.to_vec(),
            data: st.tensor(&n).unwrap().to_f32(),
            name: n,
        })
        .collect()
}

/// The tiny Amodal3R flow (its velocity and the gradient w.r.t. x) and the tiny decoder
/// against the upstream PyTorch fixtures, on the portable path, at models_upstream.rs's
/// tolerances (1e-4 normalised for values, 1e-3 for gradients).
#[test]
fn portable_path_matches_upstream_models() {
    use contactgen::models::{run_forward, Taps};
    use contactgen::weights::Checkpoint;
    gemm::force_portable(true);
    for (model, case) in [
        ("tiny_amodal_flow", "tiny_amodal_flow_v"),
        ("tiny_dec", "tiny_dec"),
    ] {
        let ck = Checkpoint::open(&common::fixture(model)).unwrap();
        let inputs = read(&common::fixture(&format!("{case}.in.safetensors")));
        let expected = read(&common::fixture(&format!("{case}.expected.safetensors")));
        let out = run_forward(&CpuBackend, &ck, &inputs, &Taps::None).unwrap();
        let mut checked = 0;
        for e in expected.iter().filter(|e| !e.name.starts_with("info.")) {
            let got = out.iter().find(|o| o.name == e.name).unwrap();
            let tol = if e.name.starts_with("grad.") {
                1e-3
            } else {
                1e-4
            };
            common::assert_close(
                &format!("{case} portable {}", e.name),
                &got.data,
                &e.data,
                tol,
            );
            checked += 1;
        }
        assert!(checked >= 2, "{case}: compared only {checked} tensors");
    }
}
