//! `calibration.toml`: the versioned calibration file every scan carries a copy of.
//!
//! It records the camera (intrinsics, distortion), the turntable axis (so every turntable angle
//! gives the view pose), and the lights (distant directions or near positions, intensities),
//! with the units, the date, quality figures where a procedure measured them, and the software
//! that wrote it. All geometry is in the camera frame (OpenCV: x right, y down, z forward),
//! millimetres and radians.

use crate::camera::CameraModel;
use crate::radiometry::RadiometricCalibration;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The format version this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Why a calibration file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// Reading or writing failed.
    #[error("cannot {action} calibration file {path}: {source}")]
    Io {
        /// "read" or "write".
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The text is not a valid calibration file.
    #[error("calibration file {path} is invalid: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, with line and column where TOML gives them.
        message: String,
    },
    /// A section the caller needs has not been calibrated yet.
    #[error("calibration file {path} has no [{section}] section yet; run `{command}` to add it")]
    Incomplete {
        /// The file.
        path: PathBuf,
        /// The missing section.
        section: &'static str,
        /// The command that calibrates it.
        command: &'static str,
    },
    /// The camera is focused elsewhere than the intrinsics were calibrated at.
    #[error(
        "camera {camera} is at focus {now}, but the intrinsics in {path} were calibrated at focus {calibrated}; set the focus back to {calibrated} or recalibrate the intrinsics (rig calibrate intrinsics --focus {now})"
    )]
    FocusChanged {
        /// The file.
        path: PathBuf,
        /// The camera, as the user named it.
        camera: String,
        /// The focus the intrinsics hold for.
        calibrated: i64,
        /// The camera's focus now.
        now: i64,
    },
    /// Written by a newer version of this software.
    #[error(
        "calibration file {path} has format version {found}; this software reads version {FORMAT_VERSION}"
    )]
    Version {
        /// The file.
        path: PathBuf,
        /// Its version.
        found: u32,
    },
}

/// The turntable's rotation axis in the camera frame, which fixes the world (turntable) frame:
/// origin on the axis at the object's nominal centre, +Y along the axis (up), +X at table angle 0
/// along `zero_direction`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TurntableAxis {
    /// Unit direction of the axis (world +Y), camera frame.
    pub axis: Vector3<f64>,
    /// World origin in the camera frame, mm.
    pub origin: Point3<f64>,
    /// World +X at table angle 0, camera frame (unit, orthogonal to `axis`).
    pub zero_direction: Vector3<f64>,
    /// Added to the controller's angle to get the world angle θ (index mark vs. world X), rad.
    #[serde(default)]
    pub angle_offset_rad: f64,
    /// RMS residual of the axis fit, degrees, where a calibration measured it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms_deg: Option<f64>,
}

impl TurntableAxis {
    /// The axis that corresponds to a camera pose at table angle 0 (`x_cam = camera_from_lab · x`).
    pub fn from_camera_from_lab(camera_from_lab: &Isometry3<f64>) -> Self {
        let rotation = camera_from_lab.rotation;
        Self {
            axis: rotation * Vector3::y(),
            origin: Point3::from(camera_from_lab.translation.vector),
            zero_direction: rotation * Vector3::x(),
            angle_offset_rad: 0.0,
            rms_deg: None,
        }
    }

    /// Camera pose at table angle 0.
    pub fn camera_from_lab(&self) -> Isometry3<f64> {
        let y = self.axis.normalize();
        let x = (self.zero_direction - y * y.dot(&self.zero_direction)).normalize();
        let z = x.cross(&y);
        let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Isometry3::from_parts(
            Translation3::from(self.origin.coords),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// View pose for the controller's turntable angle: `x_cam = camera_from_world · x_world`.
    /// Positive angles turn counter-clockwise seen from above (right-handed about +Y).
    pub fn camera_from_world(&self, table_angle_rad: f64) -> Isometry3<f64> {
        let theta = table_angle_rad + self.angle_offset_rad;
        let table = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), theta);
        self.camera_from_lab() * Isometry3::from_parts(Translation3::identity(), table)
    }
}

/// How the lights were calibrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LightKind {
    /// Directions only: each light is far compared with the object.
    Distant,
    /// Positions: directions and falloff vary over the object.
    Near,
}

