//! The whole light calibration: a capture set (chrome sphere positions, optionally a matte
//! sphere) in, the `lights` section of `calibration.toml` and its quality figures out.

use super::geometry::{refine_near_light, reflected_ray, triangulate};
use super::highlight::highlight_in_disc;
use super::intensities::{LightGeometry, LitSurface, relative_intensities};
use super::sphere::{Disc, SphereFit, locate_sphere};
use super::{CaptureImage, LightCalibrationError, RIM_MARGIN_PX, Ray};
use crate::camera::CameraModel;
use crate::file::{CalibratedLight, LightCalibration, LightKind};
use crate::image::GrayImage;
use crate::stats::median;
use nalgebra::{Point2, Point3, Unit, Vector3};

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
    let (chrome_spheres, mut observations) = observe_chrome(input, model, light_count)?;
    let needed = match input.kind {
        LightKind::Distant => 1,
        LightKind::Near => 2,
    };
    let mut lights = Vec::with_capacity(light_count);
    for (light, observed) in observations.iter_mut().enumerate() {
        if observed.rays.len() < needed {
            return Err(LightCalibrationError::HighlightMissing {
                light,
                missing: observed.residual.missing_positions.clone(),
                needed,
            });
        }
        lights.push(match input.kind {
            LightKind::Distant => distant_light(observed),
            LightKind::Near => near_light(observed, &chrome_spheres, input, model)
                .map_err(|e| e.for_light(light))?,
        });
    }
    let matte_sphere = match &input.matte {
        Some(matte) => Some(measure_intensities(matte, &mut lights, input, model)?),
        None => None,
    };
    let per_light: Vec<LightResidual> = observations.into_iter().map(|o| o.residual).collect();
    let spreads: Vec<f64> = per_light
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
        per_light,
    })
}

/// What the chrome positions show of one light.
struct LightObservations {
    /// The reflected ray of each highlight.
    rays: Vec<Ray>,
    /// (chrome position, highlight pixel) of each highlight, for the reprojection refinement.
    highlights: Vec<(usize, Point2<f64>)>,
    /// The quality figures so far (positions with and without a highlight).
    residual: LightResidual,
}

/// The chrome sphere at every position, and per light the highlights it shows there. A light
/// without a highlight at a position is noted, not an error.
fn observe_chrome(
    input: &LightCaptureSet,
    model: &CameraModel,
    light_count: usize,
) -> Result<(Vec<SphereFit>, Vec<LightObservations>), LightCalibrationError> {
    let mut chrome_spheres = Vec::with_capacity(input.chrome.len());
    let mut observations: Vec<LightObservations> = (0..light_count)
        .map(|_| LightObservations {
            rays: Vec::new(),
            highlights: Vec::new(),
            residual: LightResidual {
                highlight_positions: Vec::new(),
                missing_positions: Vec::new(),
                direction_spread_deg: None,
                triangulation_rms_mm: None,
                reprojection_rms_px: None,
            },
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
            let observed = &mut observations[light];
            match highlight_in_disc(image, &disc) {
                Ok(pixel) => {
                    observed.rays.push(reflected_ray(model, &sphere, &pixel));
                    observed.highlights.push((position, pixel));
                    observed.residual.highlight_positions.push(position);
                }
                Err(LightCalibrationError::NoHighlight { .. }) => {
                    observed.residual.missing_positions.push(position);
                }
                Err(e) => return Err(e.in_image(CaptureImage::ChromeLight { position, light })),
            }
        }
        chrome_spheres.push(sphere);
    }
    Ok((chrome_spheres, observations))
}

/// A distant light: the mean of its reflected directions, with their spread where there are
/// two or more.
fn distant_light(observed: &mut LightObservations) -> CalibratedLight {
    let rays = &observed.rays;
    let sum: Vector3<f64> = rays.iter().map(|(_, d)| d.into_inner()).sum();
    let direction = Unit::new_normalize(sum);
    if rays.len() > 1 {
        observed.residual.direction_spread_deg = rays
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

/// A near light: the closest point of its reflected rays, refined by the highlights'
/// reprojection error; pointing at the nominal object centre.
fn near_light(
    observed: &mut LightObservations,
    chrome_spheres: &[SphereFit],
    input: &LightCaptureSet,
    model: &CameraModel,
) -> Result<CalibratedLight, LightCalibrationError> {
    let (start, rms) = triangulate(&observed.rays)?;
    observed.residual.triangulation_rms_mm = Some(rms);
    let highlights: Vec<(SphereFit, Point2<f64>)> = observed
        .highlights
        .iter()
        .map(|&(position, pixel)| (chrome_spheres[position], pixel))
        .collect();
    let (position, reprojection) = refine_near_light(model, &highlights, &start)?;
    observed.residual.reprojection_rms_px = Some(reprojection);
    let direction = (position - input.object_centre_mm).normalize();
    Ok(CalibratedLight {
        direction,
        position_mm: Some(position),
        axis: Some(-direction),
        intensity: 1.0,
        intensity_rgb: None,
    })
}

/// Sets each light's intensity from the matte sphere under the calibrated geometry; returns
/// the located matte sphere.
fn measure_intensities(
    matte: &MatteCapture,
    lights: &mut [CalibratedLight],
    input: &LightCaptureSet,
    model: &CameraModel,
) -> Result<SphereFit, LightCalibrationError> {
    let sphere = silhouette_of(
        matte.silhouette.as_ref(),
        &matte.light_images,
        model,
        matte.radius_mm,
    )
    .map_err(|e| e.in_image(CaptureImage::MatteSilhouette))?;
    let surface = LitSurface::from_sphere(model, &sphere);
    let geometry = geometry_of(lights, input);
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
    Ok(sphere)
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
pub(super) fn mean_image(images: &[GrayImage]) -> Result<GrayImage, LightCalibrationError> {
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
