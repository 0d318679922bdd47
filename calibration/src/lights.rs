//! Light calibration from spheres: where each LED of the array is and how bright it is, in the
//! camera frame (OpenCV: x right, y down, z forward), millimetres.
//!
//! - A chrome (mirror) sphere gives the geometry. Its silhouette fixes its centre exactly under
//!   perspective and lens distortion: the rays through the silhouette form a circular cone
//!   around the direction of the centre, whose half-angle α gives the distance, R / sin α. The
//!   specular highlight of each LED, located to sub-pixel accuracy, gives a surface point and
//!   normal; the mirror reflection of the viewing ray there points at the light. Distant lights
//!   take that direction (averaged over sphere positions); near lights start from the point
//!   closest to the reflected rays of two or more sphere positions and are refined to minimise
//!   the highlights' reprojection error in pixels.
//! - Highlights saturate (a LED mirrored by chrome is far brighter than full scale) and are a
//!   pixel or less before the lens spreads them, so neither the brightest pixel nor a centroid
//!   (biased by a few hundredths to a tenth of a pixel by the clipped, steep flanks) locates
//!   them well enough for millimetre positions: the highlight is the centre of the radially
//!   symmetric profile that best explains its unsaturated pixels, whatever the PSF's shape.
//! - A matte (Lambertian) sphere, or any target with known normals, gives relative intensities:
//!   each image divided by the shading the light geometry predicts, combined robustly.
//!
//! Every procedure works on one channel ([`GrayImage`]). RGB captures are processed per channel
//! by the caller (the CLI), which gives per-channel intensities, i.e. each LED's colour; the
//! geometry needs one channel only (green or luminance).
//!
//! Not measured here: the emission axis of a near LED (a sphere sees only where the light is,
//! not where it points; [`calibrate_lights`] records the direction from the LED to the nominal
//! object centre, how a dome is built) and the emission profile exponent (given by the caller).

use crate::camera::CameraModel;
use crate::file::{CalibratedLight, LightCalibration, LightKind};
use crate::image::GrayImage;
use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, SymmetricEigen, Unit, Vector2, Vector3};
use std::fmt;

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
/// Step along a radial edge profile, pixels: fine enough that linear interpolation between
/// bilinear samples adds no measurable bias.
const PROFILE_STEP_PX: f64 = 0.25;
/// The local background and foreground levels of an edge are read between these distances (px)
/// from the rough crossing: clear of an optical blur of about a pixel, close enough to be local.
const EDGE_LEVEL_NEAR_PX: f64 = 2.0;
/// See [`EDGE_LEVEL_NEAR_PX`].
const EDGE_LEVEL_FAR_PX: f64 = 4.0;
/// A profile whose local contrast is below this fraction of the global (Otsu) contrast is not
/// a clean edge (it crosses a dark patch of a chrome sphere's reflection, say) and is skipped.
const MIN_EDGE_CONTRAST_FRACTION: f64 = 0.1;
/// Edge points further from the first cone than this many robust standard deviations are
/// dropped before the final fit (specks, a support rod touching the silhouette).
const EDGE_OUTLIER_SIGMAS: f64 = 3.0;
/// Floor of the outlier distance, px, so nearly perfect edges do not lose points to rounding.
const EDGE_OUTLIER_FLOOR_PX: f64 = 0.1;
/// A silhouette whose edge points miss the fitted cone by more than this RMS is not a sphere.
const MAX_SPHERE_RMS_PX: f64 = 2.0;
/// Pixels this close to the silhouette (px) are left out of highlight search and shading
/// samples: they mix sphere and background.
const RIM_MARGIN_PX: f64 = 1.5;
/// A highlight's peak must exceed the disc's median by this many robust noise deviations...
const HIGHLIGHT_MIN_SIGMAS: f32 = 10.0;
/// ...and be at least this many times the median: a chrome sphere's environment varies
/// smoothly and never doubles within the disc, a LED's reflection is far brighter.
const HIGHLIGHT_MIN_PEAK_RATIO: f32 = 2.0;
/// The highlight is the connected region above this fraction of its peak over the background;
/// low enough to take in the blurred tails so the centroid is not biased by pixel boundaries.
const HIGHLIGHT_FRACTION: f32 = 0.1;
/// The pixels a highlight's radial profile is fitted to reach this far (px) beyond the farthest
/// pixel of its thresholded region: out into the dim tail of a PSF of about a pixel.
const PROFILE_WINDOW_MARGIN_PX: f64 = 3.0;
/// Knot spacing of a highlight's radial profile, px: a saturated highlight's flank falls from
/// full scale to a tenth within half a pixel, which coarser knots cannot follow (they bias the
/// centre by a few hundredths of a pixel; at this spacing, a few thousandths).
const PROFILE_KNOT_PX: f64 = 0.25;
/// Weight of the profile's second differences against the data (relative to the mean weight
/// per knot): just enough to bridge knots no pixel falls near (inside a saturated core).
const PROFILE_SMOOTHING: f64 = 1e-3;
/// Floor of the noise model of profile weights, as a fraction of the highlight's height.
const PROFILE_NOISE_FLOOR: f32 = 0.01;
/// Fewest unsaturated pixels a radial profile is fitted to.
const MIN_PROFILE_SAMPLES: usize = 12;
/// A profile fit may move the centre this far (px) from the centroid it starts from; beyond,
/// it has fitted something else and the centroid stands.
const MAX_PROFILE_SHIFT_PX: f64 = 1.0;
/// A highlight covering more than this fraction of the disc is not compact: the image shows
/// something else (a lit matte sphere, an over-exposed frame).
const MAX_HIGHLIGHT_DISC_FRACTION: f64 = 0.05;
/// Most fixed-point steps of [`mirror_point`] (it converges in about a dozen).
const MIRROR_POINT_ITERATIONS: usize = 100;
/// [`mirror_point`] stops when a step moves the point less than this, mm.
const MIRROR_POINT_TOLERANCE_MM: f64 = 1e-12;
/// Reflected rays for a near light must span at least this angle (deg): with nearly parallel
/// rays the light's distance is undetermined.
const MIN_RAY_SPREAD_DEG: f64 = 1.0;
/// Shading samples need n·l at least this: near the terminator the Lambertian model fails
/// first (attached shadows, the falloff of rough surfaces) and the ratio is noise-dominated.
const MIN_LIT_COS: f64 = 0.3;
/// Values at or above this fraction of the saturation level are clipped and left out.
const SATURATION_FRACTION: f32 = 0.98;
/// Fewest lit pixels per light for an intensity.
const MIN_LIT_PIXELS: usize = 50;
/// Fewest valid lights per pixel for that pixel's albedo to be estimated.
const MIN_LIGHTS_PER_PIXEL: usize = 3;
/// Rounds of the alternating albedo / intensity medians: the first assumes uniform albedo, the
/// later ones correct for albedo variation; the change after three is below 1e-4.
const INTENSITY_ROUNDS: usize = 3;

/// A ray: origin (camera frame, mm) and unit direction.
pub type Ray = (Point3<f64>, Unit<Vector3<f64>>);

/// Which image of a capture set an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureImage {
    /// The silhouette (or mean) image of chrome sphere position `position`.
    ChromeSilhouette {
        /// Index into [`LightCaptureSet::chrome`].
        position: usize,
    },
    /// The image of light `light` at chrome sphere position `position`.
    ChromeLight {
        /// Index into [`LightCaptureSet::chrome`].
        position: usize,
        /// LED index.
        light: usize,
    },
    /// The silhouette (or mean) image of the matte sphere.
    MatteSilhouette,
    /// The matte sphere's images as a whole.
    MatteImages,
}

impl fmt::Display for CaptureImage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ChromeSilhouette { position } => {
                write!(f, "chrome sphere position {position}, silhouette image")
            }
            Self::ChromeLight { position, light } => {
                write!(
                    f,
                    "chrome sphere position {position}, image of light {light}"
                )
            }
            Self::MatteSilhouette => write!(f, "matte sphere silhouette image"),
            Self::MatteImages => write!(f, "matte sphere images"),
        }
    }
}

/// Why a light calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum LightCalibrationError {
    /// Nothing in the image looks like a sphere.
    #[error("no sphere found: {reason}")]
    NoSphere {
        /// What was missing.
        reason: String,
    },
    /// The sphere's blob reaches the image border, so its silhouette is cut.
    #[error(
        "the sphere touches the image border (blob spans x {min_x}..={max_x}, y {min_y}..={max_y} in a {width}×{height} image); move it fully into view"
    )]
    SphereTouchesBorder {
        /// Blob extent, pixels.
        min_x: u32,
        /// Blob extent, pixels.
        max_x: u32,
        /// Blob extent, pixels.
        min_y: u32,
        /// Blob extent, pixels.
        max_y: u32,
        /// Image size.
        width: u32,
        /// Image size.
        height: u32,
    },
    /// No compact bright spot inside the sphere's disc.
    #[error(
        "no specular highlight on the sphere: the brightest disc pixel is {peak:.4} over a median of {median:.4} (noise {noise:.4}); is the light on and the exposure right?"
    )]
    NoHighlight {
        /// Brightest value inside the disc.
        peak: f32,
        /// Median value inside the disc.
        median: f32,
        /// Robust noise deviation inside the disc.
        noise: f32,
    },
    /// The brightest spot is too large to be a highlight.
    #[error(
        "the highlight is not compact: {pixels} pixels, {percent:.1} % of the disc (at most {max:.1} % expected)",
        percent = 100.0 * *pixels as f64 / *disc_pixels as f64,
        max = 100.0 * MAX_HIGHLIGHT_DISC_FRACTION
    )]
    DiffuseHighlight {
        /// Pixels in the highlight region.
        pixels: usize,
        /// Pixels in the disc.
        disc_pixels: usize,
    },
    /// A light lacks highlights in too many chrome images.
    #[error(
        "light {light} has no specular highlight at chrome sphere positions {missing:?}; {needed} or more positions with a highlight are needed"
    )]
    HighlightMissing {
        /// LED index.
        light: usize,
        /// Sphere positions whose image of this light shows no highlight.
        missing: Vec<usize>,
        /// How many positions with a highlight the light kind needs.
        needed: usize,
    },
    /// Fewer than two rays to triangulate.
    #[error("triangulation needs 2 or more rays, got {count}")]
    TooFewRays {
        /// Rays given.
        count: usize,
    },
    /// The rays are too close to parallel for their crossing to be determined.
    #[error(
        "rays span only {spread_deg:.3}° (at least {MIN_RAY_SPREAD_DEG}° needed): spread the sphere positions further apart"
    )]
    RaysNearlyParallel {
        /// Effective angular spread of the rays.
        spread_deg: f64,
    },
    /// Too few usable pixels for a light's intensity.
    #[error(
        "light {light}: only {lit} lit, unsaturated pixels (n·l ≥ {MIN_LIT_COS}, {MIN_LIT_PIXELS} needed)"
    )]
    TooFewLitPixels {
        /// LED index.
        light: usize,
        /// Usable pixels.
        lit: usize,
    },
    /// The inputs disagree with each other.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// An error about one image of a capture set.
    #[error("{image}: {source}")]
    Capture {
        /// The image.
        image: CaptureImage,
        /// What went wrong.
        source: Box<LightCalibrationError>,
    },
    /// An error about one light of a capture set.
    #[error("light {light}: {source}")]
    Light {
        /// LED index.
        light: usize,
        /// What went wrong.
        source: Box<LightCalibrationError>,
    },
}

impl LightCalibrationError {
    fn in_image(self, image: CaptureImage) -> Self {
        Self::Capture {
            image,
            source: Box::new(self),
        }
    }

