//! CPU reference and backward of the `norms` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
