//! The real serial driver against the simulated controller firmware over a pseudo-terminal:
//! a scan's worth of motion and lighting, on a clean line and on a noisy one, an unplugged
//! cable mid-move, a stalled motor, and a host that falls silent with an LED on.

use firmware_protocol::{ControllerConfig, Event, FaultCode, Request};
use mvps_rig::commands::sim::{executed_commands, exercise_sequence};
use rig::{ControllerError, ControllerOptions, LightArray, LinkEvent, SerialController, Turntable};
use sim::{FaultInjection, SimController, SimControllerConfig};
use std::time::Duration;

const VIEWS: usize = 36;
const LEDS: u16 = 96;
const LEVEL: u16 = 3000;

/// A fast turntable so the tests spend their time on the protocol, not on waiting for motion.
fn fast_rig() -> ControllerConfig {
    ControllerConfig {
        led_count: LEDS,
        steps_per_rev: 36_000,
        max_speed_steps_per_s: 400_000,
        accel_steps_per_s2: 4_000_000,
        ..ControllerConfig::default()
    }
}

fn start(controller: ControllerConfig, faults: FaultInjection) -> SimController {
    SimController::start(SimControllerConfig {
        controller,
        faults,
        link_dir: None,
    })
    .expect("a pseudo-terminal for the simulated controller")
}

async fn connect(sim: &SimController) -> SerialController {
    let port = sim.path().to_str().unwrap().parse().unwrap();
    SerialController::connect(port, ControllerOptions::default())
        .await
        .expect("handshake")
}

/// A slow turntable, homed: half a turn (18 000 steps) takes about 2 s, time enough to pull
/// the cable or stall the motor mid-move.
async fn homed_slow_rig() -> (SimController, SerialController) {
    let slow = ControllerConfig {
        max_speed_steps_per_s: 10_000,
        accel_steps_per_s2: 40_000,
        ..fast_rig()
    };
    let sim = start(slow, FaultInjection::default());
    let rig = connect(&sim).await;
    Turntable::home(&rig).await.unwrap();
    (sim, rig)
}

fn start_move(
    rig: &SerialController,
    target: i32,
) -> tokio::task::JoinHandle<Result<i32, ControllerError>> {
    let rig = rig.clone();
    tokio::spawn(async move { rig.move_to_steps(target).await })
}

async fn scan_sequence(rig: &SerialController) -> Vec<Request> {
    exercise_sequence(rig, VIEWS as u32, LEDS, LEVEL, |_, _| {})
        .await
        .expect("scan sequence")
        .issued
}

