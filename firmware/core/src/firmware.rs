//! The firmware main loop, board-independent: the protocol state machine on real outputs.
//!
//! A board's `main` sets up its clocks, UART or USB, timer interrupt and pins, builds a
//! [`Firmware`] and then, forever: reads what the host sent, calls [`Firmware::service`] with
//! the time, and writes what [`Firmware::pop_output`] gives. `service` feeds the watchdog,
//! turns the stall and driver-fault inputs into latched faults, runs the controller, keeps the
//! motor driver enabled only while no fault latches, loads the LED chain when a level changed
//! (blanked while a fault latches), and drives the camera trigger for the span of a strobe —
//! after the strobe's LED is latched, so the exposure never starts dark.

use crate::axis::{SharedStepGenerator, TimerAxis};
use crate::leds::Tlc5947Chain;
use embedded_hal::digital::{InputPin, OutputPin};
use embedded_hal::spi::SpiBus;
use firmware_protocol::{Controller, ControllerConfig, FaultCode, MAX_LEDS, NoHook};

/// An independent watchdog: if `feed` is not called within its period, it resets the chip.
/// (embedded-hal 1.0 has no watchdog trait.)
pub trait Watchdog {
    /// Restarts the watchdog's countdown.
    fn feed(&mut self);
}

/// The board's digital lines besides the LED chain and the STEP/DIR pair (which the timer
/// interrupt owns).
pub struct Lines<TRIG, EN, STALL, FAULT> {
    /// Camera trigger output, high while a strobe's LED is lit.
    pub trigger: TRIG,
    /// Motor driver enable, active low (TMC2209, A4988, DRV8825 all use an active-low EN).
    pub enable_n: EN,
    /// Stall input, high when the driver detects a stall (TMC2209 DIAG).
    pub stall: STALL,
    /// Fault input, high on an over-current or over-temperature of the drivers (an open-drain
    /// fault line, inverted on the board if need be).
    pub driver_fault: FAULT,
}

/// The firmware: the controller, the LED chain and the lines. See the
/// [module documentation](self).
pub struct Firmware<'a, SPI, XLAT, BLANK, TRIG, EN, STALL, FAULT, WDT, const CHIPS: usize> {
    controller: Controller<TimerAxis<'a>>,
    leds: Tlc5947Chain<SPI, XLAT, BLANK, CHIPS>,
    latched: [u16; MAX_LEDS],
    lines: Lines<TRIG, EN, STALL, FAULT>,
    watchdog: WDT,
    trigger_on: bool,
    motor_enabled: Option<bool>,
    stall_was: bool,
    fault_was: bool,
    io_errors: u32,
}

impl<'a, SPI, XLAT, BLANK, TRIG, EN, STALL, FAULT, WDT, const CHIPS: usize>
    Firmware<'a, SPI, XLAT, BLANK, TRIG, EN, STALL, FAULT, WDT, CHIPS>
where
    SPI: SpiBus,
    XLAT: OutputPin,
    BLANK: OutputPin<Error = XLAT::Error>,
    TRIG: OutputPin,
    EN: OutputPin,
    STALL: InputPin,
    FAULT: InputPin,
    WDT: Watchdog,
{
    /// Starts the firmware: the controller at power-on over the shared step generator, with
    /// the LED chain (already dark, see [`Tlc5947Chain::new`]) and the lines.
    pub fn new(
        config: ControllerConfig,
        generator: &'a SharedStepGenerator,
        leds: Tlc5947Chain<SPI, XLAT, BLANK, CHIPS>,
        mut lines: Lines<TRIG, EN, STALL, FAULT>,
        watchdog: WDT,
    ) -> Self {
        let mut io_errors = 0;
        if lines.trigger.set_low().is_err() {
            io_errors += 1;
        }
        Self {
            controller: Controller::with_axis(config, TimerAxis::new(generator)),
            leds,
            latched: [0; MAX_LEDS],
            lines,
            watchdog,
            trigger_on: false,
            motor_enabled: None,
            stall_was: false,
            fault_was: false,
            io_errors,
        }
    }

    /// One main-loop iteration at `now_us` with the bytes received since the last one.
    pub fn service(&mut self, now_us: u64, received: &[u8]) {
        self.watchdog.feed();
        self.read_fault_inputs();
        self.controller.receive(received, now_us, &mut NoHook);
        self.drive_motor_enable();
        self.drive_leds();
        self.drive_trigger();
    }

    /// Bytes for the host.
    pub fn pop_output(&mut self, out: &mut [u8]) -> usize {
        self.controller.pop_output(out)
    }

    /// The protocol state machine (position, LED levels, faults).
    pub fn controller(&self) -> &Controller<TimerAxis<'a>> {
        &self.controller
    }

    /// Failed pin or SPI operations since start (each is retried on the next iteration).
    pub fn io_errors(&self) -> u32 {
        self.io_errors
    }

    /// The LED chain (for tests and diagnostics).
    pub fn leds(&self) -> &Tlc5947Chain<SPI, XLAT, BLANK, CHIPS> {
        &self.leds
    }

    /// The levels the LED chain holds latched, one per LED (what it shows unless blanked).
    pub fn latched_levels(&self) -> &[u16] {
        let leds = self.controller.led_levels().len();
        &self.latched[..leds]
    }

    /// Whether the camera trigger line was last driven high.
    pub fn trigger_high(&self) -> bool {
        self.trigger_on
    }

    /// The lines (for tests and diagnostics).
    pub fn lines(&mut self) -> &mut Lines<TRIG, EN, STALL, FAULT> {
        &mut self.lines
    }

    fn read_fault_inputs(&mut self) {
        // Edges, not levels: a fault latches once and stays latched until ClearFaults, even if
        // the line stays high.
        let stall = self.lines.stall.is_high().unwrap_or(false);
        if stall && !self.stall_was {
            self.controller.inject_fault(FaultCode::Stall);
        }
        self.stall_was = stall;
        let fault = self.lines.driver_fault.is_high().unwrap_or(false);
        if fault && !self.fault_was {
            self.controller.inject_fault(FaultCode::OverCurrent);
        }
        self.fault_was = fault;
    }

    fn drive_motor_enable(&mut self) {
        let enable = self.controller.faults().is_clear();
        if self.motor_enabled == Some(enable) {
            return;
        }
        let done = if enable {
            self.lines.enable_n.set_low()
        } else {
            self.lines.enable_n.set_high()
        };
        match done {
            Ok(()) => self.motor_enabled = Some(enable),
            Err(_) => self.io_errors += 1,
        }
    }

    fn drive_leds(&mut self) {
        let blank = self.controller.must_blank();
        if blank && !self.leds.is_blanked() && self.leds.set_blank(true).is_err() {
            self.io_errors += 1;
        }
        let levels = self.controller.led_levels();
        if levels != &self.latched[..levels.len()] {
            match self.leds.write(levels) {
                Ok(()) => self.latched[..levels.len()].copy_from_slice(levels),
                Err(_) => self.io_errors += 1,
            }
        }
        if !blank && self.leds.is_blanked() && self.leds.set_blank(false).is_err() {
            self.io_errors += 1;
        }
    }

    fn drive_trigger(&mut self) {
        let on = self.controller.trigger_active();
        if on == self.trigger_on {
            return;
        }
        let done = if on {
            self.lines.trigger.set_high()
        } else {
            self.lines.trigger.set_low()
        };
        match done {
            Ok(()) => self.trigger_on = on,
            Err(_) => self.io_errors += 1,
        }
    }
}
