//! The turntable axis as the [`Controller`](crate::Controller) sees it: start a move, home,
//! stop, and hear back when the motor has stopped.
//!
//! Two implementations exist. [`ModelAxis`] (here) integrates a floating-point trapezoidal
//! motion model and knows where the index mark would be; the simulator runs it. Real firmware
//! (`firmware/core`) implements [`Axis`] over a step generator that a hardware timer ticks: it
//! emits step and direction pulses and homes on a real index sensor. The controller's request
//! handling, faults and replies are the same for both.

use crate::stepper::Stepper;

/// What an [`Axis`] reports when motion ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisEvent {
    /// A move (or a stop) ended; the motor stands still.
    Stopped,
    /// A homing run ended on the index mark; the position is now 0 there.
    Homed,
    /// A homing run went a full revolution and a margin without finding the index mark.
    IndexNotFound,
}

/// The motion backend of a [`Controller`](crate::Controller).
///
/// The controller calls `move_to` and `home` only while the axis stands still, and calls
/// `poll` on every loop iteration; each run of motion ends in exactly one [`AxisEvent`]
/// (none after `halt`).
pub trait Axis {
    /// Position in steps from the index mark (meaningful once homed).
    fn position(&self) -> i32;
    /// Target of the current or last move.
    fn target(&self) -> i32;
    /// Whether the motor is turning (or homing).
    fn is_moving(&self) -> bool;
    /// Starts a trapezoidal move to `target`. A move to where the motor stands ends at once
    /// (the next `poll` reports [`AxisEvent::Stopped`]).
    fn move_to(&mut self, target: i32);
    /// Starts a homing run: forward (never backward, as an index sensor needs) to the index
    /// mark, which becomes position 0, ending there.
    fn home(&mut self);
    /// Decelerates to a stop; a homing run stopped this way ends unhomed ([`AxisEvent::Stopped`]).
    fn stop(&mut self);
    /// Stops dead (emergency stop, stall); reports nothing.
    fn halt(&mut self);
    /// Advances to `now_us` and reports motion that ended.
    fn poll(&mut self, now_us: u64) -> Option<AxisEvent>;
}

/// Speeds of a modelled or real axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotionLimits {
    /// Motor steps per turntable revolution.
    pub steps_per_rev: u32,
    /// Cruise speed, steps per second.
    pub max_speed_steps_per_s: u32,
    /// Acceleration and deceleration, steps per second squared.
    pub accel_steps_per_s2: u32,
}

/// The simulator's axis: a floating-point trapezoidal model with a modelled index mark at
/// `index_offset_steps` from the power-on position. It emits no step pulses.
pub struct ModelAxis {
    stepper: Stepper,
    limits: MotionLimits,
    /// Counter position of the next index mark (meaningful until homed).
    index_at_steps: i32,
    homing: bool,
    /// A run that ended at once (zero-length move or homing), reported by the next `poll`.
    ended: Option<AxisEvent>,
    now_us: Option<u64>,
}

impl ModelAxis {
    /// A motor at rest at position 0, with the index mark `index_offset_steps` ahead.
    pub fn new(limits: MotionLimits, index_offset_steps: i32) -> Self {
        Self {
            stepper: Stepper::new(),
            limits,
            index_at_steps: index_offset_steps,
            homing: false,
            ended: None,
            now_us: None,
        }
    }

    fn finish(&mut self) -> AxisEvent {
        if core::mem::take(&mut self.homing) {
            self.stepper.set_position(0);
            self.index_at_steps = 0;
            AxisEvent::Homed
        } else {
            AxisEvent::Stopped
        }
    }
}

impl Axis for ModelAxis {
    fn position(&self) -> i32 {
        self.stepper.position()
    }

    fn target(&self) -> i32 {
        self.stepper.target()
    }

    fn is_moving(&self) -> bool {
        self.stepper.is_moving()
    }

    fn move_to(&mut self, target: i32) {
        self.stepper.move_to(target);
        if !self.stepper.is_moving() {
            self.ended = Some(self.finish());
        }
    }

    fn home(&mut self) {
        let position = self.stepper.position();
        let steps_per_rev = self.limits.steps_per_rev.max(1) as i64;
        let ahead = (self.index_at_steps as i64 - position as i64).rem_euclid(steps_per_rev);
        self.homing = true;
        self.move_to(position + ahead as i32);
    }

    fn stop(&mut self) {
        // A homing run cut short has not found the index: the axis stays unhomed.
        self.homing = false;
        self.stepper
            .stop(self.limits.accel_steps_per_s2.max(1) as f64);
    }

    fn halt(&mut self) {
        self.homing = false;
        self.ended = None;
        self.stepper.halt();
    }

    fn poll(&mut self, now_us: u64) -> Option<AxisEvent> {
        let last = self.now_us.replace(now_us).unwrap_or(now_us);
        let dt_s = now_us.saturating_sub(last) as f64 / 1e6;
        if let Some(ended) = self.ended.take() {
            return Some(ended);
        }
        let speed = self.limits.max_speed_steps_per_s as f64;
        let accel = self.limits.accel_steps_per_s2.max(1) as f64;
        if self.stepper.advance(dt_s, speed, accel) {
            return Some(self.finish());
        }
        None
    }
}
