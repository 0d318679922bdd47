//! `rig normals DIR`: photometric-stereo normals of one view, from a DiLiGenT single-view object
//! folder or from one view of a scan-store folder, written as a DiLiGenT-style normal PNG (and
//! optionally `.npy`); with ground truth at hand it prints the angular error.

use crate::priors::output::{write_normal_npy, write_normal_png};
use crate::priors::photometric::{RobustOptions, angular_error, least_squares, robust};
use crate::priors::preprocess::PsStack;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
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
}

/// Arguments of `rig normals`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig normals ../shared/data/diligent/ballPNG --method robust --out ball.png
  rig normals scans/demo/20261213T101500Z --view 3 --method ls --out v3.png --npy")]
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
}

/// Runs `rig normals`.
pub fn run(args: NormalsArgs) -> Result<()> {
    let started = Instant::now();
    let is_scan = args.dir.join(crate::store::MANIFEST).exists();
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
    let solve_started = Instant::now();
    let map = match args.method {
        Method::Ls => least_squares(&stack),
        Method::Robust => robust(&stack, &RobustOptions::default()),
    };
    let solve = solve_started.elapsed();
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
    }
    Ok(())
}

/// Ground-truth normals (OpenCV frame) from a `.mat` (DiLiGenT) or `.npy` (scan store).
fn read_truth(path: &std::path::Path, width: u32, height: u32) -> Result<Vec<[f32; 3]>> {
    if path.extension().is_some_and(|e| e == "npy") {
        let (shape, data) = sim::npy::read_f32(path)?;
        if shape != [height as usize, width as usize, 3] {
            bail!(
                "{} has shape {shape:?}; the images are {height}×{width}×3",
                path.display()
            );
        }
        Ok(data.chunks_exact(3).map(|n| [n[0], n[1], n[2]]).collect())
    } else {
        sim::diligent::read_normals(path, width, height)
            .with_context(|| format!("reading ground truth {}", path.display()))
    }
}
