//! GPU vs CPU: the stage-2 sparse ops (issue 17) on random inputs — the neighbour-table
//! submanifold conv and its input gradient (f32 and f16 weights, widths across the 64-wide
//! output tiles and the 16-wide inner steps, two samples), the row gather (absent rows), the
//! downsample pooling (upstream's Σ/(n + 1) mean and the plain sum) and its adjoint, the
//! per-sample GroupNorm, and the segment attention over windows of 1 to 150 rows. Tolerances
//! (normalised): 1e-5 where the GPU sums in another order (conv, norm, attention), 1e-6 for the
//! gathers and pools (same order, same reciprocal). Each case prints its measured error.
mod common;
mod gpu_support;
use contactgen::ops::sparse::{Downsample, Neighbours, SparseCoords};
use gpu_support::{f16s, rnd};

/// `parity!` that also prints each output's normalised error.
macro_rules! parity_report {
    ($what:expr, $tol:expr, |$be:ident| $body:block) => {{
        #[allow(unused_imports)]
        use contactgen::{Backend, HostData, TensorInfo};
        fn body<B: contactgen::Backend>($be: &B) -> contactgen::Result<Vec<Vec<f32>>> $body
        let g = body(&*gpu_support::gpu()).unwrap_or_else(|e| panic!("{} on GPU: {e}", $what));
        let c = body(&contactgen::ops::CpuBackend).unwrap_or_else(|e| panic!("{} on CPU: {e}", $what));
        assert_eq!(g.len(), c.len());
        for (i, (a, b)) in g.iter().zip(&c).enumerate() {
            let (e, _) = common::norm_err(a, b);
            eprintln!("{} output {i} ({} values): normalised error {e:.2e}", $what, b.len());
            common::assert_close(&format!("{} output {i}", $what), a, b, $tol);
        }
    }};
}

/// Seeded sites of two samples in a `side³` grid (density about `p`), batch-contiguous.
fn sites(side: i32, p: f32, seed: u64) -> SparseCoords {
    let r = rnd((2 * side * side * side) as usize, seed);
    let mut c = Vec::new();
    let mut i = 0;
    for b in 0..2 {
        for x in 0..side {
            for y in 0..side {
                for z in 0..side {
                    if (r[i] + 1.0) * 0.5 < p {
                        c.push([b, x, y, z]);
                    }
                    i += 1;
                }
            }
        }
    }
    SparseCoords::new(c, "sites").unwrap()
}

#[test]
fn subm_conv3_forward_and_input_gradient() {
    parity_report!(
        "subm_conv3 5→70 f16 + bias / 20→3 f32 / sparse 5→70",
        1e-5,
        |be| {
            let s = sites(7, 0.3, 1);
            let n = s.len();
            let nbr = be.upload_neighbours(&Neighbours::new(&s))?;
            let (ci, co) = (5, 70);
            let x = be.upload(&[n, ci], &rnd(n * ci, 2))?;
            let w = be.upload_weight(
                &[co, 3, 3, 3, ci],
                HostData::F16(&f16s(&rnd(co * 27 * ci, 3))),
            )?;
            let b = be.upload_weight(&[co], HostData::F16(&f16s(&rnd(co, 4))))?;
            let y = be.subm_conv3(&x, &w, Some(&b), &nbr)?;
            let dy = be.upload(&[n, co], &rnd(n * co, 5))?;
            let dx = be.subm_conv3_backward(&dy, &w, &nbr)?;
            let (ci2, co2) = (20, 3);
            let x2 = be.upload(&[n, ci2], &rnd(n * ci2, 6))?;
            let w2 =
                be.upload_weight(&[co2, 3, 3, 3, ci2], HostData::F32(&rnd(co2 * 27 * ci2, 7)))?;
            let y2 = be.subm_conv3(&x2, &w2, None, &nbr)?;
            let dx2 = be.subm_conv3_backward(&y2, &w2, &nbr)?;
            // very sparse sites: most neighbour offsets are absent from whole tiles (skipped)
            let s3 = sites(9, 0.04, 8);
            let n3 = s3.len();
            let nbr3 = be.upload_neighbours(&Neighbours::new(&s3))?;
            let x3 = be.upload(&[n3, ci], &rnd(n3 * ci, 9))?;
            let y3 = be.subm_conv3(&x3, &w, Some(&b), &nbr3)?;
            let dx3 = be.subm_conv3_backward(&y3, &w, &nbr3)?;
            Ok(vec![
                be.download(&y)?,
                be.download(&dx)?,
                be.download(&y2)?,
                be.download(&dx2)?,
                be.download(&y3)?,
                be.download(&dx3)?,
            ])
        }
    );
}

