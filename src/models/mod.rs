//! The stage-1 models, written once against [`crate::Backend`]: the flow DiTs (TRELLIS and
//! Amodal3R), the sparse-structure VAE encoder and decoder, DINOv2.
