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

mod error;
mod link;
mod protocol;
mod session;

pub use error::GrblError;
pub use protocol::{
    GrblAxis, GrblFirmware, GrblSettings, MachineState, StatusReport, alarm_meaning, error_meaning,
};

use crate::error::HardwareError;
use crate::port::PortSelector;
use crate::sync::lock_unpoisoned as lock;
use crate::traits::{Turntable, angle_to_steps, steps_to_angle, trapezoid_duration};
use async_trait::async_trait;
use link::{Link, LinkState, Shared, is_link_error, open_link, resolve_port};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex as StdMutex, OnceLock};
use std::time::Duration;
use tokio::sync::{Mutex, watch};
use tokio::time::Instant;

/// The real-time soft reset (Ctrl-X).
const SOFT_RESET: u8 = 0x18;
/// How many `?` a status query sends before giving up.
const STATUS_ATTEMPTS: u32 = 3;
/// Reports carry three decimals: a position within this of the target is at the target.
const REPORT_RESOLUTION_DEG: f64 = 0.0015;
/// Longest pause between two attempts to reopen a vanished port.
const MAX_RECONNECT_BACKOFF: Duration = Duration::from_secs(4);
/// FluidNC's alarm for "axes with homing configured are not homed" (its homing lock).
const FLUIDNC_UNHOMED_ALARM: u8 = 14;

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

    fn last_position(&self) -> f64 {
        self.position_in(self.link_state())
            .map(|(_, p)| p)
            .unwrap_or(f64::NAN)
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
    fn trapezoid_matches_hand_computed_profiles() {
        let t = trapezoid_duration(90.0, 30.0, 60.0).as_secs_f64();
        assert!((t - 3.5).abs() < 1e-9, "{t}");
        let t = trapezoid_duration(5.0, 30.0, 60.0).as_secs_f64();
        assert!((t - 2.0 * (5.0f64 / 60.0).sqrt()).abs() < 1e-9, "{t}");
    }
}
