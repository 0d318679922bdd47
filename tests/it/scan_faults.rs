//! Hardware faults during a scan, on the simulated rig: camera time-outs are retried, a pulled
//! serial cable is reconnected, and a fault that persists stops the scan cleanly — resumable,
//! with the reason — and says whether retrying can help: a dead camera can come back, a
//! refusal (an LED the controller does not have) never passes. A controller event during an
//! exposure (a restart, a lost link, a fault) never gets its frame committed, and exposures
//! longer than the controller's safety cut-off keep the link alive.

use indicatif::ProgressBar;
use mvps_rig::scan::capture;
use mvps_rig::store::{
    FrameKind, HardwareSettings, Problem, ScanFolder, ScanManifest, ScanWriter, inspect,
    read_journal,
};
use rig::Rig;
use rig::sequencer::{ExposurePlan, ScanPlan};
use sim::synthetic::SyntheticScanConfig;
use sim::{CameraBehaviour, SimulateRig, SimulatedRig, SimulatedRigConfig};
use std::collections::HashSet;
use std::f64::consts::TAU;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

fn plan(views: usize, lights: u16) -> ScanPlan {
    ScanPlan {
        views: (0..views).map(|v| TAU * v as f64 / views as f64).collect(),
        lights: (0..lights).collect(),
        level: 3000,
        exposure: ExposurePlan::Fixed(5_000),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 2,
        retries: 3,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    }
}

async fn simulated(camera: CameraBehaviour) -> SimulatedRig {
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 4,
            lights: 8,
            width: 48,
            height: 40,
            ..Default::default()
        },
        camera,
        ..SimulatedRigConfig::default()
    };
    config.controller.controller.max_speed_steps_per_s = 20_000;
    config.controller.controller.accel_steps_per_s2 = 80_000;
    Rig::simulated(config).await.unwrap()
}

fn writer(name: &str, plan: &ScanPlan, sim: &SimulatedRig) -> (PathBuf, ScanWriter) {
    let dir = crate::support::scratch(&format!("faults-{name}"));
    let manifest = ScanManifest::for_plan(name, plan, (48, 40), std::time::SystemTime::now());
    let writer = ScanWriter::create(&dir, manifest, &sim.scene.calibration("test")).unwrap();
    (dir, writer)
}

