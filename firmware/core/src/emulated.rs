//! Emulated mechanics for a board without a motor (the QEMU build and host tests): a
//! turntable that counts the STEP pulses it is given, and the index sensor it carries.
//!
//! The step generator, homing logic and controller are the real firmware's; only the motor
//! and the sensor are replaced. The index flag sits `index_at_steps` from the power-on
//! position and covers `index_width_steps`; it is seen on every revolution, in both
//! directions, as a slotted optical sensor would see it.

use crate::stepgen::StepLevels;

/// A turntable turned by STEP pulses, with an index flag. See the
/// [module documentation](self).
#[derive(Debug, Clone)]
pub struct EmulatedTurntable {
    steps_per_rev: i64,
    index_at_steps: i64,
    index_width_steps: i64,
    mechanical_steps: i64,
    step_was_high: bool,
}

impl EmulatedTurntable {
    /// A table at mechanical position 0.
    pub fn new(steps_per_rev: u32, index_at_steps: u32, index_width_steps: u32) -> Self {
        Self {
            steps_per_rev: steps_per_rev.max(1) as i64,
            index_at_steps: index_at_steps as i64,
            index_width_steps: index_width_steps.max(1) as i64,
            mechanical_steps: 0,
            step_was_high: false,
        }
    }

    /// Applies one tick's pin levels: a rising STEP edge turns the table one step in DIR's
    /// direction.
    pub fn apply(&mut self, levels: StepLevels) {
        if levels.step && !self.step_was_high {
            self.mechanical_steps += if levels.forward { 1 } else { -1 };
        }
        self.step_was_high = levels.step;
    }

    /// Steps turned since power-on (the table's true position).
    pub fn mechanical_steps(&self) -> i64 {
        self.mechanical_steps
    }

    /// Whether the index flag is in the sensor.
    pub fn index_active(&self) -> bool {
        let within_rev =
            (self.mechanical_steps - self.index_at_steps).rem_euclid(self.steps_per_rev);
        within_rev < self.index_width_steps
    }
}
