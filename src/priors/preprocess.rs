//! Preprocessing of one view's photometric-stereo stack, shared by every prior: dark-frame
//! subtraction, division by each light's intensity, the object mask (given, or computed from
//! the max-over-lights image and cleaned up), the view's multi-view image (the per-pixel median
//! over its stack, paper section 3), and optional downsampling.
//!
//! A stack comes from a DiLiGenT single-view folder or from one view of a scan-store folder;
//! both end up as the same [`PsStack`]. Light directions are unit vectors toward the light in
//! the OpenCV camera frame (x right, y down, z forward). A saturated sample is not an
//! observation of the surface's reflectance, so it is stored as NaN and every method skips it.

use crate::store::{FrameKind, ScanFolder};
use anyhow::{Context, Result, bail};
use calibration::file::CalibrationFile;
use nalgebra::Vector3;
use sim::diligent::{flip_yz, read_rows};
use std::collections::VecDeque;
use std::path::Path;

/// Raw values at or above this are treated as saturated (clipped), not measured.
const SATURATED: u16 = 65_500;

/// One view: an image per light, the lights, and the object mask.
#[derive(Debug, Clone, PartialEq)]
pub struct PsStack {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Per light, row-major: linear radiance divided by the light's intensity (mean over colour
    /// channels, 1.0 ≙ full scale), NaN where the sensor saturated.
    pub images: Vec<Vec<f32>>,
    /// Per light: unit direction toward the light, OpenCV camera frame.
    pub lights: Vec<Vector3<f32>>,
    /// Object pixels.
    pub mask: Vec<bool>,
}

impl PsStack {
    /// Pixels per image.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Checks that the parts fit together.
    fn validate(&self, source: &Path) -> Result<()> {
        let n = self.pixel_count();
        if self.images.is_empty() {
            bail!("{}: no images", source.display());
        }
        if self.images.len() != self.lights.len() {
            bail!(
                "{}: {} images but {} light directions",
                source.display(),
                self.images.len(),
                self.lights.len()
            );
        }
        if let Some(bad) = self.images.iter().position(|i| i.len() != n) {
            bail!("{}: image {} has the wrong size", source.display(), bad + 1);
        }
        if self.mask.len() != n {
            bail!(
                "{}: the mask is not {}×{}",
                source.display(),
                self.width,
                self.height
            );
        }
        Ok(())
    }

    /// Reads a DiLiGenT single-view object folder: `filenames.txt` (or `001.png`, `002.png`, …),
    /// `light_directions.txt` (DiLiGenT frame: y up, z toward the camera), `light_intensities.txt`
    /// (RGB per light; each image channel is divided by its value) and `mask.png` (optional:
    /// computed from the images when absent).
    pub fn from_diligent_folder(dir: &Path) -> Result<Self> {
        let names = image_names(dir)?;
        let directions = read_rows(&dir.join("light_directions.txt"))?;
        let intensities = read_rows(&dir.join("light_intensities.txt"))?;
        if directions.len() != names.len() || intensities.len() != names.len() {
            bail!(
                "{}: {} images, {} light directions, {} light intensities; they must match",
                dir.display(),
                names.len(),
                directions.len(),
                intensities.len()
            );
        }
        let mut images = Vec::with_capacity(names.len());
        let (mut width, mut height) = (0, 0);
        for (name, intensity) in names.iter().zip(&intensities) {
            let path = dir.join(name);
            let rgb = image::open(&path)
                .with_context(|| format!("cannot read image {}", path.display()))?
                .to_rgb16();
            if images.is_empty() {
                (width, height) = rgb.dimensions();
            } else if rgb.dimensions() != (width, height) {
                bail!(
                    "{} is {}×{}, the first image {width}×{height}",
                    path.display(),
                    rgb.width(),
                    rgb.height()
                );
            }
            if let Some(bad) = intensity.iter().find(|&&v| v.is_nan() || v <= 0.0) {
                bail!(
                    "{}: light intensity {bad} of {name} is not positive",
                    dir.join("light_intensities.txt").display()
                );
            }
            let scale = intensity.map(|v| 1.0 / (65535.0 * v as f32));
            images.push(
                rgb.pixels()
                    .map(|p| {
                        if p.0.iter().any(|&v| v >= SATURATED) {
                            f32::NAN
                        } else {
                            (0..3).map(|c| p.0[c] as f32 * scale[c]).sum::<f32>() / 3.0
                        }
                    })
                    .collect(),
            );
        }
        let lights = directions
            .iter()
            .map(|d| {
                flip_yz(&Vector3::new(d[0], d[1], d[2]))
                    .normalize()
                    .cast::<f32>()
            })
            .collect();
        let mask_path = dir.join("mask.png");
        let mask = if mask_path.exists() {
            let mask = image::open(&mask_path)
                .with_context(|| format!("cannot read mask {}", mask_path.display()))?
                .to_luma8();
            if mask.dimensions() != (width, height) {
                bail!(
                    "{} is {}×{}, the images {width}×{height}",
                    mask_path.display(),
                    mask.width(),
                    mask.height()
                );
            }
            mask.pixels().map(|p| p.0[0] > 0).collect()
        } else {
            compute_mask(&max_image(&images), width, height)
        };
        let stack = Self {
            width,
            height,
            images,
            lights,
            mask,
        };
        stack.validate(dir)?;
        Ok(stack)
    }

