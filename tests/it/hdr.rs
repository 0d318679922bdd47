//! HDR bracketing on the simulated rig: an exposure at which the object clips, bracketed with a
//! quarter of it, merges into one linear frame that does not clip and matches the radiance.

use indicatif::ProgressBar;
use mvps_rig::scan::capture;
use mvps_rig::store::{FrameKind, ScanFolder, ScanManifest, ScanWriter, read_journal};
use rig::Rig;
use rig::sequencer::{ExposurePlan, ScanPlan};
use sim::sensor::SensorModel;
use sim::synthetic::SyntheticScanConfig;
use sim::{CameraBehaviour, SimulateRig, SimulatedRigConfig};
use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bracketed_exposures_merge_into_an_unclipped_linear_frame() {
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 1,
            lights: 2,
            width: 64,
            height: 48,
            sensor: SensorModel {
                noiseless: true,
                ..SensorModel::default()
            },
            ..Default::default()
        },
        camera: CameraBehaviour {
            frame_interval: None,
            ..Default::default()
        },
        ..SimulatedRigConfig::default()
    };
    config.controller.controller.max_speed_steps_per_s = 400_000;
    config.controller.controller.accel_steps_per_s2 = 4_000_000;
    let sim = Rig::simulated(config).await.unwrap();
    let (long_us, short_us) = (40_000, 10_000);
    let plan = ScanPlan {
        views: vec![0.0],
        lights: vec![0, 1],
        level: sim.rig.lights.max_level(),
        exposure: ExposurePlan::Fixed(long_us),
        dark_frames: false,
        settle: Duration::ZERO,
        discard_frames: 2,
        retries: 0,
        hardware_trigger: true,
        hdr_brackets: vec![1.0, 0.25],
        reference_led: None,
    };
    let dir = crate::support::scratch("hdr");
    let manifest = ScanManifest::for_plan("hdr", &plan, (64, 48), std::time::SystemTime::now());
    let writer = ScanWriter::create(&dir, manifest, &sim.scene.calibration("test")).unwrap();
    let (outcome, committed, _) = capture(
        &sim.rig,
        &plan,
        &HashSet::new(),
        writer,
        Arc::new(AtomicBool::new(false)),
        ProgressBar::hidden(),
    )
    .await
    .unwrap();
    outcome.unwrap();
    assert_eq!(committed, 2);
    assert!(
        read_journal(&dir)
            .unwrap()
            .iter()
            .all(|e| e.exposure_us == short_us),
        "merged at the short exposure"
    );

    let trace = sim.scene.trace(0);
    let radiance = sim.scene.radiance(&trace, 0);
    let long = SensorModel {
        exposure_us: long_us,
        ..sim.scene.sensor
    };
    let short = SensorModel {
        exposure_us: short_us,
        ..sim.scene.sensor
    };
    assert!(
        long.expose(&radiance, 0).iter().any(|&v| v >= 65_000),
        "the long exposure alone clips"
    );
    let merged = ScanFolder::open(&dir)
        .unwrap()
        .read_frame(0, FrameKind::Light(0))
        .unwrap();
    assert!(
        merged.iter().all(|&v| v < 65_000),
        "the merged frame does not clip"
    );
    let expected = short.expose(&radiance, 0);
    let worst = merged
        .iter()
        .zip(&expected)
        .map(|(&m, &e)| (m as i32 - e as i32).abs())
        .max()
        .unwrap();
    assert!(
        worst <= 1,
        "merged frame differs from the linear response by up to {worst} DN"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
