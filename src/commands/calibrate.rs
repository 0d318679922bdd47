//! `rig calibrate intrinsics | turntable | lights`: the calibration procedures of the
//! `calibration` crate as commands, each writing its section of `calibration.toml`.
//!
//! A calibration is built up in steps, each recorded in the file's history: the camera's
//! intrinsics from chessboard images; then the turntable axis from a board standing on the
//! turntable at several angles (which needs the intrinsics); then the lights from a chrome
//! sphere at several positions (directions, and positions of near lights) and a matte sphere
//! (intensities). The turntable and light steps read their captures from scan-store folders,
//! so a capture is crash-proof and checksummed like any scan, and they can capture those
//! folders themselves on the rig (`--sim` for the simulated one) before solving.

use crate::store::{FrameKind, ScanFolder, rfc3339};
use anyhow::{Context, Result, bail};
use calibration::GrayImage;
use calibration::chessboard::{ChessboardPattern, detect_chessboard};
use calibration::file::{CalibrationFile, CameraCalibration, FORMAT_VERSION};
use calibration::intrinsics::{IntrinsicsOptions, calibrate_camera};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// Arguments of `rig calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// The calibration step.
    #[command(subcommand)]
    pub step: Step,
}

/// The calibration steps, in the order a rig is calibrated.
#[derive(Debug, Subcommand)]
pub enum Step {
    /// Camera intrinsics and lens distortion from chessboard images (Zhang + Levenberg–Marquardt).
    #[command(after_help = INTRINSICS_EXAMPLES)]
    Intrinsics(IntrinsicsArgs),
}

const INTRINSICS_EXAMPLES: &str = "\
Take 15–25 images of a flat chessboard filling different parts of the image, tilted up to about
45° in different directions; keep exposure and focus fixed. The pattern counts INNER corners
(a board of 10×7 squares has 9×6 inner corners); prefer patterns whose counts differ in parity
(9×6), so the board's orientation is unambiguous.

Examples:
  rig calibrate intrinsics --images 'board/*.png' --pattern 9x6 --square 25
  rig calibrate intrinsics --images 'board/*.jpg' --pattern 9x6 --square 25 --json > k.json";

/// Arguments of `rig calibrate intrinsics`.
#[derive(Debug, Args)]
pub struct IntrinsicsArgs {
    /// The chessboard images: a glob pattern (quote it), 8- or 16-bit PNG or JPEG.
    #[arg(long)]
    pub images: String,
    /// Inner corners of the board, COLUMNSxROWS (e.g. 9x6).
    #[arg(long)]
    pub pattern: ChessboardPattern,
    /// Side of one square, millimetres.
    #[arg(long)]
    pub square: f64,
    /// The calibration file to write; an existing one keeps its other sections.
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object (fx, fy, cx, cy, dist = [k1, k2, p1, p2, k3], rms_px, images_used,
    /// and per-image details) on stdout instead of the human summary.
    #[arg(long)]
    pub json: bool,
    /// Also estimate skew (off by default: every modern sensor has square pixel axes).
    #[arg(long)]
    pub skew: bool,
    /// Do not estimate the tangential coefficients p1, p2 (keep them 0).
    #[arg(long)]
    pub no_tangential: bool,
    /// Do not estimate k3 (keep it 0): advisable for lenses with little distortion or few images.
    #[arg(long)]
    pub no_k3: bool,
    /// Keep images whose reprojection error marks them as outliers (they are reported either
    /// way).
    #[arg(long)]
    pub keep_outliers: bool,
}

/// Runs `rig calibrate`.
pub fn run(args: CalibrateArgs) -> Result<()> {
    match args.step {
        Step::Intrinsics(args) => intrinsics(args),
    }
}

/// Expands a glob into a sorted list of files, or says that nothing matched.
pub fn expand_glob(pattern: &str) -> Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = glob::glob(pattern)
        .with_context(|| format!("{pattern:?} is not a valid glob pattern"))?
        .filter_map(|entry| entry.ok())
        .filter(|path| path.is_file())
        .collect();
    if paths.is_empty() {
        bail!("no files match {pattern:?}");
    }
    paths.sort();
    Ok(paths)
}

