//! `rig mvs SCAN_DIR --out DIR`: the multi-view-stereo prior of a scan — per-view depth
//! (`depth_vNNN.npy`, camera-frame z in mm, 0 = none) and confidence (`confidence_vNNN.png`,
//! 16-bit, 65535 = 1) and the fused cloud of confident, consistent points (`points.ply`, world
//! mm). Prints the time per view and the confident share; with the scan's ground truth at hand
//! (simulated scans) it prints the depth error on the confident pixels.

use super::args::{MvsDeviceArg, MvsImageArg};
use anyhow::{Context, Result, bail};
use clap::Args;
use reconstruction::priors::mvs::{
    MvsDevice, MvsOptions, depth_error, fusion::write_ply, load_scan_views, reconstruct,
};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `rig mvs`.
#[derive(Debug, Args)]
#[command(after_help = "\
Examples:
  rig mvs scans/demo/20261213T101500Z --out mvs
  rig mvs scans/demo/20261213T101500Z --out mvs --views 0,3 --depths 128 --downsample 2")]
pub struct MvsArgs {
    /// A scan-store folder (scan.toml, calibration.toml with the turntable section, frames).
    pub dir: PathBuf,
    /// Folder for depth_vNNN.npy, confidence_vNNN.png and points.ply.
    #[arg(long, default_value = "mvs")]
    pub out: PathBuf,
    /// Reference views to compute (counted from 0); all views when not given. Consistency is
    /// checked among the computed views only.
    #[arg(long, value_delimiter = ',')]
    pub views: Vec<usize>,
    /// Depth hypotheses of the wide sweep over the visual hull's depth range.
    #[arg(long, default_value_t = MvsOptions::default().depths)]
    pub depths: usize,
    /// Hypotheses of the narrow refinement sweep (0: off).
    #[arg(long, default_value_t = MvsOptions::default().refine_depths)]
    pub refine_depths: usize,
    /// Source views per reference view (nearest by viewing direction).
    #[arg(long, default_value_t = MvsOptions::default().sources)]
    pub sources: usize,
    /// NCC window side, pixels (odd).
    #[arg(long, default_value_t = MvsOptions::default().window)]
    pub window: usize,
    /// Softmax temperature on the NCC score.
    #[arg(long, default_value_t = MvsOptions::default().temperature)]
    pub temperature: f32,
    /// Confidence threshold τ_mvs for the point cloud and the error figures.
    #[arg(long, default_value_t = MvsOptions::default().tau)]
    pub tau: f32,
    /// Where the tensors run: auto (a GPU when the machine has one), wgpu, cpu (flex).
    #[arg(long, value_enum, default_value_t = MvsDeviceArg::Auto)]
    pub device: MvsDeviceArg,
    /// The image matched across views: the photometric albedo (shading divided out; matches
    /// better on the simulator's textured object) or the stack's median (the paper's).
    #[arg(long, value_enum, default_value_t = MvsImageArg::Albedo)]
    pub image: MvsImageArg,
    /// Shrink the images by this integer factor first.
    #[arg(long, default_value_t = 1)]
    pub downsample: u32,
}

