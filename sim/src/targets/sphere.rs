//! Chrome and matte spheres lit by one LED: the LED as the small emitting disc a mirror shows,
//! the sphere's shading, and its image through a lens whose PSF acts before the pixels
//! integrate, so a highlight smaller than a pixel lands where its mirror image lies.

use super::lens::{gaussian_blur, splat_through_psf};
use super::pixels::{CornerRays, angle_between, render_pixels, subsample_offsets};
use crate::lights::{LightModel, LightRig};
use calibration::CameraModel;
use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

/// A chrome pixel away from the LED's reflection takes no highlight samples when its reflected
/// rays miss the LED disc by this many times their own spread across the pixel.
const HIGHLIGHT_CLEARANCE: f64 = 2.0;

/// Sub-samples across the diameter of the LED's mirror image: its position in the image is
/// then resolved to about 1/50 of its size (a few thousandths of a pixel for a 2.5–5 mm LED).
pub const HIGHLIGHT_SAMPLES_ACROSS: f64 = 16.0;

/// Most sub-samples per axis for a highlight pixel: 4096 a pixel, for the few pixels (about a
/// dozen) around the mirror image of a LED.
const MAX_HIGHLIGHT_SAMPLING: usize = 64;

/// What a sphere is made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SphereSurface {
    /// A mirror.
    Chrome {
        /// Share of light reflected (0–1).
        reflectance: f64,
        /// Radiance of the dim uniform surround it reflects, so the disc is visible.
        environment: f64,
    },
    /// A Lambertian diffuser.
    Matte {
        /// Albedo.
        albedo: f64,
    },
}

impl SphereSurface {
    /// A chrome bearing ball in a dim room: polished steel reflects ≈60 %.
    pub const CHROME: SphereSurface = SphereSurface::Chrome {
        reflectance: 0.6,
        environment: 0.2,
    };
    /// A matte white sphere (sand-blasted, painted).
    pub const MATTE: SphereSurface = SphereSurface::Matte { albedo: 0.8 };
}

/// A sphere (centre in the camera frame, mm) lit by LED `led` of `lights`, as a radiance image
/// through an ideal lens (no point spread): each pixel is the mean radiance over its area.
///
/// Chrome: the LED is a disc of `led_radius_mm` facing along its axis (for the distant model, at
/// the direction from the nominal centre, far away with the same angular size), whose radiance
/// makes its irradiance at the object centre the LED's intensity; its mirror image is the
/// highlight. Matte: Lambertian under [`LightRig::incident`]. Beyond the sphere the image is
/// black. `supersampling` is per axis, for the silhouette and matte shading; pixels that may see
/// the LED's mirror image are sampled more finely, as its size demands (see
/// [`HIGHLIGHT_SAMPLES_ACROSS`]).
///
/// A lens's blur must not be applied to this image afterwards where highlights matter: a mirror
/// image smaller than a pixel has lost its position within the pixel once the pixel is
/// integrated. Use [`render_sphere_through_lens`].
#[allow(clippy::too_many_arguments)]
pub fn render_sphere(
    camera: &CameraModel,
    centre_mm: &Point3<f64>,
    radius_mm: f64,
    surface: &SphereSurface,
    lights: &LightRig,
    led: usize,
    led_radius_mm: f64,
    supersampling: u32,
) -> Vec<f32> {
    render_sphere_through_lens(
        camera,
        centre_mm,
        radius_mm,
        surface,
        lights,
        led,
        led_radius_mm,
        supersampling,
        0.0,
    )
}

/// [`render_sphere`] as a real lens images it: the radiance is spread by a Gaussian
/// point-spread function of `psf_sigma_px` before the pixels integrate it, so a highlight
/// smaller than a pixel lands on the sensor where its mirror image lies, to a small fraction of
/// a pixel. The highlight's sub-samples are spread by the exact pixel-integrated PSF; the rest of
/// the image, which varies smoothly or along edges (whose pixel coverage is linear in their
/// position), is blurred after pixel integration, which is equivalent there.
#[allow(clippy::too_many_arguments)]
pub fn render_sphere_through_lens(
    camera: &CameraModel,
    centre_mm: &Point3<f64>,
    radius_mm: f64,
    surface: &SphereSurface,
    lights: &LightRig,
    led: usize,
    led_radius_mm: f64,
    supersampling: u32,
    psf_sigma_px: f64,
) -> Vec<f32> {
    let shader = SphereShader {
        centre: *centre_mm,
        radius: radius_mm,
        surface: *surface,
        lights,
        led: Some(led),
        emitter: Some(LedDisc::new(lights, led, led_radius_mm)),
        include_environment: true,
        ambient_irradiance: 0.0,
    };
    render_sphere_with(camera, &shader, supersampling, psf_sigma_px)
}