/// One calibrated light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibratedLight {
    /// Unit direction from the object's nominal centre toward the light, camera frame.
    pub direction: Vector3<f64>,
    /// Position, camera frame, mm (near lights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_mm: Option<Point3<f64>>,
    /// Principal emission direction (near lights).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<Vector3<f64>>,
    /// Relative intensity at the object's nominal centre (of a colour camera: the mean over
    /// its channels).
    pub intensity: f64,
    /// Relative intensity per colour channel (red, green, blue), where it was measured with a
    /// colour camera or imported (DiLiGenT's `light_intensities.txt`): each channel of a colour
    /// frame is divided by its own, as DiLiGenT prescribes. `None`: `intensity` for every
    /// channel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intensity_rgb: Option<[f64; 3]>,
}

impl CalibratedLight {
    /// The intensity each colour channel (red, green, blue) is divided by.
    pub fn channel_intensities(&self) -> [f64; 3] {
        self.intensity_rgb.unwrap_or([self.intensity; 3])
    }
}

/// The light array's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightCalibration {
    /// Distant or near.
    pub kind: LightKind,
    /// Emission profile exponent of near lights (intensity ∝ cos^exponent off axis).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile_exponent: Option<f64>,
    /// Median angular error of the directions, degrees, where measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction_error_deg: Option<f64>,
    /// One entry per LED, in controller order.
    pub lights: Vec<CalibratedLight>,
}

/// The camera's calibration with its quality figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    /// The model.
    #[serde(flatten)]
    pub model: CameraModel,
    /// RMS reprojection error, pixels, where measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms_px: Option<f64>,
    /// The lens focus the intrinsics hold for, as the camera backend reports it (V4L2's raw
    /// `focus_absolute`), where known: refocusing moves the focal length and the distortion,
    /// so a scan at another focus is refused ([`CalibrationFile::check_focus`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus: Option<i64>,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Program and version that wrote it.
    pub software: String,
    /// When it was made (RFC 3339).
    pub created: String,
    /// Where it came from: "simulator ground truth", "chessboard + chrome sphere", …
    pub source: String,
    /// Length unit of every value.
    pub units: String,
    /// The camera.
    pub camera: CameraCalibration,
    /// The turntable; absent until `rig calibrate turntable` has run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turntable: Option<TurntableAxis>,
    /// The lights; absent until `rig calibrate lights` has run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lights: Option<LightCalibration>,
    /// The radiometric calibration (camera response, flat-field, LED drift reference, ambient
    /// threshold); absent until `rig calibrate response` (or `flat-field`, `drift`) has run, and
    /// then frames are used as the linear, evenly sensitive, steady values they claim to be.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radiometry: Option<RadiometricCalibration>,
    /// How each section was made, newest last: a calibration is built up step by step
    /// (intrinsics, then turntable, then lights), so each step records itself here.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub history: Vec<SectionRecord>,
}

/// One calibration step that wrote a section of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SectionRecord {
    /// "camera", "turntable" or "lights".
    pub section: String,
    /// When (RFC 3339).
    pub created: String,
    /// Program and version.
    pub software: String,
    /// The procedure and its inputs, e.g. "chessboard 9x6 25 mm, 18 of 20 images".
    pub method: String,
    /// The quality figures it measured, e.g. "rms 0.08 px".
    pub quality: String,
}

