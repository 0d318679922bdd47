//! A turntable on GRBL 1.1 firmware: G-code over a serial port.
//!
//! Many existing turntables are a stepper on a GRBL board, the rotary axis configured in
//! degrees (so GRBL's "mm" are degrees: `$100` is steps per degree, `$110` the maximum rate in
//! degrees per minute, `$120` the acceleration in degrees per second²).
//!
//! Protocol, as GRBL 1.1 speaks it:
//! - Every line gets exactly one `ok` or `error:n`, in order. The driver sends one line at a
//!   time and waits for its answer, so there is no ambiguity about which line an answer belongs
//!   to. `ok` to a motion line means *queued in the planner*, not executed.
//! - Completion of a move: after the motion line the driver sends `G4 P0`, a zero dwell, which
//!   GRBL acknowledges only once the planner has drained, i.e. the motion has finished. It then
//!   confirms with a status report (`?` → `<Idle|MPos:…|…>`) that the axis is idle at the target.
//! - Real-time bytes (`?` status, `!` feed hold, 0x18 soft reset) get no `ok`; they are written
//!   without waiting for the line in flight, so `stop()` works while a move is waiting.
//! - Asynchronous lines: `ALARM:n`, `[MSG:…]` and other bracketed lines, the banner after a
//!   reset. A reader thread splits the input by line (`\r\n`, pieces joined) and dispatches.
//!
//! Angles: degrees on the wire, radians in [`Turntable`]; positive is GRBL's positive axis
//! direction. Positions are work coordinates: `WPos` if GRBL reports it (`$10=0`), otherwise
//! `MPos − WCO`, with the offset read from `$#` at connect and from `WCO:` fields afterwards.
//!
//! Homing: with `$22=1` [`GrblTurntable::home_axis`] runs GRBL's `$H` cycle; without homing
//! switches it declares the current position zero with `G92 X0` (the user has to put the table on
//! its index mark). Either way angle 0 is the work zero, set with `G92` when needed. GRBL
//! forgets a `G92` offset on every soft reset, so after [`GrblTurntable::stop`] (which resets to
//! flush the planner) the driver puts the same work position back with `G92`.
//!
//! Moves are refused until the axis has been homed on this connection, and after an alarm or an
//! emergency stop until [`GrblTurntable::clear_alarm`] and a new home.
//!
//! Cable pulls and resets: when the port fails (unplugged, the board lost power) the next
//! operation, or the move waiting when it happened, reopens it — [`GrblOptions::reconnect_attempts`]
//! tries with doubling pauses, then [`GrblError::ReconnectFailed`] naming the port. It then asks
//! for a status report, lets a move that ran on while the cable was out finish, and decides
//! whether GRBL kept its position: it did not if a banner came that this driver did not ask
//! for, if GRBL is in the alarm state, or if the machine position is not where the last
//! command left it. A kept position is carried on (the `G92` zero restored after the flushing
//! reset). A lost one must be re-referenced before the next move: a machine with homing
//! (`$22=1`) is re-homed by the move itself; a table without homing switches is refused with
//! [`GrblError::ReferenceLost`] until the operator confirms where the table stands
//! ([`GrblOptions::assume_position_deg`], [`GrblTurntable::confirm_position_deg`]), since
//! declaring wherever it stands angle 0 would offset every view that follows. A resumed scan
//! on such a table ([`GrblOptions::resumed`]) starts in that state.
//!
//! FluidNC is accepted where it speaks GRBL's protocol: its banner (`Grbl 3.9 [FluidNC v3.9.1
//! (…) '$' for help]`), `$I` naming it ([`GrblTurntable::firmware`]), its `$$` that lists only
//! the settings it proxies from its YAML config (no homing rates: homing then gets
//! [`GrblOptions::homing_timeout`]), its `Starting` state while it boots, and its homing lock
//! raised as `ALARM:14` (Unhomed), which homing clears.

use crate::error::{ControllerError, HardwareError, describe_ports};
use crate::port::PortSelector;
use crate::traits::{Turntable, angle_to_steps, steps_to_angle, trapezoid_duration};
use async_trait::async_trait;
use serialport::SerialPort;
use std::collections::BTreeMap;
use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex as StdMutex, OnceLock};
use std::time::Duration;
use tokio::sync::{Mutex, oneshot, watch};
use tokio::time::Instant;

/// How long the reader thread blocks in one read: how quickly it notices the driver is gone.
const READ_POLL: Duration = Duration::from_millis(5);
/// Write time-out: a healthy port takes a G-code line at once.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);
/// The real-time soft reset (Ctrl-X).
const SOFT_RESET: u8 = 0x18;
/// Longest line the reader keeps; GRBL's own lines are far shorter.
const MAX_LINE: usize = 256;
/// How many `?` a status query sends before giving up.
const STATUS_ATTEMPTS: u32 = 3;
/// Reports carry three decimals: a position within this of the target is at the target.
const REPORT_RESOLUTION_DEG: f64 = 0.0015;
/// Longest pause between two attempts to reopen a vanished port.
const MAX_RECONNECT_BACKOFF: Duration = Duration::from_secs(4);
/// FluidNC's alarm for "axes with homing configured are not homed" (its homing lock).
const FLUIDNC_UNHOMED_ALARM: u8 = 14;

/// Which GRBL axis drives the turntable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GrblAxis {
    /// X: settings `$100`, `$110`, `$120`.
    #[default]
    X,
    /// Y: settings `$101`, `$111`, `$121`.
    Y,
    /// Z: settings `$102`, `$112`, `$122`.
    Z,
    /// A, on four-axis builds: settings `$103`, `$113`, `$123`.
    A,
}

impl GrblAxis {
    /// Position of the axis in status reports and in the settings' numbering.
    pub fn index(self) -> usize {
        match self {
            GrblAxis::X => 0,
            GrblAxis::Y => 1,
            GrblAxis::Z => 2,
            GrblAxis::A => 3,
        }
    }

    /// The G-code word letter.
    pub fn letter(self) -> char {
        match self {
            GrblAxis::X => 'X',
            GrblAxis::Y => 'Y',
            GrblAxis::Z => 'Z',
            GrblAxis::A => 'A',
        }
    }

    fn setting(self, base: u16) -> u16 {
        base + self.index() as u16
    }
}

/// Tunables of the GRBL driver.
#[derive(Debug, Clone)]
pub struct GrblOptions {
    /// Baud rate; GRBL 1.1 uses 115 200.
    pub baud_rate: u32,
    /// The turntable's axis.
    pub axis: GrblAxis,
    /// Feed rate in degrees per minute: moves become `G1 … F<rate>`. `None` moves with `G0` at
    /// the axis' maximum rate (`$110`).
    pub feed_rate: Option<f64>,
    /// How long a line that does not move waits for its `ok`, and a `?` for its report.
    pub reply_timeout: Duration,
    /// How long a soft reset waits for the banner (twice, resending the reset once).
    pub reset_timeout: Duration,
    /// Status poll interval while a move or homing runs (to see alarms even if a line is lost).
    pub status_poll_interval: Duration,
    /// Slack added to the computed motion time before a move counts as stuck.
    pub move_margin: Duration,
    /// How many times a vanished or failed port is reopened before giving up.
    pub reconnect_attempts: u32,
    /// Pause before the first reopening attempt; it doubles after each failed one (at most 4 s).
    pub reconnect_backoff: Duration,
    /// How long `$H` may take when `$$` does not list the homing rates (FluidNC keeps them in
    /// its YAML config).
    pub homing_timeout: Duration,
    /// This connection continues an interrupted scan: on a table without homing switches the
    /// position is unknown (the table stands wherever the scan stopped), so homing is refused
    /// until the operator confirms it ([`GrblOptions::assume_position_deg`]).
    pub resumed: bool,
    /// The operator's confirmation that the table now stands at this angle (degrees from its
    /// index mark; 0 = on the mark). Used once, by the first re-reference it is needed for (a
    /// resumed scan's home, or the move after a reset on a table without homing switches).
    pub assume_position_deg: Option<f64>,
}

impl Default for GrblOptions {
    fn default() -> Self {
        Self {
            baud_rate: 115_200,
            axis: GrblAxis::X,
            feed_rate: None,
            reply_timeout: Duration::from_secs(1),
            reset_timeout: Duration::from_millis(2500),
            status_poll_interval: Duration::from_millis(100),
            move_margin: Duration::from_secs(2),
            reconnect_attempts: 6,
            reconnect_backoff: Duration::from_millis(200),
            homing_timeout: Duration::from_secs(120),
            resumed: false,
            assume_position_deg: None,
        }
    }
}

