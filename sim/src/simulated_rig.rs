//! The whole simulated rig behind the same traits as the hardware: the controller firmware on
//! a pseudo-terminal driven by the real serial driver (turntable and lights), and a virtual
//! camera that renders what that firmware's state shows. The scan pipeline runs on it exactly
//! the code path it runs on a real rig; so do the calibration procedures, with the camera
//! showing a calibration target instead of the object ([`SimulatedRig::with_source`]).

use crate::camera::{CameraBehaviour, RadianceSource, SyntheticScanSource, VirtualCamera};
use crate::controller::{SimController, SimControllerConfig, SimError};
use crate::synthetic::{SyntheticScan, SyntheticScanConfig};
use async_trait::async_trait;
use formats::mesh::MeshError;
use rig::{ControllerError, ControllerOptions, Rig, SerialController};
use std::sync::Arc;

/// Everything a simulated rig is made of.
#[derive(Debug, Clone, Default)]
pub struct SimulatedRigConfig {
    /// Object, material, lights, sensor (the LED count also sets the controller's).
    pub scene: SyntheticScanConfig,
    /// Controller firmware settings and line faults (its LED count is taken from `scene`).
    pub controller: SimControllerConfig,
    /// Camera frame rate, pipeline latency and faults.
    pub camera: CameraBehaviour,
    /// Serial driver tunables.
    pub driver: ControllerOptions,
}

/// Why a simulated rig could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum SimulatedRigError {
    /// The pseudo-terminal or link failed.
    #[error(transparent)]
    Controller(#[from] SimError),
    /// The object could not be loaded.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// The driver could not talk to the simulated firmware.
    #[error(transparent)]
    Driver(#[from] ControllerError),
    /// The camera's scene and the rig disagree about the LEDs.
    #[error(
        "the simulated camera's scene ({source_name}) has {source_leds} LEDs but the rig's scene configuration has {scene_leds}"
    )]
    LedCount {
        /// What the camera shows.
        source_name: String,
        /// Its LEDs.
        source_leds: usize,
        /// The LEDs of `SimulatedRigConfig::scene`.
        scene_leds: usize,
    },
}

/// A running simulated rig: the [`Rig`] the sequencer uses plus handles to its insides for
/// tests and fault injection. Dropping it stops the simulated firmware.
pub struct SimulatedRig {
    /// Turntable, lights and camera behind their traits.
    pub rig: Rig,
    /// The driver, for link statistics. (Fields drop in order: the driver closes its port
    /// before the firmware goes away, so shutting down reports no lost link.)
    pub driver: SerialController,
    /// The object scan of this rig, with its exact calibration and ground truth (what the
    /// camera shows unless the rig was built [`with_source`](SimulatedRig::with_source)).
    pub scene: Arc<SyntheticScan>,
    /// What the camera shows.
    pub source: Arc<dyn RadianceSource>,
    /// The firmware, for fault injection and its execution log.
    pub controller: Arc<SimController>,
    /// The camera itself (also `rig.camera`), for fault injection during exposures.
    pub camera: Arc<VirtualCamera>,
}

/// `Rig::simulated(config)`: builds the simulated rig (import this trait to call it).
#[async_trait]
pub trait SimulateRig {
    /// Starts the simulated firmware, connects the real driver to it and sets up the camera.
    async fn simulated(config: SimulatedRigConfig) -> Result<SimulatedRig, SimulatedRigError>;
}

#[async_trait]
impl SimulateRig for Rig {
    async fn simulated(config: SimulatedRigConfig) -> Result<SimulatedRig, SimulatedRigError> {
        SimulatedRig::assemble(config, None).await
    }
}

impl SimulatedRig {
    /// The simulated rig of `config` with the camera showing `source` (a calibration target,
    /// say) instead of the object; `scene` is still the object scan of `config`, so its
    /// calibration is the ground truth of a source built from the same configuration.
    pub async fn with_source(
        config: SimulatedRigConfig,
        source: Arc<dyn RadianceSource>,
    ) -> Result<SimulatedRig, SimulatedRigError> {
        Self::assemble(config, Some(source)).await
    }

    async fn assemble(
        config: SimulatedRigConfig,
        source: Option<Arc<dyn RadianceSource>>,
    ) -> Result<SimulatedRig, SimulatedRigError> {
        let scene_config = config.scene.clone();
        let scene = Arc::new(
            tokio::task::spawn_blocking(move || SyntheticScan::new(&scene_config))
                .await
                .map_err(|e| SimError::Link {
                    path: "simulated scene".into(),
                    source: std::io::Error::other(e.to_string()),
                })??,
        );
        let source = match source {
            Some(source) => {
                if source.led_count() != scene.lights.leds.len() {
                    return Err(SimulatedRigError::LedCount {
                        source_name: source.describe(),
                        source_leds: source.led_count(),
                        scene_leds: scene.lights.leds.len(),
                    });
                }
                source
            }
            None => Arc::new(SyntheticScanSource::new(Arc::clone(&scene))),
        };
        let mut controller_config = config.controller;
        controller_config.controller.led_count = source.led_count() as u16;
        let controller = Arc::new(SimController::start(controller_config)?);
        let port = controller
            .path()
            .to_string_lossy()
            .parse()
            .unwrap_or_else(|never| match never {});
        let driver = SerialController::connect(port, config.driver).await?;
        let camera = Arc::new(VirtualCamera::with_source(
            Arc::clone(&source),
            controller.clone(),
            config.camera,
        ));
        let shared = Arc::new(driver.clone());
        let rig = Rig {
            turntable: shared.clone(),
            lights: shared,
            camera: camera.clone(),
        };
        Ok(SimulatedRig {
            rig,
            camera,
            controller,
            driver,
            scene,
            source,
        })
    }
}
