//! The Aravis backend against Aravis' own GigE Vision fake camera (`arv-fake-gv-camera-0.8`,
//! Debian package `aravis-tools`) on the loopback interface: discovery, format negotiation,
//! the control lock with read-back, software trigger, frame metadata, and a camera that
//! disappears. Skips, saying which package to install, when the fake camera or libaravis is
//! absent.

#![cfg(feature = "aravis")]

use rig::Camera;
use rig::aravis::{AravisCamera, AravisError, AravisOptions, list};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// One fake camera at a time: they all listen on the GVCP port of 127.0.0.1.
static FAKE: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const FAKE_BINARY: &str = "arv-fake-gv-camera-0.8";

/// A running fake camera, killed when dropped.
pub struct FakeCamera {
    child: Child,
    pub serial: String,
}

impl FakeCamera {
    /// Starts one with `serial` on 127.0.0.1 and waits until Aravis discovers it; `None` (with
    /// a message) when aravis-tools or libaravis is not installed.
    pub fn start(serial: &str) -> Option<Self> {
        if let Err(e) = list() {
            eprintln!("skipping: {e}");
            return None;
        }
        let child = match Command::new(FAKE_BINARY)
            .args(["-i", "127.0.0.1", "-s", serial])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
        {
            Ok(child) => child,
            Err(e) => {
                eprintln!(
                    "skipping: {FAKE_BINARY} cannot be started ({e}); install the Debian package aravis-tools"
                );
                return None;
            }
        };
        let fake = Self {
            child,
            serial: serial.to_string(),
        };
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(10) {
            if list().is_ok_and(|d| d.iter().any(|d| d.serial == serial)) {
                return Some(fake);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("the fake camera {serial} did not appear in Aravis' device list within 10 s");
    }

    /// Kills it (as a camera losing power or its cable).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        self.kill();
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_fake_camera_is_discovered_with_its_vendor_model_and_serial() {
    let _one = FAKE.lock().await;
    let Some(fake) = FakeCamera::start("RIG01") else {
        return;
    };
    let devices = list().unwrap();
    let device = devices.iter().find(|d| d.serial == fake.serial).unwrap();
    assert_eq!(device.vendor, "Aravis");
    assert_eq!(device.model, "Fake");
    assert_eq!(device.protocol, "GigEVision");
    assert_eq!(device.address, "127.0.0.1");
    assert!(device.id.contains("RIG01"), "{device:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn the_deepest_mono_format_is_negotiated_and_a_forced_one_must_be_offered() {
    let _one = FAKE.lock().await;
    let Some(fake) = FakeCamera::start("RIG02") else {
        return;
    };
    // The fake offers Mono8, Mono16, four Bayer 8-bit layouts and RGB8.
    let camera = AravisCamera::open(&fake.serial, AravisOptions::default())
        .await
        .unwrap();
    assert_eq!(camera.pixel_format().name, "Mono16");
    let identity = camera.identity().unwrap();
    assert_eq!(
        (identity.vendor.as_str(), identity.model.as_str()),
        ("Aravis", "Fake")
    );
    assert_eq!(identity.serial, "RIG02");
    let frame = camera.capture().await.unwrap();
    assert_eq!(frame.channels, 1);
    assert_eq!((frame.width, frame.height), camera.resolution());
    assert_eq!(frame.data.len(), (frame.width * frame.height) as usize);
    assert!(
        frame.data.iter().any(|&v| v > 0),
        "the fake draws a pattern"
    );
    drop(camera);

    let options = AravisOptions {
        pixel_format: Some("BayerRG8".into()),
        ..AravisOptions::default()
    };
    let camera = AravisCamera::open(&fake.serial, options).await.unwrap();
    assert_eq!(camera.pixel_format().name, "BayerRG8");
    let frame = camera.capture().await.unwrap();
    assert_eq!(frame.channels, 3, "Bayer is demosaiced to RGB");
    assert_eq!(frame.data.len(), (frame.width * frame.height * 3) as usize);
    drop(camera);

    let options = AravisOptions {
        pixel_format: Some("Mono12".into()),
        ..AravisOptions::default()
    };
    let err = AravisCamera::open(&fake.serial, options).await.unwrap_err();
    let message = err.to_string();
    assert!(
        matches!(err, AravisError::NoUsableFormat { .. }),
        "{message}"
    );
    assert!(
        message.contains("as Mono12") && message.contains("Mono16") && message.contains("BayerRG8"),
        "{message}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn exposure_and_gain_are_locked_and_read_back_and_missing_features_are_refused() {
    let _one = FAKE.lock().await;
    let Some(fake) = FakeCamera::start("RIG03") else {
        return;
    };
    let options = AravisOptions {
        exposure_us: 12_345,
        gain: 3.0,
        // The fake's GainRaw is an integer 0..10: raw 4 is gain 3 under this map.
        gain_raw_map: Some(rig::camera::GainMap {
            raw_at_unity: 0,
            raw_per_unit: 2.0,
        }),
        ..AravisOptions::default()
    };
    let camera = AravisCamera::open(&fake.serial, options.clone())
        .await
        .unwrap();
    assert_eq!(
        camera.read_float("ExposureTimeAbs").await.unwrap(),
        12_345.0
    );
    assert_eq!(camera.read_string("GainAuto").await.unwrap(), "Off");
    assert_eq!(camera.read_string("TriggerMode").await.unwrap(), "On");
    assert_eq!(
        camera.read_string("TriggerSource").await.unwrap(),
        "Software"
    );
    let frame = camera.capture().await.unwrap();
    assert_eq!((frame.exposure_us, frame.gain), (12_345, 3.0));
    // A new exposure is written and read back; the frames carry it.
    assert_eq!(camera.set_exposure_us(2_000).await.unwrap(), 2_000);
    assert_eq!(camera.read_float("ExposureTimeAbs").await.unwrap(), 2_000.0);
    assert_eq!(camera.set_gain(1.5).await.unwrap(), 1.5);
    let frame = camera.capture().await.unwrap();
    assert_eq!((frame.exposure_us, frame.gain), (2_000, 1.5));
    // Beyond GainRaw's maximum (10) the camera does not take the value: refused, not ignored.
    let err = camera.set_gain(9.0).await.unwrap_err().to_string();
    assert!(err.contains("GainRaw"), "{err}");
    drop(camera);

    // Without a map only unity gain is known.
    let options = AravisOptions {
        gain: 2.0,
        ..AravisOptions::default()
    };
    let err = AravisCamera::open(&fake.serial, options).await.unwrap_err();
    assert!(err.to_string().contains("raw gain map"), "{err}");
    // The fake has no BlackLevel or Gamma: asking for them is refused by name.
    for (options, feature) in [
        (
            AravisOptions {
                black_level: Some(4.0),
                ..AravisOptions::default()
            },
            "BlackLevel",
        ),
        (
            AravisOptions {
                gamma: Some(1.0),
                ..AravisOptions::default()
            },
            "Gamma",
        ),
    ] {
        let err = AravisCamera::open(&fake.serial, options).await.unwrap_err();
        assert!(
            err.to_string().contains(&format!("no {feature} feature")),
            "{err}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn each_capture_is_one_software_triggered_frame_with_newer_id_and_timestamp() {
    let _one = FAKE.lock().await;
    let Some(fake) = FakeCamera::start("RIG04") else {
        return;
    };
    let camera = AravisCamera::open(&fake.serial, AravisOptions::default())
        .await
        .unwrap();
    let mut last: Option<rig::Frame> = None;
    for _ in 0..6 {
        let called = Instant::now();
        let frame = camera.capture().await.unwrap();
        // The frame answers the trigger fired by this call: it began after the call.
        let start = camera.exposure_start(&frame).unwrap();
        assert!(
            start >= called,
            "exposure start before the capture was asked"
        );
        if let Some(last) = &last {
            assert_eq!(frame.sequence, last.sequence + 1);
            assert!(frame.timestamp > last.timestamp, "{frame:?} after {last:?}");
            assert_ne!(
                frame.data, last.data,
                "the fake's pattern moves with each frame"
            );
        }
        last = Some(frame);
    }
    // In trigger mode the camera sends nothing untriggered: a pause yields no stale frames,
    // and the next capture is again one frame.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let previous = last.unwrap();
    let frame = camera.capture().await.unwrap();
    assert_eq!(frame.sequence, previous.sequence + 1);
    assert!(!camera.supports_trigger(), "no trigger line configured");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_camera_times_out_then_is_gone_and_a_restarted_one_is_reopened() {
    let _one = FAKE.lock().await;
    let Some(mut fake) = FakeCamera::start("RIG05") else {
        return;
    };
    let options = AravisOptions {
        capture_timeout: Some(Duration::from_secs(1)),
        reopen_timeout: Duration::from_secs(2),
        ..AravisOptions::default()
    };
    let camera = AravisCamera::open(&fake.serial, options).await.unwrap();
    assert_eq!(camera.set_exposure_us(2_000).await.unwrap(), 2_000);
    let before = camera.capture().await.unwrap();
    fake.kill();
    let err = camera.capture().await.unwrap_err();
    assert!(
        matches!(err, rig::HardwareError::CameraTimeout { .. })
            || err.downcast_ref::<AravisError>().is_some(),
        "{err}"
    );
    // The next use tries to re-open it and reports it gone, naming it.
    let err = camera.capture().await.unwrap_err();
    assert!(
        matches!(
            err.downcast_ref::<AravisError>(),
            Some(AravisError::Gone { .. })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("RIG05"), "{err}");
    // Back on: the same camera is re-opened with the settings in use (a fresh fake starts at
    // its own default exposure), and its frames number on from the last one.
    let _fake = FakeCamera::start("RIG05").unwrap();
    let frame = camera.capture().await.unwrap();
    assert_eq!((frame.width, frame.height), camera.resolution());
    assert_eq!(frame.exposure_us, 2_000);
    assert_eq!(camera.read_float("ExposureTimeAbs").await.unwrap(), 2_000.0);
    assert!(
        frame.sequence > before.sequence,
        "{} after {}",
        frame.sequence,
        before.sequence
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_hardware_trigger_line_is_configured_and_armed_between_software_frames() {
    let _one = FAKE.lock().await;
    let Some(fake) = FakeCamera::start("RIG06") else {
        return;
    };
    let options = AravisOptions {
        hardware_trigger: Some(rig::aravis::HardwareTrigger::default()),
        ..AravisOptions::default()
    };
    let camera = AravisCamera::open(&fake.serial, options).await.unwrap();
    assert!(camera.supports_trigger());
    // A software-triggered frame (a dark frame of a strobed scan), after which the camera is
    // armed on its line again for the next strobe.
    camera.capture().await.unwrap();
    assert_eq!(camera.read_string("TriggerSource").await.unwrap(), "Line0");
    assert_eq!(
        camera.read_string("TriggerActivation").await.unwrap(),
        "RisingEdge"
    );
    assert_eq!(camera.read_string("TriggerMode").await.unwrap(), "On");
    // Nothing pulses the fake's line: the triggered capture waits and times out, as a camera
    // whose strobe wire is loose does (the sequencer retries it).
    let err = camera
        .capture_triggered(Duration::from_millis(300))
        .await
        .unwrap_err();
    assert!(
        matches!(err, rig::HardwareError::CameraTimeout { .. }),
        "{err}"
    );
    // And it recovers for software frames afterwards.
    camera.capture().await.unwrap();
}
