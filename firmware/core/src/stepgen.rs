//! Step and direction pulses with a trapezoidal speed profile, one decision per timer tick.
//!
//! A hardware timer interrupt calls [`StepGenerator::tick`] at a fixed rate (`tick_hz`, 10–40
//! kHz). Speed and acceleration are fixed-point (32 fractional bits of a step per tick), so the
//! profile is integer arithmetic only: the velocity grows by the acceleration each tick until
//! the stopping distance `v²/2a` reaches the steps still to go, then shrinks, never below a
//! crawl, so a move always ends on its exact step count. The phase accumulator emits a step
//! each time it passes a whole step; a step pulse is high for one tick, so the step rate is at
//! most half the tick rate.
//!
//! Homing uses the index sensor, sampled every tick: seek forward up to one revolution and a
//! margin, latch the step count at the sensor's rising edge, brake, redefine the latched count
//! as position 0, return to it. The latch makes the reference independent of the seek speed.

use firmware_protocol::{AxisEvent, MotionLimits};

/// One step in fixed point: 32 fractional bits.
const ONE_STEP: u64 = 1 << 32;

/// Homing seeks this fraction of a revolution beyond one full turn before giving up: room for
/// an index flag that the seek started on (it must pass the sensor's far edge first).
const HOMING_MARGIN_DIVISOR: u32 = 8;

/// Pin levels for one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepLevels {
    /// STEP line (a pulse is one tick high).
    pub step: bool,
    /// DIR line: true turns forward (increasing position).
    pub forward: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Homing {
    None,
    /// Turning forward, watching for the index edge.
    Seek,
    /// Saw the index at this (old) count; braking.
    Brake {
        index_at: i32,
    },
    /// Position redefined; returning to 0.
    Return,
}

/// The trapezoidal step generator. See the [module documentation](self).
#[derive(Debug, Clone)]
pub struct StepGenerator {
    limits: MotionLimits,
    accel_q: u64,
    vmax_q: u64,
    /// Remaining steps beyond which braking cannot be due yet (skips the division).
    max_brake_steps: u32,
    v_q: u64,
    phase: u64,
    position: i32,
    target: i32,
    forward: bool,
    moving: bool,
    step_high: bool,
    index_was_active: bool,
    homing: Homing,
    event: Option<AxisEvent>,
    steps_emitted: u64,
}

impl StepGenerator {
    /// A generator at rest at position 0, ticked `tick_hz` times a second. Speeds above half
    /// the tick rate are clamped to it.
    pub const fn new(limits: MotionLimits, tick_hz: u32) -> Self {
        const fn at_least(value: u64, floor: u64) -> u64 {
            if value < floor { floor } else { value }
        }
        let tick_hz = at_least(tick_hz as u64, 1);
        let accel = at_least(limits.accel_steps_per_s2 as u64, 1);
        let speed = at_least(limits.max_speed_steps_per_s as u64, 1);
        let accel_q = at_least((accel << 32) / (tick_hz * tick_hz), 1);
        let mut vmax_q = (speed << 32) / tick_hz;
        if vmax_q > ONE_STEP / 2 - 1 {
            vmax_q = ONE_STEP / 2 - 1;
        }
        let vmax_q = at_least(vmax_q, accel_q);
        let brake = (vmax_q as u128 * vmax_q as u128 / (2 * accel_q as u128)) >> 32;
        let max_brake_steps = if brake > (u32::MAX - 2) as u128 {
            u32::MAX
        } else {
            brake as u32 + 2
        };
        Self {
            limits,
            accel_q,
            vmax_q,
            max_brake_steps,
            v_q: 0,
            phase: 0,
            position: 0,
            target: 0,
            forward: true,
            moving: false,
            step_high: false,
            index_was_active: true,
            homing: Homing::None,
            event: None,
            steps_emitted: 0,
        }
    }

    /// Position, steps (from the index once homed).
    pub fn position(&self) -> i32 {
        self.position
    }

    /// Target of the current or last move.
    pub fn target(&self) -> i32 {
        self.target
    }

    /// Whether steps are being generated.
    pub fn is_moving(&self) -> bool {
        self.moving || matches!(self.homing, Homing::Brake { .. })
    }

    /// Step pulses emitted since power-on (both directions), for tests and diagnostics.
    pub fn steps_emitted(&self) -> u64 {
        self.steps_emitted
    }

