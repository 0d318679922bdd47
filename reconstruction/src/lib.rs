//! The reconstruction: from a scan's frames to a watertight mesh, and its evaluation.
//!
//! - [`scan`]: a scan folder as the reconstruction reads it (read-only: the frame layout, the
//!   frames, the calibration copy); [`files`]: output files written whole or not at all.
//! - [`priors`]: preprocessing (dark subtraction, radiometric corrections, masks), the
//!   photometric-stereo normals (least squares, robust, CNN-PS with MC-dropout uncertainty)
//!   and the multi-view-stereo depth with confidence.
//! - [`recon`]: the neural signed-distance field, its VolSDF training on the priors and the
//!   images (the device-resident sampler and optimiser), the pipeline and its checkpoints.
//! - [`mesh`]: marching cubes and the visual hull; [`eval`]: Chamfer distance, F-score and
//!   normal error against a ground-truth mesh.
//!
//! What it is not for: capture. It knows nothing of the rig, the simulator, serial ports or
//! cameras, nor of the command line (the application maps its arguments onto the typed
//! options here), so it builds with a Rust toolchain alone — what a cluster node needs. The
//! CNN-PS training data come from outside through [`priors::cnn::TrainingSource`] (the
//! application synthesises them with the simulator's BRDFs).

pub mod eval;
pub mod files;
pub mod masks;
pub mod mesh;
pub mod priors;
pub mod recon;
pub mod scan;
