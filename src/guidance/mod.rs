//! Contact guidance: drag sources from the reference pass, the voxel / latent / feature energies
//! and their gradients w.r.t. x_t.
