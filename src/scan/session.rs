//! The rig a scan runs on: the simulated rig started from a request's settings, or the real
//! controller, turntable and camera opened by name; and the calibration a scan on that camera
//! carries (its focus checked against the intrinsics').

use crate::store::{HardwareSettings, SimulationSettings};
use anyhow::{Context, Result, bail};
use rig::Rig;
use sim::material::Material;
use sim::synthetic::{ObjectSource, SyntheticScanConfig};
use sim::targets::{CalibrationScene, CalibrationTarget};
use sim::{CameraBehaviour, SimulateRig, SimulatedRig, SimulatedRigConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use super::request::SIM_TARGETS;

/// What keeps a rig alive for the scan: the simulated rig, or the hardware connections.
pub(super) enum Session {
    Simulated(sim::SimulatedRig),
    Hardware(Rig),
}

impl Session {
    pub(super) fn rig(&self) -> Rig {
        match self {
            Session::Simulated(sim) => sim.rig.clone(),
            Session::Hardware(rig) => rig.clone(),
        }
    }
}

/// Starts the rig a scan runs on: the simulated one when `simulation` is set (a target in
/// place of the object where it names one), else the hardware `hardware` names.
pub(super) async fn start_session(
    simulation: Option<&SimulationSettings>,
    hardware: Option<&HardwareSettings>,
    resolution: (u32, u32),
    camera: &crate::config::CameraConfig,
    grbl: rig::GrblOptions,
) -> Result<Session> {
    if let Some(simulation) = simulation {
        let config = simulated_rig_config(simulation, resolution)?;
        let rig = match &simulation.target {
            Some(name) => {
                let target = sim_target(name, &config.scene.rig_geometry())?;
                let scene = CalibrationScene::from_config(&config.scene, target);
                SimulatedRig::with_source(config, Arc::new(scene)).await
            }
            None => Rig::simulated(config).await,
        };
        return Ok(Session::Simulated(
            rig.context("starting the simulated rig")?,
        ));
    }
    let Some(hardware) = hardware else {
        bail!(
            "say which rig: --sim, or --port and --camera for a real one (or set them in rig.toml)"
        )
    };
    Ok(Session::Hardware(
        connect_hardware(hardware, camera, grbl).await?,
    ))
}

/// Connects the controller (LEDs, and the turntable unless a GRBL one is named) and the camera.
async fn connect_hardware(
    hardware: &HardwareSettings,
    camera: &crate::config::CameraConfig,
    grbl_options: rig::GrblOptions,
) -> Result<Rig> {
    let port: rig::PortSelector = hardware.port.parse().unwrap_or_else(|never| match never {});
    let controller = Arc::new(
        rig::SerialController::connect(port, rig::ControllerOptions::default())
            .await
            .with_context(|| format!("no rig controller on {}", hardware.port))?,
    );
    let turntable: Arc<dyn rig::Turntable> = match &hardware.grbl_port {
        Some(grbl) => {
            let selector: rig::PortSelector = grbl.parse().unwrap_or_else(|never| match never {});
            Arc::new(
                rig::GrblTurntable::connect(selector, grbl_options)
                    .await
                    .with_context(|| format!("no GRBL turntable on {grbl}"))?,
            )
        }
        None => controller.clone(),
    };
    Ok(Rig {
        turntable,
        lights: controller,
        camera: open_camera(&hardware.camera, camera).await?,
    })
}

/// Opens the camera `--camera` names: `aravis:ID` through Aravis, `nokhwa:INDEX|NAME` through
/// nokhwa, anything else through V4L2; with rig.toml's `[camera]` exposure and gain where it
/// sets them. A backend not in this build (its cargo feature off) is refused by name.
async fn open_camera(
    spec: &str,
    settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    let context = || format!("cannot use camera {spec}");
    // Unused in a build with neither backend below.
    let _ = &context;
    if spec.starts_with("aravis:") {
        #[cfg(feature = "aravis")]
        {
            let mut options = rig::aravis::AravisOptions::default();
            options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
            options.gain = settings.gain.unwrap_or(options.gain);
            options.hardware_trigger =
                settings
                    .trigger_line
                    .as_ref()
                    .map(|line| rig::aravis::HardwareTrigger {
                        source: line.clone(),
                        ..Default::default()
                    });
            return Ok(Arc::new(
                rig::aravis::AravisCamera::open(spec, options)
                    .await
                    .with_context(context)?,
            ));
        }
        #[cfg(not(feature = "aravis"))]
        bail!("camera {spec}: this build has no Aravis backend (cargo feature `aravis`)");
    }
    if spec.starts_with("nokhwa:") {
        #[cfg(feature = "nokhwa")]
        if let Some(selector) = rig::nokhwa_camera::NokhwaSelector::from_spec(spec) {
            let mut options = rig::nokhwa_camera::NokhwaOptions::default();
            options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
            options.gain = settings.gain.unwrap_or(options.gain);
            return Ok(Arc::new(
                rig::nokhwa_camera::NokhwaCamera::open(&selector, options)
                    .await
                    .with_context(context)?,
            ));
        }
        #[cfg(not(feature = "nokhwa"))]
        bail!("camera {spec}: this build has no nokhwa backend (cargo feature `nokhwa`)");
    }
    open_v4l2(spec, settings).await
}

/// Opens a V4L2 camera (any `--camera` that names no other backend).
#[cfg(all(target_os = "linux", feature = "v4l2"))]
async fn open_v4l2(
    spec: &str,
    settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    let mut options = rig::v4l2::V4l2Options::default();
    options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
    options.gain = settings.gain.unwrap_or(options.gain);
    Ok(Arc::new(
        rig::v4l2::V4l2Camera::open(spec, options)
            .await
            .with_context(|| format!("cannot use camera {spec}"))?,
    ))
}

/// Without the V4L2 backend, a camera that names no other backend cannot be opened.
#[cfg(not(all(target_os = "linux", feature = "v4l2")))]
async fn open_v4l2(
    spec: &str,
    _settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    bail!(
        "camera {spec}: this build has no V4L2 backend (Linux, cargo feature `v4l2`); name a camera as aravis:ID or nokhwa:INDEX"
    )
}

/// The simulated calibration target called `name`, placed for `rig`.
pub fn sim_target(name: &str, rig: &sim::scene::RigGeometry) -> Result<CalibrationTarget> {
    Ok(match name {
        "board" => CalibrationTarget::board_on_turntable(rig),
        "chrome-sphere" => CalibrationTarget::chrome_sphere_on_turntable(rig),
        "matte-sphere" => CalibrationTarget::matte_sphere(rig),
        _ => bail!(
            "unknown calibration target {name:?}; choose one of {}",
            SIM_TARGETS.join(", ")
        ),
    })
}

/// The simulated rig's configuration for `simulation`, frames of `(width, height)`.
pub fn simulated_rig_config(
    simulation: &SimulationSettings,
    (width, height): (u32, u32),
) -> Result<SimulatedRigConfig> {
    let material = Material::preset(&simulation.material).with_context(|| {
        format!(
            "unknown material {:?}; choose one of {}",
            simulation.material,
            Material::PRESETS.join(", ")
        )
    })?;
    let object = if simulation.mesh == "demo" {
        ObjectSource::Demo
    } else {
        let path = PathBuf::from(&simulation.mesh);
        if !path.exists() {
            bail!("mesh file {} does not exist", path.display());
        }
        ObjectSource::Mesh(path)
    };
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            object,
            material,
            lights: simulation.leds as usize,
            width,
            height,
            ambient: simulation.ambient.unwrap_or(0.0),
            ..SyntheticScanConfig::default()
        },
        ..SimulatedRigConfig::default()
    };
    config.camera.led_drift = simulation
        .led_drift
        .map(|[start, end, frames]| sim::LedDrift { start, end, frames });
    if simulation.fast {
        let firmware = &mut config.controller.controller;
        firmware.max_speed_steps_per_s = 400_000;
        firmware.accel_steps_per_s2 = 4_000_000;
        config.camera = CameraBehaviour {
            frame_interval: None,
            ..config.camera
        };
    }
    if let Some(fps) = simulation.camera_fps {
        if !(fps > 0.0 && fps <= 10_000.0) {
            bail!("--camera-fps {fps} is not a frame rate between 0 and 10000");
        }
        config.camera.frame_interval = Some(Duration::from_secs_f64(1.0 / fps));
    }
    Ok(config)
}

