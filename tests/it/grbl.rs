//! The GRBL turntable driver against the fake GRBL over a pseudo-terminal: settings at connect,
//! homing with and without a homing cycle, moves that resolve only once the motion is over
//! (an `ok` means queued), feed hold and stop, an alarm mid-move, `error:n` answers, an
//! emergency stop, and ports that are missing or not GRBL.

use rig::grbl::{GrblError, GrblOptions, GrblTurntable};
use rig::{HardwareError, Turntable};
use serialport::{SerialPort, TTYPort};
use sim::grbl::{FakeGrbl, FakeGrblConfig};
use std::time::{Duration, Instant};

/// 100 steps per degree: 36 000 steps per revolution.
const STEPS_PER_DEGREE: f64 = 100.0;
/// 600°/s.
const MAX_RATE: f64 = 36_000.0;
/// °/s².
const ACCEL: f64 = 1_800.0;
/// Homing seek, 300°/s.
const SEEK_RATE: f64 = 18_000.0;
/// One step, degrees.
const STEP: f64 = 1.0 / STEPS_PER_DEGREE;

fn config() -> FakeGrblConfig {
    FakeGrblConfig {
        steps_per_degree: STEPS_PER_DEGREE,
        max_rate: MAX_RATE,
        acceleration: ACCEL,
        homing_seek_rate: SEEK_RATE,
        ..FakeGrblConfig::default()
    }
}

fn start(config: FakeGrblConfig) -> FakeGrbl {
    FakeGrbl::start(config).expect("a pseudo-terminal for the fake GRBL")
}

async fn connect(fake: &FakeGrbl) -> GrblTurntable {
    let port = fake.path().to_str().unwrap().parse().unwrap();
    GrblTurntable::connect(port, GrblOptions::default())
        .await
        .expect("GRBL banner and settings")
}

/// Time of a rest-to-rest trapezoidal move of `distance` degrees at `rate` degrees/minute.
fn motion_time(distance: f64, rate: f64) -> Duration {
    let v = rate / 60.0;
    let seconds = if distance >= v * v / ACCEL {
        distance / v + v / ACCEL
    } else {
        2.0 * (distance / ACCEL).sqrt()
    };
    Duration::from_secs_f64(seconds)
}

fn grbl(error: HardwareError) -> GrblError {
    error
        .downcast::<GrblError>()
        .unwrap_or_else(|other| panic!("not a GRBL error: {other}"))
}