/// Reads an image file as one linear channel scaled to 0–1: 16-bit values as they are, 8-bit
/// values /255, colour as the mean of its channels.
pub fn load_gray(path: &Path) -> Result<GrayImage> {
    let image = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?
        .decode()
        .with_context(|| format!("cannot decode image {}", path.display()))?;
    let (width, height) = (image.width(), image.height());
    let rgb = image.to_rgb32f();
    let pixels = rgb.pixels().map(|p| (p[0] + p[1] + p[2]) / 3.0).collect();
    Ok(GrayImage::new(width, height, pixels))
}

/// The mean of a scan view's light frames (dark frame subtracted where the scan has one), as
/// one image scaled to 0–1: the picture of a target under all the rig's lights.
pub fn mean_view_image(folder: &ScanFolder, view: usize) -> Result<GrayImage> {
    let manifest = folder.manifest();
    let dark = match manifest.dark_frames {
        true => Some(folder.read_frame(view, FrameKind::Dark)?),
        false => None,
    };
    let mut sum = vec![0f32; manifest.width as usize * manifest.height as usize];
    for &led in &manifest.lights {
        let frame = folder.read_frame(view, FrameKind::Light(led))?;
        for (i, (s, &v)) in sum.iter_mut().zip(&frame).enumerate() {
            let black = dark.as_ref().map_or(0, |d| d[i]);
            *s += v.saturating_sub(black) as f32;
        }
    }
    let scale = 1.0 / (65535.0 * manifest.lights.len().max(1) as f32);
    Ok(GrayImage::new(
        manifest.width,
        manifest.height,
        sum.into_iter().map(|s| s * scale).collect(),
    ))
}