impl CalibrationFile {
    /// Parses TOML text; `path` is for messages.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, CalibrationFileError> {
        #[derive(Deserialize)]
        struct VersionOnly {
            format_version: u32,
        }
        let invalid = |message: String| CalibrationFileError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let version: VersionOnly = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if version.format_version > FORMAT_VERSION {
            return Err(CalibrationFileError::Version {
                path: path.to_path_buf(),
                found: version.format_version,
            });
        }
        let file: CalibrationFile = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if file.units != "mm" {
            return Err(invalid(format!(
                "units are {:?}; only \"mm\" is supported",
                file.units
            )));
        }
        file.validate().map_err(invalid)?;
        Ok(file)
    }

    /// Checks what the format cannot: every number finite, sizes and focal lengths positive,
    /// directions not zero, intensities positive, counts bounded and consistent with each other
    /// and with the camera's image size. Every read ([`from_toml`](Self::from_toml)) runs it,
    /// so an edited or damaged file fails as one error, `field = value: why`, wherever it is
    /// read, never later as a NaN pose, a panic or a huge allocation.
    pub fn validate(&self) -> Result<(), String> {
        let model = &self.camera.model;
        let (width, height) = (model.width, model.height);
        for (field, value) in [("camera.width", width), ("camera.height", height)] {
            if value == 0 || value > 65_535 {
                return Err(format!(
                    "{field} = {value}: an image is 1 to 65535 pixels across"
                ));
            }
        }
        let k = &model.intrinsics;
        positive("camera.intrinsics.fx", k.fx)?;
        positive("camera.intrinsics.fy", k.fy)?;
        finite("camera.intrinsics.cx", k.cx)?;
        finite("camera.intrinsics.cy", k.cy)?;
        finite("camera.intrinsics.skew", k.skew)?;
        let d = &model.distortion;
        for (name, value) in [
            ("k1", d.k1),
            ("k2", d.k2),
            ("p1", d.p1),
            ("p2", d.p2),
            ("k3", d.k3),
        ] {
            finite(&format!("camera.distortion.{name}"), value)?;
        }
        if let Some(rms) = self.camera.rms_px {
            finite("camera.rms_px", rms)?;
        }
        if let Some(turntable) = &self.turntable {
            direction("turntable.axis", &turntable.axis)?;
            direction("turntable.zero_direction", &turntable.zero_direction)?;
            for (i, c) in turntable.origin.iter().enumerate() {
                finite(&format!("turntable.origin[{i}]"), *c)?;
            }
            finite("turntable.angle_offset_rad", turntable.angle_offset_rad)?;
            if let Some(rms) = turntable.rms_deg {
                finite("turntable.rms_deg", rms)?;
            }
        }
        if let Some(lights) = &self.lights {
            if lights.lights.len() > MAX_LIGHTS {
                return Err(format!(
                    "lights.lights = {} entries: more than {MAX_LIGHTS} LEDs",
                    lights.lights.len()
                ));
            }
            if let Some(exponent) = lights.profile_exponent {
                finite("lights.profile_exponent", exponent)?;
            }
            if let Some(error) = lights.direction_error_deg {
                finite("lights.direction_error_deg", error)?;
            }
            for (i, light) in lights.lights.iter().enumerate() {
                direction(&format!("lights.lights[{i}].direction"), &light.direction)?;
                positive(&format!("lights.lights[{i}].intensity"), light.intensity)?;
                if let Some(rgb) = light.intensity_rgb {
                    for (c, value) in rgb.iter().enumerate() {
                        positive(&format!("lights.lights[{i}].intensity_rgb[{c}]"), *value)?;
                    }
                }
                if let Some(position) = &light.position_mm {
                    for (c, value) in position.iter().enumerate() {
                        finite(&format!("lights.lights[{i}].position_mm[{c}]"), *value)?;
                    }
                }
                if let Some(axis) = &light.axis {
                    direction(&format!("lights.lights[{i}].axis"), axis)?;
                }
            }
        }
        if let Some(radiometry) = &self.radiometry {
            validate_radiometry(radiometry, width, height)?;
        }
        Ok(())
    }

    /// The turntable section, or an error naming the file and the command that makes it.
    pub fn require_turntable(&self, path: &Path) -> Result<&TurntableAxis, CalibrationFileError> {
        self.turntable
            .as_ref()
            .ok_or_else(|| CalibrationFileError::Incomplete {
                path: path.to_path_buf(),
                section: "turntable",
                command: "rig calibrate turntable",
            })
    }

    /// The lights section, or an error naming the file and the command that makes it.
    pub fn require_lights(&self, path: &Path) -> Result<&LightCalibration, CalibrationFileError> {
        self.lights
            .as_ref()
            .ok_or_else(|| CalibrationFileError::Incomplete {
                path: path.to_path_buf(),
                section: "lights",
                command: "rig calibrate lights",
            })
    }

    /// Checks that every section a scan needs is present.
    pub fn require_complete(&self, path: &Path) -> Result<(), CalibrationFileError> {
        self.require_turntable(path)?;
        self.require_lights(path)?;
        Ok(())
    }

    /// Checks that `camera`, now at focus `now` (where its backend reports one), is focused
    /// where the intrinsics were calibrated; `path` is the file, for the message. Passes when
    /// either focus is unknown: there is nothing to compare.
    pub fn check_focus(
        &self,
        path: &Path,
        camera: &str,
        now: Option<i64>,
    ) -> Result<(), CalibrationFileError> {
        match (self.camera.focus, now) {
            (Some(calibrated), Some(now)) if calibrated != now => {
                Err(CalibrationFileError::FocusChanged {
                    path: path.to_path_buf(),
                    camera: camera.to_string(),
                    calibrated,
                    now,
                })
            }
            _ => Ok(()),
        }
    }

    /// Appends a history record for a section this software just wrote.
    pub fn record(&mut self, section: &str, created: &str, method: String, quality: String) {
        self.history.push(SectionRecord {
            section: section.to_string(),
            created: created.to_string(),
            software: self.software.clone(),
            method,
            quality,
        });
    }

    /// The file as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# serialisation failed: {e}\n"))
    }

    /// Reads a file.
    pub fn load(path: &Path) -> Result<Self, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Io {
            action: "read",
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// Writes a file.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        std::fs::write(path, self.to_toml()).map_err(|source| CalibrationFileError::Io {
            action: "write",
            path: path.to_path_buf(),
            source,
        })
    }
}

