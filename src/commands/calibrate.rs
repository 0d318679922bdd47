//! `rig calibrate intrinsics | turntable | lights | response | flat-field | drift`: the
//! calibration procedures of the `calibration` crate as commands, each writing its section of
//! `calibration.toml` (the radiometric steps: [`radiometry`]).
//!
//! A calibration is built up in steps, each recorded in the file's history: the camera's
//! intrinsics from images of a chessboard or a ChArUco board; then the turntable axis from a
//! board standing on the turntable at several angles (which needs the intrinsics); then the
//! lights from a chrome sphere at several positions (directions, and positions of near
//! lights) and a matte sphere (intensities). The turntable and light steps read their captures
//! from scan-store folders, so a capture is crash-proof and checksummed like any scan, and
//! they can capture those folders themselves on the rig (`--sim` for the simulated one) before
//! solving.

use crate::scan::{self, HardwareRequest, RigRequest, ScanRequest, SimulatedRigRequest, run_scan};
use crate::store::{FrameKind, ScanFolder, SimulationSettings, rfc3339};
use anyhow::{Context, Result, bail};
use calibration::GrayImage;
use calibration::aruco::DictionaryName;
use calibration::charuco::CharucoBoard;
use calibration::chessboard::{ChessboardPattern, detect_chessboard};
use calibration::file::{CalibrationFile, CameraCalibration, FORMAT_VERSION};
use calibration::intrinsics::{BoardView, IntrinsicsOptions, calibrate_camera_from_views};
use calibration::target::CalibrationTarget;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

mod radiometry;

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
    /// Camera intrinsics and lens distortion from images of a chessboard or a ChArUco board
    /// (Zhang + Levenberg–Marquardt).
    #[command(after_help = INTRINSICS_EXAMPLES)]
    Intrinsics(IntrinsicsArgs),
    /// The turntable axis from a chessboard standing on the turntable at several angles.
    #[command(after_help = TURNTABLE_EXAMPLES)]
    Turntable(TurntableArgs),
    /// LED directions or positions (chrome sphere) and intensities (matte sphere).
    #[command(after_help = LIGHTS_EXAMPLES)]
    Lights(LightsArgs),
    /// The camera's response: a linearity check from an exposure series, and the inverse
    /// curve when the camera is not linear.
    #[command(after_help = radiometry::RESPONSE_EXAMPLES)]
    Response(radiometry::ResponseArgs),
    /// The flat-field (vignetting, sensor shading) from images of a uniform target.
    #[command(name = "flat-field", after_help = radiometry::FLAT_FIELD_EXPOSURE_EXAMPLES)]
    FlatField(radiometry::FlatFieldArgs),
    /// The LED drift reference: a static white tile's level under each LED, so every scan frame
    /// is corrected by its LED's output at the time.
    #[command(after_help = radiometry::DRIFT_EXAMPLES)]
    Drift(radiometry::DriftArgs),
}

const TURNTABLE_EXAMPLES: &str = "\
Stand a chessboard on the turntable, facing the camera, and capture it at angles spanning at
least 60° (±60° is better); the camera's intrinsics must be calibrated first. The world frame
this defines: origin on the axis at the height of the board's centre, +Y up the axis, +X
orthogonal to it and nearest the camera's x axis; positive angles turn counter-clockwise seen
from above.

Examples:
  rig calibrate turntable --sim                        capture on the simulated rig and solve
  rig calibrate turntable --port usb:A1 --camera /dev/video0 --pattern 9x6 --square 25
  rig calibrate turntable --scan scans/calibration-turntable/<time> --pattern 9x6 --square 25
  rig calibrate turntable --images 'tt/*.png' --angles -60,-45,-30,-15,0,15,30,45,60 \\
      --pattern 9x6 --square 25";

const LIGHTS_EXAMPLES: &str = "\
Put a chrome (mirror) sphere on the turntable off its axis: the capture turns the table to
several angles, so the sphere is seen at several positions, and images it under every LED.
Then a matte white sphere on the axis, imaged under every LED, gives the intensities. Near
lights (positions) need two or more sphere positions spread apart; distant lights need one.
The turntable must be calibrated first: directions and intensities refer to its origin.

Examples:
  rig calibrate lights --sim
  rig calibrate lights --port usb:A1 --camera /dev/video0 --chrome-radius 12.7 --matte-radius 25
  rig calibrate lights --chrome scans/chrome/<time> --matte scans/matte/<time> \\
      --chrome-radius 12.7 --matte-radius 25";

/// LEDs lit (one at a time) at each angle of the turntable capture: the board needs light,
/// not every LED; the solve uses their mean image.
const BOARD_CAPTURE_LEDS: u16 = 4;

/// Where a calibration capture runs: the simulated rig or a real one.
#[derive(Debug, Args)]
pub struct CaptureArgs {
    /// Capture on the simulated rig (which shows the calibration target), then solve.
    #[arg(long)]
    pub sim: bool,
    /// With --sim: frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "612x512", requires = "sim", value_parser = scan::parse_resolution)]
    pub resolution: (u32, u32),
    /// Controller port (path or usb:SERIAL) of a real rig to capture with.
    #[arg(long, conflicts_with = "sim", requires = "camera")]
    pub port: Option<String>,
    /// Camera of a real rig (V4L2 path or name, or nokhwa:INDEX|NAME).
    #[arg(long, conflicts_with = "sim", requires = "port")]
    pub camera: Option<String>,
    /// A GRBL (G-code) turntable on this port instead of the controller's own.
    #[arg(long, requires = "port")]
    pub grbl_port: Option<String>,
    /// Store root for the capture (a scan folder, checksummed and resumable like any scan).
    #[arg(long, default_value = "scans")]
    pub store: PathBuf,
}

