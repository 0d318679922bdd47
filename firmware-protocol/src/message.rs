//! Message types carried by the frames.
//!
//! The host sends [`HostMessage`]s (a sequence number and a [`Request`]); the controller sends
//! [`ControllerMessage`]s: a [`Response`] echoing the request's sequence number, an unsolicited
//! [`Event`], or a [`ControllerMessage::FrameError`] for bytes it could not read as a frame.
//!
//! Variant order is part of the wire format (postcard encodes the variant index): append new
//! variants at the end and bump [`PROTOCOL_VERSION`] when an existing one changes.

use serde::{Deserialize, Serialize};

/// Version of this protocol; the host refuses a controller that reports another one.
pub const PROTOCOL_VERSION: u16 = 2;

/// The protocol versions whose `Hello` request and mismatch answer look the same on the wire,
/// so two ends of different versions can always tell each other which version they speak:
/// `Request::Hello` keeps variant 0 and its two fields, and a controller answers a `Hello` of
/// another version with [`Response::ProtocolMismatch`] naming its own (version 1 controllers
/// answered `Error(VersionMismatch)` instead).
pub const FIRST_VERSION_WITH_MISMATCH_REPLY: u16 = 2;

/// Request sequence number. The host increments it per request (wrapping); a retry of the same
/// request reuses it, which is how the controller recognises a repeat and answers it again
/// without executing it twice.
pub type Seq = u16;

/// One request from the host, tagged with its sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct HostMessage {
    /// Echoed by the reply.
    pub seq: Seq,
    /// What the host asks for.
    pub request: Request,
}

/// What the host can ask the controller to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Request {
    /// Start (or resume) a session. `session` is a random number chosen once per host process:
    /// a new value clears the controller's memory of answered sequence numbers, so a restarted
    /// host that reuses numbers is never answered from a previous session's replies.
    /// Answered with [`Response::Capabilities`] (which carries the controller's [`Identity`]),
    /// or [`Response::ProtocolMismatch`] when `protocol_version` is not the controller's.
    /// This variant's index and fields never change between protocol versions.
    Hello {
        /// The host's [`PROTOCOL_VERSION`].
        protocol_version: u16,
        /// Host session nonce.
        session: u32,
    },
    /// Turn forward to the index mark and zero the position there. Answered with `Ack` at once;
    /// [`Event::MotionDone`] follows when the motor has stopped.
    Home,
    /// Move to an absolute position in steps (absolute, so a retry is idempotent). Requires a
    /// homed axis. Answered with `Ack`; [`Event::MotionDone`] follows when the motor has stopped.
    MoveTo {
        /// Target position in motor steps from the index mark.
        position_steps: i32,
    },
    /// Decelerate to a stop. `MotionDone` reports where the motor stopped.
    Stop,
    /// Stop the motor at once and switch every LED off; latches the `EMERGENCY_STOP` fault
    /// (cleared by [`Request::ClearFaults`]) and forgets the home position.
    EmergencyStop,
    /// Answered with [`Response::Status`].
    QueryStatus,
    /// Set one LED's level; other LEDs keep theirs. Level 0 is off.
    SetLight {
        /// LED index, `0..led_count`.
        led: u16,
        /// `0..=max_led_level`.
        level: u16,
    },
    /// Switch every LED off.
    AllLightsOff,
    /// Light one LED for `duration_us` and pulse the camera trigger line with it (hardware
    /// triggered capture). Only on controllers whose capabilities say `has_trigger`.
    Strobe {
        /// LED index.
        led: u16,
        /// LED level during the strobe.
        level: u16,
        /// How long the LED stays lit, microseconds.
        duration_us: u32,
    },
    /// Answered with [`Response::Pong`]; for latency checks and keep-alive.
    Ping,
    /// Clear latched faults (stall, endstop, over-current, emergency stop). The axis stays
    /// unhomed until the next [`Request::Home`].
    ClearFaults,
}