    /// Reads one view of a scan-store folder: its light frames minus its dark frame, divided by
    /// the calibrated intensities, lit from the calibrated directions (near lights are taken as
    /// distant from the object's nominal centre), with the ground-truth mask where the scan has
    /// one (simulated scans) and a computed mask otherwise.
    pub fn from_scan_view(dir: &Path, view: usize) -> Result<Self> {
        let folder = ScanFolder::open(dir)?;
        let manifest = folder.manifest().clone();
        if view >= manifest.view_angles_deg.len() {
            bail!(
                "{} has {} views; --view {view} is not one of them (they count from 0)",
                dir.display(),
                manifest.view_angles_deg.len()
            );
        }
        let calibration_path = dir.join(crate::store::CALIBRATION);
        let calibration = CalibrationFile::load(&calibration_path)?;
        let lights_calibration = calibration.require_lights(&calibration_path)?;
        let dark = match manifest.dark_frames {
            true => Some(folder.read_frame(view, FrameKind::Dark)?),
            false => None,
        };
        let mut images = Vec::with_capacity(manifest.lights.len());
        let mut lights = Vec::with_capacity(manifest.lights.len());
        for &led in &manifest.lights {
            let light = lights_calibration
                .lights
                .get(led as usize)
                .with_context(|| format!("{} has no light {led}", calibration_path.display()))?;
            if light.intensity.is_nan() || light.intensity <= 0.0 {
                bail!(
                    "{}: light {led} has intensity {}",
                    calibration_path.display(),
                    light.intensity
                );
            }
            let frame = folder.read_frame(view, FrameKind::Light(led))?;
            let scale = 1.0 / (65535.0 * light.intensity as f32);
            images.push(
                frame
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        if v >= SATURATED {
                            f32::NAN
                        } else {
                            let black = dark.as_ref().map_or(0, |d| d[i]);
                            v.saturating_sub(black) as f32 * scale
                        }
                    })
                    .collect(),
            );
            lights.push(light.direction.normalize().cast::<f32>());
        }
        let (width, height) = (manifest.width, manifest.height);
        let gt_mask = dir.join("gt").join(format!("v{view:03}")).join("mask.png");
        let mask = if gt_mask.exists() {
            sim::diligent::read_mono16(&gt_mask)?
                .2
                .iter()
                .map(|&m| m > 0)
                .collect()
        } else {
            compute_mask(&max_image(&images), width, height)
        };
        let stack = Self {
            width,
            height,
            images,
            lights,
            mask,
        };
        stack.validate(dir)?;
        Ok(stack)
    }

    /// The view's multi-view image: per pixel, the median over the stack (saturated samples
    /// skipped), which suppresses shadows and highlights that move with the light.
    pub fn median_image(&self) -> Vec<f32> {
        let mut values = Vec::with_capacity(self.images.len());
        (0..self.pixel_count())
            .map(|i| {
                values.clear();
                values.extend(self.images.iter().map(|im| im[i]).filter(|v| v.is_finite()));
                median(&mut values)
            })
            .collect()
    }

    /// The stack shrunk by an integer `factor`: each output pixel is the mean of its block
    /// (saturated samples skipped; NaN when all are), and in the mask when most of the block is.
    pub fn downsample(&self, factor: u32) -> Self {
        if factor <= 1 {
            return self.clone();
        }
        let (w, h) = (self.width / factor, self.height / factor);
        let f = factor as usize;
        let shrink = |image: &[f32]| -> Vec<f32> {
            let mut out = Vec::with_capacity(w as usize * h as usize);
            for y in 0..h as usize {
                for x in 0..w as usize {
                    let (mut sum, mut count) = (0.0, 0);
                    for dy in 0..f {
                        for dx in 0..f {
                            let v = image[(y * f + dy) * self.width as usize + x * f + dx];
                            if v.is_finite() {
                                sum += v;
                                count += 1;
                            }
                        }
                    }
                    out.push(if count > 0 {
                        sum / count as f32
                    } else {
                        f32::NAN
                    });
                }
            }
            out
        };
        let mask_values: Vec<f32> = self.mask.iter().map(|&m| f32::from(m)).collect();
        Self {
            width: w,
            height: h,
            images: self.images.iter().map(|im| shrink(im)).collect(),
            lights: self.lights.clone(),
            mask: shrink(&mask_values).into_iter().map(|v| v > 0.5).collect(),
        }
    }
}

