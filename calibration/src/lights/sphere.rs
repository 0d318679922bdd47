//! Locating a sphere: its silhouette cone fitted to sub-pixel edge points (from
//! `silhouette`), which fixes the centre exactly under perspective and lens distortion, and the
//! disc of pixels inside it that highlights and shading samples are read from.

use super::silhouette::{Blob, largest_blob, silhouette_edges};
use super::{LightCalibrationError, check_image_size};
use crate::camera::CameraModel;
use crate::image::{GrayImage, OtsuClasses, otsu};
use crate::stats::median;
use nalgebra::{Matrix3, Point2, Point3, Unit, Vector3};

/// Fewest pixels in a blob taken for a sphere: smaller blobs are specks, and a disc this small
/// (radius < 8 px) cannot locate a sphere usefully.
const MIN_SPHERE_AREA_PX: usize = 200;
/// The sphere must stand out from the background by this many pooled within-class standard
/// deviations (Otsu classes); thresholded noise forms large random blobs otherwise.
const MIN_SPHERE_SEPARATION_SIGMAS: f64 = 5.0;
/// A radial profile reaches the sphere where it rises this many background standard deviations
/// above the background's mean (the rough crossing that the local half-level then refines).
const BACKGROUND_DEPARTURE_SIGMAS: f64 = 6.0;
/// Fewest silhouette edge points the cone fit accepts.
const MIN_EDGE_POINTS: usize = 24;
/// Edge points further from the first cone than this many robust standard deviations are
/// dropped before the final fit (specks, a support rod touching the silhouette).
const EDGE_OUTLIER_SIGMAS: f64 = 3.0;
/// Floor of the outlier distance, px, so nearly perfect edges do not lose points to rounding.
const EDGE_OUTLIER_FLOOR_PX: f64 = 0.1;
/// A silhouette whose edge points miss the fitted cone by more than this RMS is not a sphere.
const MAX_SPHERE_RMS_PX: f64 = 2.0;

/// A circular cone with its apex at the camera centre: unit axis and half-angle, rad.
type Cone = (Unit<Vector3<f64>>, f64);

/// A sphere located in an image, exactly under perspective and distortion: the unit rays r_i
/// through sub-pixel silhouette points satisfy r_i·c = cos α for the unit direction c of the
/// centre and the cone's half-angle α, which is linear in w = c / cos α; the centre is then
/// (R / sin α)·c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereFit {
    /// Centre, camera frame, mm.
    pub centre_mm: Point3<f64>,
    /// Radius, mm (the one given; the fit measures only the ratio of radius to distance).
    pub radius_mm: f64,
    /// Projection of the centre, pixels (not the centre of the silhouette ellipse).
    pub centre_px: Point2<f64>,
    /// Edge points the final fit used.
    pub edge_points: usize,
    /// RMS distance of the edge points from the fitted silhouette, pixels.
    pub rms_px: f64,
}

impl SphereFit {
    /// Unit direction of the centre and the silhouette cone's half-angle, rad.
    pub(super) fn cone(&self) -> Cone {
        let distance = self.centre_mm.coords.norm();
        (
            Unit::new_normalize(self.centre_mm.coords),
            (self.radius_mm / distance).clamp(-1.0, 1.0).asin(),
        )
    }

    /// The nearest intersection of a camera ray with the sphere, or `None` when it misses.
    pub(super) fn intersect(&self, ray: &Unit<Vector3<f64>>) -> Option<Point3<f64>> {
        let along = ray.dot(&self.centre_mm.coords);
        let discriminant =
            along * along - (self.centre_mm.coords.norm_squared() - self.radius_mm.powi(2));
        (discriminant >= 0.0).then(|| Point3::from(ray.as_ref() * (along - discriminant.sqrt())))
    }
}

