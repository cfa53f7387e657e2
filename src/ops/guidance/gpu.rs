//! WGSL dispatch of `kernels/guidance.wgsl`.
