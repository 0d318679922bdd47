//! The host driver against a simulated controller that restarts mid-scan (reset, watchdog) or
//! is swapped for another board behind the same port, and the sequencer retaking the frame a
//! restart fell into.

use firmware_protocol::ControllerConfig;
use rig::Rig;
use rig::sequencer::{ExposurePlan, FrameKind, ScanPlan, SequenceOutcome, run_sequence};
use rig::{ControllerError, ControllerOptions, LightArray, LinkEvent, SerialController, Turntable};
use sim::lights::LightModel;
use sim::sensor::SensorModel;
use sim::synthetic::SyntheticScanConfig;
use sim::{CameraBehaviour, SimulateRig, SimulatedRigConfig};
use sim::{FaultInjection, SimController, SimControllerConfig};
use std::collections::{BTreeMap, HashSet};
use std::f64::consts::TAU;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// A slow turntable, homed: half a turn (18 000 steps) takes about 2 s.
async fn homed_slow_rig() -> (SimController, SerialController) {
    let sim = SimController::start(SimControllerConfig {
        controller: ControllerConfig {
            led_count: 96,
            steps_per_rev: 36_000,
            max_speed_steps_per_s: 10_000,
            accel_steps_per_s2: 40_000,
            ..ControllerConfig::default()
        },
        faults: FaultInjection::default(),
        link_dir: None,
    })
    .expect("a pseudo-terminal for the simulated controller");
    let port = sim.path().to_str().unwrap().parse().unwrap();
    let rig = SerialController::connect(port, ControllerOptions::default())
        .await
        .expect("handshake");
    Turntable::home(&rig).await.unwrap();
    (sim, rig)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_controller_reset_mid_scan_is_noticed_and_the_next_move_rehomes() {
    let (sim, rig) = homed_slow_rig().await;
    rig.move_to_steps(9_000).await.unwrap();
    rig.set_light(5, 3000).await.unwrap();
    let mut events = rig.subscribe();
    sim.restart();
    // The restarted firmware refuses the command until greeted; the driver greets it again.
    rig.set_light(6, 3000)
        .await
        .expect("executed after greeting again");
    assert_eq!(rig.restarts(), 1);
    assert_eq!(LightArray::restarts(&rig), 1, "the sequencer's view of it");
    assert_eq!(rig.identity().unwrap().boot_count, 2);
    let mut announced = false;
    while let Ok(event) = events.try_recv() {
        announced |= matches!(event, LinkEvent::Restarted { boot_count: 2 });
    }
    assert!(announced);
    assert!(sim.inspect(|c| !c.is_homed() && c.led_levels()[5] == 0 && c.led_levels()[6] == 3000));
    assert_eq!(rig.move_to_steps(18_000).await.unwrap(), 18_000);
    assert!(sim.inspect(|c| c.is_homed()), "re-homed before the move");
    assert_eq!(sim.inspect(|c| c.position_steps()), 18_000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_board_behind_the_same_port_after_a_reconnect_is_refused() {
    let (sim, rig) = homed_slow_rig().await;
    sim.unplug_for(Duration::from_millis(300));
    sim.swap_board(*b"OTHERBRD");
    tokio::time::sleep(Duration::from_millis(100)).await;
    let error = rig.status().await.expect_err("refused");
    assert!(matches!(error, ControllerError::Changed { .. }), "{error}");
    assert!(error.to_string().contains("4F54484552425244"), "{error}");
}

/// Runs a 4-view × 8-LED plan on a fresh simulated rig, restarting the firmware after
/// `restart_after` frames; returns every frame's pixels and the firmware's Home count.
async fn scan(restart_after: Option<usize>) -> (BTreeMap<(usize, String), Vec<u16>>, usize) {
    let config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 4,
            lights: 8,
            width: 64,
            height: 48,
            light_model: LightModel::Distant,
            sensor: SensorModel {
                noiseless: true,
                ..SensorModel::default()
            },
            ..SyntheticScanConfig::default()
        },
        controller: SimControllerConfig {
            controller: ControllerConfig {
                steps_per_rev: 36_000,
                max_speed_steps_per_s: 400_000,
                accel_steps_per_s2: 4_000_000,
                // Not where power-on leaves the table: a restart really loses the reference.
                index_offset_steps: 5_000,
                ..ControllerConfig::default()
            },
            ..SimControllerConfig::default()
        },
        camera: CameraBehaviour {
            frame_interval: None,
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let plan = ScanPlan {
        views: (0..4).map(|v| TAU * v as f64 / 4.0).collect(),
        lights: (0..8).collect(),
        level: 4095,
        exposure: ExposurePlan::Fixed(20_000),
        dark_frames: true,
        settle: Duration::ZERO,
        // The camera's two stale frames after each change (CameraBehaviour's default).
        discard_frames: 2,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let (tx, mut rx) = tokio::sync::mpsc::channel(128);
    let controller = Arc::clone(&sim.controller);
    let progress = Box::new(move |done: usize, _total: usize| {
        if Some(done) == restart_after {
            controller.restart();
        }
    });
    let outcome = run_sequence(
        &sim.rig,
        &plan,
        &HashSet::new(),
        tx,
        Arc::new(AtomicBool::new(false)),
        progress,
    )
    .await
    .expect("the sequence completes through the restart");
    assert_eq!(outcome, SequenceOutcome::Complete);
    let mut frames = BTreeMap::new();
    while let Ok(frame) = rx.try_recv() {
        let kind = match frame.kind {
            FrameKind::Dark => "dark".to_string(),
            FrameKind::Light(led) => format!("l{led:03}"),
            FrameKind::Reference(at) => format!("{at:?}"),
        };
        assert!(
            frames
                .insert((frame.view, kind), frame.frame.data)
                .is_none(),
            "a frame was handed over twice"
        );
    }
    let homes = sim
        .controller
        .execution_log()
        .iter()
        .filter(|e| matches!(e.request, firmware_protocol::Request::Home))
        .count();
    (frames, homes)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_lit_across_a_controller_restart_is_retaken_after_rehoming() {
    let (clean, clean_homes) = scan(None).await;
    assert_eq!(clean.len(), 4 * 9);
    assert_eq!(clean_homes, 1);
    // After frame 12 (view 1, LED 2 next): the firmware restarts with the table mid-scan.
    let (restarted, homes) = scan(Some(12)).await;
    assert_eq!(homes, 2, "the sequencer re-homed after the restart");
    assert_eq!(restarted.len(), clean.len());
    for (key, pixels) in &clean {
        assert!(
            restarted.get(key) == Some(pixels),
            "frame {key:?} differs from the clean scan's (taken off-position?)"
        );
    }
}