    fn for_light(self, light: usize) -> Self {
        Self::Light {
            light,
            source: Box::new(self),
        }
    }
}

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
    fn cone(&self) -> (Unit<Vector3<f64>>, f64) {
        let distance = self.centre_mm.coords.norm();
        (
            Unit::new_normalize(self.centre_mm.coords),
            (self.radius_mm / distance).clamp(-1.0, 1.0).asin(),
        )
    }

    /// The nearest intersection of a camera ray with the sphere, or `None` when it misses.
    fn intersect(&self, ray: &Unit<Vector3<f64>>) -> Option<Point3<f64>> {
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
    let rays: Vec<Unit<Vector3<f64>>> = edges.iter().map(|p| model.ray(p)).collect();
    let first = fit_cone(&rays).ok_or_else(|| LightCalibrationError::NoSphere {
        reason: "the silhouette edge points do not form a cone".into(),
    })?;
    let residuals = cone_residuals_px(model, &first, &rays, &edges);
    let sigma = 1.4826 * median(residuals.iter().map(|r| r.abs()).collect());
    let limit = (EDGE_OUTLIER_SIGMAS * sigma).max(EDGE_OUTLIER_FLOOR_PX);
    let (kept_rays, kept_edges): (Vec<_>, Vec<_>) = rays
        .iter()
        .zip(&edges)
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
    let cone = fit_cone(&kept_rays).ok_or_else(|| LightCalibrationError::NoSphere {
        reason: "the silhouette edge points do not form a cone".into(),
    })?;
    let residuals = cone_residuals_px(model, &cone, &kept_rays, &kept_edges);
    let rms_px = (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    if rms_px > MAX_SPHERE_RMS_PX {
        return Err(LightCalibrationError::NoSphere {
            reason: format!(
                "the bright blob is not round: its edge misses the best sphere silhouette by {rms_px:.2} px RMS ({MAX_SPHERE_RMS_PX} px allowed)"
            ),
        });
    }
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
        edge_points: kept_rays.len(),
        rms_px,
    })
}

/// The specular highlight of one light on a chrome sphere, sub-pixel: the brightest pixel
/// inside the disc must stand out (see [`LightCalibrationError::NoHighlight`]); the connected
/// region above a tenth of its height over the disc's median is the highlight, and its centroid
/// weighted by the height above that threshold starts the fit; the position is the centre of
/// the radial profile fitted to the unsaturated pixels around it (see the module docs), or the
/// centroid where too few pixels are unsaturated for that fit (a highlight of a few pixels).
pub fn locate_highlight(
    image: &GrayImage,
    model: &CameraModel,
    sphere: &SphereFit,
) -> Result<Point2<f64>, LightCalibrationError> {
    check_image_size(image, model)?;
    let disc = Disc::new(model, sphere, RIM_MARGIN_PX);
    highlight_in_disc(image, &disc)
}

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

/// Surface samples with known normals: the pixels of a matte target that intensities are
/// measured on.
#[derive(Debug, Clone, PartialEq)]
pub struct LitSurface {
    /// Image size the pixel indices refer to.
    pub width: u32,
    /// Image size the pixel indices refer to.
    pub height: u32,
    /// Row-major pixel indices.
    pub pixels: Vec<usize>,
    /// Unit outward normal per sample, camera frame.
    pub normals: Vec<Unit<Vector3<f64>>>,
    /// Surface point per sample, camera frame, mm; needed for near lights.
    pub points_mm: Option<Vec<Point3<f64>>>,
}

impl LitSurface {
    /// The visible surface of a located sphere, one sample per pixel centre inside its disc
    /// (less a rim margin, where pixels mix sphere and background).
    pub fn from_sphere(model: &CameraModel, sphere: &SphereFit) -> Self {
        let disc = Disc::new(model, sphere, RIM_MARGIN_PX);
        let width = model.width as usize;
        let mut surface = Self {
            width: model.width,
            height: model.height,
            pixels: Vec::with_capacity(disc.pixels.len()),
            normals: Vec::with_capacity(disc.pixels.len()),
            points_mm: Some(Vec::with_capacity(disc.pixels.len())),
        };
        for &index in &disc.pixels {
            let pixel = Point2::new((index % width) as f64, (index / width) as f64);
            let Some(point) = sphere.intersect(&model.ray(&pixel)) else {
                continue;
            };
            surface.pixels.push(index);
            surface
                .normals
                .push(Unit::new_normalize(point - sphere.centre_mm));
            if let Some(points) = surface.points_mm.as_mut() {
                points.push(point);
            }
        }
        surface
    }

    /// Samples from a row-major normal map (camera frame); pixels whose normal is zero or not
    /// finite are left out. No surface points, so only distant lights apply.
    pub fn from_normal_map(width: u32, height: u32, normals: &[Vector3<f64>]) -> Self {
        let (pixels, normals) = normals
            .iter()
            .enumerate()
            .filter(|(_, n)| n.iter().all(|v| v.is_finite()) && n.norm() > 0.5)
            .map(|(i, n)| (i, Unit::new_normalize(*n)))
            .unzip();
        Self {
            width,
            height,
            pixels,
            normals,
            points_mm: None,
        }
    }
}

/// The light geometry intensities are measured under.
#[derive(Debug, Clone, PartialEq)]
pub enum LightGeometry {
    /// One unit direction (toward the light) per LED.
    Distant {
        /// Directions, camera frame.
        directions: Vec<Unit<Vector3<f64>>>,
    },
    /// Point sources with 1/r² falloff and a cos^k emission profile, as `sim/src/lights.rs`
    /// renders them; intensities then refer to the irradiance at `object_centre_mm` on a
    /// surface facing the LED.
    Near {
        /// Positions, camera frame, mm.
        positions_mm: Vec<Point3<f64>>,
        /// Emission axes, camera frame.
        axes: Vec<Unit<Vector3<f64>>>,
        /// Emission profile exponent k.
        profile_exponent: f64,
        /// The object's nominal centre, camera frame, mm.
        object_centre_mm: Point3<f64>,
    },
}

impl LightGeometry {
    /// Number of LEDs.
    pub fn len(&self) -> usize {
        match self {
            Self::Distant { directions } => directions.len(),
            Self::Near { positions_mm, .. } => positions_mm.len(),
        }
    }

    /// Whether there are no LEDs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// n·l and the relative irradiance (n·l times falloff) of LED `light` at a surface sample;
    /// `None` for a near light without a surface point.
    fn shading(
        &self,
        light: usize,
        normal: &Unit<Vector3<f64>>,
        point: Option<&Point3<f64>>,
    ) -> Option<(f64, f64)> {
        match self {
            Self::Distant { directions } => {
                let cos = normal.dot(&directions[light]);
                Some((cos, cos))
            }
            Self::Near {
                positions_mm,
                axes,
                profile_exponent,
                object_centre_mm,
            } => {
                let position = positions_mm[light];
                let offset = position - point?;
                let distance = offset.norm();
                let toward = offset / distance;
                let cos = normal.dot(&toward);
                let reference = (position - object_centre_mm).norm();
                let off_axis = (-toward).dot(&axes[light]).max(0.0);
                let falloff = (reference / distance).powi(2) * off_axis.powf(*profile_exponent);
                Some((cos, cos * falloff))
            }
        }
    }
}

/// Relative intensity per light from a Lambertian target with known normals, normalised so the
/// mean is 1.
///
/// Each usable sample (n·l ≥ 0.3, unsaturated: below 98 % of `saturation_level`) gives the
/// ratio of its value to the predicted shading, which is albedo × intensity. Intensities are the
/// median ratio per light; then, so that albedo variation does not bias lights that see
/// different parts of the target, per-pixel albedos (median over lights) and intensities are
/// re-estimated in turn. Medians make specular lobes and stray shadows harmless as long as they
/// cover under half the samples of a light.
pub fn relative_intensities(
    images: &[GrayImage],
    surface: &LitSurface,
    lights: &LightGeometry,
    saturation_level: f32,
) -> Result<Vec<f64>, LightCalibrationError> {
    if images.len() != lights.len() || images.is_empty() {
        return Err(LightCalibrationError::InvalidInput(format!(
            "{} images for {} lights",
            images.len(),
            lights.len()
        )));
    }
    if let Some((k, image)) = images
        .iter()
        .enumerate()
        .find(|(_, im)| im.width != surface.width || im.height != surface.height)
    {
        return Err(LightCalibrationError::InvalidInput(format!(
            "image of light {k} is {}×{}, the surface samples are for {}×{}",
            image.width, image.height, surface.width, surface.height
        )));
    }
    if matches!(lights, LightGeometry::Near { .. }) && surface.points_mm.is_none() {
        return Err(LightCalibrationError::InvalidInput(
            "near lights need surface points; a normal map alone gives none".into(),
        ));
    }
    let samples = surface.pixels.len();
    let clip = saturation_level * SATURATION_FRACTION;
    // ratio[k · samples + s] = value / shading, NaN where the sample is unusable.
    let mut ratios = vec![f32::NAN; images.len() * samples];
    for (k, image) in images.iter().enumerate() {
        let row = &mut ratios[k * samples..(k + 1) * samples];
        for (s, ratio) in row.iter_mut().enumerate() {
            let point = surface.points_mm.as_ref().map(|p| &p[s]);
            let Some((cos, shading)) = lights.shading(k, &surface.normals[s], point) else {
                continue;
            };
            let value = image.pixels[surface.pixels[s]];
            if cos >= MIN_LIT_COS && shading > 0.0 && value < clip {
                *ratio = (value as f64 / shading) as f32;
            }
        }
    }
    let mut albedo = vec![1.0f32; samples];
    let mut intensities = vec![0.0f64; images.len()];
    for round in 0..INTENSITY_ROUNDS {
        for (k, intensity) in intensities.iter_mut().enumerate() {
            let values: Vec<f32> = ratios[k * samples..(k + 1) * samples]
                .iter()
                .zip(&albedo)
                .map(|(r, a)| r / a)
                .filter(|v| v.is_finite())
                .collect();
            if values.len() < MIN_LIT_PIXELS {
                return Err(LightCalibrationError::TooFewLitPixels {
                    light: k,
                    lit: values.len(),
                });
            }
            *intensity = median_f32(values) as f64;
        }
        if round + 1 == INTENSITY_ROUNDS {
            break;
        }
        let mut per_pixel = Vec::with_capacity(images.len());
        for (s, a) in albedo.iter_mut().enumerate() {
            per_pixel.clear();
            per_pixel.extend(
                intensities
                    .iter()
                    .enumerate()
                    .map(|(k, e)| ratios[k * samples + s] / *e as f32)
                    .filter(|v| v.is_finite()),
            );
            *a = if per_pixel.len() >= MIN_LIGHTS_PER_PIXEL {
                median_f32(per_pixel.clone())
            } else {
                f32::NAN
            };
        }
    }
    let mean = intensities.iter().sum::<f64>() / intensities.len() as f64;
    if !(mean.is_finite() && mean > 0.0) {
        return Err(LightCalibrationError::InvalidInput(format!(
            "the intensities do not have a positive mean ({mean}); are the images dark?"
        )));
    }
    Ok(intensities.iter().map(|e| e / mean).collect())
}

/// The chrome sphere at one position: one image per light, in controller order.
#[derive(Debug, Clone, PartialEq)]
pub struct ChromePosition {
    /// An image where the sphere is brighter than the background (ambient frame); `None` uses
    /// the mean of the light images.
    pub silhouette: Option<GrayImage>,
    /// One image per LED.
    pub light_images: Vec<GrayImage>,
}

/// The matte sphere: one image per light, in controller order.
#[derive(Debug, Clone, PartialEq)]
pub struct MatteCapture {
    /// An image where the sphere is brighter than the background; `None` uses the mean of the
    /// light images, whose rim is soft where few lights reach it — an evenly lit (ambient)
    /// frame gives the cleaner silhouette.
    pub silhouette: Option<GrayImage>,
    /// One image per LED.
    pub light_images: Vec<GrayImage>,
    /// Radius of the matte sphere, mm.
    pub radius_mm: f64,
}

