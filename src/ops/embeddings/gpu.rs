//! WGSL dispatch of `kernels/embeddings.wgsl`.
