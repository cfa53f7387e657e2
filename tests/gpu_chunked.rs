//! Ops on tensors larger than one storage binding: with a lowered binding limit
//! (`GpuBackend::set_binding_limit`) every split op must give the same result as the unsplit
//! kernel (exactly, except where chunked reductions sum partials in another order: 1e-5
//! normalised), and ops without a split must still refuse with a clear error.

mod common;
mod gpu_support;

use common::assert_close;
use contactgen::backend::{Act, HostData};
use contactgen::gpu::{GpuBackend, GpuTensor};
use contactgen::Backend;
use gpu_support::{f16s, gpu, rnd};

/// Run `f` with the adapter's own limit and with a `limit`-byte one; compare every output.
fn both(
    be: &GpuBackend,
    what: &str,
    limit: u64,
    tol: f32,
    f: &dyn Fn(&GpuBackend) -> contactgen::Result<Vec<GpuTensor>>,
) {
    be.set_binding_limit(None);
    let full: Vec<Vec<f32>> = f(be)
        .unwrap()
        .iter()
        .map(|t| be.download(t).unwrap())
        .collect();
    be.set_binding_limit(Some(limit));
    let split = f(be);
    be.set_binding_limit(None);
    let split: Vec<Vec<f32>> = split
        .unwrap_or_else(|e| panic!("{what} with a {limit}-byte binding limit: {e}"))
        .iter()
        .map(|t| be.download(t).unwrap())
        .collect();
    assert_eq!(full.len(), split.len());
    for (i, (a, b)) in split.iter().zip(&full).enumerate() {
        assert_close(&format!("{what} output {i} (split vs whole)"), a, b, tol);
    }
}

const LIMIT: u64 = 48 * 1024;

#[test]
fn row_local_ops_split_into_chunks() {
    let be = gpu();
    // 2·77 rows × 301 columns ≈ 185 KB per tensor, odd widths: chunks start unaligned
    let (b, l, c) = (2, 77, 301);
    let n = b * l * c;
    let x = be.upload(&[b, l, c], &rnd(n, 1)).unwrap();
    let y = be.upload(&[b, l, c], &rnd(n, 2)).unwrap();
    let w = be
        .upload_weight(&[64, c], HostData::F16(&f16s(&rnd(64 * c, 3))))
        .unwrap();
    let bias = be.upload(&[64], &rnd(64, 4)).unwrap();
    let g = be.upload(&[c], &rnd(c, 5)).unwrap();
    let gb = be.upload(&[c], &rnd(c, 6)).unwrap();
    both(&be, "add/mul/axpby/scale", LIMIT, 0.0, &|be| {
        Ok(vec![
            be.add(&x, &y)?,
            be.mul(&x, &y)?,
            be.axpby(0.5, &x, -2.0, &y)?,
            be.scale(&x, 3.0)?,
        ])
    });
    both(&be, "act / act_backward", LIMIT, 0.0, &|be| {
        Ok(vec![
            be.act(Act::GeluTanh, &x)?,
            be.act_backward(Act::Silu, &x, &y)?,
        ])
    });
    both(&be, "layer_norm (+backward)", LIMIT, 0.0, &|be| {
        Ok(vec![
            be.layer_norm(&x, Some(&g), Some(&gb), 1e-6)?,
            be.layer_norm_backward(&x, Some(&g), &y, 1e-6)?,
        ])
    });
    both(&be, "layer_norm_backward_weight", LIMIT, 1e-5, &|be| {
        let (dw, db) = be.layer_norm_backward_weight(&x, &y, 1e-6)?;
        Ok(vec![dw, db])
    });
    both(&be, "linear (f16 weights, bias)", LIMIT, 0.0, &|be| {
        Ok(vec![be.linear(&x, &w, Some(&bias))?])
    });
    let dy = be.upload(&[b, l, 32], &rnd(b * l * 32, 7)).unwrap();
    let w32 = be.upload(&[32, c], &rnd(32 * c, 8)).unwrap();
    both(&be, "linear_backward", LIMIT, 0.0, &|be| {
        Ok(vec![be.linear_backward(&dy, &w32)?])
    });
    both(&be, "linear_backward_weight", LIMIT, 1e-5, &|be| {
        let (dw, db) = be.linear_backward_weight(&dy, &x)?;
        Ok(vec![dw, db])
    });
    // one batch element with [1, C] modulation and gate
    let x1 = be.upload(&[1, 2 * l, c], &rnd(n, 9)).unwrap();
    let h1 = be.upload(&[1, 2 * l, c], &rnd(n, 10)).unwrap();
    let sh = be.upload(&[1, c], &rnd(c, 11)).unwrap();
    let sc = be.upload(&[1, c], &rnd(c, 12)).unwrap();
    both(&be, "modulate / gated_residual", LIMIT, 0.0, &|be| {
        Ok(vec![
            be.modulate(&x1, &sh, &sc)?,
            be.gated_residual(&x1, &sc, &h1)?,
        ])
    });
    // head L2 norm: 4 heads of 32
    let xh = be
        .upload(&[b, l * 3, 128], &rnd(b * l * 3 * 128, 13))
        .unwrap();
    let dyh = be
        .upload(&[b, l * 3, 128], &rnd(b * l * 3 * 128, 14))
        .unwrap();
    let gam = be.upload(&[4, 32], &rnd(128, 15)).unwrap();
    both(&be, "head_l2_norm (+backward)", 16 * 1024, 0.0, &|be| {
        Ok(vec![
            be.head_l2_norm(&xh, &gam)?,
            be.head_l2_norm_backward(&xh, &gam, &dyh)?,
        ])
    });
}

