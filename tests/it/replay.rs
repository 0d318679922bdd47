//! A rendered scan played back through the simulated rig: the replay camera returns, for the
//! simulated turntable's view and lit LED, exactly the frame the scan store holds.

use mvps_rig::store::{FrameKind, ScanFolder};
use rig::{Camera, ControllerOptions, SerialController};
use sim::{CameraBehaviour, ReplayCamera, SimController, SimControllerConfig};

use std::sync::Arc;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replaying_a_scan_store_folder_returns_its_frames() {
    let out = crate::support::scratch("replay");
    let status = crate::support::rig()
        .args([
            "sim", "render", "--views", "4", "--lights", "3", "--width", "48", "--height", "40",
            "--out",
        ])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let folder = ScanFolder::open(&out).unwrap();

    let fast = firmware_protocol::ControllerConfig {
        max_speed_steps_per_s: 400_000,
        accel_steps_per_s2: 4_000_000,
        ..Default::default()
    };
    let config = SimControllerConfig {
        controller: fast,
        ..SimControllerConfig::default()
    };
    let controller = Arc::new(SimController::start(config).unwrap());
    let port = controller.path().to_string_lossy().parse().unwrap();
    let driver = SerialController::connect(port, ControllerOptions::default())
        .await
        .unwrap();
    let behaviour = CameraBehaviour {
        frame_interval: None,
        stale_frames: 0,
        ..CameraBehaviour::default()
    };
    let camera = ReplayCamera::new(folder.clone(), controller.clone(), behaviour);
    driver.home().await.unwrap();
    let quarter = driver.capabilities().steps_per_rev as i32 / 4;
    driver.move_to_steps(3 * quarter).await.unwrap();
    assert_eq!(
        camera.capture().await.unwrap().data,
        folder.read_frame(3, FrameKind::Dark).unwrap()
    );
    driver.set_led(2, 500).await.unwrap();
    assert_eq!(
        camera.capture().await.unwrap().data,
        folder.read_frame(3, FrameKind::Light(2)).unwrap()
    );
    std::fs::remove_dir_all(&out).unwrap();
}