/// Everything a light calibration is computed from (one channel; see the module docs for RGB).
/// Images are held in memory: about 1.2 MB per 612×512 frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LightCaptureSet {
    /// Distant (directions) or near (positions).
    pub kind: LightKind,
    /// The chrome sphere at one or more positions (near lights need two or more, spread
    /// apart: about a third of the light distance gives millimetre positions).
    pub chrome: Vec<ChromePosition>,
    /// Radius of the chrome sphere, mm.
    pub chrome_radius_mm: f64,
    /// The matte sphere, for intensities; without it every intensity is 1.
    pub matte: Option<MatteCapture>,
    /// The object's nominal centre, camera frame, mm: what directions and intensities refer to.
    pub object_centre_mm: Point3<f64>,
    /// Emission profile exponent of near LEDs (not measured here; recorded in the file).
    pub profile_exponent: f64,
    /// Sensor saturation level in image units (1.0 for 16-bit PNGs read as 0–1).
    pub saturation_level: f32,
}

/// Quality figures of one light.
#[derive(Debug, Clone, PartialEq)]
pub struct LightResidual {
    /// Chrome positions whose image of this light showed a highlight.
    pub highlight_positions: Vec<usize>,
    /// Chrome positions without a highlight (left out).
    pub missing_positions: Vec<usize>,
    /// Largest angle between a position's direction and the mean direction (distant lights,
    /// two or more positions), degrees.
    pub direction_spread_deg: Option<f64>,
    /// RMS distance of the position from the reflected rays (near lights), mm: of the closest
    /// point of the rays, which starts the refinement, not of the refined position.
    pub triangulation_rms_mm: Option<f64>,
    /// RMS distance, px, between the located highlights and the mirror images of the refined
    /// position (near lights; see [`refine_near_light`]).
    pub reprojection_rms_px: Option<f64>,
}

/// A light calibration with its quality figures.
#[derive(Debug, Clone, PartialEq)]
pub struct LightCalibrationReport {
    /// The `lights` section of `calibration.toml`. For distant lights `direction_error_deg` is
    /// the median over lights of `direction_spread_deg` (with two or more positions).
    pub calibration: LightCalibration,
    /// The chrome sphere at each position.
    pub chrome_spheres: Vec<SphereFit>,
    /// The matte sphere, when one was given.
    pub matte_sphere: Option<SphereFit>,
    /// Per light, in controller order.
    pub per_light: Vec<LightResidual>,
    /// Whether intensities were measured (a matte sphere was given) or set to 1.
    pub intensities_measured: bool,
}

/// The whole procedure: the `lights` section of `calibration.toml` from chrome (and optionally
/// matte) sphere images.
///
/// Distant lights: the reflected direction per chrome position, averaged over positions (the
/// rays are nearly parallel). Near lights: the closest point of the reflected rays of every
/// position showing a highlight; its direction from `object_centre_mm`, and as axis the
/// direction from the LED to the nominal centre — the emission axis cannot be measured from a
/// sphere, and a dome's LEDs point at its centre. A position lacking a light's highlight is left
/// out for that light (and reported); too few positions is an error naming the light.
/// Intensities come from the matte sphere under the calibrated geometry.
pub fn calibrate_lights(
    input: &LightCaptureSet,
    model: &CameraModel,
) -> Result<LightCalibrationReport, LightCalibrationError> {
    let light_count = check_capture_set(input)?;
    let needed = match input.kind {
        LightKind::Distant => 1,
        LightKind::Near => 2,
    };
    let mut chrome_spheres = Vec::with_capacity(input.chrome.len());
    let mut rays: Vec<Vec<Ray>> = vec![Vec::new(); light_count];
    // Per light: (chrome position, highlight pixel), for the reprojection refinement.
    let mut highlights: Vec<Vec<(usize, Point2<f64>)>> = vec![Vec::new(); light_count];
    let mut residuals: Vec<LightResidual> = (0..light_count)
        .map(|_| LightResidual {
            highlight_positions: Vec::new(),
            missing_positions: Vec::new(),
            direction_spread_deg: None,
            triangulation_rms_mm: None,
            reprojection_rms_px: None,
        })
        .collect();
    for (position, capture) in input.chrome.iter().enumerate() {
        let silhouette_image = CaptureImage::ChromeSilhouette { position };
        let sphere = silhouette_of(
            capture.silhouette.as_ref(),
            &capture.light_images,
            model,
            input.chrome_radius_mm,
        )
        .map_err(|e| e.in_image(silhouette_image))?;
        let disc = Disc::new(model, &sphere, RIM_MARGIN_PX);
        for (light, image) in capture.light_images.iter().enumerate() {
            match highlight_in_disc(image, &disc) {
                Ok(pixel) => {
                    rays[light].push(reflected_ray(model, &sphere, &pixel));
                    highlights[light].push((position, pixel));
                    residuals[light].highlight_positions.push(position);
                }
                Err(LightCalibrationError::NoHighlight { .. }) => {
                    residuals[light].missing_positions.push(position);
                }
                Err(e) => return Err(e.in_image(CaptureImage::ChromeLight { position, light })),
            }
        }
        chrome_spheres.push(sphere);
    }
    let mut lights = Vec::with_capacity(light_count);
    for (light, ((light_rays, residual), light_highlights)) in
        rays.iter().zip(&mut residuals).zip(&highlights).enumerate()
    {
        if light_rays.len() < needed {
            return Err(LightCalibrationError::HighlightMissing {
                light,
                missing: residual.missing_positions.clone(),
                needed,
            });
        }
        lights.push(match input.kind {
            LightKind::Distant => {
                let sum: Vector3<f64> = light_rays.iter().map(|(_, d)| d.into_inner()).sum();
                let direction = Unit::new_normalize(sum);
                if light_rays.len() > 1 {
                    residual.direction_spread_deg = light_rays
                        .iter()
                        .map(|(_, d)| d.angle(&direction).to_degrees())
                        .reduce(f64::max);
                }
                CalibratedLight {
                    direction: direction.into_inner(),
                    position_mm: None,
                    axis: None,
                    intensity: 1.0,
                    intensity_rgb: None,
                }
            }
            LightKind::Near => {
                let (start, rms) = triangulate(light_rays).map_err(|e| e.for_light(light))?;
                residual.triangulation_rms_mm = Some(rms);
                let observed: Vec<(SphereFit, Point2<f64>)> = light_highlights
                    .iter()
                    .map(|&(position, pixel)| (chrome_spheres[position], pixel))
                    .collect();
                let (position, reprojection) =
                    refine_near_light(model, &observed, &start).map_err(|e| e.for_light(light))?;
                residual.reprojection_rms_px = Some(reprojection);
                let direction = (position - input.object_centre_mm).normalize();
                CalibratedLight {
                    direction,
                    position_mm: Some(position),
                    axis: Some(-direction),
                    intensity: 1.0,
                    intensity_rgb: None,
                }
            }
        });
    }
    let matte_sphere = match &input.matte {
        Some(matte) => {
            let sphere = silhouette_of(
                matte.silhouette.as_ref(),
                &matte.light_images,
                model,
                matte.radius_mm,
            )
            .map_err(|e| e.in_image(CaptureImage::MatteSilhouette))?;
            let surface = LitSurface::from_sphere(model, &sphere);
            let geometry = geometry_of(&lights, input);
            let intensities = relative_intensities(
                &matte.light_images,
                &surface,
                &geometry,
                input.saturation_level,
            )
            .map_err(|e| e.in_image(CaptureImage::MatteImages))?;
            for (light, intensity) in lights.iter_mut().zip(intensities) {
                light.intensity = intensity;
            }
            Some(sphere)
        }
        None => None,
    };
    let spreads: Vec<f64> = residuals
        .iter()
        .filter_map(|r| r.direction_spread_deg)
        .collect();
    let calibration = LightCalibration {
        kind: input.kind,
        profile_exponent: (input.kind == LightKind::Near).then_some(input.profile_exponent),
        direction_error_deg: (!spreads.is_empty()).then(|| median(spreads)),
        lights,
    };
    Ok(LightCalibrationReport {
        calibration,
        chrome_spheres,
        intensities_measured: matte_sphere.is_some(),
        matte_sphere,
        per_light: residuals,
    })
}

/// The number of lights, once the capture set is consistent.
fn check_capture_set(input: &LightCaptureSet) -> Result<usize, LightCalibrationError> {
    let invalid = |m: String| Err(LightCalibrationError::InvalidInput(m));
    let Some(first) = input.chrome.first() else {
        return invalid("no chrome sphere positions".into());
    };
    let light_count = first.light_images.len();
    if light_count == 0 {
        return invalid("chrome sphere position 0 has no light images".into());
    }
    if let Some((position, capture)) = input
        .chrome
        .iter()
        .enumerate()
        .find(|(_, c)| c.light_images.len() != light_count)
    {
        return invalid(format!(
            "chrome sphere position {position} has {} light images, position 0 has {light_count}",
            capture.light_images.len()
        ));
    }
    if input.kind == LightKind::Near && input.chrome.len() < 2 {
        return invalid(format!(
            "near lights need the chrome sphere at 2 or more positions, got {}",
            input.chrome.len()
        ));
    }
    if let Some(matte) = &input.matte
        && matte.light_images.len() != light_count
    {
        return invalid(format!(
            "the matte sphere has {} light images, the chrome sphere {light_count}",
            matte.light_images.len()
        ));
    }
    Ok(light_count)
}

/// The light geometry a calibration found, for measuring intensities under it.
fn geometry_of(lights: &[CalibratedLight], input: &LightCaptureSet) -> LightGeometry {
    match input.kind {
        LightKind::Distant => LightGeometry::Distant {
            directions: lights
                .iter()
                .map(|l| Unit::new_normalize(l.direction))
                .collect(),
        },
        LightKind::Near => LightGeometry::Near {
            positions_mm: lights
                .iter()
                .map(|l| l.position_mm.unwrap_or(input.object_centre_mm))
                .collect(),
            axes: lights
                .iter()
                .map(|l| Unit::new_normalize(l.axis.unwrap_or(-l.direction)))
                .collect(),
            profile_exponent: input.profile_exponent,
            object_centre_mm: input.object_centre_mm,
        },
    }
}

/// Locates a sphere in its silhouette image, or in the mean of its light images.
fn silhouette_of(
    silhouette: Option<&GrayImage>,
    light_images: &[GrayImage],
    model: &CameraModel,
    radius_mm: f64,
) -> Result<SphereFit, LightCalibrationError> {
    match silhouette {
        Some(image) => locate_sphere(image, model, radius_mm),
        None => locate_sphere(&mean_image(light_images)?, model, radius_mm),
    }
}

/// The pixel-wise mean of images of one size.
fn mean_image(images: &[GrayImage]) -> Result<GrayImage, LightCalibrationError> {
    let Some(first) = images.first() else {
        return Err(LightCalibrationError::InvalidInput(
            "no images to average".into(),
        ));
    };
    let mut sum = vec![0.0f32; first.pixels.len()];
    for (k, image) in images.iter().enumerate() {
        if image.width != first.width || image.height != first.height {
            return Err(LightCalibrationError::InvalidInput(format!(
                "image of light {k} is {}×{}, light 0's is {}×{}",
                image.width, image.height, first.width, first.height
            )));
        }
        for (s, v) in sum.iter_mut().zip(&image.pixels) {
            *s += v;
        }
    }
    let scale = 1.0 / images.len() as f32;
    sum.iter_mut().for_each(|s| *s *= scale);
    Ok(GrayImage::new(first.width, first.height, sum))
}

fn check_image_size(image: &GrayImage, model: &CameraModel) -> Result<(), LightCalibrationError> {
    if image.width != model.width || image.height != model.height {
        return Err(LightCalibrationError::InvalidInput(format!(
            "image is {}×{}, the camera model is for {}×{}",
            image.width, image.height, model.width, model.height
        )));
    }
    Ok(())
}

/// Otsu's two classes of an image.
struct Classes {
    threshold: f64,
    background_mean: f64,
    foreground_mean: f64,
    /// Pooled within-class standard deviation (never zero, so ratios stay finite).
    within_sigma: f64,
    /// Standard deviation of the dark class: the background's noise and clutter.
    background_sigma: f64,
}

/// Bins of the Otsu histogram: finer gains nothing for a threshold that is refined per edge.
const OTSU_BINS: usize = 256;