#[test]
fn attention_splits_by_batch_and_query_rows() {
    let be = gpu();
    // q 2×333×64 f32 = 170 KB; keys 2×137×64 = 70 KB (35 KB per batch element)
    let (b, lq, lk, c, heads) = (2, 333, 137, 64, 4);
    let q = be.upload(&[b, lq, c], &rnd(b * lq * c, 21)).unwrap();
    let k = be.upload(&[b, lk, c], &rnd(b * lk * c, 22)).unwrap();
    let v = be.upload(&[b, lk, c], &rnd(b * lk * c, 23)).unwrap();
    let kb = be.upload(&[b, lk], &rnd(b * lk, 24)).unwrap();
    both(&be, "attention with key bias", LIMIT, 0.0, &|be| {
        Ok(vec![be.attention(&q, &k, &v, heads, Some(&kb), 0.125)?])
    });
    both(&be, "attention", LIMIT, 0.0, &|be| {
        Ok(vec![be.attention(&q, &k, &v, heads, None, 0.125)?])
    });
}

#[test]
fn unsplittable_ops_refuse_with_a_clear_error() {
    let be = gpu();
    let x = be.upload(&[64, 300], &rnd(64 * 300, 31)).unwrap();
    be.set_binding_limit(Some(16 * 1024));
    let e = be.transpose_last2(&x).map(|_| ());
    // keys of one batch element larger than a binding cannot be split either
    let q = be.upload(&[1, 8, 64], &rnd(512, 32)).unwrap();
    let k = be.upload(&[1, 100, 64], &rnd(6400, 33)).unwrap();
    let ea = be.attention(&q, &k, &k, 4, None, 0.125).map(|_| ());
    // a single row wider than the limit
    let wide = be.upload(&[2, 5000], &rnd(10000, 34)).unwrap();
    let ew = be.scale(&wide, 2.0).map(|_| ());
    be.set_binding_limit(None);
    let e = e.expect_err("transpose of an oversized tensor must fail");
    assert!(
        e.to_string().contains("max_storage_buffer_binding_size")
            && e.to_string().contains("transpose"),
        "{e}"
    );
    let ea = ea.expect_err("oversized keys must fail");
    assert!(ea.to_string().contains("attention"), "{ea}");
    let ew = ew.expect_err("a row wider than a binding must fail");
    assert!(
        ew.to_string().contains("scale") && ew.to_string().contains("cannot be split"),
        "{ew}"
    );
}
