//! Preprocessing of one view's photometric-stereo stack, shared by every prior: dark-frame
//! subtraction, division by each light's intensity, the object mask (given, or computed from
//! the max-over-lights image and cleaned up), the view's multi-view image (the per-pixel median
//! over its stack, paper section 3), and optional downsampling.
//!
//! A stack comes from a DiLiGenT single-view folder or from one view of a scan-store folder;
//! both end up as the same [`PsStack`]. Light directions are unit vectors toward the light in
//! the OpenCV camera frame (x right, y down, z forward). A saturated sample is not an
//! observation of the surface's reflectance, so it is stored as NaN and every method skips it.
//! A scan view also knows each pixel's ray and, for near LEDs, each pixel's own light
//! directions and falloff ([`PixelGeometry`]); the methods ask the stack for a pixel's lights
//! ([`PsStack::lights_at`]) and viewing frame ([`PsStack::view_frame`]) instead of assuming an
//! orthographic camera under distant lights.

use crate::scan::{Frame, ScanFolder};
use anyhow::{Context, Result, bail};
use calibration::file::CalibrationFile;
use calibration::radiometry::{
    DEFAULT_AMBIENT_WARN_RATIO, DriftReference, FrameCorrector, RadiometricCalibration,
    region_level,
};
use calibration::stats::upper_median_f32;
use formats::diligent::{read_image_names, read_lights};
use nalgebra::{Point2, Point3, Rotation3, Vector3};
use std::borrow::Cow;
use std::collections::VecDeque;
use std::path::Path;

/// Raw values at or above this are treated as saturated (clipped), not measured.
pub const SATURATED: u16 = 65_500;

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
    /// Per-pixel viewing and lighting geometry, where the stack knows its camera (a scan view):
    /// every method then takes each pixel's own view ray and, for near lights, its own light
    /// directions. `None` (a DiLiGenT folder) is the orthographic, distant-light model.
    pub geometry: Option<PixelGeometry>,
}

/// What makes a view's lighting differ from pixel to pixel: the perspective camera and near
/// LEDs. A point 20 mm off the axis of a rig whose LEDs are 450 mm away sees every light turned
/// by 2.5° from its nominal direction; taking the lights as distant tilts every estimated normal
/// outward by about that much, a bias the reconstruction then integrates into a deformed shape.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelGeometry {
    /// Per pixel: the unit ray through it, camera frame (toward the scene).
    pub rays: Vec<Vector3<f32>>,
    /// Per pixel: the surface point its lights are taken from, camera frame, mm. At first
    /// where the ray crosses the plane through the object's nominal centre facing the camera;
    /// [`PsStack::place_surface`] moves it onto a better estimate (the visual hull): at the
    /// front of a 50 mm object the plane is 25 mm behind the surface, which turns an oblique
    /// LED 450 mm away by a few degrees.
    pub points: Vec<Point3<f32>>,
    /// Near lights, one per light; empty for distant lights.
    pub near_lights: Vec<NearLight>,
}

/// A calibrated near LED: where it is, and how its irradiance falls off from the level its
/// calibrated intensity gives at the object's nominal centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NearLight {
    /// Position, camera frame, mm.
    pub position: Point3<f32>,
    /// The LED's optical axis (unit, camera frame), where the calibration measured one.
    pub axis: Option<Vector3<f32>>,
    /// Exponent of the angular profile cos^k about the axis (0: isotropic).
    pub exponent: f32,
    /// Distance from the LED to the nominal centre, mm (where the falloff is 1).
    pub reference_distance_mm: f32,
    /// Cosine of the centre's angle off the axis (1 without an axis).
    pub reference_cos: f32,
}