/// The calibration a new scan on `camera` carries (from `path`): refused when the camera is
/// focused elsewhere than the intrinsics were calibrated at. Where the file records no focus
/// and the camera reports one, the scan's copy records it beside the intrinsics, so a resume
/// at another focus is refused.
pub fn calibration_for_camera(
    mut calibration: calibration::file::CalibrationFile,
    path: &Path,
    camera: &dyn rig::Camera,
) -> Result<calibration::file::CalibrationFile> {
    let focus = camera.identity().and_then(|identity| identity.focus);
    calibration.check_focus(path, &camera.describe(), focus)?;
    if calibration.camera.focus.is_none()
        && let Some(focus) = focus
    {
        eprintln!(
            "note: {} records no focus for its intrinsics; the scan records the camera's ({focus}) \
             (rig calibrate intrinsics --focus {focus} records it in the file)",
            path.display()
        );
        calibration.camera.focus = Some(focus);
    }
    Ok(calibration)
}

/// Refuses to resume the scan in `dir` on `camera` when the camera is focused elsewhere than
/// the intrinsics of the scan's own `calibration.toml` were calibrated at.
pub fn check_resume_focus(dir: &Path, camera: &dyn rig::Camera) -> Result<()> {
    let path = dir.join(reconstruction::scan::CALIBRATION);
    let calibration = calibration::file::CalibrationFile::load(&path)?;
    let focus = camera.identity().and_then(|identity| identity.focus);
    calibration.check_focus(&path, &camera.describe(), focus)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{ScanManifest, ScanWriter, rfc3339};
    use calibration::file::{CalibrationFile, CameraCalibration, FORMAT_VERSION};
    use rig::HardwareError;
    use rig::camera::{CameraIdentity, Frame};
    use rig::sequencer::ScanPlan;
    use std::future::Future;
    use std::pin::Pin;
    use std::time::SystemTime;

    type Answer<'a, T> = Pin<Box<dyn Future<Output = Result<T, HardwareError>> + Send + 'a>>;

    /// A V4L2-like camera behind the trait whose identity reports a focus; it is never asked
    /// for a frame here. (Written out by hand: this crate does not depend on async-trait.)
    struct FocusedCamera(Option<i64>);

    impl rig::Camera for FocusedCamera {
        fn describe(&self) -> String {
            "stand-in /dev/video-test".into()
        }
        fn resolution(&self) -> (u32, u32) {
            (4, 3)
        }
        fn set_exposure_us<'life0, 'async_trait>(
            &'life0 self,
            exposure_us: u32,
        ) -> Answer<'async_trait, u32>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move { Ok(exposure_us) })
        }
        fn set_gain<'life0, 'async_trait>(&'life0 self, gain: f32) -> Answer<'async_trait, f32>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move { Ok(gain) })
        }
        fn capture<'life0, 'async_trait>(&'life0 self) -> Answer<'async_trait, Frame>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move {
                Err(HardwareError::Unsupported {
                    device: "stand-in".into(),
                    capability: "frames",
                })
            })
        }
        fn identity(&self) -> Option<CameraIdentity> {
            Some(CameraIdentity {
                backend: "v4l2".into(),
                vendor: "Test".into(),
                model: "Focus".into(),
                serial: "usb-1".into(),
                focus: self.0,
            })
        }
    }

    fn intrinsics_at(focus: Option<i64>) -> CalibrationFile {
        CalibrationFile {
            format_version: FORMAT_VERSION,
            software: "test".into(),
            created: rfc3339(SystemTime::now()),
            source: "test".into(),
            units: "mm".into(),
            camera: CameraCalibration {
                model: calibration::CameraModel::pinhole(4, 3, 1.0),
                rms_px: Some(0.1),
                focus,
            },
            turntable: None,
            lights: None,
            radiometry: None,
            history: Vec::new(),
        }
    }

    #[test]
    fn a_scan_at_another_focus_than_the_intrinsics_is_refused_naming_both() {
        let path = Path::new("lab/calibration.toml");
        let err = calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(Some(80)))
            .unwrap_err();
        let message = format!("{err:#}");
        assert!(
            message.contains("calibrated at focus 120")
                && message.contains("at focus 80")
                && message.contains("lab/calibration.toml")
                && message.contains("/dev/video-test"),
            "{message}"
        );
        let same =
            calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(Some(120)));
        assert_eq!(same.unwrap().camera.focus, Some(120));
        // A lens without a focus control reports none: nothing to compare.
        calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(None)).unwrap();
    }

    #[test]
    fn a_scan_records_the_camera_focus_beside_unfocused_intrinsics_and_its_resume_checks_it() {
        let dir = std::env::temp_dir().join(format!("rig-scan-focus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = Path::new("lab/calibration.toml");
        let carried =
            calibration_for_camera(intrinsics_at(None), path, &FocusedCamera(Some(120))).unwrap();
        assert_eq!(carried.camera.focus, Some(120));
        let plan = ScanPlan {
            views: vec![0.0],
            lights: vec![0],
            level: 100,
            exposure: rig::sequencer::ExposurePlan::Fixed(1000),
            settle: Duration::ZERO,
            dark_frames: false,
            discard_frames: 0,
            retries: 0,
            hardware_trigger: false,
            hdr_brackets: Vec::new(),
            reference_led: None,
        };
        let manifest = ScanManifest::for_plan("focus", &plan, (4, 3), SystemTime::now());
        ScanWriter::create(&dir, manifest, &carried).unwrap();
        let written = CalibrationFile::load(&dir.join(reconstruction::scan::CALIBRATION)).unwrap();
        assert_eq!(
            written.camera.focus,
            Some(120),
            "the scan's copy records the focus"
        );

        check_resume_focus(&dir, &FocusedCamera(Some(120))).unwrap();
        let message = format!(
            "{:#}",
            check_resume_focus(&dir, &FocusedCamera(Some(95))).unwrap_err()
        );
        assert!(
            message.contains("calibrated at focus 120") && message.contains("at focus 95"),
            "{message}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
