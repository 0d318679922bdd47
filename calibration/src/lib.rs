//! Calibration of the rig: the models every measurement is interpreted through, and (as the
//! calibration issue lands) the procedures that estimate them and the `calibration.toml` format.
//!
//! Today it holds the camera model, [`camera::CameraModel`]: pinhole intrinsics with OpenCV's
//! Brown–Conrady distortion (k1, k2, p1, p2, k3), projecting camera-frame points to pixels and
//! pixels back to rays. The renderer, the calibration solvers and the reconstruction all use
//! this one model, so they cannot disagree about what a pixel means.
//!
//! Frames and units follow DESIGN.md: camera frame is OpenCV's (x right, y down, z forward),
//! lengths in millimetres, geometry in `f64`. This crate stands alone on nalgebra; it knows
//! nothing about hardware or the simulator.

pub mod aruco;
pub mod aruco_detect;
pub mod camera;
pub mod charuco;
pub mod chessboard;
pub mod file;
pub mod geometry;
pub mod image;
pub mod intrinsics;
pub mod lights;
pub mod lm;
pub mod quality;
pub mod radiometry;
pub mod scan_radiometry;
pub mod stats;
pub mod target;
pub mod turntable;

pub use camera::{CameraModel, Distortion, Intrinsics};
pub use image::GrayImage;