#[test]
fn gather_pool_and_unpool() {
    parity_report!("gather_rows / sparse_pool / sparse_unpool", 1e-6, |be| {
        let s = sites(6, 0.4, 11);
        let n = s.len();
        let c = 13;
        let x = be.upload(&[n, c], &rnd(n * c, 12))?;
        // a permutation-like gather with absent rows and repeats
        let idx: Vec<u32> = (0..n + 7)
            .map(|r| {
                if r % 5 == 3 {
                    u32::MAX
                } else {
                    ((r * 7) % n) as u32
                }
            })
            .collect();
        let g = be.gather_rows(&x, &be.upload_index(&idx)?)?;
        let ds = Downsample::new(&s, 2)?;
        let pool = be.upload_pooling(&ds)?;
        let m = be.sparse_pool(&x, &pool, true)?;
        let sum = be.sparse_pool(&x, &pool, false)?;
        let yc = be.upload(&[ds.counts.len(), c], &rnd(ds.counts.len() * c, 13))?;
        let um = be.sparse_unpool(&yc, &pool, true)?;
        let up = be.sparse_unpool(&yc, &pool, false)?;
        Ok(vec![
            be.download(&g)?,
            be.download(&m)?,
            be.download(&sum)?,
            be.download(&um)?,
            be.download(&up)?,
        ])
    });
}

#[test]
fn sparse_group_norm_per_sample() {
    parity_report!("sparse_group_norm 2 samples, 4/32 groups", 1e-5, |be| {
        let s = sites(6, 0.4, 21);
        let n = s.len();
        let mut off = vec![0usize];
        off.extend(s.ranges.iter().map(|r| r.end));
        let offsets = be.upload_offsets(&off)?;
        let c = 16;
        // an offset mean and a spread per channel, as activations have
        let xv: Vec<f32> = rnd(n * c, 22)
            .iter()
            .enumerate()
            .map(|(i, v)| 3.0 + v * (1.0 + (i % c) as f32 * 0.3))
            .collect();
        let x = be.upload(&[n, c], &xv)?;
        let w = be.upload_weight(&[c], HostData::F32(&rnd(c, 23)))?;
        let b = be.upload_weight(&[c], HostData::F16(&f16s(&rnd(c, 24))))?;
        let y = be.sparse_group_norm(&x, &offsets, 4, Some(&w), Some(&b), 1e-5)?;
        let c2 = 64;
        let x2 = be.upload(&[n, c2], &rnd(n * c2, 25))?;
        let y2 = be.sparse_group_norm(&x2, &offsets, 32, None, None, 1e-5)?;
        Ok(vec![be.download(&y)?, be.download(&y2)?])
    });
}

#[test]
fn segment_attention_over_windows() {
    parity_report!("segment_attention h2 d8 / h3 d64", 1e-5, |be| {
        // windows of 1, 150, 7, 0 (empty) and 40 rows
        let lens = [1usize, 150, 7, 0, 40];
        let mut off = vec![0usize];
        for l in lens {
            off.push(off[off.len() - 1] + l);
        }
        let n = off[off.len() - 1];
        let offsets = be.upload_offsets(&off)?;
        let mut out = Vec::new();
        for (heads, d, seed) in [(2usize, 8usize, 31u64), (3, 64, 41)] {
            let c = heads * d;
            let q = be.upload(&[n, c], &rnd(n * c, seed))?;
            let k = be.upload(&[n, c], &rnd(n * c, seed + 1))?;
            let v = be.upload(&[n, c], &rnd(n * c, seed + 2))?;
            let scale = 2.0 / (d as f32).sqrt();
            out.push(be.download(&be.segment_attention(&q, &k, &v, &offsets, heads, scale)?)?);
        }
        Ok(out)
    });
}

#[test]
fn sparse_ops_refuse_bad_shapes() {
    use contactgen::Backend;
    let gpu = gpu_support::gpu();
    let be = &*gpu;
    let cpu = contactgen::ops::CpuBackend;
    let s = sites(4, 0.5, 51);
    let n = s.len();
    let x = be.upload(&[n, 4], &rnd(n * 4, 52)).unwrap();
    let w = be.upload(&[3, 3, 3, 3, 5], &rnd(3 * 27 * 5, 53)).unwrap();
    let nbr = be.upload_neighbours(&Neighbours::new(&s)).unwrap();
    let bad_nbr = be.upload(&[n, 26], &vec![0.0; n * 26]).unwrap();
    let w4 = be.upload(&[3, 3, 3, 3, 4], &rnd(3 * 27 * 4, 54)).unwrap();
    for e in [
        be.subm_conv3(&x, &w, None, &nbr).err(),      // Ci 5 vs x's 4
        be.subm_conv3(&x, &w4, None, &bad_nbr).err(), // table not [N, 27]
        be.subm_conv3_backward(&x, &w4, &nbr).err(),  // dy width 4 ≠ Co 3
        be.segment_attention(&x, &x, &x, &be.upload_offsets(&[0, n]).unwrap(), 3, 1.0)
            .err(), // 4 channels, 3 heads
    ] {
        let e = e.expect("an error");
        assert!(matches!(e, contactgen::Error::Shape { .. }), "{e}");
    }
    // the CPU reference also refuses indices that are not rows
    let xc = cpu.upload(&[3, 2], &[0.0; 6]).unwrap();
    let idx = cpu.upload(&[2], &[1.0, 3.0]).unwrap();
    let shape_err = |r: contactgen::Result<contactgen::ops::CpuTensor>| {
        matches!(r, Err(contactgen::Error::Shape { .. }))
    };
    assert!(shape_err(cpu.gather_rows(&xc, &idx)));
    let idx = cpu.upload(&[1], &[0.5]).unwrap();
    assert!(shape_err(cpu.gather_rows(&xc, &idx)));
    // offsets must rise from 0 to N
    assert!(cpu.upload_offsets(&[1, 3]).is_err());
    assert!(cpu.upload_offsets(&[0, 3, 2]).is_err());
    let off = cpu.upload(&[2], &[0.0, 2.0]).unwrap();
    assert!(shape_err(
        cpu.sparse_group_norm(&xc, &off, 1, None, None, 1e-5)
    ));
}

