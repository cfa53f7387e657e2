//! `--backend gpu|cpu`: run a job generic over [`crate::Backend`] on the GPU backend or on the
//! CPU reference, via the [`with_backend!`](crate::with_backend) macro (a closure cannot be
//! generic over the backend type).

use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    Gpu,
    Cpu,
}

impl BackendKind {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "gpu" => Ok(BackendKind::Gpu),
            "cpu" => Ok(BackendKind::Cpu),
            o => Err(Error::usage(format!(
                "--backend {o:?}: expected gpu or cpu"
            ))),
        }
    }
}

/// `with_backend!(kind, |be| expr)`: evaluate `expr` with `be: &impl Backend` of the chosen kind.
#[macro_export]
macro_rules! with_backend {
    ($kind:expr, |$be:ident| $body:expr) => {
        match $kind {
            $crate::cli::backend_choice::BackendKind::Cpu => {
                let $be = &$crate::ops::CpuBackend;
                $body
            }
            $crate::cli::backend_choice::BackendKind::Gpu => {
                let gpu = $crate::gpu::GpuBackend::new()?;
                let $be = &gpu;
                $body
            }
        }
    };
}