    /// Current speed, steps per tick in fixed point (32 fractional bits).
    pub fn velocity_q32(&self) -> u64 {
        self.v_q
    }

    /// Starts a move to `target` from rest.
    pub fn move_to(&mut self, target: i32) {
        self.target = target;
        self.forward = target >= self.position;
        self.v_q = 0;
        self.phase = 0;
        self.moving = true;
    }

    /// Starts a homing run (see the [module documentation](self)).
    pub fn home(&mut self) {
        let margin = self.limits.steps_per_rev / HOMING_MARGIN_DIVISOR;
        let seek = self
            .limits
            .steps_per_rev
            .saturating_add(margin)
            .min(i32::MAX as u32) as i32;
        // Only an edge counts: a flag already in the sensor is passed first.
        self.index_was_active = true;
        self.homing = Homing::Seek;
        self.move_to(self.position.saturating_add(seek));
    }

    /// Brakes to a stop with the configured deceleration; abandons a homing run.
    pub fn stop(&mut self) {
        self.homing = Homing::None;
        if !self.moving {
            return;
        }
        self.brake();
    }

    /// Stops dead, no event.
    pub fn halt(&mut self) {
        self.homing = Homing::None;
        self.moving = false;
        self.v_q = 0;
        self.target = self.position;
        self.event = None;
    }

    /// The motion that ended since the last call.
    pub fn take_event(&mut self) -> Option<AxisEvent> {
        self.event.take()
    }

    fn brake(&mut self) {
        let brake_steps = (self.stopping_distance_q32() >> 32) as i32 + 1;
        let remaining = self.remaining_steps() as i32;
        let steps = brake_steps.min(remaining);
        self.target = if self.forward {
            self.position + steps
        } else {
            self.position - steps
        };
    }

    fn remaining_steps(&self) -> u32 {
        self.target.abs_diff(self.position)
    }

    fn stopping_distance_q32(&self) -> u64 {
        // v_q < 2^31, so the square fits.
        self.v_q * self.v_q / (2 * self.accel_q)
    }

    /// One timer tick: `index_active` is the index sensor's level now. Returns the levels to
    /// put on STEP and DIR.
    pub fn tick(&mut self, index_active: bool) -> StepLevels {
        let rising = index_active && !self.index_was_active;
        self.index_was_active = index_active;
        // A pulse is one tick wide; the phase cannot pass another whole step this tick
        // (the speed is below half a step per tick), so motion goes on as usual.
        self.step_high = false;
        if rising && self.homing == Homing::Seek && self.forward && self.moving {
            self.homing = Homing::Brake {
                index_at: self.position,
            };
            self.brake();
        }
        if !self.moving {
            return self.levels();
        }
        let remaining = self.remaining_steps();
        if remaining == 0 {
            self.arrive();
            return self.levels();
        }
        let braking = remaining <= self.max_brake_steps
            && self.stopping_distance_q32() >= ((remaining as u64) << 32) - self.phase;
        self.v_q = if braking {
            self.v_q.saturating_sub(self.accel_q).max(self.accel_q)
        } else {
            (self.v_q + self.accel_q).min(self.vmax_q)
        };
        self.phase += self.v_q;
        if self.phase >= ONE_STEP {
            self.phase -= ONE_STEP;
            self.position += if self.forward { 1 } else { -1 };
            self.steps_emitted += 1;
            self.step_high = true;
        }
        self.levels()
    }

    fn levels(&self) -> StepLevels {
        StepLevels {
            step: self.step_high,
            forward: self.forward,
        }
    }

    fn arrive(&mut self) {
        self.moving = false;
        self.v_q = 0;
        self.phase = 0;
        self.event = match self.homing {
            Homing::None => Some(AxisEvent::Stopped),
            Homing::Seek => {
                self.homing = Homing::None;
                Some(AxisEvent::IndexNotFound)
            }
            Homing::Brake { index_at } => {
                self.position -= index_at;
                if self.position == 0 {
                    self.homing = Homing::None;
                    Some(AxisEvent::Homed)
                } else {
                    self.homing = Homing::Return;
                    self.move_to(0);
                    None
                }
            }
            Homing::Return => {
                self.homing = Homing::None;
                Some(AxisEvent::Homed)
            }
        };
    }
}
