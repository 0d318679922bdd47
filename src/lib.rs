//! The `rig` application: command-line interface and the orchestration behind it.
//!
//! The hardware lives in the `rig` crate (traits and drivers), the wire protocol in
//! `firmware-protocol`, the simulated rig in `sim`, calibration in `calibration`. This crate
//! ties them into the commands an operator runs; each command is a module of [`commands`] with
//! a clap argument struct and an async `run`.

pub mod cli;
pub mod commands;
pub mod config;
pub mod eval;
pub mod mesh;
pub mod priors;
pub mod profile;
pub mod queue;
pub mod recon;
pub mod report;
pub mod scan_radiometry;
pub mod store;
