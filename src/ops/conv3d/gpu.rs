//! WGSL dispatch of `kernels/conv3d.wgsl`.
