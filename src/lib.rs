//! The `rig` application: command-line interface and the orchestration behind it.
//!
//! The hardware lives in the `rig` crate (traits and drivers), the wire protocol in
//! `firmware-protocol`, the simulated rig in `sim`, calibration in `calibration`, the shared
//! file formats in `formats` and the reconstruction (priors, neural SDF, meshing, evaluation)
//! in `reconstruction`. This crate ties them into the commands an operator runs; each command
//! is a module of [`commands`] with a clap argument struct and an async `run`. Beside them: the
//! scan store (the capture side of the scan folder), `rig.toml`, scan profiles, the job
//! queue, reports, and the CNN-PS training data ([`training`], which need the simulator).

pub mod cli;
pub mod commands;
pub mod config;
pub mod profile;
pub mod queue;
pub mod report;
pub mod scan_radiometry;
pub mod store;
pub mod training;
