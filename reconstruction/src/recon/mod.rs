//! The reconstruction pipeline (paper, sections 3–4; DESIGN.md "Data flow"): a scan folder's
//! views → the PS and MVS priors with their confidences → a neural signed distance field fitted
//! by uncertainty-aware volume rendering → marching cubes → a watertight mesh in world mm, with
//! the priors' maps, a checkpoint and `metrics.json` beside it.
//!
//! - [`data`]: views, priors and the normalisation of the field's frame;
//! - [`field`]: the scene module (paper MLP or hash grid, radiance, VolSDF density);
//! - [`optimise`]: rays, sampling, rendering, the loss of eq. 6, Adam, checkpoints;
//! - [`pipeline`]: the whole run as `rig reconstruct` does it;
//! - [`prior_cache`]: the priors kept on disk, so a rerun does not recompute them;
//! - [`hash_kernel`], [`softplus_kernel`]: the field's custom kernels (CubeCL, and host loops
//!   on flex) with their hand-written backward passes;
//! - [`transfer`]: the host↔device boundary, where bytes and sync points are counted.

pub mod data;
pub mod device_rng;
pub mod field;
pub mod hash_kernel;
pub mod mesh;
pub mod optimise;
pub mod pipeline;
pub mod prior_cache;
pub mod sampler;
pub mod softplus_kernel;
pub mod transfer;
