//! Benchmark (not a test): the capture pipeline — sequencer, controller link, camera, bounded
//! queue, parallel PNG encoding, fsync'd commits — on the simulated rig.
//!
//! 1. Host throughput: a zero-latency camera replaying 1280×720 16-bit frames from memory, an
//!    instant turntable; how many frames per second the host persists (goal ≥ 60).
//! 2. Realistic latencies: a 30 fps camera with two stale frames after each light change,
//!    0.5 s moves, 0.2 s settle; capture wall time against the physical minimum (goal ≤ 1.05×).
//!
//! Run: `cargo bench --bench capture`. Prints figures; asserts nothing.

use firmware_protocol::ControllerConfig;
use indicatif::ProgressBar;
use mvps_rig::scan::capture;
use mvps_rig::store::{ScanManifest, ScanWriter};
use rig::sequencer::{ExposurePlan, ScanPlan};
use rig::{ControllerOptions, Rig, SerialController};
use sim::{CameraBehaviour, FrameSource, ReplayCamera, SimController, SimControllerConfig};
use std::collections::HashSet;
use std::f64::consts::TAU;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// A few distinct noisy frames, served from memory.
struct MemorySource {
    width: u32,
    height: u32,
    frames: Vec<Vec<u16>>,
}

impl MemorySource {
    fn new(width: u32, height: u32) -> Self {
        let mut state = 0x1234_5678_u64;
        let frames = (0..8)
            .map(|k| {
                (0..width * height)
                    .map(|i| {
                        state = state
                            .wrapping_mul(6_364_136_223_846_793_005)
                            .wrapping_add(1);
                        // A smooth image plus sensor-like noise: realistic for the PNG encoder.
                        let base = 8_000.0
                            + 6_000.0 * ((i % width) as f64 / width as f64 + k as f64 * 0.1).sin();
                        (base + ((state >> 40) % 200) as f64) as u16
                    })
                    .collect()
            })
            .collect();
        Self {
            width,
            height,
            frames,
        }
    }
}

impl FrameSource for MemorySource {
    fn describe(&self) -> String {
        "frames in memory".into()
    }
    fn views(&self) -> usize {
        64
    }
    fn resolution(&self) -> (u32, u32) {
        (self.width, self.height)
    }
    fn frame(&self, view: usize, led: Option<usize>) -> Result<Vec<u16>, String> {
        Ok(self.frames[(view * 31 + led.map_or(0, |l| l + 1)) % self.frames.len()].clone())
    }
}

async fn run_capture(
    label: &str,
    firmware: ControllerConfig,
    camera: CameraBehaviour,
    plan: ScanPlan,
    physical_minimum: Option<Duration>,
) {
    let (width, height) = (1280, 720);
    let controller = Arc::new(
        SimController::start(SimControllerConfig {
            controller: firmware,
            ..SimControllerConfig::default()
        })
        .unwrap(),
    );
    let port = controller.path().to_string_lossy().parse().unwrap();
    let driver = Arc::new(
        SerialController::connect(port, ControllerOptions::default())
            .await
            .unwrap(),
    );
    let camera = ReplayCamera::new(MemorySource::new(width, height), controller.clone(), camera);
    let rig = Rig {
        turntable: driver.clone(),
        lights: driver,
        camera: Arc::new(camera),
    };

    let dir = std::env::temp_dir().join(format!(
        "rig-bench-capture-{}-{}",
        std::process::id(),
        label.len()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let manifest = ScanManifest::for_plan(
        "bench",
        &plan,
        (width, height),
        std::time::SystemTime::now(),
    );
    let calibration = sim::synthetic::SyntheticScan::new(&sim::synthetic::SyntheticScanConfig {
        views: 1,
        lights: 1,
        width: 8,
        height: 8,
        ..Default::default()
    })
    .unwrap()
    .calibration("bench");
    let writer = ScanWriter::create(&dir, manifest, &calibration).unwrap();
    let frames = plan.frames().count();
    let started = Instant::now();
    let (outcome, committed, _) = capture(
        &rig,
        &plan,
        &HashSet::new(),
        writer,
        Arc::new(AtomicBool::new(false)),
        ProgressBar::hidden(),
    )
    .await
    .unwrap();
    let elapsed = started.elapsed();
    outcome.unwrap();
    assert_eq!(committed, frames);
    let megabytes: u64 = walk_size(&dir) / 1_000_000;
    print!(
        "{label:<46} {frames} frames in {:.2} s: {:.1} frames/s persisted ({megabytes} MB on disk)",
        elapsed.as_secs_f64(),
        frames as f64 / elapsed.as_secs_f64()
    );
    if let Some(minimum) = physical_minimum {
        print!(
            " | physical minimum {:.2} s, ratio {:.3}×",
            minimum.as_secs_f64(),
            elapsed.as_secs_f64() / minimum.as_secs_f64()
        );
    }
    println!();
    std::fs::remove_dir_all(&dir).unwrap();
}

fn walk_size(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok())
                .map(|e| {
                    if e.path().is_dir() {
                        walk_size(&e.path())
                    } else {
                        e.metadata().map(|m| m.len()).unwrap_or(0)
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    println!("rayon threads: {}", rayon::current_num_threads());
    let instant_turntable = ControllerConfig {
        max_speed_steps_per_s: 4_000_000,
        accel_steps_per_s2: 400_000_000,
        ..ControllerConfig::default()
    };
    let throughput_plan = ScanPlan {
        views: (0..4).map(|v| TAU * v as f64 / 4.0).collect(),
        lights: (0..96).collect(),
        level: 3000,
        exposure: ExposurePlan::Fixed(10_000),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let zero_latency = CameraBehaviour {
        frame_interval: None,
        stale_frames: 0,
        ..CameraBehaviour::default()
    };
    run_capture(
        "zero-latency camera, 1280×720 16-bit",
        instant_turntable,
        zero_latency,
        throughput_plan,
        None,
    )
    .await;

    // 8 views of 45° (4000 steps of 32 000): a triangular profile of 0.5 s needs a = 4d/t².
    let views = 8;
    let move_steps = 32_000.0 / views as f64;
    let move_s = 0.5;
    let half_second_moves = ControllerConfig {
        max_speed_steps_per_s: 1_000_000,
        accel_steps_per_s2: (4.0 * move_steps / (move_s * move_s)) as u32,
        ..ControllerConfig::default()
    };
    let interval = Duration::from_micros(33_333);
    let realistic = CameraBehaviour {
        frame_interval: Some(interval),
        stale_frames: 2,
        ..CameraBehaviour::default()
    };
    let lights = 24;
    let plan = ScanPlan {
        views: (0..views).map(|v| TAU * v as f64 / views as f64).collect(),
        lights: (0..lights).collect(),
        level: 3000,
        exposure: ExposurePlan::Fixed(10_000),
        dark_frames: true,
        settle: Duration::from_millis(200),
        discard_frames: 2,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    // Each frame costs the discarded frames plus itself; each view after the first a move; every
    // view a settle.
    let frames = views * (lights as usize + 1);
    let minimum = Duration::from_secs_f64(
        (views - 1) as f64 * move_s
            + views as f64 * 0.2
            + frames as f64 * 3.0 * interval.as_secs_f64(),
    );
    run_capture(
        "30 fps camera, 0.5 s moves, 0.2 s settle",
        half_second_moves,
        realistic,
        plan,
        Some(minimum),
    )
    .await;
}
