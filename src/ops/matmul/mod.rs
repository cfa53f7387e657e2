//! CPU reference and backward of the `matmul` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
