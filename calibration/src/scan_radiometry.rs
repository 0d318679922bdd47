//! What one scan's own frames say about its light: the LEDs' drift through the scan, measured
//! from a reference LED lit again before and after every view's lights, and the ambient light
//! in its dark frames. These are facts of one scan, not of the rig, so they are recorded in
//! that scan's `scan.toml` (its `[radiometry]` table), beside its plan and state: the scan's
//! `calibration.toml` is a copy of the rig's calibration as it was when the scan was taken
//! and stays that copy, and the rig's own file describes the rig, not any one scan.
//!
//! **Drift.** The object turns between views, so a reference frame can only be compared with
//! one taken in the same pose: the two of a view ([`ReferencePair`]), whose ratio is the LED's
//! output after the view's lights over before them. Across a move no LED is lit, so the
//! output after one view is taken as the output before the next; chaining the ratios gives
//! the output at every reference frame relative to the scan's first one
//! ([`LedDriftCurve::from_pairs`]). A frame between two reference frames is corrected by the
//! curve interpolated linearly in capture order ([`LedDriftCurve::factor_at`]). The method
//! assumes the drift is common to the LEDs (the driver's and the board's temperature, the
//! supply): the reference LED stands for them all. It is relative to the scan's start, so it
//! fixes the lights' ratios and the views' consistency, not an offset of every LED since the
//! intensities were calibrated (the white-tile reference, [`crate::radiometry::DriftReference`],
//! measures that, frame by frame, where a rig has one).
//!
//! **Ambient.** Each view's dark frame above the black level ([`AmbientRecord`]), with its
//! spread across views and its ratio to the lit signal.
//!
//! Levels are fractions of full scale, linear, dark-subtracted.

use serde::{Deserialize, Serialize};

/// The `[radiometry]` table of a scan's `scan.toml`: what its frames measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ScanRadiometry {
    /// The LEDs' drift through the scan, where it had a reference LED.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub led_drift: Option<LedDriftCurve>,
    /// The dark frames' ambient light, where the scan has dark frames and its calibration
    /// knows the black level.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient: Option<AmbientRecord>,
    /// What deserves the user's attention, with its figure.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// The reference frames of one view, measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferencePair {
    /// The view.
    pub view: usize,
    /// Capture order (position in the journal) of the frame before the view's lights.
    pub before_order: usize,
    /// Capture order of the frame after them.
    pub after_order: usize,
    /// After over before, exposure-normalised.
    pub ratio: f64,
    /// Standard error of `ratio` from the pixels' scatter.
    pub ratio_error: f64,
}

/// One point of the drift curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriftPoint {
    /// The view whose reference frame it is.
    pub view: usize,
    /// Capture order of the reference frame (its line in the journal, from 0).
    pub order: usize,
    /// The reference LED's output there over its output at the scan's first reference frame.
    pub factor: f64,
}

/// The drift of the scan's LEDs, from its repeated reference LED.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LedDriftCurve {
    /// The reference LED.
    pub led: u16,
    /// The curve, in capture order.
    pub points: Vec<DriftPoint>,
    /// Largest departure of the curve from 1.
    pub max_drift: f64,
    /// The curve's last point minus 1: the drift over the whole scan.
    pub end_drift: f64,
    /// RMS of the per-view ratios' standard errors: the noise of one step of the curve.
    pub noise: f64,
    /// Standard error of the last point (the steps' errors accumulated along the chain).
    pub end_error: f64,
}

/// A drift curve point further than this from 1 is warned about.
pub const DRIFT_WARN_ABOVE: f64 = 0.1;

impl LedDriftCurve {
    /// The curve of LED `led` from its views' reference pairs (any order; sorted by capture
    /// order here). `None` without a pair, or where a ratio is not a positive number.
    pub fn from_pairs(led: u16, pairs: &[ReferencePair]) -> Option<Self> {
        let mut pairs = pairs.to_vec();
        pairs.sort_by_key(|p| p.before_order);
        if pairs.is_empty()
            || pairs
                .iter()
                .any(|p| !(p.ratio.is_finite() && p.ratio > 0.0))
        {
            return None;
        }
        let mut factor = 1.0;
        let mut variance = 0.0;
        let mut points = Vec::with_capacity(2 * pairs.len());
        for pair in &pairs {
            points.push(DriftPoint {
                view: pair.view,
                order: pair.before_order,
                factor,
            });
            factor *= pair.ratio;
            variance += (pair.ratio_error / pair.ratio).powi(2);
            points.push(DriftPoint {
                view: pair.view,
                order: pair.after_order,
                factor,
            });
        }
        let max_drift = points
            .iter()
            .map(|p| (p.factor - 1.0).abs())
            .fold(0.0, f64::max);
        let noise =
            (pairs.iter().map(|p| p.ratio_error.powi(2)).sum::<f64>() / pairs.len() as f64).sqrt();
        Some(Self {
            led,
            max_drift,
            end_drift: factor - 1.0,
            noise,
            end_error: factor * variance.sqrt(),
            points,
        })
    }

    /// The output at capture order `order` relative to the scan's start: the curve linearly
    /// interpolated, held at its ends beyond them.
    pub fn factor_at(&self, order: f64) -> f64 {
        let points = &self.points;
        let Some(first) = points.first() else {
            return 1.0;
        };
        if order <= first.order as f64 {
            return first.factor;
        }
        for pair in points.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if order <= b.order as f64 {
                let span = (b.order as f64 - a.order as f64).max(1e-9);
                let t = (order - a.order as f64) / span;
                return a.factor + t * (b.factor - a.factor);
            }
        }
        points.last().map_or(1.0, |p| p.factor)
    }
}

