//! The image type the calibration procedures read: one channel of linear intensity in `f32`,
//! row-major, with the pixel-centre convention of [`crate::camera`] (pixel (0, 0) covers
//! −0.5..0.5 in both axes). Loading files is the caller's business (the CLI decodes PNG/JPEG),
//! so this crate stays free of image codecs.
//!
//! Also the home of the image operations more than one procedure needs: Otsu's two classes
//! (sphere silhouettes) and a separable Gaussian blur (corner detection, test renders).

/// A single-channel linear image.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Row-major intensities; any linear scale (procedures normalise as they need).
    pub pixels: Vec<f32>,
}

impl GrayImage {
    /// An image from row-major pixels.
    ///
    /// # Panics
    /// When `pixels.len() != width · height`.
    pub fn new(width: u32, height: u32, pixels: Vec<f32>) -> Self {
        assert_eq!(
            pixels.len(),
            width as usize * height as usize,
            "GrayImage::new: {}×{} needs {} pixels, got {}",
            width,
            height,
            width as usize * height as usize,
            pixels.len()
        );
        Self {
            width,
            height,
            pixels,
        }
    }

    /// An image of 16-bit linear values scaled to 0–1.
    pub fn from_u16(width: u32, height: u32, values: &[u16]) -> Self {
        Self::new(
            width,
            height,
            values.iter().map(|&v| v as f32 / 65535.0).collect(),
        )
    }

    /// The value at integer coordinates, clamped to the border.
    pub fn get(&self, x: i64, y: i64) -> f32 {
        let x = x.clamp(0, self.width as i64 - 1) as usize;
        let y = y.clamp(0, self.height as i64 - 1) as usize;
        self.pixels[y * self.width as usize + x]
    }

    /// Bilinear interpolation at a sub-pixel position (pixel centres at integers), clamped to
    /// the border.
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let top = self.get(x0, y0) * (1.0 - fx) + self.get(x0 + 1, y0) * fx;
        let bottom = self.get(x0, y0 + 1) * (1.0 - fx) + self.get(x0 + 1, y0 + 1) * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

/// Separable Gaussian blur of `sigma_px` (kernel to 3σ, normalised in `f32`) with the border
/// clamped.
pub fn gaussian_blur(image: &GrayImage, sigma_px: f64) -> GrayImage {
    let radius = (3.0 * sigma_px).ceil() as isize;
    let mut kernel: Vec<f32> = (-radius..=radius)
        .map(|k| (-((k * k) as f64) / (2.0 * sigma_px * sigma_px)).exp() as f32)
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);

    let (width, height) = (image.width as usize, image.height as usize);
    let clamp = |value: isize, len: usize| value.clamp(0, len as isize - 1) as usize;
    let mut horizontal = vec![0.0f32; width * height];
    for y in 0..height {
        let row = &image.pixels[y * width..(y + 1) * width];
        for x in 0..width {
            horizontal[y * width + x] = kernel
                .iter()
                .enumerate()
                .map(|(k, weight)| weight * row[clamp(x as isize + k as isize - radius, width)])
                .sum();
        }
    }
    let mut blurred = vec![0.0f32; width * height];
    for y in 0..height {
        for (k, weight) in kernel.iter().enumerate() {
            let source = clamp(y as isize + k as isize - radius, height);
            let source_row = &horizontal[source * width..(source + 1) * width];
            let target_row = &mut blurred[y * width..(y + 1) * width];
            for (target, value) in target_row.iter_mut().zip(source_row) {
                *target += weight * value;
            }
        }
    }
    GrayImage::new(image.width, image.height, blurred)
}

/// Otsu's two classes of an image.
pub(crate) struct OtsuClasses {
    pub(crate) threshold: f64,
    pub(crate) background_mean: f64,
    pub(crate) foreground_mean: f64,
    /// Pooled within-class standard deviation (never zero, so ratios stay finite).
    pub(crate) within_sigma: f64,
    /// Standard deviation of the dark class: the background's noise and clutter.
    pub(crate) background_sigma: f64,
}

/// Bins of the Otsu histogram: finer gains nothing for a threshold that is refined per edge.
const OTSU_BINS: usize = 256;

/// Otsu's threshold over a histogram spanning the image's range; `None` for a uniform image.
pub(crate) fn otsu(image: &GrayImage) -> Option<OtsuClasses> {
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
    let mut best: Option<(f64, OtsuClasses)> = None;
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
                OtsuClasses {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_sampling_interpolates_between_pixel_centres_and_clamps_at_the_border() {
        let image = GrayImage::new(2, 2, vec![0.0, 1.0, 2.0, 3.0]);
        assert_eq!(image.sample(0.0, 0.0), 0.0);
        assert_eq!(image.sample(0.5, 0.0), 0.5);
        assert_eq!(image.sample(0.5, 0.5), 1.5);
        assert_eq!(image.sample(-3.0, 5.0), 2.0);
    }
}