/// An LED as a small emitting disc, as a mirror sees it.
#[derive(Debug, Clone, Copy)]
pub(super) enum LedDisc {
    /// Far away in a fixed direction, with the angular size the disc has from the object centre.
    Distant {
        direction: Vector3<f64>,
        cos_angular_radius: f64,
        angular_radius: f64,
        radiance: f64,
    },
    /// At its position, facing along its axis.
    Near {
        position: Point3<f64>,
        axis: Vector3<f64>,
        radius: f64,
        /// Radiance seen along the axis.
        axial_radiance: f64,
        profile_exponent: f64,
    },
}

impl LedDisc {
    /// LED `led` of `lights` as a disc of `radius_mm` whose irradiance at the object centre,
    /// on a surface facing it, is the LED's intensity (photometric-stereo units, where a
    /// mirror of reflectance R shows R × this radiance).
    pub(super) fn new(lights: &LightRig, led: usize, radius_mm: f64) -> Self {
        let source = &lights.leds[led];
        let distance = (source.position - lights.object_centre).norm();
        let radius = radius_mm.max(1e-6);
        match lights.model {
            LightModel::Distant => {
                // A disc of angular radius α and radiance L gives irradiance π L sin²α; the
                // photometric-stereo unit carries the π.
                let sin2 = radius * radius / (radius * radius + distance * distance);
                Self::Distant {
                    direction: lights.direction(led).into_inner(),
                    cos_angular_radius: (1.0 - sin2).sqrt(),
                    angular_radius: sin2.sqrt().asin(),
                    radiance: source.intensity / sin2,
                }
            }
            LightModel::Near { profile_exponent } => Self::Near {
                position: source.position,
                axis: source.axis.normalize(),
                radius,
                // Intensity J(φ) = J₀ cosⁿφ with J₀ = I·d²; radiance J(φ) / (π r² cos φ).
                axial_radiance: source.intensity * distance * distance / (radius * radius),
                profile_exponent,
            },
        }
    }

    /// Radiance seen from `point` along unit direction `ray` (0 when the ray misses the disc).
    fn radiance_along(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> f64 {
        match *self {
            Self::Distant {
                direction,
                cos_angular_radius,
                radiance,
                ..
            } => {
                if ray.dot(&direction) >= cos_angular_radius {
                    radiance
                } else {
                    0.0
                }
            }
            Self::Near {
                position,
                axis,
                radius,
                axial_radiance,
                profile_exponent,
            } => {
                let approach = ray.dot(&axis);
                // The disc emits along its axis: the ray must come at it against the axis.
                if approach >= 0.0 {
                    return 0.0;
                }
                let travel = (position - point).dot(&axis) / approach;
                if travel <= 0.0 {
                    return 0.0;
                }
                let on_plane = point + ray * travel;
                if (on_plane - position).norm_squared() > radius * radius {
                    return 0.0;
                }
                axial_radiance * (-approach).powf(profile_exponent - 1.0)
            }
        }
    }

    /// Angular radius of the disc (its bounding cone) seen from `point`.
    fn angular_radius_from(&self, point: &Point3<f64>) -> f64 {
        match *self {
            Self::Distant { angular_radius, .. } => angular_radius,
            Self::Near {
                position, radius, ..
            } => (radius / (position - point).norm()).min(1.0).asin(),
        }
    }

    /// Angle by which `ray` from `point` misses the disc (negative when it may hit): an
    /// underestimate, using the disc's bounding cone.
    fn angular_gap(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> f64 {
        match *self {
            Self::Distant {
                direction,
                angular_radius,
                ..
            } => angle_between(ray, &direction) - angular_radius,
            Self::Near {
                position, radius, ..
            } => {
                let to_led = position - point;
                let distance = to_led.norm();
                let cone = (radius / distance).min(1.0).asin();
                angle_between(ray, &(to_led / distance)) - cone
            }
        }
    }
}

/// A sphere, its surface and what lights it.
pub(super) struct SphereShader<'a> {
    pub(super) centre: Point3<f64>,
    pub(super) radius: f64,
    pub(super) surface: SphereSurface,
    pub(super) lights: &'a LightRig,
    /// The lit LED, if any.
    pub(super) led: Option<usize>,
    /// The lit LED as chrome mirrors it.
    pub(super) emitter: Option<LedDisc>,
    /// Whether the chrome surround is part of this image (the LED's reflection hides the part
    /// of it behind the LED either way).
    pub(super) include_environment: bool,
    /// Uniform irradiance on a matte sphere besides the LED.
    pub(super) ambient_irradiance: f64,
}

impl SphereShader<'_> {
    /// Where a unit camera ray first meets the sphere: point and outward normal.
    fn hit(&self, ray: &Vector3<f64>) -> Option<(Point3<f64>, Vector3<f64>)> {
        let c = self.centre.coords;
        let along = ray.dot(&c);
        let discriminant = along * along - (c.norm_squared() - self.radius * self.radius);
        if discriminant < 0.0 {
            return None;
        }
        let t = along - discriminant.sqrt();
        if t <= 0.0 {
            return None;
        }
        let point = Point3::from(ray * t);
        Some((point, (point - self.centre) / self.radius))
    }

