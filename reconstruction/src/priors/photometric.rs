//! Calibrated photometric stereo: per-pixel surface normals (and albedo) from a [`PsStack`].
//!
//! - [`least_squares`]: Woodham's method. Under a distant light `l` a Lambertian pixel reads
//!   `I = ρ·max(n·l, 0)`; with three or more lights the scaled normal `b = ρn` solves the
//!   linear least-squares problem `min Σ (I_k − b·l_k)²`.
//! - [`robust`]: the same model fitted only to the observations it explains. Attached shadows
//!   (`n·l ≤ 0`, where the model's `max` is not linear), cast shadows (much darker than
//!   predicted) and specular highlights (much brighter) are rejected per pixel by iterated
//!   re-fitting with a robust (MAD) residual scale, so glossy objects and self-shadowing shapes
//!   keep their true normals.
//!
//! - [`diffuse_shares`]: how much of each pixel's light the diffuse model of an estimate
//!   accounts for, the evidence every prior's confidence requires ([`MIN_DIFFUSE_SHARE`]).
//!
//! Normals are unit vectors in the OpenCV camera frame, facing the camera (z < 0), zero outside
//! the mask or where too few observations remain.

use super::preprocess::PsStack;
use calibration::stats::upper_median_f32;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A normal map with its albedo.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalMap {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Unit normals, OpenCV camera frame; zero where none was estimated.
    pub normals: Vec<[f32; 3]>,
    /// Albedo (in the stack's units); zero where no normal was estimated.
    pub albedo: Vec<f32>,
}

/// Settings of [`robust`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustOptions {
    /// Re-fits after the first.
    pub iterations: usize,
    /// An observation is kept while its residual is within this many robust standard
    /// deviations of the model.
    pub threshold_sigma: f32,
    /// Floor of the residual scale, relative to the albedo: keeps noise-free data from
    /// rejecting everything.
    pub scale_floor: f32,
    /// Lights closer than this to the tangent plane (`n·l` below it) are treated as shadowed:
    /// grazing observations are dominated by the attached-shadow boundary.
    pub min_cosine: f32,
    /// Fewest observations a pixel needs for a normal.
    pub min_observations: usize,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            iterations: 4,
            threshold_sigma: 2.5,
            scale_floor: 0.01,
            min_cosine: 0.1,
            min_observations: 6,
        }
    }
}

/// The scaled normal `b = ρn` fitting the observations where `keep` holds, or `None` when
/// they do not determine it.
fn fit(
    values: &[f32],
    lights: &[Vector3<f32>],
    keep: impl Fn(usize) -> bool,
) -> Option<Vector3<f64>> {
    let mut normal_matrix = Matrix3::<f64>::zeros();
    let mut rhs = Vector3::<f64>::zeros();
    let mut count = 0;
    for (k, (&value, light)) in values.iter().zip(lights).enumerate() {
        // A reading of zero (or below, after dark subtraction) is a shadow: it bounds n·l
        // from above but does not measure it, so it is no linear observation.
        if !value.is_finite() || value <= 0.0 || !keep(k) {
            continue;
        }
        let l = light.cast::<f64>();
        normal_matrix += l * l.transpose();
        rhs += l * value as f64;
        count += 1;
    }
    if count < 3 {
        return None;
    }
    // A 3×3 system: Cholesky fails exactly when the kept lights are (nearly) coplanar.
    let b = normal_matrix.cholesky()?.solve(&rhs);
    b.iter().all(|v| v.is_finite()).then_some(b)
}

/// Unit normal and albedo from a scaled normal (which faces the camera, as the lights do).
fn normal_and_albedo(b: &Vector3<f64>) -> ([f32; 3], f32) {
    let albedo = b.norm();
    if albedo <= 1e-12 {
        return ([0.0; 3], 0.0);
    }
    let n = b / albedo;
    ([n.x as f32, n.y as f32, n.z as f32], albedo as f32)
}