/// Which GRBL-speaking firmware answered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GrblFirmware {
    /// GRBL 1.1 (AVR, or a port of it).
    Grbl {
        /// As the banner says, e.g. `1.1h`.
        version: String,
    },
    /// grblHAL.
    GrblHal {
        /// As the banner says.
        version: String,
    },
    /// FluidNC (ESP32), speaking GRBL 1.1's protocol.
    FluidNc {
        /// As the banner says, e.g. `v3.9.1`.
        version: String,
    },
}

impl GrblFirmware {
    /// Recognises the banner; `None` if it is not one this driver speaks to (GRBL 0.9, …).
    pub fn from_banner(line: &str) -> Option<Self> {
        let version = banner_version(line)?;
        if let Some(rest) = line.split_once("[FluidNC ").map(|(_, rest)| rest) {
            let version = rest.split_whitespace().next().unwrap_or("").to_string();
            return Some(GrblFirmware::FluidNc { version });
        }
        if !version.starts_with("1.") {
            return None;
        }
        let version = version.to_string();
        Some(if line.starts_with("GrblHAL") {
            GrblFirmware::GrblHal { version }
        } else {
            GrblFirmware::Grbl { version }
        })
    }
}

/// The settings the driver uses, read with `$$` at connect.
#[derive(Debug, Clone, PartialEq)]
pub struct GrblSettings {
    /// `$100+axis`: steps per degree.
    pub steps_per_degree: f64,
    /// `$110+axis`: maximum rate, degrees per minute.
    pub max_rate: f64,
    /// `$120+axis`: acceleration, degrees per second².
    pub acceleration: f64,
    /// `$22`: whether GRBL has a homing cycle (`$H`).
    pub homing_enabled: bool,
    /// `$25`: homing seek rate, degrees per minute (the maximum rate if absent).
    pub homing_seek_rate: f64,
    /// Every `$n=value` line, by number.
    pub all: BTreeMap<u16, f64>,
}

impl GrblSettings {
    /// Parses the lines `$$` prints (`$100=250.000`, possibly followed by a comment).
    pub fn parse(lines: &[String], axis: GrblAxis) -> Result<Self, String> {
        let all: BTreeMap<u16, f64> = lines.iter().filter_map(|l| parse_setting(l)).collect();
        let require = |number: u16, what: &str| match all.get(&number) {
            Some(&value) if value.is_finite() && value > 0.0 => Ok(value),
            Some(value) => Err(format!(
                "${number} ({what}) is {value}, not a positive number"
            )),
            None => Err(format!("`$$` did not list ${number} ({what})")),
        };
        let steps_per_degree = require(axis.setting(100), "steps per degree")?;
        let max_rate = require(axis.setting(110), "maximum rate")?;
        let acceleration = require(axis.setting(120), "acceleration")?;
        let homing_seek_rate = require(25, "homing seek rate").unwrap_or(max_rate);
        Ok(Self {
            steps_per_degree,
            max_rate,
            acceleration,
            homing_enabled: all.get(&22).is_some_and(|&v| v != 0.0),
            homing_seek_rate,
            all,
        })
    }

    /// Whole steps per revolution, `round(steps_per_degree × 360)`.
    pub fn steps_per_rev(&self) -> u32 {
        (self.steps_per_degree * 360.0).round() as u32
    }
}

fn parse_setting(line: &str) -> Option<(u16, f64)> {
    let (number, rest) = line.strip_prefix('$')?.split_once('=')?;
    let value = rest.split(|c: char| c.is_whitespace() || c == '(').next()?;
    Some((number.parse().ok()?, value.parse().ok()?))
}

/// GRBL's machine state, the first field of a status report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MachineState {
    /// Nothing to do.
    Idle,
    /// Executing motion.
    Run,
    /// Feed hold: `Hold:1` while decelerating, `Hold:0` once stopped.
    Hold(u8),
    /// Jogging.
    Jog,
    /// Locked by an alarm (or the homing lock at power-up).
    Alarm,
    /// Safety door, with its sub-state.
    Door(u8),
    /// G-code check mode.
    Check,
    /// Running the homing cycle.
    Home,
    /// Sleeping.
    Sleep,
    /// Something this driver does not know.
    Other(String),
}

impl MachineState {
    fn parse(field: &str) -> Self {
        let (name, sub) = match field.split_once(':') {
            Some((name, sub)) => (name, sub.parse().unwrap_or(0)),
            None => (field, 0),
        };
        match name {
            "Idle" => MachineState::Idle,
            "Run" => MachineState::Run,
            "Hold" => MachineState::Hold(sub),
            "Jog" => MachineState::Jog,
            "Alarm" => MachineState::Alarm,
            "Door" => MachineState::Door(sub),
            "Check" => MachineState::Check,
            "Home" => MachineState::Home,
            "Sleep" => MachineState::Sleep,
            _ => MachineState::Other(field.to_string()),
        }
    }
}

/// One status report, `<State|MPos:…|FS:…|WCO:…>`; fields the driver does not use are skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusReport {
    /// The machine state.
    pub state: MachineState,
    /// Machine position per axis, if reported (`$10=1`).
    pub mpos: Option<Vec<f64>>,
    /// Work position per axis, if reported (`$10=0`).
    pub wpos: Option<Vec<f64>>,
    /// Work coordinate offset, sent now and then and whenever it changed.
    pub wco: Option<Vec<f64>>,
    /// Current feed rate, if reported.
    pub feed: Option<f64>,
}

impl StatusReport {
    /// Parses a GRBL 1.1 status report line; `None` if it is not one.
    pub fn parse(line: &str) -> Option<Self> {
        let body = line.strip_prefix('<')?.strip_suffix('>')?;
        let mut fields = body.split('|');
        let mut report = StatusReport {
            state: MachineState::parse(fields.next()?),
            mpos: None,
            wpos: None,
            wco: None,
            feed: None,
        };
        let axes = |text: &str| -> Option<Vec<f64>> {
            text.split(',').map(|v| v.trim().parse().ok()).collect()
        };
        for field in fields {
            let Some((key, value)) = field.split_once(':') else {
                continue;
            };
            match key {
                "MPos" => report.mpos = Some(axes(value)?),
                "WPos" => report.wpos = Some(axes(value)?),
                "WCO" => report.wco = Some(axes(value)?),
                "FS" | "F" => report.feed = value.split(',').next()?.parse().ok(),
                _ => {}
            }
        }
        Some(report)
    }
}

/// The GRBL version in a banner such as `Grbl 1.1h ['$' for help]`.
fn banner_version(line: &str) -> Option<&str> {
    let mut words = line.split_whitespace();
    let name = words.next()?;
    if !(name == "Grbl" || name == "GrblHAL") || !line.contains("for help") {
        return None;
    }
    words.next()
}

/// What GRBL 1.1 alarm code `code` means.
pub fn alarm_meaning(code: u8) -> &'static str {
    match code {
        1 => "hard limit triggered; the position is likely lost, home again",
        2 => "soft limit: the target exceeds the machine travel; position retained",
        3 => "reset while in motion; the position may be lost, home again",
        4 => "probe fail: the probe is not in the expected initial state",
        5 => "probe fail: the probe did not contact within the programmed travel",
        6 => "homing fail: reset during the homing cycle",
        7 => "homing fail: the safety door was opened during homing",
        8 => "homing fail: pulling off did not clear the limit switch",
        9 => "homing fail: no limit switch within the search distance",
        10 => {
            "homing fail: the second switch of a dual axis was not found (FluidNC: spindle control)"
        }
        // Codes past 10 are FluidNC's.
        11 => "an input pin was active at startup (FluidNC)",
        12 => "homing fail: ambiguous switch (FluidNC)",
        13 => "hard stop (FluidNC)",
        14 => "unhomed: axes with homing configured must be homed first (FluidNC)",
        15 => "initialisation alarm (FluidNC)",
        16 => "I/O expander reset (FluidNC)",
        17 => "G-code error in a macro or file (FluidNC)",
        18 => "probe hit a hard limit (FluidNC)",
        _ => "an alarm code neither GRBL 1.1 nor FluidNC defines",
    }
}