/// Otsu's threshold over a histogram spanning the image's range; `None` for a uniform image.
fn otsu(image: &GrayImage) -> Option<Classes> {
    let (low, high) = image
        .pixels
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if high <= low {
        return None;
    }
    let (low, high) = (low as f64, high as f64);
    let bin_width = (high - low) / OTSU_BINS as f64;
    let mut counts = [0.0f64; OTSU_BINS];
    let mut sums = [0.0f64; OTSU_BINS];
    let mut squares = [0.0f64; OTSU_BINS];
    for &v in image.pixels.iter().filter(|v| v.is_finite()) {
        let v = v as f64;
        let bin = (((v - low) / bin_width) as usize).min(OTSU_BINS - 1);
        counts[bin] += 1.0;
        sums[bin] += v;
        squares[bin] += v * v;
    }
    let total: f64 = counts.iter().sum();
    let total_sum: f64 = sums.iter().sum();
    let total_squares: f64 = squares.iter().sum();
    let (mut count0, mut sum0, mut squares0) = (0.0, 0.0, 0.0);
    let mut best: Option<(f64, Classes)> = None;
    for bin in 0..OTSU_BINS - 1 {
        count0 += counts[bin];
        sum0 += sums[bin];
        squares0 += squares[bin];
        let count1 = total - count0;
        if count0 == 0.0 || count1 == 0.0 {
            continue;
        }
        let (mean0, mean1) = (sum0 / count0, (total_sum - sum0) / count1);
        let between = count0 * count1 * (mean1 - mean0).powi(2);
        if best.as_ref().is_none_or(|(b, _)| between > *b) {
            let within = (squares0 - count0 * mean0 * mean0)
                + (total_squares - squares0 - count1 * mean1 * mean1);
            let within_sigma = (within.max(0.0) / total).sqrt().max(1e-12 * (high - low));
            let background_sigma = ((squares0 - count0 * mean0 * mean0).max(0.0) / count0).sqrt();
            best = Some((
                between,
                Classes {
                    threshold: low + bin_width * (bin + 1) as f64,
                    background_mean: mean0,
                    foreground_mean: mean1,
                    within_sigma,
                    background_sigma,
                },
            ));
        }
    }
    best.map(|(_, classes)| classes)
}

/// A connected region of pixels above a threshold.
struct Blob {
    area: usize,
    centroid: Vector2<f64>,
    min_x: u32,
    max_x: u32,
    min_y: u32,
    max_y: u32,
}

/// The largest 4-connected region of pixels above `threshold`.
fn largest_blob(image: &GrayImage, threshold: f64) -> Blob {
    let (width, height) = (image.width as usize, image.height as usize);
    let mut visited = vec![false; width * height];
    let mut stack = Vec::new();
    let mut best = Blob {
        area: 0,
        centroid: Vector2::zeros(),
        min_x: 0,
        max_x: 0,
        min_y: 0,
        max_y: 0,
    };
    let threshold = threshold as f32;
    for start in 0..width * height {
        if visited[start] || image.pixels[start] <= threshold {
            continue;
        }
        visited[start] = true;
        stack.push(start);
        let mut blob = Blob {
            area: 0,
            centroid: Vector2::zeros(),
            min_x: u32::MAX,
            max_x: 0,
            min_y: u32::MAX,
            max_y: 0,
        };
        while let Some(index) = stack.pop() {
            let (x, y) = (index % width, index / width);
            blob.area += 1;
            blob.centroid += Vector2::new(x as f64, y as f64);
            blob.min_x = blob.min_x.min(x as u32);
            blob.max_x = blob.max_x.max(x as u32);
            blob.min_y = blob.min_y.min(y as u32);
            blob.max_y = blob.max_y.max(y as u32);
            let neighbours = [
                (x > 0).then(|| index - 1),
                (x + 1 < width).then(|| index + 1),
                (y > 0).then(|| index - width),
                (y + 1 < height).then(|| index + width),
            ];
            for next in neighbours.into_iter().flatten() {
                if !visited[next] && image.pixels[next] > threshold {
                    visited[next] = true;
                    stack.push(next);
                }
            }
        }
        if blob.area > best.area {
            blob.centroid /= blob.area as f64;
            best = blob;
        }
    }
    best
}

/// Sub-pixel silhouette points: on radial profiles from the blob's centroid, walking inward from
/// outside, the crossing of the half-level between the local background and foreground.
fn silhouette_edges(
    image: &GrayImage,
    blob: &Blob,
    departure: f32,
    global_contrast: f32,
) -> Vec<Point2<f64>> {
    let centre = blob.centroid;
    let reach = [
        centre.x - blob.min_x as f64,
        blob.max_x as f64 - centre.x,
        centre.y - blob.min_y as f64,
        blob.max_y as f64 - centre.y,
    ]
    .into_iter()
    .fold(0.0, f64::max);
    let outer = reach * 1.15 + EDGE_LEVEL_FAR_PX + 2.0;
    let inner = (blob.area as f64 / std::f64::consts::PI).sqrt() * 0.5;
    let steps = ((outer - inner) / PROFILE_STEP_PX) as usize;
    let profiles = ((std::f64::consts::TAU * reach) as usize).clamp(90, 1440);
    let in_image = |p: Vector2<f64>| {
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= image.width as f64 - 1.0
            && p.y <= image.height as f64 - 1.0
    };
    let mut edges = Vec::with_capacity(profiles);
    let mut values = Vec::with_capacity(steps + 1);
    for p in 0..profiles {
        let angle = std::f64::consts::TAU * p as f64 / profiles as f64;
        let direction = Vector2::new(angle.cos(), angle.sin());
        // values[j] is at radius outer − j·step: index grows inward.
        if !in_image(centre + direction * outer) {
            continue;
        }
        values.clear();
        values.extend((0..=steps).map(|j| {
            let at = centre + direction * (outer - j as f64 * PROFILE_STEP_PX);
            image.sample(at.x, at.y)
        }));
        let Some(rough) = values.iter().position(|&v| v > departure) else {
            continue;
        };
        // The levels are read either side of the current crossing estimate, and the half-level
        // crossing between them becomes the next estimate: the first estimate (where the
        // profile leaves the background) lies outside the edge by up to the blur's width.
        let mut crossing = Some(rough as f64);
        for _ in 0..EDGE_REFINEMENTS {
            crossing = crossing.and_then(|at| half_level_crossing(&values, at, global_contrast));
        }
        let Some(crossing) = crossing else {
            continue;
        };
        let radius = outer - crossing * PROFILE_STEP_PX;
        let edge = centre + direction * radius;
        edges.push(Point2::new(edge.x, edge.y));
    }
    edges
}

/// Rounds of level reading and half-level crossing per profile; the crossing moves by under
/// 0.01 px in a third round.
const EDGE_REFINEMENTS: usize = 2;

/// The fractional profile index where the profile crosses the half-level between the local
/// background (just outside `at`) and foreground (just inside it, extrapolated to `at`), or
/// `None` when the profile there is no clean edge.
fn half_level_crossing(values: &[f32], at: f64, global_contrast: f32) -> Option<f64> {
    let near = EDGE_LEVEL_NEAR_PX / PROFILE_STEP_PX;
    let far = EDGE_LEVEL_FAR_PX / PROFILE_STEP_PX;
    let background = level_window(values, at - far, at - near)?;
    let foreground = extrapolated_level(values, at + near, at + 2.0 * far - near, at)?;
    if foreground - background < MIN_EDGE_CONTRAST_FRACTION as f32 * global_contrast {
        return None;
    }
    let level = 0.5 * (background + foreground);
    let search_from = ((at - near).max(1.0)) as usize;
    let search_to = ((at + near) as usize).min(values.len() - 1);
    let j = (search_from..=search_to).find(|&j| values[j] >= level)?;
    let (before, after) = (values[j - 1], values[j]);
    if after <= before {
        return None;
    }
    Some(j as f64 - 1.0 + ((level - before) / (after - before)) as f64)
}

/// Median of the profile samples whose index lies in `from..to`.
fn level_window(values: &[f32], from: f64, to: f64) -> Option<f32> {
    let (a, b) = (
        from.max(0.0) as usize,
        (to.max(0.0) as usize).min(values.len()),
    );
    (a < b).then(|| median_f32(values[a..b].to_vec()))
}

/// The foreground level at the edge: a straight line fitted to the profile samples whose index
/// lies in `from..to`, evaluated at index `at`. Inside a chrome sphere's rim the reflection
/// sweeps quickly across the surroundings, so the level a few pixels in differs from the level
/// at the edge; a constant level there biases the half-level crossing by a tenth of a pixel,
/// in opposite directions on opposite sides, which moves the centre.
fn extrapolated_level(values: &[f32], from: f64, to: f64, at: f64) -> Option<f32> {
    let (a, b) = (
        from.max(0.0) as usize,
        (to.max(0.0) as usize).min(values.len()),
    );
    if b < a + 3 {
        return None;
    }
    let n = (b - a) as f64;
    let mean_x = (a + b - 1) as f64 / 2.0;
    let mean_y = values[a..b].iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (j, &v) in values[a..b].iter().enumerate() {
        let dx = (a + j) as f64 - mean_x;
        sxy += dx * (v as f64 - mean_y);
        sxx += dx * dx;
    }
    Some((mean_y + sxy / sxx * (at - mean_x)) as f32)
}