/// Runs `rig mvs`.
pub fn run(args: MvsArgs) -> Result<()> {
    if !args.dir.join(reconstruction::scan::MANIFEST).exists() {
        bail!(
            "{} is not a scan-store folder (no {})",
            args.dir.display(),
            reconstruction::scan::MANIFEST
        );
    }
    let options = MvsOptions {
        depths: args.depths,
        refine_depths: args.refine_depths,
        sources: args.sources,
        window: args.window,
        temperature: args.temperature,
        tau: args.tau,
        ..MvsOptions::default()
    };
    options.validate()?;
    let loading = Instant::now();
    let views = load_scan_views(&args.dir, args.downsample, args.image.into())?;
    let loaded_s = loading.elapsed().as_secs_f64();
    let device = MvsDevice::from(args.device).device();
    let started = Instant::now();
    let result = reconstruct(&device, &views, &args.views, &options)?;
    let total_s = started.elapsed().as_secs_f64();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;

    let (lo, hi) = result.hull_bounds;
    println!(
        "{} views loaded in {loaded_s:.2} s; visual hull x {:.0}..{:.0}, y {:.0}..{:.0}, z {:.0}..{:.0} mm; device {device:?}",
        views.len(),
        lo.x,
        hi.x,
        lo.y,
        hi.y,
        lo.z,
        hi.z
    );
    let mut sweep_total_s = 0.0;
    let mut swept = 0;
    for (v, map) in result.maps.iter().enumerate() {
        let Some(map) = map else { continue };
        let seconds = result.sweep_seconds[v].unwrap_or(f64::NAN);
        sweep_total_s += seconds;
        swept += 1;
        formats::npy::write_f32(
            &args.out.join(format!("depth_v{v:03}.npy")),
            &[map.height as usize, map.width as usize],
            &map.depth_mm,
        )
        .with_context(|| format!("writing the depth of view {v}"))?;
        reconstruction::priors::output::write_unit_png(
            &args.out.join(format!("confidence_v{v:03}.png")),
            map.width,
            map.height,
            &map.confidence,
        )?;
        let consistent = result.consistent[v].as_deref().unwrap_or(&[]);
        let kept = map
            .confidence
            .iter()
            .zip(consistent)
            .filter(|&(&c, &ok)| ok && c >= options.tau)
            .count();
        let estimated = map.depth_mm.iter().filter(|&&d| d > 0.0).count();
        print!(
            "view {v:3}: {seconds:.2} s, confident {:.1} % of {estimated} mask pixels, {:.1} % also consistent",
            100.0 * map.confident_share(options.tau),
            100.0 * kept as f64 / estimated.max(1) as f64
        );
        match ground_truth_depth(&args.dir, v, map.width, map.height, args.downsample)? {
            Some(truth) => {
                let confident: Vec<bool> =
                    map.confidence.iter().map(|&c| c >= options.tau).collect();
                let error = depth_error(&map.depth_mm, &truth, &confident);
                println!(
                    "; depth error on confident pixels: mean {:.3} mm, median {:.3} mm ({} pixels)",
                    error.mean_mm, error.median_mm, error.pixels
                );
            }
            None => println!(),
        }
    }
    let ply = args.out.join("points.ply");
    write_ply(&ply, &result.points)?;
    println!(
        "{swept} views in {total_s:.2} s ({:.2} s per view sweeping); {} confident consistent points (τ = {}) in {}",
        sweep_total_s / swept.max(1) as f64,
        result.points.len(),
        options.tau,
        ply.display()
    );
    Ok(())
}

/// The scan's ground-truth depth of `view` (simulated scans), shrunk like the images: a block
/// counts when all of its pixels see the object, with their mean depth.
fn ground_truth_depth(
    dir: &Path,
    view: usize,
    width: u32,
    height: u32,
    downsample: u32,
) -> Result<Option<Vec<f32>>> {
    let path = dir.join("gt").join(format!("v{view:03}")).join("depth.npy");
    if !path.exists() {
        return Ok(None);
    }
    let (shape, depth) = formats::npy::read_f32(&path)?;
    let k = downsample.max(1) as usize;
    let (w, h) = (width as usize, height as usize);
    if shape.len() != 2 || shape[0] < h * k || shape[1] < w * k {
        bail!(
            "{} has shape {shape:?}; the depth maps are {h}×{w} at 1/{k} scale",
            path.display()
        );
    }
    let full_width = shape[1];
    Ok(Some(
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let block: Vec<f32> = (0..k * k)
                    .map(|j| depth[(y * k + j / k) * full_width + x * k + j % k])
                    .collect();
                match block.iter().all(|&d| d > 0.0) {
                    true => block.iter().sum::<f32>() / block.len() as f32,
                    false => 0.0,
                }
            })
            .collect(),
    ))
}
