//! The reconstruction's priors (paper, sections 3.1–3.2): per-view surface normals from
//! photometric stereo and, later in the pipeline, positions from multi-view stereo, each with
//! its uncertainty, so the surface fit can trust each only where it is confident.
//!
//! - [`preprocess`]: one view's stack of images, dark-subtracted and intensity-normalised, its
//!   mask and its multi-view image.
//! - [`photometric`]: calibrated photometric stereo (least squares and a robust variant).
//! - [`cnn`]: the learned prior (CNN-PS on observation maps) with Monte-Carlo-dropout
//!   uncertainty, and its training (from any source of training pixels; the application
//!   synthesises them).
//! - [`mvs`]: multi-view stereo depth and confidence per view, fused into a point cloud.
//! - [`output`]: normal maps as DiLiGenT-style 16-bit PNG and `.npy`.

pub mod cnn;
pub mod mvs;
pub mod output;
pub mod photometric;
pub mod preprocess;
