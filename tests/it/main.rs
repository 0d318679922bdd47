//! The workspace's integration tests, in one test binary: every file here is a module of it,
//! so the app, burn and wgpu are linked once, not once per file (see each module's doc for
//! what it covers). `support` holds what several modules share.
//!
//! Run one module with `cargo test --test it MODULE::` (e.g. `cargo test --test it scan::`).

mod support;

// Needs the `aravis` camera backend (a default feature).
#[cfg(feature = "aravis")]
mod aravis_scan;
mod bad_inputs;
mod calibrate;
mod cli;
mod cluster_build;
mod config;
mod controller_link;
mod doctor;
mod eval;
mod firmware_scan;
mod grbl;
mod hdr;
mod layout;
mod materials;
mod mesh;
mod mvs;
mod normals;
mod queue;
mod reconstruct;
mod replay;
mod report;
mod scan;
mod scan_faults;
mod scan_priors;
