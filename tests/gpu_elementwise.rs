//! GPU vs CPU: elementwise and layout families (tolerance 1e-5 normalised).
mod common;
mod gpu_support;
use contactgen::backend::Act;
use gpu_support::rnd;

#[test]
fn binary_ops_and_scale() {
    parity!("add/axpby/mul/scale [3,77,13]", 1e-5, |be| {
        let a = be.upload(&[3, 77, 13], &rnd(3 * 77 * 13, 1))?;
        let b = be.upload(&[3, 77, 13], &rnd(3 * 77 * 13, 2))?;
        let bs = be.upload(&[13], &rnd(13, 3))?;
        let bs2 = be.upload(&[77, 13], &rnd(77 * 13, 4))?;
        Ok(vec![
            be.download(&be.add(&a, &b)?)?,
            be.download(&be.add(&a, &bs)?)?,
            be.download(&be.add(&a, &bs2)?)?,
            be.download(&be.axpby(0.7, &a, -1.3, &b)?)?,
            be.download(&be.mul(&a, &b)?)?,
            be.download(&be.scale(&a, 2.5)?)?,
        ])
    });
}

#[test]
fn activations_and_derivatives() {
    parity!("act / act_backward", 1e-5, |be| {
        let xs: Vec<f32> = rnd(1001, 5).iter().map(|v| v * 9.0).collect();
        let x = be.upload(&[1001], &xs)?;
        let dy = be.upload(&[1001], &rnd(1001, 6))?;
        let mut out = Vec::new();
        for a in [Act::Silu, Act::GeluTanh, Act::GeluErf, Act::Sigmoid] {
            out.push(be.download(&be.act(a, &x)?)?);
            out.push(be.download(&be.act_backward(a, &x, &dy)?)?);
        }
        Ok(out)
    });
}

#[test]
fn modulate_gates_and_dot() {
    parity!("modulate / gated residual", 1e-5, |be| {
        let (b, l, c) = (2, 77, 19);
        let x = be.upload(&[b, l, c], &rnd(b * l * c, 7))?;
        let h = be.upload(&[b, l, c], &rnd(b * l * c, 8))?;
        let sh = be.upload(&[b, c], &rnd(b * c, 9))?;
        let sc = be.upload(&[b, c], &rnd(b * c, 10))?;
        Ok(vec![
            be.download(&be.modulate(&x, &sh, &sc)?)?,
            be.download(&be.modulate_backward(&x, &sc)?)?,
            be.download(&be.gated_residual(&x, &sh, &h)?)?,
            be.download(&be.gate_backward(&x, &sc)?)?,
            vec![be.dot(&x, &h)?],
        ])
    });
}

#[test]
fn big_dot_reduction() {
    parity!("dot of 300001", 1e-5, |be| {
        let a = be.upload(&[300001], &rnd(300001, 11))?;
        let b = be.upload(&[300001], &rnd(300001, 12))?;
        Ok(vec![vec![be.dot(&a, &b)?]])
    });
}

#[test]
fn layout_ops() {
    parity!("transpose/slice/concat", 0.0, |be| {
        let x = be.upload(&[2, 37, 53], &rnd(2 * 37 * 53, 13))?;
        let y = be.upload(&[2, 37, 7], &rnd(2 * 37 * 7, 14))?;
        let t = be.transpose_last2(&x)?;
        let s = be.slice_last(&x, 11, 29)?;
        let c = be.concat_last(&[&x, &y, &s])?;
        let r = be.reshape(&t, &[2 * 53, 37])?;
        Ok(vec![
            be.download(&t)?,
            be.download(&s)?,
            be.download(&c)?,
            be.download(&r)?,
        ])
    });
}

#[test]
fn shape_errors_are_err() {
    use contactgen::Backend;
    let be = gpu_support::gpu();
    let a = be.upload(&[4, 5], &rnd(20, 1)).unwrap();
    let b = be.upload(&[5, 4], &rnd(20, 2)).unwrap();
    assert!(be.mul(&a, &b).is_err());
    assert!(be.add(&a, &be.upload(&[4], &rnd(4, 3)).unwrap()).is_err());
    assert!(be.slice_last(&a, 3, 3).is_err());
    assert!(be.reshape(&a, &[3, 7]).is_err());
    assert!(be.upload(&[3, 3], &rnd(8, 1)).is_err());
}

