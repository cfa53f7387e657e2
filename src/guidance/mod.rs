//! Contact guidance (`shared/reference/method.md` §3): drag sources from the reference pass, the
//! voxel / latent / feature energies and their gradients w.r.t. x_t, and the step-size schedule.
//!
//! Index conventions: a unit-frame point p ∈ [−0.5, 0.5]³ has fine index ⌊(p + 0.5)·64⌋ and
//! coarse index ⌊(p + 0.5)·16⌋ per axis, clamped to the grid; axes (x, y, z) are tensor dims
//! (2, 3, 4), so a grid row is `x·R² + y·R + z` (the DiT's token order too). Energies are means
//! over all valid (contact, offset) pairs: an offset Δ is valid when both `c + Δ` and `s + Δ` lie
//! inside the grid.

pub mod energy;
pub mod sources;

use crate::{Error, Result};

/// Which energy steers the guided pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GuidanceKind {
    None,
    Voxel,
    Latent,
    Feature,
}

impl GuidanceKind {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "none" => Ok(GuidanceKind::None),
            "voxel" => Ok(GuidanceKind::Voxel),
            "latent" => Ok(GuidanceKind::Latent),
            "feature" => Ok(GuidanceKind::Feature),
            o => Err(Error::usage(format!(
                "--guidance {o:?}: expected none, voxel, latent or feature"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            GuidanceKind::None => "none",
            GuidanceKind::Voxel => "voxel",
            GuidanceKind::Latent => "latent",
            GuidanceKind::Feature => "feature",
        }
    }
}

/// Step sizes and recurrences (method.md §3.3), per third of the schedule
/// (early / middle / late: step k is early when 3k < steps, middle when 3k < 2·steps).
#[derive(Clone, Debug, PartialEq)]
pub struct GuidanceParams {
    pub kind: GuidanceKind,
    pub lambda: [f64; 3],
    pub repetitions: [usize; 3],
    /// Half-width of the fine (64³) neighbourhood cube: 10 → 21³ offsets.
    pub fine_radius: i32,
    /// Half-width of the coarse (16³) neighbourhood cube: 2 → 5³ offsets.
    pub coarse_radius: i32,
}

impl GuidanceParams {
    /// The paper's hyper-parameters for each energy.
    pub fn defaults(kind: GuidanceKind) -> Self {
        let (lambda, repetitions) = match kind {
            GuidanceKind::Voxel | GuidanceKind::Latent => ([0.2, 1.0, 0.5], [3, 3, 3]),
            GuidanceKind::Feature => ([1.0; 3], [1; 3]),
            GuidanceKind::None => ([0.0; 3], [1; 3]),
        };
        GuidanceParams {
            kind,
            lambda,
            repetitions,
            fine_radius: 10,
            coarse_radius: 2,
        }
    }

    /// Per-model defaults: the paper's values ([`defaults`](Self::defaults)) overridden by the
    /// optional `args.contact_guidance` block of a model folder's `pipeline.json` (a contactgen
    /// extension; released folders have none). Models at other resolutions than 64³ / 16³ need
    /// their own neighbourhood sizes and step sizes:
    /// `{"fine_radius": 5, "coarse_radius": 1, "lambda": {"feature": [a, b, c], "voxel": …,
    /// "latent": …}, "repetitions": {"voxel": [n, n, n], …}}` (every key optional).
    pub fn for_model(kind: GuidanceKind, pipeline: &serde_json::Value) -> Result<Self> {
        let mut g = Self::defaults(kind);
        let args = pipeline.get("args").unwrap_or(pipeline);
        let Some(cg) = args.get("contact_guidance") else {
            return Ok(g);
        };
        let bad = |what: &str| {
            Error::invalid(format!(
                "pipeline.json contact_guidance.{what}: expected {}",
                if what.contains("radius") {
                    "a non-negative integer"
                } else {
                    "an array of 3 numbers per guidance kind"
                }
            ))
        };
        if let Some(v) = cg.get("fine_radius") {
            g.fine_radius = v.as_u64().ok_or_else(|| bad("fine_radius"))? as i32;
        }
        if let Some(v) = cg.get("coarse_radius") {
            g.coarse_radius = v.as_u64().ok_or_else(|| bad("coarse_radius"))? as i32;
        }
        if kind == GuidanceKind::None {
            return Ok(g);
        }
        let three = |key: &str| -> Result<Option<[f64; 3]>> {
            let Some(v) = cg.get(key).and_then(|m| m.get(kind.name())) else {
                return Ok(None);
            };
            let a = v
                .as_array()
                .filter(|a| a.len() == 3)
                .ok_or_else(|| bad(key))?;
            let mut out = [0.0; 3];
            for (o, x) in out.iter_mut().zip(a) {
                *o = x
                    .as_f64()
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| bad(key))?;
            }
            Ok(Some(out))
        };
        if let Some(l) = three("lambda")? {
            g.lambda = l;
        }
        if let Some(r) = three("repetitions")? {
            if r.iter().any(|&n| n < 1.0 || n.fract() != 0.0) {
                return Err(bad("repetitions"));
            }
            g.repetitions = r.map(|n| n as usize);
        }
        Ok(g)
    }

    /// 0, 1 or 2 for early / middle / late.
    pub fn third(k: usize, steps: usize) -> usize {
        if 3 * k < steps {
            0
        } else if 3 * k < 2 * steps {
            1
        } else {
            2
        }
    }
}