/// Runs `per_pixel` over every masked pixel in parallel, with the pixel's observations and
/// its lights ([`PsStack::lights_at`]).
fn map_pixels(
    stack: &PsStack,
    per_pixel: impl Fn(&[f32], &[Vector3<f32>]) -> Option<Vector3<f64>> + Sync,
) -> NormalMap {
    let results: Vec<([f32; 3], f32)> = (0..stack.pixel_count())
        .into_par_iter()
        .map_init(
            || vec![0f32; stack.images.len()],
            |values, i| {
                if !stack.mask[i] {
                    return ([0.0; 3], 0.0);
                }
                for (v, image) in values.iter_mut().zip(&stack.images) {
                    *v = image[i];
                }
                per_pixel(values, &stack.lights_at(i))
                    .map_or(([0.0; 3], 0.0), |b| normal_and_albedo(&b))
            },
        )
        .collect();
    let (normals, albedo) = results.into_iter().unzip();
    NormalMap {
        width: stack.width,
        height: stack.height,
        normals,
        albedo,
    }
}

/// Woodham's least-squares photometric stereo over every unsaturated, unshadowed (non-zero)
/// observation.
pub fn least_squares(stack: &PsStack) -> NormalMap {
    map_pixels(stack, |values, lights| fit(values, lights, |_| true))
}

/// Photometric stereo that rejects shadowed and specular observations per pixel (see the
/// module documentation).
pub fn robust(stack: &PsStack, options: &RobustOptions) -> NormalMap {
    map_pixels(stack, |values, lights| robust_fit(values, lights, options))
}

/// [`robust`]'s fit of one pixel: its scaled normal `b = ρn` from its observations and
/// light directions, or `None` where too few observations remain.
pub fn robust_fit(
    values: &[f32],
    lights: &[Vector3<f32>],
    options: &RobustOptions,
) -> Option<Vector3<f64>> {
    // Start from the middle of the brightness distribution: the darkest observations are
    // the likeliest shadows, the brightest the likeliest highlights.
    let mut sorted: Vec<f32> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.len() < options.min_observations {
        return None;
    }
    sorted.sort_by(f32::total_cmp);
    let (low, high) = (
        sorted[sorted.len() / 4],
        sorted[(sorted.len() * 9 / 10).min(sorted.len() - 1)],
    );
    let mut b = fit(values, lights, |k| values[k] >= low && values[k] <= high)
        .or_else(|| fit(values, lights, |_| true))?;
    let mut residuals = Vec::with_capacity(values.len());
    for _ in 0..options.iterations {
        let albedo = b.norm() as f32;
        if albedo <= 0.0 {
            return None;
        }
        let n = (b / b.norm()).cast::<f32>();
        // Residual scale over the lights the current normal faces.
        residuals.clear();
        residuals.extend(values.iter().zip(lights).filter_map(|(&v, l)| {
            let cosine = n.dot(l);
            (v.is_finite() && cosine > options.min_cosine).then(|| (v - albedo * cosine).abs())
        }));
        let scale = (1.4826 * upper_median_f32(&mut residuals)).max(options.scale_floor * albedo);
        let keep = |k: usize| {
            let cosine = n.dot(&lights[k]);
            cosine > options.min_cosine
                && (values[k] - albedo * cosine).abs() <= options.threshold_sigma * scale
        };
        let kept = (0..values.len())
            .filter(|&k| values[k].is_finite() && keep(k))
            .count();
        if kept < options.min_observations {
            break;
        }
        match fit(values, lights, keep) {
            Some(next) => b = next,
            None => break,
        }
    }
    Some(b)
}

/// Angular error statistics of a normal map against ground truth, over pixels where both
/// have a normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngularError {
    /// Mean, degrees.
    pub mean_deg: f64,
    /// Median, degrees.
    pub median_deg: f64,
    /// Pixels compared.
    pub pixels: usize,
}

/// The least share of a pixel's reflected light the diffuse model must account for before its
/// normal counts as confident ([`diffuse_shares`]): at most half may be highlight. Where more
/// is specular (a metal, which has no diffuse part; a pixel in the middle of a highlight) or
/// nothing was measured (a dark metal pixel that no highlight reached), the shading does not
/// determine the normal: a highlight seen under one LED fixes only the half-vector of that
/// one light, and a learned prior then guesses. Such pixels are left to the rendering term.
pub const MIN_DIFFUSE_SHARE: f32 = 0.5;

