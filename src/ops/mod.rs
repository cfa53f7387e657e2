//! Kernel families. Each family is `kernels/<family>.wgsl` + `src/ops/<family>/`: `mod.rs` holds
//! the plain-Rust CPU reference of the maths and its hand-written backward; `gpu.rs` the dispatch
//! of the WGSL kernels. [`CpuBackend`] implements [`crate::Backend`] with the references.

pub mod attention;
pub mod conv3d;
pub mod elementwise;
pub mod embeddings;
pub mod guidance;
pub mod layout;
pub mod matmul;
pub mod norms;

use crate::backend::{DType, TensorInfo};
use std::sync::Arc;

/// A CPU tensor: row-major f32 data (weights that were f16 are widened exactly) and a shape.
#[derive(Clone, Debug)]
pub struct CpuTensor {
    pub shape: Vec<usize>,
    pub data: Arc<Vec<f32>>,
    /// The dtype the tensor was uploaded as (f16 weights are held widened to f32).
    pub stored: DType,
}

impl CpuTensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        CpuTensor {
            shape,
            data: Arc::new(data),
            stored: DType::F32,
        }
    }
    pub fn data(&self) -> &[f32] {
        &self.data
    }
}

impl TensorInfo for CpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn dtype(&self) -> DType {
        self.stored
    }
}

/// The CPU reference backend.
#[derive(Clone, Debug, Default)]
pub struct CpuBackend;
