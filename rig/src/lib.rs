//! Rig hardware: the traits the capture sequencer drives, and the drivers behind them.
//!
//! - [`Turntable`] and [`LightArray`] (in [`traits`]) are the seam between the sequencer and
//!   any hardware: the native serial controller ([`SerialController`]), a G-code turntable, or
//!   the simulator in `sim/`. Optional capabilities (hardware-triggered strobes) are trait
//!   methods with a default "unsupported" answer, so a driver implements only what it has.
//! - [`camera::Camera`]: the camera seam, delivering linear 16-bit [`Frame`]s; its backends are
//!   [`v4l2`] (Linux), [`nokhwa_camera`] (Windows, macOS, and Linux through nokhwa) and
//!   [`aravis`] (GenICam cameras, GigE Vision and USB3 Vision, through libaravis loaded at run
//!   time), each behind its cargo feature ([`camera::BACKENDS`] lists those built in); their
//!   pixel formats and conversions live in [`pixel`]. Every backend runs its device on one
//!   shared worker, a thread per device (`camera::worker`: request and reply, time-out,
//!   re-open); Aravis, whose frames come from triggers, takes each frame in a job on it.
//! - [`controller`]: the async client for the controller protocol of `firmware-protocol`:
//!   handshake, request/response by sequence number with bounded retries, motion that resolves
//!   on `MotionDone`, reconnection when the port disappears.
//! - [`sequencer`]: the capture sequence (views × lights, dark frames, discards, retries,
//!   auto-exposure) on the traits, feeding a bounded channel of frames.
//! - [`port`]: naming serial ports by path or USB serial number, listing and opening them,
//!   with an error of its own ([`PortError`]).
//! - [`error`]: [`HardwareError`], the error of the traits; it names no driver, each driver's
//!   own error travels in it as a [`DeviceError`].
//!
//! Modules depend one way: drivers on `error`, `port`, `traits`, `camera` and `pixel`, never the
//! reverse, and no module on the backends; `tests/module_graph.rs` reads the `crate::` and
//! `super::` paths of every module and fails on a cycle.
//!
//! Nothing here knows about the simulator: it is tested against it, over a real pseudo-terminal.

#[cfg(feature = "aravis")]
pub mod aravis;
pub mod camera;
pub mod controller;
pub mod error;
pub mod grbl;
#[cfg(feature = "nokhwa")]
pub mod nokhwa_camera;
pub mod pixel;
pub mod port;
pub mod sequencer;
mod sync;
pub mod traits;
#[cfg(all(target_os = "linux", feature = "v4l2"))]
pub mod v4l2;

pub use camera::{Camera, Frame};

pub use controller::{ControllerError, ControllerOptions, LinkEvent, LinkStats, SerialController};
pub use error::{DeviceError, HardwareError};
pub use grbl::{GrblError, GrblOptions, GrblTurntable};
pub use port::{PortError, PortSelector, available_ports};
pub use sequencer::Rig;
pub use sync::lock_unpoisoned;
pub use traits::{Disturbances, LightArray, Turntable, angle_to_steps, steps_to_angle};
