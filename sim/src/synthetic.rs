//! A synthetic scan: an object on the simulated rig, rendered view by view and light by light
//! with exact ground truth. This is what `rig sim render` writes, what the virtual camera shows,
//! and what reconstruction accuracy is measured against.

use crate::demo::demo_object;
use crate::lights::{LightModel, LightRig};
use crate::material::Material;
use crate::render::{Scene, ShadeOptions, ViewTrace, shade, trace_view};
use crate::scene::RigGeometry;
use crate::sensor::SensorModel;
use calibration::file::{
    CalibratedLight, CalibrationFile, CameraCalibration, FORMAT_VERSION, LightCalibration,
    LightKind, TurntableAxis,
};
use formats::mesh::{MeshError, TriangleMesh};
use nalgebra::Point3;
use std::f64::consts::TAU;
use std::path::PathBuf;

/// Which object to scan.
#[derive(Debug, Clone, PartialEq)]
pub enum ObjectSource {
    /// The procedural demo object.
    Demo,
    /// A mesh file (OBJ or PLY), normalised into the working volume.
    Mesh(PathBuf),
}

/// Everything a synthetic scan is made from.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScanConfig {
    /// The object.
    pub object: ObjectSource,
    /// Its surface.
    pub material: Material,
    /// Turntable views, evenly spaced over a revolution.
    pub views: usize,
    /// LEDs.
    pub lights: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The object is scaled to this bounding radius, mm.
    pub object_radius_mm: f64,
    /// Camera to turntable centre, mm.
    pub camera_distance_mm: f64,
    /// Camera elevation above the table plane, degrees.
    pub elevation_deg: f64,
    /// LEDs' distance from the object centre, mm.
    pub led_distance_mm: f64,
    /// Widest LED ring, degrees from the viewing axis.
    pub led_max_polar_deg: f64,
    /// Distant or near lights.
    pub light_model: LightModel,
    /// The sensor.
    pub sensor: SensorModel,
    /// Shadows and inter-reflection.
    pub shading: ShadeOptions,
    /// Room light (fault injection): radiance, photometric-stereo units, on every pixel
    /// whatever the LEDs do, so the dark frames show it; 0: a dark room.
    pub ambient: f32,
}

impl Default for SyntheticScanConfig {
    /// The demo object, diffuse, 20 views × 96 LEDs at DiLiGenT's 612×512, near lights.
    fn default() -> Self {
        Self {
            object: ObjectSource::Demo,
            material: Material::Lambertian {
                albedo: crate::material::Albedo::Constant(0.7),
            },
            views: 20,
            lights: 96,
            width: 612,
            height: 512,
            object_radius_mm: 40.0,
            camera_distance_mm: 500.0,
            elevation_deg: 15.0,
            led_distance_mm: 450.0,
            led_max_polar_deg: 45.0,
            light_model: LightModel::Near {
                profile_exponent: 1.0,
            },
            sensor: SensorModel::default(),
            shading: ShadeOptions::default(),
            ambient: 0.0,
        }
    }
}

impl SyntheticScanConfig {
    /// The camera and its placement this configuration describes (the object fills 80 % of
    /// the image height). Calibration scenes use it too, so they share the scan's ground truth.
    pub fn rig_geometry(&self) -> RigGeometry {
        RigGeometry::framing(
            self.width,
            self.height,
            self.object_radius_mm,
            self.camera_distance_mm,
            self.elevation_deg,
            0.8,
        )
    }

    /// The LED dome this configuration describes, with its light model.
    pub fn light_rig(&self) -> LightRig {
        LightRig::dome(
            self.lights,
            self.camera_distance_mm,
            self.led_distance_mm,
            self.led_max_polar_deg,
        )
        .with_model(self.light_model)
    }
}

/// A scan ready to render.
pub struct SyntheticScan {
    /// The object and its material, world frame.
    pub scene: Scene,
    /// Camera and turntable geometry.
    pub rig: RigGeometry,
    /// The LEDs.
    pub lights: LightRig,
    /// The sensor.
    pub sensor: SensorModel,
    /// Number of views.
    pub views: usize,
    /// Shading switches.
    pub shading: ShadeOptions,
    /// Room light on every pixel whatever the LEDs do (what the virtual camera adds).
    pub ambient: f32,
    /// Where the configuration came from, for the calibration file.
    source: String,
}

