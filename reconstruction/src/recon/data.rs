//! What the optimisation reads: each view's calibrated camera, pose and photometric stack, its
//! two priors (PS normals with confidence, MVS depth with confidence), and the normalisation
//! that puts the object in the unit sphere the field lives in.
//!
//! Frames: cameras are OpenCV's (x right, y down, z forward); the world is the turntable frame
//! of `calibration.toml` (mm); the field's normalised frame is `(x_world − centre) / radius`.

use crate::priors::cnn::{CnnOptions, CnnPs, ComputeDevice, committed_weights_path};
use crate::priors::mvs::{self, MvsImage, MvsOptions, MvsView, downsampled_camera};
use crate::priors::photometric::{
    MIN_DIFFUSE_SHARE, RobustOptions, diffuse_shares, least_squares, robust,
};
use crate::priors::preprocess::PsStack;
use crate::scan::ScanFolder;
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use calibration::camera::CameraModel;
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use std::path::Path;

/// One calibrated view with its images.
#[derive(Debug, Clone)]
pub struct ReconView {
    /// The camera at the stack's (possibly downsampled) size.
    pub camera: CameraModel,
    /// `x_cam = camera_from_world · x_world`.
    pub camera_from_world: Isometry3<f64>,
    /// Images per light (intensity-normalised), lights (camera frame) and mask.
    pub stack: PsStack,
}

/// Loads every view of a scan-store folder, shrunk by `downsample`.
pub fn load_scan(dir: &Path, downsample: u32) -> Result<Vec<ReconView>> {
    if downsample == 0 {
        bail!("--downsample must be at least 1");
    }
    let folder = ScanFolder::open(dir)?;
    let manifest = folder.layout().clone();
    let (camera, turntable) =
        crate::scan::scan_camera_and_turntable(dir, manifest.width, manifest.height)?;
    let camera = downsampled_camera(&camera, downsample);
    manifest
        .view_angles_deg
        .iter()
        .enumerate()
        .map(|(view, angle_deg)| {
            let stack = PsStack::from_scan_view(dir, view)
                .with_context(|| format!("reading view {view} of {}", dir.display()))?
                .downsample(downsample);
            Ok(ReconView {
                camera,
                camera_from_world: turntable.camera_from_world(angle_deg.to_radians()),
                stack,
            })
        })
        .collect()
}

/// Which photometric-stereo method gives the normal prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PsPrior {
    /// The CNN with MC dropout: confident where its variance is under τ_ps (the paper).
    Cnn,
    /// Robust least squares (shadows and highlights rejected). It has no variance of its own:
    /// an estimated pixel counts as confident where its diffuse shading accounts for the
    /// pixel's light (`photometric::MIN_DIFFUSE_SHARE`).
    Robust,
    /// Plain least squares (Woodham); confident as for `Robust`.
    LeastSquares,
}

/// One view's priors, per pixel of its (downsampled) image.
#[derive(Debug, Clone)]
pub struct ViewPriors {
    /// PS normals, OpenCV camera frame; zero where none.
    pub ps_normals: Vec<[f32; 3]>,
    /// PS variance (L1 of the per-component variance); 0 for methods without one.
    pub ps_variance: Vec<f32>,
    /// c_ps.
    pub ps_confident: Vec<bool>,
    /// MVS depth, camera z in mm; 0 where none.
    pub depth_mm: Vec<f32>,
    /// MVS softmax confidence (eq. 5).
    pub mvs_confidence: Vec<f32>,
    /// c_mvs: confident (≥ τ_mvs) and geometrically consistent.
    pub mvs_confident: Vec<bool>,
}

/// Settings of the priors.
#[derive(Debug, Clone)]
pub struct PriorOptions {
    /// Normal prior.
    pub ps: PsPrior,
    /// CNN settings (MC passes, τ_ps).
    pub cnn: CnnOptions,
    /// Where the CNN and the sweep run.
    pub compute: ComputeDevice,
    /// Multi-view stereo settings (τ_mvs among them).
    pub mvs: MvsOptions,
    /// The image the sweep matches.
    pub mvs_image: MvsImage,
    /// Skip multi-view stereo (no MVS term): every c_mvs is 0.
    pub skip_mvs: bool,
    /// Skip photometric stereo (no PS term): every c_ps is 0.
    pub skip_ps: bool,
    /// Weigh the priors by their uncertainty (the method). Off, every estimated normal and
    /// every geometrically consistent depth counts as confident whatever its variance or
    /// probability: the paper's "without uncertainty" ablation (Table 3).
    pub use_uncertainty: bool,
}

