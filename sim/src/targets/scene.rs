//! A calibration target on the simulated rig's turntable, rendered as a [`RadianceSource`] at
//! any table angle under any LED, with the rig's exact calibration as its ground truth.

use super::board::{BoardGeometry, BoardRenderOptions, ChessboardTarget, render_board};
use super::sphere::{LedDisc, SphereShader, SphereSurface, render_sphere_with};
use crate::camera::RadianceSource;
use crate::lights::LightRig;
use crate::scene::RigGeometry;
use crate::sensor::SensorModel;
use crate::synthetic::{SyntheticScanConfig, exact_calibration};
use calibration::CameraModel;
use calibration::file::CalibrationFile;
use nalgebra::{
    Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// Angle of a board standing on the turntable from the table plane, degrees: leaning back from
/// vertical so it faces a camera that looks down on the table.
const TURNTABLE_BOARD_INCLINATION_DEG: f64 = 70.0;

/// What sits on (or beside) the turntable in a calibration scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationTarget {
    /// A chessboard fixed to the table: `x_world = world_from_board · x_board`.
    BoardOnTurntable {
        /// The board.
        target: ChessboardTarget,
        /// Its pose on the table (world = turntable frame).
        world_from_board: Isometry3<f64>,
    },
    /// A chrome ball on the table, off the axis so turning the table moves it.
    ChromeSphereOnTurntable {
        /// Radius, mm.
        radius_mm: f64,
        /// Centre, world frame, mm.
        centre_world: Point3<f64>,
    },
    /// A matte ball on the table.
    MatteSphere {
        /// Radius, mm.
        radius_mm: f64,
        /// Albedo.
        albedo: f64,
        /// Centre, world frame, mm.
        centre_world: Point3<f64>,
    },
}

impl CalibrationTarget {
    /// [`ChessboardTarget::for_rig`] standing on the table at [`turntable_board_pose`].
    pub fn board_on_turntable(rig: &RigGeometry) -> Self {
        let target = ChessboardTarget::for_rig(rig);
        Self::BoardOnTurntable {
            target,
            world_from_board: turntable_board_pose(&target),
        }
    }

    /// A chrome ball of 30 % of the visible half-height, 75 % of it off the axis (toward world
    /// +X), at the height of the table centre: it stays in view at every table angle and mirrors
    /// every LED of a dome within 45° of the view axis, and turning the table moves it over a
    /// circle wide enough (1.5 half-heights) to triangulate near LEDs.
    pub fn chrome_sphere_on_turntable(rig: &RigGeometry) -> Self {
        let half_height = visible_half_height_mm(rig);
        Self::ChromeSphereOnTurntable {
            radius_mm: 0.3 * half_height,
            centre_world: Point3::new(0.75 * half_height, 0.0, 0.0),
        }
    }

    /// A matte white ball on the axis at the table centre, 60 % of the visible half-height.
    pub fn matte_sphere(rig: &RigGeometry) -> Self {
        Self::MatteSphere {
            radius_mm: 0.6 * visible_half_height_mm(rig),
            albedo: 0.8,
            centre_world: Point3::origin(),
        }
    }

    fn describe(&self) -> String {
        match self {
            Self::BoardOnTurntable { target, .. } => format!(
                "{}×{} chessboard of {:.2} mm squares on the turntable",
                target.columns, target.rows, target.square_mm
            ),
            Self::ChromeSphereOnTurntable { radius_mm, .. } => {
                format!("chrome sphere of radius {radius_mm:.1} mm on the turntable")
            }
            Self::MatteSphere { radius_mm, .. } => {
                format!("matte sphere of radius {radius_mm:.1} mm on the turntable")
            }
        }
    }
}

