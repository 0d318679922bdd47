//! `rig normals DIR`: photometric-stereo normals of one view, from a DiLiGenT single-view object
//! folder or from one view of a scan-store folder, written as a DiLiGenT-style normal PNG (and
//! optionally `.npy`); with ground truth at hand it prints the angular error. The learned method
//! (`--method cnn`) also writes its per-pixel uncertainty (`--variance`) and prints the share of
//! confident pixels.

use super::args::ComputeDeviceArg;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use reconstruction::priors::cnn::{
    CnnOptions, CnnPs, ComputeDevice, DEFAULT_MAX_DISAGREEMENT_DEG, DEFAULT_MC_SAMPLES,
    DEFAULT_TAU, STANDALONE_ROTATIONS, committed_weights_path,
};
use reconstruction::priors::output::{write_normal_npy, write_normal_png};
use reconstruction::priors::photometric::{RobustOptions, angular_error, least_squares, robust};
use reconstruction::priors::preprocess::PsStack;
use std::path::PathBuf;
use std::time::Instant;

/// Photometric-stereo methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// Woodham's least squares over every unsaturated observation.
    Ls,
    /// Least squares on the observations the Lambertian model explains: shadows and
    /// highlights rejected per pixel.
    Robust,
    /// The learned prior (CNN-PS on 32×32 observation maps): the mean normal of --rotations
    /// passes with the lights turned, and the variance of --mc-samples Monte-Carlo dropout
    /// passes.
    Cnn,
}

/// Full scale of the --variance PNG: 65535 stands for this L1 variance (and above).
pub const VARIANCE_PNG_FULL_SCALE: f32 = 0.1;

/// Arguments of `rig normals`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig normals ../shared/data/diligent/ballPNG --method robust --out ball.png
  rig normals scans/demo/20261213T101500Z --view 3 --method ls --out v3.png --npy
  rig normals ../shared/data/diligent/ballPNG --method cnn --variance var.png")]
pub struct NormalsArgs {
    /// A DiLiGenT object folder (NNN.png or filenames.txt, light_directions.txt,
    /// light_intensities.txt, mask.png) or a scan-store folder (then --view picks the view).
    pub dir: PathBuf,
    /// The method.
    #[arg(long, value_enum, default_value_t = Method::Robust)]
    pub method: Method,
    /// The normal map: 16-bit RGB PNG, (n+1)/2·65535 per component in DiLiGenT's frame
    /// (x right, y up, z toward the camera), zero outside the mask.
    #[arg(long, default_value = "normals.png")]
    pub out: PathBuf,
    /// Also write the normals as an H×W×3 float32 .npy beside --out.
    #[arg(long)]
    pub npy: bool,
    /// With a scan folder: the view, counted from 0.
    #[arg(long, default_value_t = 0)]
    pub view: usize,
    /// Ground-truth normals to compare with: a DiLiGenT Normal_gt.mat (found automatically in
    /// a DiLiGenT folder) or a scan's gt/vNNN/normal.npy (found automatically in a scan).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Shrink the images by this integer factor first.
    #[arg(long, default_value_t = 1)]
    pub downsample: u32,
    /// With --method cnn: write the per-pixel uncertainty as a 16-bit gray PNG, the L1 norm of
    /// the normal's variance over the passes scaled so that 65535 ≙ 0.1 (clipped above; the
    /// default τ = 0.03 is 19661), 0 where no normal was estimated.
    #[arg(long)]
    pub variance: Option<PathBuf>,
    /// With --method cnn: Monte-Carlo dropout passes, each with the lights turned by its own
    /// angle; their spread is the uncertainty (--variance, τ).
    #[arg(long, default_value_t = DEFAULT_MC_SAMPLES)]
    pub mc_samples: usize,
    /// With --method cnn: passes of the network without dropout, the lights turned by evenly
    /// spread angles; their mean is the normal (on the DiLiGenT ball 30 give 1.20° mean error
    /// and 1.07° median, 5 give 1.20° and 1.09°; each pass costs as much as a Monte-Carlo one).
    #[arg(long, default_value_t = STANDALONE_ROTATIONS)]
    pub rotations: usize,
    /// With --method cnn: a pixel is confident where its L1 variance is below this (τ_ps).
    #[arg(long, default_value_t = DEFAULT_TAU)]
    pub tau: f32,
    /// With --method cnn: a pixel is confident only where the robust fit's normal lies within
    /// this many degrees of the network's (inf: no such check). Two estimators that fail in
    /// different ways rarely agree on a wrong normal.
    #[arg(long, default_value_t = DEFAULT_MAX_DISAGREEMENT_DEG, value_name = "DEGREES")]
    pub max_disagreement: f32,
    /// With --method cnn: the normal is the network's alone, not the robust fit's where its
    /// Lambertian shading explains all but 2 % of the pixel's light and the two differ by 5°
    /// or more, or all but 7 % and they disagree beyond --max-disagreement.
    #[arg(long, conflicts_with = "average_with_fit")]
    pub no_fit_blend: bool,
    /// With --method cnn: where the robust fit agrees (within --max-disagreement), the normal
    /// is the mean of the network's and the fit's. Better only on an exactly Lambertian
    /// surface (a simulator's diffuse material); the network already weighs the fit, and the
    /// mean costs real and glossy surfaces (the DiLiGenT ball 1.20° → 1.49°).
    #[arg(long)]
    pub average_with_fit: bool,
    /// With --method cnn: the weights (default: the committed models/cnn-ps.bin of this
    /// source tree).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// With --method cnn: where the network runs, cpu (burn's flex) or wgpu.
    #[arg(long, value_enum, default_value_t = ComputeDeviceArg::Cpu)]
    pub device: ComputeDeviceArg,
    /// With --method cnn: seed of the dropout masks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// With --method cnn: no test-time rotation, as in the paper: the lights stay fixed in
    /// every pass and the normal is the Monte-Carlo passes' mean (no rotation passes).
    #[arg(long, conflicts_with = "rotations")]
    pub no_rotation: bool,
}