/// Captures the whole plan, nothing committed before, never cancelled.
async fn capture_all(
    sim: &SimulatedRig,
    plan: &ScanPlan,
    writer: ScanWriter,
) -> (
    Result<rig::sequencer::SequenceOutcome, rig::sequencer::SequenceError>,
    usize,
    ScanWriter,
) {
    let cancel = Arc::new(AtomicBool::new(false));
    capture(
        &sim.rig,
        plan,
        &HashSet::new(),
        writer,
        cancel,
        ProgressBar::hidden(),
    )
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_time_outs_are_retried_and_nothing_is_lost() {
    let flaky = CameraBehaviour {
        frame_interval: None,
        timeout_rate: 0.1,
        timeout: Duration::from_millis(5),
        seed: 9,
        ..Default::default()
    };
    let sim = simulated(flaky).await;
    let plan = plan(3, 6);
    let (dir, writer) = writer("timeouts", &plan, &sim);
    let (outcome, committed, _) = capture_all(&sim, &plan, writer).await;
    outcome.unwrap();
    assert_eq!(committed, 3 * 7);
    assert!(inspect(&dir).unwrap().problems.is_empty());
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pulled_serial_cable_mid_scan_is_reconnected_and_the_scan_continues() {
    let sim = simulated(CameraBehaviour {
        frame_interval: Some(Duration::from_millis(5)),
        ..Default::default()
    })
    .await;
    let plan = plan(4, 8);
    let (dir, writer) = writer("unplug", &plan, &sim);
    let controller = Arc::clone(&sim.controller);
    let unplugger = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(400)).await;
        controller.unplug_for(Duration::from_millis(600));
    });
    let (outcome, committed, _) = capture_all(&sim, &plan, writer).await;
    unplugger.await.unwrap();
    outcome.unwrap();
    assert_eq!(committed, 4 * 9);
    assert!(
        sim.driver.stats().reconnects >= 1,
        "the cable was pulled mid-scan"
    );
    assert!(inspect(&dir).unwrap().problems.is_empty());
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_that_stays_dead_stops_the_scan_with_the_reason_and_leaves_it_resumable() {
    let dead = CameraBehaviour {
        frame_interval: None,
        timeout_rate: 1.0,
        timeout: Duration::from_millis(5),
        ..Default::default()
    };
    let sim = simulated(dead).await;
    let plan = plan(2, 4);
    let (dir, writer) = writer("dead", &plan, &sim);
    let (outcome, committed, _) = capture_all(&sim, &plan, writer).await;
    let error = outcome.unwrap_err();
    assert!(error.retry_can_help(), "a camera can come back: {error}");
    let error = error.to_string();
    assert!(
        error.contains("view 0") && error.contains("no frame within"),
        "{error}"
    );
    assert_eq!(committed, 0);
    let problems = inspect(&dir).unwrap().problems;
    assert!(
        problems
            .iter()
            .all(|p| matches!(p, mvps_rig::store::Problem::Missing { .. })),
        "only missing frames: {problems:?}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refusal_stops_the_scan_saying_retrying_cannot_help() {
    let sim = simulated(CameraBehaviour {
        frame_interval: None,
        ..Default::default()
    })
    .await;
    let mut plan = plan(1, 2);
    // The simulated controller has 8 LEDs: it refuses LED 200 as out of range, every time.
    plan.lights.push(200);
    let (dir, writer) = writer("refusal", &plan, &sim);
    let (outcome, committed, _) = capture_all(&sim, &plan, writer).await;
    let error = outcome.unwrap_err();
    assert!(error.to_string().contains("out of range"), "{error}");
    assert!(!error.retry_can_help(), "{error}");
    assert_eq!(committed, 3, "the frames before the refusal are kept");
    std::fs::remove_dir_all(dir).unwrap();
}

/// The sum of a frame's samples over the sum of the same frame rendered as it should be: LED
/// `led` alone at `level` on view 0 (angle 0) for the whole of `exposure_us`. About 1 for a
/// frame lit throughout, about 0.6 for one whose LED went out halfway.
fn lit_share(sim: &SimulatedRig, samples: &[u16], led: usize, level: u16, exposure_us: u32) -> f64 {
    let level = level as f32 / sim.controller.inspect(|c| c.config().max_led_level) as f32;
    let radiance: Vec<f32> = sim
        .source
        .radiance(0.0, led)
        .iter()
        .map(|r| r * level)
        .collect();
    let sensor = sim::sensor::SensorModel {
        exposure_us,
        ..*sim.source.sensor()
    };
    let reference = sensor.expose(&radiance, 1);
    let sum = |s: &[u16]| s.iter().map(|&v| v as f64).sum::<f64>();
    sum(samples) / sum(&reference)
}

/// What happens to the controller while the exposure of view 0's LED 2 frame is under way.
#[derive(Debug, Clone, Copy)]
enum MidExposure {
    /// The firmware restarts (reset, watchdog): LEDs off, home lost.
    Restart,
    /// The cable is pulled for a moment (the LEDs stay as they were).
    LostLink,
    /// The LED driver reports over-current: LEDs off, the fault latches.
    OverCurrent,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_event_during_an_exposure_discards_its_frame_and_it_is_retaken_never_committed() {
    for event in [
        MidExposure::Restart,
        MidExposure::LostLink,
        MidExposure::OverCurrent,
    ] {
        let sim = simulated(CameraBehaviour {
            frame_interval: None,
            ..Default::default()
        })
        .await;
        let plan = plan(1, 4);
        let (dir, writer) = writer(&format!("mid-exposure-{event:?}"), &plan, &sim);
        let controller = Arc::clone(&sim.controller);
        let driver = sim.driver.clone();
        let mut struck = false;
        sim.camera
            .set_exposure_hook(Some(Box::new(move |leds: &[u16]| {
                if struck || leds.get(2).is_none_or(|&l| l == 0) {
                    return;
                }
                struck = true;
                match event {
                    MidExposure::Restart => controller.restart(),
                    MidExposure::OverCurrent => {
                        controller.inject_fault(firmware_protocol::FaultCode::OverCurrent)
                    }
                    MidExposure::LostLink => {
                        // Mid-exposure means the host notices before the exposure ends: wait
                        // (on the camera's thread, as a long exposure would) until it has.
                        let before = rig::LightArray::disturbances(&driver).count;
                        controller.unplug_for(Duration::from_millis(300));
                        let deadline = std::time::Instant::now() + Duration::from_secs(20);
                        while rig::LightArray::disturbances(&driver).count == before
                            && std::time::Instant::now() < deadline
                        {
                            std::thread::sleep(Duration::from_millis(1));
                        }
                    }
                }
            })));
        let (outcome, committed, _) = capture_all(&sim, &plan, writer).await;
        let frame = (0, FrameKind::Light(2));
        match event {
            MidExposure::Restart | MidExposure::LostLink => {
                outcome.unwrap();
                assert_eq!(committed, 5, "{event:?}");
            }
            MidExposure::OverCurrent => {
                // The retake is refused while the fault latches: the scan stops, the disturbed
                // take uncommitted; once the fault is cleared, the resume takes it.
                let error = outcome.unwrap_err().to_string();
                assert!(error.contains("a fault is latched"), "{error}");
                assert!(
                    !read_journal(&dir)
                        .unwrap()
                        .iter()
                        .any(|e| (e.view, e.frame) == frame),
                    "{event:?}: the disturbed take is never committed"
                );
                let inspection = inspect(&dir).unwrap();
                assert!(
                    inspection
                        .problems
                        .iter()
                        .all(|p| matches!(p, Problem::Missing { .. })),
                    "{:?}",
                    inspection.problems
                );
                sim.driver
                    .request(firmware_protocol::Request::ClearFaults)
                    .await
                    .unwrap();
                let writer = ScanWriter::reopen(&dir).unwrap();
                let cancel = Arc::new(AtomicBool::new(false));
                let (outcome, _, _) = capture(
                    &sim.rig,
                    &plan,
                    &inspection.committed,
                    writer,
                    cancel,
                    ProgressBar::hidden(),
                )
                .await
                .unwrap();
                outcome.unwrap();
            }
        }
        assert!(inspect(&dir).unwrap().problems.is_empty(), "{event:?}");
        let samples = ScanFolder::open(&dir)
            .unwrap()
            .read_frame(0, FrameKind::Light(2))
            .unwrap();
        let share = lit_share(&sim, &samples, 2, 3000, 5_000);
        assert!(
            (0.97..1.03).contains(&share),
            "{event:?}: the committed frame is lit as LED 2 lights it, not partly dark: {share}"
        );
        let journal = read_journal(&dir).unwrap();
        let line = journal.iter().find(|e| (e.view, e.frame) == frame).unwrap();
        let expected_retakes = match event {
            MidExposure::OverCurrent => 0,
            _ => 1,
        };
        assert_eq!(line.retakes, expected_retakes, "{event:?}: {line:?}");
        assert!(
            journal
                .iter()
                .filter(|e| (e.view, e.frame) != frame)
                .all(|e| e.retakes == 0),
            "{event:?}: only the disturbed frame was retaken"
        );
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn exposures_and_hdr_brackets_longer_than_the_safety_cut_off_keep_the_link_alive() {
    let camera = CameraBehaviour {
        frame_interval: Some(Duration::from_millis(1)),
        stale_frames: 0,
        ..Default::default()
    };
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 4,
            lights: 8,
            width: 48,
            height: 40,
            ..Default::default()
        },
        camera,
        ..SimulatedRigConfig::default()
    };
    config.controller.controller.max_speed_steps_per_s = 20_000;
    config.controller.controller.accel_steps_per_s2 = 80_000;
    // The LEDs go off after 150 ms without a word from the host; each exposure lasts 400 ms.
    config.controller.controller.safety_timeout_ms = 150;
    let sim = Rig::simulated(config).await.unwrap();
    // Dimmed to the brightness of a 5 ms frame at level 3000, so nothing clips and a frame
    // whose LED went out mid-exposure shows it.
    let (exposure_us, level) = (400_000, 40);
    let long = ScanPlan {
        exposure: ExposurePlan::Fixed(exposure_us),
        level,
        dark_frames: false,
        lights: vec![1, 2],
        ..plan(1, 0)
    };
    let hdr = ScanPlan {
        lights: vec![3],
        hdr_brackets: vec![1.0, 0.5],
        reference_led: None,
        ..long.clone()
    };
    for (name, plan) in [("long-exposure", &long), ("hdr", &hdr)] {
        let (dir, writer) = writer(name, plan, &sim);
        let (outcome, committed, _) = capture_all(&sim, plan, writer).await;
        outcome.unwrap();
        assert_eq!(committed, plan.lights.len(), "{name}");
        if name == "long-exposure" {
            let folder = ScanFolder::open(&dir).unwrap();
            for led in [1, 2] {
                let samples = folder.read_frame(0, FrameKind::Light(led)).unwrap();
                let share = lit_share(&sim, &samples, led as usize, level, exposure_us);
                assert!(
                    (0.97..1.03).contains(&share),
                    "LED {led} lit for the whole exposure: {share}"
                );
            }
        }
        assert!(
            read_journal(&dir).unwrap().iter().all(|e| e.retakes == 0),
            "{name}: no cut-off, so nothing retaken"
        );
        std::fs::remove_dir_all(dir).unwrap();
    }
    let pings = sim
        .controller
        .execution_log()
        .iter()
        .filter(|e| e.request == firmware_protocol::Request::Ping)
        .count();
    // Two plain exposures of 400 ms and brackets of 400 and 200 ms, a ping every 37.5 ms.
    assert!(pings >= 4, "the link was kept alive: {pings} pings");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_on_another_controller_or_one_with_other_leds_is_refused_naming_both() {
    let sim = simulated(CameraBehaviour {
        frame_interval: None,
        ..Default::default()
    })
    .await;
    let lights = sim.rig.lights.as_ref();
    let board = lights
        .identity()
        .expect("the simulated controller reports its board");
    let recorded = HardwareSettings {
        port: "/dev/ttyACM0".into(),
        camera: "/dev/video0".into(),
        grbl_port: None,
        camera_identity: None,
        led_count: Some(8),
        controller_identity: Some(board.clone()),
    };
    recorded.check_same_controller(lights, &[0, 7]).unwrap();

    let more = HardwareSettings {
        led_count: Some(96),
        ..recorded.clone()
    };
    let error = more
        .check_same_controller(lights, &[0])
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("96 LEDs") && error.contains("has 8"),
        "{error}"
    );

    let other = HardwareSettings {
        controller_identity: Some("board 00000000000000AB".into()),
        ..recorded.clone()
    };
    let error = other
        .check_same_controller(lights, &[0])
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("board 00000000000000AB") && error.contains(&board),
        "{error}"
    );

    // A scan recorded before the count was: its plan still has to fit the controller.
    let unrecorded = HardwareSettings {
        led_count: None,
        controller_identity: None,
        ..recorded
    };
    let error = unrecorded
        .check_same_controller(lights, &[0, 95])
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("LED 95") && error.contains("has 8 LEDs (0–7)"),
        "{error}"
    );
}
