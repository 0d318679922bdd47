//! `rig reconstruct DIR`: the whole pipeline on a scan-store folder or a DiLiGenT-MV object
//! folder — priors, neural SDF, mesh — with progress, resumable checkpoints and
//! `recon/metrics.json` (timings per stage, loss curve) beside the mesh.

pub use super::args::{DeviceChoice, ReconstructArgs};
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};
use reconstruction::priors::cnn::{CnnOptions, ComputeDevice};
use reconstruction::priors::mvs::{MvsImage, MvsOptions};
use reconstruction::recon::data::{PriorOptions, PsPrior};
use reconstruction::recon::field::Architecture;
use reconstruction::recon::optimise::{LossTerms, OptimiseOptions};
use reconstruction::recon::pipeline::{
    FieldConfig, ReconstructOptions, reconstruct, write_metrics,
};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// Runs `rig reconstruct`.
pub fn run(args: ReconstructArgs) -> Result<()> {
    let compute = args.device.resolve();
    let device = compute.device();
    // Batch and grid sizes follow what the device is, not which backend drives it: wgpu on a
    // software Vulkan driver (lavapipe) is a CPU, and the graphics-card sizes (a million
    // points a batch, a 2²⁰-row hash level) only exhaust its memory there.
    let card = reconstruction::recon::transfer::is_graphics_card(&device);
    if compute == ComputeDevice::Wgpu && !card {
        tracing::info!("wgpu found no graphics card (a software driver): CPU-sized defaults");
    }
    let (scan_dir, recon_dir, mesh_path) = resolve_paths(&args)?;
    // The scan folder (a DiLiGenT-MV folder's imported copy included) is locked for the whole
    // run, so it is not reconstructed while it is still being captured, or twice at once.
    let _lock = crate::store::ScanLock::acquire_if_writable(&scan_dir, "reconstruction")?;
    let options = options_from_args(&args, compute, card);
    eprintln!(
        "reconstructing {} on {} ({:?} configuration{}, {} iterations) into {}",
        scan_dir.display(),
        options.device_name,
        options.config,
        if args.paper {
            ", the paper's settings"
        } else {
            ""
        },
        options.optimise.iterations,
        recon_dir.display()
    );
    let reconstruction = fit_with_progress(&scan_dir, &recon_dir, &options, &device)?;
    let mut metrics = reconstruction.metrics.clone();
    let started = std::time::Instant::now();
    let mesh = mesh_in_the_scans_frame(&reconstruction, &scan_dir, &mesh_path, &options, &device)?;
    metrics
        .stages
        .push(reconstruction::recon::pipeline::StageTime {
            name: "mesh".into(),
            seconds: started.elapsed().as_secs_f64(),
        });
    metrics.mesh = reconstruction::recon::mesh::summary(&mesh);
    if let Some(evaluation) = evaluate_against_ground_truth(&scan_dir, &mesh) {
        metrics.evaluation = evaluation;
    }
    write_metrics(&reconstruction.metrics_path, &metrics)?;
    // The report reads SCAN/recon; a reconstruction written elsewhere gets none.
    if recon_dir == scan_dir.join("recon") {
        match crate::report::write_report(&scan_dir) {
            Ok(path) => eprintln!("report: {}", path.display()),
            Err(e) => tracing::warn!("the report could not be written: {e:#}"),
        }
    }
    if let Some(chamfer) = metrics.evaluation["chamfer_mm"].as_f64() {
        eprintln!(
            "against the ground truth: Chamfer {chamfer:.3} mm, F-score@1mm {}",
            metrics.evaluation["fscore"]["1"]
        );
    }
    let total: f64 = metrics.stages.iter().map(|s| s.seconds).sum();
    eprintln!(
        "wrote {} ({} triangles, watertight: {}) and {} in {total:.0} s",
        mesh_path.display(),
        metrics.mesh["triangles"],
        metrics.mesh["watertight"],
        reconstruction.metrics_path.display()
    );
    Ok(())
}

