//! Where things are on the simulated rig: the camera model, its fixed pose relative to the
//! turntable, and the view pose for every turntable angle.
//!
//! Frames (DESIGN.md): the world frame is the turntable frame — origin on the rotation axis at
//! the object's nominal centre, +Y up along the axis. The camera frame is OpenCV's. At turntable
//! angle θ (radians, positive = counter-clockwise seen from above, a right-handed rotation about
//! +Y, see `rig::traits`), a point fixed to the table at `p` sits at `R_y(θ)·p` in the lab, so
//! `x_cam = camera_from_lab · R_y(θ) · x_world`.

use calibration::CameraModel;
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The camera and its placement on the rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigGeometry {
    /// Intrinsics and distortion.
    pub camera: CameraModel,
    /// Camera pose at turntable angle 0: `x_cam = camera_from_lab · x_lab`.
    pub camera_from_lab: Isometry3<f64>,
}

impl RigGeometry {
    /// A camera `distance_mm` from the turntable centre, looking at it from `elevation_deg`
    /// above the table plane, with a focal length that makes an object of `object_radius_mm`
    /// fill `fill` of the image height; mild barrel distortion, as a real lens has.
    pub fn framing(
        width: u32,
        height: u32,
        object_radius_mm: f64,
        distance_mm: f64,
        elevation_deg: f64,
        fill: f64,
    ) -> Self {
        let mut camera = CameraModel::pinhole(width, height, 1.0);
        let focal = fill * height as f64 / 2.0 * distance_mm / object_radius_mm;
        camera.intrinsics.fx = focal;
        camera.intrinsics.fy = focal;
        camera.distortion.k1 = -0.05;
        camera.distortion.k2 = 0.02;
        let elevation = elevation_deg.to_radians();
        let eye = Point3::new(
            0.0,
            distance_mm * elevation.sin(),
            -distance_mm * elevation.cos(),
        );
        Self {
            camera,
            camera_from_lab: look_at(&eye, &Point3::origin(), &Vector3::y()),
        }
    }

    /// `x_cam = camera_from_world(θ) · x_world` for turntable angle `angle_rad`.
    pub fn camera_from_world(&self, angle_rad: f64) -> Isometry3<f64> {
        let table = Rotation3::from_axis_angle(&Vector3::y_axis(), angle_rad);
        self.camera_from_lab
            * Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_rotation_matrix(&table),
            )
    }

    /// The turntable centre (world origin) in the camera frame: the object's nominal centre.
    pub fn object_centre_in_camera(&self) -> Point3<f64> {
        self.camera_from_lab * Point3::origin()
    }
}

/// Camera pose looking from `eye` at `target` with `up` pointing up in the image: OpenCV axes
/// (x right, y down, z forward).
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Isometry3<f64> {
    let forward = (target - eye).normalize();
    let right = forward.cross(up).normalize();
    let down = forward.cross(&right);
    let rotation = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[
        right.transpose(),
        down.transpose(),
        forward.transpose(),
    ]));
    let rotation = UnitQuaternion::from_rotation_matrix(&rotation);
    let translation = -(rotation * eye.coords);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn the_camera_looks_at_the_table_centre_with_up_up() {
        let rig = RigGeometry::framing(612, 512, 40.0, 500.0, 15.0, 0.6);
        let centre = rig.object_centre_in_camera();
        assert!(centre.x.abs() < 1e-9 && centre.y.abs() < 1e-9 && (centre.z - 500.0).abs() < 1e-9);
        // A point above the centre (world +Y) appears higher in the image (smaller v).
        let above = rig
            .camera
            .project(&(rig.camera_from_lab * Point3::new(0.0, 20.0, 0.0)))
            .unwrap();
        let middle = rig.camera.project(&centre).unwrap();
        assert!(above.y < middle.y);
        // The object fills the requested share of the image height.
        let top = rig.camera.project(&Point3::new(0.0, -40.0, 500.0)).unwrap();
        assert!(((middle.y - top.y) / 256.0 - 0.6).abs() < 0.01);
    }

    #[test]
    fn a_positive_turntable_angle_turns_counter_clockwise_seen_from_above() {
        let rig = RigGeometry::framing(612, 512, 40.0, 500.0, 0.0, 0.6);
        // Camera on the −Z side. A point on the table's +X side (image left, since the camera
        // looks along +Z with +Y up) swings toward the camera (−Z) when turned a quarter
        // counter-clockwise seen from above (+Y).
        let p = Point3::new(30.0, 0.0, 0.0);
        let turned = rig.camera_from_world(FRAC_PI_2) * p;
        let lab = rig.camera_from_lab.inverse() * turned;
        assert!(
            (lab - Point3::new(0.0, 0.0, -30.0)).norm() < 1e-9,
            "{lab:?}"
        );
        assert!(turned.z < 500.0, "the point came toward the camera");
    }
}