/// Image names of a DiLiGenT folder: `filenames.txt`, else `001.png`, `002.png`, … while they exist.
fn image_names(dir: &Path) -> Result<Vec<String>> {
    let list = dir.join("filenames.txt");
    if list.exists() {
        let text = std::fs::read_to_string(&list)
            .with_context(|| format!("cannot read {}", list.display()))?;
        return Ok(text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(String::from)
            .collect());
    }
    let names: Vec<String> = (1..)
        .map(|i| format!("{i:03}.png"))
        .take_while(|name| dir.join(name).exists())
        .collect();
    if names.is_empty() {
        bail!(
            "{} has neither filenames.txt nor 001.png: not a DiLiGenT object folder",
            dir.display()
        );
    }
    Ok(names)
}

/// Median of finite values (reorders them); NaN when there are none.
pub fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m
}

/// Per pixel, the largest finite value over the images (0 where none is finite).
pub fn max_image(images: &[Vec<f32>]) -> Vec<f32> {
    let n = images.first().map_or(0, Vec::len);
    (0..n)
        .map(|i| {
            images
                .iter()
                .map(|im| im[i])
                .filter(|v| v.is_finite())
                .fold(0.0, f32::max)
        })
        .collect()
}

/// The object mask from the max-over-lights image: Otsu's threshold, a 3×3 opening against
/// speckle, the largest 4-connected component, and its holes filled.
pub fn compute_mask(max_image: &[f32], width: u32, height: u32) -> Vec<bool> {
    let threshold = otsu_threshold(max_image);
    let raw: Vec<bool> = max_image.iter().map(|&v| v > threshold).collect();
    let opened = dilate(&erode(&raw, width, height), width, height);
    let largest = largest_component(&opened, width, height);
    fill_holes(&largest, width, height)
}

/// Otsu's threshold over a 256-bin histogram of the finite values.
fn otsu_threshold(values: &[f32]) -> f32 {
    let max = values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f32::max);
    if max <= 0.0 {
        return 0.0;
    }
    let mut histogram = [0u64; 256];
    for &v in values.iter().filter(|v| v.is_finite()) {
        histogram[((v / max * 255.0) as usize).min(255)] += 1;
    }
    let total: u64 = histogram.iter().sum();
    let weighted_total: f64 = histogram
        .iter()
        .enumerate()
        .map(|(i, &c)| i as f64 * c as f64)
        .sum();
    let (mut below, mut weighted_below, mut best, mut best_bin) = (0u64, 0.0, -1.0, 0);
    for (bin, &count) in histogram.iter().enumerate() {
        below += count;
        weighted_below += bin as f64 * count as f64;
        let above = total - below;
        if below == 0 || above == 0 {
            continue;
        }
        let mean_below = weighted_below / below as f64;
        let mean_above = (weighted_total - weighted_below) / above as f64;
        let between = below as f64 * above as f64 * (mean_below - mean_above).powi(2);
        if between > best {
            best = between;
            best_bin = bin;
        }
    }
    // Values in bins up to best_bin are the dark class: the threshold is that bin's upper edge.
    (best_bin as f32 + 1.0) / 255.0 * max
}

fn erode(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    morphology(mask, width, height, true)
}

fn dilate(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    morphology(mask, width, height, false)
}