impl Request {
    /// True for requests that only read state; executing them twice is harmless.
    pub fn is_query(&self) -> bool {
        matches!(
            self,
            Request::Hello { .. } | Request::QueryStatus | Request::Ping
        )
    }
}

/// The controller's answer to one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Response {
    /// Accepted (and, for motion, started).
    Ack,
    /// Answer to [`Request::Hello`].
    Capabilities(Capabilities),
    /// Answer to [`Request::QueryStatus`].
    Status(Status),
    /// Answer to [`Request::Ping`].
    Pong,
    /// Refused; nothing was executed.
    Error(ErrorCode),
    /// Answer to a [`Request::Hello`] of another protocol version: the version this controller
    /// speaks. Nothing else is answered until a `Hello` of that version arrives.
    ProtocolMismatch {
        /// The controller's [`PROTOCOL_VERSION`].
        protocol_version: u16,
    },
}

/// Which board and firmware answered, and whether it restarted: part of every `Hello` answer.
///
/// The host compares it across reconnects: another `board_serial` is another board (its LEDs
/// and calibration are not this scan's); the same board with `session_resumed == false` (or a
/// different `boot_count`) restarted, so its home position and everything lit are gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Identity {
    /// Firmware version, `[major, minor, patch]`.
    pub firmware_version: [u8; 3],
    /// Identifies the firmware build (the first 8 hex digits of its git commit, or a hash of
    /// the image); 0 when unknown.
    pub build_id: u32,
    /// The board's unique id (the RP2040's flash unique id; the MAC address on the LM3S6965).
    /// Its hexadecimal form is the USB serial number `--port usb:SERIAL` selects.
    pub board_serial: [u8; 8],
    /// Boots since the board was powered (watchdog and reset-pin restarts count), or since its
    /// counter was last lost; 1 for the first boot.
    pub boot_count: u32,
}

impl Identity {
    /// `board_serial` as the 16 upper-case hexadecimal digits a USB descriptor carries.
    pub fn serial_hex(&self) -> [u8; 16] {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        let mut out = [0u8; 16];
        for (i, byte) in self.board_serial.iter().enumerate() {
            out[2 * i] = HEX[(byte >> 4) as usize];
            out[2 * i + 1] = HEX[(byte & 0xF) as usize];
        }
        out
    }
}

/// What a controller is and can do, reported once per [`Request::Hello`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Capabilities {
    /// The controller's [`PROTOCOL_VERSION`].
    pub protocol_version: u16,
    /// Number of LEDs, indices `0..led_count`.
    pub led_count: u16,
    /// Motor steps per turntable revolution (after gearing and microstepping).
    pub steps_per_rev: u32,
    /// Highest LED level.
    pub max_led_level: u16,
    /// Whether [`Request::Strobe`] drives a camera trigger line.
    pub has_trigger: bool,
    /// Largest encoded frame the controller accepts, delimiters included.
    pub max_frame: u16,
    /// Cruise speed of moves, steps per second.
    pub max_speed_steps_per_s: u32,
    /// Acceleration and deceleration of moves, steps per second squared.
    pub accel_steps_per_s2: u32,
    /// The controller switches every LED off after this long without a valid frame from the host.
    pub safety_timeout_ms: u32,
    /// Which board and firmware this is.
    pub identity: Identity,
    /// Whether the controller already held this `Hello`'s session before it (a reconnect to a
    /// controller that kept running); false on the first `Hello` after the controller started.
    pub session_resumed: bool,
}

/// A snapshot of the controller's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Status {
    /// Current position, steps from the index mark.
    pub position: i32,
    /// Target of the current (or last) move.
    pub target: i32,
    /// Whether the motor is turning.
    pub moving: bool,
    /// Whether the position is referenced to the index mark.
    pub homed: bool,
    /// The lowest-numbered lit LED, if any.
    pub lit: Option<u16>,
    /// How many LEDs are lit.
    pub lit_count: u16,
    /// Latched faults.
    pub faults: Faults,
}

