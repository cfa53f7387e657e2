//! [`GpuTensor`]: an `Arc`'d storage buffer + element offset + shape + dtype, and the size-bucketed
//! pool the buffer goes back to when the last handle drops.
//!
//! Storage: F32 is one f32 per element; F16 is packed two per u32 (element `i` is half `i & 1` of
//! word `i >> 1`, read in WGSL with `unpack2x16float`), an odd length padded with one zero half.
//!
//! Reuse is safe because every write into a reused buffer is recorded in the command stream
//! (compute dispatch or `clear_buffer`) *after* the commands that read its previous contents, and
//! wgpu executes the commands of a queue in order. Uploads never take pooled buffers (a
//! `queue.write_buffer` would run before already-recorded commands); they use fresh mapped buffers.

use crate::backend::{DType, TensorInfo};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Free buffers by bucketed byte size.
#[derive(Default)]
pub struct BufferPool {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    /// Bytes currently sitting in the pool.
    pub pooled_bytes: u64,
    /// Bytes of every buffer created and not yet destroyed (live tensors + pooled).
    pub device_bytes: u64,
    /// High-water mark of `device_bytes` since the last reset.
    pub peak_bytes: u64,
}

/// Round a byte size up to its pool bucket: powers of two below 64 KiB, then four buckets per
/// power of two (at most 25 % waste).
pub fn bucket(bytes: u64) -> u64 {
    let b = bytes.max(16);
    if b <= 65536 {
        return b.next_power_of_two();
    }
    let p = b.next_power_of_two();
    let step = p / 8;
    b.div_ceil(step) * step
}

impl BufferPool {
    pub fn take(&mut self, size: u64) -> Option<wgpu::Buffer> {
        let v = self.free.get_mut(&size)?;
        let b = v.pop()?;
        self.pooled_bytes -= size;
        Some(b)
    }
    pub fn give(&mut self, b: wgpu::Buffer) {
        let s = b.size();
        self.pooled_bytes += s;
        self.free.entry(s).or_default().push(b);
    }
    /// Drop every pooled buffer (frees device memory).
    pub fn clear(&mut self) {
        self.free.clear();
        self.device_bytes -= self.pooled_bytes.min(self.device_bytes);
        self.pooled_bytes = 0;
    }
    /// Account for a newly created buffer.
    pub fn note_created(&mut self, size: u64) {
        self.device_bytes += size;
        self.peak_bytes = self.peak_bytes.max(self.device_bytes);
    }
}

/// A storage buffer that returns itself to its pool on drop.
pub struct PooledBuffer {
    buf: Option<wgpu::Buffer>,
    pool: Option<Arc<Mutex<BufferPool>>>,
}

impl PooledBuffer {
    pub(crate) fn new(buf: wgpu::Buffer, pool: Option<Arc<Mutex<BufferPool>>>) -> Self {
        PooledBuffer {
            buf: Some(buf),
            pool,
        }
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("buffer present until drop")
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let (Some(b), Some(p)) = (self.buf.take(), self.pool.as_ref()) {
            if let Ok(mut p) = p.lock() {
                p.give(b);
            }
        }
    }
}

/// A tensor on the GPU. Cloning shares the buffer.
#[derive(Clone)]
pub struct GpuTensor {
    pub(crate) buf: Arc<PooledBuffer>,
    /// Offset of element 0 in elements of the storage type (u32 words for F16); always 0 for
    /// tensors the backend creates.
    pub offset: usize,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl std::fmt::Debug for GpuTensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuTensor({:?}, {:?})", self.shape, self.dtype)
    }
}

impl GpuTensor {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    /// Bytes the elements occupy (F16: ceil(n/2) words).
    pub fn byte_len(&self) -> u64 {
        storage_bytes(self.numel(), self.dtype)
    }
    /// Byte offset of element 0 in the buffer.
    pub fn byte_offset(&self) -> u64 {
        self.offset as u64 * 4
    }
    /// Rows = product of all dims but the last; cols = the last dim (1 for a scalar).
    pub fn rows_cols(&self) -> (usize, usize) {
        let c = self.shape.last().copied().unwrap_or(1);
        (self.numel().checked_div(c).unwrap_or(0), c)
    }
    /// Same buffer, other shape (caller checks the element count).
    pub(crate) fn with_shape(&self, shape: &[usize]) -> GpuTensor {
        GpuTensor {
            buf: self.buf.clone(),
            offset: self.offset,
            shape: shape.to_vec(),
            dtype: self.dtype,
        }
    }
    /// Shared identity (for tests: does a reshape copy?).
    pub fn same_buffer(&self, other: &GpuTensor) -> bool {
        Arc::ptr_eq(&self.buf, &other.buf)
    }
}

/// Bytes of `n` elements of `dtype` in storage (at least 4).
pub fn storage_bytes(n: usize, dtype: DType) -> u64 {
    let words = match dtype {
        DType::F32 => n,
        DType::F16 => n.div_ceil(2),
    };
    (words.max(1) as u64) * 4
}

impl TensorInfo for GpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn dtype(&self) -> DType {
        self.dtype
    }
}
