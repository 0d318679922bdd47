//! Radiometric calibration: what a sample value means in light, which photometric stereo needs
//! and geometric calibration ignores.
//!
//! - **Response** ([`calibrate_response`]): a static scene imaged at several exposures. A linear
//!   sensor's signal above black doubles when the exposure doubles; the ratios of the samples of
//!   one pixel across exposures therefore pin down the inverse response `g` (code → relative
//!   light) wherever it is not linear (a webcam's gamma, an sRGB-like curve, a knee). The fit is
//!   linear least squares on the ratio equations `g(u_k)·t_(k+1)/t_k = g(u_(k+1))`, with `g`
//!   piecewise linear on evenly spaced knots, `g(0) = 0`, `g(1) = 1`, and a little curvature
//!   penalty. The largest departure of `g` from the identity is the linearity figure; below
//!   the tolerance the camera is recorded as linear and frames are used as they are.
//! - **Flat-field** ([`calibrate_flat_field`]): a uniform target (a diffuser over the lens, an
//!   evenly lit white card filling the view) imaged, its linear signal fitted by a smooth
//!   polynomial in the image coordinates (vignetting and pixel-response shading are smooth; the
//!   fit averages the noise away), normalised to 1 at the image centre. Frames are divided by it.
//! - **LED drift** ([`DriftReference`]): the level of a static reference region (a white tile
//!   beside the turntable, in view, lit by every LED) under each LED when the intensities were
//!   calibrated. Every frame of a scan shows that region again under its LED, so each frame is
//!   its own repeat of the reference: its level over the recorded one is the LED's drift
//!   (warm-up, ageing, driver temperature) at that moment, and the frame is divided by it.
//! - **Ambient** ([`ambient_level`]): what a dark frame (every LED off) holds above the black
//!   level. The dark frame is subtracted anyway; a high level still means shot noise and a bias
//!   wherever the room light changes between the dark and the lit frames, so it is reported.
//!
//! Values here are fractions of full scale (0–1) unless said otherwise; images are row-major.

use crate::image::GrayImage;
use crate::stats::{upper_median, upper_median_f32};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Why a radiometric calibration could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RadiometryError {
    /// The inputs cannot give the calibration; the message says which input and why.
    #[error("{0}")]
    Input(String),
}

fn input(message: impl Into<String>) -> RadiometryError {
    RadiometryError::Input(message.into())
}

/// The radiometric section of `calibration.toml`: each part is absent until its step has run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RadiometricCalibration {
    /// The camera's response (`rig calibrate response`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub response: Option<ResponseCalibration>,
    /// The flat-field (`rig calibrate flat-field`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat_field: Option<FlatField>,
    /// The LED drift reference (`rig calibrate drift`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftReference>,
    /// A dark frame whose ambient level exceeds this fraction of the view's median lit signal
    /// is warned about; [`DEFAULT_AMBIENT_WARN_RATIO`] when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient_warn_ratio: Option<f64>,
}

/// Ambient light above 2 % of the lit signal: the dark frame removes its mean, not its noise or
/// its changes during the view.
pub const DEFAULT_AMBIENT_WARN_RATIO: f64 = 0.02;

/// The camera's response: the black level and, when the camera is not linear, its inverse
/// response curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResponseCalibration {
    /// The sample value with no light (the dark frame's mean), fraction of full scale.
    pub black_level: f64,
    /// The inverse response `g` at evenly spaced codes `u = i / (n − 1)`, where
    /// `u = (value − black) / (1 − black)`: relative light, `g(0) = 0`, `g(1) = 1`. Empty: the
    /// camera is linear within `linear_tolerance` and frames are used as they are.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub inverse: Vec<f64>,
    /// Largest `|g(u) − u|` of the fitted curve: the departure from linearity, fraction of full
    /// scale (the linearity check's figure).
    pub nonlinearity: f64,
    /// The tolerance the linearity check used.
    pub linear_tolerance: f64,
    /// RMS relative error of the exposure ratios reproduced by the curve (by the identity when
    /// recorded as linear).
    pub ratio_rms: f64,
    /// Different exposures in the series (images at one exposure are averaged).
    pub exposures: usize,
    /// Ratio equations the fit used.
    pub equations: usize,
}

impl ResponseCalibration {
    /// A linear camera with this black level.
    pub fn linear(black_level: f64) -> Self {
        Self {
            black_level,
            inverse: Vec::new(),
            nonlinearity: 0.0,
            linear_tolerance: 0.0,
            ratio_rms: 0.0,
            exposures: 0,
            equations: 0,
        }
    }

    /// Whether frames are used as they are (apart from the black level).
    pub fn is_linear(&self) -> bool {
        self.inverse.len() < 2
    }

    /// The inverse response at code `u` (0 at black, 1 at full scale), extended linearly
    /// beyond both ends (noise below black averages out instead of being clipped).
    pub fn inverse_at(&self, u: f64) -> f64 {
        if self.is_linear() {
            return u;
        }
        piecewise_linear(&self.inverse, u)
    }

    /// The linear signal above black of a sample value (both fractions of full scale): a
    /// linear camera's `value − black`.
    pub fn signal(&self, value: f64) -> f64 {
        let span = 1.0 - self.black_level;
        span * self.inverse_at((value - self.black_level) / span)
    }

    /// [`signal`](Self::signal) of every 16-bit value, for per-pixel use.
    pub fn table_u16(&self) -> Vec<f32> {
        (0..=u16::MAX)
            .map(|v| self.signal(v as f64 / 65535.0) as f32)
            .collect()
    }
}

