//! CPU reference and backward of the `elementwise` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