/// What GRBL 1.1 error code `code` means.
pub fn error_meaning(code: u8) -> &'static str {
    match code {
        1 => "expected a command letter",
        2 => "bad number format",
        3 => "invalid '$' statement",
        4 => "negative value",
        5 => "homing is not enabled ($22)",
        6 => "step pulse shorter than 3 µs",
        7 => "EEPROM read failed, defaults restored",
        8 => "'$' command only valid when idle",
        9 => "G-code locked out during alarm or jog",
        10 => "soft limits need homing enabled",
        11 => "line too long",
        12 => "step rate above 30 kHz",
        13 => "safety door open",
        14 => "build info or startup line too long",
        15 => "jog target exceeds the machine travel",
        16 => "invalid jog command",
        17 => "laser mode needs PWM output",
        20 => "unsupported or invalid G-code command",
        21 => "more than one command of a modal group in the block",
        22 => "feed rate not set",
        23 => "command needs an integer value",
        24 => "more than one command needing axis words",
        25 => "repeated word in the block",
        26 => "no axis words where the command needs them",
        27 => "line number out of range",
        28 => "missing P or L value",
        29 => "unsupported work coordinate system",
        30 => "G53 needs G0 or G1",
        31 => "axis words without a motion command",
        32 => "arc without axis words in the plane",
        33 => "invalid motion target",
        34 => "invalid arc radius",
        35 => "arc without offset in the plane",
        36 => "unused value words in the block",
        37 => "tool length offset not on the tool axis",
        38 => "tool number too large",
        _ => "an error code GRBL 1.1 does not define",
    }
}

fn describe_alarm(code: &Option<u8>) -> String {
    match code {
        Some(code) => format!("ALARM:{code} ({})", alarm_meaning(*code)),
        None => "the alarm state (no code reported, e.g. the homing lock)".to_string(),
    }
}

/// What went wrong with a GRBL turntable. Every variant names the port.
#[derive(Debug, thiserror::Error)]
pub enum GrblError {
    /// The named port does not exist.
    #[error("serial port {port} does not exist; {}", describe_ports(available))]
    PortNotFound {
        /// The port as the user named it.
        port: String,
        /// Ports that do exist, for the message.
        available: Vec<String>,
    },
    /// The port exists but could not be opened.
    #[error("cannot open serial port {port}: {source}")]
    Open {
        /// The port path.
        port: String,
        /// What the OS said.
        #[source]
        source: serialport::Error,
    },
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

/// The answer to one line.
enum Reply {
    Ok(Vec<String>),
    Error(u8),
    /// A banner came first: the reset flushed the line.
    Reset,
}

struct Pending {
    reply: oneshot::Sender<Reply>,
    /// Lines that came between sending and the `ok` (`$$` settings, `$#` offsets, messages).
    lines: Vec<String>,
}

/// What the reader thread has seen; observed through a `watch` channel.
#[derive(Debug, Clone, Default)]
struct LinkState {
    status: Option<StatusReport>,
    statuses: u64,
    /// The latched alarm code, until `clear_alarm`.
    alarm: Option<u8>,
    alarms: u64,
    /// `[MSG:Reset to continue]`: GRBL ignores everything but a reset (after a hard limit).
    needs_reset: bool,
    resets: u64,
    banner: Option<String>,
    /// Work coordinate offset per axis, as far as known.
    wco: [f64; 4],
    /// The G54 offset: what the work offset falls back to when a reset drops `G92`.
    g54: [f64; 4],
    disconnected: bool,
}

struct Shared {
    pending: StdMutex<Option<Pending>>,
    state: watch::Sender<LinkState>,
}

impl Shared {
    fn resolve(&self, make: impl FnOnce(Vec<String>) -> Reply) {
        if let Some(pending) = lock(&self.pending).take() {
            let _ = pending.reply.send(make(pending.lines));
        }
    }

    fn handle_line(&self, line: &str) {
        if line.is_empty() {
            return;
        }
        if line == "ok" {
            self.resolve(Reply::Ok);
        } else if let Some(code) = line.strip_prefix("error:") {
            let code = code.trim().parse().unwrap_or(0);
            self.resolve(|_| Reply::Error(code));
        } else if let Some(code) = line.strip_prefix("ALARM:") {
            let code = code.trim().parse().ok();
            tracing::warn!(alarm = ?code, "GRBL alarm");
            self.state.send_modify(|s| {
                s.alarm = code.or(Some(0));
                s.alarms += 1;
            });
        } else if line.starts_with('<') {
            match StatusReport::parse(line) {
                Some(report) => self.state.send_modify(|s| {
                    if let Some(wco) = &report.wco {
                        for (slot, value) in s.wco.iter_mut().zip(wco) {
                            *slot = *value;
                        }
                    }
                    s.status = Some(report);
                    s.statuses += 1;
                }),
                None => tracing::debug!(line, "unparsable GRBL status report"),
            }
        } else if banner_version(line).is_some() {
            // The line in flight first: announcing the reset wakes the driver, whose next line
            // must not be taken for the flushed one.
            self.resolve(|_| Reply::Reset);
            self.state.send_modify(|s| {
                s.resets += 1;
                s.banner = Some(line.to_string());
                s.needs_reset = false;
                // A reset drops the G92 offset; G54 stays.
                s.wco = s.g54;
            });
        } else {
            if line == "[MSG:Reset to continue]" {
                self.state.send_modify(|s| s.needs_reset = true);
            }
            match lock(&self.pending).as_mut() {
                Some(pending) => pending.lines.push(line.to_string()),
                None => tracing::debug!(line, "GRBL says"),
            }
        }
    }
}

use crate::lock_unpoisoned as lock;

/// Splits the byte stream into lines at `\n`, dropping `\r`; pieces are joined across reads.
#[derive(Default)]
struct LineSplitter {
    line: Vec<u8>,
}

impl LineSplitter {
    fn push(&mut self, bytes: &[u8], mut each: impl FnMut(&str)) {
        for &byte in bytes {
            match byte {
                b'\n' => {
                    each(String::from_utf8_lossy(&self.line).trim());
                    self.line.clear();
                }
                b'\r' => {}
                _ if self.line.len() < MAX_LINE => self.line.push(byte),
                _ => {}
            }
        }
    }
}

fn reader_loop(mut port: Box<dyn SerialPort>, shared: Arc<Shared>, alive: Arc<AtomicBool>) {
    let mut buf = [0u8; 256];
    let mut lines = LineSplitter::default();
    while alive.load(Ordering::SeqCst) {
        match port.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => lines.push(&buf[..n], |line| shared.handle_line(line)),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                if alive.load(Ordering::SeqCst) {
                    tracing::warn!(error = %e, "GRBL port failed");
                }
                break;
            }
        }
    }
    // A reader told to stop (the driver dropped, or a new port replaced this one) says nothing.
    if alive.swap(false, Ordering::SeqCst) {
        shared.state.send_modify(|s| s.disconnected = true);
        // Dropping the sender wakes a waiting line with "disconnected".
        lock(&shared.pending).take();
    }
}

/// How a line ended, short of an error.
enum Outcome {
    Done(Vec<String>),
    Reset,
}

/// A turntable driven by GRBL 1.1. Cheap to clone; clones share the port.
#[derive(Clone)]
pub struct GrblTurntable {
    inner: Arc<Inner>,
}

/// The open port: its writing half and the flag that keeps its reader thread going.
struct Link {
    writer: Box<dyn SerialPort>,
    alive: Arc<AtomicBool>,
}

struct Inner {
    selector: PortSelector,
    port: String,
    options: GrblOptions,
    settings: OnceLock<GrblSettings>,
    firmware: OnceLock<GrblFirmware>,
    link: StdMutex<Link>,
    shared: Arc<Shared>,
    /// Holding this lock is holding the right to have a line in flight.
    commands: Mutex<()>,
    homed: AtomicBool,
    /// Angle 0 is a `G92` offset, to be restored after a reset.
    zero_by_g92: AtomicBool,
    /// Soft resets this driver sent; more banners than these mean GRBL restarted on its own.
    requested_resets: AtomicU64,
    /// The machine position the axis is at (or heading to) by the last command, while referenced.
    expected_mpos: StdMutex<Option<f64>>,
    /// Why the reference is lost, until the table is re-referenced.
    reference_lost: StdMutex<Option<String>>,
    /// The operator's confirmation of the table's angle, degrees, for the next re-reference.
    confirmed_deg: StdMutex<Option<f64>>,
    reconnects: AtomicU64,
}

