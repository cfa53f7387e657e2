//! WGSL dispatch of `kernels/matmul.wgsl`.