/// The most LEDs a light calibration may list: far above any rig (72–96), low enough that a
/// damaged count cannot ask for gigabytes.
pub const MAX_LIGHTS: usize = 4_096;

fn finite(field: &str, value: f64) -> Result<(), String> {
    match value.is_finite() {
        true => Ok(()),
        false => Err(format!("{field} = {value}: not a finite number")),
    }
}

fn positive(field: &str, value: f64) -> Result<(), String> {
    match value.is_finite() && value > 0.0 {
        true => Ok(()),
        false => Err(format!("{field} = {value}: not a positive finite number")),
    }
}

fn direction(field: &str, v: &Vector3<f64>) -> Result<(), String> {
    match v.iter().all(|c| c.is_finite()) && v.norm() > 1e-9 {
        true => Ok(()),
        false => Err(format!(
            "{field} = [{}, {}, {}]: not a direction (finite, not zero)",
            v.x, v.y, v.z
        )),
    }
}

/// The `[radiometry]` checks of [`CalibrationFile::validate`], against the camera's
/// `width`×`height`.
fn validate_radiometry(
    radiometry: &RadiometricCalibration,
    width: u32,
    height: u32,
) -> Result<(), String> {
    if let Some(ratio) = radiometry.ambient_warn_ratio {
        finite("radiometry.ambient_warn_ratio", ratio)?;
    }
    if let Some(response) = &radiometry.response {
        let black = response.black_level;
        if !(black.is_finite() && (0.0..1.0).contains(&black)) {
            return Err(format!(
                "radiometry.response.black_level = {black}: not a fraction of full scale in 0–1"
            ));
        }
        if response.inverse.len() > 65_536 {
            return Err(format!(
                "radiometry.response.inverse = {} knots: more than 65536",
                response.inverse.len()
            ));
        }
        for (i, value) in response.inverse.iter().enumerate() {
            finite(&format!("radiometry.response.inverse[{i}]"), *value)?;
        }
        for (field, value) in [
            ("nonlinearity", response.nonlinearity),
            ("linear_tolerance", response.linear_tolerance),
            ("ratio_rms", response.ratio_rms),
        ] {
            finite(&format!("radiometry.response.{field}"), value)?;
        }
    }
    if let Some(flat) = &radiometry.flat_field {
        if (flat.width, flat.height) != (width, height) {
            return Err(format!(
                "radiometry.flat_field is {}×{}, the camera {width}×{height}",
                flat.width, flat.height
            ));
        }
        if !(2..=8).contains(&flat.degree) {
            return Err(format!(
                "radiometry.flat_field.degree = {}: outside 2–8",
                flat.degree
            ));
        }
        let terms = crate::radiometry::monomials(flat.degree).len();
        if flat.coefficients.len() != terms {
            return Err(format!(
                "radiometry.flat_field.coefficients = {} values: degree {} has {terms} terms",
                flat.coefficients.len(),
                flat.degree
            ));
        }
        for (i, value) in flat.coefficients.iter().enumerate() {
            finite(&format!("radiometry.flat_field.coefficients[{i}]"), *value)?;
        }
        finite("radiometry.flat_field.residual_rms", flat.residual_rms)?;
        finite("radiometry.flat_field.corner_gain", flat.corner_gain)?;
    }
    if let Some(drift) = &radiometry.drift {
        crate::radiometry::DriftReference::check_region(drift.region, width, height)
            .map_err(|e| format!("radiometry.drift.region: {e}"))?;
        if drift.levels.len() > MAX_LIGHTS {
            return Err(format!(
                "radiometry.drift.levels = {} values: more than {MAX_LIGHTS} LEDs",
                drift.levels.len()
            ));
        }
        for (i, value) in drift.levels.iter().enumerate() {
            if !(value.is_finite() && *value >= 0.0) {
                return Err(format!(
                    "radiometry.drift.levels[{i}] = {value}: not a level (finite, not negative)"
                ));
            }
        }
        finite("radiometry.drift.warn_above", drift.warn_above)?;
        if let Some(capture) = drift.capture_drift {
            finite("radiometry.drift.capture_drift", capture)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraModel;

    fn example() -> CalibrationFile {
        let camera_from_lab = Isometry3::from_parts(
            Translation3::new(1.0, -2.0, 500.0),
            UnitQuaternion::from_euler_angles(0.2, 0.1, -0.05),
        );
        CalibrationFile {
            format_version: FORMAT_VERSION,
            software: "mvps-rig test".into(),
            created: "2026-12-13T00:00:00Z".into(),
            source: "test".into(),
            units: "mm".into(),
            camera: CameraCalibration {
                model: CameraModel::pinhole(612, 512, 0.5),
                rms_px: Some(0.12),
                focus: Some(140),
            },
            turntable: Some(TurntableAxis::from_camera_from_lab(&camera_from_lab)),
            lights: Some(LightCalibration {
                kind: LightKind::Near,
                profile_exponent: Some(1.0),
                direction_error_deg: None,
                lights: vec![CalibratedLight {
                    direction: Vector3::new(0.1, -0.2, -0.97).normalize(),
                    position_mm: Some(Point3::new(50.0, -100.0, 20.0)),
                    axis: Some(Vector3::new(0.0, 0.0, 1.0)),
                    intensity: 1.02,
                    intensity_rgb: Some([1.1, 1.0, 0.96]),
                }],
            }),
            radiometry: None,
            history: Vec::new(),
        }
    }

    #[test]
    fn a_calibration_survives_a_round_trip_through_toml() {
        let file = example();
        let text = file.to_toml();
        let back = CalibrationFile::from_toml(&text, Path::new("calibration.toml")).unwrap();
        assert_eq!(back.format_version, FORMAT_VERSION);
        assert_eq!(back.camera, file.camera);
        assert_eq!(back.lights, file.lights);
        let (a, b) = (
            back.turntable.unwrap().camera_from_world(0.3),
            file.turntable.unwrap().camera_from_world(0.3),
        );
        assert!((a.to_homogeneous() - b.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn every_read_refuses_a_bad_value_naming_the_file_the_field_and_the_value() {
        use crate::radiometry::{DriftReference, FlatField, ResponseCalibration};
        let path = Path::new("/scans/x/calibration.toml");
        let mut good = example();
        good.radiometry = Some(RadiometricCalibration {
            response: Some(ResponseCalibration::linear(0.01)),
            flat_field: Some(FlatField {
                width: 612,
                height: 512,
                degree: 2,
                coefficients: vec![0.0; 6],
                residual_rms: 0.001,
                corner_gain: 0.8,
                images: 4,
            }),
            drift: Some(DriftReference {
                region: [0, 0, 10, 10],
                levels: vec![0.5],
                warn_above: 0.02,
                capture_drift: None,
            }),
            ambient_warn_ratio: None,
        });
        CalibrationFile::from_toml(&good.to_toml(), path).unwrap();
        type Edit = fn(&mut CalibrationFile);
        let cases: [(Edit, &str); 9] = [
            (
                |f| f.camera.model.intrinsics.fx = 0.0,
                "camera.intrinsics.fx = 0",
            ),
            (|f| f.camera.model.width = 0, "camera.width = 0"),
            (
                |f| f.turntable.as_mut().unwrap().axis = Vector3::zeros(),
                "turntable.axis = [0, 0, 0]",
            ),
            (
                |f| f.lights.as_mut().unwrap().lights[0].intensity = -1.0,
                "lights.lights[0].intensity = -1",
            ),
            (
                |f| {
                    f.radiometry
                        .as_mut()
                        .unwrap()
                        .response
                        .as_mut()
                        .unwrap()
                        .black_level = 1.5
                },
                "radiometry.response.black_level = 1.5",
            ),
            (
                |f| {
                    f.radiometry
                        .as_mut()
                        .unwrap()
                        .flat_field
                        .as_mut()
                        .unwrap()
                        .width = 100
                },
                "radiometry.flat_field is 100×512, the camera 612×512",
            ),
            (
                |f| {
                    let flat = f.radiometry.as_mut().unwrap().flat_field.as_mut().unwrap();
                    flat.coefficients.pop();
                },
                "radiometry.flat_field.coefficients = 5 values: degree 2 has 6 terms",
            ),
            (
                |f| {
                    f.radiometry
                        .as_mut()
                        .unwrap()
                        .drift
                        .as_mut()
                        .unwrap()
                        .region = [0, 0, 700, 10]
                },
                "radiometry.drift.region",
            ),
            (
                |f| {
                    f.radiometry
                        .as_mut()
                        .unwrap()
                        .drift
                        .as_mut()
                        .unwrap()
                        .levels[0] = -0.5
                },
                "radiometry.drift.levels[0] = -0.5",
            ),
        ];
        for (edit, expected) in cases {
            let mut file = good.clone();
            edit(&mut file);
            let message = CalibrationFile::from_toml(&file.to_toml(), path)
                .unwrap_err()
                .to_string();
            assert!(
                message.contains("/scans/x/calibration.toml") && message.contains(expected),
                "{expected}: {message}"
            );
        }
        // NaN is not valid TOML from the serialiser's side, so write it as an edit would.
        let text = good
            .to_toml()
            .replace("angle_offset_rad = ", "angle_offset_rad = nan #");
        let message = CalibrationFile::from_toml(&text, path)
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("turntable.angle_offset_rad = NaN"),
            "{message}"
        );
    }

    #[test]
    fn the_axis_reproduces_the_pose_it_came_from_at_every_angle() {
        let camera_from_lab = Isometry3::from_parts(
            Translation3::new(3.0, 40.0, 480.0),
            UnitQuaternion::from_euler_angles(-0.3, 0.05, 0.02),
        );
        let axis = TurntableAxis::from_camera_from_lab(&camera_from_lab);
        for angle in [0.0, 0.5, -2.0] {
            let table = Isometry3::rotation(Vector3::y() * angle);
            let expected = camera_from_lab * table;
            let got = axis.camera_from_world(angle);
            assert!((got.to_homogeneous() - expected.to_homogeneous()).norm() < 1e-12);
        }
    }

    #[test]
    fn a_newer_format_version_is_refused_with_the_path() {
        let text = example()
            .to_toml()
            .replace("format_version = 1", "format_version = 7");
        let error =
            CalibrationFile::from_toml(&text, Path::new("/scans/x/calibration.toml")).unwrap_err();
        let message = error.to_string();
        assert!(
            message.contains("/scans/x/calibration.toml") && message.contains('7'),
            "{message}"
        );
    }

    #[test]
    fn a_camera_only_file_reads_back_and_says_which_section_is_missing() {
        let mut file = example();
        file.turntable = None;
        file.lights = None;
        file.record(
            "camera",
            "2026-12-13T00:00:00Z",
            "chessboard 9x6".into(),
            "rms 0.1 px".into(),
        );
        let text = file.to_toml();
        let path = Path::new("lab/calibration.toml");
        let back = CalibrationFile::from_toml(&text, path).unwrap();
        assert_eq!(back.history.len(), 1);
        assert_eq!(back.history[0].section, "camera");
        let message = back.require_complete(path).unwrap_err().to_string();
        assert!(
            message.contains("lab/calibration.toml")
                && message.contains("[turntable]")
                && message.contains("rig calibrate turntable"),
            "{message}"
        );
    }

    #[test]
    fn a_camera_focused_elsewhere_is_refused_naming_both_focus_values() {
        let file = example();
        let path = Path::new("lab/calibration.toml");
        let message = file
            .check_focus(path, "/dev/video2", Some(95))
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("lab/calibration.toml")
                && message.contains("/dev/video2")
                && message.contains("at focus 95")
                && message.contains("calibrated at focus 140"),
            "{message}"
        );
        file.check_focus(path, "/dev/video2", Some(140)).unwrap();
        // A camera that reports no focus (a manual lens), or intrinsics from before focus was
        // recorded: nothing to compare.
        file.check_focus(path, "/dev/video2", None).unwrap();
        let mut unknown = file.clone();
        unknown.camera.focus = None;
        unknown.check_focus(path, "/dev/video2", Some(95)).unwrap();
        // Older files have no focus key and still read.
        let text = unknown.to_toml();
        assert!(!text.contains("focus"), "{text}");
        assert_eq!(
            CalibrationFile::from_toml(&text, path)
                .unwrap()
                .camera
                .focus,
            None
        );
    }

    #[test]
    fn broken_toml_is_reported_with_its_location() {
        let error =
            CalibrationFile::from_toml("format_version = 1\n[camera\n", Path::new("c.toml"))
                .unwrap_err();
        assert!(error.to_string().contains("c.toml"), "{error}");
    }
}
