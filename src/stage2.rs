//! Stage 2 in the pipeline (issue 17): the structured latent on the stage-1 occupancy, decoded to a
//! FlexiCubes mesh, as TRELLIS's and Amodal3R's pipelines run it after stage 1 (guidance stays on
//! stage 1, as in the paper):
//! ```text
//! coords = argwhere(logits > 0)            [N, 4] (batch 0, x, y, z), lexicographic
//! slat   = sample_slat(noise [N, 8], cond) · std + mean      (pipeline.json slat_sampler,
//!                                                             slat_normalization)
//! mesh   = FlexiCubes(SLatMeshDecoder(slat))                  at 4 × the occupancy resolution
//! ```
//! The condition is the stage-1 one (TRELLIS: DINOv2 tokens; Amodal3R: the 4112-token mask-weighted
//! layout). A model folder has a stage 2 when its `pipeline.json` names `models.slat_flow_model`
//! and `models.slat_decoder_mesh` and both checkpoints are there.

use crate::backend::Backend;
use crate::flow::rng::Rng;
use crate::flow::slat::{sample_slat, SLAT_MEAN, SLAT_STD};
use crate::flow::SamplerParams;
use crate::geometry::flexicubes::FlexiMesh;
use crate::models::slat_flow::SLatFlowModel;
use crate::models::slat_mesh_decoder::SLatMeshDecoder;
use crate::ops::sparse::SparseCoords;
use crate::weights::checkpoint_paths;
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `--stage2`: `Auto` runs stage 2 when the model folder has its checkpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage2Mode {
    Auto,
    On,
    Off,
}

