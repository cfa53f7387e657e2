//! contactgen: reconstruct the full 3D shape of a partly hidden object from one occluded image and
//! a few contact points, with TRELLIS/Amodal3R stage 1 steered by contact guidance, as
//! hand-written WGSL compute kernels on wgpu (and a plain-Rust CPU reference of every kernel).
//!
//! Layers, bottom to top (each only calls the ones below it):
//! [`gpu`] (wgpu runtime) → [`ops`] (kernel families: dispatch + CPU reference + backward) →
//! [`backend`] (the seam models are written against) → [`weights`] (checkpoints) → [`models`] →
//! [`flow`] / [`guidance`] → [`geometry`], [`vision`] → [`cli`].

pub mod alloc;
pub mod backend;
pub mod cli;
pub mod conditioning;
pub mod dataset;
pub mod error;
pub mod flow;
pub mod geometry;
pub mod gpu;
pub mod guidance;
pub mod models;
pub mod ops;
pub mod pipeline;
pub mod render;
pub mod shapes;
pub mod stage2;
pub mod synthetic;
pub mod train;
pub mod vision;
pub mod weights;

pub use backend::{Backend, DType, HostData, TensorInfo};
pub use error::{Error, Result};
