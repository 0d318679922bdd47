//! The GRBL turntable's error ([`GrblError`]): every variant names the port.

use super::protocol::{describe_alarm, error_meaning};
use crate::error::DeviceError;
use crate::port::PortError;
use std::io;
use std::time::Duration;

/// What went wrong with a GRBL turntable. Every variant names the port.
#[derive(Debug, thiserror::Error)]
pub enum GrblError {
    /// The port does not exist or could not be opened.
    #[error(transparent)]
    Port(#[from] PortError),
    /// Writing to the port failed.
    #[error("writing to serial port {port} failed: {source}")]
    Write {
        /// The port path.
        port: String,
        /// What the OS said.
        #[source]
        source: io::Error,
    },
    /// The port closed (unplugged, or the controller went away).
    #[error("serial port {port} closed")]
    Disconnected {
        /// The port path.
        port: String,
    },
    /// No GRBL banner after a soft reset.
    #[error(
        "no GRBL banner on {port} within {waited:?} of a soft reset (not GRBL, or wrong baud rate?)"
    )]
    NoBanner {
        /// The port path.
        port: String,
        /// How long it was given.
        waited: Duration,
    },
    /// The banner names a GRBL other than 1.x.
    #[error("{port} answered the reset with `{banner}`; this driver speaks GRBL 1.1")]
    UnsupportedVersion {
        /// The port path.
        port: String,
        /// The banner line.
        banner: String,
    },
    /// The settings do not describe a usable axis.
    #[error("GRBL on {port}: {message}")]
    Settings {
        /// The port path.
        port: String,
        /// What is wrong.
        message: String,
    },
    /// A line (or a status query) got no answer in time.
    #[error("GRBL on {port} did not answer `{line}` within {waited:?}")]
    NoAnswer {
        /// The port path.
        port: String,
        /// The line sent.
        line: String,
        /// How long it was given.
        waited: Duration,
    },
    /// GRBL answered a line with `error:n`.
    #[error("GRBL on {port} rejected `{line}` with error:{code} ({})", error_meaning(*code))]
    Command {
        /// The port path.
        port: String,
        /// The offending line.
        line: String,
        /// GRBL's error code.
        code: u8,
    },
    /// GRBL raised an alarm while the driver waited for `during`.
    #[error("GRBL on {port} raised {} during `{during}`", describe_alarm(code))]
    Alarm {
        /// The port path.
        port: String,
        /// The alarm code, if an `ALARM:n` line came (a status `<Alarm|…>` alone has none).
        code: Option<u8>,
        /// The line or operation in progress.
        during: String,
    },
    /// An alarm is latched: nothing moves until it is cleared.
    #[error(
        "GRBL on {port} is locked by {}; moves are refused until clear_alarm() and home()",
        describe_alarm(code)
    )]
    Locked {
        /// The port path.
        port: String,
        /// The latched alarm code, if known.
        code: Option<u8>,
    },
    /// Not homed since connecting, an alarm or an emergency stop.
    #[error(
        "turntable on {port} is not homed (since connecting, an alarm or an emergency stop); call home() first"
    )]
    NotHomed {
        /// The port path.
        port: String,
    },
    /// A soft reset cut a line short.
    #[error("a soft reset on {port} cut `{line}` short")]
    ResetDuring {
        /// The port path.
        port: String,
        /// The line in flight.
        line: String,
    },
    /// A move did not finish in the time its distance, rate and acceleration allow.
    #[error(
        "move to {target_deg}° on {port} did not finish within {waited:?} (last position {position_deg}°)"
    )]
    MoveTimeout {
        /// The port path.
        port: String,
        /// The target, degrees.
        target_deg: f64,
        /// Last reported position, degrees.
        position_deg: f64,
        /// How long it was given.
        waited: Duration,
    },
    /// A move ended somewhere other than its target.
    #[error("move to {target_deg}° on {port} ended at {position_deg}°: {reason}")]
    MoveInterrupted {
        /// The port path.
        port: String,
        /// The target, degrees.
        target_deg: f64,
        /// Where it ended, degrees (NaN if unknown).
        position_deg: f64,
        /// Why, as far as the driver knows.
        reason: String,
    },
    /// The port vanished or failed and could not be reopened.
    #[error(
        "GRBL port {port} failed and did not come back after {attempts} attempts to reopen it over {waited:?} (last: {last}); check the cable and the board's power, then resume the scan"
    )]
    ReconnectFailed {
        /// The port as the user named it.
        port: String,
        /// Reopening attempts made.
        attempts: u32,
        /// Time spent trying.
        waited: Duration,
        /// Why the last attempt failed.
        last: String,
    },
    /// A table without homing switches whose position is not known: refused rather than
    /// offsetting every view.
    #[error(
        "turntable on {port} has no homing switches ($22=0) and its position is unknown: {why}. Taking wherever it stands as angle 0 would offset every view that follows. Turn the table to its index mark and confirm it (GrblOptions::assume_position_deg = Some(0.0), or GrblTurntable::confirm_position_deg(0.0)), or confirm the angle it stands at now"
    )]
    ReferenceLost {
        /// The port path.
        port: String,
        /// Why the position is unknown.
        why: String,
    },
    /// GRBL said something the driver cannot use.
    #[error("GRBL on {port} sent {what}")]
    Unexpected {
        /// The port path.
        port: String,
        /// What came.
        what: String,
    },
}

impl DeviceError for GrblError {
    /// A refusal the same request meets every time (not homed, the reference lost until the
    /// operator confirms it, a firmware or settings this driver cannot work with) cannot pass;
    /// what the port or the table did can.
    fn retry_can_help(&self) -> bool {
        !matches!(
            self,
            GrblError::NotHomed { .. }
                | GrblError::ReferenceLost { .. }
                | GrblError::UnsupportedVersion { .. }
                | GrblError::Settings { .. }
        )
    }
}