#[test]
fn oversized_requests_are_err() {
    use contactgen::Backend;
    let be = gpu_support::gpu();
    // beyond max_buffer_size
    let e = be
        .zeros(&[1 << 20, 1 << 12])
        .expect_err("16 GiB request must fail");
    assert!(e.to_string().contains("max_buffer_size"), "{e}");
    // overflowing element count
    assert!(be.zeros(&[usize::MAX / 2, 4]).is_err());
    // a tensor larger than one storage binding: the op must say so, not panic
    let maxb = be.max_binding() as usize;
    let n = maxb / 4 + 64;
    if (n as u64) * 4 <= be.ctx.limits.max_buffer_size {
        let x = be.zeros(&[n]).unwrap();
        let e = be.scale(&x, 2.0).expect_err("oversized binding must fail");
        assert!(
            e.to_string().contains("max_storage_buffer_binding_size"),
            "{e}"
        );
    }
}

#[test]
fn upload_into_a_reused_buffer_keeps_pending_work_correct() {
    use contactgen::Backend;
    let be = gpu_support::gpu();
    let d1 = gpu_support::rnd(1000, 41);
    let d2 = gpu_support::rnd(1000, 42);
    be.sync().unwrap();
    let (now0, _) = be.memory_stats().unwrap();
    let a = be.upload(&[1000], &d1).unwrap();
    let b = be.scale(&a, 2.0).unwrap(); // recorded, not yet submitted
    drop(a); // its buffer goes back to the pool while the scale still has to read it
    let c = be.upload(&[1000], &d2).unwrap(); // reuses that buffer
    let (now1, _) = be.memory_stats().unwrap();
    let want: Vec<f32> = d1.iter().map(|v| v * 2.0).collect();
    assert_eq!(
        be.download(&b).unwrap(),
        want,
        "pending work saw the new upload"
    );
    assert_eq!(be.download(&c).unwrap(), d2);
    // a and c shared one buffer: only b's buffer (and at most a's, if the pool was cold) is new
    assert!(
        now1 - now0 <= 2 * 4096,
        "uploads grew device memory by {}",
        now1 - now0
    );
    drop(c);
    for _ in 0..50 {
        let t = be.upload(&[1000], &d2).unwrap();
        drop(t);
    }
    let (now2, _) = be.memory_stats().unwrap();
    assert_eq!(now2, now1, "repeated uploads must reuse pooled buffers");
}

#[test]
fn batch_slice_and_concat() {
    parity!("slice_batch / concat_batch", 0.0, |be| {
        let x = be.upload(&[3, 2, 5], &rnd(30, 21))?;
        let y = be.upload(&[1, 2, 5], &rnd(10, 22))?;
        let mid = be.slice_batch(&x, 1, 2)?;
        assert_eq!(mid.shape(), &[2, 2, 5]);
        let cat = be.concat_batch(&[&y, &mid, &y])?;
        assert_eq!(cat.shape(), &[4, 2, 5]);
        // out of range, empty, and mismatched trailing dims are refused
        assert!(be.slice_batch(&x, 2, 2).is_err());
        assert!(be.slice_batch(&x, 0, 0).is_err());
        let z = be.upload(&[1, 5, 2], &rnd(10, 23))?;
        assert!(be.concat_batch(&[&x, &z]).is_err());
        Ok(vec![be.download(&mid)?, be.download(&cat)?])
    });
    // the values themselves: rows 1..3 of x, and y | x[1..3] | y
    let r = rnd(30, 21);
    let y = rnd(10, 22);
    let be = contactgen::ops::CpuBackend;
    use contactgen::Backend;
    let x = be.upload(&[3, 2, 5], &r).unwrap();
    let got = be.download(&be.slice_batch(&x, 1, 2).unwrap()).unwrap();
    assert_eq!(got, r[10..30].to_vec());
    let yt = be.upload(&[1, 2, 5], &y).unwrap();
    let cat = be
        .concat_batch(&[&yt, &be.slice_batch(&x, 1, 2).unwrap()])
        .unwrap();
    let want: Vec<f32> = y.iter().chain(&r[10..30]).copied().collect();
    assert_eq!(be.download(&cat).unwrap(), want);
}

/// Generated kernel sources are built once per key and shared after (the unrolled kernels'
/// text is not rebuilt on every dispatch); another key builds its own.
#[test]
fn generated_sources_are_built_once_per_key() {
    let be = gpu_support::gpu();
    let built = std::cell::Cell::new(0);
    let make = |s: &str| {
        built.set(built.get() + 1);
        s.to_string()
    };
    let a = be.generated("test source a", || make("fn a() {}"));
    let a2 = be.generated("test source a", || make("fn other() {}"));
    let b = be.generated("test source b", || make("fn b() {}"));
    assert_eq!(built.get(), 2);
    assert!(std::rc::Rc::ptr_eq(&a, &a2));
    assert_eq!((&*a2, &*b), ("fn a() {}", "fn b() {}"));
}
