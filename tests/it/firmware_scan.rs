//! A short capture with the real controller firmware, emulated, as the rig's controller: the
//! firmware (`firmware/lm3s6965`, cross-built) boots in QEMU, the host's serial driver turns
//! its table and lights its LEDs over UART0, and the virtual camera renders from the board's
//! output probe on UART1 — the table's position counted from the STEP pulses the firmware
//! really emitted, the levels it really latched into its LED chain, its trigger line — never
//! from what the sequencer asked for. The frames are committed to the scan store and verified,
//! and each is checked to show its own view under its own LED.
//!
//! Skips with a message when `qemu-system-arm` (Debian package `qemu-system-arm`) or the
//! `thumbv7m-none-eabi` Rust target is missing.

use indicatif::ProgressBar;
use mvps_rig::scan::capture;
use mvps_rig::store::{ScanFolder, ScanManifest, ScanWriter, inspect};
use rig::sequencer::{ExposurePlan, FrameKind, ScanPlan};
use rig::{ControllerOptions, Rig, SerialController};
use sim::emulated_board::{BoardProbe, EmulatedBoard, LEDS, build_lm3s6965, missing_tools};
use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use sim::{CameraBehaviour, RadianceSource, SyntheticScanSource, VirtualCamera};
use std::collections::HashSet;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// One QEMU at a time.
static BOARD: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const LIGHTS: [u16; 3] = [3, 41, 77];
const VIEWS: usize = 3;

fn plan(hardware_trigger: bool) -> ScanPlan {
    ScanPlan {
        views: (0..VIEWS).map(|v| TAU * v as f64 / VIEWS as f64).collect(),
        lights: LIGHTS.to_vec(),
        level: 3000,
        exposure: ExposurePlan::Fixed(8_000),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 2,
        hardware_trigger,
        hdr_brackets: Vec::new(),
        reference_led: None,
    }
}

fn scene() -> SyntheticScanConfig {
    SyntheticScanConfig {
        views: VIEWS,
        lights: LEDS as usize,
        width: 96,
        height: 80,
        ..SyntheticScanConfig::default()
    }
}

/// Captures `plan` through the emulated board into a fresh scan folder and returns the folder
/// and the scene the camera rendered.
async fn scan_through_the_emulated_board(
    name: &str,
    plan: &ScanPlan,
) -> Option<(PathBuf, Arc<SyntheticScan>)> {
    if let Some(why) = missing_tools() {
        eprintln!("skipping the emulated-firmware scan: {why}");
        return None;
    }
    let _one = BOARD.lock().await;
    let elf = build_lm3s6965(30_000).unwrap();
    let board = EmulatedBoard::boot(&elf).unwrap();
    let selector = board.host_port().to_str().unwrap().parse().unwrap();
    let driver = SerialController::connect(
        selector,
        ControllerOptions {
            // QEMU notices that its pty was opened within a second, as a board that resets
            // on open does.
            connect_timeout: Duration::from_secs(10),
            ..ControllerOptions::default()
        },
    )
    .await
    .expect("the emulated firmware answers Hello");
    let probe = Arc::new(BoardProbe::open(board.probe_port()).unwrap());
    let scan = Arc::new(SyntheticScan::new(&scene()).unwrap());
    let camera = VirtualCamera::new(Arc::clone(&scan), probe.clone(), CameraBehaviour::default());
    let shared = Arc::new(driver.clone());
    let rig = Rig {
        turntable: shared.clone(),
        lights: shared,
        camera: Arc::new(camera),
    };

    let dir = crate::support::scratch(&format!("fw-scan-{name}"));
    let (width, height) = (scene().width, scene().height);
    let manifest =
        ScanManifest::for_plan(name, plan, (width, height), std::time::SystemTime::now());
    let writer = ScanWriter::create(&dir, manifest, &scan.calibration("test")).unwrap();
    let started = Instant::now();
    let (outcome, committed, writer) = capture(
        &rig,
        plan,
        &HashSet::new(),
        writer,
        Arc::new(AtomicBool::new(false)),
        ProgressBar::hidden(),
    )
    .await
    .unwrap();
    let outcome = outcome.unwrap();
    writer.finish().unwrap();
    eprintln!(
        "{name}: {committed} frames through the emulated firmware in {:.1} s ({} probe \
         reports; {:?}; link {:?})",
        started.elapsed().as_secs_f64(),
        probe.lines(),
        outcome,
        driver.stats(),
    );
    assert_eq!(committed, VIEWS * (LIGHTS.len() + 1));
    let status = driver.status().await.unwrap();
    assert_eq!(status.lit_count, 0, "the scan ends with every LED off");
    drop(board);
    Some((dir, scan))
}

