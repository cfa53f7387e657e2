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
pub mod sparse;
pub mod vmath;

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

mod cpu_backend;

/// Worker threads of the CPU backend: the size of rayon's global pool (`RAYON_NUM_THREADS`, else
/// `std::thread::available_parallelism`).
pub fn num_threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// Below this rough flop count a job runs inline: handing it to the pool costs more than it saves.
const PAR_MIN_WORK: usize = 1 << 16;

/// Split `out` into consecutive chunks of `chunk` elements (the last may be shorter) and call
/// `f(chunk_index, chunk)` for each on the CPU backend's thread pool (work-stealing, so chunks
/// are balanced dynamically and a nested call from inside `f` shares the same workers). Runs
/// inline when there is one chunk or one thread, or when `work` (a rough flop count of the whole
/// job) is too small to pay for the pool.
pub fn par_chunks_mut<F>(out: &mut [f32], chunk: usize, work: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync,
{
    use rayon::prelude::*;
    let chunk = chunk.max(1);
    let n_chunks = out.len().div_ceil(chunk);
    if n_chunks <= 1 || num_threads() <= 1 || work < PAR_MIN_WORK {
        for (i, c) in out.chunks_mut(chunk).enumerate() {
            f(i, c);
        }
        return;
    }
    out.par_chunks_mut(chunk)
        .enumerate()
        .with_max_len(1)
        .for_each(|(i, c)| f(i, c));
}

/// Run `f(part_index, range)` over `n` items split into at most [`num_threads`] contiguous ranges
/// on the thread pool, and return the results in order (for reductions into partial sums).
pub fn par_ranges<T, F>(n: usize, work: usize, f: F) -> Vec<T>
where
    T: Send,
    F: Fn(usize, std::ops::Range<usize>) -> T + Sync,
{
    use rayon::prelude::*;
    let threads = num_threads().min(n.max(1));
    if threads <= 1 || work < PAR_MIN_WORK {
        return vec![f(0, 0..n)];
    }
    let per = n.div_ceil(threads);
    (0..threads)
        .into_par_iter()
        .map(|t| f(t, (t * per).min(n)..((t + 1) * per).min(n)))
        .collect()
}
