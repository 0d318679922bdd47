//! The simulated rig as the sequencer meets it: `Rig::simulated` behind the hardware traits,
//! a camera that shows what the simulated firmware's state shows (with a UVC camera's stale
//! frames after a light change), time-outs on request, and replay of a recorded dataset.

use firmware_protocol::ControllerConfig;
use formats::diligent::{DiligentDataset, DiligentView, write_object, write_view};
use rig::{Camera, HardwareError, Rig};
use sim::lights::LightModel;
use sim::render::ShadeOptions;
use sim::sensor::SensorModel;
use sim::synthetic::SyntheticScanConfig;
use sim::{
    CameraBehaviour, ReplayCamera, SimController, SimControllerConfig, SimulateRig,
    SimulatedRigConfig,
};
use std::f64::consts::TAU;
use std::sync::Arc;
use std::time::Duration;

fn fast_controller() -> SimControllerConfig {
    SimControllerConfig {
        controller: ControllerConfig {
            steps_per_rev: 36_000,
            max_speed_steps_per_s: 400_000,
            accel_steps_per_s2: 4_000_000,
            ..ControllerConfig::default()
        },
        ..SimControllerConfig::default()
    }
}

fn small_scene() -> SyntheticScanConfig {
    SyntheticScanConfig {
        views: 4,
        lights: 8,
        width: 64,
        height: 48,
        light_model: LightModel::Distant,
        sensor: SensorModel {
            noiseless: true,
            ..SensorModel::default()
        },
        shading: ShadeOptions::default(),
        ..SyntheticScanConfig::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_camera_shows_what_the_firmware_state_shows_after_the_stale_frames() {
    let config = SimulatedRigConfig {
        scene: small_scene(),
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: None,
            stale_frames: 2,
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let rig = &sim.rig;
    assert_eq!(
        rig.lights.led_count(),
        8,
        "the controller has the scene's LEDs"
    );
    rig.turntable.home().await.unwrap();
    rig.turntable.move_to(TAU / 4.0).await.unwrap();
    let dark = rig.camera.capture().await.unwrap();

    rig.lights
        .set_light(3, rig.lights.max_level())
        .await
        .unwrap();
    let stale: Vec<_> = [
        rig.camera.capture().await.unwrap(),
        rig.camera.capture().await.unwrap(),
    ]
    .into();
    let lit = rig.camera.capture().await.unwrap();
    for frame in &stale {
        assert_eq!(
            frame.data, dark.data,
            "frames in the pipeline still show the old lighting"
        );
    }
    // What the renderer gives for view 1 (a quarter turn) under LED 3, noise-free.
    let trace = sim.scene.trace(1);
    let expected = sim.scene.frame(&trace, 3, 0);
    assert_eq!(lit.data, expected);
    assert!(lit.sequence > stale[1].sequence);
    // The stale frames are dated before the LED switched, the fresh one after.
    let start = |frame| rig.camera.exposure_start(frame).unwrap();
    assert!(start(&stale[0]) <= start(&dark) && start(&stale[1]) <= start(&dark));
    assert!(start(&lit) > start(&dark));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_no_discard_count_the_sequencer_files_no_stale_frame_under_an_led() {
    use rig::sequencer::{ExposurePlan, FrameKind, ScanPlan, run_sequence};
    // Two frames of the pipeline show the previous lighting after every switch; the sequencer
    // must reject them by their exposure start alone.
    let config = SimulatedRigConfig {
        scene: small_scene(),
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: None,
            stale_frames: 2,
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let exposure_us = sim.scene.sensor.exposure_us;
    let plan = ScanPlan {
        views: vec![0.0, TAU / 4.0],
        lights: vec![0, 3, 5, 6],
        level: sim.rig.lights.max_level(),
        exposure: ExposurePlan::Fixed(exposure_us),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let (tx, mut rx) = tokio::sync::mpsc::channel(64);
    run_sequence(
        &sim.rig,
        &plan,
        &Default::default(),
        tx,
        Arc::new(std::sync::atomic::AtomicBool::new(false)),
        Box::new(|_, _| {}),
    )
    .await
    .unwrap();
    let mut checked = 0;
    while let Ok(captured) = rx.try_recv() {
        let trace = sim.scene.trace(captured.view);
        if let FrameKind::Light(led) = captured.kind {
            let expected = sim.scene.frame(&trace, led as usize, 0);
            assert_eq!(
                captured.frame.data, expected,
                "view {} LED {led} holds another lighting's frame",
                captured.view
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 8);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_come_at_the_frame_interval() {
    let interval = Duration::from_millis(40);
    let config = SimulatedRigConfig {
        scene: small_scene(),
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: Some(interval),
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let started = std::time::Instant::now();
    for _ in 0..5 {
        sim.rig.camera.capture().await.unwrap();
    }
    assert!(
        started.elapsed() >= interval * 5,
        "5 frames took {:?}",
        started.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fault_injection_times_captures_out() {
    let config = SimulatedRigConfig {
        scene: small_scene(),
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: None,
            timeout_rate: 1.0,
            timeout: Duration::from_millis(20),
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    match sim.rig.camera.capture().await {
        Err(HardwareError::CameraTimeout { device, .. }) => {
            assert!(device.contains("simulated camera"))
        }
        other => panic!("expected a time-out, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_returns_the_recorded_frame_of_the_current_view_and_led() {
    let root = std::env::temp_dir().join(format!("replay-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (views, leds, w, h) = (4usize, 3usize, 8u32, 6u32);
    // A recording whose every frame is distinct and recognisable: value = 1000·view + 10·led + 1.
    let mut poses = Vec::new();
    for view in 0..views {
        let images = (0..leds)
            .map(|led| vec![(1000 * view + 10 * led + 1) as u16; (w * h) as usize])
            .collect();
        let data = DiligentView {
            width: w,
            height: h,
            images,
            light_directions: vec![nalgebra::Vector3::new(0.0, 0.0, -1.0); leds],
            light_intensities: vec![[1.0; 3]; leds],
            mask: vec![true; (w * h) as usize],
            normals: None,
            rotation: nalgebra::Matrix3::identity(),
            translation: nalgebra::Vector3::new(0.0, 0.0, 500.0),
        };
        poses.push((data.rotation, data.translation));
        write_view(&root, view, &data).unwrap();
    }
    write_object(
        &root,
        &nalgebra::Matrix3::identity(),
        &poses,
        Some(&formats::mesh::icosphere(0)),
    )
    .unwrap();
    let dataset = DiligentDataset::open(&root).unwrap();

    let controller = Arc::new(SimController::start(fast_controller()).unwrap());
    let port = controller.path().to_string_lossy().parse().unwrap();
    let driver = rig::SerialController::connect(port, rig::ControllerOptions::default())
        .await
        .unwrap();
    let camera = ReplayCamera::new(
        dataset,
        controller.clone(),
        CameraBehaviour {
            frame_interval: None,
            stale_frames: 0,
            ..CameraBehaviour::default()
        },
    );
    driver.home().await.unwrap();
    driver.move_to_steps(36_000 * 2 / 4).await.unwrap(); // view 2
    driver.set_led(1, 100).await.unwrap();
    assert_eq!(camera.capture().await.unwrap().data[0], 2011);
    driver.set_led(1, 0).await.unwrap();
    assert_eq!(
        camera.capture().await.unwrap().data[0],
        0,
        "no LED lit: the (zero) dark frame"
    );
    driver.move_to_steps(36_000 * 3 / 4).await.unwrap();
    driver.set_led(2, 100).await.unwrap();
    assert_eq!(camera.capture().await.unwrap().data[0], 3021);
    std::fs::remove_dir_all(&root).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_triggered_capture_images_exactly_what_the_strobe_lights() {
    let config = SimulatedRigConfig {
        scene: small_scene(),
        controller: fast_controller(),
        camera: CameraBehaviour {
            stale_frames: 2,
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let rig = &sim.rig;
    assert!(rig.lights.supports_strobe() && rig.camera.supports_trigger());
    rig.turntable.home().await.unwrap();
    let (frame, strobe) = tokio::join!(
        rig.camera.capture_triggered(Duration::from_secs(2)),
        rig.lights.strobe(5, rig.lights.max_level(), 20_000)
    );
    strobe.unwrap();
    // No stale frames: the very first triggered frame shows LED 5 at view 0.
    let expected = sim.scene.frame(&sim.scene.trace(0), 5, 0);
    assert_eq!(frame.unwrap().data, expected);
    // Without a strobe the trigger never fires.
    match rig
        .camera
        .capture_triggered(Duration::from_millis(50))
        .await
    {
        Err(HardwareError::CameraTimeout { .. }) => {}
        other => panic!("expected a time-out, got {other:?}"),
    }
}

/// The radiometric fault injections: LED drift scales each lit frame by the factor of the
/// number of lit frames taken before it (stale frames do not count), and room light shows in
/// a frame with every LED off.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn injected_led_drift_follows_the_lit_frames_and_ambient_light_shows_in_the_dark() {
    let drift = sim::LedDrift {
        start: 0.08,
        end: -0.04,
        frames: 3.0,
    };
    assert!((drift.factor(0) - 1.08).abs() < 1e-12);
    assert!((drift.factor(1000) - 0.96).abs() < 1e-9);
    let config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            ambient: 0.05,
            ..small_scene()
        },
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: None,
            stale_frames: 0,
            led_drift: Some(drift),
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    };
    let sim = Rig::simulated(config).await.unwrap();
    let rig = &sim.rig;
    rig.turntable.home().await.unwrap();
    let dark = rig.camera.capture().await.unwrap();
    let sensor = sim.scene.sensor;
    let mean = |data: &[u16]| data.iter().map(|&v| v as f64).sum::<f64>() / data.len() as f64;
    assert!(
        (mean(&dark.data) - sensor.expected_value(0.05)).abs() < 0.5,
        "the dark frame shows the room light: {} vs {}",
        mean(&dark.data),
        sensor.expected_value(0.05)
    );
    rig.lights
        .set_light(3, rig.lights.max_level())
        .await
        .unwrap();
    let trace = sim.scene.trace(0);
    let radiance = sim.scene.radiance(&trace, 3);
    for k in 0..4 {
        let frame = rig.camera.capture().await.unwrap();
        let expected: Vec<f32> = radiance
            .iter()
            .map(|r| drift.factor(k) as f32 * r + 0.05)
            .collect();
        let expected = sensor.expose_image(&expected, 64, frame.sequence);
        let worst = frame
            .data
            .iter()
            .zip(&expected)
            .map(|(a, b)| a.abs_diff(*b))
            .max();
        assert!(worst <= Some(1), "lit frame {k}: off by {worst:?}");
    }
}
