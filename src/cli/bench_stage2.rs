//! Stage-2 rows of `contactgen bench model --stage2` (issue 17): the released SLat flow
//! (`slat_flow_img_dit_L_64l8p2_fp16`, or Amodal3R's `…_doubleattn_weighted` with `--amodal`) one
//! forward at a realistic voxel count, and the released mesh decoder
//! (`slat_dec_mesh_swin8_B_64l8m256c_fp16`) + FlexiCubes extraction at 256³, random weights.
//!
//! The checkpoints are written to a temporary folder (1.2 GB + 182 MB) and opened through the
//! strict loaders, as a user's would be; they are removed afterwards.
//!
//! The sites are a hollow ball shell at 64³ (the `voxels` sites nearest to a sphere of radius
//! 24 voxels), like the surface voxels stage 1 gives an object.

use crate::backend::Backend;
use crate::flow::rng::Rng;
use crate::models::random::{
    full_mesh_decoder_json, full_slat_flow_json, write_random_stage2_checkpoint,
};
use crate::models::slat_flow::SLatFlowModel;
use crate::models::slat_mesh_decoder::SLatMeshDecoder;
use crate::ops::sparse::SparseCoords;
use crate::Result;
use std::time::Instant;

/// The `n` sites of the 64³ grid nearest to a sphere of radius 24 around the centre,
/// lexicographic.
pub fn shell_sites(n: usize) -> Vec<[i32; 4]> {
    let r = 64i32;
    let mut all: Vec<(f32, [i32; 4])> = Vec::with_capacity((r * r * r) as usize);
    for x in 0..r {
        for y in 0..r {
            for z in 0..r {
                let d = [x, y, z].map(|v| v as f32 + 0.5 - 32.0);
                let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                all.push(((dist - 24.0).abs(), [0, x, y, z]));
            }
        }
    }
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut s: Vec<[i32; 4]> = all.into_iter().take(n).map(|(_, c)| c).collect();
    s.sort_unstable();
    s
}

/// The rows (see the module docs); `row(what, seconds)` formats one.
pub fn rows<B: Backend>(
    be: &B,
    amodal: bool,
    voxels: usize,
    mut row: impl FnMut(String, f64) -> serde_json::Value,
) -> Result<Vec<serde_json::Value>> {
    let name = be.name();
    let dir = std::env::temp_dir().join(format!("contactgen-bench-stage2-{}", std::process::id()));
    let mut rows = Vec::new();
    let coords = SparseCoords::new(shell_sites(voxels), "bench shell")?;
    let n = coords.len();
    let family = if amodal { "Amodal3R" } else { "TRELLIS" };
    {
        let ck = dir.join("slat_flow");
        write_random_stage2_checkpoint(&ck, &full_slat_flow_json(amodal), 21)?;
        super::bench_model::reset_peaks(be);
        let m = SLatFlowModel::open(be, &ck)?;
        std::fs::remove_dir_all(&dir).ok();
        let l = if amodal { 4112 } else { 1374 };
        let mut cond = Rng::new(22).normals(l * 1024);
        if amodal {
            // visibility ratios in [0, 1] on rows 1374..2743 (channel 0 is read), occlusion
            // ratios on the last 1369 rows
            for v in cond[1374 * 1024..].iter_mut() {
                *v = v.abs().min(1.0);
            }
        }
        let x = Rng::new(23).normals(n * 8);
        let t0 = Instant::now();
        let out = m.forward(be, &coords, &x, &[500.0], &cond, &[1, l, 1024], &[])?;
        let secs = t0.elapsed().as_secs_f64();
        let model = format!(
            "SLat flow forward ({family}, L, {n} voxels at 64³, {} tokens, {l} cond)",
            out.coarse.len()
        );
        rows.push(row(format!("{model} [{name}]"), secs));
    }
    {
        let ck = dir.join("slat_dec_mesh");
        write_random_stage2_checkpoint(&ck, &full_mesh_decoder_json(), 24)?;
        super::bench_model::reset_peaks(be);
        let d = SLatMeshDecoder::open(be, &ck)?;
        std::fs::remove_dir_all(&dir).ok();
        let z = Rng::new(25).normals(n * 8);
        let t0 = Instant::now();
        let out = d.forward(be, &coords, &z)?;
        let dec_secs = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mesh = d.extract(&out)?;
        let ext_secs = t1.elapsed().as_secs_f64();
        let model = format!(
            "mesh decoder forward (B, {n} voxels → {} at 256³)",
            out.coords.len()
        );
        rows.push(row(format!("{model} [{name}]"), dec_secs));
        let model = format!(
            "FlexiCubes extraction 256³ ({} voxels → {} vertices, {} faces)",
            out.coords.len(),
            mesh.vertices.len(),
            mesh.faces.len()
        );
        rows.push(row(format!("{model} [cpu]"), ext_secs));
    }
    Ok(rows)
}

