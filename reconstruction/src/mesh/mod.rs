//! Meshing: scalar fields sampled on a grid, iso-surface extraction, mesh clean-up and checks,
//! and the visual-hull baseline.
//!
//! - [`marching_cubes`](mod@marching_cubes): [`ScalarGrid`] (sampled in batches from any field, a neural SDF
//!   included), the watertight iso-surface, [`largest_component`], [`is_watertight`],
//!   [`euler_characteristic`] and [`MeshSummary`] (the `mesh` block of `metrics.json`);
//! - [`views`]: the cameras, poses and silhouettes of a scan-store or DiLiGenT-MV folder, all
//!   that carving and evaluation need (no images are decoded beyond the masks);
//! - [`hull`]: the visual hull as a mesh whose surface sits on the silhouette boundaries, the
//!   floor every photometric method must beat.
//!
//! Conventions: millimetres, world frame = the turntable frame of `calibration.toml` (or a
//! DiLiGenT-MV dataset's own frame), signed fields negative inside, triangles counter-clockwise
//! seen from outside (as [`formats::mesh::TriangleMesh`]).

pub mod hull;
pub mod marching_cubes;
pub mod views;

pub use hull::{visual_hull_from_silhouettes, visual_hull_mesh};
pub use marching_cubes::{
    MeshSummary, ScalarGrid, euler_characteristic, is_watertight, largest_component,
    marching_cubes, sample_grid,
};
pub use views::{MaskedView, load_masked_views};