impl SyntheticScan {
    /// Loads (or builds) the object, normalises it into the working volume and sets up the rig.
    pub fn new(config: &SyntheticScanConfig) -> Result<Self, MeshError> {
        let (mesh, source) = match &config.object {
            ObjectSource::Demo => (
                demo_object(config.object_radius_mm),
                "demo object".to_string(),
            ),
            ObjectSource::Mesh(path) => {
                let mut mesh = TriangleMesh::load(path)?;
                mesh.remove_degenerate();
                (
                    mesh.normalised(&Point3::origin(), config.object_radius_mm),
                    path.display().to_string(),
                )
            }
        };
        let rig = config.rig_geometry();
        let lights = config.light_rig();
        Ok(Self {
            scene: Scene::new(mesh, config.material.clone()),
            rig,
            lights,
            sensor: config.sensor,
            views: config.views.max(1),
            shading: config.shading,
            ambient: config.ambient.max(0.0),
            source,
        })
    }

    /// Turntable angle of view `view`, radians.
    pub fn view_angle(&self, view: usize) -> f64 {
        TAU * view as f64 / self.views as f64
    }

    /// Primary rays of view `view`.
    pub fn trace(&self, view: usize) -> ViewTrace {
        trace_view(&self.scene, &self.rig, self.view_angle(view))
    }

    /// Noise-free radiance of a traced view under LED `led`.
    pub fn radiance(&self, trace: &ViewTrace, led: usize) -> Vec<f32> {
        shade(&self.scene, &self.lights, trace, led, self.shading)
    }

    /// A captured frame of a traced view under LED `led`; `frame_index` seeds its noise.
    pub fn frame(&self, trace: &ViewTrace, led: usize, frame_index: u64) -> Vec<u16> {
        self.sensor.expose_image(
            &self.radiance(trace, led),
            self.rig.camera.width,
            frame_index,
        )
    }

    /// A dark frame (all LEDs off).
    pub fn dark_frame(&self, frame_index: u64) -> Vec<u16> {
        self.sensor.dark_frame(
            (self.rig.camera.width * self.rig.camera.height) as usize,
            frame_index,
        )
    }

    /// The exact calibration of this simulated rig; for a linear sensor it includes the
    /// camera's response (linear, with the sensor's black level), so the dark frames' ambient
    /// light can be told from black.
    pub fn calibration(&self, created: &str) -> CalibrationFile {
        let mut file = exact_calibration(&self.rig, &self.lights, &self.source, created);
        if self.sensor.response.is_linear() {
            file.radiometry = Some(calibration::radiometry::RadiometricCalibration {
                response: Some(calibration::radiometry::ResponseCalibration::linear(
                    self.sensor.black_level / 65535.0,
                )),
                ..Default::default()
            });
        }
        file
    }

    /// The object as rendered, world frame, mm.
    pub fn mesh(&self) -> &TriangleMesh {
        self.scene.mesh()
    }
}

/// The exact calibration of a simulated rig: its camera, turntable axis and LEDs as rendered;
/// `source` says what was rendered (it goes into the file's `source`).
pub fn exact_calibration(
    rig: &RigGeometry,
    lights: &LightRig,
    source: &str,
    created: &str,
) -> CalibrationFile {
    let near = matches!(lights.model, LightModel::Near { .. });
    let calibrated = (0..lights.leds.len())
        .map(|i| {
            let led = &lights.leds[i];
            CalibratedLight {
                direction: lights.direction(i).into_inner(),
                position_mm: near.then_some(led.position),
                axis: near.then_some(led.axis),
                intensity: led.intensity,
                intensity_rgb: None,
            }
        })
        .collect();
    CalibrationFile {
        format_version: FORMAT_VERSION,
        software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
        created: created.to_string(),
        source: format!("simulator ground truth ({})", source),
        units: "mm".into(),
        camera: CameraCalibration {
            model: rig.camera,
            rms_px: Some(0.0),
            focus: None,
        },
        turntable: Some(TurntableAxis::from_camera_from_lab(&rig.camera_from_lab)),
        lights: Some(LightCalibration {
            kind: if near {
                LightKind::Near
            } else {
                LightKind::Distant
            },
            profile_exponent: match lights.model {
                LightModel::Near { profile_exponent } => Some(profile_exponent),
                LightModel::Distant => None,
            },
            direction_error_deg: Some(0.0),
            lights: calibrated,
        }),
        radiometry: None,
        history: Vec::new(),
    }
}
