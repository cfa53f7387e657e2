//! `--backend auto|gpu|cpu`: which backend a command runs its networks on, and the
//! [`with_backend!`](crate::with_backend) macro that runs a job generic over [`crate::Backend`]
//! on the chosen one (a closure cannot be generic over the backend type).
//!
//! `auto` (the default) looks at the adapter the GPU backend would open (the same
//! `CONTACTGEN_ADAPTER` filter and type preference as [`crate::gpu::GpuContext::new`], by
//! enumerating adapters only: no device is created) and picks the GPU backend for real hardware,
//! the plain-Rust CPU backend for a software rasteriser (lavapipe/llvmpipe, SwiftShader, WARP) or
//! when wgpu sees no adapter at all. `gpu` and `cpu` force either. The pure decision is
//! [`choose`]; [`BackendChoice::resolve`] feeds it the real adapter.

use super::args::Args;
use crate::{Error, Result};

/// The backend a job runs on (what [`with_backend!`](crate::with_backend) dispatches on).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    Gpu,
    Cpu,
}

impl BackendKind {
    /// `gpu` or `cpu` (no `auto`: see [`BackendRequest`]).
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "gpu" => Ok(BackendKind::Gpu),
            "cpu" => Ok(BackendKind::Cpu),
            o => Err(Error::usage(format!(
                "--backend {o:?}: expected gpu or cpu"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Gpu => "gpu",
            BackendKind::Cpu => "cpu",
        }
    }
}

/// What `--backend` asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendRequest {
    Auto,
    Gpu,
    Cpu,
}

impl BackendRequest {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(BackendRequest::Auto),
            "gpu" => Ok(BackendRequest::Gpu),
            "cpu" => Ok(BackendRequest::Cpu),
            o => Err(Error::usage(format!(
                "--backend {o:?}: expected auto, gpu or cpu"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            BackendRequest::Auto => "auto",
            BackendRequest::Gpu => "gpu",
            BackendRequest::Cpu => "cpu",
        }
    }
}

/// Adapter names of software rasterisers (lower case, matched as substrings), recognised even when
/// the driver reports a type other than `Cpu`.
const SOFTWARE_ADAPTERS: &[&str] = &[
    "llvmpipe",
    "lavapipe",
    "softpipe",
    "swiftshader",
    "microsoft basic render driver",
];

/// The backend for `requested`, given the adapter the GPU backend would open (`None`: wgpu sees
/// no adapter), and why. Forced kinds ignore the adapter. `auto` picks the GPU for
/// `DiscreteGpu`, `IntegratedGpu` and `VirtualGpu` adapters (and for `Other`, a type wgpu could
/// not classify, unless the name is a known software rasteriser), and the CPU backend for `Cpu`
/// adapters, known software rasterisers and no adapter: on a CPU adapter the WGSL kernels run on
/// the same cores as the plain-Rust backend, with a shader-compile cost at every start.
pub fn choose(
    requested: BackendRequest,
    adapter: Option<(&str, wgpu::DeviceType)>,
) -> (BackendKind, String) {
    use wgpu::DeviceType as T;
    match requested {
        BackendRequest::Gpu => (BackendKind::Gpu, "forced by --backend gpu".to_string()),
        BackendRequest::Cpu => (BackendKind::Cpu, "forced by --backend cpu".to_string()),
        BackendRequest::Auto => match adapter {
            None => (
                BackendKind::Cpu,
                "auto: wgpu sees no GPU adapter, so the CPU backend runs".to_string(),
            ),
            Some((name, ty)) => {
                let lower = name.to_lowercase();
                let software = SOFTWARE_ADAPTERS.iter().any(|s| lower.contains(s));
                if ty == T::Cpu || software {
                    (
                        BackendKind::Cpu,
                        format!(
                            "auto: the adapter wgpu would use, {name:?} ({ty:?}), is a software \
                             (CPU) rasteriser, so the CPU backend runs (--backend gpu forces the \
                             GPU path on it)"
                        ),
                    )
                } else {
                    let what = match ty {
                        T::DiscreteGpu | T::IntegratedGpu | T::VirtualGpu => "a hardware GPU",
                        _ => "of unknown type, not a known software rasteriser, so taken as a GPU",
                    };
                    (
                        BackendKind::Gpu,
                        format!(
                            "auto: the adapter wgpu would use, {name:?} ({ty:?}), is {what} \
                             (--backend cpu forces the CPU backend)"
                        ),
                    )
                }
            }
        },
    }
}

/// A resolved `--backend`: what was asked, what runs, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct BackendChoice {
    pub requested: BackendRequest,
    pub kind: BackendKind,
    pub reason: String,
}

