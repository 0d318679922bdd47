//! The `rig` application: command-line interface and the orchestration behind it.
//!
//! The hardware lives in the `rig` crate (traits and drivers), the wire protocol in
//! `firmware-protocol`, the simulated rig in `sim`, calibration in `calibration`, the shared
//! file formats in `formats` and the reconstruction (priors, neural SDF, meshing, evaluation)
//! in `reconstruction`. This crate ties them into the commands an operator runs; each command
//! is a module of [`commands`] with a clap argument struct and an async `run`, and converts its
//! arguments into the library's types. Beneath them, knowing nothing of the command line: the
//! scan library ([`scan`]: a request in, a summary out), the scan store (the capture side of
//! the scan folder, with the radiometry measured when a scan completes), `rig.toml`, scan profiles, the job queue, reports, DiLiGenT-MV import,
//! and the CNN-PS training data ([`training`], which need the simulator). No command calls
//! another; a library module never reaches up into [`commands`] or [`cli`].

pub mod cli;
pub mod commands;
pub mod config;
pub mod diligent_import;
pub mod profile;
pub mod queue;
pub mod report;
pub mod scan;
pub mod store;
pub mod training;