/// Pose on the turntable (`world_from_board`) of a board standing on the table: centred on the
/// axis at the table centre, facing the camera at table angle 0 with its +x to the image right,
/// leaning back to stand 70° from the table plane so it faces a camera that looks down on the
/// table. It stays detectable over ±60° of table angle.
pub fn turntable_board_pose(target: &ChessboardTarget) -> Isometry3<f64> {
    let inclination = TURNTABLE_BOARD_INCLINATION_DEG.to_radians();
    // The camera at table angle 0 sits on the world −Z side looking toward +Z, so image right
    // is world −X. Up the board's face is up and away from the camera.
    let board_x = -Vector3::x();
    let up_the_face = Vector3::new(0.0, inclination.sin(), inclination.cos());
    let board_y = -up_the_face;
    let board_z = board_x.cross(&board_y);
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        Matrix3::from_columns(&[board_x, board_y, board_z]),
    ));
    // Board centre on the world origin.
    let translation = -(rotation * target.centre().coords);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// How a calibration scene is rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneRendering {
    /// Sub-samples per pixel along each axis for the board.
    pub board_supersampling: u32,
    /// Sub-samples per pixel along each axis for spheres (highlights need 8).
    pub sphere_supersampling: u32,
    /// Radius of each LED's emitting disc (what a chrome sphere mirrors), mm.
    pub led_radius_mm: f64,
    /// Share of light a chrome sphere reflects.
    pub chrome_reflectance: f64,
    /// Radiance of the surround a chrome sphere reflects (present whatever the LEDs do).
    pub chrome_environment: f64,
    /// Radiance of the backdrop beyond a board (present whatever the LEDs do).
    pub background: f64,
    /// Room light on the target, irradiance (present whatever the LEDs do); 0 for a dark room.
    pub ambient_irradiance: f64,
    /// Standard deviation of the lens's point-spread function on sphere renders, px: a real
    /// lens spreads a LED's mirror image over a few pixels, which is what lets a highlight be
    /// located to a small fraction of a pixel.
    pub sphere_psf_sigma_px: f64,
}

impl Default for SceneRendering {
    /// 4×4 boards, 8×8 spheres, 4 mm LED discs, polished steel in a dim room, a dark backdrop,
    /// no room light, and a lens PSF of 0.8 px on spheres.
    fn default() -> Self {
        Self {
            board_supersampling: 4,
            sphere_supersampling: 8,
            led_radius_mm: 4.0,
            chrome_reflectance: 0.6,
            chrome_environment: 0.2,
            background: 0.02,
            ambient_irradiance: 0.0,
            sphere_psf_sigma_px: 0.8,
        }
    }
}

/// A calibration target on the simulated rig: the same camera, turntable and LEDs as an object
/// scan, so its ground truth is that scan's calibration. As a [`RadianceSource`] it renders what
/// the camera sees at any table angle under any LED.
#[derive(Debug, Clone)]
pub struct CalibrationScene {
    /// Camera and turntable geometry.
    pub rig: RigGeometry,
    /// The LEDs.
    pub lights: LightRig,
    /// The sensor.
    pub sensor: SensorModel,
    /// What is on the table.
    pub target: CalibrationTarget,
    /// Render settings.
    pub rendering: SceneRendering,
}

impl CalibrationScene {
    /// `target` on the rig of `config` (camera, turntable, LEDs and sensor exactly as
    /// `SyntheticScan::new(config)` builds them), rendered with default settings.
    pub fn from_config(config: &SyntheticScanConfig, target: CalibrationTarget) -> Self {
        Self {
            rig: config.rig_geometry(),
            lights: config.light_rig(),
            sensor: config.sensor,
            target,
            rendering: SceneRendering::default(),
        }
    }

    /// The exact calibration of the rig this scene is rendered on (the same file
    /// `SyntheticScan::calibration` writes for the same configuration, but for its `source`).
    pub fn ground_truth(&self, created: &str) -> CalibrationFile {
        exact_calibration(&self.rig, &self.lights, &self.target.describe(), created)
    }

    /// `x_cam = camera_from_board · x_board` at table angle `angle_rad`, for a board scene.
    pub fn camera_from_board(&self, angle_rad: f64) -> Option<Isometry3<f64>> {
        match self.target {
            CalibrationTarget::BoardOnTurntable {
                world_from_board, ..
            } => Some(self.rig.camera_from_world(angle_rad) * world_from_board),
            _ => None,
        }
    }

    /// A sphere's centre in the camera frame at table angle `angle_rad`, for a sphere scene.
    pub fn sphere_centre_in_camera(&self, angle_rad: f64) -> Option<Point3<f64>> {
        match self.target {
            CalibrationTarget::ChromeSphereOnTurntable { centre_world, .. }
            | CalibrationTarget::MatteSphere { centre_world, .. } => {
                Some(self.rig.camera_from_world(angle_rad) * centre_world)
            }
            CalibrationTarget::BoardOnTurntable { .. } => None,
        }
    }

    /// The board options that reproduce part of this scene: supersampling, no blur or occluder,
    /// and the given backdrop.
    fn board_options(&self, background: f64) -> BoardRenderOptions {
        BoardRenderOptions {
            supersampling: self.rendering.board_supersampling,
            blur_sigma_px: 0.0,
            illumination_gradient: 1.0,
            occluder: None,
            background,
            irradiance: 0.0,
        }
    }

