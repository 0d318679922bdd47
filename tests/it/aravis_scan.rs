//! Scans with the simulated controller (firmware on a pseudo-terminal, the real serial driver)
//! and Aravis' GigE Vision fake camera (`arv-fake-gv-camera-0.8`, Debian package
//! `aravis-tools`) on the loopback interface: a short scan committed and verified; the camera
//! killed mid-scan, which stops the scan with the reason and leaves it resumable, then resumed
//! to completion once the camera is back; and a resume with another camera refused, naming
//! both. Skips, naming the package, when the fake camera or libaravis is absent.

use indicatif::ProgressBar;
use mvps_rig::scan::capture;
use mvps_rig::store::{HardwareSettings, Problem, ScanManifest, ScanWriter, inspect};
use rig::aravis::{AravisCamera, AravisOptions, list};
use rig::sequencer::{ExposurePlan, ScanPlan};
use rig::{Camera, Rig};
use sim::synthetic::SyntheticScanConfig;
use sim::{CameraBehaviour, SimulateRig, SimulatedRig, SimulatedRigConfig};
use std::collections::HashSet;
use std::f64::consts::TAU;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// One fake camera at a time: they all listen on the GVCP port of 127.0.0.1.
static FAKE: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

struct FakeCamera(Child);

impl FakeCamera {
    /// Starts a fake camera with `serial` and waits for Aravis to discover it; `None` (with a
    /// message) when aravis-tools or libaravis is missing.
    fn start(serial: &str) -> Option<Self> {
        if let Err(e) = list() {
            eprintln!("skipping: {e}");
            return None;
        }
        let child = match Command::new("arv-fake-gv-camera-0.8")
            .args(["-i", "127.0.0.1", "-s", serial])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
        {
            Ok(child) => child,
            Err(e) => {
                eprintln!(
                    "skipping: arv-fake-gv-camera-0.8 cannot be started ({e}); install the Debian package aravis-tools"
                );
                return None;
            }
        };
        let fake = Self(child);
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(10) {
            if list().is_ok_and(|d| d.iter().any(|d| d.serial == serial)) {
                return Some(fake);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("the fake camera {serial} did not appear within 10 s");
    }

    fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        self.kill();
    }
}

fn plan(views: usize, lights: u16) -> ScanPlan {
    ScanPlan {
        views: (0..views).map(|v| TAU * v as f64 / views as f64).collect(),
        lights: (0..lights).collect(),
        level: 3000,
        exposure: ExposurePlan::Fixed(2_000),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 1,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    }
}

async fn camera(serial: &str) -> AravisCamera {
    AravisCamera::open(
        serial,
        AravisOptions {
            exposure_us: 2_000,
            capture_timeout: Some(Duration::from_secs(1)),
            reopen_timeout: Duration::from_secs(2),
            ..AravisOptions::default()
        },
    )
    .await
    .unwrap()
}

/// The simulated controller, with the fake camera in place of the virtual one.
async fn rig_with(camera: Arc<AravisCamera>) -> (SimulatedRig, Rig) {
    let (width, height) = camera.resolution();
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 4,
            lights: 8,
            width,
            height,
            ..Default::default()
        },
        camera: CameraBehaviour {
            frame_interval: None,
            ..Default::default()
        },
        ..SimulatedRigConfig::default()
    };
    config.controller.controller.max_speed_steps_per_s = 200_000;
    config.controller.controller.accel_steps_per_s2 = 2_000_000;
    let sim = Rig::simulated(config).await.unwrap();
    let rig = Rig {
        turntable: Arc::clone(&sim.rig.turntable),
        lights: Arc::clone(&sim.rig.lights),
        camera,
    };
    (sim, rig)
}

