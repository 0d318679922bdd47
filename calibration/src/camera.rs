//! Pinhole camera with Brown–Conrady lens distortion, as OpenCV defines it, so calibrations
//! exchange with OpenCV and DiLiGenT-MV (`Calib_Results.mat`) without conversion.
//!
//! For a point in the camera frame (x right, y down, z forward), the normalised image point is
//! `(x/z, y/z)`; distortion maps it to
//! ```text
//! r² = x² + y²,  radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
//! x_d = x·radial + 2 p1 x y + p2 (r² + 2x²)
//! y_d = y·radial + p1 (r² + 2y²) + 2 p2 x y
//! ```
//! and the intrinsics to pixels: `u = fx·x_d + skew·y_d + cx`, `v = fy·y_d + cy`. Pixel
//! coordinates have their origin at the centre of the top-left pixel.

use nalgebra::{Matrix3, Point2, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Iterations of the fixed-point undistortion; converges to well below 1e-9 px for any lens a
/// calibration accepts (|distortion displacement| < 30 % of the radius).
const UNDISTORT_ITERATIONS: usize = 40;

/// Focal lengths and principal point, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Skew (0 for every modern sensor; estimated only on request).
    #[serde(default)]
    pub skew: f64,
}

impl Intrinsics {
    /// The 3×3 camera matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0,
        )
    }
}

/// Brown–Conrady coefficients in OpenCV's order.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Distortion {
    /// Radial, r².
    pub k1: f64,
    /// Radial, r⁴.
    pub k2: f64,
    /// Tangential.
    pub p1: f64,
    /// Tangential.
    pub p2: f64,
    /// Radial, r⁶.
    pub k3: f64,
}

impl Distortion {
    /// No distortion: an ideal pinhole.
    pub const NONE: Distortion = Distortion {
        k1: 0.0,
        k2: 0.0,
        p1: 0.0,
        p2: 0.0,
        k3: 0.0,
    };

    /// Applies the distortion to a normalised image point.
    pub fn distort(&self, point: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (point.x, point.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Inverts [`Distortion::distort`] by fixed-point iteration (OpenCV's method).
    pub fn undistort(&self, distorted: Vector2<f64>) -> Vector2<f64> {
        if *self == Self::NONE {
            return distorted;
        }
        let mut point = distorted;
        for _ in 0..UNDISTORT_ITERATIONS {
            let (x, y) = (point.x, point.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let tangential = Vector2::new(
                2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
                self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
            );
            point = (distorted - tangential) / radial;
        }
        point
    }
}

/// A calibrated camera: intrinsics, distortion and the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// Focal lengths and principal point.
    pub intrinsics: Intrinsics,
    /// Lens distortion.
    pub distortion: Distortion,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl CameraModel {
    /// An ideal pinhole with square pixels, the principal point at the image centre and the
    /// given horizontal field of view.
    pub fn pinhole(width: u32, height: u32, horizontal_fov_rad: f64) -> Self {
        let f = width as f64 / 2.0 / (horizontal_fov_rad / 2.0).tan();
        Self {
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: (width as f64 - 1.0) / 2.0,
                cy: (height as f64 - 1.0) / 2.0,
                skew: 0.0,
            },
            distortion: Distortion::NONE,
            width,
            height,
        }
    }

    /// Pixel of a camera-frame point, or `None` behind (or on) the camera plane.
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_camera.z <= 0.0 {
            return None;
        }
        let normalised = Vector2::new(point_in_camera.x, point_in_camera.y) / point_in_camera.z;
        let distorted = self.distortion.distort(normalised);
        let k = &self.intrinsics;
        Some(Point2::new(
            k.fx * distorted.x + k.skew * distorted.y + k.cx,
            k.fy * distorted.y + k.cy,
        ))
    }

    /// Unit ray (camera frame) of the light that lands on `pixel`.
    pub fn ray(&self, pixel: &Point2<f64>) -> Unit<Vector3<f64>> {
        let k = &self.intrinsics;
        let y_d = (pixel.y - k.cy) / k.fy;
        let x_d = (pixel.x - k.cx - k.skew * y_d) / k.fx;
        let normalised = self.distortion.undistort(Vector2::new(x_d, y_d));
        Unit::new_normalize(Vector3::new(normalised.x, normalised.y, 1.0))
    }

    /// Whether a pixel position lies on the sensor.
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        let (w, h) = (self.width as f64, self.height as f64);
        pixel.x >= -0.5 && pixel.y >= -0.5 && pixel.x < w - 0.5 && pixel.y < h - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lens like the rig's 16 mm C-mount on a 2/3" sensor: noticeable barrel distortion.
    fn rig_camera() -> CameraModel {
        CameraModel {
            intrinsics: Intrinsics {
                fx: 3700.0,
                fy: 3702.5,
                cx: 1224.3,
                cy: 1021.7,
                skew: 0.0,
            },
            distortion: Distortion {
                k1: -0.21,
                k2: 0.15,
                p1: 0.0012,
                p2: -0.0008,
                k3: -0.04,
            },
            width: 2448,
            height: 2048,
        }
    }

    #[test]
    fn an_ideal_pinhole_projects_by_similar_triangles() {
        let camera = CameraModel::pinhole(640, 480, 60f64.to_radians());
        let f = camera.intrinsics.fx;
        let pixel = camera.project(&Point3::new(100.0, -50.0, 500.0)).unwrap();
        assert!((pixel.x - (camera.intrinsics.cx + f * 0.2)).abs() < 1e-12);
        assert!((pixel.y - (camera.intrinsics.cy - f * 0.1)).abs() < 1e-12);
        // The image edge is at half the field of view.
        let edge = camera
            .project(&Point3::new((30f64).to_radians().tan(), 0.0, 1.0))
            .unwrap();
        assert!((edge.x - (camera.intrinsics.cx + 320.0)).abs() < 1e-9);
    }

    #[test]
    fn points_behind_the_camera_do_not_project() {
        assert!(rig_camera().project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(rig_camera().project(&Point3::new(1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn ray_inverts_project_across_the_whole_sensor_with_distortion() {
        let camera = rig_camera();
        for &(u, v) in &[
            (0.0, 0.0),
            (2447.0, 2047.0),
            (1224.0, 1021.0),
            (100.0, 1900.0),
            (2300.0, 40.0),
        ] {
            let pixel = Point2::new(u, v);
            let ray = camera.ray(&pixel);
            let back = camera
                .project(&Point3::from(ray.into_inner() * 750.0))
                .unwrap();
            assert!(
                (back - pixel).norm() < 1e-6,
                "pixel {pixel:?} came back as {back:?}"
            );
        }
    }

    #[test]
    fn barrel_distortion_pulls_corners_inward() {
        let camera = rig_camera();
        let mut ideal = camera;
        ideal.distortion = Distortion::NONE;
        let corner = Point3::new(0.3, 0.25, 1.0);
        let centre = Point2::new(camera.intrinsics.cx, camera.intrinsics.cy);
        let distorted = camera.project(&corner).unwrap();
        let undistorted = ideal.project(&corner).unwrap();
        assert!((distorted - centre).norm() < (undistorted - centre).norm());
    }

    #[test]
    fn k_matrix_maps_normalised_points_to_pixels() {
        let k = rig_camera().intrinsics;
        let pixel = k.matrix() * Vector3::new(0.1, -0.2, 1.0);
        assert!((pixel.x - (k.fx * 0.1 + k.cx)).abs() < 1e-9);
        assert!((pixel.y - (k.fy * -0.2 + k.cy)).abs() < 1e-9);
    }
}