impl Drop for Inner {
    fn drop(&mut self) {
        // The reader thread sees this within one READ_POLL and exits.
        lock(&self.link).alive.store(false, Ordering::SeqCst);
    }
}

/// Resolves the selector (again: a `usb:SERIAL` device may come back under another path).
fn resolve_port(selector: &PortSelector) -> Result<String, GrblError> {
    let path = selector.resolve().map_err(|e| match e {
        ControllerError::PortNotFound { port, available } => {
            GrblError::PortNotFound { port, available }
        }
        other => GrblError::Open {
            port: selector.to_string(),
            source: serialport::Error::new(serialport::ErrorKind::Unknown, other.to_string()),
        },
    })?;
    Ok(path.display().to_string())
}

/// Opens `port` and starts its reader thread.
fn open_link(port: &str, baud_rate: u32, shared: &Arc<Shared>) -> Result<Link, GrblError> {
    let open_error = |source| GrblError::Open {
        port: port.to_string(),
        source,
    };
    let (writer, reader) =
        crate::port::open_split(port, baud_rate, READ_POLL, WRITE_TIMEOUT).map_err(open_error)?;
    let alive = Arc::new(AtomicBool::new(true));
    shared.state.send_modify(|s| s.disconnected = false);
    let (thread_shared, thread_alive) = (Arc::clone(shared), Arc::clone(&alive));
    std::thread::Builder::new()
        .name(format!("rig-grbl-{port}"))
        .spawn(move || reader_loop(reader, thread_shared, thread_alive))
        .map_err(|e| open_error(serialport::Error::from(e)))?;
    Ok(Link { writer, alive })
}

/// A failure of the port itself (as opposed to GRBL's answer): worth reopening it.
fn is_link_error(error: &GrblError) -> bool {
    matches!(
        error,
        GrblError::Disconnected { .. } | GrblError::Write { .. }
    )
}

impl GrblTurntable {
    /// Opens the port, soft-resets GRBL, waits for its banner and reads its settings and work
    /// offsets. The axis is not homed yet: call [`Turntable::home`] before moving.
    pub async fn connect(selector: PortSelector, options: GrblOptions) -> Result<Self, GrblError> {
        let port = resolve_port(&selector)?;
        let (state, _) = watch::channel(LinkState::default());
        let shared = Arc::new(Shared {
            pending: StdMutex::new(None),
            state,
        });
        let link = open_link(&port, options.baud_rate, &shared)?;
        let confirmed = options.assume_position_deg;
        let inner = Arc::new(Inner {
            selector,
            port,
            options,
            settings: OnceLock::new(),
            firmware: OnceLock::new(),
            link: StdMutex::new(link),
            shared,
            commands: Mutex::new(()),
            homed: AtomicBool::new(false),
            zero_by_g92: AtomicBool::new(false),
            requested_resets: AtomicU64::new(0),
            expected_mpos: StdMutex::new(None),
            reference_lost: StdMutex::new(None),
            confirmed_deg: StdMutex::new(confirmed),
            reconnects: AtomicU64::new(0),
        });
        inner.greet().await?;
        if inner.options.resumed && !inner.settings().homing_enabled {
            *lock(&inner.reference_lost) = Some(
                "this connection resumes an interrupted scan, so the table stands wherever that \
                 scan left it (or was turned to since)"
                    .into(),
            );
        }
        Ok(Self { inner })
    }

    /// The firmware that answered (from its banner and `$I`).
    pub fn firmware(&self) -> &GrblFirmware {
        self.inner
            .firmware
            .get()
            .expect("set by connect before GrblTurntable exists")
    }

    /// How many times the port was reopened after failing.
    pub fn reconnects(&self) -> u64 {
        self.inner.reconnects.load(Ordering::Relaxed)
    }

    /// Why the table's position is unknown (a reset, a resumed scan), until it is re-referenced.
    pub fn reference_lost(&self) -> Option<String> {
        lock(&self.inner.reference_lost).clone()
    }

    /// The operator confirms that the table now stands at `degrees` from its index mark (0 = on
    /// the mark): the next re-reference a table without homing switches needs uses it, once.
    pub fn confirm_position_deg(&self, degrees: f64) {
        *lock(&self.inner.confirmed_deg) = Some(degrees);
    }

    /// The device path in use.
    pub fn port_name(&self) -> &str {
        &self.inner.port
    }

    /// The settings read at connect.
    pub fn settings(&self) -> &GrblSettings {
        self.inner.settings()
    }

    /// The banner of the last reset, e.g. `Grbl 1.1h ['$' for help]`.
    pub fn banner(&self) -> Option<String> {
        self.inner.link_state().banner
    }

    /// A fresh status report (reopening the port first if it failed).
    pub async fn status(&self) -> Result<StatusReport, GrblError> {
        self.inner.ensure_link().await?;
        Ok(self.inner.status().await?.0)
    }

    /// The axis' work position, degrees (reopening the port first if it failed).
    pub async fn position_deg(&self) -> Result<f64, GrblError> {
        self.inner.ensure_link().await?;
        Ok(self.inner.status().await?.1)
    }

    /// Sends one line (no line break in it) and returns what GRBL printed before its `ok`.
    /// An `ok` to a motion line means it is queued, not done. The line bypasses the driver's
    /// bookkeeping (homed, `G92` zero): use it for what the turntable API does not cover.
    pub async fn command(&self, line: &str) -> Result<Vec<String>, GrblError> {
        self.command_with_timeout(line, self.inner.options.reply_timeout)
            .await
    }

    /// [`GrblTurntable::command`] for lines answered late: `G4` waits for the planner to drain,
    /// `$H` for the homing cycle.
    pub async fn command_with_timeout(
        &self,
        line: &str,
        timeout: Duration,
    ) -> Result<Vec<String>, GrblError> {
        let _line = self.inner.commands.lock().await;
        let line = line.trim();
        match self.inner.exchange(line, timeout, false).await? {
            Outcome::Done(lines) => Ok(lines),
            Outcome::Reset => Err(GrblError::ResetDuring {
                port: self.inner.port.clone(),
                line: line.to_string(),
            }),
        }
    }

    /// Homes: `$H` if GRBL has homing (`$22=1`), otherwise declares the current position zero
    /// with `G92` (put the table on its index mark first). Refused while an alarm is latched.
    pub async fn home_axis(&self) -> Result<(), GrblError> {
        self.inner.home().await
    }

    /// Moves to an absolute angle in degrees (quantised to whole steps) and resolves once GRBL
    /// has finished the motion, with the angle reached.
    pub async fn move_to_degrees(&self, degrees: f64) -> Result<f64, GrblError> {
        let spr = self.inner.settings().steps_per_rev();
        let steps = (degrees / 360.0 * spr as f64).round() as i32;
        let reached = self.inner.move_to_steps(steps).await?;
        Ok(reached as f64 * 360.0 / spr as f64)
    }

    /// Feed hold (`!`), waits until GRBL has decelerated (`Hold:0`), then soft-resets to flush
    /// the rest of the move from the planner. A reset after a completed hold raises no alarm and
    /// keeps the position; the driver restores the `G92` zero the reset dropped. A move waiting
    /// in another task fails with [`GrblError::MoveInterrupted`] (or `ResetDuring`). It resets
    /// even when nothing moves (harmless), and does nothing in the alarm state. GRBL ignores a
    /// feed hold during `$H`: only [`GrblTurntable::soft_reset_now`] interrupts homing.
    pub async fn feed_hold_and_flush(&self) -> Result<(), GrblError> {
        self.inner.stop().await
    }

    /// Soft reset at once (0x18). If GRBL was moving it enters `ALARM:3`: clear it with
    /// [`GrblTurntable::clear_alarm`] and home again. Either way the axis counts as not homed.
    pub async fn soft_reset_now(&self) -> Result<(), GrblError> {
        self.inner.homed.store(false, Ordering::SeqCst);
        *lock(&self.inner.expected_mpos) = None;
        self.inner.soft_reset().await
    }

    /// Clears a latched alarm: a soft reset first if GRBL asked for one (hard and soft limits),
    /// then `$X`. The axis must be homed again before it moves.
    pub async fn clear_alarm(&self) -> Result<(), GrblError> {
        self.inner.clear_alarm().await
    }
}