/// `bench reconstruct --only stage2`: the full-size Amodal3R stage-2 sample (released
/// `slat_sampler`: 12 steps, cfg 3 on [0.5, 1], unless `steps` overrides) on the shell's `voxels`
/// sites, then the mesh decoder and FlexiCubes: one row with the stage's timings.
pub fn sample_row<B: Backend>(
    be: &B,
    voxels: usize,
    steps: Option<usize>,
    cond: &[f32],
) -> Result<serde_json::Value> {
    use crate::flow::slat::{SLAT_MEAN, SLAT_STD};
    use crate::flow::SamplerParams;
    use crate::stage2::{Stage2, Stage2Dir};
    let dir = std::env::temp_dir().join(format!(
        "contactgen-bench-stage2-sample-{}",
        std::process::id()
    ));
    let d = Stage2Dir {
        slat_flow: dir.join("slat_flow"),
        mesh_decoder: dir.join("slat_dec_mesh"),
        sampler: SamplerParams::amodal3r_slat(),
        mean: SLAT_MEAN.to_vec(),
        std: SLAT_STD.to_vec(),
    };
    write_random_stage2_checkpoint(&d.slat_flow, &full_slat_flow_json(true), 21)?;
    write_random_stage2_checkpoint(&d.mesh_decoder, &full_mesh_decoder_json(), 24)?;
    let mut params = d.sampler.clone();
    if let Some(n) = steps {
        params.steps = n;
    }
    // the row's peaks are those of loading and running, not of writing the random checkpoints
    super::bench_model::reset_peaks(be);
    let s2 = Stage2::load(be, &d, Some(params.clone()))?;
    std::fs::remove_dir_all(&dir).ok();
    let mut logits = vec![-1f32; 64 * 64 * 64];
    for s in shell_sites(voxels) {
        logits[((s[1] * 64 + s[2]) * 64 + s[3]) as usize] = 1.0;
    }
    let t0 = Instant::now();
    let r = s2.run(be, &logits, 64, cond, &[1, 4112, 1024], 7, false)?;
    let secs = t0.elapsed().as_secs_f64();
    let calls = params
        .schedule()
        .iter()
        .take(params.steps)
        .map(|&t| if params.cfg_applies(t) { 2 } else { 1 })
        .sum::<usize>();
    Ok(serde_json::json!({
        "what": format!("stage-2 sample, Amodal3R L, {} steps ({calls} SLat flow calls), {} voxels → {} faces [{}]",
                        params.steps, r.voxels, r.mesh.faces.len(), be.name()),
        "seconds": secs,
        "peak_mib": be.memory_stats().map(|(_, p)| p as f64 / (1024.0 * 1024.0)),
        "peak_rss_mib": super::bench_model::peak_rss_mib(),
        "timings": r.timings.iter().map(|(a, b)| serde_json::json!([a, b])).collect::<Vec<_>>(),
    }))
}