/// Pearson correlation of two images.
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma) * (x - ma);
        bb += (y - mb) * (y - mb);
    }
    ab / (aa * bb).sqrt().max(f64::MIN_POSITIVE)
}

/// Every committed frame, dark-subtracted, matches the noise-free rendering of its own view
/// and LED better than that of any other view or LED of the plan: the camera saw the angle the
/// firmware's steps turned the table to and the LED it latched, when the frame was filed.
fn assert_each_frame_shows_its_view_and_led(dir: &Path, scan: &Arc<SyntheticScan>) {
    let inspection = inspect(dir).unwrap();
    assert!(inspection.problems.is_empty(), "{:?}", inspection.problems);
    assert_eq!(inspection.committed.len(), VIEWS * (LIGHTS.len() + 1));
    let folder = ScanFolder::open(dir).unwrap();
    let source = SyntheticScanSource::new(Arc::clone(scan));
    let angle = |view: usize| TAU * view as f64 / VIEWS as f64;
    let rendered: Vec<Vec<Vec<f64>>> = (0..VIEWS)
        .map(|view| {
            LIGHTS
                .iter()
                .map(|&led| {
                    let radiance = source.radiance(angle(view), led as usize);
                    radiance.iter().map(|&r| r as f64).collect()
                })
                .collect()
        })
        .collect();
    for view in 0..VIEWS {
        let dark = folder.read_frame(view, FrameKind::Dark).unwrap();
        for (k, &led) in LIGHTS.iter().enumerate() {
            let lit = folder.read_frame(view, FrameKind::Light(led)).unwrap();
            let signal: Vec<f64> = lit
                .iter()
                .zip(&dark)
                .map(|(&l, &d)| l as f64 - d as f64)
                .collect();
            let mean_signal = signal.iter().sum::<f64>() / signal.len() as f64;
            assert!(
                mean_signal > 10.0,
                "view {view} LED {led}: the lit frame is no brighter than the dark one \
                 ({mean_signal:.1} DN)"
            );
            let mut best = (f64::MIN, 0, 0);
            for (other_view, images) in rendered.iter().enumerate() {
                for (other_k, image) in images.iter().enumerate() {
                    let r = correlation(&signal, image);
                    if r > best.0 {
                        best = (r, other_view, other_k);
                    }
                }
            }
            assert_eq!(
                (best.1, best.2),
                (view, k),
                "view {view} LED {led} looks most like view {} LED {} (r = {:.3})",
                best.1,
                LIGHTS[best.2],
                best.0
            );
            assert!(
                best.0 > 0.95,
                "view {view} LED {led}: r = {:.3} with its own rendering",
                best.0
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_free_running_capture_through_the_emulated_firmware_files_each_frame_under_its_led() {
    let Some((dir, scan)) = scan_through_the_emulated_board("free", &plan(false)).await else {
        return;
    };
    assert_each_frame_shows_its_view_and_led(&dir, &scan);
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_strobe_triggered_capture_through_the_emulated_firmware_files_each_frame_under_its_led() {
    let Some((dir, scan)) = scan_through_the_emulated_board("strobe", &plan(true)).await else {
        return;
    };
    assert_each_frame_shows_its_view_and_led(&dir, &scan);
    std::fs::remove_dir_all(dir).unwrap();
}