/// The cone through unit rays: least squares of r_i·w = 1, then c = w/|w| and the half-angle
/// as the mean angle of the rays from c (better conditioned than acos(1/|w|) for narrow cones).
fn fit_cone(rays: &[Unit<Vector3<f64>>]) -> Option<(Unit<Vector3<f64>>, f64)> {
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
    (axis, half_angle): &(Unit<Vector3<f64>>, f64),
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
struct Disc {
    width: usize,
    pixels: Vec<usize>,
}

impl Disc {
    fn new(model: &CameraModel, sphere: &SphereFit, margin_px: f64) -> Self {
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

/// [`locate_highlight`] with the disc already computed.
fn highlight_in_disc(image: &GrayImage, disc: &Disc) -> Result<Point2<f64>, LightCalibrationError> {
    let values: Vec<f32> = disc.pixels.iter().map(|&i| image.pixels[i]).collect();
    let Some((peak_at, &peak)) = values.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) else {
        return Err(LightCalibrationError::NoSphere {
            reason: "the sphere's disc holds no pixel centre".into(),
        });
    };
    let background = median_f32(values.clone());
    let noise = 1.4826 * median_f32(values.iter().map(|v| (v - background).abs()).collect());
    if peak - background < HIGHLIGHT_MIN_SIGMAS * noise
        || peak < HIGHLIGHT_MIN_PEAK_RATIO * background
        || peak <= background
    {
        return Err(LightCalibrationError::NoHighlight {
            peak,
            median: background,
            noise,
        });
    }
    let threshold = background + HIGHLIGHT_FRACTION * (peak - background);
    // Flood fill (8-connected) from the peak over disc pixels above the threshold.
    let width = disc.width;
    let lookup: std::collections::HashMap<usize, f32> = disc
        .pixels
        .iter()
        .zip(&values)
        .filter(|(_, v)| **v > threshold)
        .map(|(&i, &v)| (i, v))
        .collect();
    let mut seen = std::collections::HashSet::new();
    let start = disc.pixels[peak_at];
    let mut stack = vec![start];
    seen.insert(start);
    let (mut weight, mut moment) = (0.0f64, Vector2::<f64>::zeros());
    while let Some(index) = stack.pop() {
        let w = (lookup[&index] - threshold) as f64;
        let (x, y) = ((index % width) as f64, (index / width) as f64);
        weight += w;
        moment += Vector2::new(x, y) * w;
        for dy in [-1i64, 0, 1] {
            for dx in [-1i64, 0, 1] {
                let next = index as i64 + dy * width as i64 + dx;
                // Rows wrap in a flat index; the column test keeps neighbours adjacent.
                let column = (index % width) as i64 + dx;
                if next < 0 || column < 0 || column >= width as i64 {
                    continue;
                }
                let next = next as usize;
                if lookup.contains_key(&next) && seen.insert(next) {
                    stack.push(next);
                }
            }
        }
    }
    if seen.len() as f64 > MAX_HIGHLIGHT_DISC_FRACTION * disc.pixels.len() as f64 {
        return Err(LightCalibrationError::DiffuseHighlight {
            pixels: seen.len(),
            disc_pixels: disc.pixels.len(),
        });
    }
    let centroid = moment / weight;
    let centroid = Point2::new(centroid.x, centroid.y);
    let reach = seen
        .iter()
        .map(|&i| (Point2::new((i % width) as f64, (i / width) as f64) - centroid).norm())
        .fold(0.0, f64::max);
    let window = reach + PROFILE_WINDOW_MARGIN_PX;
    let samples: Vec<ProfileSample> = disc
        .pixels
        .iter()
        .zip(&values)
        .filter(|(_, v)| **v < SATURATION_FRACTION * peak)
        .map(|(&i, &v)| ProfileSample {
            at: Point2::new((i % width) as f64, (i / width) as f64),
            value: v - background,
        })
        .filter(|s| (s.at - centroid).norm() <= window)
        .collect();
    Ok(symmetric_spot_centre(&samples, centroid, window, peak - background).unwrap_or(centroid))
}

/// A pixel of a highlight: its position and its value over the background.
#[derive(Debug, Clone, Copy)]
struct ProfileSample {
    at: Point2<f64>,
    value: f32,
}

/// The centre of a radially symmetric spot: the point about which the pixels' values are best
/// explained by one radial profile f(r), a piecewise-linear curve with knots every
/// [`PROFILE_KNOT_PX`] (lightly smoothed), fitted by linear least squares for each trial centre
/// (variable projection) while Levenberg–Marquardt moves the centre. No PSF shape is assumed, only
/// its symmetry; saturated pixels are left out by the caller (their value is a bound, not a
/// measurement), so a clipped highlight is located by its unclipped flanks. `None` when there are
/// too few samples or the fit fails.
fn symmetric_spot_centre(
    samples: &[ProfileSample],
    start: Point2<f64>,
    window_px: f64,
    height: f32,
) -> Option<Point2<f64>> {
    if samples.len() < MIN_PROFILE_SAMPLES {
        return None;
    }
    let problem = RadialProfile::new(samples, window_px, height);
    let solution = crate::lm::minimise(
        &problem,
        DVector::from_vec(vec![start.x, start.y]),
        &crate::lm::LmOptions::default(),
    )
    .ok()?;
    let centre = Point2::new(solution.parameters[0], solution.parameters[1]);
    // A fit that wandered off the spot found something other than its centre.
    ((centre - start).norm() <= MAX_PROFILE_SHIFT_PX).then_some(centre)
}

/// The least-squares problem of [`symmetric_spot_centre`] over the centre (x, y): residuals are
/// the weighted misfit of each sample to the best profile about that centre, then the profile's
/// smoothing terms.
struct RadialProfile<'a> {
    samples: &'a [ProfileSample],
    /// √weight per sample: shot noise grows as √value; the floor keeps dim pixels from
    /// dominating.
    sqrt_weights: Vec<f64>,
    knots: usize,
    smoothing: f64,
}

impl<'a> RadialProfile<'a> {
    fn new(samples: &'a [ProfileSample], window_px: f64, height: f32) -> Self {
        let floor = (PROFILE_NOISE_FLOOR * height.max(f32::MIN_POSITIVE)) as f64;
        let sqrt_weights: Vec<f64> = samples
            .iter()
            .map(|s| 1.0 / (s.value.abs() as f64 + floor).sqrt())
            .collect();
        // Room for the centre to move by MAX_PROFILE_SHIFT_PX and the last interval to close.
        let knots = ((window_px + MAX_PROFILE_SHIFT_PX) / PROFILE_KNOT_PX).ceil() as usize + 2;
        let total_weight: f64 = sqrt_weights.iter().map(|w| w * w).sum();
        Self {
            samples,
            sqrt_weights,
            knots,
            smoothing: PROFILE_SMOOTHING * total_weight / knots as f64,
        }
    }

    /// Knot interval and position within it of each sample, for a centre.
    fn coordinates(&self, centre: &Point2<f64>) -> Vec<(usize, f64)> {
        self.samples
            .iter()
            .map(|s| {
                let t = (s.at - centre).norm() / PROFILE_KNOT_PX;
                let interval = (t.floor() as usize).min(self.knots - 2);
                (interval, t - interval as f64)
            })
            .collect()
    }
}

impl crate::lm::LeastSquaresProblem for RadialProfile<'_> {
    fn residual_count(&self) -> usize {
        self.samples.len() + self.knots - 2
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        let centre = Point2::new(parameters[0], parameters[1]);
        let coordinates = self.coordinates(&centre);
        let k = self.knots;
        // Normal equations of the weighted fit plus a second-difference penalty.
        let mut normal = DMatrix::<f64>::zeros(k, k);
        let mut rhs = DVector::<f64>::zeros(k);
        for ((&(i, f), sample), w) in coordinates.iter().zip(self.samples).zip(&self.sqrt_weights) {
            let w2 = w * w;
            let (a, b) = (1.0 - f, f);
            normal[(i, i)] += w2 * a * a;
            normal[(i, i + 1)] += w2 * a * b;
            normal[(i + 1, i)] += w2 * a * b;
            normal[(i + 1, i + 1)] += w2 * b * b;
            rhs[i] += w2 * a * sample.value as f64;
            rhs[i + 1] += w2 * b * sample.value as f64;
        }
        for j in 0..k - 2 {
            for (p, cp) in [(j, 1.0), (j + 1, -2.0), (j + 2, 1.0)] {
                for (q, cq) in [(j, 1.0), (j + 1, -2.0), (j + 2, 1.0)] {
                    normal[(p, q)] += self.smoothing * cp * cq;
                }
            }
        }
        let Some(profile) = normal.cholesky().map(|c| c.solve(&rhs)) else {
            return false;
        };
        for (n, ((&(i, f), sample), w)) in coordinates
            .iter()
            .zip(self.samples)
            .zip(&self.sqrt_weights)
            .enumerate()
        {
            let model = (1.0 - f) * profile[i] + f * profile[i + 1];
            residuals[n] = w * (model - sample.value as f64);
        }
        let root = self.smoothing.sqrt();
        for j in 0..k - 2 {
            residuals[self.samples.len() + j] =
                root * (profile[j] - 2.0 * profile[j + 1] + profile[j + 2]);
        }
        true
    }
}

/// Median (mean of the middle two for even lengths); NaN when empty.
fn median(mut values: Vec<f64>) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let middle = values.len() / 2;
    let odd = values.len() % 2 == 1;
    let (below, &mut upper, _) = values.select_nth_unstable_by(middle, f64::total_cmp);
    if odd {
        return upper;
    }
    let lower = below.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    0.5 * (lower + upper)
}

/// [`median`] of `f32` values (image math stays in `f32`).
fn median_f32(mut values: Vec<f32>) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let middle = values.len() / 2;
    let odd = values.len() % 2 == 1;
    let (below, &mut upper, _) = values.select_nth_unstable_by(middle, f32::total_cmp);
    if odd {
        return upper;
    }
    let lower = below.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    0.5 * (lower + upper)
}

#[cfg(test)]
mod tests {
    //! A small analytic renderer (ray–sphere through `CameraModel::ray`, supersampled, optical
    //! blur, saturation, Gaussian noise) and the procedures measured against its ground truth.

    use super::*;
    use crate::camera::{Distortion, Intrinsics};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Dim value where rays miss the sphere.
    const BACKGROUND: f64 = 0.02;
    /// LED radiance seen in the mirror: far above saturation, as with real LEDs.
    const LED_RADIANCE: f64 = 30.0;
    /// Sensor noise, image units (of a 0–1 range).
    const NOISE_SIGMA: f64 = 0.002;
    /// Optical blur (Gaussian PSF), pixels.
    const PSF_SIGMA_PX: f64 = 0.8;
    /// Sub-samples per axis per pixel: everywhere, and where a highlight may fall.
    const COARSE: usize = 3;
    const FINE: usize = 16;

    /// 800×600, 1600 px focal length, mild barrel distortion and an off-centre principal point.
    fn camera() -> CameraModel {
        CameraModel {
            intrinsics: Intrinsics {
                fx: 1600.0,
                fy: 1601.0,
                cx: 402.3,
                cy: 297.6,
                skew: 0.0,
            },
            distortion: Distortion {
                k1: -0.08,
                k2: 0.02,
                p1: 0.0004,
                p2: -0.0003,
                k3: 0.0,
            },
            width: 800,
            height: 600,
        }
    }

    /// Dim, smoothly varying surroundings, so the chrome disc stands out from the background.
    fn environment(direction: &Vector3<f64>) -> f64 {
        0.12 + 0.03 * direction.x - 0.02 * direction.y
    }

    /// A LED as the mirror sees it.
    #[derive(Clone, Copy)]
    enum Emitter {
        /// A disc at infinity of this angular radius.
        Distant {
            direction: Unit<Vector3<f64>>,
            angular_radius_rad: f64,
        },
        /// A ball of this radius (a disc facing every ray).
        Near {
            position: Point3<f64>,
            radius_mm: f64,
        },
    }

