//! WGSL dispatch of `kernels/elementwise.wgsl`.
