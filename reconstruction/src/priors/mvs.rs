//! The multi-view-stereo prior (paper, section 3.2): per-view depth and confidence maps from the
//! views' multi-view images and calibrated poses, and a fused world-frame point cloud of the
//! confident, geometrically consistent depths.
//!
//! The method is a plane sweep run on burn (flex on the CPU, wgpu on a GPU):
//! - [`hull`]: a coarse visual hull carved from the silhouettes bounds each reference view's
//!   depth range;
//! - [`sweep`]: for each reference view, depth hypotheses over that range are warped into a few
//!   source views (the nearest by viewing angle), scored by windowed NCC, and reduced by a
//!   softmax over hypotheses into the softmax-weighted depth (paper, eq. 5); a second, narrow
//!   sweep around that depth refines it, and the confidence of the depth reported is the wide
//!   sweep's probability mass within the refinement's half-width of it;
//! - [`fusion`]: each depth is checked against the other views' depths (it must reproject onto
//!   agreeing depths in at least two of them), and the confident, consistent ones become world
//!   points with normals, written as PLY.
//!
//! Not here: learned features or PatchMatch propagation (the paper's PatchMatchNet); the sweep's
//! NCC on the median images is the classical stand-in with the same outputs.
//!
//! Conventions: camera frames are OpenCV's (x right, y down, z forward), depth is camera-frame z
//! in mm (as the simulator's `gt/vNNN/depth.npy`), world is the turntable frame of
//! `calibration.toml`, and 0 depth means "no estimate".

pub mod fusion;
pub mod hull;
pub mod sweep;

use anyhow::{Result, bail};
use burn::tensor::{Device, DeviceKind};
use calibration::camera::CameraModel;
use nalgebra::{Isometry3, Point3};
use std::path::Path;

/// One calibrated view as the sweep needs it.
#[derive(Debug, Clone)]
pub struct MvsView {
    /// The camera (intrinsics and distortion at this view's image size).
    pub camera: CameraModel,
    /// `x_cam = camera_from_world · x_world`.
    pub camera_from_world: Isometry3<f64>,
    /// The multi-view image, row-major, scaled to mean 1 over the mask so views compare.
    pub image: Vec<f32>,
    /// Object pixels.
    pub mask: Vec<bool>,
}

impl MvsView {
    /// Pixels per image.
    pub fn pixel_count(&self) -> usize {
        self.camera.width as usize * self.camera.height as usize
    }

    /// The camera centre in the world frame, mm.
    pub fn centre_in_world(&self) -> Point3<f64> {
        self.camera_from_world.inverse() * Point3::origin()
    }

    /// A view from its parts, checking that they fit together; `image` is rescaled to mean 1
    /// over the mask and its non-finite samples (saturated everywhere) set to 0.
    pub fn new(
        camera: CameraModel,
        camera_from_world: Isometry3<f64>,
        image: Vec<f32>,
        mask: Vec<bool>,
    ) -> Result<Self> {
        let n = camera.width as usize * camera.height as usize;
        if image.len() != n || mask.len() != n {
            bail!(
                "the camera is {}×{} ({n} pixels) but the image has {} and the mask {}",
                camera.width,
                camera.height,
                image.len(),
                mask.len()
            );
        }
        let (sum, count) = image
            .iter()
            .zip(&mask)
            .filter(|(v, m)| **m && v.is_finite())
            .fold((0.0f64, 0usize), |(s, c), (v, _)| (s + *v as f64, c + 1));
        let mean = if count > 0 { sum / count as f64 } else { 0.0 };
        let scale = if mean > 0.0 { (1.0 / mean) as f32 } else { 1.0 };
        let image = image
            .iter()
            .map(|v| if v.is_finite() { v * scale } else { 0.0 })
            .collect();
        Ok(Self {
            camera,
            camera_from_world,
            image,
            mask,
        })
    }
}

/// The camera of an image shrunk by an integer factor as [`PsStack::downsample`] does: output
/// pixel x covers input pixels k·x … k·x+k−1, so its centre is at k·x + (k−1)/2.
///
/// [`PsStack::downsample`]: crate::priors::preprocess::PsStack::downsample
pub fn downsampled_camera(camera: &CameraModel, factor: u32) -> CameraModel {
    if factor <= 1 {
        return *camera;
    }
    let k = factor as f64;
    let half = (k - 1.0) / 2.0;
    let mut small = *camera;
    small.intrinsics.fx /= k;
    small.intrinsics.fy /= k;
    small.intrinsics.skew /= k;
    small.intrinsics.cx = (camera.intrinsics.cx - half) / k;
    small.intrinsics.cy = (camera.intrinsics.cy - half) / k;
    small.width = camera.width / factor;
    small.height = camera.height / factor;
    small
}

/// Which per-view image the sweep matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MvsImage {
    /// The per-pixel median over the view's stack (the paper's multi-view image).
    Median,
    /// The least-squares photometric-stereo albedo: the shading, which moves with the view
    /// because the lights turn with the camera, divided out, so only the surface's texture is
    /// matched (needs at least three lights).
    Albedo,
}