/// The ratio of two reference frames of one pose (`after` over `before`, both linear light,
/// already divided by their exposures), with its standard error: the ratio of their sums over
/// the pixels the LED lights well (above a tenth of the before frame's 99th percentile),
/// its error from the scatter of the pixels' own ratios. `None` where no pixel is lit.
pub fn reference_ratio(before: &[f32], after: &[f32]) -> Option<(f64, f64)> {
    let mut sorted: Vec<f32> = before.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return None;
    }
    let k = (sorted.len() * 99 / 100).min(sorted.len() - 1);
    let (_, high, _) = sorted.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    let threshold = 0.1 * *high;
    if threshold.is_nan() || threshold <= 0.0 {
        return None;
    }
    let (mut sum_before, mut sum_after) = (0.0f64, 0.0f64);
    let mut ratios = Vec::new();
    for (&b, &a) in before.iter().zip(after) {
        if b.is_finite() && a.is_finite() && b > threshold {
            sum_before += b as f64;
            sum_after += a as f64;
            ratios.push((a / b) as f64);
        }
    }
    if ratios.len() < 2 || sum_before <= 0.0 {
        return None;
    }
    let ratio = sum_after / sum_before;
    let n = ratios.len() as f64;
    let mean = ratios.iter().sum::<f64>() / n;
    let variance = ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Some((ratio, (variance / n).sqrt()))
}

/// The ambient light of a scan's dark frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AmbientRecord {
    /// Per view: the dark frame's median signal above black, fraction of full scale.
    pub per_view: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Their standard deviation across views (room light that changes during the scan).
    pub spread: f64,
    /// The largest.
    pub max: f64,
    /// The largest ratio of a view's ambient level to its lit signal (the bright part of the
    /// view under its first lit frame: the 90th percentile of its light), where known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_ratio: Option<f64>,
    /// The ratio above which it is warned about.
    pub warn_ratio: f64,
}

impl AmbientRecord {
    /// The record of per-view ambient levels and (where known) lit levels; `None` without a
    /// view.
    pub fn new(per_view: Vec<f64>, lit: &[Option<f64>], warn_ratio: f64) -> Option<Self> {
        if per_view.is_empty() || per_view.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let n = per_view.len() as f64;
        let mean = per_view.iter().sum::<f64>() / n;
        let spread = (per_view.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let max = per_view.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let max_ratio = per_view
            .iter()
            .zip(lit)
            .filter_map(|(a, l)| l.filter(|l| *l > 0.0).map(|l| a / l))
            .reduce(f64::max);
        Some(Self {
            per_view,
            mean,
            spread,
            max,
            max_ratio,
            warn_ratio,
        })
    }

    /// Whether some view's ambient light is above the warning ratio.
    pub fn is_large(&self) -> bool {
        self.max_ratio.is_some_and(|r| r > self.warn_ratio)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chained_ratios_give_the_curve_and_interpolation_fills_between() {
        let pairs = [
            ReferencePair {
                view: 1,
                before_order: 12,
                after_order: 20,
                ratio: 0.95,
                ratio_error: 0.001,
            },
            ReferencePair {
                view: 0,
                before_order: 1,
                after_order: 10,
                ratio: 0.9,
                ratio_error: 0.001,
            },
        ];
        let curve = LedDriftCurve::from_pairs(3, &pairs).unwrap();
        let factors: Vec<f64> = curve.points.iter().map(|p| p.factor).collect();
        assert_eq!(factors.len(), 4);
        assert!((factors[1] - 0.9).abs() < 1e-12 && (factors[3] - 0.855).abs() < 1e-12);
        assert!((curve.factor_at(5.5) - 0.95).abs() < 1e-12);
        assert!((curve.factor_at(0.0) - 1.0).abs() < 1e-12);
        assert!((curve.factor_at(99.0) - 0.855).abs() < 1e-12);
        assert!((curve.max_drift - 0.145).abs() < 1e-12);
        assert!((curve.noise - 0.001).abs() < 1e-12);
        assert!(LedDriftCurve::from_pairs(3, &[]).is_none());
    }

    #[test]
    fn the_reference_ratio_is_the_lit_pixels_ratio() {
        let before: Vec<f32> = (0..1000).map(|i| if i < 500 { 0.0 } else { 0.4 }).collect();
        let after: Vec<f32> = before.iter().map(|v| v * 0.97).collect();
        let (ratio, error) = reference_ratio(&before, &after).unwrap();
        assert!(
            (ratio - 0.97).abs() < 1e-6 && error < 1e-6,
            "{ratio} {error}"
        );
        assert!(reference_ratio(&[0.0; 10], &[0.0; 10]).is_none());
    }

    #[test]
    fn ambient_figures_and_the_warning() {
        let record = AmbientRecord::new(vec![0.01, 0.03], &[Some(0.5), None], 0.02).unwrap();
        assert!((record.mean - 0.02).abs() < 1e-12 && (record.spread - 0.01).abs() < 1e-12);
        assert!((record.max_ratio.unwrap() - 0.02).abs() < 1e-12);
        assert!(!record.is_large());
        let large = AmbientRecord::new(vec![0.05], &[Some(0.5)], 0.02).unwrap();
        assert!(large.is_large());
    }
}