impl NearLight {
    /// The LED at `position` (camera frame, mm) with `axis` and profile `exponent`, whose
    /// calibrated intensity holds at `centre`.
    pub fn new(
        position: Point3<f32>,
        axis: Option<Vector3<f32>>,
        exponent: f32,
        centre: &Point3<f32>,
    ) -> Self {
        let mut light = Self {
            position,
            axis: axis.map(|a| a.normalize()),
            exponent,
            reference_distance_mm: (position - centre).norm(),
            reference_cos: 1.0,
        };
        light.reference_cos = light.off_axis_cos(centre);
        light
    }

    /// Unit direction from `point` toward the LED.
    pub fn direction_from(&self, point: &Point3<f32>) -> Vector3<f32> {
        (self.position - point).normalize()
    }

    /// The irradiance at `point` over that at the nominal centre: inverse square of the
    /// distance, times the angular profile's ratio.
    pub fn falloff(&self, point: &Point3<f32>) -> f32 {
        let distance = (self.position - point).norm();
        (self.reference_distance_mm / distance).powi(2)
            * (self.off_axis_cos(point) / self.reference_cos).powf(self.exponent)
    }

    fn off_axis_cos(&self, point: &Point3<f32>) -> f32 {
        self.axis.map_or(1.0, |axis| {
            (point - self.position).normalize().dot(&axis).max(1e-3)
        })
    }
}

impl PixelGeometry {
    /// The geometry of a camera whose image holds the object's nominal centre at `centre`
    /// (camera frame, mm), lit by `near_lights` (empty: distant lights).
    pub fn new(
        camera: &calibration::CameraModel,
        centre: &Point3<f64>,
        near_lights: Vec<NearLight>,
    ) -> Self {
        let (width, height) = (camera.width as usize, camera.height as usize);
        let (rays, points) = (0..width * height)
            .map(|i| {
                let ray = camera
                    .ray(&Point2::new((i % width) as f64, (i / width) as f64))
                    .into_inner();
                // The plane through the centre perpendicular to the camera's axis.
                let point = Point3::from(ray * (centre.z / ray.z));
                (ray.cast::<f32>(), point.cast::<f32>())
            })
            .unzip();
        Self {
            rays,
            points,
            near_lights,
        }
    }

    /// The geometry shrunk by an integer `factor`: each block's mean ray and point.
    fn downsample(&self, width: usize, height: usize, factor: usize) -> Self {
        let (w, h) = (width / factor, height / factor);
        let mut rays = Vec::with_capacity(w * h);
        let mut points = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (mut ray, mut point) = (Vector3::zeros(), Vector3::zeros());
                for dy in 0..factor {
                    for dx in 0..factor {
                        let i = (y * factor + dy) * width + x * factor + dx;
                        ray += self.rays[i];
                        point += self.points[i].coords;
                    }
                }
                rays.push(ray.normalize());
                points.push(Point3::from(point / (factor * factor) as f32));
            }
        }
        Self {
            rays,
            points,
            near_lights: self.near_lights.clone(),
        }
    }
}