impl CaptureArgs {
    fn captures(&self) -> bool {
        self.sim || self.port.is_some()
    }
}

/// Arguments of `rig calibrate turntable`.
#[derive(Debug, Args)]
pub struct TurntableArgs {
    /// Capture the board at these angles and solve (see --sim, --port).
    #[command(flatten)]
    pub capture: CaptureArgs,
    /// Solve from an existing capture (a scan folder of the board).
    #[arg(long, conflicts_with_all = ["images", "sim", "port"])]
    pub scan: Option<PathBuf>,
    /// Solve from image files (a glob; sorted by name), with --angles.
    #[arg(long, requires = "angles", conflicts_with_all = ["sim", "port"])]
    pub images: Option<String>,
    /// Turntable angles, degrees: the capture's (default -60 to 60 in 10° steps), or one per
    /// --images file in name order.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub angles: Option<Vec<f64>>,
    /// Inner corners of the board, COLUMNSxROWS (the simulated board's by default with --sim).
    #[arg(long)]
    pub pattern: Option<ChessboardPattern>,
    /// Side of one square, millimetres (the simulated board's by default with --sim).
    #[arg(long)]
    pub square: Option<f64>,
    /// The file with the camera's intrinsics (default: --out). With a simulated capture and no
    /// such file, the simulator's exact camera is used, and said so.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The calibration file to write; an existing one keeps its other sections.
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object with the result instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `rig calibrate lights`.
#[derive(Debug, Args)]
pub struct LightsArgs {
    /// Capture the spheres and solve (see --sim, --port).
    #[command(flatten)]
    pub capture: CaptureArgs,
    /// Solve from an existing chrome-sphere capture (a scan folder; one sphere position per view).
    #[arg(long, conflicts_with_all = ["sim", "port"])]
    pub chrome: Option<PathBuf>,
    /// Existing matte-sphere capture (a scan folder; its first view) for intensities.
    #[arg(long, requires = "chrome")]
    pub matte: Option<PathBuf>,
    /// Chrome sphere radius, mm (the simulated sphere's by default with --sim).
    #[arg(long)]
    pub chrome_radius: Option<f64>,
    /// Matte sphere radius, mm (the simulated sphere's by default with --sim).
    #[arg(long)]
    pub matte_radius: Option<f64>,
    /// Calibrate near lights (positions; needs two or more sphere positions) or distant ones
    /// (directions).
    #[arg(long, value_enum, default_value_t = LightModelArg::Near)]
    pub kind: LightModelArg,
    /// Table angles of the chrome capture, degrees.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,90,180,270"
    )]
    pub angles: Vec<f64>,
    /// Capture with the first N LEDs only (default: all of the rig's; with --sim, a rig of N).
    #[arg(long)]
    pub lights: Option<u16>,
    /// Emission profile exponent of the LEDs (intensity ∝ cos^k off their axis; from the LED's
    /// datasheet: 1 for a Lambertian emitter). Not measurable with spheres.
    #[arg(long, default_value_t = 1.0)]
    pub profile_exponent: f64,
    /// The file with the camera and turntable sections (default: --out).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// The calibration file to write; an existing one keeps its other sections.
    #[arg(long, default_value = "calibration.toml")]
    pub out: PathBuf,
    /// Print one JSON object with the result instead of the human summary.
    #[arg(long)]
    pub json: bool,
}

/// `--kind` of `rig calibrate lights`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LightModelArg {
    /// Directions only.
    Distant,
    /// Positions.
    Near,
}

const INTRINSICS_EXAMPLES: &str = "\
Take 15–25 images of a flat board filling different parts of the image, tilted up to about 45°
in different directions; keep exposure and focus fixed.

A chessboard (--board chessboard, the default) must be seen whole in every image it counts in.
--pattern counts its INNER corners (a board of 10×7 squares has 9×6 inner corners); prefer
patterns whose counts differ in parity (9×6), so the board's orientation is unambiguous.

A ChArUco board (--board charuco) is a chessboard with an ArUco marker in each white square, in
OpenCV's layout (4.6 and later, not its legacy pattern): each corner is identified by the two
markers beside it, so an image that shows the board in part (cut by the image border, or partly
covered) still counts, and views reaching into the image's corners are easy to take.
--squares counts its SQUARES (columns × rows, as OpenCV's CharucoBoard does; the top-left
square is black); --square is a square's side and --marker a marker's side, both in mm as
measured on the print; --dictionary is the markers' ArUco dictionary (4x4_50, 5x5_100 or
6x6_250).

Examples:
  rig calibrate intrinsics --images 'board/*.png' --pattern 9x6 --square 25
  rig calibrate intrinsics --images 'board/*.jpg' --pattern 9x6 --square 25 --json > k.json
  rig calibrate intrinsics --images 'board/*.png' --board charuco --squares 7x5 --square 30 --marker 22 --dictionary 5x5_100";

/// `--board` of `rig calibrate intrinsics`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BoardKindArg {
    /// A plain chessboard, seen whole (--pattern, --square).
    Chessboard,
    /// A ChArUco board, seen whole or in part (--squares, --square, --marker, --dictionary).
    Charuco,
}

/// Parses `--squares COLSxROWS` (a ChArUco board's squares, e.g. `7x5`; `×` and `X` allowed).
pub fn parse_squares(text: &str) -> Result<(u32, u32), String> {
    let bad = |why: &str| format!("{text:?} is not COLUMNSxROWS squares, e.g. 7x5: {why}");
    let (columns, rows) = text
        .split_once(['x', 'X', '×'])
        .ok_or_else(|| bad("no 'x' between the counts"))?;
    let count = |part: &str| {
        part.trim()
            .parse::<u32>()
            .map_err(|_| bad(&format!("{:?} is not a whole number", part.trim())))
    };
    let (columns, rows) = (count(columns)?, count(rows)?);
    if columns < 2 || rows < 2 {
        return Err(bad("a ChArUco board has at least 2 squares each way"));
    }
    Ok((columns, rows))
}