/// A progress bar for `count` items of work, hidden when stderr is not a terminal.
fn progress(count: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(count as u64);
    bar.set_style(
        ProgressStyle::with_template(&format!("{what} {{bar:30}} {{pos}}/{{len}} {{eta}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Loads `path` to update one section, or starts a new file.
fn open_or_new(path: &Path, now: &str, camera: CameraCalibration) -> Result<CalibrationFile> {
    if path.exists() {
        let mut file = CalibrationFile::load(path)?;
        file.software = software();
        file.created = now.to_string();
        Ok(file)
    } else {
        Ok(CalibrationFile {
            format_version: FORMAT_VERSION,
            software: software(),
            created: now.to_string(),
            source: "rig calibrate".into(),
            units: "mm".into(),
            camera,
            turntable: None,
            lights: None,
            history: Vec::new(),
        })
    }
}

fn software() -> String {
    format!("mvps-rig {}", env!("CARGO_PKG_VERSION"))
}

/// What happened to one chessboard image.
struct ImageOutcome {
    path: PathBuf,
    size: (u32, u32),
    corners: Result<Vec<nalgebra::Point2<f64>>, String>,
}

fn intrinsics(args: IntrinsicsArgs) -> Result<()> {
    if !(args.square.is_finite() && args.square > 0.0) {
        bail!("--square {} is not a square size in millimetres", args.square);
    }
    let paths = expand_glob(&args.images)?;
    let bar = progress(paths.len(), "detecting chessboards");
    let outcomes: Vec<ImageOutcome> = paths
        .par_iter()
        .map(|path| {
            let outcome = match load_gray(path) {
                Ok(image) => ImageOutcome {
                    path: path.clone(),
                    size: (image.width, image.height),
                    corners: detect_chessboard(&image, args.pattern)
                        .map(|d| d.corners)
                        .map_err(|e| e.to_string()),
                },
                Err(e) => ImageOutcome {
                    path: path.clone(),
                    size: (0, 0),
                    corners: Err(format!("{e:#}")),
                },
            };
            bar.inc(1);
            outcome
        })
        .collect();
    bar.finish_and_clear();

    let found: Vec<&ImageOutcome> = outcomes.iter().filter(|o| o.corners.is_ok()).collect();
    let Some(first) = found.first() else {
        bail!(
            "no {}×{} chessboard was found in any of the {} images matching {:?}",
            args.pattern.columns,
            args.pattern.rows,
            paths.len(),
            args.images
        );
    };
    let size = first.size;
    if let Some(odd) = found.iter().find(|o| o.size != size) {
        bail!(
            "{} is {}×{} but {} is {}×{}: calibrate one camera mode at a time",
            odd.path.display(),
            odd.size.0,
            odd.size.1,
            first.path.display(),
            size.0,
            size.1
        );
    }
    let views: Vec<Vec<nalgebra::Point2<f64>>> = found
        .iter()
        .map(|o| o.corners.clone().expect("filtered to found boards"))
        .collect();
    let options = IntrinsicsOptions {
        estimate_skew: args.skew,
        estimate_tangential: !args.no_tangential,
        estimate_k3: !args.no_k3,
        exclude_outliers: !args.keep_outliers,
        ..IntrinsicsOptions::default()
    };
    let board = args.pattern.board_points(args.square);
    let result = calibrate_camera(&board, &views, size.0, size.1, &options)
        .with_context(|| format!("calibrating from {} chessboard images", views.len()))?;
    let used = views.len() - result.outlier_views.len() * usize::from(!args.keep_outliers);
    let outlier_paths: Vec<&Path> = result
        .outlier_views
        .iter()
        .map(|&i| found[i].path.as_path())
        .collect();

    let now = rfc3339(SystemTime::now());
    let camera = CameraCalibration {
        model: result.model,
        rms_px: Some(result.rms_px),
    };
    let mut file = open_or_new(&args.out, &now, camera)?;
    let had_dependents = file.turntable.is_some() || file.lights.is_some();
    file.camera = camera;
    file.record(
        "camera",
        &now,
        format!(
            "chessboard {}x{} {} mm, {used} of {} images",
            args.pattern.columns,
            args.pattern.rows,
            args.square,
            paths.len()
        ),
        format!("rms {:.3} px", result.rms_px),
    );
    file.save(&args.out)?;

    let k = &result.model.intrinsics;
    let d = &result.model.distortion;
    if args.json {
        let images: Vec<serde_json::Value> = outcomes
            .iter()
            .map(|o| {
                let index = found.iter().position(|f| f.path == o.path);
                match (&o.corners, index) {
                    (Ok(_), Some(i)) => serde_json::json!({
                        "file": o.path,
                        "found": true,
                        "rms_px": result.per_view_rms_px[i],
                        "outlier": result.outlier_views.contains(&i),
                    }),
                    (Err(reason), _) => serde_json::json!({
                        "file": o.path, "found": false, "reason": reason,
                    }),
                    (Ok(_), None) => unreachable!("every found board is in `found`"),
                }
            })
            .collect();
        let summary = serde_json::json!({
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "skew": k.skew,
            "dist": [d.k1, d.k2, d.p1, d.p2, d.k3],
            "rms_px": result.rms_px,
            "images_used": used,
            "images_found": found.len(),
            "images_total": paths.len(),
            "width": size.0, "height": size.1,
            "outliers": outlier_paths,
            "images": images,
            "out": args.out,
        });
        println!("{summary}");
    } else {
        for o in &outcomes {
            if let Err(reason) = &o.corners {
                eprintln!("skipped {}: {reason}", o.path.display());
            }
        }
        for (i, o) in found.iter().enumerate() {
            let mark = if result.outlier_views.contains(&i) {
                "  OUTLIER"
            } else {
                ""
            };
            eprintln!(
                "{}: {:.3} px{mark}",
                o.path.display(),
                result.per_view_rms_px[i]
            );
        }
        println!(
            "camera {}×{}: fx {:.2} fy {:.2} cx {:.2} cy {:.2} px; k1 {:.5} k2 {:.5} p1 {:.6} p2 {:.6} k3 {:.5}",
            size.0, size.1, k.fx, k.fy, k.cx, k.cy, d.k1, d.k2, d.p1, d.p2, d.k3
        );
        println!(
            "rms {:.3} px over {used} images ({} outliers{}); wrote {}",
            result.rms_px,
            result.outlier_views.len(),
            if args.keep_outliers {
                ", kept"
            } else {
                ", excluded"
            },
            args.out.display()
        );
    }
    if had_dependents {
        eprintln!(
            "note: {} also holds a turntable or lights section measured with the previous \
             intrinsics; run `rig calibrate turntable` and `rig calibrate lights` again",
            args.out.display()
        );
    }
    Ok(())
}