/// The priors and the fit, with a progress bar on a terminal (log lines otherwise).
fn fit_with_progress(
    scan_dir: &Path,
    recon_dir: &Path,
    options: &ReconstructOptions,
    device: &Device,
) -> Result<reconstruction::recon::pipeline::Reconstruction> {
    let bar = (std::io::stderr().is_terminal()).then(|| {
        ProgressBar::new(options.optimise.iterations as u64).with_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {pos}/{len} iterations {per_sec} ETA {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        )
    });
    let total_iterations = options.optimise.iterations;
    let reconstruction = reconstruct(
        scan_dir,
        recon_dir,
        options,
        device,
        |message| match &bar {
            Some(bar) => bar.println(message),
            None => tracing::info!("{message}"),
        },
        |iteration, point| {
            let line = format!(
                "loss {:.4} (mvs {:.4}, ps {:.4}, render {:.4}, mask {:.4}, eikonal {:.4}), β {:.4}",
                point.total,
                point.mvs,
                point.ps,
                point.render,
                point.mask,
                point.eikonal,
                point.beta
            );
            match &bar {
                Some(bar) => {
                    bar.set_position(iteration as u64);
                    bar.set_message(line);
                }
                None => tracing::info!("iteration {iteration}/{total_iterations}: {line}"),
            }
        },
    )?;
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    Ok(reconstruction)
}

/// The fitted field's mesh, written to `mesh_path`: a DiLiGenT-MV object's goes back into the
/// dataset's own frame, where its users (and its mesh_Gt.ply) work; a scan's stays in the
/// calibration's world frame. Returns the mesh in the world frame.
fn mesh_in_the_scans_frame(
    reconstruction: &reconstruction::recon::pipeline::Reconstruction,
    scan_dir: &Path,
    mesh_path: &Path,
    options: &ReconstructOptions,
    device: &Device,
) -> Result<formats::mesh::TriangleMesh> {
    let mesh = reconstruction::recon::mesh::extract(
        &reconstruction.field,
        &reconstruction.normalisation,
        options.mesh_resolution,
        device,
    )?;
    match crate::diligent_import::read_dataset_frame(scan_dir)? {
        Some(world_from_dataset) => {
            let dataset_from_world = world_from_dataset.inverse();
            let in_dataset_frame = formats::mesh::TriangleMesh {
                positions: mesh
                    .positions
                    .iter()
                    .map(|p| dataset_from_world * p)
                    .collect(),
                triangles: mesh.triangles.clone(),
            };
            reconstruction::recon::mesh::write(&in_dataset_frame, mesh_path)?;
        }
        None => reconstruction::recon::mesh::write(&mesh, mesh_path)?,
    }
    Ok(mesh)
}

/// The mesh (world frame) against the scan's ground-truth mesh, when it has one (a simulated or
/// imported scan), as `rig eval` reports it. A failure here only warns: the reconstruction
/// itself is done and written.
fn evaluate_against_ground_truth(
    scan_dir: &Path,
    reconstructed: &formats::mesh::TriangleMesh,
) -> Option<serde_json::Value> {
    let evaluate = || -> Result<Option<serde_json::Value>> {
        let Some(gt_path) = reconstruction::mesh::views::ground_truth_mesh_path(scan_dir)? else {
            return Ok(None);
        };
        let started = std::time::Instant::now();
        let ground_truth = formats::mesh::TriangleMesh::load(&gt_path)?;
        let views = reconstruction::mesh::load_masked_views(scan_dir)?;
        let options = reconstruction::eval::EvalOptions::default();
        let evaluation =
            reconstruction::eval::evaluate(reconstructed, &ground_truth, &views, &options)?;
        let mut json = evaluation.to_json();
        if let Some(object) = json.as_object_mut() {
            object.insert("ground_truth".into(), gt_path.display().to_string().into());
            object.insert("seconds".into(), started.elapsed().as_secs_f64().into());
        }
        Ok(Some(json))
    };
    match evaluate() {
        Ok(evaluation) => evaluation,
        Err(e) => {
            tracing::warn!("the mesh could not be evaluated against the ground truth: {e:#}");
            None
        }
    }
}