/// The read-noise floor of the response fit's noise model, as a fraction of full-scale light:
/// a few electrons of read noise on a well of some ten thousand.
const NOISE_FLOOR: f64 = 1e-3;

/// Evaluates knots at evenly spaced abscissae over 0–1, extending the end segments.
fn piecewise_linear(knots: &[f64], u: f64) -> f64 {
    let segments = knots.len() - 1;
    let position = u * segments as f64;
    let i = (position.floor().max(0.0) as usize).min(segments - 1);
    let f = position - i as f64;
    knots[i] + f * (knots[i + 1] - knots[i])
}

/// The hat-function weights of `u` on `segments` evenly spaced segments: (knot, weight) pairs.
fn hat_weights(segments: usize, u: f64) -> [(usize, f64); 2] {
    let position = u.clamp(0.0, 1.0) * segments as f64;
    let i = (position.floor() as usize).min(segments - 1);
    let f = position - i as f64;
    [(i, 1.0 - f), (i + 1, f)]
}

/// One image of an exposure series: a static scene, only the exposure changing.
#[derive(Debug, Clone, Copy)]
pub struct ExposureImage<'a> {
    /// Exposure time (any unit; only ratios count).
    pub exposure: f64,
    /// The image as sampled, fraction of full scale (not dark-subtracted).
    pub image: &'a GrayImage,
}

/// Settings of [`calibrate_response`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResponseOptions {
    /// Knots of the curve (segments + 1).
    pub knots: usize,
    /// A camera whose curve departs from the identity by less than this (fraction of full
    /// scale) is recorded as linear.
    pub linear_tolerance: f64,
    /// Weight of the curvature penalty relative to the data.
    pub smoothness: f64,
    /// Pixels sampled (on an even grid).
    pub max_pixels: usize,
    /// Codes above this (fraction of the range above black) are taken as clipped.
    pub clip_above: f64,
    /// Codes below this (fraction of the range above black) are too close to black to carry a
    /// ratio: a processed output clips the read noise there, biasing the codes upward, and an
    /// encoded code this low stands for almost no light.
    pub floor: f64,
}

impl Default for ResponseOptions {
    fn default() -> Self {
        Self {
            knots: 33,
            linear_tolerance: 0.005,
            smoothness: 1e-3,
            max_pixels: 6000,
            clip_above: 0.985,
            floor: 0.05,
        }
    }
}

