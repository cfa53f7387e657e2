//! WGSL dispatch of `kernels/layout.wgsl`.