    /// The sphere shader of a sphere scene at `angle_rad`: LED `led` alone (without the surround
    /// it hides), or with `led` `None`, the parts present whatever the LEDs do.
    fn sphere_shader(&self, angle_rad: f64, led: Option<usize>) -> Option<SphereShader<'_>> {
        let centre = self.sphere_centre_in_camera(angle_rad)?;
        let (radius, surface) = match self.target {
            CalibrationTarget::ChromeSphereOnTurntable { radius_mm, .. } => (
                radius_mm,
                SphereSurface::Chrome {
                    reflectance: self.rendering.chrome_reflectance,
                    environment: self.rendering.chrome_environment,
                },
            ),
            CalibrationTarget::MatteSphere {
                radius_mm, albedo, ..
            } => (radius_mm, SphereSurface::Matte { albedo }),
            CalibrationTarget::BoardOnTurntable { .. } => return None,
        };
        Some(SphereShader {
            centre,
            radius,
            surface,
            lights: &self.lights,
            led,
            emitter: led.map(|led| LedDisc::new(&self.lights, led, self.rendering.led_radius_mm)),
            include_environment: led.is_none(),
            ambient_irradiance: if led.is_none() {
                self.rendering.ambient_irradiance
            } else {
                0.0
            },
        })
    }
}

impl RadianceSource for CalibrationScene {
    fn camera(&self) -> &CameraModel {
        &self.rig.camera
    }

    fn sensor(&self) -> &SensorModel {
        &self.sensor
    }

    fn led_count(&self) -> usize {
        self.lights.leds.len()
    }

    fn radiance(&self, angle_rad: f64, led: usize) -> Vec<f32> {
        match self.target {
            CalibrationTarget::BoardOnTurntable { target, .. } => {
                let pose = self.rig.camera_from_world(angle_rad) * turntable_pose_of(&self.target);
                let board = BoardGeometry::new(&target, &pose);
                // The printed face's normal, toward the camera.
                let face = -board.normal;
                let lights = &self.lights;
                let illumination = move |_: &Point2<f64>, p: &Point3<f64>| {
                    let incident = lights.incident(led, p);
                    incident.irradiance * face.dot(&incident.direction).max(0.0)
                };
                render_board(
                    &self.rig.camera,
                    &board,
                    &self.board_options(0.0),
                    &illumination,
                )
            }
            _ => match self.sphere_shader(angle_rad, Some(led)) {
                Some(shader) => render_sphere_with(
                    &self.rig.camera,
                    &shader,
                    self.rendering.sphere_supersampling,
                    self.rendering.sphere_psf_sigma_px,
                ),
                None => unreachable!("every target other than the board is a sphere"),
            },
        }
    }

    fn ambient(&self, angle_rad: f64) -> Option<Vec<f32>> {
        let rendering = &self.rendering;
        match self.target {
            CalibrationTarget::BoardOnTurntable { target, .. } => {
                if rendering.ambient_irradiance <= 0.0 && rendering.background <= 0.0 {
                    return None;
                }
                let pose = self.rig.camera_from_world(angle_rad) * turntable_pose_of(&self.target);
                let board = BoardGeometry::new(&target, &pose);
                let ambient = rendering.ambient_irradiance;
                let illumination = move |_: &Point2<f64>, _: &Point3<f64>| ambient;
                Some(render_board(
                    &self.rig.camera,
                    &board,
                    &self.board_options(rendering.background),
                    &illumination,
                ))
            }
            CalibrationTarget::ChromeSphereOnTurntable { .. }
                if rendering.chrome_environment <= 0.0 =>
            {
                None
            }
            CalibrationTarget::MatteSphere { .. } if rendering.ambient_irradiance <= 0.0 => None,
            _ => self.sphere_shader(angle_rad, None).map(|shader| {
                render_sphere_with(
                    &self.rig.camera,
                    &shader,
                    rendering.sphere_supersampling,
                    rendering.sphere_psf_sigma_px,
                )
            }),
        }
    }

    fn describe(&self) -> String {
        format!("calibration scene: {}", self.target.describe())
    }
}

/// `world_from_board` of a board target (identity for the others, which never ask).
fn turntable_pose_of(target: &CalibrationTarget) -> Isometry3<f64> {
    match target {
        CalibrationTarget::BoardOnTurntable {
            world_from_board, ..
        } => *world_from_board,
        _ => Isometry3::identity(),
    }
}

/// Half the height the camera sees at the turntable centre, mm.
pub(super) fn visible_half_height_mm(rig: &RigGeometry) -> f64 {
    let distance = rig.object_centre_in_camera().coords.norm();
    rig.camera.height as f64 / 2.0 / rig.camera.intrinsics.fy * distance
}