impl PsStack {
    /// Pixels per image.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Unit directions toward each light from the surface seen at `pixel`, camera frame: the
    /// near lights' own directions there, else the stack's distant ones.
    pub fn lights_at(&self, pixel: usize) -> Cow<'_, [Vector3<f32>]> {
        match &self.geometry {
            Some(g) if !g.near_lights.is_empty() => {
                let point = g.points[pixel];
                Cow::Owned(
                    g.near_lights
                        .iter()
                        .map(|light| light.direction_from(&point))
                        .collect(),
                )
            }
            _ => Cow::Borrowed(&self.lights),
        }
    }

    /// What the camera measured at `pixel` under `light`, intensity-normalised but without
    /// the near light's falloff divided out: [`PsStack::images`] hold it divided by the
    /// falloff at the pixel's surface point, which the photometric-stereo methods want, while
    /// a renderer that models the falloff per sample (the reconstruction's rendering term)
    /// wants the measurement itself. NaN where the sensor saturated.
    pub fn measured(&self, light: usize, pixel: usize) -> f32 {
        let value = self.images[light][pixel];
        match &self.geometry {
            Some(g) if !g.near_lights.is_empty() => {
                value * g.near_lights[light].falloff(&g.points[pixel])
            }
            _ => value,
        }
    }

    /// Moves the surface points that near lights are taken from: pixel `i` gets the point at
    /// `depth_along_ray[i]` mm along its ray, where that is `Some`. The images are divided by
    /// the falloff at the new point instead of the old one. Without near lights only the points
    /// move (nothing depends on them).
    pub fn place_surface(&mut self, depth_along_ray: &[Option<f32>]) {
        let Some(g) = &mut self.geometry else {
            return;
        };
        for (pixel, depth) in depth_along_ray.iter().enumerate() {
            let Some(depth) = *depth else { continue };
            let moved = Point3::from(g.rays[pixel] * depth);
            for (image, light) in self.images.iter_mut().zip(&g.near_lights) {
                image[pixel] *= light.falloff(&g.points[pixel]) / light.falloff(&moved);
            }
            g.points[pixel] = moved;
        }
    }

    /// The rotation that turns the camera frame into `pixel`'s viewing frame, where the ray
    /// through the pixel is the optical axis (+z): an orthographic method such as the CNN sees
    /// a pixel's lights and normal in that frame. The identity without geometry.
    pub fn view_frame(&self, pixel: usize) -> Rotation3<f32> {
        match &self.geometry {
            Some(g) => Rotation3::rotation_between(&g.rays[pixel], &Vector3::z())
                .unwrap_or_else(Rotation3::identity),
            None => Rotation3::identity(),
        }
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
        if let Some(g) = &self.geometry
            && (g.rays.len() != n
                || g.points.len() != n
                || !(g.near_lights.is_empty() || g.near_lights.len() == self.lights.len()))
        {
            bail!(
                "{}: the per-pixel geometry does not fit the {}×{} stack of {} lights",
                source.display(),
                self.width,
                self.height,
                self.lights.len()
            );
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
        let names = read_image_names(dir)?;
        let (directions, intensities) = read_lights(dir, names.len())?;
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
            images.push(normalised_luminance(
                rgb.as_raw(),
                None,
                &intensity.map(|v| v as f32),
            ));
        }
        let lights = directions
            .iter()
            .map(|d| d.normalize().cast::<f32>())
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
            geometry: None,
        };
        stack.validate(dir)?;
        Ok(stack)
    }

    /// Reads one view of a scan-store folder: its light frames minus its dark frame, divided by
    /// the calibrated intensities, lit from the calibrated directions, with the ground-truth
    /// mask where the scan has one (simulated scans) and a computed mask otherwise. With the
    /// calibrated camera and turntable it also gets each pixel's [`PixelGeometry`]; near lights
    /// then light each pixel from their own positions, and its images are divided by its own
    /// falloff as well.
    ///
    /// Where the calibration has a `[radiometry]` section, every frame is first made light:
    /// the camera's inverse response applied, the dark frame subtracted, the flat-field divided
    /// out, and the frame divided by its LED's drift (its reference region's level over the
    /// level recorded with the intensities; without such a region, the scan's own drift curve
    /// from its repeated reference LED at the frame's capture order). Warnings (ambient light
    /// in the dark frame, an LED far from its calibrated output) are logged;
    /// [`PsStack::from_scan_view_with_radiometry`] returns them with their figures.
    pub fn from_scan_view(dir: &Path, view: usize) -> Result<Self> {
        let (stack, radiometry) = Self::from_scan_view_with_radiometry(dir, view)?;
        for warning in &radiometry.warnings {
            tracing::warn!("{warning}");
        }
        Ok(stack)
    }

    /// [`PsStack::from_scan_view`], with what the radiometric corrections measured on the view.
    pub fn from_scan_view_with_radiometry(
        dir: &Path,
        view: usize,
    ) -> Result<(Self, ViewRadiometry)> {
        let folder = ScanFolder::open(dir)?;
        let manifest = folder.layout().clone();
        if view >= manifest.view_angles_deg.len() {
            bail!(
                "{} has {} views; --view {view} is not one of them (they count from 0)",
                dir.display(),
                manifest.view_angles_deg.len()
            );
        }
        let calibration_path = dir.join(crate::scan::CALIBRATION);
        let calibration = CalibrationFile::load(&calibration_path)?;
        let lights_calibration = calibration.require_lights(&calibration_path)?;
        let radiometry = calibration.radiometry.as_ref();
        let corrector = FrameCorrector::new(radiometry, manifest.width, manifest.height)
            .map_err(|e| anyhow::anyhow!("{}: {e}", calibration_path.display()))?;
        let drift = radiometry.and_then(|r| r.drift.as_ref());
        if let Some(drift) = drift {
            DriftReference::check_region(drift.region, manifest.width, manifest.height)
                .map_err(|e| anyhow::anyhow!("{}: {e}", calibration_path.display()))?;
        }
        // Without a tile that measures every frame's own drift, the scan's repeated reference
        // LED: its drift curve at each frame's capture order.
        let scan_drift = match drift {
            Some(_) => None,
            None => crate::scan::FrameDrift::of_scan(dir, &manifest)?,
        };
        let mut report = ViewRadiometry::default();
        let dark = match manifest.dark_frames {
            true => Some(folder.read_frame_channels(view, Frame::Dark)?),
            false => None,
        };
        let mut images = Vec::with_capacity(manifest.lights.len());
        let mut lights = Vec::with_capacity(manifest.lights.len());
        for &led in &manifest.lights {
            let light = lights_calibration
                .lights
                .get(led as usize)
                .with_context(|| format!("{} has no light {led}", calibration_path.display()))?;
            let (channels, frame) = folder.read_frame_channels(view, Frame::Light(led))?;
            // A colour frame's channels are divided by the light's own colour, as DiLiGenT's.
            let intensity: Vec<f64> = match channels {
                1 => vec![light.intensity],
                _ => light.channel_intensities().to_vec(),
            };
            if let Some(bad) = intensity.iter().find(|&&v| v.is_nan() || v <= 0.0) {
                bail!(
                    "{}: light {led} has intensity {bad}",
                    calibration_path.display()
                );
            }
            let black = match &dark {
                Some((dark_channels, _)) if *dark_channels != channels => bail!(
                    "{}: view {view}'s dark frame has {dark_channels} channel(s) but its frame of \
                     light {led} has {channels}",
                    dir.display()
                ),
                Some((_, samples)) => Some(samples.as_slice()),
                None => None,
            };
            let intensity: Vec<f32> = intensity.iter().map(|&v| v as f32).collect();
            let light_samples = corrector.frame_light(&frame, black, intensity.len());
            let factor = drift
                .and_then(|drift| {
                    let luminance = channel_mean(&light_samples, intensity.len());
                    let level = region_level(&luminance, manifest.width, drift.region);
                    drift.factor(led as usize, level)
                })
                .or_else(|| {
                    let scan_drift = scan_drift.as_ref()?;
                    scan_drift.factor(view, Frame::Light(led))
                });
            if let (Some(factor), Some(drift)) = (factor, drift)
                && (factor - 1.0).abs() > drift.warn_above
            {
                report.warnings.push(format!(
                    "{} view {view}: LED {led} gives {:.1} % of the output it had when the \
                     intensities were calibrated (reference region {:?}); corrected, but check \
                     the LED and the reference tile",
                    dir.display(),
                    100.0 * factor,
                    drift.region
                ));
            }
            report.drift.push(factor);
            images.push(normalised(
                &frame,
                &light_samples,
                &intensity,
                factor.unwrap_or(1.0) as f32,
            ));
            lights.push(light.direction.normalize().cast::<f32>());
        }
        let (width, height) = (manifest.width, manifest.height);
        let geometry = scan_view_geometry(dir, &manifest, lights_calibration, &mut images);
        let mask = view_mask(dir, view, &images, width, height)?;
        let stack = Self {
            width,
            height,
            images,
            lights,
            mask,
            geometry,
        };
        stack.validate(dir)?;
        if let Some((_, dark)) = &dark
            && let Some(ambient) = corrector.ambient(dark)
        {
            stack.report_ambient(ambient, radiometry, dir, view, &mut report);
        }
        Ok((stack, report))
    }

    /// Records the ambient light of the view's dark frame (`ambient`, 0–1 of full scale) and
    /// its share of the lit signal in `report`, with a warning above the calibration's ratio.
    fn report_ambient(
        &self,
        ambient: f64,
        radiometry: Option<&RadiometricCalibration>,
        dir: &Path,
        view: usize,
        report: &mut ViewRadiometry,
    ) {
        let mut lit: Vec<f32> = self
            .median_image()
            .into_iter()
            .zip(&self.mask)
            .filter_map(|(v, &m)| (m && v.is_finite()).then_some(v))
            .collect();
        let lit = upper_median_f32(&mut lit) as f64;
        let ratio = ambient / lit;
        let threshold = radiometry
            .and_then(|r| r.ambient_warn_ratio)
            .unwrap_or(DEFAULT_AMBIENT_WARN_RATIO);
        if ratio > threshold {
            report.warnings.push(format!(
                "{} view {view}: the dark frame holds ambient light of {:.3} % of full scale, \
                 {:.1} % of the lit signal (warning above {:.1} %): it is subtracted, but its \
                 noise stays and any change during the view biases the normals; darken the room",
                dir.display(),
                100.0 * ambient,
                100.0 * ratio,
                100.0 * threshold
            ));
        }
        report.ambient = Some(ambient);
        report.ambient_ratio = ratio.is_finite().then_some(ratio);
    }

    /// The view's multi-view image: per pixel, the median over the stack (saturated samples
    /// skipped), which suppresses shadows and highlights that move with the light.
    pub fn median_image(&self) -> Vec<f32> {
        let mut values = Vec::with_capacity(self.images.len());
        (0..self.pixel_count())
            .map(|i| {
                values.clear();
                values.extend(self.images.iter().map(|im| im[i]).filter(|v| v.is_finite()));
                upper_median_f32(&mut values)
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
            geometry: self
                .geometry
                .as_ref()
                .map(|g| g.downsample(self.width as usize, self.height as usize, f)),
        }
    }
}