impl Inner {
    fn settings(&self) -> &GrblSettings {
        self.settings
            .get()
            .expect("set by connect before GrblTurntable exists")
    }

    fn link_state(&self) -> LinkState {
        self.shared.state.borrow().clone()
    }

    fn write(&self, bytes: &[u8]) -> Result<(), GrblError> {
        let mut link = lock(&self.link);
        if !link.alive.load(Ordering::SeqCst) {
            return Err(self.disconnected());
        }
        link.writer
            .write_all(bytes)
            .and_then(|()| link.writer.flush())
            .map_err(|source| GrblError::Write {
                port: self.port.clone(),
                source,
            })
    }

    /// Reopens the port if it failed.
    async fn ensure_link(&self) -> Result<(), GrblError> {
        if self.link_down() {
            let _line = self.commands.lock().await;
            if self.link_down() {
                self.reconnect().await?;
            }
        }
        Ok(())
    }

    fn link_down(&self) -> bool {
        !lock(&self.link).alive.load(Ordering::SeqCst) || self.link_state().disconnected
    }

    /// The machine position of the axis in the last report.
    fn machine_position(&self, state: &LinkState) -> Option<f64> {
        let report = state.status.as_ref()?;
        let i = self.options.axis.index();
        match (&report.mpos, &report.wpos) {
            (Some(mpos), _) => mpos.get(i).copied(),
            (None, Some(wpos)) => wpos.get(i).map(|w| w + state.wco[i]),
            (None, None) => None,
        }
    }

    fn tolerance(&self) -> f64 {
        (0.5 / self.settings().steps_per_degree).max(REPORT_RESOLUTION_DEG)
    }

    fn lose_reference(&self, why: String) {
        tracing::warn!(port = %self.port, why, "GRBL turntable lost its reference");
        self.homed.store(false, Ordering::SeqCst);
        *lock(&self.expected_mpos) = None;
        *lock(&self.reference_lost) = Some(why);
    }

    /// A banner this driver did not ask for means GRBL restarted (power, watchdog, DTR).
    fn note_unexpected_resets(&self) -> bool {
        let resets = self.link_state().resets;
        // fetch_max, not swap: a soft reset counts itself before it writes 0x18, and its banner
        // comes later; a check in between (a concurrent move's) must not wind the count back to
        // the banners seen, or that banner would then look unrequested.
        let requested = self.requested_resets.fetch_max(resets, Ordering::SeqCst);
        if resets > requested && self.homed.load(Ordering::SeqCst) {
            self.lose_reference(
                "GRBL restarted (it printed its banner without a reset from this driver)".into(),
            );
            return true;
        }
        false
    }

    /// Reopens a vanished or failed port: bounded attempts with doubling pauses. Caller holds
    /// `commands`.
    async fn reconnect(&self) -> Result<(), GrblError> {
        let started = Instant::now();
        let attempts = self.options.reconnect_attempts.max(1);
        let mut pause = self.options.reconnect_backoff;
        let mut last = String::new();
        tracing::warn!(port = %self.port, "GRBL port failed; reopening it");
        for attempt in 1..=attempts {
            // USB re-enumeration takes a moment; so does a board that resets on open.
            tokio::time::sleep(pause).await;
            pause = (pause * 2).min(MAX_RECONNECT_BACKOFF);
            match self.reopen().await {
                Ok(()) => {
                    self.reconnects.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(port = %self.port, attempt, "GRBL port reopened");
                    return Ok(());
                }
                Err(e) => {
                    tracing::debug!(port = %self.port, attempt, error = %e, "GRBL not back yet");
                    lock(&self.link).alive.store(false, Ordering::SeqCst);
                    last = e.to_string();
                }
            }
        }
        Err(GrblError::ReconnectFailed {
            port: self.selector.to_string(),
            attempts,
            waited: started.elapsed(),
            last,
        })
    }

    /// One reopening: the port, a status report, the end of a move that ran on, whether GRBL
    /// kept its position, a flushing reset, the `G92` zero back.
    async fn reopen(&self) -> Result<(), GrblError> {
        let resets_before = self.link_state().resets;
        let port = resolve_port(&self.selector)?;
        let link = open_link(&port, self.options.baud_rate, &self.shared)?;
        let old = std::mem::replace(&mut *lock(&self.link), link);
        old.alive.store(false, Ordering::SeqCst);
        drop(old);
        let (mut report, _) = self.status().await?;
        // A move (or FluidNC's boot) goes on without the host: wait for it to end.
        let allowed = self.allowance(720.0, self.settings().max_rate);
        let started = Instant::now();
        while matches!(
            &report.state,
            MachineState::Run
                | MachineState::Jog
                | MachineState::Home
                | MachineState::Hold(1)
                | MachineState::Other(_)
        ) {
            if started.elapsed() > allowed {
                return Err(GrblError::NoAnswer {
                    port: self.port.clone(),
                    line: format!("? (until {:?} ends after the reconnect)", report.state),
                    waited: allowed,
                });
            }
            tokio::time::sleep(self.options.status_poll_interval).await;
            report = self.status().await?.0;
        }
        let state = self.link_state();
        let referenced = self.homed.load(Ordering::SeqCst);
        let expected = *lock(&self.expected_mpos);
        let mpos = self.machine_position(&state);
        let lost = if state.resets > resets_before {
            Some("GRBL restarted: it printed its banner when the port was reopened".to_string())
        } else if report.state == MachineState::Alarm {
            Some("GRBL is in the alarm state after the port was reopened (it restarted, or raised an alarm while the cable was out)".to_string())
        } else {
            match (expected, mpos) {
                (Some(expected), Some(mpos)) if (mpos - expected).abs() > self.tolerance() => {
                    Some(format!(
                        "GRBL's machine position is {mpos}° after the port was reopened, not the {expected}° it was commanded to (it restarted: power lost with the cable?)"
                    ))
                }
                _ => None,
            }
        };
        let wco = state.wco[self.options.axis.index()];
        // Whatever part of a line was in flight when the cable went must not run.
        self.soft_reset().await?;
        match lost {
            Some(why) if referenced => self.lose_reference(why),
            Some(_) => {}
            None if referenced && self.zero_by_g92.load(Ordering::SeqCst) => {
                if let Some(mpos) = mpos {
                    let work = mpos - wco;
                    self.line(&format!("G92 {}{work:.4}", self.options.axis.letter()))
                        .await?;
                }
            }
            None => {}
        }
        self.requested_resets
            .store(self.link_state().resets, Ordering::SeqCst);
        self.status().await?;
        Ok(())
    }

    /// Before a move: the port up, and a lost reference re-established (re-homing a machine
    /// with homing, the operator's confirmation on one without) or the move refused.
    async fn prepare_move(&self) -> Result<(), GrblError> {
        if self.link_down() {
            self.reconnect().await?;
        }
        self.note_unexpected_resets();
        let Some(why) = lock(&self.reference_lost).clone() else {
            return Ok(());
        };
        if self.settings().homing_enabled {
            tracing::warn!(port = %self.port, why, "re-homing the turntable before the next move");
            self.home_locked().await
        } else {
            self.rereference(why).await
        }
    }

    /// A table without homing switches whose position is unknown: the operator's confirmed
    /// angle becomes the work position, or the request is refused.
    async fn rereference(&self, why: String) -> Result<(), GrblError> {
        let Some(degrees) = lock(&self.confirmed_deg).take() else {
            return Err(GrblError::ReferenceLost {
                port: self.port.clone(),
                why,
            });
        };
        let (report, _) = self.status().await?;
        if report.state == MachineState::Alarm {
            // The operator vouched for the position: unlock.
            self.line("$X").await?;
            self.shared.state.send_modify(|s| s.alarm = None);
        }
        self.line(&format!("G92 {}{degrees:.4}", self.options.axis.letter()))
            .await?;
        self.zero_by_g92.store(true, Ordering::SeqCst);
        self.settle_reference().await?;
        tracing::info!(port = %self.port, degrees, "turntable re-referenced at the operator's confirmed angle");
        Ok(())
    }

    /// Records a fresh reference: homed, nothing lost, the machine position to keep.
    async fn settle_reference(&self) -> Result<(), GrblError> {
        self.status().await?;
        *lock(&self.expected_mpos) = self.machine_position(&self.link_state());
        *lock(&self.reference_lost) = None;
        self.requested_resets
            .store(self.link_state().resets, Ordering::SeqCst);
        self.homed.store(true, Ordering::SeqCst);
        Ok(())
    }

