//! The step generator as a motor driver sees it: pulses counted on the STEP line, the DIR
//! line, and homing against an emulated index sensor.

use firmware_core::{EmulatedTurntable, StepGenerator};
use firmware_protocol::{AxisEvent, MotionLimits};

const TICK_HZ: u32 = 20_000;

fn limits() -> MotionLimits {
    MotionLimits {
        steps_per_rev: 3200,
        max_speed_steps_per_s: 4000,
        accel_steps_per_s2: 16_000,
    }
}

/// Ticks until the generator reports an event, feeding the table; returns (event, ticks).
fn run(generator: &mut StepGenerator, table: &mut EmulatedTurntable) -> (AxisEvent, u64) {
    let mut ticks = 0u64;
    let mut previous_step = false;
    loop {
        let levels = generator.tick(table.index_active());
        assert!(
            !(levels.step && previous_step),
            "a step pulse must be one tick wide, with a low tick between pulses"
        );
        previous_step = levels.step;
        table.apply(levels);
        ticks += 1;
        if let Some(event) = generator.take_event() {
            return (event, ticks);
        }
        assert!(ticks < 10 * TICK_HZ as u64 * 60, "motion never ended");
    }
}

#[test]
fn a_move_emits_exactly_its_steps_in_the_time_of_a_trapezoid() {
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    let mut table = EmulatedTurntable::new(3200, 100_000, 1);
    for target in [1, 2, 89, 3200, -400, 0, 12_345] {
        let from = generator.position();
        generator.move_to(target);
        let (event, ticks) = run(&mut generator, &mut table);
        assert_eq!(event, AxisEvent::Stopped);
        assert_eq!(generator.position(), target);
        assert_eq!(
            table.mechanical_steps(),
            target as i64,
            "pulses on the STEP line"
        );
        let distance = (target - from).unsigned_abs() as f64;
        let (v, a) = (4000.0, 16_000.0);
        let expected_s = if distance >= v * v / a {
            distance / v + v / a
        } else {
            2.0 * (distance / a).sqrt()
        };
        let took_s = ticks as f64 / TICK_HZ as f64;
        if distance >= 89.0 {
            assert!(
                (took_s - expected_s).abs() < 0.05 * expected_s + 0.005,
                "{distance} steps took {took_s} s, a trapezoid {expected_s} s"
            );
        }
    }
    assert_eq!(
        generator.steps_emitted(),
        1 + 1 + 87 + 3111 + 3600 + 400 + 12_345
    );
}

#[test]
fn speed_never_exceeds_the_cruise_speed_or_half_the_tick_rate() {
    let fast = MotionLimits {
        max_speed_steps_per_s: 1_000_000,
        ..limits()
    };
    let mut generator = StepGenerator::new(fast, TICK_HZ);
    generator.move_to(50_000);
    let mut peak = 0;
    while generator.take_event().is_none() {
        generator.tick(false);
        peak = peak.max(generator.velocity_q32());
    }
    assert!(peak < 1 << 31, "more than one step per two ticks");
    let slow_limit = ((4000u64) << 32) / TICK_HZ as u64;
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    generator.move_to(50_000);
    let mut peak = 0;
    while generator.take_event().is_none() {
        generator.tick(false);
        peak = peak.max(generator.velocity_q32());
    }
    assert!(peak <= slow_limit, "{peak} > {slow_limit}");
}

#[test]
fn homing_finds_the_index_edge_and_zeroes_there_whatever_the_seek_speed() {
    for index_at in [0u32, 1, 777, 3199] {
        let mut generator = StepGenerator::new(limits(), TICK_HZ);
        let mut table = EmulatedTurntable::new(3200, index_at, 20);
        // Start somewhere off the index.
        generator.move_to(-1500);
        run(&mut generator, &mut table);
        generator.home();
        let (event, _) = run(&mut generator, &mut table);
        assert_eq!(event, AxisEvent::Homed, "index at {index_at}");
        assert_eq!(generator.position(), 0);
        // Position 0 is where the flag's leading edge enters the sensor, on any revolution.
        let at = (table.mechanical_steps() - index_at as i64).rem_euclid(3200);
        assert_eq!(
            at, 0,
            "homed {at} steps off the index edge (index at {index_at})"
        );
        assert!(table.index_active());
        // A move now lands relative to the index.
        generator.move_to(800);
        run(&mut generator, &mut table);
        assert_eq!(
            (table.mechanical_steps() - index_at as i64).rem_euclid(3200),
            800
        );
    }
}

#[test]
fn homing_that_starts_on_the_flag_passes_it_and_takes_the_next_edge() {
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    let mut table = EmulatedTurntable::new(3200, 0, 50);
    assert!(table.index_active(), "starts inside the flag");
    generator.home();
    let (event, _) = run(&mut generator, &mut table);
    assert_eq!(event, AxisEvent::Homed);
    assert_eq!(table.mechanical_steps(), 3200, "the edge one revolution on");
}

#[test]
fn homing_without_an_index_signal_gives_up_after_a_revolution_and_a_margin() {
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    generator.home();
    let mut steps_high = 0u32;
    let event = loop {
        let levels = generator.tick(false);
        steps_high += levels.step as u32;
        if let Some(event) = generator.take_event() {
            break event;
        }
    };
    assert_eq!(event, AxisEvent::IndexNotFound);
    assert_eq!(steps_high, 3200 + 3200 / 8);
}

#[test]
fn stop_brakes_over_the_deceleration_distance() {
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    generator.move_to(100_000);
    for _ in 0..TICK_HZ {
        generator.tick(false); // cruising after 1 s
    }
    let at_stop = generator.position();
    generator.stop();
    while generator.take_event().is_none() {
        generator.tick(false);
    }
    // v²/2a = 4000² / 32 000 = 500 steps.
    let braked = generator.position() - at_stop;
    assert!((480..=520).contains(&braked), "braked over {braked} steps");
}

#[test]
fn halt_stops_dead_without_an_event() {
    let mut generator = StepGenerator::new(limits(), TICK_HZ);
    generator.move_to(10_000);
    for _ in 0..5000 {
        generator.tick(false);
    }
    generator.halt();
    let at = generator.position();
    for _ in 0..5000 {
        assert!(!generator.tick(false).step);
    }
    assert_eq!(generator.position(), at);
    assert_eq!(generator.take_event(), None);
}

#[test]
fn homing_from_power_on_with_the_qemu_boards_settings() {
    let qemu = MotionLimits {
        steps_per_rev: 3200,
        max_speed_steps_per_s: 4000,
        accel_steps_per_s2: 40_000,
    };
    let mut generator = StepGenerator::new(qemu, TICK_HZ);
    let mut table = EmulatedTurntable::new(3200, 700, 16);
    generator.home();
    let (event, ticks) = run(&mut generator, &mut table);
    assert_eq!(event, AxisEvent::Homed, "after {ticks} ticks");
    assert_eq!(table.mechanical_steps(), 700);
}