    /// Radiance along a camera ray without the LED's mirror image: the matte shading, or the
    /// chrome's reflected surround. Smooth over the sphere but for its silhouette.
    fn base_radiance(&self, ray: &Vector3<f64>) -> f64 {
        let Some((point, normal)) = self.hit(ray) else {
            return 0.0;
        };
        match self.surface {
            SphereSurface::Matte { albedo } => {
                let led = self.led.map_or(0.0, |led| {
                    let incident = self.lights.incident(led, &point);
                    incident.irradiance * normal.dot(&incident.direction).max(0.0)
                });
                albedo * (self.ambient_irradiance + led)
            }
            SphereSurface::Chrome {
                reflectance,
                environment,
            } => {
                if self.include_environment {
                    reflectance * environment
                } else {
                    0.0
                }
            }
        }
    }

    /// What the LED's mirror image adds along a camera ray: its radiance less the surround it
    /// hides (0 off the highlight, and always for a matte sphere).
    fn highlight_excess(&self, ray: &Vector3<f64>) -> f64 {
        let (
            SphereSurface::Chrome {
                reflectance,
                environment,
            },
            Some(disc),
        ) = (self.surface, self.emitter)
        else {
            return 0.0;
        };
        let Some((point, normal)) = self.hit(ray) else {
            return 0.0;
        };
        let reflected = ray - normal * (2.0 * ray.dot(&normal));
        let radiance = disc.radiance_along(&point, &reflected);
        if radiance > 0.0 {
            reflectance * (radiance - environment)
        } else {
            0.0
        }
    }

    /// Whether a pixel (centre ray and corner rays) needs more than one sample for
    /// [`SphereShader::base_radiance`]: it straddles the silhouette, or it is matte.
    fn needs_supersampling(&self, centre: &Vector3<f64>, corners: &[Vector3<f64>; 4]) -> bool {
        let distance = self.centre.coords.norm();
        if distance <= self.radius {
            return true;
        }
        let silhouette = (self.radius / distance).asin();
        let to_centre = self.centre.coords / distance;
        let from_centre = angle_between(centre, &to_centre);
        let reach = corners
            .iter()
            .map(|c| angle_between(centre, c))
            .fold(0.0, f64::max);
        if from_centre > silhouette + reach {
            return false;
        }
        if from_centre >= silhouette - reach {
            return true;
        }
        matches!(self.surface, SphereSurface::Matte { .. })
    }

