//! The file formats that the simulated rig (`sim`) and the reconstruction share, read and
//! written in one place so the two cannot drift apart:
//!
//! - [`mesh`]: triangle meshes, OBJ and PLY (ASCII and binary) in and out;
//! - [`bvh`]: the bounding-volume hierarchy over a mesh (ray casting for rendering, masks and
//!   evaluation);
//! - [`npy`]: NumPy `.npy` arrays of `f32` (ground truth, depth maps);
//! - [`png16`]: 16-bit linear PNG frames and 8-bit masks;
//! - [`matlab`]: the MATLAB Level 5 MAT-file codec;
//! - [`diligent`]: the DiLiGenT-MV layout. Its normals and light directions use y up and z
//!   toward the camera; its readers and writers convert at this boundary, so everything they
//!   hand out is in the OpenCV camera frame used everywhere else.
//!
//! What it is not for: anything that knows about the rig, the simulator's physics or the
//! reconstruction method. It depends on nalgebra, image and flate2 only.

pub mod bvh;
pub mod diligent;
pub mod matlab;
pub mod mesh;
pub mod npy;
pub mod png16;
