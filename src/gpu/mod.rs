//! The wgpu runtime: adapter selection, tensors in storage buffers, pipeline cache, command
//! recording into one submit, buffer reuse.
