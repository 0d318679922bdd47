//! One module per subcommand: its clap arguments, their conversion into the library's types,
//! and its `run` (`rig sim render`'s is [`render`], for its size); [`args`] holds argument
//! types several commands share. A command never calls another command: what two need lives
//! in the library beneath (`crate::scan`, `crate::diligent_import`, …), and
//! `tests/it/layout.rs` checks that.

pub mod args;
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
