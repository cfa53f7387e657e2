//! CPU reference and backward of the `embeddings` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