/// Runs `rig normals`.
pub fn run(args: NormalsArgs) -> Result<()> {
    let started = Instant::now();
    let is_scan = args.dir.join(reconstruction::scan::MANIFEST).exists();
    let stack = if is_scan {
        PsStack::from_scan_view(&args.dir, args.view)?
    } else {
        PsStack::from_diligent_folder(&args.dir)?
    };
    if args.downsample == 0 {
        bail!("--downsample must be at least 1");
    }
    let stack = stack.downsample(args.downsample);
    let loaded = started.elapsed();
    if args.variance.is_some() && args.method != Method::Cnn {
        bail!("--variance needs --method cnn: only the learned method has an uncertainty");
    }
    let cnn = match args.method {
        Method::Cnn => {
            let weights = args.weights.clone().unwrap_or_else(committed_weights_path);
            Some(CnnPs::load(&weights, ComputeDevice::from(args.device))?)
        }
        _ => None,
    };
    let solve_started = Instant::now();
    let mut uncertainty = None;
    let map = match args.method {
        Method::Ls => least_squares(&stack),
        Method::Robust => robust(&stack, &RobustOptions::default()),
        Method::Cnn => {
            let options = CnnOptions {
                mc_samples: args.mc_samples,
                tau: args.tau,
                seed: args.seed,
                rotate_passes: !args.no_rotation,
                rotations: if args.no_rotation { 0 } else { args.rotations },
                max_disagreement_deg: args.max_disagreement,
                use_fit_normals: !args.no_fit_blend,
                average_with_fit: args.average_with_fit,
                ..CnnOptions::default()
            };
            let estimate = cnn
                .as_ref()
                .context("the network was loaded above")?
                .estimate(&stack, &options)?;
            let map = estimate.map.clone();
            uncertainty = Some(estimate);
            map
        }
    };
    let solve = solve_started.elapsed();
    if let Some(estimate) = &uncertainty {
        println!(
            "{:.1} % of the pixels are confident (L1 variance < τ = {} over {} Monte-Carlo passes, \
             the diffuse shading accounts for at least half of the light, and the robust fit's \
             normal is within {}°; or the fit's normal was taken, its shading explaining the \
             light)",
            100.0 * estimate.confident_share(),
            args.tau,
            args.mc_samples,
            args.max_disagreement
        );
        if let Some(path) = &args.variance {
            write_variance_png(path, map.width, map.height, &estimate.variance)?;
        }
    }
    let estimated = map.normals.iter().filter(|n| **n != [0.0; 3]).count();
    write_normal_png(&args.out, map.width, map.height, &map.normals)?;
    if args.npy {
        write_normal_npy(
            &args.out.with_extension("npy"),
            map.width,
            map.height,
            &map.normals,
        )?;
    }
    println!(
        "{} normals of {}×{} ({} lights) by {:?} in {:.2} s ({:.0} normals/s; loading {:.2} s); wrote {}",
        estimated,
        map.width,
        map.height,
        stack.lights.len(),
        args.method,
        solve.as_secs_f64(),
        estimated as f64 / solve.as_secs_f64().max(1e-9),
        loaded.as_secs_f64(),
        args.out.display()
    );

    let gt_path = args.gt.clone().or_else(|| {
        let candidate = match is_scan {
            true => args
                .dir
                .join("gt")
                .join(format!("v{:03}", args.view))
                .join("normal.npy"),
            false => args.dir.join("Normal_gt.mat"),
        };
        candidate.exists().then_some(candidate)
    });
    if let Some(gt_path) = gt_path {
        if args.downsample > 1 {
            eprintln!(
                "note: no comparison with {}: it is full size",
                gt_path.display()
            );
            return Ok(());
        }
        let truth = read_truth(&gt_path, map.width, map.height)?;
        let masked: Vec<[f32; 3]> = truth
            .iter()
            .zip(&stack.mask)
            .map(|(t, &m)| if m { *t } else { [0.0; 3] })
            .collect();
        let error = angular_error(&map.normals, &masked);
        println!(
            "angular error against {}: mean {:.2}°, median {:.2}° over {} pixels",
            gt_path.display(),
            error.mean_deg,
            error.median_deg,
            error.pixels
        );
        // Whether the uncertainty predicts the error: what the uncertainty-weighted loss
        // terms rely on.
        if let Some(estimate) = &uncertainty {
            let split = |confident: bool| {
                let truth: Vec<[f32; 3]> = masked
                    .iter()
                    .zip(&estimate.confident)
                    .map(|(t, &c)| if c == confident { *t } else { [0.0; 3] })
                    .collect();
                angular_error(&map.normals, &truth)
            };
            let (sure, unsure) = (split(true), split(false));
            if sure.pixels == 0 || unsure.pixels == 0 {
                println!(
                    "the uncertainty splits nothing: {} pixels confident, {} not",
                    sure.pixels, unsure.pixels
                );
            } else {
                println!(
                    "confident pixels: mean {:.2}° over {}; the others: mean {:.2}° over {} \
                     (ratio {:.2})",
                    sure.mean_deg,
                    sure.pixels,
                    unsure.mean_deg,
                    unsure.pixels,
                    sure.mean_deg / unsure.mean_deg
                );
            }
        }
    }
    Ok(())
}