    impl Emitter {
        /// Angle from a reflected ray at `point` to the emitter's centre, and its angular radius.
        fn offset_and_radius(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> (f64, f64) {
            match self {
                Emitter::Distant {
                    direction,
                    angular_radius_rad,
                } => (ray.angle(direction), *angular_radius_rad),
                Emitter::Near {
                    position,
                    radius_mm,
                } => {
                    let to = position - point;
                    (ray.angle(&to), (radius_mm / to.norm()).asin())
                }
            }
        }

        fn hit(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> bool {
            let (offset, radius) = self.offset_and_radius(point, ray);
            offset < radius
        }
    }

    /// Where a camera ray meets a sphere, with the outward normal.
    fn hit_sphere(
        ray: &Unit<Vector3<f64>>,
        centre: &Point3<f64>,
        radius: f64,
    ) -> Option<(Point3<f64>, Unit<Vector3<f64>>)> {
        let along = ray.dot(&centre.coords);
        let discriminant = along * along - (centre.coords.norm_squared() - radius * radius);
        if discriminant < 0.0 {
            return None;
        }
        let point = Point3::from(ray.as_ref() * (along - discriminant.sqrt()));
        Some((point, Unit::new_normalize(point - centre)))
    }

    /// The pixel box holding the sphere's image with room for the blur, clamped to the image.
    fn region(
        model: &CameraModel,
        centre: &Point3<f64>,
        radius: f64,
    ) -> (usize, usize, usize, usize) {
        let fit = SphereFit {
            centre_mm: *centre,
            radius_mm: radius,
            centre_px: Point2::origin(),
            edge_points: 0,
            rms_px: 0.0,
        };
        let disc = Disc::new(model, &fit, -6.0);
        let w = model.width as usize;
        let xs = disc.pixels.iter().map(|i| i % w);
        let ys = disc.pixels.iter().map(|i| i / w);
        (
            xs.clone().min().unwrap(),
            xs.max().unwrap(),
            ys.clone().min().unwrap(),
            ys.max().unwrap(),
        )
    }

    /// Sensor irradiance: the background plus every sub-sample's excess radiance spread by the
    /// Gaussian PSF onto the pixel centres near it. Blurring before pixel sampling is what
    /// keeps the sub-pixel position of a spot smaller than a pixel, as real optics do.
    struct Sensor {
        width: usize,
        height: usize,
        irradiance: Vec<f64>,
    }

    impl Sensor {
        /// The image of per-pixel (box-filtered) radiance blurred by the PSF inside the region.
        /// Box then blur loses where within a pixel a point source lies, but not where an edge
        /// lies (coverage is linear in its position), so this serves for everything but the
        /// highlights, which [`Sensor::splat`] adds.
        fn blurred(
            model: &CameraModel,
            radiance: &[f64],
            (x0, x1, y0, y1): (usize, usize, usize, usize),
        ) -> Self {
            let w = model.width as usize;
            let reach = (3.5 * PSF_SIGMA_PX).ceil() as i64;
            let kernel: Vec<f64> = (-reach..=reach)
                .map(|d| {
                    (-(d * d) as f64 / (2.0 * PSF_SIGMA_PX * PSF_SIGMA_PX)).exp()
                        / (std::f64::consts::TAU.sqrt() * PSF_SIGMA_PX)
                })
                .collect();
            let at = |img: &[f64], x: i64, y: i64| {
                let x = x.clamp(0, model.width as i64 - 1) as usize;
                let y = y.clamp(0, model.height as i64 - 1) as usize;
                img[y * w + x]
            };
            let mut horizontal = radiance.to_vec();
            for y in y0..=y1 {
                for x in x0..=x1 {
                    horizontal[y * w + x] = (-reach..=reach)
                        .zip(&kernel)
                        .map(|(d, k)| k * at(radiance, x as i64 + d, y as i64))
                        .sum();
                }
            }
            let mut irradiance = horizontal.clone();
            for y in y0..=y1 {
                for x in x0..=x1 {
                    irradiance[y * w + x] = (-reach..=reach)
                        .zip(&kernel)
                        .map(|(d, k)| k * at(&horizontal, x as i64, y as i64 + d))
                        .sum();
                }
            }
            Self {
                width: w,
                height: model.height as usize,
                irradiance,
            }
        }

        /// Adds radiance `excess` over the background, from a sub-sample at `at` covering
        /// `area` pixels.
        fn splat(&mut self, at: Point2<f64>, excess: f64, area: f64) {
            if excess == 0.0 {
                return;
            }
            let reach = (3.5 * PSF_SIGMA_PX).ceil() as i64;
            let scale = excess * area / (std::f64::consts::TAU * PSF_SIGMA_PX * PSF_SIGMA_PX);
            let (cx, cy) = (at.x.round() as i64, at.y.round() as i64);
            for y in (cy - reach).max(0)..=(cy + reach).min(self.height as i64 - 1) {
                for x in (cx - reach).max(0)..=(cx + reach).min(self.width as i64 - 1) {
                    let d2 = (x as f64 - at.x).powi(2) + (y as f64 - at.y).powi(2);
                    self.irradiance[y as usize * self.width + x as usize] +=
                        scale * (-d2 / (2.0 * PSF_SIGMA_PX * PSF_SIGMA_PX)).exp();
                }
            }
        }

        /// Clip at saturation and add noise.
        fn expose(&self, seed: u64) -> GrayImage {
            let mut rng = StdRng::seed_from_u64(seed);
            let pixels = self
                .irradiance
                .iter()
                .map(|v| (v.min(1.0) + NOISE_SIGMA * gaussian(&mut rng)).clamp(0.0, 1.0) as f32)
                .collect();
            GrayImage::new(self.width as u32, self.height as u32, pixels)
        }
    }

    /// The `n`×`n` sub-sample positions of a pixel.
    fn subsamples(x: usize, y: usize, n: usize) -> impl Iterator<Item = Point2<f64>> {
        (0..n * n).map(move |k| {
            Point2::new(
                x as f64 - 0.5 + ((k % n) as f64 + 0.5) / n as f64,
                y as f64 - 0.5 + ((k / n) as f64 + 0.5) / n as f64,
            )
        })
    }

    fn gaussian(rng: &mut StdRng) -> f64 {
        let u: f64 = rng.random::<f64>().max(1e-300);
        let v: f64 = rng.random();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// A chrome sphere: the ambient frame (no LED) and one frame per emitter (`None`: a LED
    /// that stays dark).
    fn render_chrome(
        model: &CameraModel,
        centre: &Point3<f64>,
        radius: f64,
        emitters: &[Option<Emitter>],
        seed: u64,
    ) -> (GrayImage, Vec<GrayImage>) {
        let w = model.width as usize;
        let (x0, x1, y0, y1) = region(model, centre, radius);
        let mirror = |sub: &Point2<f64>| {
            let ray = model.ray(sub);
            hit_sphere(&ray, centre, radius).map(|(p, n)| {
                let reflected = ray.as_ref() - n.as_ref() * (2.0 * ray.dot(&n));
                (p, reflected)
            })
        };
        let shade = |sub: &Point2<f64>, emitter: Option<&Emitter>| match mirror(sub) {
            None => BACKGROUND,
            Some((p, r)) if emitter.is_some_and(|e| e.hit(&p, &r)) => LED_RADIANCE,
            Some((_, r)) => environment(&r),
        };
        let mut radiance = vec![BACKGROUND; (model.width * model.height) as usize];
        let mut centres = vec![None; radiance.len()];
        let coarse_area = 1.0 / (COARSE * COARSE) as f64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                radiance[y * w + x] = subsamples(x, y, COARSE)
                    .map(|sub| shade(&sub, None) * coarse_area)
                    .sum();
                centres[y * w + x] = mirror(&Point2::new(x as f64, y as f64));
            }
        }
        let ambient = Sensor::blurred(model, &radiance, (x0, x1, y0, y1));
        // How far the reflected ray turns from one pixel to the next (between pixel centres on
        // the sphere): beyond a few of these from the LED, a pixel cannot see it and needs no
        // fine sampling.
        let footprint = |x: usize, y: usize| {
            let Some((_, r)) = centres[y * w + x] else {
                return std::f64::consts::PI;
            };
            [(x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)]
                .iter()
                .filter_map(|&(a, b)| centres[b * w + a].map(|(_, s)| r.angle(&s)))
                .fold(0.0, f64::max)
        };
        let fine_area = 1.0 / (FINE * FINE) as f64;
        let images = emitters
            .iter()
            .enumerate()
            .map(|(k, emitter)| {
                let Some(emitter) = emitter else {
                    return ambient.expose(seed + 1 + k as u64);
                };
                let mut sensor = Sensor {
                    width: ambient.width,
                    height: ambient.height,
                    irradiance: ambient.irradiance.clone(),
                };
                for y in y0 + 1..y1 {
                    for x in x0 + 1..x1 {
                        let Some((p, r)) = centres[y * w + x] else {
                            continue;
                        };
                        let (offset, size) = emitter.offset_and_radius(&p, &r);
                        if offset > size + 3.0 * footprint(x, y) {
                            continue;
                        }
                        // Replace this pixel's box-filtered radiance (blurred as if from its
                        // centre) by fine samples that see the LED.
                        sensor.splat(
                            Point2::new(x as f64, y as f64),
                            BACKGROUND - radiance[y * w + x],
                            1.0,
                        );
                        for sub in subsamples(x, y, FINE) {
                            sensor.splat(sub, shade(&sub, Some(emitter)) - BACKGROUND, fine_area);
                        }
                    }
                }
                sensor.expose(seed + 1 + k as u64)
            })
            .collect();
        (ambient.expose(seed), images)
    }

