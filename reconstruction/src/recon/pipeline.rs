//! The whole reconstruction of one scan folder, stage by stage, as `rig reconstruct` runs it:
//! load → visual hull (the normalisation, and each object pixel's surface point for near
//! lights) → PS prior → MVS prior (both read from `priors/cache.bin` when a previous run of the
//! same images and settings left them) → optimisation (resumable) → mesh → `metrics.json`. Every stage's time and the loss curve go into the metrics; the
//! priors' maps are written for the report.

use super::data::{
    Normalisation, PriorOptions, Priors, ReconView, compute_priors, load_scan, normalisation_of,
    place_surfaces_on_hull, visual_hull,
};
use super::field::{Architecture, SceneField};
use super::optimise::{LossPoint, OptimiseOptions, Optimiser, evaluate_sdf};
use super::prior_cache;
use crate::priors::output::{write_normal_png, write_unit_png};
use anyhow::{Context, Result};
use burn::tensor::Device;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The visual hull's grid, voxels a side: a voxel of about 1/50 of the view's field, which
/// places near-light surface points to a few millimetres (an LED 450 mm away turns by a
/// fraction of a degree over that).
const HULL_RESOLUTION: usize = 64;

/// Which field architecture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FieldConfig {
    /// The paper's: 8×256 MLP with Fourier features, 4×256 radiance MLP.
    Paper,
    /// Multi-resolution hash grid with small MLPs.
    Fast,
}

/// Everything a reconstruction is told.
#[derive(Debug, Clone)]
pub struct ReconstructOptions {
    /// Shrink the images by this factor first.
    pub downsample: u32,
    /// The field's architecture.
    pub architecture: Architecture,
    /// Its name, for the metrics.
    pub config: FieldConfig,
    /// The optimisation's settings.
    pub optimise: OptimiseOptions,
    /// The priors' settings.
    pub priors: PriorOptions,
    /// Marching-cubes cells along the longest side of the object's box.
    pub mesh_resolution: usize,
    /// Continue a matching checkpoint in the reconstruction folder.
    pub resume: bool,
    /// Save a checkpoint every this many iterations.
    pub checkpoint_every: usize,
    /// Log a loss point every this many iterations.
    pub log_every: usize,
    /// The device's name, for the metrics.
    pub device_name: String,
}

/// One stage's wall time.
#[derive(Debug, Clone, Serialize)]
pub struct StageTime {
    /// Stage name.
    pub name: String,
    /// Seconds.
    pub seconds: f64,
}

/// `metrics.json` (the contract the report and the queue read).
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    /// Software version.
    pub software: String,
    /// `paper` or `fast`.
    pub config: FieldConfig,
    /// Where the tensors ran.
    pub device: String,
    /// Iterations done.
    pub iterations: usize,
    /// The iteration a checkpoint was continued from.
    pub resumed_from: Option<usize>,
    /// The input's size.
    pub input: serde_json::Value,
    /// Wall time per stage.
    pub stages: Vec<StageTime>,
    /// The loss curve.
    pub loss_curve: Vec<LossPoint>,
    /// Shares of confident prior pixels.
    pub priors: serde_json::Value,
    /// The mesh's figures.
    pub mesh: serde_json::Value,
    /// The mesh against the scan's ground truth (`gt/mesh.ply` of a simulated or imported
    /// scan) by [`crate::eval`]'s protocol; absent when there is none.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub evaluation: serde_json::Value,
    /// The settings, for the record.
    pub options: OptimiseOptions,
    /// The field's frame.
    pub normalisation: Normalisation,
    /// Host↔device traffic per iteration of the optimisation (absent in metrics written
    /// before it was counted).
    #[serde(default)]
    pub transfers: crate::recon::transfer::IterationTransfers,
    /// VolSDF α and β at the end.
    pub alpha: f64,
    /// VolSDF β at the end.
    pub beta: f64,
}

/// The outcome of [`reconstruct`].
pub struct Reconstruction {
    /// The fitted field (inference device).
    pub field: SceneField,
    /// Its frame.
    pub normalisation: Normalisation,
    /// The loaded views.
    pub views: Vec<ReconView>,
    /// The metrics as written.
    pub metrics: Metrics,
    /// Where `metrics.json` is.
    pub metrics_path: PathBuf,
}

