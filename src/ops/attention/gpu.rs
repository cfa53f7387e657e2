//! WGSL dispatch of `kernels/attention.wgsl`.