/// 3×3 erosion (`all`) or dilation (any), treating outside the image as background.
fn morphology(mask: &[bool], width: u32, height: u32, all: bool) -> Vec<bool> {
    let (w, h) = (width as i64, height as i64);
    let at = |x: i64, y: i64| x >= 0 && y >= 0 && x < w && y < h && mask[(y * w + x) as usize];
    (0..h * w)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let mut neighbours = (-1..=1).flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)));
            if all {
                neighbours.all(|(dx, dy)| at(x + dx, y + dy))
            } else {
                neighbours.any(|(dx, dy)| at(x + dx, y + dy))
            }
        })
        .collect()
}

/// 4-connected components of `mask`, labelled from 1 (0 = background), and their sizes.
fn components(mask: &[bool], width: u32, height: u32) -> (Vec<u32>, Vec<usize>) {
    let (w, h) = (width as usize, height as usize);
    let mut labels = vec![0u32; w * h];
    let mut sizes = vec![0usize];
    let mut queue = VecDeque::new();
    for start in 0..w * h {
        if !mask[start] || labels[start] != 0 {
            continue;
        }
        let label = sizes.len() as u32;
        let mut size = 0;
        labels[start] = label;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            size += 1;
            let (x, y) = (i % w, i / w);
            let neighbours = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                (y > 0).then(|| i - w),
                (y + 1 < h).then(|| i + w),
            ];
            for j in neighbours.into_iter().flatten() {
                if mask[j] && labels[j] == 0 {
                    labels[j] = label;
                    queue.push_back(j);
                }
            }
        }
        sizes.push(size);
    }
    (labels, sizes)
}

fn largest_component(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    let (labels, sizes) = components(mask, width, height);
    let Some(best) = (1..sizes.len()).max_by_key(|&l| sizes[l]) else {
        return vec![false; mask.len()];
    };
    labels.iter().map(|&l| l == best as u32).collect()
}

/// Background regions that do not touch the border become foreground.
fn fill_holes(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    let background: Vec<bool> = mask.iter().map(|&m| !m).collect();
    let (labels, sizes) = components(&background, width, height);
    let (w, h) = (width as usize, height as usize);
    let mut touches_border = vec![false; sizes.len()];
    for i in 0..w * h {
        let (x, y) = (i % w, i / w);
        if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
            touches_border[labels[i] as usize] = true;
        }
    }
    mask.iter()
        .zip(&labels)
        .map(|(&m, &l)| m || (l != 0 && !touches_border[l as usize]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_computed_mask_is_the_object_without_speckle_or_holes() {
        // A bright disc with a dark hole, on a dark background with isolated hot pixels.
        let (w, h) = (64u32, 48u32);
        let mut image = vec![0.02f32; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f32 - 30.0, y as f32 - 24.0);
                let r = (dx * dx + dy * dy).sqrt();
                if r < 15.0 {
                    image[(y * w + x) as usize] = if r < 3.0 { 0.01 } else { 0.6 };
                }
            }
        }
        image[(5 * w + 5) as usize] = 0.9;
        image[(40 * w + 60) as usize] = 0.9;
        let mask = compute_mask(&image, w, h);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f32 - 30.0, y as f32 - 24.0);
                let r = (dx * dx + dy * dy).sqrt();
                let inside = mask[(y * w + x) as usize];
                if r < 13.5 {
                    assert!(inside, "({x}, {y}) r={r} should be in the mask");
                } else if r > 16.5 {
                    assert!(!inside, "({x}, {y}) r={r} should be background");
                }
            }
        }
    }

    #[test]
    fn the_median_image_ignores_a_highlight_and_a_shadow() {
        let stack = PsStack {
            width: 1,
            height: 1,
            images: vec![vec![0.5], vec![0.52], vec![0.0], vec![3.0], vec![0.48]],
            lights: vec![Vector3::z(); 5],
            mask: vec![true],
        };
        assert_eq!(stack.median_image(), vec![0.5]);
    }

    #[test]
    fn downsampling_averages_blocks_and_skips_saturated_samples() {
        let stack = PsStack {
            width: 2,
            height: 2,
            images: vec![vec![1.0, 2.0, 3.0, f32::NAN]],
            lights: vec![Vector3::z()],
            mask: vec![true, true, true, false],
        };
        let small = stack.downsample(2);
        assert_eq!((small.width, small.height), (1, 1));
        assert_eq!(small.images[0], vec![2.0]);
        assert_eq!(small.mask, vec![true]);
    }
}
