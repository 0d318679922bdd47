//! Scanning as a library: a [`ScanRequest`] in, a [`ScanSummary`] out ([`run_scan`]). Every
//! caller goes through it: `rig scan` converts its arguments into a request, `rig calibrate`
//! builds one per target capture, and the queue stores one per job and runs it in a child
//! process. Nothing here knows the command line.
//!
//! A scan captures every view × light (plus dark frames) into a new folder of the store, or
//! continues an interrupted one, recapturing only what is missing or damaged. Ctrl-C finishes
//! the frame in flight, commits what was captured and leaves a resumable scan; so do SIGTERM
//! (a service manager or `kill`) and SIGHUP (the terminal closed), so no stop short of SIGKILL
//! leaves an LED lit.
//!
//! - [`request`]: the request types and their checks.
//! - [`session`]: the rig a scan runs on (simulated or real) and the calibration it carries.
//! - [`capture`](mod@capture): the sequencer and the writer thread, overlapped.
//! - [`run`]: the steps from request to summary.

pub mod capture;
pub mod request;
pub mod run;
pub mod session;

pub use capture::capture;
pub use request::{
    DEFAULT_SIM_LEDS, HardwareRequest, PlanOverrides, RigRequest, SIM_TARGETS, ScanRequest,
    SimulatedRigRequest, parse_resolution,
};
pub use run::{ScanSummary, run_scan};
pub use session::{calibration_for_camera, check_resume_focus, sim_target, simulated_rig_config};
