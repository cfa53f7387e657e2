//! The wgpu runtime: adapter selection ([`context`]), tensors in storage buffers with a reuse pool
//! ([`tensor`]), the pipeline cache ([`pipeline`]), and command recording into one submit
//! ([`backend::GpuBackend`]). `impl Backend for GpuBackend` is in [`backend_impl`]; the kernels'
//! dispatch code lives beside the CPU references in `ops/<family>/gpu.rs`.
//!
//! Writing a kernel dispatch (in `ops/<family>/gpu.rs`):
//! ```ignore
//! const SRC: &str = include_str!("../../../kernels/elementwise.wgsl");
//! let k = Kernel::new("elementwise", SRC, "scale", &[Access::Read, Access::ReadWrite]);
//! let y = be.alloc("scale", x.shape())?;
//! be.dispatch(&k, &Params::new().u(n).f(s), &[x, &y], grid(n.div_ceil(256), maxg))?;
//! ```
//! WGSL side: `@group(0) @binding(0) var<uniform> p: P;` then storage bindings 1.. in order;
//! a flat workgroup index is `wid.x + wid.y * nwg.x`.

pub mod backend;
pub mod backend_impl;
pub mod chunked;
pub mod context;
pub mod pipeline;
pub mod profiler;
pub mod tensor;

pub use backend::{f16_const, grid, GpuBackend, MatmulPath, Params};
pub use context::{default_adapter, list_adapters, AdapterSummary, GpuContext, NO_ADAPTER};
pub use pipeline::{Access, Kernel};
pub use tensor::GpuTensor;
