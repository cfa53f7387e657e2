//! GPU vs CPU: linear on every matmul path (naive, tiled, subgroup where the adapter has fixed
//! subgroups), f32 and f16 weights, K multiple of 8 or not; backward dX, dW, db.
//! Tolerance 1e-5 normalised (f16 weights are rounded identically on both sides).
mod common;
mod gpu_support;
use contactgen::gpu::MatmulPath;
use contactgen::Backend;
use gpu_support::{f16s, gpu, rnd};

fn case(path: MatmulPath, m: usize, k: usize, n: usize, f16: bool, bias: bool) {
    let be = gpu();
    be.set_matmul_path(path).unwrap();
    let cpu = contactgen::ops::CpuBackend;
    let xs = rnd(m * k, 1);
    let ws = rnd(n * k, 2);
    let bs = rnd(n, 3);
    let g = {
        let x = be.upload(&[1, m, k], &xs).unwrap();
        let w = if f16 {
            be.upload_weight(&[n, k], contactgen::HostData::F16(&f16s(&ws)))
                .unwrap()
        } else {
            be.upload_weight(&[n, k], contactgen::HostData::F32(&ws))
                .unwrap()
        };
        let b = be
            .upload_weight(&[n], contactgen::HostData::F16(&f16s(&bs)))
            .unwrap();
        be.download(&be.linear(&x, &w, bias.then_some(&b)).unwrap())
            .unwrap()
    };
    let c = {
        let x = cpu.upload(&[1, m, k], &xs).unwrap();
        let w = if f16 {
            cpu.upload_weight(&[n, k], contactgen::HostData::F16(&f16s(&ws)))
                .unwrap()
        } else {
            cpu.upload_weight(&[n, k], contactgen::HostData::F32(&ws))
                .unwrap()
        };
        let b = cpu
            .upload_weight(&[n], contactgen::HostData::F16(&f16s(&bs)))
            .unwrap();
        cpu.download(&cpu.linear(&x, &w, bias.then_some(&b)).unwrap())
            .unwrap()
    };
    common::assert_close(
        &format!("linear {path:?} m{m} k{k} n{n} f16 {f16} bias {bias}"),
        &g,
        &c,
        1e-5,
    );
}

fn paths() -> Vec<MatmulPath> {
    let mut p = vec![MatmulPath::Naive, MatmulPath::Tiled];
    if gpu().ctx.fixed_subgroup_size().is_some() {
        p.push(MatmulPath::Subgroup);
    }
    p
}

#[test]
fn linear_all_paths() {
    for p in paths() {
        case(p, 77, 64, 45, true, true);
        case(p, 77, 67, 45, true, false);
        case(p, 13, 136, 70, false, true);
        case(p, 130, 33, 129, false, false);
        // K a multiple of 32: the subgroup kernel reads x as vec4 (f32 and f16 weights)
        case(p, 45, 96, 37, false, true);
        case(p, 19, 128, 70, true, true);
        // more row tiles than one workgroup group holds (8 at K = 1024, 2 at K = 4096) and a
        // partial last group, with several column tiles
        case(p, 307, 1024, 70, true, true);
        case(p, 81, 4096, 33, true, false);
    }
}

#[test]
fn subgroup_path_unavailable_is_err_or_works() {
    let be = gpu();
    match be.ctx.fixed_subgroup_size() {
        Some(_) => assert!(be.set_matmul_path(MatmulPath::Subgroup).is_ok()),
        None => assert!(be.set_matmul_path(MatmulPath::Subgroup).is_err()),
    }
}

#[test]
fn linear_backward_parity() {
    // k = 37: strided fallback on every path; k = 72, 136: the subgroup column kernel (partial
    // column tiles, contraction lengths 45 and 77 not multiples of the subgroup size)
    for p in paths() {
        gpu().set_matmul_path(p).unwrap();
        parity!(format!("linear_backward {p:?}"), 1e-5, |be| {
            let mut out = Vec::new();
            for (m, k, n) in [(77, 37, 45), (77, 72, 45), (45, 136, 77)] {
                let x = be.upload(&[1, m, k], &rnd(m * k, 4))?;
                let dy = be.upload(&[1, m, n], &rnd(m * n, 5))?;
                let w = be.upload_weight(&[n, k], HostData::F16(&f16s(&rnd(n * k, 6))))?;
                let wf = be.upload_weight(&[n, k], HostData::F32(&rnd(n * k, 7)))?;
                let (dw, db) = be.linear_backward_weight(&dy, &x)?;
                out.push(be.download(&be.linear_backward(&dy, &w)?)?);
                out.push(be.download(&be.linear_backward(&dy, &wf)?)?);
                out.push(be.download(&dw)?);
                out.push(be.download(&db)?);
            }
            Ok(out)
        });
    }
}

#[test]
fn linear_shape_errors() {
    let be = gpu();
    let x = be.upload(&[4, 6], &rnd(24, 1)).unwrap();
    let w = be.upload(&[5, 7], &rnd(35, 1)).unwrap();
    assert!(be.linear(&x, &w, None).is_err());
    assert!(be.linear_backward(&x, &w).is_err());
    let w = be.upload(&[5, 6], &rnd(30, 1)).unwrap();
    let b = be.upload(&[4], &rnd(4, 1)).unwrap();
    assert!(be.linear(&x, &w, Some(&b)).is_err());
}

/// `linear_act` (the activation in the matmul's epilogue) against the CPU's linear then act, on
/// every path: the subgroup kernel with vec4 x (K = 64) and without (K = 67), f16 and f32
/// weights, every activation.
#[test]
fn linear_act_fuses_every_activation_on_every_path() {
    use contactgen::backend::Act;
    use contactgen::gpu::GpuBackend;
    use contactgen::ops::matmul::gpu::linear_act_with;
    use contactgen::HostData;
    let be = gpu();
    let cpu = contactgen::ops::CpuBackend;
    for p in paths() {
        for (m, k, n, f16) in [(37, 64, 45, true), (21, 67, 70, false)] {
            for act in [Act::Silu, Act::GeluTanh, Act::GeluErf, Act::Sigmoid] {
                let xs: Vec<f32> = rnd(m * k, 31).iter().map(|v| v * 4.0).collect();
                let ws = rnd(n * k, 32);
                let w16 = f16s(&ws);
                let wdata = || {
                    if f16 {
                        HostData::F16(&w16)
                    } else {
                        HostData::F32(&ws)
                    }
                };
                let bs = rnd(n, 33);
                let g: &GpuBackend = &be;
                let (x, w, b) = (
                    g.upload(&[1, m, k], &xs).unwrap(),
                    g.upload_weight(&[n, k], wdata()).unwrap(),
                    g.upload(&[n], &bs).unwrap(),
                );
                let got = g
                    .download(&linear_act_with(g, p, &x, &w, Some(&b), Some(act)).unwrap())
                    .unwrap();
                let (x, w, b) = (
                    cpu.upload(&[1, m, k], &xs).unwrap(),
                    cpu.upload_weight(&[n, k], wdata()).unwrap(),
                    cpu.upload(&[n], &bs).unwrap(),
                );
                let y = cpu.linear(&x, &w, Some(&b)).unwrap();
                let want = cpu.download(&cpu.act(act, &y).unwrap()).unwrap();
                common::assert_close(
                    &format!("linear_act {p:?} {act:?} m{m} k{k} n{n} f16 {f16}"),
                    &got,
                    &want,
                    1e-5,
                );
            }
        }
    }
}
