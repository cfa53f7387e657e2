//! GPU vs CPU: flash attention forward (awkward lengths incl. 1374 and 4112 keys, head dims 64,
//! 40, 128) and backward dq, dk, dv, with and without key bias. Tolerance 1e-5 normalised.
mod common;
mod gpu_support;
use gpu_support::rnd;

#[test]
fn attention_forward_cross_lengths() {
    parity!(
        "attention 77x1374 h2 d64 + 13x4112 h1 d40 bias",
        1e-5,
        |be| {
            let q = be.upload(&[1, 77, 128], &rnd(77 * 128, 1))?;
            let k = be.upload(&[1, 1374, 128], &rnd(1374 * 128, 2))?;
            let v = be.upload(&[1, 1374, 128], &rnd(1374 * 128, 3))?;
            let o1 = be.attention(&q, &k, &v, 2, None, 0.125)?;
            let q2 = be.upload(&[2, 13, 40], &rnd(2 * 13 * 40, 4))?;
            let k2 = be.upload(&[2, 4112, 40], &rnd(2 * 4112 * 40, 5))?;
            let v2 = be.upload(&[2, 4112, 40], &rnd(2 * 4112 * 40, 6))?;
            let bias: Vec<f32> = rnd(2 * 4112, 7).iter().map(|x| x * 4.0).collect();
            let bb = be.upload(&[2, 4112], &bias)?;
            let o2 = be.attention(&q2, &k2, &v2, 1, Some(&bb), 0.3)?;
            Ok(vec![be.download(&o1)?, be.download(&o2)?])
        }
    );
}

#[test]
fn attention_head_dim_128_and_small() {
    parity!("attention d128 / d8", 1e-5, |be| {
        let q = be.upload(&[1, 65, 256], &rnd(65 * 256, 8))?;
        let k = be.upload(&[1, 33, 256], &rnd(33 * 256, 9))?;
        let v = be.upload(&[1, 33, 256], &rnd(33 * 256, 10))?;
        let q2 = be.upload(&[1, 5, 24], &rnd(5 * 24, 11))?;
        let k2 = be.upload(&[1, 1, 24], &rnd(24, 12))?;
        let v2 = be.upload(&[1, 1, 24], &rnd(24, 13))?;
        Ok(vec![
            be.download(&be.attention(&q, &k, &v, 2, None, 0.088)?)?,
            be.download(&be.attention(&q2, &k2, &v2, 3, None, 0.35)?)?,
        ])
    });
}

/// Head dims 16 and 8 take the split-key P·V layout of the subgroup path on llvmpipe (lanes
/// split between keys and vec4 column groups); odd lengths, a bias, and fewer keys than lanes.
#[test]
fn attention_forward_small_head_dims() {
    parity!(
        "attention d16 h4 37x1374 bias / d8 h2 19x77 / d16 5x3",
        1e-5,
        |be| {
            let q = be.upload(&[2, 37, 64], &rnd(2 * 37 * 64, 21))?;
            let k = be.upload(&[2, 1374, 64], &rnd(2 * 1374 * 64, 22))?;
            let v = be.upload(&[2, 1374, 64], &rnd(2 * 1374 * 64, 23))?;
            let bias: Vec<f32> = rnd(2 * 1374, 24).iter().map(|x| x * 3.0).collect();
            let bb = be.upload(&[2, 1374], &bias)?;
            let q2 = be.upload(&[1, 19, 16], &rnd(19 * 16, 25))?;
            let k2 = be.upload(&[1, 77, 16], &rnd(77 * 16, 26))?;
            let v2 = be.upload(&[1, 77, 16], &rnd(77 * 16, 27))?;
            let q3 = be.upload(&[1, 5, 16], &rnd(5 * 16, 28))?;
            let k3 = be.upload(&[1, 3, 16], &rnd(3 * 16, 29))?;
            let v3 = be.upload(&[1, 3, 16], &rnd(3 * 16, 30))?;
            Ok(vec![
                be.download(&be.attention(&q, &k, &v, 4, Some(&bb), 0.25)?)?,
                be.download(&be.attention(&q2, &k2, &v2, 2, None, 0.35)?)?,
                be.download(&be.attention(&q3, &k3, &v3, 1, None, 0.25)?)?,
            ])
        }
    );
}

#[test]
fn attention_backward_parity() {
    parity!("attention_backward 33x77 h2 d16 bias", 1e-5, |be| {
        let (b, lq, lk, h, d) = (2, 33, 77, 2, 16);
        let q = be.upload(&[b, lq, h * d], &rnd(b * lq * h * d, 14))?;
        let k = be.upload(&[b, lk, h * d], &rnd(b * lk * h * d, 15))?;
        let v = be.upload(&[b, lk, h * d], &rnd(b * lk * h * d, 16))?;
        let dy = be.upload(&[b, lq, h * d], &rnd(b * lq * h * d, 17))?;
        let bias = be.upload(&[b, lk], &rnd(b * lk, 18))?;
        let (dq, dk, dv) = be.attention_backward(&q, &k, &v, h, Some(&bias), 0.25, &dy)?;
        let (dq2, dk2, dv2) = be.attention_backward(&q, &k, &v, h, None, 0.25, &dy)?;
        Ok(vec![
            be.download(&dq)?,
            be.download(&dk)?,
            be.download(&dv)?,
            be.download(&dq2)?,
            be.download(&dk2)?,
            be.download(&dv2)?,
        ])
    });
}

#[test]
fn attention_shape_errors() {
    use contactgen::Backend;
    let be = gpu_support::gpu();
    let q = be.upload(&[1, 4, 8], &rnd(32, 1)).unwrap();
    let k = be.upload(&[1, 5, 6], &rnd(30, 1)).unwrap();
    assert!(be.attention(&q, &k, &k, 2, None, 1.0).is_err());
    assert!(be.attention(&q, &q, &q, 3, None, 1.0).is_err());
    let big = be.upload(&[1, 2, 258], &rnd(516, 1)).unwrap();
    assert!(be.attention(&big, &big, &big, 1, None, 1.0).is_err());
}

#[test]
fn attention_backward_d64_long_keys() {
    parity!(
        "attention_backward 77x1374 h2 d64 bias + self 300x300 h1 d64",
        1e-5,
        |be| {
            let (lq, lk, h, d) = (77, 1374, 2, 64);
            let q = be.upload(&[1, lq, h * d], &rnd(lq * h * d, 21))?;
            let k = be.upload(&[1, lk, h * d], &rnd(lk * h * d, 22))?;
            let v = be.upload(&[1, lk, h * d], &rnd(lk * h * d, 23))?;
            let dy = be.upload(&[1, lq, h * d], &rnd(lq * h * d, 24))?;
            let bias: Vec<f32> = rnd(lk, 25).iter().map(|x| x * 3.0).collect();
            let bb = be.upload(&[1, lk], &bias)?;
            let (dq, dk, dv) = be.attention_backward(&q, &k, &v, h, Some(&bb), 0.125, &dy)?;
            let n = 300;
            let x = be.upload(&[1, n, 64], &rnd(n * 64, 26))?;
            let dy2 = be.upload(&[1, n, 64], &rnd(n * 64, 27))?;
            let (dq2, dk2, dv2) = be.attention_backward(&x, &x, &x, 1, None, 0.125, &dy2)?;
            Ok(vec![
                be.download(&dq)?,
                be.download(&dk)?,
                be.download(&dv)?,
                be.download(&dq2)?,
                be.download(&dk2)?,
                be.download(&dv2)?,
            ])
        }
    );
}
