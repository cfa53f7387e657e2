//! CPU reference of the elementwise and layout families: values, activation derivatives against
//! finite differences, erf accuracy, shape errors.

#![allow(clippy::needless_range_loop, clippy::identity_op)]

mod ops_cpu_support;

use contactgen::backend::Act;
use contactgen::ops::{elementwise, CpuBackend};
use contactgen::{Backend, Error};
use ops_cpu_support::*;

#[test]
fn erf_matches_known_values() {
    // reference values of erf / erfc (well-known tables)
    let cases = [
        (0.1, 0.112_462_916_018_284_9),
        (0.5, 0.520_499_877_813_046_5),
        (1.0, 0.842_700_792_949_714_9),
        (2.0, 0.995_322_265_018_952_7),
        (-1.5, -0.966_105_146_475_310_7),
    ];
    for (x, want) in cases {
        let e = (elementwise::erf(x) - want).abs();
        assert!(e < 1e-13, "erf({x}) error {e:e}");
    }
    let tails = [
        (3.0, 2.209_049_699_858_544e-5),
        (5.0, 1.537_459_794_428_035e-12),
        (2.5, 4.069_520_174_449_59e-4),
        (1.0, 0.157_299_207_050_285_1),
    ];
    for (x, want) in tails {
        let e = (elementwise::erfc(x) - want).abs() / want;
        assert!(e < 1e-9, "erfc({x}) relative error {e:e}");
    }
}

#[test]
fn activations_values_and_derivatives() {
    // exact values at a few points (f64 formulas)
    let x = 0.7f64;
    let s = 1.0 / (1.0 + (-x).exp());
    let gt =
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh());
    let ge = 0.5 * x * (1.0 + elementwise::erf(x / 2f64.sqrt()));
    for (act, want) in [
        (Act::Silu, x * s),
        (Act::Sigmoid, s),
        (Act::GeluTanh, gt),
        (Act::GeluErf, ge),
    ] {
        let got = elementwise::act_value(act, x as f32) as f64;
        assert!(
            (got - want).abs() < 1e-6,
            "{act:?}(0.7) = {got}, want {want}"
        );
    }
    // GELU-erf of a negative argument keeps relative accuracy: gelu(−6) = −6·Φ(−6)
    let g6 = elementwise::act_value(Act::GeluErf, -6.0) as f64;
    let want = -6.0 * 0.5 * elementwise::erfc(6.0 / 2f64.sqrt());
    assert!(((g6 - want) / want).abs() < 1e-6, "{g6} vs {want}");
    // Φ(−6) = 9.865876450377e-10 (normal table)
    assert!(
        ((want - -5.919_525_870_226e-9) / want).abs() < 1e-9,
        "{want}"
    );
    // large |x| does not overflow
    assert_eq!(elementwise::act_value(Act::Sigmoid, -200.0), 0.0);
    assert_eq!(elementwise::act_value(Act::Silu, 200.0), 200.0);

    let cpu = CpuBackend;
    let xv: Vec<f32> = rand_vec(1, 64).iter().map(|v| v * 4.0).collect();
    let seed = rand_vec(2, 64);
    let xt = up(&[8, 8], &xv);
    let dy = up(&[8, 8], &seed);
    for act in [Act::Silu, Act::Sigmoid, Act::GeluTanh, Act::GeluErf] {
        let dx = cpu.act_backward(act, &xt, &dy).unwrap();
        check_grad(&format!("{act:?}'"), &xv, &dx.data, 1e-2, 64, 1e-3, |v| {
            weighted(&seed, &elementwise::act(act, v))
        });
    }
}