/// Every view of a scan-store folder: its multi-view image (`image`) and mask (shrunk by
/// `downsample`), the calibrated camera and its turntable pose.
pub fn load_scan_views(dir: &Path, downsample: u32, image: MvsImage) -> Result<Vec<MvsView>> {
    crate::recon::data::load_scan(dir, downsample)?
        .into_iter()
        .map(|view| {
            let stack = view.stack;
            let pixels = match image {
                MvsImage::Median => stack.median_image(),
                MvsImage::Albedo if stack.lights.len() < 3 => bail!(
                    "{}: the albedo image needs at least 3 lights, the scan has {}",
                    dir.display(),
                    stack.lights.len()
                ),
                MvsImage::Albedo => crate::priors::photometric::least_squares(&stack).albedo,
            };
            MvsView::new(view.camera, view.camera_from_world, pixels, stack.mask)
        })
        .collect()
}

/// Where the sweep's tensors live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MvsDevice {
    /// wgpu when the machine has a GPU device node, else the CPU.
    Auto,
    /// burn's wgpu backend (Vulkan/Metal/DX12; on a machine without a GPU, a software adapter).
    Wgpu,
    /// burn's flex backend: pure-Rust CPU.
    Cpu,
}

impl MvsDevice {
    /// The burn device. `Auto` looks for a GPU device node rather than asking wgpu, because
    /// wgpu happily offers a software Vulkan adapter (lavapipe), which is 4–6× slower than flex.
    pub fn device(self) -> Device {
        let gpu_present = || {
            cfg!(target_os = "macos")
                || Path::new("/dev/nvidia0").exists()
                || Path::new("/dev/dri/renderD128").exists()
        };
        match self {
            MvsDevice::Wgpu => Device::wgpu(DeviceKind::DefaultDevice),
            MvsDevice::Auto if gpu_present() => Device::wgpu(DeviceKind::DefaultDevice),
            MvsDevice::Auto | MvsDevice::Cpu => Device::flex(),
        }
    }
}

/// The settings of the sweep and of the fusion.
#[derive(Debug, Clone, PartialEq)]
pub struct MvsOptions {
    /// Depth hypotheses of the wide sweep.
    pub depths: usize,
    /// Hypotheses of the narrow refinement sweep around the wide sweep's depth (0: none).
    pub refine_depths: usize,
    /// Source views per reference view, the nearest by viewing direction.
    pub sources: usize,
    /// NCC window side, pixels (odd).
    pub window: usize,
    /// Softmax temperature on the NCC score (NCC units): lower is more decisive.
    pub temperature: f32,
    /// Confidence at or above which a depth counts as confident (τ_mvs).
    pub tau: f32,
    /// Geometric consistency: largest relative depth disagreement.
    pub consistency_relative_depth: f64,
    /// Geometric consistency: largest forward–backward reprojection error, pixels.
    pub consistency_px: f64,
    /// Geometric consistency: other views that must agree.
    pub min_consistent_views: usize,
    /// Visual hull grid cells along each axis.
    pub hull_resolution: usize,
}

impl Default for MvsOptions {
    fn default() -> Self {
        Self {
            depths: 96,
            refine_depths: 16,
            sources: 3,
            window: 7,
            temperature: 0.02,
            // The paper's τ_mvs.
            tau: 0.9,
            // 1 %: MVSNet-style filtering; at 400 mm that is 4 mm, well above the sweep's error.
            consistency_relative_depth: 0.01,
            consistency_px: 1.0,
            min_consistent_views: 2,
            hull_resolution: 64,
        }
    }
}

impl MvsOptions {
    /// Checks the settings that would otherwise fail deep inside the sweep.
    pub fn validate(&self) -> Result<()> {
        if self.depths < 2 {
            bail!("--depths {} is too few: at least 2", self.depths);
        }
        if self.refine_depths == 1 {
            bail!("--refine-depths 1 cannot span a range: 0 (off) or at least 2");
        }
        if self.sources == 0 {
            bail!("--sources must be at least 1");
        }
        if self.window.is_multiple_of(2) {
            bail!("--window {} must be odd", self.window);
        }
        if self.temperature.is_nan() || self.temperature <= 0.0 {
            bail!(
                "the softmax temperature {} must be positive",
                self.temperature
            );
        }
        if !(0.0..=1.0).contains(&self.tau) {
            bail!("--tau {} is not a probability", self.tau);
        }
        if self.hull_resolution < 8 {
            bail!(
                "a visual hull of {}³ cells is too coarse",
                self.hull_resolution
            );
        }
        Ok(())
    }
}

/// One view's result.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Camera-frame z, mm; 0 where there is no estimate (outside the mask).
    pub depth_mm: Vec<f32>,
    /// The wide sweep's probability (eq. 5) within the refinement's half-width of `depth_mm`:
    /// how much of the sweep supports the depth reported; 0 outside the mask.
    pub confidence: Vec<f32>,
}

