//! Geometry and evaluation: occupancy → mesh, mesh I/O, voxelisation, metrics, frames, contacts.