/// A scan view's per-pixel geometry from its calibration, and for near lights the images
/// divided by each pixel's own falloff (the calibrated intensities refer to the object's
/// nominal centre; a point nearer a light or off its axis receives more or less than that).
/// `None` when the calibration lacks the turntable axis that places the object, or was made
/// at another image size: the stack then keeps the distant, orthographic model.
fn scan_view_geometry(
    dir: &Path,
    manifest: &crate::scan::ScanLayout,
    lights_calibration: &calibration::file::LightCalibration,
    images: &mut [Vec<f32>],
) -> Option<PixelGeometry> {
    let (camera, turntable) =
        crate::scan::scan_camera_and_turntable(dir, manifest.width, manifest.height).ok()?;
    let centre = turntable.origin;
    let calibrated: Vec<&calibration::file::CalibratedLight> = manifest
        .lights
        .iter()
        .filter_map(|&led| lights_calibration.lights.get(led as usize))
        .collect();
    let positions: Option<Vec<Point3<f64>>> = match lights_calibration.kind {
        calibration::file::LightKind::Near => calibrated.iter().map(|l| l.position_mm).collect(),
        calibration::file::LightKind::Distant => None,
    };
    let Some(positions) = positions else {
        return Some(PixelGeometry::new(&camera, &centre, Vec::new()));
    };
    let exponent = lights_calibration.profile_exponent.unwrap_or(0.0) as f32;
    let near_lights = calibrated
        .iter()
        .zip(&positions)
        .map(|(light, position)| {
            NearLight::new(
                position.cast::<f32>(),
                light.axis.map(|a| a.cast::<f32>()),
                exponent,
                &centre.cast::<f32>(),
            )
        })
        .collect();
    let geometry = PixelGeometry::new(&camera, &centre, near_lights);
    for (image, light) in images.iter_mut().zip(&geometry.near_lights) {
        for (value, point) in image.iter_mut().zip(&geometry.points) {
            *value /= light.falloff(point);
        }
    }
    Some(geometry)
}