/// Runs the pipeline up to and including the optimisation, writing the priors' maps, the
/// checkpoints and `metrics.json` into `recon_dir`; the mesh stage is [`super::mesh`]'s.
pub fn reconstruct(
    scan_dir: &Path,
    recon_dir: &Path,
    options: &ReconstructOptions,
    device: &Device,
    mut say: impl FnMut(&str),
    mut progress: impl FnMut(usize, &LossPoint),
) -> Result<Reconstruction> {
    std::fs::create_dir_all(recon_dir)
        .with_context(|| format!("cannot create {}", recon_dir.display()))?;
    let mut stages = Vec::new();
    let stage = |stages: &mut Vec<StageTime>, name: &str, seconds: f64| {
        stages.push(StageTime {
            name: name.to_string(),
            seconds,
        })
    };
    let started = Instant::now();
    let mut views = load_scan(scan_dir, options.downsample)?;
    stage(&mut stages, "load", started.elapsed().as_secs_f64());
    let started = Instant::now();
    let hull = visual_hull(&views, HULL_RESOLUTION)?;
    let norm = normalisation_of(&hull)?;
    if views.iter().any(|v| v.stack.geometry.is_some()) {
        let placed = place_surfaces_on_hull(&mut views, &hull);
        say(&format!(
            "near-light surface points on the visual hull for {:.0} % of object pixels",
            placed * 100.0
        ));
    }
    drop(hull);
    stage(&mut stages, "hull", started.elapsed().as_secs_f64());
    say(&format!(
        "{} views × {} lights at {}×{}",
        views.len(),
        views[0].stack.lights.len(),
        views[0].camera.width,
        views[0].camera.height
    ));
    let (priors, priors_reused) =
        cached_or_computed_priors(&views, options, recon_dir, device, &mut say)?;
    stage(&mut stages, "ps_prior", priors.ps_seconds);
    stage(&mut stages, "mvs_prior", priors.mvs_seconds);
    let started = Instant::now();
    write_prior_maps(recon_dir, &views, &priors.views)?;
    stage(&mut stages, "write_priors", started.elapsed().as_secs_f64());
    let priors_summary = priors_summary(&views, &priors, &options.priors, priors_reused);
    say(&format!(
        "priors: {:.0} % of object pixels with a confident normal, {:.0} % with a confident depth",
        priors_summary["ps_confident_share"].as_f64().unwrap_or(0.0) * 100.0,
        priors_summary["mvs_confident_share"]
            .as_f64()
            .unwrap_or(0.0)
            * 100.0
    ));
    let started = Instant::now();
    let optimiser = Optimiser::new(
        &views,
        &priors.views,
        norm,
        options.architecture,
        options.optimise.clone(),
    )?;
    let fitted = optimiser.run(
        device,
        recon_dir,
        options.checkpoint_every,
        options.log_every,
        options.resume,
        &mut progress,
    )?;
    stage(&mut stages, "optimise", started.elapsed().as_secs_f64());
    if let Some(from) = fitted.resumed_from {
        say(&format!("continued the checkpoint at iteration {from}"));
    }
    let cap = crate::recon::optimise::beta_cap(
        &options.optimise,
        &options.architecture,
        options.optimise.iterations,
    );
    let metrics = Metrics::of_fit(&views, options, &fitted, norm, cap, stages, priors_summary);
    let metrics_path = recon_dir.join("metrics.json");
    write_metrics(&metrics_path, &metrics)?;
    Ok(Reconstruction {
        field: fitted.field,
        normalisation: norm,
        views,
        metrics,
        metrics_path,
    })
}

/// The priors of `views`: reused from `recon_dir`'s cache when the images and settings are
/// the same, else computed (and cached; a cache that cannot be written only costs time).
/// Returns them and whether they were reused.
fn cached_or_computed_priors(
    views: &[ReconView],
    options: &ReconstructOptions,
    recon_dir: &Path,
    device: &Device,
    say: &mut impl FnMut(&str),
) -> Result<(Priors, bool)> {
    let cache_path = recon_dir.join("priors").join("cache.bin");
    let cache_key = prior_cache::cache_key(views, &options.priors, options.downsample);
    Ok(match prior_cache::load(&cache_path, &cache_key, views) {
        Some(cached) => {
            say(&format!(
                "priors: reusing {} (same images and settings)",
                cache_path.display()
            ));
            let priors = Priors {
                views: cached,
                ps_seconds: 0.0,
                mvs_seconds: 0.0,
            };
            (priors, true)
        }
        None => {
            let priors = compute_priors(views, &options.priors, device, &mut *say)?;
            // The cache only saves time: a failure to write it is reported, not fatal.
            if let Err(error) = prior_cache::save(&cache_path, &cache_key, &priors.views) {
                say(&format!("warning: the priors were not cached: {error:#}"));
            }
            (priors, false)
        }
    })
}

