//! Relative LED intensities from a Lambertian target with known normals: each image divided by
//! the shading its light geometry predicts, combined robustly over pixels and lights.

use super::sphere::{Disc, SphereFit};
use super::{LightCalibrationError, RIM_MARGIN_PX, SATURATION_FRACTION};
use crate::camera::CameraModel;
use crate::image::GrayImage;
use crate::stats::median_f32;
use nalgebra::{Point2, Point3, Unit, Vector3};

/// Shading samples need n·l at least this: near the terminator the Lambertian model fails
/// first (attached shadows, the falloff of rough surfaces) and the ratio is noise-dominated.
pub(super) const MIN_LIT_COS: f64 = 0.3;
/// Fewest lit pixels per light for an intensity.
pub(super) const MIN_LIT_PIXELS: usize = 50;
/// Fewest valid lights per pixel for that pixel's albedo to be estimated.
const MIN_LIGHTS_PER_PIXEL: usize = 3;
/// Rounds of the alternating albedo / intensity medians: the first assumes uniform albedo, the
/// later ones correct for albedo variation; the change after three is below 1e-4.
const INTENSITY_ROUNDS: usize = 3;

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
    pub(super) fn shading(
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