    /// A Lambertian sphere of uniform albedo under the given lights (shading as the library's
    /// light model, which mirrors `sim/src/lights.rs`), with per-light intensities.
    fn render_matte(
        model: &CameraModel,
        centre: &Point3<f64>,
        radius: f64,
        albedo: f64,
        lights: &LightGeometry,
        intensities: &[f64],
        seed: u64,
    ) -> Vec<GrayImage> {
        let (x0, x1, y0, y1) = region(model, centre, radius);
        // The surface under every sub-sample, shared by all lights.
        let mut samples = Vec::new();
        for y in y0..=y1 {
            for x in x0..=x1 {
                for sub in subsamples(x, y, COARSE) {
                    samples.push((sub, hit_sphere(&model.ray(&sub), centre, radius)));
                }
            }
        }
        let area = 1.0 / (COARSE * COARSE) as f64;
        let w = model.width as usize;
        (0..lights.len())
            .map(|k| {
                let mut radiance = vec![BACKGROUND; (model.width * model.height) as usize];
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        radiance[y * w + x] = 0.0;
                    }
                }
                for (sub, hit) in &samples {
                    let pixel = sub.y.round() as usize * w + sub.x.round() as usize;
                    radiance[pixel] += area
                        * match hit {
                            None => BACKGROUND,
                            Some((p, n)) => {
                                let (_, shading) = lights.shading(k, n, Some(p)).unwrap();
                                albedo * intensities[k] * shading.max(0.0)
                            }
                        };
                }
                Sensor::blurred(model, &radiance, (x0, x1, y0, y1)).expose(seed + k as u64)
            })
            .collect()
    }

    /// The nominal object centre all tests use.
    fn object_centre() -> Point3<f64> {
        Point3::new(0.0, 0.0, 500.0)
    }

    /// LEDs on two rings around the viewing axis, `distance_mm` from the object centre at 25°
    /// and 40° off the axis (toward the camera), pointing at the centre as on a dome.
    fn dome(count: usize, distance_mm: f64) -> Vec<Point3<f64>> {
        (0..count)
            .map(|k| {
                let polar = if k % 2 == 0 { 25f64 } else { 40f64 }.to_radians();
                let azimuth = std::f64::consts::TAU * k as f64 / count as f64 + 0.3;
                object_centre()
                    + Vector3::new(
                        polar.sin() * azimuth.cos(),
                        polar.sin() * azimuth.sin(),
                        -polar.cos(),
                    ) * distance_mm
            })
            .collect()
    }

    fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        a.angle(b).to_degrees()
    }

    fn median_of(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn a_sphere_is_located_within_half_a_millimetre_at_half_a_metre() {
        let model = camera();
        let radius = 25.0;
        let mut worst = 0.0f64;
        for (i, centre) in [
            Point3::new(0.0, 0.0, 500.0),
            Point3::new(-70.0, -35.0, 480.0),
            Point3::new(70.0, 40.0, 540.0),
        ]
        .iter()
        .enumerate()
        {
            let (ambient, _) = render_chrome(&model, centre, radius, &[], 10 + i as u64);
            let fit = locate_sphere(&ambient, &model, radius).unwrap();
            let error = (fit.centre_mm - centre).norm();
            let reprojected = model.project(centre).unwrap();
            eprintln!(
                "sphere at {centre:?}: centre error {error:.3} mm, {} edge points, edge RMS {:.3} px, centre_px off by {:.3} px",
                fit.edge_points,
                fit.rms_px,
                (fit.centre_px - reprojected).norm()
            );
            assert!(error < 0.5, "centre {:?} vs {centre:?}", fit.centre_mm);
            assert!(fit.rms_px < 0.1, "edge RMS {}", fit.rms_px);
            assert!(
                (fit.centre_px - reprojected).norm() < 0.05,
                "{:?}",
                fit.centre_px - reprojected
            );
            worst = worst.max(error);
        }
        eprintln!("worst sphere centre error {worst:.3} mm");
    }

    #[test]
    fn distant_light_directions_come_within_a_fifth_of_a_degree() {
        let model = camera();
        let radius = 25.0;
        let directions: Vec<Unit<Vector3<f64>>> = dome(8, 500.0)
            .iter()
            .map(|p| Unit::new_normalize(p - object_centre()))
            .collect();
        let emitters: Vec<Option<Emitter>> = directions
            .iter()
            .map(|&direction| {
                Some(Emitter::Distant {
                    direction,
                    angular_radius_rad: 0.3f64.to_radians(),
                })
            })
            .collect();
        let positions = [
            Point3::new(-40.0, 10.0, 500.0),
            Point3::new(45.0, -20.0, 520.0),
        ];
        let chrome = positions
            .iter()
            .enumerate()
            .map(|(i, centre)| {
                let (ambient, light_images) =
                    render_chrome(&model, centre, radius, &emitters, 100 * i as u64);
                ChromePosition {
                    silhouette: Some(ambient),
                    light_images,
                }
            })
            .collect();
        let input = LightCaptureSet {
            kind: LightKind::Distant,
            chrome,
            chrome_radius_mm: radius,
            matte: None,
            object_centre_mm: object_centre(),
            profile_exponent: 0.0,
            saturation_level: 1.0,
        };
        let report = calibrate_lights(&input, &model).unwrap();
        let errors: Vec<f64> = report
            .calibration
            .lights
            .iter()
            .zip(&directions)
            .map(|(light, truth)| angle_deg(&light.direction, truth))
            .collect();
        let worst = errors.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "distant directions: median error {:.4}°, worst {worst:.4}°, reported spread (median) {:?}°",
            median_of(errors.clone()),
            report.calibration.direction_error_deg
        );
        assert!(worst < 0.2, "errors {errors:?}");
        assert_eq!(report.calibration.kind, LightKind::Distant);
        assert!(!report.intensities_measured);
        assert!(
            report
                .per_light
                .iter()
                .all(|r| r.highlight_positions == [0, 1])
        );
        // Both positions saw the same directions, so their spread is small too.
        assert!(report.calibration.direction_error_deg.unwrap() < 0.2);
    }

    #[test]
    fn a_saturated_highlight_is_centred_to_a_twentieth_of_a_pixel() {
        let model = camera();
        let centre = Point3::new(10.0, -5.0, 500.0);
        let radius = 25.0;
        let led = Point3::new(120.0, -90.0, 90.0);
        let emitter = Emitter::Near {
            position: led,
            radius_mm: 3.0,
        };
        let (ambient, images) = render_chrome(&model, &centre, radius, &[Some(emitter)], 7);
        assert!(images[0].pixels.contains(&1.0), "the highlight saturates");
        let sphere = locate_sphere(&ambient, &model, radius).unwrap();
        let found = locate_highlight(&images[0], &model, &sphere).unwrap();
        // Truth: the surface point whose normal bisects the directions to camera and LED, by
        // bisection along the great circle through the view and LED directions.
        let c = centre.coords;
        let toward = |n: &Vector3<f64>| {
            let p = centre + n * radius;
            let view = (-p.coords).normalize();
            let light = (led - p).normalize();
            (view + light).normalize()
        };
        let mut normal = (toward(&(-c.normalize())) + (-c.normalize())).normalize();
        for _ in 0..100 {
            normal = toward(&normal);
        }
        let truth = model.project(&(centre + normal * radius)).unwrap();
        let error = (found - truth).norm();
        eprintln!("saturated highlight: {error:.4} px from the true reflection point");
        for y in 270..277 {
            let row: Vec<String> = (442..451)
                .map(|x| format!("{:.3}", images[0].get(x, y)))
                .collect();
            eprintln!("{y}: {}", row.join(" "));
        }
        assert!(error < 0.05, "found {found:?}, truth {truth:?}");
    }

    #[test]
    fn a_clipped_spot_under_a_non_gaussian_psf_is_centred_to_three_hundredths_of_a_pixel() {
        // A point source 80× brighter than full scale through a PSF with a wide halo (85 % in
        // σ = 0.8 px, 15 % in σ = 2 px), integrated over each pixel, clipped and noisy, at
        // sub-pixel positions all over a pixel: the profile fit assumes only symmetry.
        let (width, height) = (61usize, 61usize);
        let psf = |d2: f64| {
            [(0.8f64, 0.85f64), (2.0, 0.15)]
                .iter()
                .map(|(s, share)| {
                    share * (-d2 / (2.0 * s * s)).exp() / (std::f64::consts::TAU * s * s)
                })
                .sum::<f64>()
        };
        let disc = Disc {
            width,
            pixels: (0..width * height).collect(),
        };
        let mut rng = StdRng::seed_from_u64(3);
        let mut worst = 0.0f64;
        for _ in 0..12 {
            let truth = Point2::new(30.0 + rng.random::<f64>(), 30.0 + rng.random::<f64>());
            let pixels: Vec<f32> = (0..width * height)
                .map(|i| {
                    let (x, y) = (i % width, i / width);
                    let irradiance: f64 = subsamples(x, y, 8)
                        .map(|s| psf((s - truth).norm_squared()))
                        .sum::<f64>()
                        / 64.0;
                    let value = 0.1 + 400.0 * irradiance + NOISE_SIGMA * gaussian(&mut rng);
                    value.clamp(0.0, 1.0) as f32
                })
                .collect();
            let image = GrayImage::new(width as u32, height as u32, pixels);
            assert!(image.pixels.contains(&1.0), "the spot saturates");
            let found = highlight_in_disc(&image, &disc).unwrap();
            worst = worst.max((found - truth).norm());
        }
        eprintln!("clipped spot, haloed PSF: worst error {worst:.4} px");
        assert!(worst < 0.03, "worst error {worst} px");
    }

    #[test]
    fn a_near_light_is_recovered_from_its_mirror_images_by_reprojection() {
        let model = camera();
        let light = Point3::new(150.0, -260.0, 180.0);
        let spheres: Vec<SphereFit> = [
            Point3::new(-60.0, -40.0, 480.0),
            Point3::new(60.0, -40.0, 520.0),
            Point3::new(0.0, 50.0, 500.0),
        ]
        .iter()
        .map(|&centre_mm| SphereFit {
            centre_mm,
            radius_mm: 25.0,
            centre_px: model.project(&centre_mm).unwrap(),
            edge_points: 0,
            rms_px: 0.0,
        })
        .collect();
        let observed: Vec<(SphereFit, Point2<f64>)> = spheres
            .iter()
            .map(|sphere| {
                let point = mirror_point(sphere, &light);
                // The law of reflection holds there: the normal bisects camera and light.
                let normal = (point - sphere.centre_mm).normalize();
                let bisector =
                    ((-point.coords).normalize() + (light - point).normalize()).normalize();
                assert!(
                    (normal - bisector).norm() < 1e-12,
                    "{normal:?} vs {bisector:?}"
                );
                (*sphere, model.project(&point).unwrap())
            })
            .collect();
        let start = light + Vector3::new(15.0, -10.0, 20.0);
        let (found, rms_px) = refine_near_light(&model, &observed, &start).unwrap();
        assert!((found - light).norm() < 1e-6, "{found:?} vs {light:?}");
        assert!(rms_px < 1e-8, "{rms_px}");
        assert!(matches!(
            refine_near_light(&model, &observed[..1], &start),
            Err(LightCalibrationError::TooFewRays { count: 1 })
        ));
    }

    #[test]
    fn near_lights_are_triangulated_within_two_millimetres_and_intensities_within_a_percent() {
        let model = camera();
        let radius = 25.0;
        let profile_exponent = 1.0;
        let leds = dome(8, 500.0);
        let intensities: Vec<f64> = (0..leds.len())
            .map(|k| 1.0 + 0.08 * (k as f64 * 2.399).sin())
            .collect();
        let emitters: Vec<Option<Emitter>> = leds
            .iter()
            .map(|&position| {
                Some(Emitter::Near {
                    position,
                    radius_mm: 3.0,
                })
            })
            .collect();
        // Four positions spread about 150 mm across and 80 mm in depth.
        let positions = [
            Point3::new(-70.0, -35.0, 480.0),
            Point3::new(70.0, -30.0, 520.0),
            Point3::new(-10.0, 45.0, 540.0),
            Point3::new(40.0, 10.0, 450.0),
        ];
        let chrome = positions
            .iter()
            .enumerate()
            .map(|(i, centre)| {
                let (ambient, light_images) =
                    render_chrome(&model, centre, radius, &emitters, 1000 * i as u64);
                ChromePosition {
                    silhouette: Some(ambient),
                    light_images,
                }
            })
            .collect();
        let truth = LightGeometry::Near {
            positions_mm: leds.clone(),
            axes: leds
                .iter()
                .map(|p| Unit::new_normalize(object_centre() - p))
                .collect(),
            profile_exponent,
            object_centre_mm: object_centre(),
        };
        let matte_radius = 40.0;
        let matte_images = render_matte(
            &model,
            &Point3::new(15.0, -10.0, 510.0),
            matte_radius,
            0.5,
            &truth,
            &intensities,
            77,
        );
        let input = LightCaptureSet {
            kind: LightKind::Near,
            chrome,
            chrome_radius_mm: radius,
            matte: Some(MatteCapture {
                silhouette: None,
                light_images: matte_images,
                radius_mm: matte_radius,
            }),
            object_centre_mm: object_centre(),
            profile_exponent,
            saturation_level: 1.0,
        };
        let report = calibrate_lights(&input, &model).unwrap();
        let calibration = &report.calibration;
        let position_errors: Vec<f64> = calibration
            .lights
            .iter()
            .zip(&leds)
            .map(|(light, truth)| (light.position_mm.unwrap() - truth).norm())
            .collect();
        let direction_errors: Vec<f64> = calibration
            .lights
            .iter()
            .zip(&leds)
            .map(|(light, truth)| angle_deg(&light.direction, &(truth - object_centre())))
            .collect();
        let mean_truth = intensities.iter().sum::<f64>() / intensities.len() as f64;
        let intensity_errors: Vec<f64> = calibration
            .lights
            .iter()
            .zip(&intensities)
            .map(|(light, truth)| (light.intensity / (truth / mean_truth) - 1.0).abs())
            .collect();
        let rms: Vec<f64> = report
            .per_light
            .iter()
            .map(|r| r.triangulation_rms_mm.unwrap())
            .collect();
        let worst = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "near lights at ~500 mm: position error median {:.3} mm, worst {:.3} mm; direction error worst {:.4}°; triangulation RMS worst {:.3} mm; intensity error worst {:.3} %",
            median_of(position_errors.clone()),
            worst(&position_errors),
            worst(&direction_errors),
            worst(&rms),
            100.0 * worst(&intensity_errors)
        );
        assert!(worst(&position_errors) < 2.0, "{position_errors:?}");
        assert!(worst(&intensity_errors) < 0.01, "{intensity_errors:?}");
        assert_eq!(calibration.profile_exponent, Some(profile_exponent));
        assert!(report.intensities_measured);
        for light in &calibration.lights {
            let axis = light.axis.unwrap();
            let to_centre = (object_centre() - light.position_mm.unwrap()).normalize();
            assert!((axis - to_centre).norm() < 1e-9);
        }
    }

    #[test]
    fn intensities_from_a_matte_sphere_with_known_geometry_come_within_a_percent() {
        let model = camera();
        let directions: Vec<Unit<Vector3<f64>>> = dome(12, 500.0)
            .iter()
            .map(|p| Unit::new_normalize(p - object_centre()))
            .collect();
        let intensities: Vec<f64> = (0..directions.len())
            .map(|k| 0.7 + 0.05 * k as f64)
            .collect();
        let geometry = LightGeometry::Distant { directions };
        let centre = Point3::new(-20.0, 15.0, 480.0);
        let images = render_matte(&model, &centre, 40.0, 0.6, &geometry, &intensities, 5);
        let sphere = locate_sphere(&mean_image(&images).unwrap(), &model, 40.0).unwrap();
        let surface = LitSurface::from_sphere(&model, &sphere);
        let found = relative_intensities(&images, &surface, &geometry, 1.0).unwrap();
        let mean = intensities.iter().sum::<f64>() / intensities.len() as f64;
        let worst = found
            .iter()
            .zip(&intensities)
            .map(|(f, t)| (f / (t / mean) - 1.0).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "distant intensities: worst relative error {:.3} %",
            100.0 * worst
        );
        assert!(worst < 0.01, "{found:?}");
        assert!((found.iter().sum::<f64>() / found.len() as f64 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn triangulation_recovers_a_point_and_refuses_parallel_rays() {
        let target = Point3::new(10.0, -20.0, 30.0);
        let rays: Vec<_> = [
            Point3::new(0.0, 0.0, 500.0),
            Point3::new(100.0, 0.0, 480.0),
            Point3::new(0.0, 90.0, 520.0),
        ]
        .iter()
        .map(|o| (*o, Unit::new_normalize(target - o)))
        .collect();
        let (point, rms) = triangulate(&rays).unwrap();
        assert!((point - target).norm() < 1e-9 && rms < 1e-9);
        let parallel = [
            (Point3::new(0.0, 0.0, 0.0), Vector3::z_axis()),
            (Point3::new(1.0, 0.0, 0.0), Vector3::z_axis()),
        ];
        assert!(matches!(
            triangulate(&parallel),
            Err(LightCalibrationError::RaysNearlyParallel { .. })
        ));
        assert!(matches!(
            triangulate(&rays[..1]),
            Err(LightCalibrationError::TooFewRays { count: 1 })
        ));
    }

    #[test]
    fn an_image_without_a_sphere_is_refused() {
        let model = camera();
        let mut rng = StdRng::seed_from_u64(3);
        let noise = GrayImage::new(
            model.width,
            model.height,
            (0..model.width * model.height)
                .map(|_| (BACKGROUND + NOISE_SIGMA * gaussian(&mut rng)) as f32)
                .collect(),
        );
        let error = locate_sphere(&noise, &model, 25.0).unwrap_err();
        assert!(
            matches!(error, LightCalibrationError::NoSphere { .. }),
            "{error}"
        );
        let flat = GrayImage::new(model.width, model.height, vec![0.3; 480_000]);
        assert!(matches!(
            locate_sphere(&flat, &model, 25.0),
            Err(LightCalibrationError::NoSphere { .. })
        ));
    }

    #[test]
    fn a_sphere_cut_by_the_border_is_refused() {
        let model = camera();
        // 150 mm right of the axis at 500 mm: the disc runs past the right edge.
        let (ambient, _) = render_chrome(&model, &Point3::new(125.0, 0.0, 500.0), 25.0, &[], 4);
        let error = locate_sphere(&ambient, &model, 25.0).unwrap_err();
        assert!(
            matches!(
                error,
                LightCalibrationError::SphereTouchesBorder { max_x: 799, .. }
            ),
            "{error}"
        );
        assert!(error.to_string().contains("border"), "{error}");
    }

    #[test]
    fn a_light_without_a_highlight_is_named() {
        let model = camera();
        let radius = 25.0;
        let leds = dome(4, 500.0);
        let mut emitters: Vec<Option<Emitter>> = leds
            .iter()
            .map(|&position| {
                Some(Emitter::Near {
                    position,
                    radius_mm: 3.0,
                })
            })
            .collect();
        // LED 2 is dead.
        emitters[2] = None;
        let chrome: Vec<ChromePosition> = [
            Point3::new(-60.0, 0.0, 500.0),
            Point3::new(60.0, 20.0, 500.0),
        ]
        .iter()
        .enumerate()
        .map(|(i, centre)| {
            let (ambient, light_images) =
                render_chrome(&model, centre, radius, &emitters, 50 * i as u64);
            ChromePosition {
                silhouette: Some(ambient),
                light_images,
            }
        })
        .collect();
        let sphere = locate_sphere(chrome[0].silhouette.as_ref().unwrap(), &model, radius).unwrap();
        assert!(matches!(
            locate_highlight(&chrome[0].light_images[2], &model, &sphere),
            Err(LightCalibrationError::NoHighlight { .. })
        ));
        let input = LightCaptureSet {
            kind: LightKind::Near,
            chrome,
            chrome_radius_mm: radius,
            matte: None,
            object_centre_mm: object_centre(),
            profile_exponent: 1.0,
            saturation_level: 1.0,
        };
        let error = calibrate_lights(&input, &model).unwrap_err();
        assert!(
            matches!(&error, LightCalibrationError::HighlightMissing { light: 2, missing, .. } if missing == &[0, 1]),
            "{error}"
        );
        assert!(error.to_string().contains("light 2"), "{error}");
    }

    /// Times a full 96-light near calibration at 612×512 (three chrome positions and a matte
    /// sphere); a measurement, not an assertion on time. Run with
    /// `cargo test -p calibration --release -- --ignored --nocapture calibration_of_96`.
    #[test]
    #[ignore = "benchmark: renders 384 frames"]
    fn calibration_of_96_lights_at_612_by_512() {
        let model = CameraModel::pinhole(612, 512, 40f64.to_radians());
        let radius = 30.0;
        let leds = dome(96, 500.0);
        let emitters: Vec<Option<Emitter>> = leds
            .iter()
            .map(|&position| {
                Some(Emitter::Near {
                    position,
                    radius_mm: 5.0,
                })
            })
            .collect();
        let chrome = [
            Point3::new(-70.0, -30.0, 500.0),
            Point3::new(70.0, -20.0, 520.0),
            Point3::new(0.0, 60.0, 480.0),
        ]
        .iter()
        .enumerate()
        .map(|(i, centre)| {
            let (ambient, light_images) =
                render_chrome(&model, centre, radius, &emitters, 10_000 * i as u64);
            ChromePosition {
                silhouette: Some(ambient),
                light_images,
            }
        })
        .collect();
        let truth = LightGeometry::Near {
            positions_mm: leds.clone(),
            axes: leds
                .iter()
                .map(|p| Unit::new_normalize(object_centre() - p))
                .collect(),
            profile_exponent: 1.0,
            object_centre_mm: object_centre(),
        };
        let intensities = vec![1.0; leds.len()];
        let matte_images = render_matte(
            &model,
            &Point3::new(0.0, 0.0, 500.0),
            40.0,
            0.5,
            &truth,
            &intensities,
            9,
        );
        let input = LightCaptureSet {
            kind: LightKind::Near,
            chrome,
            chrome_radius_mm: radius,
            matte: Some(MatteCapture {
                silhouette: None,
                light_images: matte_images,
                radius_mm: 40.0,
            }),
            object_centre_mm: object_centre(),
            profile_exponent: 1.0,
            saturation_level: 1.0,
        };
        let started = std::time::Instant::now();
        let report = calibrate_lights(&input, &model).unwrap();
        let elapsed = started.elapsed();
        let errors: Vec<f64> = report
            .calibration
            .lights
            .iter()
            .zip(&leds)
            .map(|(l, t)| (l.position_mm.unwrap() - t).norm())
            .collect();
        eprintln!(
            "96 near lights, 3 chrome positions + matte, 612×512: calibrate_lights took {elapsed:.2?}; position error median {:.2} mm, worst {:.2} mm",
            median_of(errors.clone()),
            errors.iter().copied().fold(0.0, f64::max)
        );
        assert_eq!(report.calibration.lights.len(), 96);
    }

    /// The DiLiGenT ball (`ballPNG`): real images, published light directions, intensities and
    /// ground-truth normals.
    mod diligent {
        use super::*;
        use std::path::{Path, PathBuf};

        fn dataset() -> Option<PathBuf> {
            let dir = PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../shared/data/diligent/ballPNG"
            ));
            if dir.join("filenames.txt").is_file() {
                Some(dir)
            } else {
                eprintln!(
                    "skipped: the DiLiGenT ball is not at {} (copy ballPNG there to run this test)",
                    dir.display()
                );
                None
            }
        }

        /// Rows of whitespace-separated numbers.
        fn table(path: &Path) -> Vec<Vec<f64>> {
            std::fs::read_to_string(path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
                .collect()
        }

        /// The three channels of each light image, 16-bit scaled to 0–1.
        fn channels(dir: &Path) -> [Vec<GrayImage>; 3] {
            let names = std::fs::read_to_string(dir.join("filenames.txt")).unwrap();
            let mut out: [Vec<GrayImage>; 3] = Default::default();
            for name in names.lines().map(str::trim).filter(|n| !n.is_empty()) {
                let path = dir.join(name);
                let rgb = image::open(&path)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                    .to_rgb16();
                let (w, h) = rgb.dimensions();
                for (c, channel) in out.iter_mut().enumerate() {
                    let values: Vec<u16> = rgb.pixels().map(|p| p.0[c]).collect();
                    channel.push(GrayImage::from_u16(w, h, &values));
                }
            }
            out
        }

        fn mask(dir: &Path) -> GrayImage {
            let mask = image::open(dir.join("mask.png")).unwrap().to_luma8();
            let (w, h) = mask.dimensions();
            GrayImage::new(w, h, mask.pixels().map(|p| p.0[0] as f32 / 255.0).collect())
        }

        #[test]
        fn intensities_recovered_from_the_ball_match_the_published_ones() {
            let Some(dir) = dataset() else {
                return;
            };
            let started = std::time::Instant::now();
            let images = channels(&dir);
            let loaded = started.elapsed();
            let (width, height) = (images[0][0].width, images[0][0].height);
            let mask = mask(&dir);
            // Both come in the OpenCV camera frame: the formats crate converts at its boundary.
            let normal_gt =
                formats::diligent::read_normals(&dir.join("Normal_gt.mat"), width, height).unwrap();
            let normals: Vec<Vector3<f64>> = normal_gt
                .iter()
                .enumerate()
                .map(|(i, n)| match mask.pixels[i] > 0.5 {
                    true => Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64),
                    false => Vector3::zeros(),
                })
                .collect();
            let surface = LitSurface::from_normal_map(width, height, &normals);
            let directions: Vec<Unit<Vector3<f64>>> =
                formats::diligent::read_light_directions(&dir.join("light_directions.txt"))
                    .unwrap()
                    .into_iter()
                    .map(Unit::new_normalize)
                    .collect();
            let published = table(&dir.join("light_intensities.txt"));
            assert_eq!(directions.len(), images[0].len());
            let geometry = LightGeometry::Distant { directions };
            let solve_started = std::time::Instant::now();
            for (c, channel_images) in images.iter().enumerate() {
                let found = relative_intensities(channel_images, &surface, &geometry, 1.0).unwrap();
                let truth: Vec<f64> = published.iter().map(|row| row[c]).collect();
                let mean = truth.iter().sum::<f64>() / truth.len() as f64;
                let errors: Vec<f64> = found
                    .iter()
                    .zip(&truth)
                    .map(|(f, t)| (f / (t / mean) - 1.0).abs())
                    .collect();
                let median = median_of(errors.clone());
                let worst = errors.iter().copied().fold(0.0, f64::max);
                let above_2_percent = errors.iter().filter(|&&e| e > 0.02).count();
                eprintln!(
                    "DiLiGenT ball, channel {}: relative intensity error median {:.2} %, max {:.2} % ({above_2_percent} lights above 2 %) over {} lights, {} normal pixels",
                    ["R", "G", "B"][c],
                    100.0 * median,
                    100.0 * worst,
                    found.len(),
                    surface.pixels.len()
                );
                // The published intensities were measured separately (on a white target) and
                // the ball has a weak specular lobe and shadows near the terminator. Measured:
                // medians 0.7–0.9 %; the worst are the four lights within 6° of the view axis,
                // 4–6.3 % low in every channel and with every n·l threshold tried (0.3, 0.6), a
                // systematic difference between ball and target, not noise. Bounds with margin.
                assert!(median < 0.015, "channel {c}: median error {median}");
                assert!(worst < 0.08, "channel {c}: max error {worst}");
            }
            eprintln!(
                "DiLiGenT ball: loading 96 RGB images {:.2?}, intensities for 3 channels {:.2?}",
                loaded,
                solve_started.elapsed()
            );
        }

        #[test]
        fn the_ball_mask_fits_a_sphere_silhouette() {
            let Some(dir) = dataset() else {
                return;
            };
            let mask = mask(&dir);
            // A pinhole so long that the projection is nearly orthographic, as DiLiGenT's is.
            let focal_px = 1e5;
            let model = CameraModel::pinhole(
                mask.width,
                mask.height,
                2.0 * (mask.width as f64 / 2.0 / focal_px).atan(),
            );
            let fit = locate_sphere(&mask, &model, 50.0).unwrap();
            let area = mask.pixels.iter().filter(|&&v| v > 0.5).count() as f64;
            let radius_px = focal_px * 50.0 / fit.centre_mm.z;
            eprintln!(
                "DiLiGenT ball mask: centre ({:.2}, {:.2}) px, radius {radius_px:.2} px (area gives {:.2}), {} edge points, edge RMS {:.3} px",
                fit.centre_px.x,
                fit.centre_px.y,
                (area / std::f64::consts::PI).sqrt(),
                fit.edge_points,
                fit.rms_px
            );
            // A binary mask's staircase edge is good to about a third of a pixel.
            assert!(fit.rms_px < 0.4, "edge RMS {}", fit.rms_px);
            assert!((radius_px - (area / std::f64::consts::PI).sqrt()).abs() < 1.0);
        }
    }
}