    /// Sub-samples per axis a pixel needs for the LED's mirror image, or `None` where its
    /// reflected rays (centre and corners) provably miss the LED disc: enough that
    /// [`HIGHLIGHT_SAMPLES_ACROSS`] span the mirror image's diameter, and never fewer than
    /// `supersampling`.
    fn highlight_sampling(
        &self,
        centre: &Vector3<f64>,
        corners: &[Vector3<f64>; 4],
        supersampling: usize,
    ) -> Option<usize> {
        let (SphereSurface::Chrome { .. }, Some(disc)) = (self.surface, self.emitter) else {
            return None;
        };
        let reflect = |ray: &Vector3<f64>| {
            self.hit(ray)
                .map(|(point, normal)| (point, ray - normal * (2.0 * ray.dot(&normal))))
        };
        // A pixel on the silhouette, where the reflection swings through large angles within
        // the pixel, takes the ordinary supersampling (a highlight there is a grazing sliver).
        let Some((point, centre_reflected)) = reflect(centre) else {
            return corners
                .iter()
                .any(|c| self.hit(c).is_some())
                .then_some(supersampling);
        };
        let mut spread = 0.0f64;
        let mut gap = disc.angular_gap(&point, &centre_reflected);
        for corner in corners {
            let Some((point, reflected)) = reflect(corner) else {
                return Some(supersampling);
            };
            spread = spread.max(angle_between(&reflected, &centre_reflected));
            gap = gap.min(disc.angular_gap(&point, &reflected));
        }
        if gap > HIGHLIGHT_CLEARANCE * spread {
            return None;
        }
        // The corner rays lie ≈0.71 px from the centre: the reflected rays turn by
        // spread / 0.71 per pixel, and the image of the disc spans its angular diameter over that.
        let per_px = spread / std::f64::consts::FRAC_1_SQRT_2;
        let diameter_px = 2.0 * disc.angular_radius_from(&point) / per_px.max(f64::MIN_POSITIVE);
        let wanted = (HIGHLIGHT_SAMPLES_ACROSS / diameter_px).ceil();
        Some((wanted.min(MAX_HIGHLIGHT_SAMPLING as f64) as usize).max(supersampling))
    }
}

