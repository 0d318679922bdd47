//! The simulated rig: everything that stands in for hardware, so every path of the system runs
//! and is tested without a rig.
//!
//! - [`controller`]: the real controller state machine of `firmware-protocol`, driven in real
//!   time behind a pseudo-terminal, with fault injection (corrupted and dropped bytes, slow
//!   replies, stalls, unplugging). The host driver talks to it exactly as to the hardware.
//!
//! What it is not: a mock. It speaks the wire protocol over a real tty, and the state it
//! exposes (turntable position, lit LEDs) is the firmware state machine's own.

pub mod bvh;
pub mod controller;
pub mod demo;
pub mod diligent;
pub mod lights;
pub mod material;
pub mod mesh;
pub mod npy;
pub mod render;
pub mod scene;
pub mod sensor;
pub mod synthetic;

pub use controller::{
    ExecutedRequest, FaultInjection, SimController, SimControllerConfig, SimError,
};