fn assert_each_sequence_number_executed_once(sim: &SimController) {
    let log = sim.execution_log();
    let mut seqs: Vec<u16> = log.iter().map(|e| e.seq).collect();
    seqs.sort_unstable();
    let before = seqs.len();
    seqs.dedup();
    assert_eq!(before, seqs.len(), "a sequence number was executed twice");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_sequence_runs_over_a_clean_line() {
    let sim = start(fast_rig(), FaultInjection::default());
    let rig = connect(&sim).await;
    assert_eq!(rig.capabilities().led_count, LEDS);
    let issued = scan_sequence(&rig).await;
    assert_eq!(executed_commands(&sim), issued);
    assert_each_sequence_number_executed_once(&sim);
    let last = (VIEWS as i32 - 1) * 36_000 / VIEWS as i32;
    assert_eq!(rig.status().await.unwrap().position, last);
    assert!(sim.inspect(|c| c.led_levels().iter().all(|&l| l == 0)));
    assert_eq!(rig.stats().retransmits, 0, "a clean line needs no retries");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_command_runs_exactly_once_on_a_noisy_line() {
    let noise = FaultInjection {
        corrupt_rate: 0.01,
        drop_rate: 0.01,
        seed: 2024,
        ..Default::default()
    };
    let sim = start(fast_rig(), noise);
    let rig = connect(&sim).await;
    let issued = scan_sequence(&rig).await;
    let executed = executed_commands(&sim);
    assert_eq!(executed.len(), issued.len(), "commands lost or repeated");
    assert_eq!(executed, issued);
    assert_each_sequence_number_executed_once(&sim);
    let last = (VIEWS as i32 - 1) * 36_000 / VIEWS as i32;
    assert_eq!(sim.inspect(|c| c.position_steps()), last);
    assert_eq!(rig.status().await.unwrap().position, last);
    assert!(
        rig.stats().retransmits > 0,
        "1 % noise must have cost some retries"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unplugged_cable_mid_move_is_survived() {
    let (sim, rig) = homed_slow_rig().await;
    let mut events = rig.subscribe();
    let mover = start_move(&rig, 18_000);
    tokio::time::sleep(Duration::from_millis(300)).await;
    sim.unplug_for(Duration::from_millis(700));
    let reached = mover
        .await
        .unwrap()
        .expect("the move completes after reconnecting");
    assert_eq!(reached, 18_000);
    assert_eq!(sim.inspect(|c| c.position_steps()), 18_000);
    assert!(
        rig.stats().reconnects >= 1,
        "the driver must have re-opened the port"
    );
    let (mut saw_disconnect, mut reread) = (false, None);
    while let Ok(event) = events.try_recv() {
        match event {
            LinkEvent::Disconnected => saw_disconnect = true,
            LinkEvent::Reconnected { status } => reread = Some(status),
            LinkEvent::Controller(_) | LinkEvent::Restarted { .. } => {}
        }
    }
    assert!(saw_disconnect);
    let status = reread.expect("the controller state is re-read after reconnecting");
    assert!(
        status.homed,
        "the controller kept its home through the unplug"
    );
    // And the link works as before.
    rig.set_light(1, 10).await.unwrap();
    assert_eq!(sim.inspect(|c| c.led_levels()[1]), 10);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_host_that_falls_silent_gets_its_leds_switched_off() {
    let watchdog = ControllerConfig {
        safety_timeout_ms: 400,
        ..fast_rig()
    };
    let sim = start(watchdog, FaultInjection::default());
    let rig = connect(&sim).await;
    let mut events = rig.subscribe();
    rig.set_light(7, 2000).await.unwrap();
    assert_eq!(sim.inspect(|c| c.led_levels()[7]), 2000);
    // The host says nothing more; the watchdog fires after 400 ms.
    let event = tokio::time::timeout(Duration::from_secs(5), events.recv()).await;
    assert_eq!(
        event.expect("an event before the deadline").unwrap(),
        LinkEvent::Controller(Event::Fault {
            code: FaultCode::HostSilent
        })
    );
    assert!(sim.inspect(|c| c.led_levels().iter().all(|&l| l == 0)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_motor_fails_the_move_with_the_fault() {
    let (sim, rig) = homed_slow_rig().await;
    let mover = start_move(&rig, 18_000);
    tokio::time::sleep(Duration::from_millis(200)).await;
    sim.inject_fault(FaultCode::Stall);
    match mover.await.unwrap() {
        Err(ControllerError::Fault {
            code: FaultCode::Stall,
            port,
        }) => {
            assert!(
                port.contains("ttyRIG") || port.starts_with("/dev/pts"),
                "{port}"
            );
        }
        other => panic!("expected a stall fault, got {other:?}"),
    }
}

#[tokio::test]
async fn a_port_that_does_not_exist_is_named_with_the_ports_that_do() {
    let port = "/dev/rig-no-such-port".parse().unwrap();
    let error = SerialController::connect(port, ControllerOptions::default())
        .await
        .err()
        .unwrap();
    assert!(matches!(
        error,
        ControllerError::Port(rig::port::PortError::NotFound { .. })
    ));
    let message = error.to_string();
    assert!(message.contains("/dev/rig-no-such-port"), "{message}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replies_slower_than_the_time_out_still_complete_each_command_once() {
    // Every reply arrives after the driver's 100 ms time-out: each request is sent again, and
    // the controller must answer the repeat from its cache instead of executing it again.
    let slow = FaultInjection {
        reply_delay: Duration::from_millis(150),
        ..Default::default()
    };
    let sim = start(fast_rig(), slow);
    let rig = connect(&sim).await;
    for led in 0..5 {
        rig.set_light(led, 100 + led).await.unwrap();
    }
    assert!(rig.stats().retransmits >= 5, "{:?}", rig.stats());
    let lit: Vec<Request> = executed_commands(&sim);
    let expected: Vec<Request> = (0..5)
        .map(|led| Request::SetLight {
            led,
            level: 100 + led,
        })
        .collect();
    assert_eq!(lit, expected);
    assert_each_sequence_number_executed_once(&sim);
}
