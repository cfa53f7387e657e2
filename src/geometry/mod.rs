//! Geometry and evaluation: occupancy → mesh, mesh I/O, voxelisation, metrics, frames, contacts.
//!
//! Conventions (see `shared/reference/evaluation.md`): the unit frame is [-0.5, 0.5]³, Z up; voxel
//! `i` of an `R`³ grid has centre `(i + 0.5)/R − 0.5`; a grid is stored with linear index
//! `x·R² + y·R + z` (tensor dims 2, 3, 4 of `[1, 1, R, R, R]` are x, y, z).

pub mod contacts;
pub mod flexicubes;
pub mod fps;
pub mod frames;
pub mod io_gltf;
pub mod io_obj;
pub mod io_ply;
pub mod kdtree;
pub mod mc;
pub mod mesh;
pub mod metrics;
pub mod rng;
pub mod sample;
pub mod voxelize;

pub use contacts::{read_contacts, read_contacts_in_frame, write_contacts, OutsideFrame};
pub use fps::fps;
pub use frames::{normalize_to_unit, obb, obb_scale_match, read_pose, Obb, Similarity};
pub use mc::{
    keep_largest_component, keep_largest_component_joined, marching_cubes, marching_cubes_padded,
    mesh_from_binary, PAD_LOGIT,
};
pub use mesh::{read_mesh, write_mesh, Mesh};
pub use metrics::{
    contact_distance, evaluate, point_mesh_distance, volumetric_iou, ContactStats, Metrics,
};
pub use sample::sample_surface;
pub use voxelize::voxelize;

/// Centre of voxel `i` of an `res`-cell grid on [-0.5, 0.5]: `(i + 0.5)/res − 0.5`.
#[inline]
pub fn voxel_centre(i: f32, res: usize) -> f32 {
    (i + 0.5) / res as f32 - 0.5
}
