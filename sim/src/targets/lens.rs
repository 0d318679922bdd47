//! What the lens does to a sharp image: a separable Gaussian blur, and the exact
//! pixel-integrated Gaussian PSF a single sub-sample is spread by.

use nalgebra::Point2;
use rayon::prelude::*;

/// The PSF is spread over this many standard deviations either side (its tail beyond holds
/// 1e-7 of the energy, far below a saturated highlight's noise).
const PSF_REACH_SIGMAS: f64 = 5.3;

/// Applies a separable Gaussian blur of `sigma_px` to a row-major image, clamping at the border
/// (what defocus and the lens's point-spread do to a sharp image).
pub fn gaussian_blur(image: &[f32], width: u32, height: u32, sigma_px: f64) -> Vec<f32> {
    if sigma_px <= 0.0 {
        return image.to_vec();
    }
    let (w, h) = (width as usize, height as usize);
    let radius = (3.0 * sigma_px).ceil() as i64;
    let kernel: Vec<f32> = {
        let raw: Vec<f64> = (-radius..=radius)
            .map(|k| (-(k * k) as f64 / (2.0 * sigma_px * sigma_px)).exp())
            .collect();
        let sum: f64 = raw.iter().sum();
        raw.iter().map(|k| (k / sum) as f32).collect()
    };
    let mut rows = vec![0.0f32; w * h];
    rows.par_chunks_mut(w)
        .zip(image.par_chunks(w))
        .for_each(|(out, src)| {
            for (x, value) in out.iter_mut().enumerate() {
                *value = kernel
                    .iter()
                    .enumerate()
                    .map(|(k, weight)| {
                        let sx = (x as i64 + k as i64 - radius).clamp(0, w as i64 - 1);
                        weight * src[sx as usize]
                    })
                    .sum();
            }
        });
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        for (k, weight) in kernel.iter().enumerate() {
            let sy = (y as i64 + k as i64 - radius).clamp(0, h as i64 - 1) as usize;
            let src = &rows[sy * w..(sy + 1) * w];
            for (value, s) in out.iter_mut().zip(src) {
                *value += weight * s;
            }
        }
    });
    out
}

/// Adds `energy` (radiance × pixel area) arriving at pixel position `at` to the pixels that a
/// Gaussian PSF of `sigma_px`, integrated over each pixel's area, spreads it onto; with no PSF
/// it falls in the pixel that holds `at`. The PSF is cut off where it drops below 1e-7 of its
/// total (beyond 5.3 σ).
pub(super) fn splat_through_psf(
    image: &mut [f32],
    width: usize,
    height: usize,
    at: &Point2<f64>,
    energy: f64,
    sigma_px: f64,
) {
    let (cx, cy) = (at.x.round() as i64, at.y.round() as i64);
    if sigma_px <= 0.0 {
        if (0..width as i64).contains(&cx) && (0..height as i64).contains(&cy) {
            image[cy as usize * width + cx as usize] += energy as f32;
        }
        return;
    }
    let reach = (PSF_REACH_SIGMAS * sigma_px).ceil() as i64 + 1;
    // Share of the PSF over pixel k along one axis: Φ((k + ½ − a)/σ) − Φ((k − ½ − a)/σ).
    let weights = |centre: i64, a: f64| -> Vec<(i64, f64)> {
        (centre - reach..=centre + reach)
            .map(|k| {
                let upper = normal_cdf((k as f64 + 0.5 - a) / sigma_px);
                let lower = normal_cdf((k as f64 - 0.5 - a) / sigma_px);
                (k, upper - lower)
            })
            .collect()
    };
    let along_x = weights(cx, at.x);
    for (y, wy) in weights(cy, at.y) {
        if !(0..height as i64).contains(&y) {
            continue;
        }
        for &(x, wx) in &along_x {
            if (0..width as i64).contains(&x) {
                image[y as usize * width + x as usize] += (energy * wx * wy) as f32;
            }
        }
    }
}

/// The standard normal cumulative distribution, Φ(z) = ½(1 + erf(z/√2)).
fn normal_cdf(z: f64) -> f64 {
    0.5 * (1.0 + libm::erf(z / std::f64::consts::SQRT_2))
}