/// Finds a sphere brighter than its background and fits its silhouette cone.
///
/// `image`: any image where the sphere is brighter than the background (for a chrome sphere,
/// the mean of its light images or an ambient frame; for a matte one, any lit frame). Otsu's
/// threshold → largest 4-connected blob (refused if it touches the border) → sub-pixel edge
/// points on radial profiles (crossing of the half-level between the local background and
/// foreground) → cone fit with one round of outlier rejection.
pub fn locate_sphere(
    image: &GrayImage,
    model: &CameraModel,
    radius_mm: f64,
) -> Result<SphereFit, LightCalibrationError> {
    check_image_size(image, model)?;
    if !(radius_mm.is_finite() && radius_mm > 0.0) {
        return Err(LightCalibrationError::InvalidInput(format!(
            "sphere radius {radius_mm} mm must be positive"
        )));
    }
    let (classes, blob) = bright_blob(image)?;
    let contrast = (classes.foreground_mean - classes.background_mean) as f32;
    // Where a profile first leaves the background: well above its noise, but no higher than
    // Otsu's threshold, which can lie inside a matte sphere's dim rim.
    let departure = (classes.background_mean
        + BACKGROUND_DEPARTURE_SIGMAS * classes.background_sigma)
        .min(classes.threshold);
    let edges = silhouette_edges(image, &blob, departure as f32, contrast);
    if edges.len() < MIN_EDGE_POINTS {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "only {} clean silhouette edge points ({MIN_EDGE_POINTS} needed)",
                edges.len()
            ),
        });
    }
    let (cone, edge_points, rms_px) = fit_silhouette_cone(model, &edges)?;
    let (axis, half_angle) = cone;
    let centre_mm = Point3::from(axis.as_ref() * (radius_mm / half_angle.sin()));
    let centre_px = model
        .project(&centre_mm)
        .ok_or_else(|| LightCalibrationError::NoSphere {
            reason: "the fitted sphere lies behind the camera".into(),
        })?;
    Ok(SphereFit {
        centre_mm,
        radius_mm,
        centre_px,
        edge_points,
        rms_px,
    })
}

/// Otsu's classes of the image and the largest blob of its bright class, once the classes
/// stand apart and the blob is large enough and clear of the image border.
fn bright_blob(image: &GrayImage) -> Result<(OtsuClasses, Blob), LightCalibrationError> {
    let classes = otsu(image).ok_or_else(|| LightCalibrationError::NoSphere {
        reason: "the image is uniform".into(),
    })?;
    let separation = (classes.foreground_mean - classes.background_mean) / classes.within_sigma;
    if separation < MIN_SPHERE_SEPARATION_SIGMAS {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "nothing stands out from the background (bright and dark classes {separation:.1} σ apart, {MIN_SPHERE_SEPARATION_SIGMAS} needed)"
            ),
        });
    }
    let blob = largest_blob(image, classes.threshold);
    if blob.area < MIN_SPHERE_AREA_PX {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "the largest bright blob has {} pixels ({MIN_SPHERE_AREA_PX} needed)",
                blob.area
            ),
        });
    }
    if blob.min_x == 0
        || blob.min_y == 0
        || blob.max_x + 1 >= image.width
        || blob.max_y + 1 >= image.height
    {
        return Err(LightCalibrationError::SphereTouchesBorder {
            min_x: blob.min_x,
            max_x: blob.max_x,
            min_y: blob.min_y,
            max_y: blob.max_y,
            width: image.width,
            height: image.height,
        });
    }
    Ok((classes, blob))
}

/// The silhouette cone through the edge points' rays, refitted once without the points beyond
/// [`EDGE_OUTLIER_SIGMAS`] robust deviations; with the points kept and their RMS distance from
/// the cone's image, px.
fn fit_silhouette_cone(
    model: &CameraModel,
    edges: &[Point2<f64>],
) -> Result<(Cone, usize, f64), LightCalibrationError> {
    let not_a_cone = || LightCalibrationError::NoSphere {
        reason: "the silhouette edge points do not form a cone".into(),
    };
    let rays: Vec<Unit<Vector3<f64>>> = edges.iter().map(|p| model.ray(p)).collect();
    let first = fit_cone(&rays).ok_or_else(not_a_cone)?;
    let residuals = cone_residuals_px(model, &first, &rays, edges);
    let sigma = 1.4826 * median(residuals.iter().map(|r| r.abs()).collect());
    let limit = (EDGE_OUTLIER_SIGMAS * sigma).max(EDGE_OUTLIER_FLOOR_PX);
    let (kept_rays, kept_edges): (Vec<_>, Vec<_>) = rays
        .iter()
        .zip(edges)
        .zip(&residuals)
        .filter(|(_, r)| r.abs() <= limit)
        .map(|((ray, edge), _)| (*ray, *edge))
        .unzip();
    if kept_rays.len() < MIN_EDGE_POINTS {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "only {} of {} edge points lie on one silhouette",
                kept_rays.len(),
                rays.len()
            ),
        });
    }
    let cone = fit_cone(&kept_rays).ok_or_else(not_a_cone)?;
    let residuals = cone_residuals_px(model, &cone, &kept_rays, &kept_edges);
    let rms_px = (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    if rms_px > MAX_SPHERE_RMS_PX {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "the bright blob is not round: its edge misses the best sphere silhouette by {rms_px:.2} px RMS ({MAX_SPHERE_RMS_PX} px allowed)"
            ),
        });
    }
    Ok((cone, kept_rays.len(), rms_px))
}