/// Latched fault flags, a bit set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Faults(pub u8);

impl Faults {
    /// The motor lost steps (it was blocked or overloaded).
    pub const STALL: u8 = 1 << 0;
    /// An end-stop switch closed.
    pub const ENDSTOP: u8 = 1 << 1;
    /// The LED or motor driver reported over-current.
    pub const OVER_CURRENT: u8 = 1 << 2;
    /// An emergency stop was requested.
    pub const EMERGENCY_STOP: u8 = 1 << 3;

    /// No fault latched.
    pub fn is_clear(self) -> bool {
        self.0 == 0
    }

    /// Whether `flag` (one of the constants) is set.
    pub fn contains(self, flag: u8) -> bool {
        self.0 & flag != 0
    }
}

/// Something the controller reports without being asked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Event {
    /// The motor has stopped (never sent when a move is merely accepted).
    MotionDone {
        /// Where it stopped, steps.
        position: i32,
    },
    /// A fault occurred (or the safety timeout switched the LEDs off).
    Fault {
        /// What happened.
        code: FaultCode,
    },
}

/// The cause carried by [`Event::Fault`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FaultCode {
    /// See [`Faults::STALL`].
    Stall,
    /// See [`Faults::ENDSTOP`].
    Endstop,
    /// See [`Faults::OVER_CURRENT`].
    OverCurrent,
    /// See [`Faults::EMERGENCY_STOP`].
    EmergencyStop,
    /// No valid frame from the host within the safety timeout, so every LED was switched off.
    /// Not latched: the next `SetLight` works as usual.
    HostSilent,
    /// Homing turned a full revolution (and a margin) without the index sensor firing: the
    /// sensor is unplugged, misaligned or broken, or the table is blocked. Not latched; the
    /// axis stays unhomed.
    IndexNotFound,
}

impl FaultCode {
    /// The latched flag for this fault, if it latches.
    pub fn flag(self) -> Option<u8> {
        match self {
            FaultCode::Stall => Some(Faults::STALL),
            FaultCode::Endstop => Some(Faults::ENDSTOP),
            FaultCode::OverCurrent => Some(Faults::OVER_CURRENT),
            FaultCode::EmergencyStop => Some(Faults::EMERGENCY_STOP),
            FaultCode::HostSilent | FaultCode::IndexNotFound => None,
        }
    }
}

/// Why a request was refused or a frame rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ErrorCode {
    /// The frame was intact but the request is not one this controller knows.
    UnknownMessage,
    /// The frame's CRC did not match (bytes were corrupted or lost on the line).
    BadCrc,
    /// A value is out of range (LED index, level, position limit, strobe duration).
    OutOfRange,
    /// Motion was requested before homing.
    NotHomed,
    /// The controller cannot do that now (a different move is in progress).
    Busy,
    /// A latched fault blocks the request; clear it first.
    Fault,
    /// The frame exceeded the maximum length.
    FrameTooLong,
    /// The bytes between delimiters were not valid COBS.
    BadFraming,
    /// The host's protocol version differs from the controller's.
    VersionMismatch,
    /// The request needs hardware this controller lacks (e.g. a trigger line).
    Unsupported,
    /// No `Hello` since the controller started: it restarted (reset, watchdog, power) since the
    /// host last greeted it, so its home position and lights are gone. The host greets it again
    /// (and re-homes) before repeating the request. Queries are answered without a greeting.
    NotGreeted,
}

/// Everything the controller sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ControllerMessage {
    /// The answer to the request with sequence number `seq`.
    Reply {
        /// The request's sequence number.
        seq: Seq,
        /// The answer.
        response: Response,
    },
    /// An unsolicited event.
    Event(Event),
    /// Bytes arrived that did not form a valid frame, so no sequence number could be read. The
    /// host answers this by retransmitting its outstanding request at once.
    FrameError(ErrorCode),
}