#[test]
fn binary_ops_and_broadcast() {
    let cpu = CpuBackend;
    let a = rand_t(10, &[2, 3, 4]);
    let b = rand_t(11, &[3, 4]);
    let y = cpu.add(&a, &b).unwrap();
    for i in 0..24 {
        assert_eq!(y.data[i], a.data[i] + b.data[i % 12]);
    }
    let c = rand_t(12, &[2, 3, 4]);
    assert_eq!(cpu.add(&a, &c).unwrap().data[5], a.data[5] + c.data[5]);
    let y = cpu.axpby(2.0, &a, -0.5, &c).unwrap();
    assert_eq!(y.data[7], 2.0 * a.data[7] - 0.5 * c.data[7]);
    assert_eq!(cpu.mul(&a, &c).unwrap().data[3], a.data[3] * c.data[3]);
    assert_eq!(cpu.scale(&a, 3.0).unwrap().data[9], a.data[9] * 3.0);
    let d = cpu.dot(&a, &c).unwrap() as f64;
    let want: f64 = a
        .data
        .iter()
        .zip(c.data.iter())
        .map(|(x, y)| *x as f64 * *y as f64)
        .sum();
    assert!((d - want).abs() < 1e-6);
    assert!(matches!(
        cpu.add(&a, &rand_t(13, &[4, 4])),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(cpu.mul(&a, &b), Err(Error::Shape { .. })));
    assert!(matches!(cpu.dot(&a, &b), Err(Error::Shape { .. })));
}

#[test]
fn modulate_and_gated_residual() {
    let cpu = CpuBackend;
    let (bsz, l, c) = (2, 3, 4);
    let x = rand_t(20, &[bsz, l, c]);
    let shift = rand_t(21, &[bsz, c]);
    let scale = rand_t(22, &[bsz, c]);
    let y = cpu.modulate(&x, &shift, &scale).unwrap();
    let i = (1 * l + 2) * c + 3; // b = 1, t = 2, c = 3
    assert_eq!(
        y.data[i],
        x.data[i] * (1.0 + scale.data[4 + 3]) + shift.data[4 + 3]
    );
    let seed = rand_vec(23, bsz * l * c);
    let dy = up(&[bsz, l, c], &seed);
    let dx = cpu.modulate_backward(&dy, &scale).unwrap();
    let (sh, sc) = (shift.data.to_vec(), scale.data.to_vec());
    check_grad("modulate dx", &x.data, &dx.data, 1e-2, 100, 1e-4, |v| {
        weighted(&seed, &elementwise::modulate(v, bsz, l, c, &sh, &sc))
    });
    let h = rand_t(24, &[bsz, l, c]);
    let gate = rand_t(25, &[bsz, c]);
    let r = cpu.gated_residual(&x, &gate, &h).unwrap();
    assert_eq!(r.data[i], x.data[i] + gate.data[7] * h.data[i]);
    let dh = cpu.gate_backward(&dy, &gate).unwrap();
    let (xd, gd) = (x.data.to_vec(), gate.data.to_vec());
    check_grad(
        "gated_residual dh",
        &h.data,
        &dh.data,
        1e-2,
        100,
        1e-4,
        |v| weighted(&seed, &elementwise::gated_residual(&xd, bsz, l, c, &gd, v)),
    );
    // [B, 1, C] vectors are accepted as well
    let s3 = cpu.reshape(&shift, &[bsz, 1, c]).unwrap();
    assert_eq!(cpu.modulate(&x, &s3, &scale).unwrap().data[..], y.data[..]);
    let bad = rand_t(26, &[bsz, c + 1]);
    let e = cpu.modulate(&x, &bad, &scale).unwrap_err();
    assert!(e.to_string().contains("modulate"), "{e}");
    assert!(matches!(
        cpu.gated_residual(&x, &gate, &bad),
        Err(Error::Shape { .. })
    ));
}

#[test]
fn layout_ops() {
    let cpu = CpuBackend;
    let x = up(&[2, 3, 4], &(0..24).map(|v| v as f32).collect::<Vec<_>>());
    let t = cpu.transpose_last2(&x).unwrap();
    assert_eq!(t.shape, vec![2, 4, 3]);
    assert_eq!(t.data[(1 * 4 + 2) * 3 + 1], x.data[(1 * 3 + 1) * 4 + 2]);
    let back = cpu.transpose_last2(&t).unwrap();
    assert_eq!(&back.data[..], &x.data[..]);
    let s = cpu.slice_last(&x, 1, 2).unwrap();
    assert_eq!(s.shape, vec![2, 3, 2]);
    assert_eq!(&s.data[..4], &[1.0, 2.0, 5.0, 6.0]);
    let s2 = cpu.slice_last(&x, 3, 1).unwrap();
    let cat = cpu
        .concat_last(&[&cpu.slice_last(&x, 0, 1).unwrap(), &s, &s2])
        .unwrap();
    assert_eq!(cat.shape, x.shape);
    assert_eq!(&cat.data[..], &x.data[..]);
    assert!(matches!(cpu.slice_last(&x, 3, 2), Err(Error::Shape { .. })));
    let y = rand_t(1, &[2, 4, 4]);
    assert!(matches!(
        cpu.concat_last(&[&x, &y]),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(cpu.concat_last(&[]), Err(Error::Shape { .. })));
    let v = rand_t(2, &[5]);
    assert!(matches!(cpu.transpose_last2(&v), Err(Error::Shape { .. })));
}