/// Writes the L1 variance as a 16-bit gray PNG (65535 ≙ [`VARIANCE_PNG_FULL_SCALE`]).
fn write_variance_png(
    path: &std::path::Path,
    width: u32,
    height: u32,
    variance: &[f32],
) -> Result<()> {
    let data: Vec<u16> = variance
        .iter()
        .map(|&v| ((v / VARIANCE_PNG_FULL_SCALE).clamp(0.0, 1.0) * 65535.0).round() as u16)
        .collect();
    let image: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(width, height, data).context("variance map size mismatch")?;
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .with_context(|| format!("encoding the variance map {}", path.display()))?;
    reconstruction::files::write_atomically(path, &bytes)
}

/// Ground-truth normals (OpenCV frame) from a `.mat` (DiLiGenT) or `.npy` (scan store).
fn read_truth(path: &std::path::Path, width: u32, height: u32) -> Result<Vec<[f32; 3]>> {
    if path.extension().is_some_and(|e| e == "npy") {
        let (shape, data) = formats::npy::read_f32(path)?;
        if shape != [height as usize, width as usize, 3] {
            bail!(
                "{} has shape {shape:?}; the images are {height}×{width}×3",
                path.display()
            );
        }
        Ok(data.chunks_exact(3).map(|n| [n[0], n[1], n[2]]).collect())
    } else {
        formats::diligent::read_normals(path, width, height)
            .with_context(|| format!("reading ground truth {}", path.display()))
    }
}
