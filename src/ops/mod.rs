//! Kernel families. Each family is `kernels/<family>.wgsl` + `src/ops/<family>/`: `mod.rs` holds
//! the plain-Rust CPU reference of the maths and its hand-written backward; `gpu.rs` the dispatch
//! of the WGSL kernels. [`CpuBackend`] implements [`crate::Backend`] with the references.

pub mod attention;
pub mod conv3d;
pub mod elementwise;
pub mod embeddings;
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

mod cpu_backend;

/// Worker threads the CPU references use (`std::thread::available_parallelism`, at least 1).
pub fn num_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Split `out` into consecutive chunks of `chunk` elements (the last may be shorter) and call
/// `f(chunk_index, chunk)` for each, spread over [`num_threads`] scoped threads (chunks are handed
/// out dynamically). Runs inline when there is one chunk or one thread, or when `work` (a rough
/// flop count of the whole job) is too small to pay for threads.
pub fn par_chunks_mut<F>(out: &mut [f32], chunk: usize, work: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync,
{
    let chunk = chunk.max(1);
    let n_chunks = out.len().div_ceil(chunk);
    let threads = num_threads().min(n_chunks);
    if threads <= 1 || work < 1 << 16 {
        for (i, c) in out.chunks_mut(chunk).enumerate() {
            f(i, c);
        }
        return;
    }
    let queue = std::sync::Mutex::new(out.chunks_mut(chunk).enumerate());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| loop {
                let next = queue.lock().map(|mut q| q.next()).unwrap_or(None);
                match next {
                    Some((i, c)) => f(i, c),
                    None => break,
                }
            });
        }
    });
}

/// Run `f(part_index, range)` over `n` items split into at most [`num_threads`] contiguous ranges,
/// one scoped thread each, and return the results in order (for reductions into partial sums).
pub fn par_ranges<T, F>(n: usize, work: usize, f: F) -> Vec<T>
where
    T: Send,
    F: Fn(usize, std::ops::Range<usize>) -> T + Sync,
{
    let threads = num_threads().min(n.max(1));
    if threads <= 1 || work < 1 << 16 {
        return vec![f(0, 0..n)];
    }
    let per = n.div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let f = &f;
                let r = (t * per).min(n)..((t + 1) * per).min(n);
                s.spawn(move || f(t, r))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("CPU reference worker thread panicked"))
            .collect()
    })
}
