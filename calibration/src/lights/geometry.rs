//! Light geometry from highlights: the ray a highlight reflects toward its light, the point
//! closest to several such rays, a point light's mirror image on a sphere, and a near light's
//! position refined by the highlights' reprojection error.

use super::LightCalibrationError;
use super::sphere::SphereFit;
use crate::camera::CameraModel;
use nalgebra::{DVector, Matrix3, Point2, Point3, SymmetricEigen, Unit, Vector3};

/// Most fixed-point steps of [`mirror_point`] (it converges in about a dozen).
const MIRROR_POINT_ITERATIONS: usize = 100;
/// [`mirror_point`] stops when a step moves the point less than this, mm.
const MIRROR_POINT_TOLERANCE_MM: f64 = 1e-12;
/// Reflected rays for a near light must span at least this angle (deg): with nearly parallel
/// rays the light's distance is undetermined.
pub(super) const MIN_RAY_SPREAD_DEG: f64 = 1.0;

/// Surface point (camera frame, mm) and unit reflected direction (toward the light) for a
/// highlight pixel on a mirror sphere. A pixel that (through noise) falls just outside the disc
/// is taken at the silhouette, where the ray grazes the sphere.
pub fn reflected_ray(
    model: &CameraModel,
    sphere: &SphereFit,
    highlight_px: &Point2<f64>,
) -> (Point3<f64>, Unit<Vector3<f64>>) {
    let view = model.ray(highlight_px);
    let point = sphere.intersect(&view).unwrap_or_else(|| {
        // The tangent point: the closest approach of the ray to the centre.
        Point3::from(view.as_ref() * view.dot(&sphere.centre_mm.coords))
    });
    let normal = Unit::new_normalize(point - sphere.centre_mm);
    let reflected = view.as_ref() - normal.as_ref() * (2.0 * view.dot(&normal));
    (point, Unit::new_normalize(reflected))
}

/// The point closest to two or more rays in the least-squares sense, with its RMS distance to
/// the rays (mm). Fails when the rays are too close to parallel to fix the point along them
/// (their effective spread, 2·asin √(λ_min/λ_max) of the normal matrix, below 1°).
pub fn triangulate(
    rays: &[(Point3<f64>, Unit<Vector3<f64>>)],
) -> Result<(Point3<f64>, f64), LightCalibrationError> {
    if rays.len() < 2 {
        return Err(LightCalibrationError::TooFewRays { count: rays.len() });
    }
    let mut normal = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for (origin, direction) in rays {
        let across = Matrix3::identity() - direction.as_ref() * direction.transpose();
        normal += across;
        rhs += across * origin.coords;
    }
    let eigen = SymmetricEigen::new(normal);
    let (lowest, highest) = (eigen.eigenvalues.min(), eigen.eigenvalues.max());
    // For two rays at angle θ the eigenvalues are 2, 1 ± cos θ, so this recovers θ.
    let spread_deg = 2.0
        * (lowest / highest)
            .max(0.0)
            .sqrt()
            .min(1.0)
            .asin()
            .to_degrees();
    if spread_deg < MIN_RAY_SPREAD_DEG {
        return Err(LightCalibrationError::RaysNearlyParallel { spread_deg });
    }
    let point = normal
        .lu()
        .solve(&rhs)
        .map(Point3::from)
        .ok_or(LightCalibrationError::RaysNearlyParallel { spread_deg })?;
    let squared: f64 = rays
        .iter()
        .map(|(origin, direction)| {
            let offset = point - origin;
            (offset - direction.as_ref() * offset.dot(direction)).norm_squared()
        })
        .sum();
    Ok((point, (squared / rays.len() as f64).sqrt()))
}

/// Where a point light at `light_mm` (camera frame) appears on a mirror sphere: the surface
/// point whose normal bisects the directions to the camera and to the light. Found by
/// fixed-point iteration (normal ← normalize(to camera + to light), point ← centre + R·normal),
/// a contraction by about R / distance per step, so a dozen steps reach 1e-12 mm.
pub fn mirror_point(sphere: &SphereFit, light_mm: &Point3<f64>) -> Point3<f64> {
    let centre = sphere.centre_mm;
    let toward = |point: &Point3<f64>| {
        let to_camera = -point.coords.normalize();
        let to_light = (light_mm - point).normalize();
        (to_camera + to_light).normalize()
    };
    let mut point = centre + toward(&centre) * sphere.radius_mm;
    for _ in 0..MIRROR_POINT_ITERATIONS {
        let next = centre + toward(&point) * sphere.radius_mm;
        let moved = (next - point).norm();
        point = next;
        if moved < MIRROR_POINT_TOLERANCE_MM {
            break;
        }
    }
    point
}

/// A near light's position refined from `start` (the rays' closest point) to minimise the image
/// distance between each located highlight and the mirror image of the light on its sphere
/// ([`mirror_point`], projected), with its RMS in pixels. Closest-point triangulation weights
/// each ray by distance along it in millimetres; the highlights are measured in pixels, so this
/// is the estimate their errors call for.
pub fn refine_near_light(
    model: &CameraModel,
    observed: &[(SphereFit, Point2<f64>)],
    start: &Point3<f64>,
) -> Result<(Point3<f64>, f64), LightCalibrationError> {
    if observed.len() < 2 {
        return Err(LightCalibrationError::TooFewRays {
            count: observed.len(),
        });
    }
    let problem = HighlightReprojection { model, observed };
    let solution = crate::lm::minimise(
        &problem,
        DVector::from_column_slice(start.coords.as_slice()),
        &crate::lm::LmOptions::default(),
    )
    .map_err(|e| {
        LightCalibrationError::InvalidInput(format!(
            "refining the light position from {start:?} mm: {e}"
        ))
    })?;
    let p = &solution.parameters;
    let rms = (solution.cost / observed.len() as f64).sqrt();
    Ok((Point3::new(p[0], p[1], p[2]), rms))
}

/// The least-squares problem of [`refine_near_light`]: the light position (x, y, z), mm.
struct HighlightReprojection<'a> {
    model: &'a CameraModel,
    observed: &'a [(SphereFit, Point2<f64>)],
}

impl crate::lm::LeastSquaresProblem for HighlightReprojection<'_> {
    fn residual_count(&self) -> usize {
        2 * self.observed.len()
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        let light = Point3::new(parameters[0], parameters[1], parameters[2]);
        for (k, (sphere, pixel)) in self.observed.iter().enumerate() {
            // A light inside the sphere has no mirror image.
            if (light - sphere.centre_mm).norm() <= sphere.radius_mm {
                return false;
            }
            let Some(projected) = self.model.project(&mirror_point(sphere, &light)) else {
                return false;
            };
            residuals[2 * k] = projected.x - pixel.x;
            residuals[2 * k + 1] = projected.y - pixel.y;
        }
        true
    }
}