impl DepthMap {
    /// Share of the estimated pixels whose confidence reaches `tau`.
    pub fn confident_share(&self, tau: f32) -> f64 {
        let estimated = self.depth_mm.iter().filter(|&&d| d > 0.0).count();
        let confident = self
            .depth_mm
            .iter()
            .zip(&self.confidence)
            .filter(|&(&d, &c)| d > 0.0 && c >= tau)
            .count();
        confident as f64 / estimated.max(1) as f64
    }
}

/// The `count` other views whose viewing directions (camera centre seen from the world
/// origin, where the object is) are nearest to the reference's, nearest first.
pub fn select_sources(views: &[MvsView], reference: usize, count: usize) -> Vec<usize> {
    let direction = |v: &MvsView| v.centre_in_world().coords.normalize();
    let reference_direction = direction(&views[reference]);
    let mut others: Vec<(usize, f64)> = views
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != reference)
        .map(|(i, v)| {
            (
                i,
                reference_direction
                    .dot(&direction(v))
                    .clamp(-1.0, 1.0)
                    .acos(),
            )
        })
        .collect();
    others.sort_by(|a, b| a.1.total_cmp(&b.1));
    others.into_iter().take(count).map(|(i, _)| i).collect()
}

/// Absolute depth error on the pixels where both maps have a depth and `selected` holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthError {
    /// Mean absolute error, mm.
    pub mean_mm: f64,
    /// Median absolute error, mm.
    pub median_mm: f64,
    /// Pixels compared.
    pub pixels: usize,
}

/// The depth error of `estimate` against `truth` (both camera-frame z, 0 = none) on `selected`.
pub fn depth_error(estimate: &[f32], truth: &[f32], selected: &[bool]) -> DepthError {
    let mut errors: Vec<f64> = estimate
        .iter()
        .zip(truth)
        .zip(selected)
        .filter(|&((&e, &t), &s)| s && e > 0.0 && t > 0.0)
        .map(|((&e, &t), _)| (e as f64 - t as f64).abs())
        .collect();
    if errors.is_empty() {
        return DepthError {
            mean_mm: f64::NAN,
            median_mm: f64::NAN,
            pixels: 0,
        };
    }
    let mean_mm = errors.iter().sum::<f64>() / errors.len() as f64;
    let mid = errors.len() / 2;
    let (_, median, _) = errors.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    DepthError {
        mean_mm,
        median_mm: *median,
        pixels: errors.len(),
    }
}

/// The whole prior for a set of views.
#[derive(Debug, Clone)]
pub struct MvsResult {
    /// Per view: its depth map where it was a reference.
    pub maps: Vec<Option<DepthMap>>,
    /// Per view: which depths passed the geometric consistency check.
    pub consistent: Vec<Option<Vec<bool>>>,
    /// Confident, consistent points of every reference view, world frame.
    pub points: Vec<fusion::FusedPoint>,
    /// Seconds each reference view's sweep took (sources and hull excluded), per view.
    pub sweep_seconds: Vec<Option<f64>>,
    /// The visual hull's bounding box, world mm.
    pub hull_bounds: (Point3<f64>, Point3<f64>),
}

/// Runs the sweep for each of `references` (all views when empty), checks consistency among
/// them and fuses the confident, consistent depths.
pub fn reconstruct(
    device: &Device,
    views: &[MvsView],
    references: &[usize],
    options: &MvsOptions,
) -> Result<MvsResult> {
    options.validate()?;
    if views.len() < 2 {
        bail!(
            "multi-view stereo needs at least 2 views, not {}",
            views.len()
        );
    }
    let references: Vec<usize> = match references.is_empty() {
        true => (0..views.len()).collect(),
        false => references.to_vec(),
    };
    if let Some(bad) = references.iter().find(|&&r| r >= views.len()) {
        bail!("view {bad} does not exist: there are {} views", views.len());
    }
    let hull = hull::carve_visual_hull(views, options.hull_resolution)?;
    let mut maps = vec![None; views.len()];
    let mut sweep_seconds = vec![None; views.len()];
    for &r in &references {
        let started = std::time::Instant::now();
        let sources = select_sources(views, r, options.sources);
        let map = sweep::sweep_view(
            device,
            views,
            r,
            &sources,
            hull.depth_range(&views[r]),
            options,
        )?;
        sweep_seconds[r] = Some(started.elapsed().as_secs_f64());
        maps[r] = Some(map);
    }
    let consistent = fusion::geometric_consistency(views, &maps, options)?;
    let points = references
        .iter()
        .flat_map(|&r| match (&maps[r], &consistent[r]) {
            (Some(map), Some(ok)) => fusion::fuse_view(r, &views[r], map, ok, options.tau),
            _ => Vec::new(),
        })
        .collect();
    Ok(MvsResult {
        maps,
        consistent,
        points,
        sweep_seconds,
        hull_bounds: hull.bounds(),
    })
}
