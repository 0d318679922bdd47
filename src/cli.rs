//! The command line: `rig <command> …`. Every subcommand's `--help` explains its options.

use crate::commands::queue;
use crate::commands::{
    calibrate, controller, export, import, mvs, normals, ports, reconstruct, scan, sim, train_ps,
    verify,
};
use crate::commands::{config, doctor, eval, hull, report};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Capture-and-reconstruct rig controller for multi-view photometric stereo.
///
/// A rig is a turntable and 72–96 LEDs on one controller (serial), plus a camera. `rig` drives
/// it, and a simulated rig (`rig sim …`) stands in for the hardware anywhere.
#[derive(Debug, Parser)]
#[command(name = "rig", version, propagate_version = true, after_help = EXAMPLES)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,

    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,

    /// Log format on stderr: human-readable text, or one JSON object per line for unattended
    /// runs (which also logs progress, one record per view, at the default level).
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    pub log: LogFormat,

    /// Scan store root (scans go to ROOT/OBJECT/TIMESTAMP); default: rig.toml's `store`, else
    /// ./scans.
    #[arg(long, global = true, value_name = "DIR")]
    pub store: Option<PathBuf>,
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// For a person at a terminal.
    Text,
    /// One JSON object per line.
    Json,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Capture a scan (views × lights + dark frames) into the scan store, or resume one.
    Scan(scan::ScanArgs),
    /// Calibrate the rig: camera intrinsics, turntable axis, lights, camera response, flat-field,
    /// LED drift (writes calibration.toml).
    Calibrate(calibrate::CalibrateArgs),
    /// Check a scan folder's completeness and every frame's checksum.
    Verify(verify::VerifyArgs),
    /// Write a complete scan in another dataset layout (DiLiGenT-MV).
    Export(export::ExportArgs),
    /// Make a scan-store folder from a DiLiGenT-MV object folder (fitting the turntable axis).
    Import(import::ImportArgs),
    /// Photometric-stereo normals of one view (DiLiGenT folder or scan view).
    Normals(normals::NormalsArgs),
    /// Multi-view-stereo depth and confidence per view and a fused point cloud (scan folder).
    Mvs(mvs::MvsArgs),
    /// The visual-hull baseline of a scan: carved from the masks, meshed watertight (PLY).
    Hull(hull::HullArgs),
    /// A reconstructed mesh against the ground truth: Chamfer, F-score, normal error (JSON).
    Eval(eval::EvalArgs),
    /// Train the learned photometric-stereo prior (CNN-PS) on synthetic observation maps.
    TrainPs(train_ps::TrainPsArgs),
    /// Reconstruct a watertight mesh from a scan: priors, neural SDF, marching cubes.
    Reconstruct(reconstruct::ReconstructArgs),
    /// Talk to the turntable/LED controller on a serial port (status, home, move, lights).
    Controller(controller::ControllerArgs),
    /// Run parts of the simulated rig (the controller firmware on a pseudo-terminal).
    Sim(sim::SimArgs),
    /// List the serial ports on this machine, with USB serial numbers.
    Ports(ports::PortsArgs),
    /// Check rig.toml (`rig config check`): unknown keys, wrong types, missing files, ports.
    Config(config::ConfigArgs),
    /// Check this machine: serial ports, cameras, GPU, free disk, calibration age.
    Doctor(doctor::DoctorArgs),
    /// Write a reconstruction's self-contained HTML report (SCAN_DIR/recon/report.html).
    Report(report::ReportArgs),
    /// The overnight job queue: queue scans and reconstructions, list them, run them.
    Queue(queue::QueueArgs),
}

const EXAMPLES: &str = "\
Examples:
  rig scan --object demo --sim            a full simulated scan into ./scans/demo/<time>
  rig scan --resume scans/demo/<time>     continue an interrupted scan
  rig scan --object cup --port PORT --calibration calibration.toml --camera /dev/video0
                                          a real rig; --camera nokhwa:0 (index) or
                                          nokhwa:NAME opens the camera through nokhwa
  rig verify scans/demo/<time>            completeness and checksums; non-zero on problems
  rig calibrate intrinsics --images 'b/*.png' --pattern 9x6 --square 25
                                          camera intrinsics from chessboard images
  rig calibrate turntable --sim           turntable axis (board on the table); then lights
  rig calibrate response --images 's/*.png' --exposures 1000,1600,... --dark d.png
                                          camera linearity (and curve); then flat-field, drift
  rig normals DIR --method robust         photometric-stereo normals of a DiLiGenT folder
  rig hull SCAN --out hull.ply            the visual-hull baseline mesh of a scan
  rig eval --mesh M.ply --dataset SCAN    Chamfer, F-score and normal error against gt/mesh.ply
  rig sim controller                      start a simulated controller; prints its port
  rig controller --port PORT status       what the controller reports
  rig controller --port PORT home         find the index mark
  rig controller --port PORT move 90      turn to 90 degrees
  rig controller --port PORT light 17 2000
  rig sim exercise --views 36 --lights 96 drive a simulated rig through a scan's sequence
  rig ports                               list serial ports
  rig config check                        validate rig.toml (file:line:col per problem)
  rig doctor                              ports, cameras, GPU, disk, calibration age
  rig report scans/demo/<time>            write recon/report.html for a reconstruction
  rig queue add scan --object cup --sim   queue a scan (any rig scan option) and its reconstruction
  rig queue add reconstruct DIR           queue a reconstruction of a scan folder
  rig queue run                           work through the queue (captures and reconstructions overlap)
  rig queue list                          every job's state, attempts, age and latest message";