/// The cone through unit rays: least squares of r_i·w = 1, then c = w/|w| and the half-angle
/// as the mean angle of the rays from c (better conditioned than acos(1/|w|) for narrow cones).
fn fit_cone(rays: &[Unit<Vector3<f64>>]) -> Option<Cone> {
    let mut normal = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for ray in rays {
        normal += ray.as_ref() * ray.transpose();
        rhs += ray.as_ref();
    }
    let w = normal.cholesky()?.solve(&rhs);
    if !w.iter().all(|v| v.is_finite()) || w.norm() < 1.0 {
        return None;
    }
    let axis = Unit::new_normalize(w);
    let half_angle = rays.iter().map(|r| angle_between(r, &axis)).sum::<f64>() / rays.len() as f64;
    (half_angle > 0.0).then_some((axis, half_angle))
}

/// Stable angle between unit vectors, also for tiny angles.
fn angle_between(a: &Unit<Vector3<f64>>, b: &Unit<Vector3<f64>>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// Signed pixel distance of each edge point from the cone's image (positive outside): the ray
/// is turned about the axis-ray plane onto the cone and projected.
fn cone_residuals_px(
    model: &CameraModel,
    (axis, half_angle): &Cone,
    rays: &[Unit<Vector3<f64>>],
    edges: &[Point2<f64>],
) -> Vec<f64> {
    rays.iter()
        .zip(edges)
        .map(|(ray, edge)| {
            let across = ray.as_ref() - axis.as_ref() * ray.dot(axis);
            let Some(across) = across.try_normalize(1e-15) else {
                return f64::INFINITY;
            };
            let on_cone = axis.as_ref() * half_angle.cos() + across * half_angle.sin();
            let distance = model
                .project(&Point3::from(on_cone))
                .map_or(f64::INFINITY, |p| (p - edge).norm());
            distance.copysign(angle_between(ray, axis) - half_angle)
        })
        .collect()
}

/// The pixels inside a sphere's disc, a margin inside its silhouette.
pub(super) struct Disc {
    pub(super) width: usize,
    pub(super) pixels: Vec<usize>,
}

impl Disc {
    pub(super) fn new(model: &CameraModel, sphere: &SphereFit, margin_px: f64) -> Self {
        let (axis, half_angle) = sphere.cone();
        // The angle a pixel subtends is about 1/f near the disc.
        let focal = model.intrinsics.fx.min(model.intrinsics.fy);
        let inner_cos = (half_angle - margin_px / focal).max(0.0).cos();
        let (mut min_x, mut max_x, mut min_y, mut max_y) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        let side = Unit::new_normalize(
            axis.cross(&Vector3::x())
                .try_normalize(1e-9)
                .unwrap_or(axis.cross(&Vector3::y()).normalize()),
        );
        let up = axis.cross(&side);
        // The silhouette's image, sampled finely enough that its bounding box is within a pixel.
        for k in 0..256 {
            let phi = std::f64::consts::TAU * k as f64 / 256.0;
            let ray = axis.as_ref() * half_angle.cos()
                + (side.as_ref() * phi.cos() + up * phi.sin()) * half_angle.sin();
            if let Some(p) = model.project(&Point3::from(ray)) {
                min_x = min_x.min(p.x);
                max_x = max_x.max(p.x);
                min_y = min_y.min(p.y);
                max_y = max_y.max(p.y);
            }
        }
        let width = model.width as usize;
        let clamp_x = |v: f64| v.clamp(0.0, model.width as f64 - 1.0) as usize;
        let clamp_y = |v: f64| v.clamp(0.0, model.height as f64 - 1.0) as usize;
        let mut pixels = Vec::new();
        if min_x <= max_x {
            for y in clamp_y(min_y.floor() - 1.0)..=clamp_y(max_y.ceil() + 1.0) {
                for x in clamp_x(min_x.floor() - 1.0)..=clamp_x(max_x.ceil() + 1.0) {
                    let ray = model.ray(&Point2::new(x as f64, y as f64));
                    if ray.dot(&axis) >= inner_cos {
                        pixels.push(y * width + x);
                    }
                }
            }
        }
        Self { width, pixels }
    }
}