    fn disconnected(&self) -> GrblError {
        GrblError::Disconnected {
            port: self.port.clone(),
        }
    }

    async fn greet(&self) -> Result<(), GrblError> {
        self.soft_reset().await?;
        let banner = self.link_state().banner.unwrap_or_default();
        let Some(mut firmware) = GrblFirmware::from_banner(&banner) else {
            return Err(GrblError::UnsupportedVersion {
                port: self.port.clone(),
                banner,
            });
        };
        // Build info: FluidNC names itself here even with a customised start message.
        match self.line("$I").await {
            Ok(lines) => {
                let version = lines.iter().find_map(|l| l.strip_prefix("[VER:"));
                if let Some(rest) = version.and_then(|v| v.split_once(" FluidNC ")) {
                    let version = rest.1.split_whitespace().next().unwrap_or("").to_string();
                    firmware = GrblFirmware::FluidNc { version };
                }
            }
            Err(GrblError::Command { .. }) => tracing::debug!("GRBL has no build info ($I)"),
            Err(e) => return Err(e),
        }
        let _ = self.firmware.set(firmware);
        let lines = self.line("$$").await?;
        let settings = GrblSettings::parse(&lines, self.options.axis).map_err(|message| {
            GrblError::Settings {
                port: self.port.clone(),
                message,
            }
        })?;
        let _ = self.settings.set(settings);
        // Work offsets, to turn MPos into work positions before GRBL sends a WCO field.
        match self.line("$#").await {
            Ok(lines) => {
                let offset = |name: &str| {
                    lines
                        .iter()
                        .find_map(|l| l.strip_prefix(&format!("[{name}:"))?.strip_suffix(']'))
                        .map(|values| {
                            let mut out = [0.0; 4];
                            for (slot, v) in out.iter_mut().zip(values.split(',')) {
                                *slot = v.parse().unwrap_or(0.0);
                            }
                            out
                        })
                        .unwrap_or_default()
                };
                let (g54, g92) = (offset("G54"), offset("G92"));
                self.shared.state.send_modify(|s| {
                    s.g54 = g54;
                    for i in 0..4 {
                        s.wco[i] = g54[i] + g92[i];
                    }
                });
            }
            Err(GrblError::Command { .. }) => tracing::debug!("GRBL does not list offsets ($#)"),
            Err(e) => return Err(e),
        }
        self.status().await?;
        // The banner of a board that reset on open was no surprise.
        self.requested_resets
            .store(self.link_state().resets, Ordering::SeqCst);
        Ok(())
    }

    /// Writes 0x18 and waits for the banner; resends once.
    async fn soft_reset(&self) -> Result<(), GrblError> {
        let mut rx = self.shared.state.subscribe();
        let before = rx.borrow_and_update().resets;
        for _ in 0..2 {
            self.requested_resets.fetch_add(1, Ordering::SeqCst);
            self.write(&[SOFT_RESET])?;
            let banner = tokio::time::timeout(
                self.options.reset_timeout,
                rx.wait_for(|s| s.resets > before || s.disconnected),
            )
            .await
            .map(|seen| seen.map(|s| s.disconnected));
            match banner {
                Ok(Ok(false)) => return Ok(()),
                Ok(_) => return Err(self.disconnected()),
                Err(_) => continue,
            }
        }
        Err(GrblError::NoBanner {
            port: self.port.clone(),
            waited: self.options.reset_timeout * 2,
        })
    }

    /// A fresh status report and the axis' work position in it.
    async fn status(&self) -> Result<(StatusReport, f64), GrblError> {
        let mut rx = self.shared.state.subscribe();
        for _ in 0..STATUS_ATTEMPTS {
            let before = rx.borrow_and_update().statuses;
            self.write(b"?")?;
            let seen = tokio::time::timeout(
                self.options.reply_timeout,
                rx.wait_for(|s| s.statuses > before || s.disconnected),
            )
            .await
            .map(|seen| seen.map(|s| s.clone()));
            match seen {
                Ok(Ok(state)) if !state.disconnected => return self.position_in(state),
                Ok(_) => return Err(self.disconnected()),
                Err(_) => continue,
            }
        }
        Err(GrblError::NoAnswer {
            port: self.port.clone(),
            line: "?".into(),
            waited: self.options.reply_timeout * STATUS_ATTEMPTS,
        })
    }

    fn position_in(&self, state: LinkState) -> Result<(StatusReport, f64), GrblError> {
        let report = state.status.ok_or_else(|| GrblError::Unexpected {
            port: self.port.clone(),
            what: "no status report yet".into(),
        })?;
        let i = self.options.axis.index();
        let position = match (&report.wpos, &report.mpos) {
            (Some(wpos), _) => wpos.get(i).copied(),
            (None, Some(mpos)) => mpos.get(i).map(|m| m - state.wco[i]),
            (None, None) => None,
        };
        match position {
            Some(position) => Ok((report, position)),
            None => Err(GrblError::Unexpected {
                port: self.port.clone(),
                what: format!(
                    "a status report without a position for axis {}: {report:?}",
                    self.options.axis.letter()
                ),
            }),
        }
    }

    fn last_position(&self) -> f64 {
        self.position_in(self.link_state())
            .map(|(_, p)| p)
            .unwrap_or(f64::NAN)
    }

    /// One line that does not move, answered within `reply_timeout`. Caller holds `commands`.
    async fn line(&self, line: &str) -> Result<Vec<String>, GrblError> {
        match self
            .exchange(line, self.options.reply_timeout, false)
            .await?
        {
            Outcome::Done(lines) => Ok(lines),
            Outcome::Reset => Err(GrblError::ResetDuring {
                port: self.port.clone(),
                line: line.to_string(),
            }),
        }
    }

    /// Sends `line` and waits for its answer. With `motion`, also polls the status while
    /// waiting, and takes an `<Alarm|…>` report as failure. Caller holds `commands`.
    async fn exchange(
        &self,
        line: &str,
        timeout: Duration,
        motion: bool,
    ) -> Result<Outcome, GrblError> {
        let (tx, mut reply) = oneshot::channel();
        let mut rx = self.shared.state.subscribe();
        let (alarms, statuses) = {
            let s = rx.borrow_and_update();
            (s.alarms, s.statuses)
        };
        *lock(&self.shared.pending) = Some(Pending {
            reply: tx,
            lines: Vec::new(),
        });
        self.write(format!("{line}\n").as_bytes())?;
        let deadline = Instant::now() + timeout;
        let mut poll = tokio::time::interval(self.options.status_poll_interval);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        poll.tick().await;
        let alarm = |code| GrblError::Alarm {
            port: self.port.clone(),
            code,
            during: line.to_string(),
        };
        let result = loop {
            tokio::select! {
                answer = &mut reply => break match answer {
                    Ok(Reply::Ok(lines)) => Ok(Outcome::Done(lines)),
                    Ok(Reply::Error(code)) => Err(GrblError::Command {
                        port: self.port.clone(),
                        line: line.to_string(),
                        code,
                    }),
                    Ok(Reply::Reset) => Ok(Outcome::Reset),
                    Err(_) => Err(self.disconnected()),
                },
                changed = rx.changed() => {
                    if changed.is_err() {
                        break Err(self.disconnected());
                    }
                    let s = rx.borrow_and_update().clone();
                    if s.disconnected {
                        break Err(self.disconnected());
                    }
                    if s.alarms != alarms {
                        break Err(alarm(s.alarm));
                    }
                    let in_alarm = s
                        .status
                        .as_ref()
                        .is_some_and(|r| r.state == MachineState::Alarm);
                    if motion && s.statuses != statuses && in_alarm {
                        break Err(alarm(s.alarm));
                    }
                }
                _ = poll.tick(), if motion => self.write(b"?")?,
                _ = tokio::time::sleep_until(deadline) => break Err(GrblError::NoAnswer {
                    port: self.port.clone(),
                    line: line.to_string(),
                    waited: timeout,
                }),
            }
        };
        if result.is_err() {
            // Whatever answer comes late must not be taken for the next line's.
            lock(&self.shared.pending).take();
        }
        result
    }

    /// Time a move of `distance` degrees may take: the trapezoidal profile at `rate` (degrees
    /// per minute) and the axis' acceleration, half as long again, plus the margin.
    fn allowance(&self, distance: f64, rate: f64) -> Duration {
        let expected = trapezoid_duration(
            distance,
            rate.max(1e-3) / 60.0,
            self.settings().acceleration,
        );
        expected.mul_f64(1.5) + self.options.move_margin
    }

