//! The wire protocol between the rig host and the turntable/LED controller, and the
//! controller-side state machine that answers it.
//!
//! This crate is shared, unchanged, by three programs: the host driver (`rig/`), the simulated
//! firmware (`sim/`) and the real firmware. Because all three compile the same message types,
//! the ends cannot drift apart. It is `#![no_std]` and never allocates, so it fits a
//! microcontroller.
//!
//! What it is for:
//! - [`message`]: the request, response and event types ([`HostMessage`], [`ControllerMessage`]).
//! - [`frame`]: framing — postcard body, CRC-32, COBS, `0x00` delimiters — and a streaming
//!   [`FrameDecoder`] that resynchronises after garbage.
//! - [`controller`]: the [`Controller`] state machine a firmware main loop drives with bytes in,
//!   bytes out and `tick(now)`; it owns the LED states and drives an [`Axis`].
//! - [`axis`]: the motion backend trait, and [`ModelAxis`], the simulator's motion model (real
//!   firmware implements [`Axis`] over a step generator).
//!
//! What it is not for: I/O, timing sources, retries or reconnection. Those live in the host
//! driver and in the firmware's main loop. The byte-level format is documented, with examples
//! that are also tests, in `PROTOCOL.md` beside this crate.
#![no_std]
#![deny(missing_docs)]

pub mod axis;
pub mod controller;
pub mod frame;
pub mod message;
mod stepper;

pub use axis::{Axis, AxisEvent, ModelAxis, MotionLimits};
pub use controller::{Controller, ControllerConfig, ExecutionHook, MAX_LEDS, NoHook};
pub use frame::{
    FrameDecoder, FrameError, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, decode_payload, encode_frame,
};
pub use message::{
    Capabilities, ControllerMessage, ErrorCode, Event, FaultCode, Faults, HostMessage, Identity,
    PROTOCOL_VERSION, Request, Response, Seq, Status,
};
