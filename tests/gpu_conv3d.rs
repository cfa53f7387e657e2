//! GPU vs CPU: conv3d K3P1 and K2S2 (odd channel counts, non-cubic volumes), input and weight
//! gradients, pixel shuffle / unshuffle. Tolerance 1e-5 normalised (f16 weights rounded the
//! same on both sides).
mod common;
mod gpu_support;
use contactgen::backend::Conv3dKind;
use gpu_support::{f16s, rnd};

#[test]
fn conv3d_forward_backward() {
    for kind in [Conv3dKind::K3P1, Conv3dKind::K2S2] {
        parity!(format!("conv3d {kind:?}"), 1e-5, |be| {
            // the kind is re-derived from a thread-local to keep the body generic
            let kind = KIND.with(|k| k.get());
            let (b, ci, co, d, h, w) = (2, 5, 3, 4, 6, 2);
            let k = kind.kernel();
            let x = be.upload(&[b, ci, d, h, w], &rnd(b * ci * d * h * w, 1))?;
            let wt = be.upload_weight(
                &[co, ci, k, k, k],
                HostData::F16(&f16s(&rnd(co * ci * k * k * k, 2))),
            )?;
            let bias = be.upload_weight(&[co], HostData::F32(&rnd(co, 3)))?;
            let y = be.conv3d(kind, &x, &wt, Some(&bias))?;
            let dy = be.upload(y.shape(), &rnd(y.numel(), 4))?;
            let dx = be.conv3d_backward(kind, &dy, &wt, x.shape())?;
            let (dw, db) = be.conv3d_backward_weight(kind, &dy, &x)?;
            Ok(vec![
                be.download(&y)?,
                be.download(&dx)?,
                be.download(&dw)?,
                be.download(&db)?,
            ])
        });
        KIND.with(|k| k.set(Conv3dKind::K2S2));
    }
}

thread_local! {
    static KIND: std::cell::Cell<Conv3dKind> = const { std::cell::Cell::new(Conv3dKind::K3P1) };
}

#[test]
fn pixel_shuffle_roundtrip() {
    parity!("pixel_shuffle3d / unshuffle", 0.0, |be| {
        let x = be.upload(&[2, 16, 3, 2, 5], &rnd(2 * 16 * 30, 5))?;
        let y = be.pixel_shuffle3d(&x)?;
        let z = be.pixel_unshuffle3d(&y)?;
        Ok(vec![be.download(&y)?, be.download(&z)?])
    });
}

#[test]
fn conv3d_shape_errors() {
    use contactgen::Backend;
    let be = gpu_support::gpu();
    let x = be.upload(&[1, 3, 3, 4, 4], &rnd(144, 1)).unwrap();
    let w = be.upload(&[2, 3, 2, 2, 2], &rnd(48, 1)).unwrap();
    assert!(be.conv3d(Conv3dKind::K2S2, &x, &w, None).is_err()); // odd depth
    assert!(be.conv3d(Conv3dKind::K3P1, &x, &w, None).is_err()); // wrong kernel size
    assert!(be.pixel_shuffle3d(&x).is_err());
}

#[test]
fn conv3d_k3p1_wide_rows() {
    // rows wider than two subgroups (partial x tiles), 19 output channels (partial channel
    // tile), f32 weights without bias, and f16 weights with bias at 8 channels
    parity!("conv3d K3P1 3->19 5x3x20 / 8->8 4^3", 1e-5, |be| {
        let (b, ci, co, d, h, w) = (1, 3, 19, 5, 3, 20);
        let x = be.upload(&[b, ci, d, h, w], &rnd(b * ci * d * h * w, 11))?;
        let wt = be.upload_weight(&[co, ci, 3, 3, 3], HostData::F32(&rnd(co * ci * 27, 12)))?;
        let y = be.conv3d(Conv3dKind::K3P1, &x, &wt, None)?;
        let dy = be.upload(y.shape(), &rnd(y.numel(), 13))?;
        let dx = be.conv3d_backward(Conv3dKind::K3P1, &dy, &wt, x.shape())?;
        let x2 = be.upload(&[2, 8, 4, 4, 4], &rnd(2 * 8 * 64, 14))?;
        let w2 = be.upload_weight(&[8, 8, 3, 3, 3], HostData::F16(&f16s(&rnd(8 * 8 * 27, 15))))?;
        let b2 = be.upload_weight(&[8], HostData::F16(&f16s(&rnd(8, 16))))?;
        let y2 = be.conv3d(Conv3dKind::K3P1, &x2, &w2, Some(&b2))?;
        let dx2 = be.conv3d_backward(Conv3dKind::K3P1, &y2, &w2, x2.shape())?;
        let x3 = be.upload(&[1, 32, 6, 5, 16], &rnd(32 * 480, 17))?;
        let w3 = be.upload_weight(
            &[16, 32, 3, 3, 3],
            HostData::F16(&f16s(&rnd(16 * 32 * 27, 18))),
        )?;
        let y3 = be.conv3d(Conv3dKind::K3P1, &x3, &w3, None)?;
        let dx3 = be.conv3d_backward(Conv3dKind::K3P1, &y3, &w3, x3.shape())?;
        Ok(vec![
            be.download(&y)?,
            be.download(&dx)?,
            be.download(&y2)?,
            be.download(&dx2)?,
            be.download(&y3)?,
            be.download(&dx3)?,
        ])
    });
}
