//! Trapezoidal stepper-motor model: accelerate, cruise, decelerate onto an exact step count.
//!
//! Integrated in sub-steps of at most [`MAX_SUBSTEP_S`] so the profile does not depend on how
//! often the firmware loop happens to call `tick`. Only `+ - * /` on `f64` are used, which
//! `core` provides without `libm`.

/// Integration step ceiling, seconds: fine enough that the stopping-distance test overshoots by
/// well under one step at any speed a turntable uses.
const MAX_SUBSTEP_S: f64 = 0.000_5;

/// Within this many steps of the target at crawl speed, the motor is on the target.
const ARRIVAL_TOLERANCE_STEPS: f64 = 0.5;

#[derive(Debug, Clone, Copy)]
pub(crate) struct Stepper {
    position: f64,
    velocity: f64,
    target: i32,
    moving: bool,
}

impl Stepper {
    pub(crate) const fn new() -> Self {
        Self {
            position: 0.0,
            velocity: 0.0,
            target: 0,
            moving: false,
        }
    }

    /// Position rounded to whole steps (what an encoder or step counter reports).
    pub(crate) fn position(&self) -> i32 {
        round(self.position)
    }

    pub(crate) fn target(&self) -> i32 {
        self.target
    }

    pub(crate) fn is_moving(&self) -> bool {
        self.moving
    }

    /// Starts (or redirects) a move; the profile continues from the present velocity.
    pub(crate) fn move_to(&mut self, target: i32) {
        self.target = target;
        self.moving = round(self.position) != target || self.velocity != 0.0;
    }

    /// Decelerates to a stop at the nearest step the deceleration allows.
    pub(crate) fn stop(&mut self, accel: f64) {
        if !self.moving {
            return;
        }
        let braking = self.velocity * self.velocity / (2.0 * accel);
        let direction = if self.velocity >= 0.0 { 1.0 } else { -1.0 };
        self.target = round(self.position + direction * braking);
        self.moving = true;
    }

    /// Stops dead (emergency stop, stall): the motor holds where it is.
    pub(crate) fn halt(&mut self) {
        self.velocity = 0.0;
        self.moving = false;
        self.position = round(self.position) as f64;
        self.target = round(self.position);
    }

    /// Redefines the current position (after homing).
    pub(crate) fn set_position(&mut self, position: i32) {
        self.position = position as f64;
        self.target = position;
    }

    /// Advances the model by `dt_s` seconds. Returns true when a move finished in this call.
    pub(crate) fn advance(&mut self, mut dt_s: f64, max_speed: f64, accel: f64) -> bool {
        while self.moving && dt_s > 0.0 {
            let h = if dt_s < MAX_SUBSTEP_S {
                dt_s
            } else {
                MAX_SUBSTEP_S
            };
            dt_s -= h;
            if self.substep(h, max_speed, accel) {
                return true;
            }
        }
        false
    }

    fn substep(&mut self, h: f64, max_speed: f64, accel: f64) -> bool {
        let remaining = self.target as f64 - self.position;
        let direction = if remaining >= 0.0 { 1.0 } else { -1.0 };
        let crawl = accel * h * 2.0;
        if abs(remaining) <= ARRIVAL_TOLERANCE_STEPS && abs(self.velocity) <= crawl {
            return self.arrive();
        }
        let stopping_distance = self.velocity * self.velocity / (2.0 * accel);
        let heading_to_target = self.velocity * direction >= 0.0;
        if heading_to_target && stopping_distance < abs(remaining) {
            self.velocity += direction * accel * h;
            if abs(self.velocity) > max_speed {
                self.velocity = direction * max_speed;
            }
        } else {
            // Brake towards zero without reversing within this sub-step.
            let braked = abs(self.velocity) - accel * h;
            let sign = if self.velocity >= 0.0 { 1.0 } else { -1.0 };
            self.velocity = if braked > 0.0 { sign * braked } else { 0.0 };
        }
        let before = self.target as f64 - self.position;
        self.position += self.velocity * h;
        let after = self.target as f64 - self.position;
        // Crossing the target means the step counter reached it: a stepper stops on the count.
        if before * after < 0.0 && abs(self.velocity) <= crawl * 4.0 {
            return self.arrive();
        }
        false
    }

    fn arrive(&mut self) -> bool {
        self.position = self.target as f64;
        self.velocity = 0.0;
        self.moving = false;
        true
    }
}

fn abs(x: f64) -> f64 {
    if x < 0.0 { -x } else { x }
}

fn round(x: f64) -> i32 {
    if x >= 0.0 {
        (x + 0.5) as i32
    } else {
        (x - 0.5) as i32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_to_completion(stepper: &mut Stepper, speed: f64, accel: f64) -> f64 {
        let mut t = 0.0;
        while stepper.is_moving() {
            stepper.advance(0.001, speed, accel);
            t += 0.001;
            assert!(t < 100.0, "move never finished");
        }
        t
    }

    #[test]
    fn lands_exactly_on_the_target_in_both_directions() {
        let mut s = Stepper::new();
        for target in [1, 10, 3200, -777, 0, 160_000, 159_999] {
            s.move_to(target);
            run_to_completion(&mut s, 20_000.0, 40_000.0);
            assert_eq!(s.position(), target);
        }
    }

    #[test]
    fn takes_the_time_of_a_trapezoid() {
        let (speed, accel) = (10_000.0, 20_000.0);
        let mut s = Stepper::new();
        s.move_to(50_000);
        let t = run_to_completion(&mut s, speed, accel);
        // Cruise distance / speed plus the time lost to the two ramps.
        let expected = 50_000.0 / speed + speed / accel;
        assert!(
            (t - expected).abs() < 0.02,
            "took {t} s, trapezoid says {expected} s"
        );
    }

    #[test]
    fn stop_decelerates_instead_of_halting() {
        let (speed, accel) = (10_000.0, 20_000.0);
        let mut s = Stepper::new();
        s.move_to(100_000);
        s.advance(1.0, speed, accel); // cruising at full speed by now
        let at_stop = s.position();
        s.stop(accel);
        run_to_completion(&mut s, speed, accel);
        let braking = s.position() - at_stop;
        // v²/2a = 2500 steps
        assert!(
            (2400..=2600).contains(&braking),
            "braked over {braking} steps"
        );
    }
}