impl BackendChoice {
    /// Resolve `requested`. Only `auto` looks at adapters (enumeration, no device); a
    /// `CONTACTGEN_ADAPTER` that matches no adapter is an error there as on the GPU path.
    pub fn resolve(requested: BackendRequest) -> Result<BackendChoice> {
        let adapter = match requested {
            BackendRequest::Auto => crate::gpu::default_adapter()?,
            _ => None,
        };
        let (kind, reason) = choose(requested, adapter.as_ref().map(|(n, t)| (n.as_str(), *t)));
        Ok(BackendChoice {
            requested,
            kind,
            reason,
        })
    }

    /// `--backend` of `a` (default `default`), resolved.
    pub fn from_args(a: &Args, default: &str) -> Result<BackendChoice> {
        Self::resolve(BackendRequest::parse(a.get("backend").unwrap_or(default))?)
    }

    /// The one stderr line about the choice (nothing when `quiet`).
    pub fn announce(&self, quiet: bool) {
        if !quiet {
            eprintln!("backend: {} ({})", self.kind.name(), self.reason);
        }
    }

    /// `{"requested", "chosen", "reason"}` for reports.
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "requested": self.requested.name(),
            "chosen": self.kind.name(),
            "reason": self.reason,
        })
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

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::DeviceType as T;

    #[test]
    fn auto_follows_the_adapter_type_and_name() {
        let auto = |a: Option<(&str, T)>| choose(BackendRequest::Auto, a);
        for (name, ty) in [
            ("NVIDIA GeForce RTX 4090", T::DiscreteGpu),
            ("Intel(R) UHD Graphics 630", T::IntegratedGpu),
            ("Apple M2", T::IntegratedGpu),
            ("virtio-gpu", T::VirtualGpu),
            ("Some GL renderer", T::Other),
        ] {
            let (k, why) = auto(Some((name, ty)));
            assert_eq!(k, BackendKind::Gpu, "{name} {ty:?}: {why}");
            assert!(
                why.contains(name) && why.contains(&format!("{ty:?}")),
                "{why}"
            );
        }
        for (name, ty) in [
            ("llvmpipe (LLVM 15.0.6, 256 bits)", T::Cpu),
            ("SwiftShader Device (Subzero)", T::Cpu),
            ("SwiftShader Device", T::Cpu),
            ("Microsoft Basic Render Driver", T::Cpu),
            ("any software adapter", T::Cpu),
            // known software rasterisers whatever type the driver reports
            ("llvmpipe (LLVM 15.0.6, 256 bits)", T::Other),
            ("SwiftShader Device", T::VirtualGpu),
            ("Microsoft Basic Render Driver", T::IntegratedGpu),
            ("softpipe", T::Other),
        ] {
            let (k, why) = auto(Some((name, ty)));
            assert_eq!(k, BackendKind::Cpu, "{name} {ty:?}: {why}");
            assert!(why.contains(name) && why.contains("software"), "{why}");
        }
        let (k, why) = auto(None);
        assert_eq!(k, BackendKind::Cpu);
        assert!(why.contains("no GPU adapter"), "{why}");
    }

    #[test]
    fn forced_kinds_ignore_the_adapter() {
        for a in [
            None,
            Some(("llvmpipe (LLVM 15.0.6, 256 bits)", T::Cpu)),
            Some(("NVIDIA H100", T::DiscreteGpu)),
        ] {
            let (k, why) = choose(BackendRequest::Gpu, a);
            assert_eq!(
                (k, why.as_str()),
                (BackendKind::Gpu, "forced by --backend gpu")
            );
            let (k, why) = choose(BackendRequest::Cpu, a);
            assert_eq!(
                (k, why.as_str()),
                (BackendKind::Cpu, "forced by --backend cpu")
            );
        }
    }

    #[test]
    fn requests_parse_and_bad_values_name_the_choices() {
        for s in ["auto", "gpu", "cpu"] {
            assert_eq!(BackendRequest::parse(s).unwrap().name(), s);
        }
        let e = BackendRequest::parse("cuda").unwrap_err().to_string();
        assert!(e.contains("cuda") && e.contains("auto, gpu or cpu"), "{e}");
        let forced = BackendChoice::resolve(BackendRequest::Cpu).unwrap();
        assert_eq!(
            forced.json(),
            serde_json::json!({"requested": "cpu", "chosen": "cpu",
                               "reason": "forced by --backend cpu"})
        );
    }
}