fn writer(
    name: &str,
    plan: &ScanPlan,
    sim: &SimulatedRig,
    size: (u32, u32),
) -> (PathBuf, ScanWriter) {
    let dir = crate::support::scratch(&format!("aravis-{name}"));
    let manifest = ScanManifest::for_plan(name, plan, size, std::time::SystemTime::now());
    let writer = ScanWriter::create(&dir, manifest, &sim.scene.calibration("test")).unwrap();
    (dir, writer)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_scan_with_the_fake_camera_is_committed_and_verifies() {
    let _one = FAKE.lock().await;
    let Some(_fake) = FakeCamera::start("SCAN01") else {
        return;
    };
    let camera = Arc::new(camera("SCAN01").await);
    let size = camera.resolution();
    let (sim, rig) = rig_with(Arc::clone(&camera)).await;
    let plan = plan(2, 3);
    let (dir, writer) = writer("short", &plan, &sim, size);
    let (outcome, committed, writer) = capture(
        &rig,
        &plan,
        &HashSet::new(),
        writer,
        Arc::new(AtomicBool::new(false)),
        ProgressBar::hidden(),
    )
    .await
    .unwrap();
    outcome.unwrap();
    assert_eq!(committed, 2 * 4);
    writer.finish().unwrap();
    let inspection = inspect(&dir).unwrap();
    assert!(inspection.problems.is_empty(), "{:?}", inspection.problems);
    assert_eq!(inspection.committed.len(), 8);
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_killed_mid_scan_stops_it_resumably_and_the_resume_completes() {
    let _one = FAKE.lock().await;
    let Some(mut fake) = FakeCamera::start("SCAN02") else {
        return;
    };
    let camera = Arc::new(camera("SCAN02").await);
    let size = camera.resolution();
    let (sim, rig) = rig_with(Arc::clone(&camera)).await;
    let plan = plan(3, 4);
    let total = plan.frames().count();
    let (dir, writer) = writer("killed", &plan, &sim, size);
    let progress = ProgressBar::hidden();
    let watched = progress.clone();
    let killer = tokio::task::spawn_blocking(move || {
        while watched.position() < 5 {
            std::thread::sleep(Duration::from_millis(5));
        }
        fake.kill();
        fake
    });
    let (outcome, committed, writer) = capture(
        &rig,
        &plan,
        &HashSet::new(),
        writer,
        Arc::new(AtomicBool::new(false)),
        progress,
    )
    .await
    .unwrap();
    drop(killer.await.unwrap());
    let error = outcome.unwrap_err().to_string();
    assert!(
        error.contains("SCAN02"),
        "the error names the camera: {error}"
    );
    assert!(
        committed >= 5 && committed < total,
        "{committed} of {total}"
    );
    drop(writer);
    let inspection = inspect(&dir).unwrap();
    assert_eq!(inspection.committed.len(), committed);
    assert!(
        inspection
            .problems
            .iter()
            .all(|p| matches!(p, Problem::Missing { .. })),
        "only missing frames: {:?}",
        inspection.problems
    );

    // The camera comes back; the same camera object re-opens it, and the resume captures
    // only what is missing.
    let _fake = FakeCamera::start("SCAN02").unwrap();
    let writer = ScanWriter::reopen(&dir).unwrap();
    let (outcome, resumed, writer) = capture(
        &rig,
        &plan,
        &inspection.committed,
        writer,
        Arc::new(AtomicBool::new(false)),
        ProgressBar::hidden(),
    )
    .await
    .unwrap();
    outcome.unwrap();
    assert_eq!(committed + resumed, total);
    writer.finish().unwrap();
    let inspection = inspect(&dir).unwrap();
    assert!(inspection.problems.is_empty(), "{:?}", inspection.problems);
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_with_another_camera_is_refused_naming_both() {
    let _one = FAKE.lock().await;
    let Some(mut fake) = FakeCamera::start("SCAN03") else {
        return;
    };
    let first = camera("SCAN03").await;
    let recorded = HardwareSettings {
        port: "/dev/ttyACM0".into(),
        camera: "aravis:".into(),
        grbl_port: None,
        camera_identity: first.identity(),
        led_count: None,
        controller_identity: None,
    };
    let size = first.resolution();
    drop(first);
    fake.kill();
    let Some(_other) = FakeCamera::start("SCAN04") else {
        return;
    };
    let other = camera("SCAN04").await;
    let err = recorded
        .check_same_camera(size, other.identity().as_ref(), other.resolution())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("serial SCAN03") && err.contains("serial SCAN04"),
        "{err}"
    );
    // The same camera at another frame size is refused too.
    let err = recorded
        .check_same_camera((size.0 / 2, size.1), first_identity(&recorded), size)
        .unwrap_err()
        .to_string();
    assert!(err.contains("now delivers"), "{err}");
}

fn first_identity(settings: &HardwareSettings) -> Option<&rig::camera::CameraIdentity> {
    settings.camera_identity.as_ref()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rig_doctor_lists_the_fake_camera() {
    let _one = FAKE.lock().await;
    let Some(_fake) = FakeCamera::start("DOC01") else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("rig-aravis-doctor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = crate::support::rig()
        .args(["doctor", "--no-gpu"])
        .current_dir(&dir)
        .env("XDG_CONFIG_HOME", dir.join("no-user-config"))
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .find(|l| l.contains("GenICam cameras"))
        .unwrap_or_else(|| panic!("no GenICam line:\n{stdout}"));
    assert!(line.starts_with("OK "), "{line}");
    assert!(
        line.contains("Aravis Fake, serial DOC01, GigEVision 127.0.0.1"),
        "{line}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