    fn check_unlocked(&self) -> Result<(), GrblError> {
        let s = self.link_state();
        if s.alarm.is_some() || s.needs_reset {
            return Err(GrblError::Locked {
                port: self.port.clone(),
                code: s.alarm,
            });
        }
        Ok(())
    }

    async fn home(&self) -> Result<(), GrblError> {
        let _line = self.commands.lock().await;
        let mut reconnected = false;
        loop {
            if self.link_down() {
                self.reconnect().await?;
            }
            match self.home_locked().await {
                // Homing again after the port came back is the same request.
                Err(e) if is_link_error(&e) && !reconnected => reconnected = true,
                other => return other,
            }
        }
    }

    /// Homes (caller holds `commands`).
    async fn home_locked(&self) -> Result<(), GrblError> {
        let settings = self.settings().clone();
        let latched = self.link_state().alarm;
        // Homing is the remedy for the alarms that say the position is lost (a reset while
        // moving, FluidNC's homing lock); other alarms want clear_alarm() first.
        let homing_clears = settings.homing_enabled
            && matches!(latched, Some(3) | Some(FLUIDNC_UNHOMED_ALARM))
            && !self.link_state().needs_reset;
        if !homing_clears {
            self.check_unlocked()?;
        }
        if !settings.homing_enabled {
            self.note_unexpected_resets();
            let lost = lock(&self.reference_lost).clone();
            if let Some(why) = lost {
                return self.rereference(why).await;
            }
        }
        self.homed.store(false, Ordering::SeqCst);
        if settings.homing_enabled {
            let allowed = if settings.all.contains_key(&25) {
                // Search up to one and a half turns at the seek rate, then locate and pull off.
                let locate_rate = settings.all.get(&24).copied().unwrap_or(25.0).max(1e-3);
                let pull_off = settings.all.get(&27).copied().unwrap_or(1.0);
                self.allowance(540.0, settings.homing_seek_rate)
                    + Duration::from_secs_f64(4.0 * pull_off / locate_rate * 60.0)
            } else {
                // FluidNC keeps its homing rates in its config, not in `$$`.
                self.options.homing_timeout
            };
            if homing_clears {
                self.shared.state.send_modify(|s| s.alarm = None);
            }
            let outcome = self.exchange("$H", allowed, true).await;
            if homing_clears && outcome.is_err() {
                self.shared
                    .state
                    .send_modify(|s| s.alarm = s.alarm.or(latched));
            }
            if let Outcome::Reset = outcome? {
                return Err(GrblError::ResetDuring {
                    port: self.port.clone(),
                    line: "$H".into(),
                });
            }
        } else {
            let (report, _) = self.status().await?;
            if report.state == MachineState::Alarm {
                return Err(GrblError::Locked {
                    port: self.port.clone(),
                    code: None,
                });
            }
        }
        let (_, position) = self.status().await?;
        let tolerance = (0.5 / settings.steps_per_degree).max(REPORT_RESOLUTION_DEG);
        let needs_g92 = !settings.homing_enabled || position.abs() > tolerance;
        if needs_g92 {
            self.line(&format!("G92 {}0", self.options.axis.letter()))
                .await?;
        }
        self.zero_by_g92.store(needs_g92, Ordering::SeqCst);
        self.settle_reference().await
    }

    async fn move_to_steps(&self, target_steps: i32) -> Result<i32, GrblError> {
        let _line = self.commands.lock().await;
        let mut retries = 0;
        loop {
            self.prepare_move().await?;
            match self.move_once(target_steps).await {
                // The port failed mid-move: reopen it (which waits for the motion to end and
                // checks the position), then the same absolute move again: a no-op if it
                // finished, the rest of it if not, after re-referencing if GRBL restarted.
                Err(e) if is_link_error(&e) && retries < 2 => {
                    tracing::warn!(port = %self.port, error = %e, "GRBL port failed during a move");
                    retries += 1;
                }
                // GRBL restarted under the move with the port open.
                Err(e) if retries < 2 && self.note_unexpected_resets() => {
                    tracing::warn!(port = %self.port, error = %e, "GRBL restarted during a move");
                    retries += 1;
                }
                other => return other,
            }
        }
    }

    /// One attempt at a move (caller holds `commands`).
    async fn move_once(&self, target_steps: i32) -> Result<i32, GrblError> {
        let settings = self.settings().clone();
        let spr = settings.steps_per_rev();
        let target_deg = target_steps as f64 * 360.0 / spr as f64;
        self.check_unlocked()?;
        if !self.homed.load(Ordering::SeqCst) {
            return Err(GrblError::NotHomed {
                port: self.port.clone(),
            });
        }
        let (report, start) = self.status().await?;
        if report.state == MachineState::Alarm {
            return Err(GrblError::Locked {
                port: self.port.clone(),
                code: self.link_state().alarm,
            });
        }
        let axis = self.options.axis.letter();
        let (line, rate) = match self.options.feed_rate {
            Some(feed) => (
                format!("G21 G90 G1 {axis}{target_deg:.4} F{feed:.3}"),
                feed.min(settings.max_rate),
            ),
            None => (
                format!("G21 G90 G0 {axis}{target_deg:.4}"),
                settings.max_rate,
            ),
        };
        let allowed = self.allowance((target_deg - start).abs(), rate);
        // Where the axis will be when the motion is over, so a reconnect can check it.
        let wco = self.link_state().wco[self.options.axis.index()];
        *lock(&self.expected_mpos) = Some(target_deg + wco);
        let interrupted = |position_deg: f64, reason: &str| GrblError::MoveInterrupted {
            port: self.port.clone(),
            target_deg,
            position_deg,
            reason: reason.to_string(),
        };
        let reset_reason = "a soft reset (stop or emergency stop) cut the move short";
        // `ok` here only means the block is in GRBL's planner.
        if let Outcome::Reset = self
            .exchange(&line, self.options.reply_timeout, false)
            .await?
        {
            return Err(interrupted(self.last_position(), reset_reason));
        }
        // A zero dwell is acknowledged once the planner has drained: the motion is over.
        let started = Instant::now();
        match self.exchange("G4 P0", allowed, true).await {
            Ok(Outcome::Done(_)) => {}
            Ok(Outcome::Reset) => return Err(interrupted(self.last_position(), reset_reason)),
            Err(GrblError::NoAnswer { .. }) => {
                return Err(GrblError::MoveTimeout {
                    port: self.port.clone(),
                    target_deg,
                    position_deg: self.status().await.map(|s| s.1).unwrap_or(f64::NAN),
                    waited: allowed,
                });
            }
            Err(e) => return Err(e),
        }
        // Confirm with the status report: idle, at the target.
        let position = loop {
            let (report, position) = self.status().await?;
            match report.state {
                MachineState::Idle => break position,
                MachineState::Alarm => {
                    return Err(GrblError::Alarm {
                        port: self.port.clone(),
                        code: self.link_state().alarm,
                        during: line,
                    });
                }
                _ if started.elapsed() >= allowed => {
                    return Err(GrblError::MoveTimeout {
                        port: self.port.clone(),
                        target_deg,
                        position_deg: position,
                        waited: allowed,
                    });
                }
                _ => tokio::time::sleep(self.options.status_poll_interval).await,
            }
        };
        let tolerance = (0.5 / settings.steps_per_degree).max(REPORT_RESOLUTION_DEG);
        if (position - target_deg).abs() > tolerance {
            return Err(interrupted(
                position,
                "GRBL is idle short of the target (feed hold or reset?)",
            ));
        }
        Ok(target_steps)
    }