impl Stage2Mode {
    pub fn parse(s: &str) -> Result<Stage2Mode> {
        match s {
            "auto" => Ok(Stage2Mode::Auto),
            "on" => Ok(Stage2Mode::On),
            "off" => Ok(Stage2Mode::Off),
            o => Err(Error::usage(format!(
                "--stage2 {o:?}: expected auto, on or off"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Stage2Mode::Auto => "auto",
            Stage2Mode::On => "on",
            Stage2Mode::Off => "off",
        }
    }
}

/// What a model folder says about stage 2.
#[derive(Clone, Debug)]
pub enum Stage2Files {
    /// Both checkpoints are present.
    Present(Stage2Dir),
    /// Not usable, and why (nothing named, or a named file missing).
    Absent(String),
}

/// The stage-2 entries of a model folder.
#[derive(Clone, Debug)]
pub struct Stage2Dir {
    pub slat_flow: PathBuf,
    pub mesh_decoder: PathBuf,
    pub sampler: SamplerParams,
    /// `slat_normalization` (per channel); a pipeline.json without it gets TRELLIS's released
    /// values ([`SLAT_MEAN`], [`SLAT_STD`]), which Amodal3R ships unchanged.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Stage2Files {
    /// Read the stage-2 entries of `pipeline.json` (`args` = its `args` object, `pj` its path for
    /// messages).
    pub fn detect(dir: &Path, args: &serde_json::Value, pj: &Path) -> Result<Stage2Files> {
        let models = args.get("models");
        let named = |key: &str| {
            models
                .and_then(|m| m.get(key))
                .and_then(|v| v.as_str())
                .map(|s| dir.join(s))
        };
        let (Some(flow), Some(dec)) = (named("slat_flow_model"), named("slat_decoder_mesh")) else {
            return Ok(Stage2Files::Absent(format!(
                "{} names no models.slat_flow_model and models.slat_decoder_mesh",
                pj.display()
            )));
        };
        for (key, p) in [("slat_flow_model", &flow), ("slat_decoder_mesh", &dec)] {
            let (_, j, s) = checkpoint_paths(p);
            for f in [j, s] {
                if !f.exists() {
                    return Ok(Stage2Files::Absent(format!(
                        "{}: models.{key} names {}, which is missing",
                        pj.display(),
                        f.display()
                    )));
                }
            }
        }
        let sampler = SamplerParams::from_pipeline_key(
            args,
            pj,
            "slat_sampler",
            SamplerParams::amodal3r_slat(),
        )?;
        let (mean, std) = match args.get("slat_normalization") {
            None => (SLAT_MEAN.to_vec(), SLAT_STD.to_vec()),
            Some(n) => {
                let read = |k: &str| -> Result<Vec<f32>> {
                    n.get(k)
                        .and_then(|v| v.as_array())
                        .and_then(|a| {
                            a.iter()
                                .map(|x| x.as_f64().map(|x| x as f32))
                                .collect::<Option<Vec<f32>>>()
                        })
                        .ok_or_else(|| {
                            Error::format(
                                pj,
                                format!("slat_normalization.{k} is not a list of numbers"),
                            )
                        })
                };
                (read("mean")?, read("std")?)
            }
        };
        Ok(Stage2Files::Present(Stage2Dir {
            slat_flow: flow,
            mesh_decoder: dec,
            sampler,
            mean,
            std,
        }))
    }
}

/// Stage 2's networks on a backend.
pub struct Stage2<B: Backend> {
    pub flow: SLatFlowModel<B>,
    pub decoder: SLatMeshDecoder<B>,
    pub sampler: SamplerParams,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// What stage 2 produced.
#[derive(Clone, Debug)]
pub struct Stage2Result {
    /// Occupied stage-1 voxels (the SLat sites) and the decoder's output voxels.
    pub voxels: usize,
    pub fine_voxels: usize,
    /// The mesh extraction's resolution (4 × the SLat resolution).
    pub mesh_resolution: usize,
    pub mesh: FlexiMesh,
    /// The de-normalised structured latent `[N, 8]` on `coords`.
    pub coords: SparseCoords,
    pub slat: Vec<f32>,
    pub sampler: SamplerParams,
    pub timings: Vec<(String, f64)>,
}

impl<B: Backend> Stage2<B> {
    /// Load and check both networks (strict layouts; the decoder must read the flow's latent at
    /// its resolution).
    pub fn load(be: &B, d: &Stage2Dir, sampler: Option<SamplerParams>) -> Result<Stage2<B>> {
        let flow = SLatFlowModel::open(be, &d.slat_flow)?;
        let decoder = SLatMeshDecoder::open(be, &d.mesh_decoder)?;
        let (fc, dc) = (&flow.cfg.blocks, &decoder.cfg);
        if dc.latent_channels != fc.out_channels || dc.resolution != fc.resolution {
            return Err(Error::invalid(format!(
                "stage 2: {} reads {} channels at {}³, but {} makes {} channels at {}³",
                d.mesh_decoder.display(),
                dc.latent_channels,
                dc.resolution,
                d.slat_flow.display(),
                fc.out_channels,
                fc.resolution
            )));
        }
        if d.mean.len() != fc.out_channels || d.std.len() != fc.out_channels {
            return Err(Error::invalid(format!(
                "stage 2: slat_normalization has {}/{} values for {} channels",
                d.mean.len(),
                d.std.len(),
                fc.out_channels
            )));
        }
        Ok(Stage2 {
            flow,
            decoder,
            sampler: sampler.unwrap_or_else(|| d.sampler.clone()),
            mean: d.mean.clone(),
            std: d.std.clone(),
        })
    }

    /// Run stage 2 on the stage-1 logits `[1, 1, R, R, R]` (`res` = R) with the stage-1
    /// condition; `seed` draws the latent's noise.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        be: &B,
        logits: &[f32],
        res: usize,
        cond: &[f32],
        cond_shape: &[usize],
        seed: u64,
        quiet: bool,
    ) -> Result<Stage2Result> {
        let fc = &self.flow.cfg.blocks;
        if res != fc.resolution || logits.len() != res * res * res {
            return Err(Error::invalid(format!(
                "stage 2: the SLat flow works at {}³, the stage-1 occupancy is {res}³ ({} values)",
                fc.resolution,
                logits.len()
            )));
        }
        let mut timings = Vec::new();
        let sites: Vec<[i32; 4]> = logits
            .iter()
            .enumerate()
            .filter(|(_, &l)| l > 0.0)
            .map(|(i, _)| {
                [
                    0,
                    (i / (res * res)) as i32,
                    ((i / res) % res) as i32,
                    (i % res) as i32,
                ]
            })
            .collect();
        let n = sites.len();
        let mesh_resolution = 4 * self.decoder.cfg.resolution;
        if n == 0 {
            return Err(Error::invalid(
                "stage 2: the stage-1 occupancy is empty (no voxel with logit > 0)",
            ));
        }
        let coords = SparseCoords::new(sites, "stage-1 occupancy")?;
        let t0 = Instant::now();
        let c = fc.in_channels;
        let noise = Rng::new(seed).normals(n * c);
        if !quiet {
            eprintln!(
                "stage 2: {n} voxels, {} steps (cfg {})",
                self.sampler.steps, self.sampler.cfg_strength
            );
        }
        let s = sample_slat(
            be,
            &self.flow,
            &coords,
            cond,
            cond_shape,
            &noise,
            &self.sampler,
            (&self.mean, &self.std),
        )?;
        if s.slat.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "stage 2: the structured latent has non-finite values",
            ));
        }
        timings.push(("stage2_sample".to_string(), t0.elapsed().as_secs_f64()));
        let t1 = Instant::now();
        let out = self.decoder.forward(be, &coords, &s.slat)?;
        timings.push(("stage2_decode".to_string(), t1.elapsed().as_secs_f64()));
        let t2 = Instant::now();
        let fine_voxels = out.coords.len();
        let mesh = self.decoder.extract(&out)?;
        timings.push(("stage2_extract".to_string(), t2.elapsed().as_secs_f64()));
        if !quiet {
            eprintln!(
                "stage 2: {} vertices, {} faces at {mesh_resolution}³ ({:.2}s)",
                mesh.vertices.len(),
                mesh.faces.len(),
                t0.elapsed().as_secs_f64()
            );
        }
        Ok(Stage2Result {
            voxels: n,
            fine_voxels,
            mesh_resolution,
            mesh,
            coords,
            slat: s.slat,
            sampler: self.sampler.clone(),
            timings,
        })
    }
}
