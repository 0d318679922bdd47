//! Board-independent firmware of the rig controller: the `firmware-protocol` state machine on
//! real peripherals through embedded-hal 1.0 traits. `no_std`, no heap.
//!
//! What it is for:
//! - [`stepgen`]: step/direction pulses with a trapezoidal profile, one decision per hardware
//!   timer tick, and homing on the index sensor's edge;
//! - [`axis`]: that generator as the controller's [`firmware_protocol::Axis`], shared with the
//!   timer interrupt;
//! - [`leds`]: a daisy chain of TLC5947 constant-current drivers (12-bit, 24 channels each);
//! - [`firmware`]: the main loop — watchdog, stall and driver-fault inputs, motor enable, LED
//!   chain, camera trigger;
//! - [`boot`]: the boot counter reported in `Hello`;
//! - [`emulated`]: a step-counting turntable with an index flag, for boards without a motor
//!   (the QEMU build) and for tests;
//! - [`probe`]: the line the emulated board reports its outputs in, for the host's virtual
//!   camera.
//!
//! What it is not for: clocks, pin multiplexing, UART/USB drivers and interrupt vectors —
//! those are in the board crates (`firmware/lm3s6965`, `firmware/rp2040`).
#![no_std]
#![deny(missing_docs)]

pub mod axis;
pub mod boot;
pub mod emulated;
pub mod firmware;
pub mod leds;
pub mod probe;
pub mod stepgen;

pub use axis::{SharedStepGenerator, TimerAxis};
pub use boot::BootRecord;
pub use emulated::EmulatedTurntable;
pub use firmware::{Firmware, Lines, Watchdog};
pub use leds::{LedChainError, Tlc5947Chain};
pub use stepgen::{StepGenerator, StepLevels};
