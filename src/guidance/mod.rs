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
