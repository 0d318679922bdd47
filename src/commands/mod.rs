//! One module per subcommand: its clap arguments and its `run`.

pub mod calibrate;
pub mod controller;
pub mod export;
pub mod import;
pub mod mvs;
pub mod normals;
pub mod ports;
pub mod queue;
pub mod render;
pub mod scan;
pub mod sim;
pub mod train_ps;
pub mod verify;