/// (scan folder, reconstruction folder, mesh path); a DiLiGenT-MV folder is imported first.
fn resolve_paths(args: &ReconstructArgs) -> Result<(PathBuf, PathBuf, PathBuf)> {
    if !args.dir.is_dir() {
        bail!("{} is not a folder", args.dir.display());
    }
    let is_scan = args.dir.join(reconstruction::scan::MANIFEST).exists();
    let is_diligent_mv = args.dir.join("Calib_Results.mat").exists();
    if !is_scan && !is_diligent_mv {
        bail!(
            "{} is neither a scan-store folder (no {}) nor a DiLiGenT-MV object folder (no \
             Calib_Results.mat)",
            args.dir.display(),
            reconstruction::scan::MANIFEST
        );
    }
    let recon_dir = match &args.out {
        Some(out) => out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
        None if is_scan => args.dir.join("recon"),
        None => {
            let name = args
                .dir
                .file_name()
                .map_or("object".into(), |n| n.to_string_lossy().to_string());
            PathBuf::from(format!("{name}-recon"))
        }
    };
    let mesh_path = args
        .out
        .clone()
        .unwrap_or_else(|| recon_dir.join("mesh.ply"));
    let scan_dir = if is_scan {
        args.dir.clone()
    } else {
        let scan = recon_dir.join("scan");
        if !scan.join(reconstruction::scan::MANIFEST).exists() {
            eprintln!(
                "importing the DiLiGenT-MV folder {} into {}",
                args.dir.display(),
                scan.display()
            );
            crate::diligent_import::import_diligent_mv(&args.dir, &scan)
                .with_context(|| format!("importing {}", args.dir.display()))?;
        }
        scan
    };
    Ok((scan_dir, recon_dir, mesh_path))
}

