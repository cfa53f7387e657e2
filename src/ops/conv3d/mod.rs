//! CPU reference and backward of the `conv3d` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
