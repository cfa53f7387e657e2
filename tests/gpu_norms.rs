//! GPU vs CPU: norms and embeddings (tolerance 1e-5 normalised; f16 weights rounded the same on
//! both sides).
mod common;
mod gpu_support;
use gpu_support::{f16s, rnd};

#[test]
fn layer_norm_all_variants() {
    parity!("layer_norm", 1e-5, |be| {
        let (r, c) = (77, 203);
        let xs: Vec<f32> = rnd(r * c, 1).iter().map(|v| v * 3.0 + 0.5).collect();
        let x = be.upload(&[1, r, c], &xs)?;
        let w = be.upload_weight(&[c], HostData::F16(&f16s(&rnd(c, 2))))?;
        let b = be.upload_weight(&[c], HostData::F32(&rnd(c, 3)))?;
        let dy = be.upload(&[1, r, c], &rnd(r * c, 4))?;
        let (dw, db) = be.layer_norm_backward_weight(&x, &dy, 1e-6)?;
        Ok(vec![
            be.download(&be.layer_norm(&x, None, None, 1e-6)?)?,
            be.download(&be.layer_norm(&x, Some(&w), Some(&b), 1e-5)?)?,
            be.download(&be.layer_norm_backward(&x, None, &dy, 1e-6)?)?,
            be.download(&be.layer_norm_backward(&x, Some(&w), &dy, 1e-6)?)?,
            be.download(&dw)?,
            be.download(&db)?,
        ])
    });
}

#[test]
fn channel_layer_norm_all() {
    parity!("channel_layer_norm", 1e-5, |be| {
        let (b, c, d, h, w) = (2, 13, 3, 5, 7);
        let n = b * c * d * h * w;
        let x = be.upload(&[b, c, d, h, w], &rnd(n, 5))?;
        let g = be.upload_weight(&[c], HostData::F16(&f16s(&rnd(c, 6))))?;
        let bb = be.upload_weight(&[c], HostData::F32(&rnd(c, 7)))?;
        let dy = be.upload(&[b, c, d, h, w], &rnd(n, 8))?;
        let (dw, db) = be.channel_layer_norm_backward_weight(&x, &dy, 1e-6)?;
        Ok(vec![
            be.download(&be.channel_layer_norm(&x, &g, &bb, 1e-6)?)?,
            be.download(&be.channel_layer_norm_backward(&x, &g, &dy, 1e-6)?)?,
            be.download(&dw)?,
            be.download(&db)?,
        ])
    });
}

#[test]
fn head_l2_norm_and_backward() {
    parity!("head_l2_norm", 1e-5, |be| {
        let (r, h, d) = (77, 3, 24);
        let mut xs = rnd(r * h * d, 9);
        xs[..d].iter_mut().for_each(|v| *v = 0.0); // one all-zero head: the 1e-12 clamp
        let x = be.upload(&[1, r, h * d], &xs)?;
        let g = be.upload_weight(&[h, d], HostData::F32(&rnd(h * d, 10)))?;
        let dy = be.upload(&[1, r, h * d], &rnd(r * h * d, 11))?;
        let mut dxs = be.download(&be.head_l2_norm_backward(&x, &g, &dy)?)?;
        // the clamped head's gradient is ~1e12-scale; compare it separately, relatively
        let clamped: Vec<f32> = dxs.drain(..d).map(|v| v * 1e-12).collect();
        Ok(vec![be.download(&be.head_l2_norm(&x, &g)?)?, dxs, clamped])
    });
}

#[test]
fn embeddings() {
    parity!("timestep_embedding / abs_pos", 1e-5, |be| {
        let t = [0.0f32, 1.0, 17.5, 500.0, 999.0];
        Ok(vec![
            be.download(&be.timestep_embedding(&t, 256)?)?,
            be.download(&be.timestep_embedding(&t, 33)?)?,
        ])
    });
    let be = gpu_support::gpu();
    let g = be
        .download_f32(&be.abs_pos_embedding(6, 64).unwrap())
        .unwrap();
    let c = contactgen::ops::embeddings::abs_pos_embedding(6, 64);
    common::assert_close("abs_pos_embedding 6^3 x 64", &g, &c, 1e-5);
}

#[test]
fn norm_shape_errors() {
    use contactgen::{Backend, HostData};
    let be = gpu_support::gpu();
    let x = be.upload(&[4, 6], &rnd(24, 1)).unwrap();
    let w = be.upload_weight(&[5], HostData::F32(&rnd(5, 1))).unwrap();
    assert!(be.layer_norm(&x, Some(&w), None, 1e-6).is_err());
    assert!(be.head_l2_norm(&x, &w).is_err());
}

/// LayerNorm forward (affine, f16 weight), backward with and without weight, on `[r, c]`.
fn ln_outputs<B: contactgen::Backend>(be: &B, r: usize, c: usize) -> Vec<Vec<f32>> {
    use contactgen::HostData;
    let go = || -> contactgen::Result<Vec<Vec<f32>>> {
        let xs: Vec<f32> = rnd(r * c, 11).iter().map(|v| v * 2.0 - 0.3).collect();
        let x = be.upload(&[r, c], &xs)?;
        let w = be.upload_weight(&[c], HostData::F16(&f16s(&rnd(c, 12))))?;
        let b = be.upload_weight(&[c], HostData::F32(&rnd(c, 13)))?;
        let dy = be.upload(&[r, c], &rnd(r * c, 14))?;
        Ok(vec![
            be.download(&be.layer_norm(&x, Some(&w), Some(&b), 1e-6)?)?,
            be.download(&be.layer_norm_backward(&x, Some(&w), &dy, 1e-6)?)?,
            be.download(&be.layer_norm_backward(&x, None, &dy, 1e-6)?)?,
        ])
    };
    go().unwrap_or_else(|e| panic!("layer norm {r}x{c} on {}: {e}", be.name()))
}

/// Both LayerNorm row reductions (one subgroup per row with `subgroupAdd` on the subgroup path,
/// the 64-invocation workgroup sum on the tiled path) against the CPU reference, for rows shorter
/// than a subgroup, odd widths and the model width.
#[test]
fn layer_norm_kernels_of_both_paths() {
    use contactgen::gpu::{GpuBackend, MatmulPath};
    let gpu = GpuBackend::new().unwrap();
    let mut paths = vec![MatmulPath::Tiled];
    if gpu.set_matmul_path(MatmulPath::Subgroup).is_ok() {
        paths.push(MatmulPath::Subgroup);
    }
    for path in paths {
        gpu.set_matmul_path(path).unwrap();
        for (r, c) in [(5, 3), (33, 203), (9, 1024)] {
            let g = ln_outputs(&gpu, r, c);
            let want = ln_outputs(&contactgen::ops::CpuBackend, r, c);
            for (i, (a, b)) in g.iter().zip(&want).enumerate() {
                common::assert_close(&format!("{path:?} {r}x{c} output {i}"), a, b, 1e-5);
            }
        }
    }
}