async fn wait_until_moving(fake: &FakeGrbl) {
    let deadline = Instant::now() + Duration::from_secs(3);
    while !fake.status().moving {
        assert!(Instant::now() < deadline, "the fake never started moving");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

fn start_move(
    rig: &GrblTurntable,
    degrees: f64,
) -> tokio::task::JoinHandle<Result<f64, HardwareError>> {
    let rig = rig.clone();
    tokio::spawn(async move { rig.move_to(degrees.to_radians()).await })
}

fn assert_near(actual: f64, expected: f64, tolerance: f64, what: &str) {
    assert!(
        (actual - expected).abs() <= tolerance,
        "{what}: {actual} is not {expected} ± {tolerance}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connect_reads_the_settings() {
    let fake = start(config());
    let rig = connect(&fake).await;
    assert_eq!(rig.steps_per_rev(), 36_000);
    let settings = rig.settings();
    assert_eq!(settings.steps_per_degree, STEPS_PER_DEGREE);
    assert_eq!(settings.max_rate, MAX_RATE);
    assert_eq!(settings.acceleration, ACCEL);
    assert!(!settings.homing_enabled);
    assert!(rig.banner().unwrap().starts_with("Grbl 1.1"));
    assert_eq!(rig.port_name(), fake.path().display().to_string());
    let lines = fake.received_lines();
    assert!(lines.iter().any(|l| l == "$$"), "{lines:?}");

    // 3200 steps per turn: GRBL prints $100=8.889, which still rounds to 3200.
    let fake = start(FakeGrblConfig {
        steps_per_degree: 3200.0 / 360.0,
        homing_enabled: true,
        ..config()
    });
    let rig = connect(&fake).await;
    assert_eq!(rig.steps_per_rev(), 3200);
    assert!(rig.settings().homing_enabled);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_move_resolves_only_when_the_motion_has_finished() {
    let fake = start(config());
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    for target in [90.0, -45.0, 180.0, 10.0, 10.25] {
        let from = fake.status().work_position;
        let started = Instant::now();
        let reached = rig.move_to(f64::to_radians(target)).await.unwrap();
        let elapsed = started.elapsed();
        // When move_to returns, GRBL is idle at the target: not merely told to go there.
        let fake_now = fake.status();
        assert_eq!(fake_now.state, "Idle");
        assert!(!fake_now.moving && fake_now.queued == 0, "{fake_now:?}");
        assert_near(fake_now.work_position, target, 1e-9, "fake position");
        let least = motion_time((target - from).abs(), MAX_RATE);
        assert!(
            elapsed >= least,
            "{from}° → {target}° returned after {elapsed:?}, the motion takes {least:?}"
        );
        assert_near(reached.to_degrees(), target, STEP / 2.0, "reached angle");
        let angle = rig.angle().await.unwrap();
        assert_near(angle.to_degrees(), target, 1e-9, "angle()");
    }
    // Every motion line was followed by the zero dwell that waits for the planner to drain.
    let lines = fake.received_lines();
    let moves: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].contains("G0 X"))
        .collect();
    assert_eq!(moves.len(), 5, "{lines:?}");
    for i in moves {
        assert_eq!(
            lines.get(i + 1).map(String::as_str),
            Some("G4 P0"),
            "{lines:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ok_alone_means_queued_not_done() {
    // A slow table (60°/s): 120° take about 2 s, so the motion is surely still running when
    // the test looks right after the `ok`.
    let fake = start(FakeGrblConfig {
        max_rate: 3_600.0,
        ..config()
    });
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    // The premise: GRBL (and the fake) acknowledge a motion line while the motion is running.
    rig.command("G0 X120").await.unwrap();
    let right_after_ok = fake.status();
    assert!(right_after_ok.moving, "{right_after_ok:?}");
    assert!(right_after_ok.work_position < 120.0, "{right_after_ok:?}");
    // Only the zero dwell waits for the motion.
    rig.command_with_timeout("G4 P0", Duration::from_secs(30))
        .await
        .unwrap();
    assert_eq!(fake.status().work_position, 120.0);
    // The driver does not stop at the `ok`: when move_to returns the axis is there.
    rig.move_to(f64::to_radians(110.0)).await.unwrap();
    let done = fake.status();
    assert!(!done.moving, "{done:?}");
    assert_eq!(done.work_position, 110.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn homing_runs_the_cycle_when_grbl_has_one() {
    let fake = start(FakeGrblConfig {
        homing_enabled: true,
        start_position: 120.0,
        ..config()
    });
    let rig = connect(&fake).await;
    // GRBL with homing enabled starts locked, and the driver wants a home first anyway.
    assert_eq!(fake.status().state, "Alarm");
    let refused = grbl(rig.move_to(1.0).await.unwrap_err());
    assert!(matches!(refused, GrblError::NotHomed { .. }), "{refused}");
    let started = Instant::now();
    rig.home().await.unwrap();
    let least = motion_time(120.0, SEEK_RATE);
    assert!(
        started.elapsed() >= least,
        "homing returned before the seek was over"
    );
    let homed = fake.status();
    assert_eq!(
        (homed.state.as_str(), homed.machine_position),
        ("Idle", 0.0)
    );
    assert_eq!(rig.angle().await.unwrap(), 0.0);
    let lines = fake.received_lines();
    assert!(lines.iter().any(|l| l == "$H"), "{lines:?}");
    assert!(!lines.iter().any(|l| l.starts_with("G92")), "{lines:?}");
    rig.move_to(f64::to_radians(90.0)).await.unwrap();
    assert_eq!(fake.status().machine_position, 90.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_homing_cycle_home_sets_the_work_zero() {
    // The table sits at machine 37.5°; GRBL reports work positions ($10=0).
    let fake = start(FakeGrblConfig {
        start_position: 37.5,
        report_work_position: true,
        ..config()
    });
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    assert!(fake.received_lines().iter().any(|l| l == "G92 X0"));
    let zeroed = fake.status();
    assert_eq!((zeroed.machine_position, zeroed.work_position), (37.5, 0.0));
    assert_eq!(rig.angle().await.unwrap(), 0.0);
    rig.move_to(f64::to_radians(90.0)).await.unwrap();
    let moved = fake.status();
    assert_eq!((moved.machine_position, moved.work_position), (127.5, 90.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_holds_flushes_and_keeps_the_zero() {
    // Machine positions in the reports: the driver has to apply the work offset itself.
    let fake = start(FakeGrblConfig {
        start_position: 37.5,
        ..config()
    });
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    // 1000° take about 2 s: time enough to stop well before the end.
    let pending = start_move(&rig, 1000.0);
    wait_until_moving(&fake).await;
    tokio::time::sleep(Duration::from_millis(150)).await;
    rig.stop().await.unwrap();
    let interrupted = grbl(pending.await.unwrap().unwrap_err());
    assert!(
        matches!(interrupted, GrblError::MoveInterrupted { .. }),
        "{interrupted}"
    );
    // A reset after a completed hold raises no alarm; the rest of the move is gone.
    let stopped = fake.status();
    assert_eq!(stopped.state, "Idle", "{stopped:?}");
    assert!(!stopped.moving && stopped.queued == 0, "{stopped:?}");
    assert!(
        stopped.work_position > 0.0 && stopped.work_position < 1000.0,
        "{stopped:?}"
    );
    // The reset dropped GRBL's G92 offset; the driver put it back, so angles still count
    // from the home position.
    let angle = rig.angle().await.unwrap().to_degrees();
    assert_near(angle, stopped.work_position, STEP, "angle after stop");
    assert_near(
        stopped.machine_position - stopped.work_position,
        37.5,
        STEP,
        "work offset after stop",
    );
    rig.move_to(0.0).await.unwrap();
    let back = fake.status();
    assert_near(
        back.machine_position,
        37.5,
        1e-9,
        "machine position back home",
    );
    assert_near(back.work_position, 0.0, 1e-9, "work position back home");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_mid_move_fails_the_move_and_locks_until_cleared_and_homed() {
    let fake = start(FakeGrblConfig {
        homing_enabled: true,
        ..config()
    });
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    let pending = start_move(&rig, 720.0);
    wait_until_moving(&fake).await;
    fake.inject_alarm(1);
    let failed = grbl(pending.await.unwrap().unwrap_err());
    assert!(
        matches!(failed, GrblError::Alarm { code: Some(1), .. }),
        "{failed}"
    );
    let message = failed.to_string();
    assert!(
        message.contains("ALARM:1") && message.contains("hard limit"),
        "{message}"
    );
    assert!(
        message.contains(&fake.path().display().to_string()),
        "{message}"
    );
    let halted = fake.status();
    assert!(!halted.moving && halted.state == "Alarm", "{halted:?}");
    assert!(halted.machine_position < 720.0);

    // Refused until clear_alarm() and home().
    let refused = grbl(rig.move_to(0.0).await.unwrap_err());
    assert!(
        matches!(refused, GrblError::Locked { code: Some(1), .. }),
        "{refused}"
    );
    assert!(refused.to_string().contains("clear_alarm"), "{refused}");
    let refused = grbl(rig.home().await.unwrap_err());
    assert!(matches!(refused, GrblError::Locked { .. }), "{refused}");
    rig.clear_alarm().await.unwrap();
    assert_eq!(fake.status().state, "Idle");
    let refused = grbl(rig.move_to(0.0).await.unwrap_err());
    assert!(matches!(refused, GrblError::NotHomed { .. }), "{refused}");
    rig.home().await.unwrap();
    rig.move_to(f64::to_radians(45.0)).await.unwrap();
    assert_eq!(fake.status().work_position, 45.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn error_answers_name_the_offending_line() {
    let fake = start(config());
    let rig = connect(&fake).await;
    let rejected = rig.command("G5 X1").await.unwrap_err();
    assert!(
        matches!(&rejected, GrblError::Command { code: 20, line, .. } if line == "G5 X1"),
        "{rejected}"
    );
    let message = rejected.to_string();
    assert!(
        message.contains("error:20") && message.contains("`G5 X1`"),
        "{message}"
    );
    assert!(
        message.contains(&fake.path().display().to_string()),
        "{message}"
    );

    rig.home().await.unwrap();
    fake.inject_error_once(33);
    let rejected = grbl(rig.move_to(f64::to_radians(10.0)).await.unwrap_err());
    match &rejected {
        GrblError::Command { code: 33, line, .. } => assert!(line.contains("G0 X10"), "{line}"),
        other => panic!("expected error:33, got {other}"),
    }
    assert!(rejected.to_string().contains("invalid motion target"));
    // An error is no alarm: the next move goes.
    rig.move_to(f64::to_radians(10.0)).await.unwrap();
    assert_eq!(fake.status().work_position, 10.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_emergency_stop_mid_move_needs_clear_alarm_and_home() {
    let fake = start(config());
    let rig = connect(&fake).await;
    rig.home().await.unwrap();
    let pending = start_move(&rig, 720.0);
    wait_until_moving(&fake).await;
    rig.emergency_stop().await.unwrap();
    assert!(pending.await.unwrap().is_err());
    // A reset in motion: GRBL halts at once and raises ALARM:3.
    let halted = fake.status();
    assert!(!halted.moving && halted.state == "Alarm", "{halted:?}");
    let refused = grbl(rig.move_to(0.0).await.unwrap_err());
    assert!(
        matches!(refused, GrblError::Locked { code: Some(3), .. }),
        "{refused}"
    );
    assert!(refused.to_string().contains("ALARM:3"), "{refused}");
    rig.clear_alarm().await.unwrap();
    rig.home().await.unwrap();
    let zero = fake.status().machine_position;
    rig.move_to(f64::to_radians(30.0)).await.unwrap();
    let moved = fake.status();
    assert_eq!(moved.work_position, 30.0);
    assert_near(
        moved.machine_position,
        zero + 30.0,
        1e-9,
        "machine position",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_port_is_named() {
    let port = "/dev/does-not-exist-grbl".parse().unwrap();
    let error = GrblTurntable::connect(port, GrblOptions::default())
        .await
        .err()
        .expect("no such port");
    assert!(
        matches!(
            error,
            GrblError::Port(rig::port::PortError::NotFound { .. })
        ),
        "{error}"
    );
    assert!(
        error.to_string().contains("/dev/does-not-exist-grbl"),
        "{error}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_without_grbl_behind_it_gives_no_banner() {
    // A pseudo-terminal nobody answers on.
    let (_master, slave) = TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    let options = GrblOptions {
        reset_timeout: Duration::from_millis(200),
        ..GrblOptions::default()
    };
    let error = GrblTurntable::connect(path.parse().unwrap(), options)
        .await
        .err()
        .expect("nothing answers");
    assert!(matches!(error, GrblError::NoBanner { .. }), "{error}");
    assert!(error.to_string().contains(&path), "{error}");
}
