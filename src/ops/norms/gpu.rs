//! WGSL dispatch of `kernels/norms.wgsl`.