/// spconv's kernel-size-1 conv (its `[Co, 1, 1, 1, Ci]` weight memory read as `M [Ci, Co]`) as
/// the decoder runs it: [`contactgen::Backend::linear`] with `Mᵀ [Co, Ci]` uploaded, on both
/// backends, against the CPU reference `spconv_1x1` (f16 weights; tolerance 1e-5).
#[test]
fn spconv_1x1_is_a_linear_with_the_transposed_weight() {
    use contactgen::ops::sparse::spconv_1x1;
    use contactgen::{Backend, HostData};
    let (n, ci, co) = (37, 24, 10);
    let x = rnd(n * ci, 61);
    let w: Vec<f32> = f16s(&rnd(co * ci, 62)).iter().map(|v| v.to_f32()).collect();
    let b = rnd(co, 63);
    let want = spconv_1x1(&x, ci, &w, Some(&b), co).unwrap();
    let wt: Vec<half::f16> = (0..co * ci)
        .map(|k| half::f16::from_f32(w[(k % ci) * co + k / ci]))
        .collect();
    fn run<B: Backend>(
        be: &B,
        x: &[f32],
        wt: &[half::f16],
        b: &[f32],
        dims: (usize, usize, usize),
    ) -> Vec<f32> {
        let (n, ci, co) = dims;
        let xt = be.upload(&[n, ci], x).unwrap();
        let w = be.upload_weight(&[co, ci], HostData::F16(wt)).unwrap();
        let bb = be.upload_weight(&[co], HostData::F32(b)).unwrap();
        be.download(&be.linear(&xt, &w, Some(&bb)).unwrap())
            .unwrap()
    }
    for (name, got) in [
        (
            "cpu",
            run(&contactgen::ops::CpuBackend, &x, &wt, &b, (n, ci, co)),
        ),
        ("gpu", run(&*gpu_support::gpu(), &x, &wt, &b, (n, ci, co))),
    ] {
        let (e, _) = common::norm_err(&got, &want);
        eprintln!("spconv 1x1 as linear on {name}: normalised error {e:.2e}");
        common::assert_close(&format!("spconv 1x1 on {name}"), &got, &want, 1e-5);
    }
}

/// An adapter that binds at most 1 MiB (as llvmpipe's 128 MiB binds too little for the
/// full-size mesh decoder's last level): the sparse ops on oversized tensors fall back to the
/// CPU reference and the row-local ops run in chunks, so the fixture decoder still matches
/// upstream at the GPU tolerance (1e-3), with the same output sites.
#[test]
fn mesh_decoder_beyond_the_binding_limit_matches_upstream() {
    use contactgen::models::slat_mesh_decoder::SLatMeshDecoder;
    use contactgen::weights::safetensors::SafeTensors;
    let be = gpu_support::gpu();
    be.set_binding_limit(Some(1 << 20));
    let dir = common::fixture("stage2");
    let m = SLatMeshDecoder::open(&*be, &dir.join("tiny_mesh_dec")).unwrap();
    let inp = SafeTensors::open(&dir.join("tiny_mesh_dec.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_mesh_dec.expected.safetensors")).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let coords = SparseCoords::from_flat(&ints(&inp, "coords"), "coords").unwrap();
    let out = m.forward(&*be, &coords, &inp.tensor("x").unwrap().to_f32());
    be.set_binding_limit(None);
    let out = out.unwrap();
    let flat: Vec<i32> = out.coords.coords.iter().flatten().copied().collect();
    assert_eq!(flat, ints(&exp, "out_coords"));
    let want = exp.tensor("out_feats").unwrap().to_f32();
    eprintln!(
        "binding limit 1 MiB: out_feats normalised error {:.2e}",
        common::norm_err(&out.feats, &want).0
    );
    common::assert_close("out_feats (1 MiB bindings)", &out.feats, &want, 1e-3);
}
