//! Centring a LED's specular highlight on a chrome sphere to a small fraction of a pixel: the
//! highlight region in the sphere's disc, then the centre of the radially symmetric profile that
//! best explains its unsaturated pixels (see the module docs of `lights`).

use super::sphere::{Disc, SphereFit};
use super::{LightCalibrationError, RIM_MARGIN_PX, SATURATION_FRACTION, check_image_size};
use crate::camera::CameraModel;
use crate::image::GrayImage;
use crate::stats::median_f32;
use nalgebra::{DMatrix, DVector, Point2, Vector2};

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
pub(super) const MAX_HIGHLIGHT_DISC_FRACTION: f64 = 0.05;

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

/// [`locate_highlight`] with the disc already computed.
pub(super) fn highlight_in_disc(
    image: &GrayImage,
    disc: &Disc,
) -> Result<Point2<f64>, LightCalibrationError> {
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