    async fn stop(&self) -> Result<(), GrblError> {
        let (report, _) = self.status().await?;
        if report.state == MachineState::Alarm {
            // Nothing moves in the alarm state.
            return Ok(());
        }
        self.write(b"!")?;
        let settings = self.settings();
        let deceleration = settings.max_rate / 60.0 / settings.acceleration;
        let allowed = Duration::from_secs_f64(deceleration * 1.5) + self.options.move_margin;
        let started = Instant::now();
        let poll = self
            .options
            .status_poll_interval
            .min(Duration::from_millis(20));
        let held_at = loop {
            let (report, position) = self.status().await?;
            match report.state {
                MachineState::Hold(0) | MachineState::Idle => break position,
                MachineState::Alarm => {
                    return Err(GrblError::Alarm {
                        port: self.port.clone(),
                        code: self.link_state().alarm,
                        during: "feed hold".into(),
                    });
                }
                _ if started.elapsed() >= allowed => {
                    return Err(GrblError::NoAnswer {
                        port: self.port.clone(),
                        line: "! (feed hold to Hold:0)".into(),
                        waited: allowed,
                    });
                }
                _ => tokio::time::sleep(poll).await,
            }
        };
        // Flush the held rest of the move; after a completed hold this raises no alarm.
        self.soft_reset().await?;
        let _line = self.commands.lock().await;
        if self.zero_by_g92.load(Ordering::SeqCst) && self.homed.load(Ordering::SeqCst) {
            self.line(&format!("G92 {}{held_at:.4}", self.options.axis.letter()))
                .await?;
        }
        // Re-read the position, so the link state holds the offset as GRBL now has it.
        self.status().await?;
        if self.homed.load(Ordering::SeqCst) {
            *lock(&self.expected_mpos) = self.machine_position(&self.link_state());
        }
        Ok(())
    }

    async fn clear_alarm(&self) -> Result<(), GrblError> {
        let _line = self.commands.lock().await;
        let s = self.link_state();
        // After a hard or soft limit GRBL takes nothing but a reset.
        if s.needs_reset || matches!(s.alarm, Some(1 | 2)) {
            self.soft_reset().await?;
        }
        self.line("$X").await?;
        if s.alarm.is_some() {
            self.homed.store(false, Ordering::SeqCst);
        }
        self.shared.state.send_modify(|s| {
            s.alarm = None;
            s.needs_reset = false;
        });
        Ok(())
    }
}

#[async_trait]
impl Turntable for GrblTurntable {
    async fn home(&self) -> Result<(), HardwareError> {
        Ok(self.home_axis().await?)
    }

    async fn move_to(&self, angle_rad: f64) -> Result<f64, HardwareError> {
        let spr = self.steps_per_rev();
        let reached = self
            .inner
            .move_to_steps(angle_to_steps(angle_rad, spr))
            .await?;
        Ok(steps_to_angle(reached, spr))
    }

    async fn angle(&self) -> Result<f64, HardwareError> {
        Ok(self.position_deg().await?.to_radians())
    }

    async fn stop(&self) -> Result<(), HardwareError> {
        Ok(self.feed_hold_and_flush().await?)
    }

    async fn emergency_stop(&self) -> Result<(), HardwareError> {
        Ok(self.soft_reset_now().await?)
    }

    fn steps_per_rev(&self) -> u32 {
        self.inner.settings().steps_per_rev()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_reports_parse_with_or_without_optional_fields() {
        let report = StatusReport::parse("<Run|MPos:12.500,0.000,-1.250|FS:500,0>").unwrap();
        assert_eq!(report.state, MachineState::Run);
        assert_eq!(report.mpos, Some(vec![12.5, 0.0, -1.25]));
        assert_eq!(report.wpos, None);
        assert_eq!(report.feed, Some(500.0));

        let report = StatusReport::parse(
            "<Hold:0|WPos:1.000,2.000,3.000|Bf:15,128|FS:0,0|WCO:5.000,0.000,0.000|Ov:100,100,100>",
        )
        .unwrap();
        assert_eq!(report.state, MachineState::Hold(0));
        assert_eq!(report.wpos, Some(vec![1.0, 2.0, 3.0]));
        assert_eq!(report.wco, Some(vec![5.0, 0.0, 0.0]));

        assert_eq!(
            StatusReport::parse("<Alarm|MPos:0.000,0.000,0.000|FS:0,0|Pn:X>")
                .unwrap()
                .state,
            MachineState::Alarm
        );
        assert!(StatusReport::parse("ok").is_none());
        assert!(StatusReport::parse("<Idle|MPos:1.0,x,2.0>").is_none());
    }

    #[test]
    fn settings_give_steps_per_revolution_for_the_chosen_axis() {
        let lines: Vec<String> = [
            "$22=1",
            "$25=600.000",
            "$100=88.889",
            "$101=100.000 (y, step/mm)",
            "$110=3600.000",
            "$111=7200.000",
            "$120=50.000",
            "$121=100.000",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let x = GrblSettings::parse(&lines, GrblAxis::X).unwrap();
        assert_eq!(x.steps_per_rev(), 32_000);
        assert!(x.homing_enabled);
        assert_eq!(x.homing_seek_rate, 600.0);
        let y = GrblSettings::parse(&lines, GrblAxis::Y).unwrap();
        assert_eq!(y.steps_per_rev(), 36_000);
        assert_eq!((y.max_rate, y.acceleration), (7200.0, 100.0));
        let z = GrblSettings::parse(&lines, GrblAxis::Z).unwrap_err();
        assert!(z.contains("$102"), "{z}");
    }

    #[test]
    fn banners_are_recognised_and_versioned() {
        assert_eq!(banner_version("Grbl 1.1h ['$' for help]"), Some("1.1h"));
        assert_eq!(
            banner_version("GrblHAL 1.1f ['$' or '$HELP' for help]"),
            Some("1.1f")
        );
        assert_eq!(banner_version("Grbl 0.9j ['$' for help]"), Some("0.9j"));
        assert_eq!(banner_version("[MSG:'$H'|'$X' to unlock]"), None);
    }

    #[test]
    fn firmware_is_told_from_the_banner() {
        assert_eq!(
            GrblFirmware::from_banner("Grbl 3.9 [FluidNC v3.9.1 (wifi) '$' for help]"),
            Some(GrblFirmware::FluidNc {
                version: "v3.9.1".into()
            })
        );
        assert_eq!(
            GrblFirmware::from_banner("Grbl 1.1h ['$' for help]"),
            Some(GrblFirmware::Grbl {
                version: "1.1h".into()
            })
        );
        assert!(matches!(
            GrblFirmware::from_banner("GrblHAL 1.1f ['$' or '$HELP' for help]"),
            Some(GrblFirmware::GrblHal { .. })
        ));
        assert_eq!(GrblFirmware::from_banner("Grbl 0.9j ['$' for help]"), None);
        assert_eq!(GrblFirmware::from_banner("Grbl 3.9 ['$' for help]"), None);
        assert!(alarm_meaning(14).contains("unhomed"));
    }

    #[test]
    fn codes_have_meanings() {
        for code in 1..=9 {
            assert!(!alarm_meaning(code).contains("does not define"), "{code}");
        }
        assert!(alarm_meaning(1).contains("hard limit"));
        assert!(error_meaning(20).contains("unsupported"));
        let e = GrblError::Command {
            port: "/dev/ttyUSB0".into(),
            line: "G5 X1".into(),
            code: 20,
        };
        let text = e.to_string();
        assert!(
            text.contains("/dev/ttyUSB0") && text.contains("G5 X1") && text.contains("error:20")
        );
    }

    #[test]
    fn lines_arriving_in_pieces_are_joined() {
        let (state, _) = watch::channel(LinkState::default());
        let shared = Shared {
            pending: StdMutex::new(None),
            state,
        };
        let (tx, mut rx) = oneshot::channel();
        *lock(&shared.pending) = Some(Pending {
            reply: tx,
            lines: Vec::new(),
        });
        // "$100=100.000\r\n", a status report and "ok" arriving in three arbitrary pieces.
        let mut splitter = LineSplitter::default();
        for chunk in [
            &b"$100=1"[..],
            b"00.000\r\n<Idle|MPos:1.000,0,0|FS:0,0>\r",
            b"\nok\r\n",
        ] {
            splitter.push(chunk, |line| shared.handle_line(line));
        }
        match rx.try_recv() {
            Ok(Reply::Ok(lines)) => assert_eq!(lines, vec!["$100=100.000".to_string()]),
            _ => panic!("expected ok with the setting line"),
        }
        assert_eq!(shared.state.borrow().statuses, 1);
    }

    #[test]
    fn trapezoid_matches_hand_computed_profiles() {
        let t = trapezoid_duration(90.0, 30.0, 60.0).as_secs_f64();
        assert!((t - 3.5).abs() < 1e-9, "{t}");
        let t = trapezoid_duration(5.0, 30.0, 60.0).as_secs_f64();
        assert!((t - 2.0 * (5.0f64 / 60.0).sqrt()).abs() < 1e-9, "{t}");
    }
}