/// Both priors of every view and the seconds each took.
pub struct Priors {
    /// Per view.
    pub views: Vec<ViewPriors>,
    /// Seconds of photometric stereo (all views).
    pub ps_seconds: f64,
    /// Seconds of multi-view stereo (all views).
    pub mvs_seconds: f64,
}

/// Computes both priors for every view. `progress` is told each finished step.
pub fn compute_priors(
    views: &[ReconView],
    options: &PriorOptions,
    device: &Device,
    mut progress: impl FnMut(&str),
) -> Result<Priors> {
    let started = std::time::Instant::now();
    let n_views = views.len();
    let mut priors: Vec<ViewPriors> = views
        .iter()
        .map(|v| {
            let n = v.stack.pixel_count();
            ViewPriors {
                ps_normals: vec![[0.0; 3]; n],
                ps_variance: vec![0.0; n],
                ps_confident: vec![false; n],
                depth_mm: vec![0.0; n],
                mvs_confidence: vec![0.0; n],
                mvs_confident: vec![false; n],
            }
        })
        .collect();
    if !options.skip_ps {
        let cnn = match options.ps {
            PsPrior::Cnn => Some(CnnPs::load(&committed_weights_path(), options.compute)?),
            _ => None,
        };
        for (v, view) in views.iter().enumerate() {
            let prior = &mut priors[v];
            match &cnn {
                Some(cnn) => {
                    let estimate = cnn.estimate(&view.stack, &options.cnn)?;
                    prior.ps_confident = match options.use_uncertainty {
                        true => estimate.confident,
                        false => estimate.map.normals.iter().map(|n| n[2] != 0.0).collect(),
                    };
                    prior.ps_normals = estimate.map.normals;
                    prior.ps_variance = estimate.variance;
                }
                None => {
                    let map = match options.ps {
                        PsPrior::Robust => robust(&view.stack, &RobustOptions::default()),
                        _ => least_squares(&view.stack),
                    };
                    // No variance of their own: the data's evidence is their confidence.
                    let shares = diffuse_shares(&view.stack, &map);
                    prior.ps_confident = map
                        .normals
                        .iter()
                        .zip(shares)
                        .map(|(n, share)| {
                            n[2] != 0.0 && (share >= MIN_DIFFUSE_SHARE || !options.use_uncertainty)
                        })
                        .collect();
                    prior.ps_normals = map.normals;
                }
            }
            progress(&format!("PS prior of view {}/{n_views}", v + 1));
        }
    }
    let ps_seconds = started.elapsed().as_secs_f64();
    let started = std::time::Instant::now();
    if !options.skip_mvs {
        let mvs_views = mvs_views(views, options.mvs_image)?;
        let result = mvs::reconstruct(device, &mvs_views, &[], &options.mvs)?;
        for (v, prior) in priors.iter_mut().enumerate() {
            if let (Some(map), Some(consistent)) = (&result.maps[v], &result.consistent[v]) {
                prior.mvs_confident = map
                    .confidence
                    .iter()
                    .zip(consistent)
                    .zip(&map.depth_mm)
                    .map(|((&c, &ok), &d)| {
                        ok && d > 0.0 && (c >= options.mvs.tau || !options.use_uncertainty)
                    })
                    .collect();
                prior.depth_mm = map.depth_mm.clone();
                prior.mvs_confidence = map.confidence.clone();
            }
        }
        progress("MVS prior");
    }
    Ok(Priors {
        views: priors,
        ps_seconds,
        mvs_seconds: started.elapsed().as_secs_f64(),
    })
}

/// The views as the sweep and the visual hull take them (image, mask, camera, pose).
pub fn mvs_views(views: &[ReconView], image: MvsImage) -> Result<Vec<MvsView>> {
    views
        .iter()
        .map(|v| {
            let pixels = match image {
                MvsImage::Albedo if v.stack.lights.len() >= 3 => least_squares(&v.stack).albedo,
                _ => v.stack.median_image(),
            };
            MvsView::new(v.camera, v.camera_from_world, pixels, v.stack.mask.clone())
        })
        .collect()
}

