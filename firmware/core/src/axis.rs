//! The [`Axis`] the controller drives on real hardware: a [`StepGenerator`] shared with the
//! timer interrupt that ticks it.
//!
//! The generator lives in a `critical_section::Mutex`; the interrupt handler locks it for one
//! tick and writes the returned levels to the STEP and DIR pins, the main loop locks it for
//! each request and poll. Every lock is a few dozen instructions.

use crate::stepgen::StepGenerator;
use core::cell::RefCell;
use critical_section::Mutex;
use firmware_protocol::{Axis, AxisEvent};

/// A step generator shared between the main loop and its timer interrupt.
pub type SharedStepGenerator = Mutex<RefCell<StepGenerator>>;

/// The controller's handle on the shared generator.
pub struct TimerAxis<'a> {
    generator: &'a SharedStepGenerator,
}

impl<'a> TimerAxis<'a> {
    /// An axis over `generator` (which the timer interrupt ticks).
    pub fn new(generator: &'a SharedStepGenerator) -> Self {
        Self { generator }
    }

    /// Runs `f` on the generator inside a critical section.
    pub fn with<R>(&self, f: impl FnOnce(&mut StepGenerator) -> R) -> R {
        critical_section::with(|cs| f(&mut self.generator.borrow_ref_mut(cs)))
    }
}

impl Axis for TimerAxis<'_> {
    fn position(&self) -> i32 {
        self.with(|g| g.position())
    }

    fn target(&self) -> i32 {
        self.with(|g| g.target())
    }

    fn is_moving(&self) -> bool {
        self.with(|g| g.is_moving())
    }

    fn move_to(&mut self, target: i32) {
        self.with(|g| g.move_to(target))
    }

    fn home(&mut self) {
        self.with(|g| g.home())
    }

    fn stop(&mut self) {
        self.with(|g| g.stop())
    }

    fn halt(&mut self) {
        self.with(|g| g.halt())
    }

    fn poll(&mut self, _now_us: u64) -> Option<AxisEvent> {
        // Time runs in the timer interrupt; here we only collect what it finished.
        self.with(|g| g.take_event())
    }
}