/// What the radiometric corrections measured on one view of a scan.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ViewRadiometry {
    /// The dark frame's ambient light above black, fraction of full scale, where the response
    /// calibration knows the black level.
    pub ambient: Option<f64>,
    /// That ambient level over the median lit signal of the object.
    pub ambient_ratio: Option<f64>,
    /// Per light of the stack: its drift factor (output now over output at calibration, where
    /// the calibration has a drift reference and the LED lights it; else over output at the
    /// scan's start, where the scan recorded a reference-LED drift curve).
    pub drift: Vec<Option<f64>>,
    /// What deserves the user's attention, with its figure.
    pub warnings: Vec<String>,
}

/// One frame of a DiLiGenT folder as [`PsStack::images`] holds it (no radiometric calibration:
/// DiLiGenT's images are linear and dark-subtracted); see [`normalised`].
fn normalised_luminance(samples: &[u16], black: Option<&[u16]>, intensity: &[f32]) -> Vec<f32> {
    let light = FrameCorrector::identity().frame_light(samples, black, intensity.len());
    normalised(samples, &light, intensity, 1.0)
}

/// One frame of a stack as [`PsStack::images`] holds it: per pixel, the mean over its colour
/// channels of the sample's light (`light`: linearised, dark-subtracted, flat-fielded, fraction
/// of full scale; [`FrameCorrector::frame_light`]) ÷ (the channel's light intensity × the LED's
/// drift factor), and NaN where any channel of the raw `samples` saturated (a clipped channel
/// says nothing of the surface). Both hold `intensity.len()` interleaved channels a pixel (1 for
/// mono, 3 for RGB). DiLiGenT's RGB images and a colour camera's frames are used so; a mono
/// frame is its one channel.
fn normalised(samples: &[u16], light: &[f32], intensity: &[f32], drift: f32) -> Vec<f32> {
    let channels = intensity.len().max(1);
    let scale: Vec<f32> = intensity.iter().map(|v| 1.0 / (v * drift)).collect();
    samples
        .chunks_exact(channels)
        .zip(light.chunks_exact(channels))
        .map(|(values, light)| {
            if values.iter().any(|&v| v >= SATURATED) {
                return f32::NAN;
            }
            let sum: f32 = light.iter().zip(&scale).map(|(l, s)| l * s).sum();
            sum / channels as f32
        })
        .collect()
}

