//! The image type the calibration procedures read: one channel of linear intensity in `f32`,
//! row-major, with the pixel-centre convention of [`crate::camera`] (pixel (0, 0) covers
//! −0.5..0.5 in both axes). Loading files is the caller's business (the CLI decodes PNG/JPEG),
//! so this crate stays free of image codecs.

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