/// Arguments of `rig calibrate intrinsics`.
#[derive(Debug, Args)]
pub struct IntrinsicsArgs {
    /// The board images: a glob pattern (quote it), 8- or 16-bit PNG or JPEG.
    #[arg(long)]
    pub images: String,
    /// The kind of board the images show.
    #[arg(long, value_enum, default_value_t = BoardKindArg::Chessboard)]
    pub board: BoardKindArg,
    /// Chessboard: inner corners of the board, COLUMNSxROWS (e.g. 9x6).
    #[arg(long)]
    pub pattern: Option<ChessboardPattern>,
    /// Side of one square, millimetres (chessboard and ChArUco board).
    #[arg(long)]
    pub square: f64,
    /// ChArUco: squares of the board, COLUMNSxROWS (e.g. 7x5; squares, not inner corners).
    #[arg(long, value_name = "COLSxROWS", value_parser = parse_squares)]
    pub squares: Option<(u32, u32)>,
    /// ChArUco: side of one marker, millimetres (smaller than --square).
    #[arg(long, value_name = "MM")]
    pub marker: Option<f64>,
    /// ChArUco: the markers' ArUco dictionary, 4x4_50, 5x5_100 or 6x6_250 [default: 5x5_100].
    #[arg(long)]
    pub dictionary: Option<DictionaryName>,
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
    /// Write the calibration even when the quality gates find the views too poor to constrain
    /// the principal point or the distortion (the reasons are printed either way).
    #[arg(long)]
    pub accept_poor_coverage: bool,
    /// The lens focus the images were taken at, as the camera reports it (V4L2's raw
    /// `focus_absolute`; a scan records it with the camera in its `scan.toml`). Default: the
    /// focus recorded by the scans the images belong to, if any. Recorded beside the
    /// intrinsics, so a scan at another focus is refused.
    #[arg(long)]
    pub focus: Option<i64>,
}

/// Runs `rig calibrate`.
pub async fn run(args: CalibrateArgs) -> Result<()> {
    match args.step {
        Step::Intrinsics(args) => intrinsics(args),
        Step::Turntable(args) => turntable(args).await,
        Step::Lights(args) => lights(args).await,
        Step::Response(args) => radiometry::response(args),
        Step::FlatField(args) => radiometry::flat_field(args),
        Step::Drift(args) => radiometry::drift(args),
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
    let identity = calibration::radiometry::FrameCorrector::identity();
    let images = view_light_images(folder, view, &identity)?;
    let manifest = folder.manifest();
    let mut sum = vec![0f32; manifest.width as usize * manifest.height as usize];
    for image in &images {
        for (s, v) in sum.iter_mut().zip(&image.pixels) {
            *s += v;
        }
    }
    let scale = 1.0 / images.len().max(1) as f32;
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
            radiometry: None,
            history: Vec::new(),
        })
    }
}

fn software() -> String {
    format!("mvps-rig {}", env!("CARGO_PKG_VERSION"))
}

/// What happened to one board image.
struct ImageOutcome {
    path: PathBuf,
    size: (u32, u32),
    corners: Result<BoardView, String>,
}

/// The board `rig calibrate intrinsics` was told the images show; refuses flags that belong
/// to the other kind of board, naming them.
pub fn intrinsics_target(args: &IntrinsicsArgs) -> Result<CalibrationTarget> {
    let square = args.square;
    if !(square.is_finite() && square > 0.0) {
        bail!("--square {square} is not a square size in millimetres");
    }
    match args.board {
        BoardKindArg::Chessboard => {
            let foreign: Vec<&str> = [
                ("--squares", args.squares.is_some()),
                ("--marker", args.marker.is_some()),
                ("--dictionary", args.dictionary.is_some()),
            ]
            .into_iter()
            .filter_map(|(flag, given)| given.then_some(flag))
            .collect();
            if !foreign.is_empty() {
                let (verb, pronoun) = match foreign.len() {
                    1 => ("describes", "it"),
                    _ => ("describe", "them"),
                };
                bail!(
                    "{} {verb} a ChArUco board: add --board charuco, or leave {pronoun} out for a chessboard",
                    foreign.join(", ")
                );
            }
            let pattern = args.pattern.context(
                "--board chessboard needs --pattern COLUMNSxROWS (the board's inner corners, e.g. 9x6)",
            )?;
            Ok(CalibrationTarget::Chessboard {
                pattern,
                square_mm: square,
            })
        }
        BoardKindArg::Charuco => {
            if let Some(pattern) = args.pattern {
                bail!(
                    "--pattern {pattern} is for chessboards; a ChArUco board takes --squares COLSxROWS (its squares, not inner corners)"
                );
            }
            let (columns, rows) = args.squares.context(
                "--board charuco needs --squares COLSxROWS (the board's squares, e.g. 7x5)",
            )?;
            let marker = args.marker.context(
                "--board charuco needs --marker MM (the side of one marker, millimetres)",
            )?;
            if !(marker.is_finite() && marker > 0.0 && marker < square) {
                bail!(
                    "--marker {marker} is not a marker side in millimetres smaller than --square {square}"
                );
            }
            let dictionary = args.dictionary.unwrap_or(DictionaryName::Aruco5x5_100);
            let board = CharucoBoard::new(columns, rows, square, marker, dictionary).with_context(
                || format!("--squares {columns}x{rows} with --dictionary {dictionary}"),
            )?;
            Ok(CalibrationTarget::Charuco(board))
        }
    }
}