/// Renders a sphere through a lens of Gaussian PSF `psf_sigma_px` (0: ideal lens): the base
/// radiance box-filtered over `supersampling`² sub-samples and then blurred, plus the LED's
/// mirror image from finer sub-samples, each spread by the pixel-integrated PSF from where it
/// lies (see [`render_sphere_through_lens`]).
pub(super) fn render_sphere_with(
    camera: &CameraModel,
    shader: &SphereShader<'_>,
    supersampling: u32,
    psf_sigma_px: f64,
) -> Vec<f32> {
    let base = render_pixels(
        camera,
        supersampling,
        |_, centre, corners| shader.needs_supersampling(centre, corners),
        |_, ray| shader.base_radiance(ray),
    );
    let mut image = gaussian_blur(&base, camera.width, camera.height, psf_sigma_px);
    let supersampling = supersampling.max(1) as usize;
    let corners = CornerRays::new(camera);
    let (w, h) = (camera.width as usize, camera.height as usize);
    // Each highlight pixel's sub-samples that see the LED: (pixel position, excess × area).
    let samples: Vec<(Point2<f64>, f64)> = (0..h)
        .into_par_iter()
        .flat_map_iter(|y| {
            let corners = &corners;
            (0..w).flat_map(move |x| {
                let centre = Point2::new(x as f64, y as f64);
                let centre_ray = camera.ray(&centre).into_inner();
                let n = shader.highlight_sampling(&centre_ray, &corners.of(x, y), supersampling);
                let offsets = n.map(subsample_offsets).unwrap_or_default();
                let area = 1.0 / offsets.len().max(1) as f64;
                offsets.into_iter().filter_map(move |(dx, dy)| {
                    let at = Point2::new(centre.x + dx, centre.y + dy);
                    let excess = shader.highlight_excess(&camera.ray(&at).into_inner());
                    (excess != 0.0).then_some((at, excess * area))
                })
            })
        })
        .collect();
    for (at, energy) in samples {
        splat_through_psf(&mut image, w, h, &at, energy, psf_sigma_px);
    }
    image
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{PI, TAU};

    #[test]
    fn a_mirrored_led_disc_delivers_the_led_intensity_at_the_object_centre() {
        // Integrate the disc's radiance over the directions seen from the object centre: the
        // irradiance on a surface facing the LED must be the LED's intensity (π L Ω in
        // photometric-stereo units, i.e. radiance × solid angle × cos, over π).
        for model in [
            LightModel::Distant,
            LightModel::Near {
                profile_exponent: 1.0,
            },
            LightModel::Near {
                profile_exponent: 3.0,
            },
        ] {
            let lights = LightRig::dome(12, 600.0, 450.0, 40.0).with_model(model);
            let led = 5;
            let disc = LedDisc::new(&lights, led, 4.0);
            let toward = lights.direction(led).into_inner();
            let side = toward.cross(&Vector3::y()).normalize();
            let up = toward.cross(&side);
            // Polar grid around the LED direction out to beyond the disc.
            let max_angle = 1.5 * (4.0f64 / 450.0).atan();
            let (rings, spokes) = (3000, 32);
            let mut irradiance = 0.0;
            for i in 0..rings {
                let theta = (i as f64 + 0.5) / rings as f64 * max_angle;
                let d_theta = max_angle / rings as f64;
                for k in 0..spokes {
                    let phi = (k as f64 + 0.5) / spokes as f64 * TAU;
                    let dir =
                        toward * theta.cos() + (side * phi.cos() + up * phi.sin()) * theta.sin();
                    let solid = theta.sin() * d_theta * TAU / spokes as f64;
                    irradiance +=
                        disc.radiance_along(&lights.object_centre, &dir) * theta.cos() * solid / PI;
                }
            }
            let expected = lights.leds[led].intensity;
            assert!(
                (irradiance / expected - 1.0).abs() < 2e-3,
                "{model:?}: irradiance {irradiance} vs intensity {expected}"
            );
        }
    }
    /// The mirror image of a point light on a sphere (camera at the origin): the surface point
    /// whose normal bisects the directions to the camera and to the light.
    fn mirror_point(centre: &Point3<f64>, radius: f64, light: &Point3<f64>) -> Point3<f64> {
        let mut point = centre + (light - centre).normalize() * radius;
        for _ in 0..100 {
            let normal = ((-point.coords).normalize() + (light - point).normalize()).normalize();
            point = centre + normal * radius;
        }
        point
    }

    #[test]
    fn a_highlight_smaller_than_a_pixel_lands_where_its_mirror_image_lies() {
        // A 2.5 mm LED 450 mm away mirrored by a 30 mm ball at 500 mm is a spot of ≈0.2 px.
        // Blurring after pixel integration put it at the centre of the pixel it fell in (errors
        // up to ~0.4 px); the PSF must act before the pixels integrate.
        let camera = CameraModel::pinhole(800, 600, 0.6);
        let lights = LightRig::dome(8, 500.0, 450.0, 40.0).with_model(LightModel::Near {
            profile_exponent: 1.0,
        });
        let centre = Point3::new(-61.3, 47.9, 523.0);
        let radius = 30.0;
        let surface = SphereSurface::CHROME;
        let SphereSurface::Chrome {
            reflectance,
            environment,
        } = surface
        else {
            unreachable!()
        };
        let w = camera.width as usize;
        for led in 0..lights.leds.len() {
            let expected = camera
                .project(&mirror_point(&centre, radius, &lights.leds[led].position))
                .unwrap();
            let (sharp, blurred) = (
                render_sphere(&camera, &centre, radius, &surface, &lights, led, 2.5, 8),
                render_sphere_through_lens(
                    &camera, &centre, radius, &surface, &lights, led, 2.5, 8, 0.8,
                ),
            );
            // Energy and centroid of the highlight over the surround, in a window around it.
            let moments = |image: &[f32]| {
                let (mut energy, mut x, mut y) = (0.0, 0.0, 0.0);
                for py in expected.y as usize - 8..=expected.y as usize + 8 {
                    for px in expected.x as usize - 8..=expected.x as usize + 8 {
                        let excess =
                            (image[py * w + px] as f64 - reflectance * environment).max(0.0);
                        energy += excess;
                        x += excess * px as f64;
                        y += excess * py as f64;
                    }
                }
                (energy, Point2::new(x / energy, y / energy))
            };
            let (sharp_energy, _) = moments(&sharp);
            let (energy, found) = moments(&blurred);
            assert!(
                (energy / sharp_energy - 1.0).abs() < 1e-3,
                "LED {led}: the PSF changed the highlight's energy {sharp_energy} to {energy}"
            );
            let offset = (found - expected).norm();
            assert!(
                offset < 0.01,
                "LED {led}: highlight at {found:?}, mirror image at {expected:?} ({offset:.4} px)"
            );
        }
    }
}
