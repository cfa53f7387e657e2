//! CPU reference and backward of the `attention` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