/// Per pixel of `stack`, the share of the light it reflected that the diffuse model of
/// `estimate` (its normal and albedo) accounts for: Σₗ min(Iₗ, ρ·max(n·lₗ, 0)) / Σₗ Iₗ over
/// the unsaturated observations, each light from the pixel's own direction
/// ([`PsStack::lights_at`]). 1 for a Lambertian pixel the estimate fits, near 0 where the
/// light is all highlight or the estimate's shading is wrong; 0 where the pixel has no normal
/// or reflected nothing.
pub fn diffuse_shares(stack: &PsStack, estimate: &NormalMap) -> Vec<f32> {
    (0..stack.pixel_count())
        .into_par_iter()
        .map(|i| {
            let values: Vec<f32> = stack.images.iter().map(|image| image[i]).collect();
            let normal = Vector3::from(estimate.normals[i]);
            diffuse_share(&values, &stack.lights_at(i), &normal, estimate.albedo[i])
        })
        .collect()
}

/// [`diffuse_shares`] of one pixel: the share of its unsaturated observations `values` under
/// `lights` that the shading of `normal` and `albedo` accounts for (0 without a normal).
pub fn diffuse_share(
    values: &[f32],
    lights: &[Vector3<f32>],
    normal: &Vector3<f32>,
    albedo: f32,
) -> f32 {
    if *normal == Vector3::zeros() {
        return 0.0;
    }
    let (mut explained, mut total) = (0.0f32, 0.0f32);
    for (&value, light) in values.iter().zip(lights) {
        if !value.is_finite() {
            continue;
        }
        let value = value.max(0.0);
        explained += value.min(albedo * normal.dot(light).max(0.0));
        total += value;
    }
    if total > 0.0 { explained / total } else { 0.0 }
}