/// The camera focus recorded by the scans `images` are frames of (`<scan>/views/vNNN/*.png`,
/// the camera identity in `<scan>/scan.toml`); `None` when no image is in a scan that recorded
/// one. Images from scans at different focus values are refused, naming both.
fn focus_of_scans<'a>(images: impl Iterator<Item = &'a Path>) -> Result<Option<i64>> {
    let mut found: Option<(i64, PathBuf)> = None;
    for image in images {
        let Some(scan) = image.ancestors().nth(3) else {
            continue;
        };
        if !scan.join(reconstruction::scan::MANIFEST).is_file() {
            continue;
        }
        let focus = crate::store::read_manifest(scan)?
            .hardware
            .and_then(|h| h.camera_identity)
            .and_then(|identity| identity.focus);
        match (focus, &found) {
            (Some(focus), Some((first, first_scan))) if focus != *first => bail!(
                "{} was taken at focus {focus}, but {} at focus {first}: calibrate one focus at a time",
                scan.display(),
                first_scan.display()
            ),
            (Some(focus), None) => found = Some((focus, scan.to_path_buf())),
            _ => {}
        }
    }
    Ok(found.map(|(focus, _)| focus))
}

fn intrinsics(args: IntrinsicsArgs) -> Result<()> {
    let target = intrinsics_target(&args)?;
    let what = match target {
        CalibrationTarget::Chessboard { .. } => "chessboards",
        CalibrationTarget::Charuco(_) => "ChArUco boards",
    };
    let paths = expand_glob(&args.images)?;
    let bar = progress(paths.len(), &format!("detecting {what}"));
    let outcomes: Vec<ImageOutcome> = paths
        .par_iter()
        .map(|path| {
            let outcome = match load_gray(path) {
                Ok(image) => ImageOutcome {
                    path: path.clone(),
                    size: (image.width, image.height),
                    corners: target.detect(&image).map_err(|e| e.to_string()),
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
        match &target {
            CalibrationTarget::Chessboard { pattern, .. } => bail!(
                "no {}×{} chessboard was found in any of the {} images matching {:?}",
                pattern.columns,
                pattern.rows,
                paths.len(),
                args.images
            ),
            CalibrationTarget::Charuco(_) => bail!(
                "no usable view of the {target} was found in any of the {} images matching {:?}",
                paths.len(),
                args.images
            ),
        }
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
    let views: Vec<BoardView> = found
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
    let result =
        calibrate_camera_from_views(&views, size.0, size.1, &options).with_context(|| {
            format!(
                "calibrating from {} {} images",
                views.len(),
                match target {
                    CalibrationTarget::Chessboard { .. } => "chessboard",
                    CalibrationTarget::Charuco(_) => "ChArUco board",
                }
            )
        })?;
    let used = views.len() - result.outlier_views.len() * usize::from(!args.keep_outliers);
    let outlier_paths: Vec<&Path> = result
        .outlier_views
        .iter()
        .map(|&i| found[i].path.as_path())
        .collect();
    let image_points: Vec<Vec<nalgebra::Point2<f64>>> =
        views.iter().map(|v| v.image_points.clone()).collect();
    let quality = calibration::quality::assess(&result, &image_points);
    let coverage_text = format!(
        "where the corners fell ({}×{} cells, . = none, digits on a log scale):\n{}",
        quality.coverage.columns,
        quality.coverage.rows,
        quality.coverage.to_text()
    );
    if let Err(refusal) = quality.refusal() {
        if !args.accept_poor_coverage {
            eprint!("{coverage_text}");
            bail!(
                "{refusal}\nnothing was written to {}; --accept-poor-coverage writes it anyway",
                args.out.display()
            );
        }
        eprintln!("warning (written anyway, --accept-poor-coverage): {refusal}");
    }

    let focus = match args.focus {
        Some(focus) => Some(focus),
        None => focus_of_scans(found.iter().map(|o| o.path.as_path()))?,
    };
    let now = rfc3339(SystemTime::now());
    let camera = CameraCalibration {
        model: result.model,
        rms_px: Some(result.rms_px),
        focus,
    };
    let mut file = open_or_new(&args.out, &now, camera)?;
    let had_dependents = file.turntable.is_some() || file.lights.is_some();
    file.camera = camera;
    file.record(
        "camera",
        &now,
        format!("{target}, {used} of {} images", paths.len()),
        format!(
            "rms {:.3} px, corners in {:.0} % of the image, reaching {:.0} % of its half-diagonal",
            result.rms_px,
            100.0 * quality.coverage.covered_fraction(),
            100.0 * quality.radial_reach
        ),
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
                    (Ok(view), Some(i)) => serde_json::json!({
                        "file": o.path,
                        "found": true,
                        "corners": view.image_points.len(),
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
            "quality": serde_json::to_value(&quality).context("encoding the quality report")?,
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
            let corners = match (&target, &o.corners) {
                (CalibrationTarget::Charuco(_), Ok(view)) => {
                    format!(" ({} corners)", view.image_points.len())
                }
                _ => String::new(),
            };
            eprintln!(
                "{}: {:.3} px{corners}{mark}",
                o.path.display(),
                result.per_view_rms_px[i]
            );
        }
        eprint!("{coverage_text}");
        let empty = quality.coverage.empty_outer_corners();
        if !empty.is_empty() {
            eprintln!(
                "no corners in the image's {} corner region(s): views there would pin the \
                 distortion down further",
                empty.join(", ")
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

/// Captures a calibration target into a new scan folder: on the simulated rig (`target` names
/// what it shows) or on the real one (the operator has put the target in place).
async fn capture_target(
    capture: &CaptureArgs,
    object: &str,
    target: &str,
    angles_deg: Vec<f64>,
    lights: Option<u16>,
    calibration: Option<PathBuf>,
) -> Result<PathBuf> {
    let rig = if capture.sim {
        RigRequest::Simulated(SimulatedRigRequest {
            resolution: capture.resolution,
            target: Some(target.to_string()),
            fast: true,
            ..SimulatedRigRequest::default()
        })
    } else {
        RigRequest::Hardware(HardwareRequest {
            port: capture.port.clone(),
            camera: capture.camera.clone(),
            grbl_port: capture.grbl_port.clone(),
            calibration,
        })
    };
    let mut request = ScanRequest::new(object, rig);
    request.store = Some(capture.store.clone());
    request.plan.angles_deg = Some(angles_deg);
    request.plan.lights = lights;
    request.plan.no_reference_led = true;
    request.calibration_capture = true;
    let summary = run_scan(request).await?;
    if !summary.complete {
        bail!(
            "the capture was interrupted; finish it with `rig scan --resume {}` and solve from it",
            summary.dir.display()
        );
    }
    eprintln!("captured {}", summary.dir.display());
    Ok(summary.dir)
}

/// The simulated rig's scene configuration for a capture at `resolution`.
fn sim_scene(resolution: (u32, u32), leds: u16) -> Result<sim::synthetic::SyntheticScanConfig> {
    let settings = SimulationSettings {
        mesh: "demo".into(),
        material: "diffuse".into(),
        fast: true,
        camera_fps: None,
        leds,
        target: None,
        ambient: None,
        led_drift: None,
    };
    Ok(scan::simulated_rig_config(&settings, resolution)?.scene)
}

/// The camera model to solve with: from `path` when it exists, else (simulated captures only)
/// the simulator's exact camera recorded in the capture, with a note.
fn camera_for(path: &Path, capture_dir: Option<&Path>) -> Result<(CameraCalibration, String)> {
    if path.exists() {
        let file = CalibrationFile::load(path)?;
        return Ok((file.camera, format!("camera of {}", path.display())));
    }
    let Some(dir) = capture_dir else {
        bail!(
            "{} does not exist: calibrate the camera first (rig calibrate intrinsics --out {})",
            path.display(),
            path.display()
        );
    };
    let manifest = crate::store::read_manifest(dir)?;
    if manifest.simulation.is_none() {
        bail!(
            "{} does not exist: calibrate the camera first (rig calibrate intrinsics)",
            path.display()
        );
    }
    let truth = CalibrationFile::load(&dir.join(reconstruction::scan::CALIBRATION))?;
    eprintln!(
        "note: {} does not exist; using the simulator's exact camera (run rig calibrate intrinsics for a measured one)",
        path.display()
    );
    Ok((truth.camera, "the simulator's exact camera".into()))
}

/// The simulator's ground truth of a simulated capture, if `dir` is one.
fn simulated_truth(dir: &Path) -> Option<CalibrationFile> {
    let manifest = crate::store::read_manifest(dir).ok()?;
    manifest.simulation.as_ref()?;
    CalibrationFile::load(&dir.join(reconstruction::scan::CALIBRATION)).ok()
}

/// Updates (or creates) `out` with one section and its history record.
fn save_section(
    out: &Path,
    camera: CameraCalibration,
    section: &str,
    method: String,
    quality: String,
    update: impl FnOnce(&mut CalibrationFile),
) -> Result<()> {
    let now = rfc3339(SystemTime::now());
    let mut file = open_or_new(out, &now, camera)?;
    update(&mut file);
    file.record(section, &now, method, quality);
    file.save(out)?;
    Ok(())
}

async fn turntable(args: TurntableArgs) -> Result<()> {
    let (pattern, square) = match (args.pattern, args.square) {
        (Some(p), Some(s)) => (p, s),
        (p, s) if args.capture.sim => {
            let board = sim::targets::ChessboardTarget::for_rig(
                &sim_scene(args.capture.resolution, BOARD_CAPTURE_LEDS)?.rig_geometry(),
            );
            (
                p.unwrap_or(ChessboardPattern::new(board.columns, board.rows)?),
                s.unwrap_or(board.square_mm),
            )
        }
        _ => bail!("say which board: --pattern COLUMNSxROWS and --square MM"),
    };
    if !(square.is_finite() && square > 0.0) {
        bail!("--square {square} is not a square size in millimetres");
    }
    let camera_path = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let (capture_dir, images, angles_deg): (Option<PathBuf>, Vec<(String, GrayImage)>, Vec<f64>) =
        if let Some(glob) = &args.images {
            let paths = expand_glob(glob)?;
            let angles = args.angles.clone().unwrap_or_default();
            if angles.len() != paths.len() {
                bail!(
                    "{} images match {glob:?} but --angles lists {}: one angle per image, in name order",
                    paths.len(),
                    angles.len()
                );
            }
            let images = paths
                .iter()
                .map(|p| Ok((p.display().to_string(), load_gray(p)?)))
                .collect::<Result<_>>()?;
            (None, images, angles)
        } else {
            let dir = match (&args.scan, args.capture.captures()) {
                (Some(dir), _) => dir.clone(),
                (None, true) => {
                    let angles = args
                        .angles
                        .clone()
                        .unwrap_or_else(|| (-6..=6).map(|i| f64::from(i) * 10.0).collect());
                    let calibration = camera_path.exists().then(|| camera_path.clone());
                    capture_target(
                        &args.capture,
                        "calibration-turntable",
                        "board",
                        angles,
                        Some(BOARD_CAPTURE_LEDS),
                        calibration,
                    )
                    .await?
                }
                (None, false) => bail!(
                    "say where the board images come from: --sim or --port/--camera (capture), --scan DIR, or --images GLOB --angles LIST"
                ),
            };
            let folder = ScanFolder::open(&dir)?;
            let angles = folder.manifest().view_angles_deg.clone();
            let images = (0..angles.len())
                .map(|view| {
                    Ok((
                        format!("{} view {view}", dir.display()),
                        mean_view_image(&folder, view)?,
                    ))
                })
                .collect::<Result<_>>()?;
            (Some(dir), images, angles)
        };
    let (camera, camera_source) = camera_for(&camera_path, capture_dir.as_deref())?;

    let detections: Vec<_> = images
        .par_iter()
        .map(|(_, image)| detect_chessboard(image, pattern))
        .collect();
    let mut views = Vec::new();
    let mut angles_rad = Vec::new();
    let mut used_names = Vec::new();
    for ((name, _), (detection, angle)) in
        images.iter().zip(detections.into_iter().zip(&angles_deg))
    {
        match detection {
            Ok(d) => {
                views.push(d.corners);
                angles_rad.push(angle.to_radians());
                used_names.push(name.clone());
            }
            Err(e) => eprintln!("skipped {name} ({angle}°): {e}"),
        }
    }
    let board = pattern.board_points(square);
    let fit =
        calibration::turntable::calibrate_turntable(&camera.model, &board, &views, &angles_rad)
            .with_context(|| {
                format!("fitting the turntable axis to {} board views", views.len())
            })?;
    let axis = fit.axis;
    let truth = capture_dir.as_deref().and_then(simulated_truth);
    let truth_errors = truth.as_ref().and_then(|t| t.turntable).map(|t| {
        let angle = axis.axis.angle(&t.axis).to_degrees();
        let offset = axis.origin - t.origin;
        let distance = (offset - t.axis * t.axis.dot(&offset)).norm();
        (angle, distance)
    });
    save_section(
        &args.out,
        camera,
        "turntable",
        format!(
            "chessboard {pattern} {square} mm on the turntable, {} of {} views, {camera_source}",
            views.len(),
            images.len()
        ),
        format!(
            "rms {:.3} px, angle residual rms {:.4}°",
            fit.rms_px,
            axis.rms_deg.unwrap_or(f64::NAN)
        ),
        |file| file.turntable = Some(axis),
    )?;
    if args.json {
        let mut summary = serde_json::json!({
            "axis": [axis.axis.x, axis.axis.y, axis.axis.z],
            "origin_mm": [axis.origin.x, axis.origin.y, axis.origin.z],
            "zero_direction": [axis.zero_direction.x, axis.zero_direction.y, axis.zero_direction.z],
            "rms_px": fit.rms_px,
            "angle_rms_deg": axis.rms_deg,
            "per_view_angle_residual_deg": fit.per_view_angle_residual_deg,
            "views_used": views.len(),
            "views_total": images.len(),
            "capture": capture_dir,
            "out": args.out,
        });
        if let Some((angle, distance)) = truth_errors {
            summary["truth_axis_error_deg"] = angle.into();
            summary["truth_axis_offset_mm"] = distance.into();
        }
        println!("{summary}");
    } else {
        println!(
            "turntable axis ({:.5}, {:.5}, {:.5}) through ({:.2}, {:.2}, {:.2}) mm (camera frame); \
             rms {:.3} px, angle residuals rms {:.4}° over {} of {} views; wrote {}",
            axis.axis.x,
            axis.axis.y,
            axis.axis.z,
            axis.origin.x,
            axis.origin.y,
            axis.origin.z,
            fit.rms_px,
            axis.rms_deg.unwrap_or(f64::NAN),
            views.len(),
            images.len(),
            args.out.display()
        );
        if let Some((angle, distance)) = truth_errors {
            println!(
                "against the simulator's ground truth: axis direction off by {angle:.4}°, axis {distance:.3} mm away"
            );
        }
    }
    Ok(())
}

/// Every light frame of one view as light: through `corrector` (the camera's inverse response
/// and flat-field, where calibrated), dark-subtracted, 0–1 of full scale.
fn view_light_images(
    folder: &ScanFolder,
    view: usize,
    corrector: &calibration::radiometry::FrameCorrector,
) -> Result<Vec<GrayImage>> {
    let manifest = folder.manifest();
    let dark = match manifest.dark_frames {
        true => Some(folder.read_frame(view, FrameKind::Dark)?),
        false => None,
    };
    manifest
        .lights
        .iter()
        .map(|&led| {
            let frame = folder.read_frame(view, FrameKind::Light(led))?;
            let pixels = corrector.frame_light(&frame, dark.as_deref(), 1);
            Ok(GrayImage::new(manifest.width, manifest.height, pixels))
        })
        .collect()
}

/// The radius of the sphere a simulated capture shows (from its recorded settings), if `dir`
/// is a simulated sphere capture.
fn simulated_sphere_radius(dir: &Path) -> Option<f64> {
    let manifest = crate::store::read_manifest(dir).ok()?;
    let simulation = manifest.simulation?;
    let rig = sim_scene((manifest.width, manifest.height), simulation.leds)
        .ok()?
        .rig_geometry();
    match scan::sim_target(simulation.target.as_deref()?, &rig).ok()? {
        sim::targets::CalibrationTarget::ChromeSphereOnTurntable { radius_mm, .. }
        | sim::targets::CalibrationTarget::MatteSphere { radius_mm, .. } => Some(radius_mm),
        sim::targets::CalibrationTarget::BoardOnTurntable { .. } => None,
    }
}

/// The view's dark frame (LEDs off) as a silhouette image, when ambient light shows the sphere
/// in it: a chrome sphere mirrors a lit surround there, while its LED frames minus the dark
/// frame show little but highlights. `None` (use the mean of the light frames) otherwise.
fn ambient_silhouette(
    folder: &ScanFolder,
    view: usize,
    model: &calibration::CameraModel,
    radius_mm: f64,
) -> Result<Option<GrayImage>> {
    let manifest = folder.manifest();
    if !manifest.dark_frames {
        return Ok(None);
    }
    let frame = folder.read_frame(view, FrameKind::Dark)?;
    let image = GrayImage::from_u16(manifest.width, manifest.height, &frame);
    Ok(calibration::lights::locate_sphere(&image, model, radius_mm)
        .is_ok()
        .then_some(image))
}

async fn lights(args: LightsArgs) -> Result<()> {
    let calibration_path = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let (chrome_dir, matte_dir) = match (&args.chrome, args.capture.captures()) {
        (Some(chrome), _) => (chrome.clone(), args.matte.clone()),
        (None, true) => {
            let existing = calibration_path.exists().then(|| calibration_path.clone());
            let chrome = capture_target(
                &args.capture,
                "calibration-chrome",
                "chrome-sphere",
                args.angles.clone(),
                args.lights,
                existing.clone(),
            )
            .await?;
            if !args.capture.sim {
                eprintln!(
                    "replace the chrome sphere by the matte sphere on the axis, then press Enter"
                );
                let mut line = String::new();
                std::io::stdin().read_line(&mut line)?;
            }
            let matte = capture_target(
                &args.capture,
                "calibration-matte",
                "matte-sphere",
                vec![0.0],
                args.lights,
                existing,
            )
            .await?;
            (chrome, Some(matte))
        }
        (None, false) => bail!(
            "say where the sphere images come from: --sim or --port/--camera (capture), or --chrome DIR [--matte DIR]"
        ),
    };
    let chrome_radius = args
        .chrome_radius
        .or_else(|| simulated_sphere_radius(&chrome_dir))
        .context("say the chrome sphere's radius: --chrome-radius MM")?;
    let matte_radius = args
        .matte_radius
        .or_else(|| matte_dir.as_deref().and_then(simulated_sphere_radius));
    // The camera and the nominal centre (the turntable's origin) come from the calibration.
    let (camera, camera_source, centre, radiometry) = if calibration_path.exists() {
        let file = CalibrationFile::load(&calibration_path)?;
        let turntable = *file.require_turntable(&calibration_path)?;
        (
            file.camera,
            format!("{}", calibration_path.display()),
            turntable.origin,
            file.radiometry,
        )
    } else {
        let truth = simulated_truth(&chrome_dir).with_context(|| {
            format!(
                "{} does not exist: calibrate the camera and the turntable first",
                calibration_path.display()
            )
        })?;
        eprintln!(
            "note: {} does not exist; using the simulator's exact camera and turntable",
            calibration_path.display()
        );
        let turntable = truth
            .turntable
            .context("the capture's calibration has no turntable")?;
        (
            truth.camera,
            "the simulator's exact camera and turntable".into(),
            turntable.origin,
            truth.radiometry,
        )
    };

    let chrome_folder = ScanFolder::open(&chrome_dir)?;
    // The intensities are ratios of light: read the spheres through the camera's response and
    // flat-field where they are calibrated, as the priors read the scans.
    let corrector = calibration::radiometry::FrameCorrector::new(
        radiometry.as_ref(),
        chrome_folder.manifest().width,
        chrome_folder.manifest().height,
    )
    .with_context(|| format!("{camera_source} against {}", chrome_dir.display()))?;
    let positions = chrome_folder.manifest().view_angles_deg.len();
    let bar = progress(
        positions + usize::from(matte_dir.is_some()),
        "reading captures",
    );
    let chrome = (0..positions)
        .map(|view| {
            let images = view_light_images(&chrome_folder, view, &corrector)?;
            bar.inc(1);
            Ok(calibration::lights::ChromePosition {
                silhouette: ambient_silhouette(&chrome_folder, view, &camera.model, chrome_radius)?,
                light_images: images,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let matte = match &matte_dir {
        Some(dir) => {
            let radius_mm =
                matte_radius.context("say the matte sphere's radius: --matte-radius MM")?;
            let folder = ScanFolder::open(dir)?;
            let images = view_light_images(&folder, 0, &corrector)?;
            bar.inc(1);
            Some(calibration::lights::MatteCapture {
                silhouette: ambient_silhouette(&folder, 0, &camera.model, radius_mm)?,
                light_images: images,
                radius_mm,
            })
        }
        None => None,
    };
    bar.finish_and_clear();
    let kind = match args.kind {
        LightModelArg::Distant => calibration::file::LightKind::Distant,
        LightModelArg::Near => calibration::file::LightKind::Near,
    };
    let input = calibration::lights::LightCaptureSet {
        kind,
        chrome,
        chrome_radius_mm: chrome_radius,
        matte,
        object_centre_mm: centre,
        profile_exponent: args.profile_exponent,
        saturation_level: 1.0,
    };
    let report = calibration::lights::calibrate_lights(&input, &camera.model)
        .with_context(|| format!("calibrating the lights from {}", chrome_dir.display()))?;
    let leds = chrome_folder.manifest().lights.clone();
    let lights = report.calibration.clone();
    let triangulation: Vec<f64> = report
        .per_light
        .iter()
        .filter_map(|r| r.triangulation_rms_mm)
        .collect();
    let worst_triangulation = triangulation.iter().copied().fold(0.0, f64::max);

    // Against the simulator's ground truth, when the capture is simulated.
    let truth = simulated_truth(&chrome_dir).and_then(|t| t.lights);
    let truth_errors = truth.as_ref().map(|t| {
        let mut direction_deg: Vec<f64> = Vec::new();
        let mut position_mm: Vec<f64> = Vec::new();
        let mut intensity: Vec<f64> = Vec::new();
        let mean_truth: f64 = leds
            .iter()
            .map(|&l| t.lights[l as usize].intensity)
            .sum::<f64>()
            / leds.len() as f64;
        for (i, &led) in leds.iter().enumerate() {
            let (got, want) = (&lights.lights[i], &t.lights[led as usize]);
            direction_deg.push(got.direction.angle(&want.direction).to_degrees());
            if let (Some(a), Some(b)) = (got.position_mm, want.position_mm) {
                position_mm.push((a - b).norm());
            }
            intensity.push(
                (got.intensity - want.intensity / mean_truth).abs() / (want.intensity / mean_truth),
            );
        }
        (
            median_of(&mut direction_deg),
            median_of(&mut position_mm),
            max_of(&position_mm),
            median_of(&mut intensity),
        )
    });
    save_section(
        &args.out,
        camera,
        "lights",
        format!(
            "chrome sphere r {chrome_radius} mm at {positions} positions{}, {}",
            match matte_radius.filter(|_| matte_dir.is_some()) {
                Some(r) => format!(", matte sphere r {r} mm"),
                None => String::new(),
            },
            camera_source
        ),
        match kind {
            calibration::file::LightKind::Near => {
                format!("worst triangulation rms {worst_triangulation:.3} mm")
            }
            calibration::file::LightKind::Distant => format!(
                "median direction spread {:.3}°",
                lights.direction_error_deg.unwrap_or(f64::NAN)
            ),
        },
        |file| file.lights = Some(lights.clone()),
    )?;
    if args.json {
        let mut summary = serde_json::json!({
            "kind": format!("{:?}", kind).to_lowercase(),
            "lights": lights.lights.len(),
            "positions": positions,
            "worst_triangulation_rms_mm": worst_triangulation,
            "intensities_measured": report.intensities_measured,
            "chrome": chrome_dir,
            "matte": matte_dir,
            "out": args.out,
        });
        if let Some((direction, position, worst_position, intensity)) = truth_errors {
            summary["truth_median_direction_error_deg"] = direction.into();
            summary["truth_median_position_error_mm"] = position.into();
            summary["truth_max_position_error_mm"] = worst_position.into();
            summary["truth_median_intensity_error"] = intensity.into();
        }
        println!("{summary}");
    } else {
        println!(
            "{} {:?} lights from {positions} chrome-sphere positions{}; worst triangulation rms {worst_triangulation:.3} mm; wrote {}",
            lights.lights.len(),
            kind,
            if report.intensities_measured {
                " and the matte sphere"
            } else {
                " (intensities not measured: all 1)"
            },
            args.out.display()
        );
        if let Some((direction, position, worst_position, intensity)) = truth_errors {
            println!(
                "against the simulator's ground truth: direction median {direction:.3}°, position median {position:.2} mm (worst {worst_position:.2} mm), intensity median {:.2} %",
                intensity * 100.0
            );
        }
    }
    Ok(())
}

fn median_of(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn max_of(values: &[f64]) -> f64 {
    values.iter().copied().fold(f64::NAN, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{HardwareSettings, ScanManifest};

    /// A scan folder whose `scan.toml` records a camera at `focus`.
    fn scan_at(root: &Path, name: &str, focus: Option<i64>) -> PathBuf {
        let dir = root.join(name);
        std::fs::create_dir_all(dir.join("views/v000")).unwrap();
        let plan = rig::sequencer::ScanPlan {
            views: vec![0.0],
            lights: vec![0],
            level: 100,
            exposure: rig::sequencer::ExposurePlan::Fixed(1000),
            dark_frames: false,
            settle: std::time::Duration::ZERO,
            discard_frames: 0,
            retries: 0,
            hardware_trigger: false,
            hdr_brackets: Vec::new(),
            reference_led: None,
        };
        let mut manifest = ScanManifest::for_plan(name, &plan, (4, 3), SystemTime::now());
        manifest.hardware = Some(HardwareSettings {
            port: "/dev/ttyACM0".into(),
            camera: "/dev/video0".into(),
            grbl_port: None,
            camera_identity: Some(rig::camera::CameraIdentity {
                backend: "v4l2".into(),
                vendor: "Test".into(),
                model: "Focus".into(),
                serial: "usb-1".into(),
                focus,
            }),
            led_count: None,
            controller_identity: None,
        });
        let text = toml::to_string_pretty(&manifest).unwrap();
        std::fs::write(dir.join(reconstruction::scan::MANIFEST), text).unwrap();
        dir
    }

    #[test]
    fn intrinsics_take_the_focus_their_board_scans_recorded_and_refuse_a_mix() {
        let root =
            std::env::temp_dir().join(format!("rig-intrinsics-focus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let a = scan_at(&root, "a", Some(120));
        let b = scan_at(&root, "b", Some(95));
        let unfocused = scan_at(&root, "c", None);
        let image = |scan: &Path, n: usize| scan.join(format!("views/v000/l{n:03}.png"));
        let loose = root.join("board-01.png");

        let found = focus_of_scans(
            [image(&a, 0), image(&a, 1), loose.clone()]
                .iter()
                .map(|p| p.as_path()),
        );
        assert_eq!(found.unwrap(), Some(120));
        let none = focus_of_scans([image(&unfocused, 0), loose].iter().map(|p| p.as_path()));
        assert_eq!(none.unwrap(), None);
        let mixed = focus_of_scans([image(&a, 0), image(&b, 0)].iter().map(|p| p.as_path()));
        let message = format!("{:#}", mixed.unwrap_err());
        assert!(
            message.contains("at focus 95") && message.contains("at focus 120"),
            "{message}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
