//! Hardware faults during a scan, on the simulated rig: camera time-outs are retried, a pulled
//! serial cable is reconnected, and a fault that persists stops the scan cleanly — resumable,
//! with the reason — and says whether retrying can help: a dead camera can come back, a
//! refusal (an LED the controller does not have) never passes.

use indicatif::ProgressBar;
use mvps_rig::commands::scan::capture;
use mvps_rig::store::{ScanManifest, ScanWriter, inspect};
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
    let dir = std::env::temp_dir().join(format!("rig-faults-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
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
