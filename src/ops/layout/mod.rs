//! CPU reference and backward of the `layout` family (see gpu.rs for the WGSL dispatch).

pub mod gpu;
