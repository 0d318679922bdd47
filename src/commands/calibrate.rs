//! `rig calibrate intrinsics | turntable | lights | response | flat-field | drift`: the
//! calibration procedures of the `calibration` crate as commands, each writing its section of
//! `calibration.toml` (the radiometric steps: `radiometry`).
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
use calibration::chessboard::ChessboardPattern;
use calibration::file::{CalibrationFile, CameraCalibration, FORMAT_VERSION};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

mod intrinsics;
mod lights;
mod radiometry;
mod turntable;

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
        Step::Intrinsics(args) => intrinsics::intrinsics(args),
        Step::Turntable(args) => turntable::turntable(args).await,
        Step::Lights(args) => lights::lights(args).await,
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

/// Every light frame of one view as light: through `corrector` (the camera's inverse response
/// and flat-field, where calibrated), dark-subtracted, 0–1 of full scale.
pub fn view_light_images(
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