/// `metrics.json`'s `priors`: the method, the share of object pixels with a confident normal
/// and with a confident depth, the stage times and whether they came from the cache.
fn priors_summary(
    views: &[ReconView],
    priors: &Priors,
    settings: &PriorOptions,
    reused: bool,
) -> serde_json::Value {
    let share = |flags: Vec<&Vec<bool>>, masks: Vec<&Vec<bool>>| {
        let (mut yes, mut total) = (0usize, 0usize);
        for (f, m) in flags.iter().zip(&masks) {
            yes += f.iter().zip(m.iter()).filter(|(f, m)| **f && **m).count();
            total += m.iter().filter(|m| **m).count();
        }
        yes as f64 / total.max(1) as f64
    };
    let masks: Vec<&Vec<bool>> = views.iter().map(|v| &v.stack.mask).collect();
    serde_json::json!({
        "ps_method": settings.ps,
        "ps_confident_share": share(priors.views.iter().map(|p| &p.ps_confident).collect(), masks.clone()),
        "mvs_confident_share": share(priors.views.iter().map(|p| &p.mvs_confident).collect(), masks),
        "ps_seconds": priors.ps_seconds,
        "mvs_seconds": priors.mvs_seconds,
        "reused_from_cache": reused,
    })
}

impl Metrics {
    /// The metrics of a finished fit (no mesh or evaluation yet).
    fn of_fit(
        views: &[ReconView],
        options: &ReconstructOptions,
        fitted: &crate::recon::optimise::Fitted,
        norm: Normalisation,
        cap: f32,
        stages: Vec<StageTime>,
        priors_summary: serde_json::Value,
    ) -> Self {
        let (alpha, beta) = fitted.field.alpha_beta(cap);
        Metrics {
            software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
            config: options.config,
            device: options.device_name.clone(),
            iterations: fitted.state.iteration,
            resumed_from: fitted.resumed_from,
            input: serde_json::json!({
                "views": views.len(),
                "lights": views[0].stack.lights.len(),
                "width": views[0].camera.width,
                "height": views[0].camera.height,
                "downsample": options.downsample,
            }),
            stages,
            loss_curve: fitted.state.loss_curve.clone(),
            priors: priors_summary,
            mesh: serde_json::Value::Null,
            evaluation: serde_json::Value::Null,
            options: options.optimise.clone(),
            normalisation: norm,
            transfers: fitted.transfers,
            alpha: alpha as f64,
            beta: beta as f64,
        }
    }
}

/// Writes `metrics.json` atomically.
pub fn write_metrics(path: &Path, metrics: &Metrics) -> Result<()> {
    crate::files::write_atomically(path, serde_json::to_string_pretty(metrics)?.as_bytes())
}

/// `priors/vNNN/{normals.png, ps_confidence.png, depth.npy, mvs_confidence.png}`.
fn write_prior_maps(
    recon_dir: &Path,
    views: &[ReconView],
    priors: &[super::data::ViewPriors],
) -> Result<()> {
    for (v, (view, prior)) in views.iter().zip(priors).enumerate() {
        let dir = recon_dir.join("priors").join(format!("v{v:03}"));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let (w, h) = (view.camera.width, view.camera.height);
        write_normal_png(&dir.join("normals.png"), w, h, &prior.ps_normals)?;
        let tau = crate::priors::cnn::DEFAULT_TAU;
        let ps_confidence: Vec<f32> = prior
            .ps_variance
            .iter()
            .zip(&prior.ps_confident)
            .zip(&view.stack.mask)
            .map(|((&var, &ok), &inside)| match (inside, ok) {
                (false, _) => 0.0,
                (true, true) if var == 0.0 => 1.0,
                _ => (1.0 - var / (2.0 * tau)).clamp(0.0, 1.0),
            })
            .collect();
        write_unit_png(&dir.join("ps_confidence.png"), w, h, &ps_confidence)?;
        formats::npy::write_f32(
            &dir.join("depth.npy"),
            &[h as usize, w as usize],
            &prior.depth_mm,
        )
        .with_context(|| format!("writing {}", dir.join("depth.npy").display()))?;
        write_unit_png(&dir.join("mvs_confidence.png"), w, h, &prior.mvs_confidence)?;
    }
    Ok(())
}

/// Mean |f| in mm of the field at world points (e.g. ground-truth surface points).
pub fn surface_error_mm(
    field: &SceneField,
    norm: &Normalisation,
    points_in_world: &[nalgebra::Point3<f64>],
    device: &Device,
) -> Result<f64> {
    let flat: Vec<f32> = points_in_world
        .iter()
        .flat_map(|p| {
            let q = norm.to_field(p);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    let f = evaluate_sdf(field, &flat, usize::MAX, device)?;
    Ok(f.iter().map(|v| v.abs() as f64).sum::<f64>() / f.len().max(1) as f64 * norm.radius)
}
