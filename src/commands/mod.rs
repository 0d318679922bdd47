//! One module per subcommand: its clap arguments and its `run`.

pub mod calibrate;
pub mod config;
pub mod controller;
pub mod doctor;
pub mod eval;
pub mod export;
pub mod hull;
pub mod import;
pub mod mvs;
pub mod normals;
pub mod ports;
pub mod queue;
pub mod reconstruct;
pub mod render;
pub mod report;
pub mod scan;
pub mod sim;
pub mod train_ps;
pub mod verify;
