//! The serial controller's error ([`ControllerError`]): what went wrong talking to the rig
//! controller, each variant naming the port.

use crate::error::DeviceError;
use crate::port::PortError;
use firmware_protocol::{ErrorCode, FaultCode};
use std::time::Duration;

/// What went wrong talking to the rig controller.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The port does not exist or could not be opened.
    #[error(transparent)]
    Port(#[from] PortError),
    /// The controller stopped answering a request.
    #[error("controller on {port} did not answer {request} after {attempts} attempts")]
    NoAnswer {
        /// The port path.
        port: String,
        /// The request, as text.
        request: String,
        /// How many times it was sent.
        attempts: u32,
    },
    /// The controller refused a request.
    #[error("controller on {port} refused {request}: {}", describe_code(*code))]
    Refused {
        /// The port path.
        port: String,
        /// The request, as text.
        request: String,
        /// The controller's reason.
        code: ErrorCode,
    },
    /// The controller answered with something that does not fit the request.
    #[error("controller on {port} answered {request} with {response}")]
    Unexpected {
        /// The port path.
        port: String,
        /// The request, as text.
        request: String,
        /// The answer, as text.
        response: String,
    },
    /// A different controller (or a reconfigured one) answered after a reconnect.
    #[error("controller on {port} changed after reconnecting: {what}")]
    Changed {
        /// The port path.
        port: String,
        /// What differs.
        what: String,
    },
    /// The controller speaks another protocol version (its firmware is older or newer than
    /// this program).
    #[error(
        "controller on {port} speaks protocol version {controller_version}, this program version {host_version}: flash the firmware that matches this rig program (docs/hardware.md)"
    )]
    ProtocolMismatch {
        /// The port path.
        port: String,
        /// This program's protocol version.
        host_version: u16,
        /// The controller's, as text ("1 or older" when a version 1 controller only refused).
        controller_version: String,
    },
    /// The port went away and did not come back in time.
    #[error("serial port {port} disappeared and did not come back within {waited:?}")]
    Disconnected {
        /// The port as configured.
        port: String,
        /// How long reconnection was tried.
        waited: Duration,
    },
    /// A move did not finish in the time its distance and speed allow.
    #[error(
        "move to {target} steps on {port} did not finish within {waited:?} (last position {position})"
    )]
    MoveTimeout {
        /// The port path.
        port: String,
        /// The target, steps.
        target: i32,
        /// Last reported position, steps.
        position: i32,
        /// How long it was given.
        waited: Duration,
    },
    /// A move ended somewhere other than its target.
    #[error("move to {target} steps on {port} ended at {position}: {reason}")]
    MoveInterrupted {
        /// The port path.
        port: String,
        /// The target, steps.
        target: i32,
        /// Where it ended, steps.
        position: i32,
        /// Why, as far as the controller tells.
        reason: String,
    },
    /// The controller reported a hardware fault.
    #[error("controller on {port} reported a fault: {code:?}")]
    Fault {
        /// The port path.
        port: String,
        /// The fault.
        code: FaultCode,
    },
}

impl ControllerError {
    /// Whether trying again later (a resume, a queue's retry) can succeed: false for a refusal
    /// that the same request meets every time (a value out of range, not homed, a feature or
    /// protocol the controller lacks, another controller on the port), true for what passes
    /// (no answer, a garbled frame, an unplugged cable, a fault a re-home clears).
    pub fn retry_can_help(&self) -> bool {
        match self {
            ControllerError::Refused { code, .. } => !matches!(
                code,
                ErrorCode::OutOfRange
                    | ErrorCode::NotHomed
                    | ErrorCode::UnknownMessage
                    | ErrorCode::VersionMismatch
                    | ErrorCode::Unsupported
            ),
            ControllerError::ProtocolMismatch { .. } | ControllerError::Changed { .. } => false,
            _ => true,
        }
    }
}

impl DeviceError for ControllerError {
    fn retry_can_help(&self) -> bool {
        ControllerError::retry_can_help(self)
    }
}

fn describe_code(code: ErrorCode) -> &'static str {
    match code {
        ErrorCode::UnknownMessage => "it does not know this request (firmware too old?)",
        ErrorCode::BadCrc => "the frame arrived corrupted",
        ErrorCode::OutOfRange => "a value is out of range",
        ErrorCode::NotHomed => "the turntable is not homed (run home first)",
        ErrorCode::Busy => "it is busy with another move",
        ErrorCode::Fault => "a fault is latched (clear it, then home)",
        ErrorCode::FrameTooLong => "the frame was too long",
        ErrorCode::BadFraming => "the frame was garbled",
        ErrorCode::VersionMismatch => "it speaks another protocol version",
        ErrorCode::Unsupported => "its hardware lacks this feature",
        ErrorCode::NotGreeted => "it restarted and has not been greeted since",
    }
}