/// The world ↔ normalised-frame map: the object's bounding sphere becomes the unit sphere.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalisation {
    /// World position of the normalised origin, mm.
    pub centre: [f64; 3],
    /// mm per normalised unit.
    pub radius: f64,
}

impl Normalisation {
    /// The sphere around a world box, padded by `padding` (a share of its half-diagonal).
    pub fn around(min: Point3<f64>, max: Point3<f64>, padding: f64) -> Self {
        let centre = nalgebra::center(&min, &max);
        let radius = (max - min).norm() / 2.0 * (1.0 + padding);
        Self {
            centre: [centre.x, centre.y, centre.z],
            radius,
        }
    }

    /// World mm → normalised.
    pub fn to_field(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from((p - Point3::from(self.centre)) / self.radius)
    }

    /// Normalised → world mm.
    pub fn to_world(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(p.coords * self.radius) + Vector3::from(self.centre)
    }
}

/// The visual hull carved from the views' masks on a `resolution`³ grid.
pub fn visual_hull(views: &[ReconView], resolution: usize) -> Result<mvs::hull::VisualHull> {
    mvs::hull::carve_visual_hull(&mvs_views(views, MvsImage::Median)?, resolution)
}

/// Puts each object pixel's surface point, which near lights are taken from, where its ray
/// enters the visual `hull` (instead of on the plane through the object's centre): the PS
/// priors then see each pixel's own light directions and falloff at about the right depth, and
/// the rendering term's targets keep the measurement as taken. Returns the share of object
/// pixels placed (a ray that misses the hull keeps its plane point).
pub fn place_surfaces_on_hull(views: &mut [ReconView], hull: &mvs::hull::VisualHull) -> f64 {
    let (mut placed, mut total) = (0usize, 0usize);
    for view in views.iter_mut() {
        if view.stack.geometry.is_none() {
            continue;
        }
        let depths: Vec<Option<f32>> = pixel_rays(view)
            .iter()
            .zip(&view.stack.mask)
            .map(|((origin, direction), &inside)| {
                if !inside {
                    return None;
                }
                total += 1;
                let hit = hull.first_hit(origin, direction)?;
                placed += 1;
                Some(hit as f32)
            })
            .collect();
        view.stack.place_surface(&depths);
    }
    placed as f64 / total.max(1) as f64
}

/// The bounding sphere of a carved `hull`.
pub fn normalisation_of(hull: &mvs::hull::VisualHull) -> Result<Normalisation> {
    if hull.voxels_in_world.is_empty() {
        bail!(
            "the silhouettes carve nothing: the views' masks do not agree on any point (check \
             the calibration's turntable axis and the masks)"
        );
    }
    let (min, max) = hull.bounds();
    // The hull is conservative (voxels dilated); a 10 % margin keeps the surface off the
    // sphere's boundary, where rays start.
    Ok(Normalisation::around(min, max, 0.1))
}

/// Per pixel of a view: the world ray (origin = camera centre, unit direction).
pub fn pixel_rays(view: &ReconView) -> Vec<(Point3<f64>, Vector3<f64>)> {
    let world_from_camera = view.camera_from_world.inverse();
    let centre = world_from_camera * Point3::origin();
    let width = view.camera.width as usize;
    (0..view.stack.pixel_count())
        .map(|i| {
            let ray = view
                .camera
                .ray(&Point2::new((i % width) as f64, (i / width) as f64))
                .into_inner();
            (centre, (world_from_camera.rotation * ray).normalize())
        })
        .collect()
}

/// The world point of a camera-z depth along a pixel's ray.
pub fn depth_point(view: &ReconView, pixel: usize, depth_mm: f64) -> Point3<f64> {
    let width = view.camera.width as usize;
    let ray = view
        .camera
        .ray(&Point2::new((pixel % width) as f64, (pixel / width) as f64))
        .into_inner();
    let in_camera = Point3::from(ray / ray.z * depth_mm);
    view.camera_from_world.inverse() * in_camera
}
