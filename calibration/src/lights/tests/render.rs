//! The analytic renderer the light tests measure against: ray–sphere intersection through
//! [`CameraModel::ray`], supersampled, an optical blur applied before pixel sampling,
//! saturation and Gaussian noise, with exact ground truth.
//!
//! Why it stays here rather than using `sim`'s sphere renderer (`sim::targets`): `sim` depends
//! on `calibration`, so `calibration` cannot depend on it; as a dev-dependency the cycle would
//! compile a second copy of this crate, whose `CameraModel` and `LightGeometry` are not the
//! types these unit tests hold, and would pull the simulator's firmware, serial and async stack
//! into every calibration test build. Nor do the two render the same scene: here a LED is a ball
//! (or a disc at infinity) of fixed, far-above-saturation radiance and the PSF is splatted per
//! sub-sample; `sim` mirrors a disc facing along the LED's axis whose radiance delivers the LED's
//! intensity, with a pixel-integrated PSF. These tests' error bounds were measured under this
//! renderer. The matte shading is not duplicated: it is the library's own
//! [`LightGeometry`]'s. `sim`'s renders are checked against this crate's procedures in
//! `sim/tests/targets.rs`.

use super::super::LightGeometry;
use super::super::sphere::{Disc, SphereFit};
use crate::camera::CameraModel;
use crate::image::GrayImage;
use nalgebra::{Point2, Point3, Unit, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Dim value where rays miss the sphere.
pub(super) const BACKGROUND: f64 = 0.02;
/// LED radiance seen in the mirror: far above saturation, as with real LEDs.
pub(super) const LED_RADIANCE: f64 = 30.0;
/// Sensor noise, image units (of a 0–1 range).
pub(super) const NOISE_SIGMA: f64 = 0.002;
/// Optical blur (Gaussian PSF), pixels.
pub(super) const PSF_SIGMA_PX: f64 = 0.8;
/// Sub-samples per axis per pixel: everywhere, and where a highlight may fall.
pub(super) const COARSE: usize = 3;
pub(super) const FINE: usize = 16;

/// Dim, smoothly varying surroundings, so the chrome disc stands out from the background.
pub(super) fn environment(direction: &Vector3<f64>) -> f64 {
    0.12 + 0.03 * direction.x - 0.02 * direction.y
}

/// A LED as the mirror sees it.
#[derive(Clone, Copy)]
pub(super) enum Emitter {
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
pub(super) fn hit_sphere(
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
pub(super) fn region(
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
pub(super) struct Sensor {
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
pub(super) fn subsamples(x: usize, y: usize, n: usize) -> impl Iterator<Item = Point2<f64>> {
    (0..n * n).map(move |k| {
        Point2::new(
            x as f64 - 0.5 + ((k % n) as f64 + 0.5) / n as f64,
            y as f64 - 0.5 + ((k / n) as f64 + 0.5) / n as f64,
        )
    })
}

pub(super) fn gaussian(rng: &mut StdRng) -> f64 {
    let u: f64 = rng.random::<f64>().max(1e-300);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// A chrome sphere: the ambient frame (no LED) and one frame per emitter (`None`: a LED
/// that stays dark).
pub(super) fn render_chrome(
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
pub(super) fn render_matte(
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