/// Compares `estimate` with `truth` (unit normals, zero where unknown).
pub fn angular_error(estimate: &[[f32; 3]], truth: &[[f32; 3]]) -> AngularError {
    let mut errors: Vec<f32> = estimate
        .iter()
        .zip(truth)
        .filter_map(|(e, t)| {
            let (e, t) = (Vector3::from(*e), Vector3::from(*t));
            (e.norm() > 0.5 && t.norm() > 0.5).then(|| {
                e.normalize()
                    .dot(&t.normalize())
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees()
            })
        })
        .collect();
    let pixels = errors.len();
    let mean_deg = errors.iter().map(|&e| e as f64).sum::<f64>() / pixels.max(1) as f64;
    AngularError {
        mean_deg,
        median_deg: upper_median_f32(&mut errors) as f64,
        pixels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Lambertian sphere of albedo 0.7 seen orthographically, under `lights`, optionally with
    /// a cast shadow and a specular lobe.
    fn sphere_stack(lights: &[Vector3<f32>], corrupt: bool) -> (PsStack, Vec<[f32; 3]>) {
        let (w, h) = (48u32, 48u32);
        let mut truth = vec![[0.0f32; 3]; (w * h) as usize];
        let mut mask = vec![false; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let (u, v) = ((x as f32 - 23.5) / 22.0, (y as f32 - 23.5) / 22.0);
                if u * u + v * v < 0.95 {
                    let i = (y * w + x) as usize;
                    truth[i] = [u, v, -(1.0 - u * u - v * v).sqrt()];
                    mask[i] = true;
                }
            }
        }
        let images = lights
            .iter()
            .map(|l| {
                truth
                    .iter()
                    .enumerate()
                    .map(|(i, n)| {
                        let n = Vector3::from(*n);
                        let mut value = 0.7 * n.dot(l).max(0.0);
                        if corrupt {
                            // Something to the right blocks the lights from the right for
                            // the left part of the sphere.
                            if l.x > 0.3 && i % (w as usize) < 20 {
                                value *= 0.1;
                            }
                            // A glossy lobe around the mirror direction.
                            let half = (l - Vector3::new(0.0, 0.0, 1.0)).normalize();
                            value += 1.5 * n.dot(&half).max(0.0).powi(400);
                        }
                        value
                    })
                    .collect()
            })
            .collect();
        let stack = PsStack {
            width: w,
            height: h,
            images,
            lights: lights.to_vec(),
            mask,
            geometry: None,
        };
        (stack, truth)
    }

    #[test]
    fn the_diffuse_share_is_whole_for_a_lambertian_fit_and_small_for_highlights_or_the_dark() {
        let lights = dome();
        let (mut stack, truth) = sphere_stack(&lights, false);
        let fit = robust(&stack, &RobustOptions::default());
        let inside: Vec<usize> = (0..stack.pixel_count())
            .filter(|&i| stack.mask[i])
            .collect();
        let shares = diffuse_shares(&stack, &fit);
        assert!(
            inside.iter().all(|&i| shares[i] > 0.99),
            "a Lambertian sphere"
        );
        // A wrong normal with the right albedo explains less of the light.
        let tilted = NormalMap {
            normals: truth.iter().map(|n| [n[1], n[0], n[2]]).collect(),
            ..fit.clone()
        };
        let centre = (24 * 48 + 30) as usize;
        assert!(diffuse_shares(&stack, &tilted)[centre] < 0.95);
        // A metal pixel: dark under every LED but the one whose highlight it shows.
        let (metal, dark) = (inside[inside.len() / 2], inside[inside.len() / 3]);
        for (k, image) in stack.images.iter_mut().enumerate() {
            image[metal] = if k == 5 { 0.9 } else { 0.0 };
            image[dark] = 0.0;
        }
        let fit = robust(&stack, &RobustOptions::default());
        let shares = diffuse_shares(&stack, &fit);
        assert!(shares[metal] < MIN_DIFFUSE_SHARE, "{}", shares[metal]);
        assert_eq!(shares[dark], 0.0);
        let outside = (0..stack.pixel_count()).find(|&i| !stack.mask[i]).unwrap();
        assert_eq!(shares[outside], 0.0);
    }

    /// 96 lights on a cone toward the camera, within 50° of the view axis.
    fn dome() -> Vec<Vector3<f32>> {
        (0..96)
            .map(|k| {
                let ring = 1 + k / 24;
                let polar = (ring as f32 * 12.0).to_radians();
                let azimuth = (k as f32 * 15.0 + ring as f32 * 7.0).to_radians();
                Vector3::new(
                    polar.sin() * azimuth.cos(),
                    polar.sin() * azimuth.sin(),
                    -polar.cos(),
                )
            })
            .collect()
    }

    #[test]
    fn least_squares_recovers_a_lambertian_sphere_under_96_lights_within_one_degree() {
        let (stack, truth) = sphere_stack(&dome(), false);
        let map = least_squares(&stack);
        let error = angular_error(&map.normals, &truth);
        assert!(error.pixels > 1400, "{error:?}");
        // Attached shadows near the rim bias plain least squares; away from it the fit is exact.
        assert!(error.mean_deg < 1.0, "{error:?}");
        let centre = (24 * 48 + 24) as usize;
        assert!(
            (map.albedo[centre] - 0.7).abs() < 1e-3,
            "{}",
            map.albedo[centre]
        );
    }

    #[test]
    fn the_robust_fit_rejects_cast_shadows_and_highlights_that_bias_least_squares() {
        let (stack, truth) = sphere_stack(&dome(), true);
        let plain = angular_error(&least_squares(&stack).normals, &truth);
        let robust = angular_error(&robust(&stack, &RobustOptions::default()).normals, &truth);
        assert!(
            robust.mean_deg < 0.5 && robust.mean_deg < plain.mean_deg / 4.0,
            "least squares {plain:?}, robust {robust:?}"
        );
    }

    #[test]
    fn coplanar_lights_give_no_normal_instead_of_a_wrong_one() {
        let lights: Vec<Vector3<f32>> = (0..8)
            .map(|k| {
                let a = k as f32;
                Vector3::new(a.cos(), a.sin(), 0.0)
            })
            .collect();
        let (stack, _) = sphere_stack(&lights, false);
        let map = least_squares(&stack);
        assert!(map.normals.iter().all(|n| *n == [0.0; 3]));
    }
}