/// The options for running on `compute`, with defaults sized for a graphics card where `card`
/// is set and for a CPU otherwise.
pub fn options_from_args(
    args: &ReconstructArgs,
    compute: ComputeDevice,
    card: bool,
) -> ReconstructOptions {
    let gpu = card;
    let paper = args.paper;
    let config = if paper {
        FieldConfig::Paper
    } else {
        FieldConfig::from(args.config)
    };
    let (architecture, iterations, learning_rate) = match config {
        FieldConfig::Fast => (
            Architecture::fast(
                args.hash_table_log2.unwrap_or(if gpu { 19 } else { 16 }),
                args.hash_finest
                    .map_or(if gpu { 2048 } else { 512 }, |cells| cells as usize),
            ),
            if gpu { 3000 } else { 800 },
            5e-3,
        ),
        FieldConfig::Paper => (
            Architecture::paper(),
            10_000,
            if paper { 1e-4 } else { 5e-4 },
        ),
    };
    let terms = LossTerms {
        mvs: !args.no_mvs_loss,
        ps: !args.no_ps_loss,
        render: !args.no_render_loss,
        mask: !args.no_mask_loss,
        eikonal: !args.no_eikonal,
    };
    ReconstructOptions {
        downsample: args.downsample,
        architecture,
        config,
        optimise: OptimiseOptions {
            iterations: args.iters.unwrap_or(iterations),
            rays_per_view: args.rays.unwrap_or(if gpu || paper { 1024 } else { 64 }),
            // The paper draws each batch from one view (VolSDF's one image per step); the
            // hash grid trains faster on rays from a few views at once.
            // The paper preset: 1024 rays from every view.
            views_per_batch: args.views_per_batch.unwrap_or(match (paper, config) {
                (true, _) => 0,
                (false, FieldConfig::Paper) => 1,
                (false, FieldConfig::Fast) => 4,
            }),
            samples: args.samples.unwrap_or(if gpu { 64 } else { 24 }),
            coarse_samples: if gpu { 64 } else { 48 },
            eikonal_points: if gpu { 8192 } else { 512 },
            learning_rate: args.learning_rate.unwrap_or(learning_rate),
            lambda_mask: if paper { 0.1 } else { args.lambda_mask },
            lambda_eikonal: args.lambda_eikonal,
            terms,
            single_light: args.single_light || paper,
            fd_step: 2e-3,
            seed: args.seed,
            final_beta: if paper { 0.0 } else { args.final_beta },
            inside_ray_share: if paper { 0.0 } else { args.inside_ray_share },
            mask_inside: !(args.mask_outside_only || paper),
        },
        priors: PriorOptions {
            ps: PsPrior::from(args.ps),
            cnn: CnnOptions {
                mc_samples: if paper { 100 } else { args.mc_samples },
                tau: args.tau_ps,
                rotate_passes: !paper,
                rotations: if paper { 0 } else { args.rotations },
                max_disagreement_deg: args.max_disagreement,
                use_fit_normals: !(args.no_fit_blend || paper),
                ..CnnOptions::default()
            },
            compute,
            mvs: MvsOptions {
                tau: args.tau_mvs,
                ..MvsOptions::default()
            },
            mvs_image: if paper {
                MvsImage::Median
            } else {
                MvsImage::Albedo
            },
            skip_mvs: args.no_mvs_loss,
            skip_ps: args.no_ps_loss,
            use_uncertainty: !args.no_uncertainty,
        },
        mesh_resolution: args.resolution.unwrap_or(if gpu { 512 } else { 192 }),
        resume: !args.restart,
        checkpoint_every: args.checkpoint_every,
        log_every: args.log_every,
        device_name: match compute {
            ComputeDevice::Wgpu => "wgpu".into(),
            ComputeDevice::Cpu => "cpu (flex)".into(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::{Cli, Command};
    use clap::Parser;

    fn parse(extra: &[&str]) -> Result<ReconstructArgs, clap::Error> {
        let mut argv = vec!["rig", "reconstruct", "scan"];
        argv.extend_from_slice(extra);
        match Cli::try_parse_from(argv)?.command {
            Command::Reconstruct(args) => Ok(args),
            other => panic!("parsed as {other:?}"),
        }
    }

    #[test]
    fn the_paper_preset_sets_every_setting_of_the_paper() {
        let args = parse(&["--paper"]).unwrap();
        for card in [false, true] {
            let options = options_from_args(&args, ComputeDevice::Cpu, card);
            assert_eq!(options.config, FieldConfig::Paper);
            assert_eq!(options.architecture, Architecture::paper());
            let optimise = &options.optimise;
            assert_eq!(optimise.learning_rate, 1e-4);
            assert_eq!(optimise.rays_per_view, 1024);
            assert_eq!(optimise.views_per_batch, 0, "every view in each batch");
            assert!(optimise.single_light);
            assert!(!optimise.mask_inside, "the one-sided mask term");
            assert_eq!(optimise.lambda_mask, 0.1);
            assert_eq!(
                optimise.inside_ray_share, 0.0,
                "rays uniform over the image"
            );
            assert_eq!(optimise.final_beta, 0.0, "β as learned");
            assert_eq!(options.priors.cnn.mc_samples, 100);
            assert_eq!(options.priors.cnn.rotations, 0);
            assert!(!options.priors.cnn.use_fit_normals);
            assert!(!options.priors.cnn.rotate_passes);
            assert_eq!(options.priors.mvs_image, MvsImage::Median);
        }
        // The ablations combine with it; a flag that would change one of its settings does not.
        let ablation = parse(&["--paper", "--no-render-loss", "--no-mask-loss"]).unwrap();
        let options = options_from_args(&ablation, ComputeDevice::Cpu, false);
        assert!(!options.optimise.terms.render && !options.optimise.terms.mask);
        assert!(options.priors.use_uncertainty);
        let without = parse(&["--paper", "--no-uncertainty"]).unwrap();
        assert!(
            !options_from_args(&without, ComputeDevice::Cpu, false)
                .priors
                .use_uncertainty
        );
        for conflicting in [
            &["--paper", "--mc-samples", "10"][..],
            &["--paper", "--rotations", "10"],
            &["--paper", "--config", "fast"],
            &["--paper", "--lambda-mask", "0.5"],
            &["--paper", "--rays", "64"],
        ] {
            let error = parse(conflicting).unwrap_err();
            assert_eq!(error.kind(), clap::error::ErrorKind::ArgumentConflict);
        }
    }

    #[test]
    fn without_the_preset_the_defaults_stay_this_projects() {
        let options = options_from_args(&parse(&[]).unwrap(), ComputeDevice::Cpu, false);
        assert_eq!(options.config, FieldConfig::Fast);
        assert_eq!(options.optimise.rays_per_view, 64);
        assert_eq!(options.optimise.views_per_batch, 4);
        assert!(options.optimise.mask_inside);
        assert_eq!(options.priors.mvs_image, MvsImage::Albedo);
        assert!(options.priors.cnn.rotate_passes);
        assert_eq!(
            options.priors.cnn.rotations,
            reconstruction::priors::cnn::DEFAULT_ROTATIONS
        );
    }
}