/// A scan view's object mask: the simulator's ground truth where the scan has one, else
/// computed from the brightest image of the stack.
fn view_mask(
    dir: &Path,
    view: usize,
    images: &[Vec<f32>],
    width: u32,
    height: u32,
) -> Result<Vec<bool>> {
    let gt_mask = dir.join("gt").join(format!("v{view:03}")).join("mask.png");
    Ok(if gt_mask.exists() {
        formats::png16::read_mono16(&gt_mask)?
            .2
            .iter()
            .map(|&m| m > 0)
            .collect()
    } else {
        compute_mask(&max_image(images), width, height)
    })
}

/// Per pixel, the mean of its `channels` interleaved samples.
fn channel_mean(samples: &[f32], channels: usize) -> Vec<f32> {
    let channels = channels.max(1);
    samples
        .chunks_exact(channels)
        .map(|c| c.iter().sum::<f32>() / channels as f32)
        .collect()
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

/// 3×3 dilation (outside the image is background, which for a dilation is the same as
/// clipping its square at the border).
fn dilate(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    crate::masks::dilate_square(mask, width as usize, height as usize, 1)
}

/// 3×3 erosion, treating outside the image as background (so the border erodes: unlike a
/// dilation, this is not the clipped square of [`crate::masks::dilate_square`]).
fn erode(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    let (w, h) = (width as i64, height as i64);
    let at = |x: i64, y: i64| x >= 0 && y >= 0 && x < w && y < h && mask[(y * w + x) as usize];
    (0..h * w)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            (-1..=1).all(|dy| (-1..=1).all(|dx| at(x + dx, y + dy)))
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

    /// An LED 400 mm up and in front of a centre 500 mm from the camera, tilted toward it.
    fn oblique_led() -> NearLight {
        let position = Point3::new(0.0, -300.0, 235.0);
        let centre = Point3::new(0.0, 0.0, 500.0);
        NearLight::new(position, Some(centre - position), 2.0, &centre)
    }

    #[test]
    fn a_near_lights_falloff_is_one_at_the_centre_and_follows_distance_and_profile() {
        let light = oblique_led();
        let centre = Point3::new(0.0, 0.0, 500.0);
        assert!((light.falloff(&centre) - 1.0).abs() < 1e-5);
        // Twice as far along the axis: a quarter of the light, on the axis.
        let far = light.position + (centre - light.position) * 2.0;
        assert!((light.falloff(&far) - 0.25).abs() < 1e-4);
        // Off the axis at the same distance: cos² less.
        let distance = (centre - light.position).norm();
        let turned = Rotation3::from_axis_angle(&Vector3::x_axis(), 0.3);
        let off_axis = light.position + turned * (centre - light.position);
        let expected = 0.3f32.cos().powi(2);
        assert!((light.falloff(&off_axis) - expected).abs() < 1e-4);
        assert!(((off_axis - light.position).norm() - distance).abs() < 1e-3);
    }

    #[test]
    fn placing_the_surface_re_divides_the_images_and_keeps_the_measurement() {
        let (width, height) = (4u32, 1u32);
        let rays = vec![Vector3::new(0.0, 0.0, 1.0f32); 4];
        let plane: Vec<Point3<f32>> = (0..4).map(|_| Point3::new(0.0, 0.0, 500.0)).collect();
        let light = oblique_led();
        // Measurements of a surface 30 mm in front of the plane, divided on the plane.
        let measured = [0.4f32, 0.5, f32::NAN, 0.7];
        let image: Vec<f32> = measured
            .iter()
            .zip(&plane)
            .map(|(m, p)| m / light.falloff(p))
            .collect();
        let mut stack = PsStack {
            width,
            height,
            images: vec![image],
            lights: vec![light.direction_from(&Point3::new(0.0, 0.0, 500.0))],
            mask: vec![true; 4],
            geometry: Some(PixelGeometry {
                rays,
                points: plane,
                near_lights: vec![light],
            }),
        };
        stack.place_surface(&[Some(470.0), Some(470.0), Some(470.0), None]);
        let front = Point3::new(0.0, 0.0, 470.0);
        for (pixel, &m) in measured.iter().enumerate() {
            let got = stack.measured(0, pixel);
            assert!(m.is_nan() == got.is_nan() && (m.is_nan() || (m - got).abs() < 1e-5));
        }
        // The image is now divided by the falloff at the surface; pixel 3 stayed on the plane.
        assert!((stack.images[0][0] - 0.4 / light.falloff(&front)).abs() < 1e-5);
        assert_eq!(stack.geometry.as_ref().unwrap().points[0], front);
        assert_eq!(stack.geometry.as_ref().unwrap().points[3].z, 500.0);
        assert!(light.falloff(&front) > 1.05, "the front is nearer the LED");
        // And the lights are taken from there.
        assert_eq!(stack.lights_at(0)[0], light.direction_from(&front));
    }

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
            geometry: None,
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
            geometry: None,
        };
        let small = stack.downsample(2);
        assert_eq!((small.width, small.height), (1, 1));
        assert_eq!(small.images[0], vec![2.0]);
        assert_eq!(small.mask, vec![true]);
    }
}