/// Fits the camera's inverse response from an exposure series of a static scene whose pixels
/// span dark to bright (a matte sphere, a grey ramp, a textured card), taken with a `black_level`
/// measured from a dark frame (lens capped or lights off), fraction of full scale.
///
/// Exposures should step by a factor of about 1.5–2 and reach from the brightest pixels nearly
/// clipping to all of them below a tenth of full scale. Take several images at each exposure
/// (4 or more): they are averaged, and the curve's error falls with the noise's variance.
pub fn calibrate_response(
    series: &[ExposureImage<'_>],
    black_level: f64,
    options: &ResponseOptions,
) -> Result<ResponseCalibration, RadiometryError> {
    let (width, height) = check_series(series, black_level)?;
    let groups = exposure_groups(series)?;
    let averaged = average_groups(series, &groups, width, height);
    let knots = options.knots.max(3);
    let segments = knots - 1;
    let (rows, coverage) =
        ratio_equations(&averaged, width, height, black_level, options, segments);
    if rows.len() < 4 * knots {
        return Err(input(format!(
            "the series gives only {} usable sample pairs (pixels neither black nor clipped in \
             two consecutive exposures); image a scene with more mid-tones, or add exposures",
            rows.len()
        )));
    }
    let system = RatioSystem::new(&rows, &coverage, segments, options.smoothness);
    let raw = system.robust_fit()?;
    let inverse = normalised_inverse(&raw, segments)?;
    let nonlinearity = inverse
        .iter()
        .enumerate()
        .map(|(m, &g)| (g - m as f64 / segments as f64).abs())
        .fold(0.0, f64::max);
    let linear = nonlinearity < options.linear_tolerance;
    let ratio_rms = ratio_rms(&rows, |u: f64| match linear {
        true => u,
        false => piecewise_linear(&inverse, u),
    });
    Ok(ResponseCalibration {
        black_level,
        inverse: if linear { Vec::new() } else { inverse },
        nonlinearity,
        linear_tolerance: options.linear_tolerance,
        ratio_rms,
        exposures: groups.len(),
        equations: rows.len(),
    })
}

/// The image size of a series, once it has three or more images of one size with positive
/// exposures and the black level is plausible.
fn check_series(
    series: &[ExposureImage<'_>],
    black_level: f64,
) -> Result<(u32, u32), RadiometryError> {
    if series.len() < 3 {
        return Err(input(format!(
            "an exposure series needs at least 3 images at different exposures, got {}",
            series.len()
        )));
    }
    if !(0.0..0.5).contains(&black_level) {
        return Err(input(format!(
            "black level {black_level} is not a fraction of full scale below 0.5"
        )));
    }
    let (width, height) = (series[0].image.width, series[0].image.height);
    for (i, shot) in series.iter().enumerate() {
        if !(shot.exposure.is_finite() && shot.exposure > 0.0) {
            return Err(input(format!(
                "image {} has exposure {}, which is not positive",
                i + 1,
                shot.exposure
            )));
        }
        if (shot.image.width, shot.image.height) != (width, height) {
            return Err(input(format!(
                "image {} is {}×{}, image 1 {width}×{height}",
                i + 1,
                shot.image.width,
                shot.image.height
            )));
        }
    }
    Ok((width, height))
}

/// The series' images grouped by exposure (equal within 0.1 %), in rising exposure: three or
/// more groups, each at least 5 % above the one before.
fn exposure_groups(
    series: &[ExposureImage<'_>],
) -> Result<Vec<(f64, Vec<usize>)>, RadiometryError> {
    let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
    for (i, shot) in series.iter().enumerate() {
        match groups
            .iter_mut()
            .find(|(t, _)| (shot.exposure / *t - 1.0).abs() < 1e-3)
        {
            Some((_, members)) => members.push(i),
            None => groups.push((shot.exposure, vec![i])),
        }
    }
    groups.sort_by(|a, b| a.0.total_cmp(&b.0));
    if groups.len() < 3 {
        return Err(input(format!(
            "the {} images have {} different exposure(s); the series needs at least 3",
            series.len(),
            groups.len()
        )));
    }
    for pair in groups.windows(2) {
        let ((a, first), (b, second)) = (&pair[0], &pair[1]);
        if b / a < 1.05 {
            return Err(input(format!(
                "images {} and {} have exposures {a} and {b}: the series needs exposures at \
                 least 5 % apart (or equal, to be averaged)",
                first[0] + 1,
                second[0] + 1
            )));
        }
    }
    Ok(groups)
}

/// The mean image of each exposure group. Images at the same exposure are averaged: the fit's
/// bias (noise in the codes bends the curve, as errors in the variables of any regression) falls
/// with the noise's variance.
fn average_groups(
    series: &[ExposureImage<'_>],
    groups: &[(f64, Vec<usize>)],
    width: u32,
    height: u32,
) -> Vec<(f64, Vec<f32>)> {
    groups
        .iter()
        .map(|(t, members)| {
            let mut mean = vec![0f32; width as usize * height as usize];
            for &m in members {
                for (s, v) in mean.iter_mut().zip(&series[m].image.pixels) {
                    *s += v / members.len() as f32;
                }
            }
            (*t, mean)
        })
        .collect()
}

/// One ratio equation g(u_a)·r − g(u_b) = 0: the codes (fraction of the range above black) of
/// one pixel at exposures a < b, and r = t_b / t_a.
type RatioRow = (f64, f64, f64);

/// The ratio equations of pixels on an even grid (about `options.max_pixels` of them) for
/// exposures one and two steps apart, leaving out codes below the floor or above the clip, with
/// the coverage of each knot (the hat weights of the codes that reach it).
fn ratio_equations(
    averaged: &[(f64, Vec<f32>)],
    width: u32,
    height: u32,
    black_level: f64,
    options: &ResponseOptions,
    segments: usize,
) -> (Vec<RatioRow>, Vec<f64>) {
    let span = 1.0 - black_level;
    let pixels = width as usize * height as usize;
    let stride = ((pixels as f64 / options.max_pixels.max(1) as f64)
        .sqrt()
        .ceil() as usize)
        .max(1);
    let mut rows: Vec<RatioRow> = Vec::new();
    let mut coverage = vec![0.0f64; segments + 1];
    for y in (stride / 2..height as usize).step_by(stride) {
        for x in (stride / 2..width as usize).step_by(stride) {
            let i = y * width as usize + x;
            for step in 1..=2 {
                for pair in averaged.windows(step + 1) {
                    let ((ta, a), (tb, b)) = (&pair[0], &pair[step]);
                    let ua = (a[i] as f64 - black_level) / span;
                    let ub = (b[i] as f64 - black_level) / span;
                    if ua < options.floor || ub > options.clip_above || ub <= ua {
                        continue;
                    }
                    for u in [ua, ub] {
                        for (knot, w) in hat_weights(segments, u) {
                            coverage[knot] += w;
                        }
                    }
                    rows.push((ua, ub, tb / ta));
                }
            }
        }
    }
    (rows, coverage)
}

/// The ratio equations as a linear least-squares problem in the curve's knot values. They fix
/// the curve's shape but not its scale, which is pinned at the best covered knot of the upper
/// half (g there = 1, rescaled to g(1) = 1 at the end): pinning g(1) itself would let a code
/// range the scene never reaches bend the whole curve. g(0) is pinned at 0.
struct RatioSystem<'a> {
    rows: &'a [RatioRow],
    segments: usize,
    /// The knot whose value is pinned at 1.
    pinned: usize,
    /// √weight of the curvature penalty, scaled to the data so its weight does not depend on
    /// the pixel count.
    penalty: f64,
}

impl<'a> RatioSystem<'a> {
    fn new(rows: &'a [RatioRow], coverage: &[f64], segments: usize, smoothness: f64) -> Self {
        let pinned = (segments / 2..segments)
            .max_by(|&a, &b| coverage[a].total_cmp(&coverage[b]))
            .unwrap_or(segments - 1);
        Self {
            rows,
            segments,
            pinned,
            penalty: (smoothness * rows.len() as f64 / segments as f64).sqrt(),
        }
    }

    /// The pinned knots and their values.
    fn fixed(&self) -> [(usize, f64); 2] {
        [(0, 0.0), (self.pinned, 1.0)]
    }

    /// The unknown's column of a knot; `None` for the pinned ones.
    fn column(&self, knot: usize) -> Option<usize> {
        match knot {
            0 => None,
            k if k == self.pinned => None,
            k if k < self.pinned => Some(k - 1),
            k => Some(k - 2),
        }
    }

    /// Two passes. First, weights from the codes; second, from the light the first pass gives
    /// them (shot noise grows as √light plus a read-noise floor, and an encoded code can stand
    /// for very little light), without the rows the first pass puts beyond 4σ.
    fn robust_fit(&self) -> Result<Vec<f64>, RadiometryError> {
        let gaps =
            || input("the exposure series does not constrain the response: its codes leave gaps");
        let first = self
            .solve(&|_, ub, _| 1.0 / ub.max(0.01).sqrt())
            .ok_or_else(gaps)?;
        let sigma = |curve: &[f64], ua: f64, ub: f64, ratio: f64| {
            let (ga, gb) = (
                piecewise_linear(curve, ua).max(0.0),
                piecewise_linear(curve, ub).max(0.0),
            );
            (ratio * ratio * (ga + NOISE_FLOOR) + gb + NOISE_FLOOR).sqrt()
        };
        let residual = |curve: &[f64], ua: f64, ub: f64, ratio: f64| {
            (piecewise_linear(curve, ua) * ratio - piecewise_linear(curve, ub))
                / sigma(curve, ua, ub, ratio)
        };
        let mut absolute: Vec<f64> = self
            .rows
            .iter()
            .map(|&(ua, ub, ratio)| residual(&first, ua, ub, ratio).abs())
            .collect();
        let scale = (upper_median(&mut absolute) * 1.4826).max(1e-12);
        self.solve(
            &|ua, ub, ratio| match residual(&first, ua, ub, ratio).abs() > 4.0 * scale {
                true => 0.0,
                false => 1.0 / sigma(&first, ua, ub, ratio),
            },
        )
        .ok_or_else(gaps)
    }

    /// The knot values minimising the weighted ratio equations plus the curvature penalty
    /// (which, where the scene has no codes, continues the curve linearly); `None` when the
    /// equations leave the curve undetermined.
    fn solve(&self, weight: &dyn Fn(f64, f64, f64) -> f64) -> Option<Vec<f64>> {
        let segments = self.segments;
        let fixed = self.fixed();
        let unknowns = segments - 1;
        let mut normal = DMatrix::<f64>::zeros(unknowns, unknowns);
        let mut rhs = DVector::<f64>::zeros(unknowns);
        let mut add_row = |coefficients: &[(usize, f64)]| {
            let mut target = 0.0;
            for &(knot, w) in coefficients {
                if let Some(&(_, value)) = fixed.iter().find(|(k, _)| *k == knot) {
                    target -= w * value;
                }
            }
            for &(k1, w1) in coefficients {
                let Some(c1) = self.column(k1) else { continue };
                rhs[c1] += w1 * target;
                for &(k2, w2) in coefficients {
                    if let Some(c2) = self.column(k2) {
                        normal[(c1, c2)] += w1 * w2;
                    }
                }
            }
        };
        for &(ua, ub, ratio) in self.rows {
            let weight = weight(ua, ub, ratio);
            if weight == 0.0 {
                continue;
            }
            let [(a0, wa0), (a1, wa1)] = hat_weights(segments, ua);
            let [(b0, wb0), (b1, wb1)] = hat_weights(segments, ub);
            add_row(&[
                (a0, wa0 * ratio * weight),
                (a1, wa1 * ratio * weight),
                (b0, -wb0 * weight),
                (b1, -wb1 * weight),
            ]);
        }
        let penalty = self.penalty;
        for m in 1..segments {
            add_row(&[(m - 1, penalty), (m, -2.0 * penalty), (m + 1, penalty)]);
        }
        let solution = normal
            .clone()
            .cholesky()
            .map(|c| c.solve(&rhs))
            .or_else(|| normal.lu().solve(&rhs))?;
        Some(
            (0..=segments)
                .map(|k| match self.column(k) {
                    Some(c) => solution[c],
                    None => fixed.iter().find(|(f, _)| *f == k).map_or(0.0, |f| f.1),
                })
                .collect(),
        )
    }
}

/// The fitted knot values scaled to g(1) = 1 and made non-decreasing (a dip of up to 0.01 is
/// noise); an error where the curve does not rise or falls by more.
fn normalised_inverse(raw: &[f64], segments: usize) -> Result<Vec<f64>, RadiometryError> {
    let top = raw[segments];
    if !(top.is_finite() && top > 0.0) {
        return Err(input(
            "the fitted response does not rise to full scale: the scene or its lighting changed \
             during the series, or the exposures are not the ones given",
        ));
    }
    let mut inverse: Vec<f64> = raw.iter().map(|g| g / top).collect();
    if let Some(m) = (1..=segments).find(|&m| inverse[m] < inverse[m - 1] - 0.01) {
        return Err(input(format!(
            "the fitted response falls between codes {:.3} and {:.3}: the scene or its lighting \
             changed during the series, or the exposures are not the ones given",
            (m - 1) as f64 / segments as f64,
            m as f64 / segments as f64
        )));
    }
    for m in 1..=segments {
        inverse[m] = inverse[m].max(inverse[m - 1]);
    }
    Ok(inverse)
}

/// RMS relative error of the ratio equations under `curve`, over the rows whose brighter code
/// is above 0.02 (below, the ratio is noise).
fn ratio_rms(rows: &[RatioRow], curve: impl Fn(f64) -> f64) -> f64 {
    let ratio_errors: Vec<f64> = rows
        .iter()
        .filter(|(_, ub, _)| *ub > 0.02)
        .map(|&(ua, ub, ratio)| curve(ua) * ratio / curve(ub) - 1.0)
        .collect();
    (ratio_errors.iter().map(|e| e * e).sum::<f64>() / ratio_errors.len().max(1) as f64).sqrt()
}

/// The flat-field: the relative sensitivity of each pixel (lens vignetting, pixel-response
/// shading), a polynomial in the normalised image coordinates, 1 at the image centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlatField {
    /// Image width it holds for, pixels.
    pub width: u32,
    /// Image height it holds for, pixels.
    pub height: u32,
    /// Total degree of the polynomial.
    pub degree: u32,
    /// Coefficients of the natural logarithm of the gain in `xⁱ·yʲ` for `i + j ≤ degree`, in
    /// the order of [`monomials`], with `x = (column + 0.5 − width/2) / (width/2)` and `y`
    /// likewise (−1…1 over the image); the constant term is 0 (gain 1 at the centre). A
    /// logarithm, because vignetting multiplies: `ln(1/(1 + a·r²)²)` is far closer to a low
    /// polynomial than the gain itself.
    pub coefficients: Vec<f64>,
    /// RMS relative residual of the fit over the target's blocks (noise, dust, a target that
    /// is not uniform).
    pub residual_rms: f64,
    /// The gain at the image's corners (the lowest of the four): how strong the vignetting is.
    pub corner_gain: f64,
    /// Images averaged.
    pub images: usize,
}

/// The exponents `(i, j)` of the flat-field's monomials `xⁱ·yʲ`, `i + j ≤ degree`.
pub fn monomials(degree: u32) -> Vec<(u32, u32)> {
    (0..=degree)
        .flat_map(|total| (0..=total).map(move |j| (total - j, j)))
        .collect()
}

impl FlatField {
    /// The gain at pixel `(x, y)` (pixel centres at integers).
    pub fn gain(&self, x: f64, y: f64) -> f64 {
        let (xn, yn) = self.normalised(x, y);
        evaluate(&self.coefficients, self.degree, xn, yn).exp()
    }

    fn normalised(&self, x: f64, y: f64) -> (f64, f64) {
        let (hw, hh) = (self.width as f64 / 2.0, self.height as f64 / 2.0);
        ((x + 0.5 - hw) / hw, (y + 0.5 - hh) / hh)
    }

    /// The gain of every pixel, row-major.
    pub fn gain_map(&self) -> Vec<f32> {
        let (w, h) = (self.width as usize, self.height as usize);
        (0..w * h)
            .map(|i| self.gain((i % w) as f64, (i / w) as f64) as f32)
            .collect()
    }
}

fn evaluate(coefficients: &[f64], degree: u32, x: f64, y: f64) -> f64 {
    monomials(degree)
        .iter()
        .zip(coefficients)
        .map(|(&(i, j), c)| c * x.powi(i as i32) * y.powi(j as i32))
        .sum()
}

/// Side of the blocks a flat-field image is averaged over before the fit, pixels.
const FLAT_BLOCK: usize = 8;

/// Fits the flat-field from images of a uniform target: `images` are linear signals above
/// black (dark-subtracted, linearised through the response), all `width × height`. NaN samples
/// (clipped) are skipped.
pub fn calibrate_flat_field(
    images: &[Vec<f32>],
    width: u32,
    height: u32,
    degree: u32,
) -> Result<FlatField, RadiometryError> {
    if images.is_empty() {
        return Err(input(
            "a flat-field needs at least one image of the uniform target",
        ));
    }
    if !(2..=8).contains(&degree) {
        return Err(input(format!(
            "flat-field degree {degree} is outside 2–8 (6 suits most lenses)"
        )));
    }
    let (w, h) = (width as usize, height as usize);
    if let Some(bad) = images.iter().position(|i| i.len() != w * h) {
        return Err(input(format!(
            "flat-field image {} has {} samples, not {width}×{height}",
            bad + 1,
            images[bad].len()
        )));
    }
    // Block means of the mean image: the fit sees noise reduced by the block size.
    let (bw, bh) = (w.div_ceil(FLAT_BLOCK), h.div_ceil(FLAT_BLOCK));
    let mut samples: Vec<(f64, f64, f64)> = Vec::with_capacity(bw * bh);
    for by in 0..bh {
        for bx in 0..bw {
            let (mut sum, mut count, mut sx, mut sy) = (0.0, 0usize, 0.0, 0.0);
            for y in by * FLAT_BLOCK..((by + 1) * FLAT_BLOCK).min(h) {
                for x in bx * FLAT_BLOCK..((bx + 1) * FLAT_BLOCK).min(w) {
                    for image in images {
                        let v = image[y * w + x];
                        if v.is_finite() {
                            sum += v as f64;
                            count += 1;
                            sx += x as f64;
                            sy += y as f64;
                        }
                    }
                }
            }
            if count > 0 && sum > 0.0 {
                let n = count as f64;
                samples.push((sx / n, sy / n, sum / n));
            }
        }
    }
    let brightest = samples.iter().map(|s| s.2).fold(0.0, f64::max);
    if brightest < 0.02 {
        return Err(input(format!(
            "the flat-field images are dark (brightest block {:.4} of full scale): light the \
             target to about half of full scale",
            brightest
        )));
    }
    let terms = monomials(degree);
    let probe = FlatField {
        width,
        height,
        degree,
        coefficients: Vec::new(),
        residual_rms: 0.0,
        corner_gain: 0.0,
        images: images.len(),
    };
    let mut a = DMatrix::<f64>::zeros(samples.len(), terms.len());
    let mut b = DVector::<f64>::zeros(samples.len());
    for (row, &(x, y, v)) in samples.iter().enumerate() {
        let (xn, yn) = probe.normalised(x, y);
        for (column, &(i, j)) in terms.iter().enumerate() {
            a[(row, column)] = xn.powi(i as i32) * yn.powi(j as i32);
        }
        b[row] = (v / brightest).ln();
    }
    let solution = a
        .clone()
        .svd(true, true)
        .solve(&b, 1e-12)
        .map_err(|e| input(format!("the flat-field fit failed: {e}")))?;
    if solution.iter().any(|c| !c.is_finite()) {
        return Err(input("the flat-field fit did not converge"));
    }
    let centre = solution[0].exp();
    let mut coefficients: Vec<f64> = solution.iter().copied().collect();
    coefficients[0] = 0.0;
    let field = FlatField {
        coefficients,
        ..probe
    };
    let residuals: Vec<f64> = samples
        .iter()
        .map(|&(x, y, v)| v / brightest / centre / field.gain(x, y) - 1.0)
        .collect();
    let residual_rms =
        (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    let (x1, y1) = (width as f64 - 1.0, height as f64 - 1.0);
    let corner_gain = [(0.0, 0.0), (x1, 0.0), (0.0, y1), (x1, y1)]
        .iter()
        .map(|&(x, y)| field.gain(x, y))
        .fold(f64::INFINITY, f64::min);
    if corner_gain <= 0.05 {
        return Err(input(format!(
            "the flat-field falls to {corner_gain:.3} in a corner: the target does not fill \
             the view or is lit unevenly"
        )));
    }
    Ok(FlatField {
        residual_rms,
        corner_gain,
        ..field
    })
}

/// A radiometric calibration made ready for frames of one size: the inverse response as a table
/// over the 16-bit codes and the inverse flat-field per pixel. Everything that turns raw frames
/// into light (the priors' stacks, the lights' sphere images, the drift reference) goes through
/// it, so they cannot disagree about what a sample means.
#[derive(Debug, Clone)]
pub struct FrameCorrector {
    /// Linear signal above black per 16-bit code; `None`: `code / 65535`.
    table: Option<Vec<f32>>,
    /// 1 / flat-field gain per pixel; `None`: 1.
    inverse_flat: Option<Vec<f32>>,
}

impl FrameCorrector {
    /// No correction: a sample's light is its value over full scale.
    pub fn identity() -> Self {
        Self {
            table: None,
            inverse_flat: None,
        }
    }

    /// The corrections `radiometry` holds for `width × height` frames; refuses a flat-field made
    /// at another size, naming both.
    pub fn new(
        radiometry: Option<&RadiometricCalibration>,
        width: u32,
        height: u32,
    ) -> Result<Self, RadiometryError> {
        let Some(radiometry) = radiometry else {
            return Ok(Self::identity());
        };
        let table = radiometry
            .response
            .as_ref()
            .filter(|r| !r.is_linear() || r.black_level != 0.0)
            .map(ResponseCalibration::table_u16);
        let inverse_flat = match &radiometry.flat_field {
            Some(flat) if (flat.width, flat.height) != (width, height) => {
                return Err(input(format!(
                    "the flat-field was measured on {}×{} frames; these are {width}×{height}",
                    flat.width, flat.height
                )));
            }
            Some(flat) => Some(flat.gain_map().iter().map(|g| 1.0 / g).collect()),
            None => None,
        };
        Ok(Self {
            table,
            inverse_flat,
        })
    }

    /// Whether it changes anything.
    pub fn is_identity(&self) -> bool {
        self.table.is_none() && self.inverse_flat.is_none()
    }

    /// The linear signal of one code, fraction of full scale (above the black level where the
    /// response knows it).
    pub fn signal(&self, code: u16) -> f32 {
        match &self.table {
            Some(table) => table[code as usize],
            None => code as f32 / 65535.0,
        }
    }

    /// The light of sample `code` at `pixel` above its dark sample `dark`: linearised,
    /// dark-subtracted (never below 0) and flat-fielded.
    pub fn light(&self, pixel: usize, code: u16, dark: u16) -> f32 {
        let signal = (self.signal(code) - self.signal(dark)).max(0.0);
        match &self.inverse_flat {
            Some(flat) => signal * flat[pixel],
            None => signal,
        }
    }

    /// [`light`](Self::light) of every sample of a frame of `channels` interleaved channels a
    /// pixel, with its dark frame (same layout) where there is one.
    pub fn frame_light(&self, samples: &[u16], dark: Option<&[u16]>, channels: usize) -> Vec<f32> {
        let channels = channels.max(1);
        samples
            .iter()
            .enumerate()
            .map(|(i, &v)| self.light(i / channels, v, dark.map_or(0, |d| d[i])))
            .collect()
    }

    /// The ambient light of a dark frame: the median over its samples of their signal above
    /// black, where the response calibration knows the black level (`None` otherwise: a dark
    /// frame's level is black plus ambient, and the two cannot be told apart).
    pub fn ambient(&self, dark: &[u16]) -> Option<f64> {
        self.table.as_ref()?;
        let signal: Vec<f32> = dark.iter().map(|&v| self.signal(v)).collect();
        Some(ambient_level(&signal))
    }
}

/// The LED drift reference: a static region of the image (not on the turntable) and its level
/// under each LED when the intensities were calibrated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftReference {
    /// The region, pixels: `[x0, y0, x1, y1]`, `x0 ≤ x < x1`, `y0 ≤ y < y1`.
    pub region: [u32; 4],
    /// Per LED (controller order): the region's mean linear signal above black, fraction of
    /// full scale, flat-fielded.
    pub levels: Vec<f64>,
    /// A frame whose drift factor is further than this from 1 is warned about.
    pub warn_above: f64,
    /// Largest departure from 1 of the reference captures' own levels across their views, where
    /// the capture had several (the drift during the calibration itself).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture_drift: Option<f64>,
}

/// Levels below this (fraction of full scale) are too dark to measure a drift by.
pub const DRIFT_MIN_LEVEL: f64 = 0.002;

impl DriftReference {
    /// Checks the region against an image size, naming what is wrong.
    pub fn check_region(region: [u32; 4], width: u32, height: u32) -> Result<(), RadiometryError> {
        let [x0, y0, x1, y1] = region;
        if x0 >= x1 || y0 >= y1 || x1 > width || y1 > height {
            return Err(input(format!(
                "reference region {x0},{y0},{x1},{y1} is not a rectangle x0,y0,x1,y1 inside the \
                 {width}×{height} image"
            )));
        }
        Ok(())
    }

    /// The drift factor of a frame of LED `led` whose region level is `level`: the LED's output
    /// now over its output at calibration. `None` where the LED's reference is too dark to say.
    pub fn factor(&self, led: usize, level: f64) -> Option<f64> {
        let reference = *self.levels.get(led)?;
        (reference >= DRIFT_MIN_LEVEL && level.is_finite() && level > 0.0)
            .then(|| level / reference)
    }
}

/// Mean of the finite samples of `image` (`width` wide) inside `region` (`[x0, y0, x1, y1]`);
/// NaN when none is finite.
pub fn region_level(image: &[f32], width: u32, region: [u32; 4]) -> f64 {
    let [x0, y0, x1, y1] = region;
    let (mut sum, mut count) = (0.0, 0usize);
    for y in y0..y1 {
        for x in x0..x1 {
            let v = image[(y * width + x) as usize];
            if v.is_finite() {
                sum += v as f64;
                count += 1;
            }
        }
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

/// The black level of a dark frame (lens capped or lights off), fraction of full scale: its
/// median, unless a quarter or more of its samples sit at its lowest value — a processed output
/// that clips the read noise at black (webcams do), whose median would land on the encoded
/// noise above it — then that lowest value.
pub fn black_level_of(dark: &[f32]) -> f64 {
    let mut values: Vec<f32> = dark.iter().copied().filter(|v| v.is_finite()).collect();
    if values.is_empty() {
        return 0.0;
    }
    let lowest = values.iter().copied().fold(f32::INFINITY, f32::min);
    let at_lowest = values.iter().filter(|&&v| v <= lowest + 1e-7).count();
    if at_lowest * 4 >= values.len() {
        return lowest as f64;
    }
    ambient_level(&values.split_off(0))
}

/// The ambient level of a dark frame: the median of its linear signal above black (fraction of
/// full scale), which an ambient-free frame holds at 0 ± read noise.
pub fn ambient_level(dark_signal: &[f32]) -> f64 {
    let mut values: Vec<f32> = dark_signal
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    upper_median_f32(&mut values) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// sRGB's encoding of a linear value (0–1).
    fn srgb_encode(l: f64) -> f64 {
        if l <= 0.003_130_8 {
            12.92 * l
        } else {
            1.055 * l.powf(1.0 / 2.4) - 0.055
        }
    }

    /// An exposure series of a scene with a smooth range of radiances, through `encode`, with a
    /// little noise; returns the images and the exposures.
    fn series(encode: impl Fn(f64) -> f64, black: f64) -> Vec<(f64, GrayImage)> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (w, h) = (120u32, 90u32);
        let exposures = [0.04, 0.07, 0.12, 0.2, 0.35, 0.6, 1.0];
        exposures
            .iter()
            .map(|&t| {
                let pixels = (0..w * h)
                    .map(|i| {
                        let (x, y) = ((i % w) as f64 / w as f64, (i / w) as f64 / h as f64);
                        let radiance = 0.02 + 0.98 * (x * 0.7 + y * 0.3).powi(2);
                        let linear =
                            (radiance * t * (1.0 + 0.002 * (rng.random::<f64>() - 0.5))).min(1.0);
                        (black + (1.0 - black) * encode(linear)) as f32
                    })
                    .collect();
                (t, GrayImage::new(w, h, pixels))
            })
            .collect()
    }

    fn fit(encode: impl Fn(f64) -> f64) -> ResponseCalibration {
        let images = series(encode, 0.01);
        let shots: Vec<ExposureImage> = images
            .iter()
            .map(|(t, image)| ExposureImage {
                exposure: *t,
                image,
            })
            .collect();
        calibrate_response(&shots, 0.01, &ResponseOptions::default()).unwrap()
    }

    fn max_error(response: &ResponseCalibration, decode: impl Fn(f64) -> f64) -> f64 {
        (0..=200)
            .map(|i| i as f64 / 200.0)
            .map(|u| (response.inverse_at(u) - decode(u)).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn a_gamma_and_an_srgb_curve_are_recovered_and_a_linear_camera_is_called_linear() {
        let gamma = fit(|l| l.powf(1.0 / 2.2));
        let gamma_error = max_error(&gamma, |u| u.powf(2.2));
        let srgb = fit(srgb_encode);
        let srgb_error = max_error(&srgb, |u| {
            if u <= 0.04045 {
                u / 12.92
            } else {
                ((u + 0.055) / 1.055).powf(2.4)
            }
        });
        let linear = fit(|l| l);
        eprintln!(
            "gamma 2.2: max error {gamma_error:.5}, nonlinearity {:.3}; sRGB: max error \
             {srgb_error:.5}; linear: nonlinearity {:.5}, ratio rms {:.5}",
            gamma.nonlinearity, linear.nonlinearity, linear.ratio_rms
        );
        assert!(!gamma.is_linear() && gamma.nonlinearity > 0.2, "{gamma:?}");
        assert!(gamma_error < 0.005, "{gamma_error}");
        assert!(srgb_error < 0.005, "{srgb_error}");
        assert!(linear.is_linear(), "{linear:?}");
        assert!(linear.nonlinearity < 0.005, "{linear:?}");
        // The inverse maps a recorded value back to its linear signal above black.
        let value = 0.01 + 0.99 * 0.5f64.powf(1.0 / 2.2);
        assert!((gamma.signal(value) - 0.99 * 0.5).abs() < 0.005);
    }

    #[test]
    fn a_series_at_one_exposure_or_of_a_moved_scene_is_refused_naming_the_images() {
        let images = series(|l| l, 0.0);
        let same: Vec<ExposureImage> = images
            .iter()
            .map(|(_, image)| ExposureImage {
                exposure: 1.0,
                image,
            })
            .collect();
        let message = calibrate_response(&same, 0.0, &ResponseOptions::default())
            .unwrap_err()
            .to_string();
        assert!(message.contains("1 different exposure"), "{message}");
        let close: Vec<ExposureImage> = images
            .iter()
            .enumerate()
            .map(|(k, (_, image))| ExposureImage {
                exposure: 1.0 + 0.02 * k as f64,
                image,
            })
            .collect();
        let message = calibrate_response(&close, 0.0, &ResponseOptions::default())
            .unwrap_err()
            .to_string();
        assert!(message.contains("images 1 and 2"), "{message}");
        // Brighter frames at shorter exposures: the light changed, not the exposure.
        let exposures: Vec<f64> = images.iter().map(|(t, _)| *t).collect();
        let shuffled: Vec<ExposureImage> = images
            .iter()
            .rev()
            .zip(&exposures)
            .map(|((_, image), &exposure)| ExposureImage { exposure, image })
            .collect();
        assert!(calibrate_response(&shuffled, 0.0, &ResponseOptions::default()).is_err());
    }

    #[test]
    fn a_vignetting_profile_is_recovered_from_noisy_flat_frames() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let (w, h) = (160u32, 120u32);
        let truth = |x: f64, y: f64| {
            let r2 = ((x - 80.0).powi(2) + (y - 60.0).powi(2)) / (100.0f64).powi(2);
            1.0 / (1.0 + 0.6 * r2).powi(2)
        };
        let images: Vec<Vec<f32>> = (0..2)
            .map(|_| {
                (0..w * h)
                    .map(|i| {
                        let (x, y) = ((i % w) as f64, (i / w) as f64);
                        (0.5 * truth(x, y) * (1.0 + 0.01 * (rng.random::<f64>() - 0.5) * 3.46))
                            as f32
                    })
                    .collect()
            })
            .collect();
        let field = calibrate_flat_field(&images, w, h, 6).unwrap();
        let centre = truth(79.5, 59.5);
        let worst = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                (field.gain(x, y) / (truth(x, y) / centre) - 1.0).abs()
            })
            .fold(0.0, f64::max);
        eprintln!(
            "flat-field: worst relative error {worst:.5}, residual rms {:.5}, corner gain {:.3}",
            field.residual_rms, field.corner_gain
        );
        assert!(worst < 0.005, "{worst}");
        assert!((field.corner_gain - truth(0.0, 0.0) / centre).abs() < 0.005);
        assert!(field.residual_rms < 0.005);
    }

    #[test]
    fn drift_factors_and_ambient_levels_are_what_the_frames_hold() {
        let reference = DriftReference {
            region: [0, 0, 2, 2],
            levels: vec![0.2, 0.0005],
            warn_above: 0.05,
            capture_drift: None,
        };
        let frame = [0.19f32, 0.19, 0.5, 0.19, 0.19, 0.5];
        let level = region_level(&frame, 3, [0, 0, 2, 2]);
        assert!((reference.factor(0, level).unwrap() - 0.95).abs() < 1e-6);
        // Too dark a reference says nothing.
        assert_eq!(reference.factor(1, level), None);
        assert!(DriftReference::check_region([5, 0, 2, 2], 3, 2).is_err());
        let message = DriftReference::check_region([0, 0, 4, 2], 3, 2)
            .unwrap_err()
            .to_string();
        assert!(
            message.contains("0,0,4,2") && message.contains("3×2"),
            "{message}"
        );
        assert!((ambient_level(&[0.0, 0.01, 0.02, 0.01, f32::NAN]) - 0.01).abs() < 1e-7);
        // Noise around black: the median; noise clipped at black and encoded: the floor.
        assert!((black_level_of(&[0.09, 0.1, 0.11, 0.1, 0.1]) - 0.1).abs() < 1e-7);
        assert!((black_level_of(&[0.01, 0.01, 0.01, 0.05, 0.08, 0.2]) - 0.01).abs() < 1e-7);
    }
}
