//! `rig calibrate lights`: every LED's direction (distant lights) or position (near lights)
//! from a chrome sphere at several turntable positions, and their intensities from a matte
//! sphere, in steps: capture or find the sphere scans, take the camera and the nominal centre
//! from the calibration, read the captures through the camera's radiometry, solve, compare
//! with the simulator's truth where the capture is simulated, record the section, report.

use super::{
    LightModelArg, LightsArgs, capture_target, progress, save_section, sim_scene, simulated_truth,
    view_light_images,
};
use crate::store::{FrameKind, ScanFolder};
use anyhow::{Context, Result, bail};
use calibration::GrayImage;
use calibration::file::{CalibrationFile, CameraCalibration, LightCalibration, LightKind};
use calibration::lights::{ChromePosition, LightCalibrationReport, MatteCapture};
use calibration::radiometry::RadiometricCalibration;
use calibration::stats::upper_median;
use nalgebra::Point3;
use std::path::{Path, PathBuf};

/// Runs `rig calibrate lights`.
pub(super) async fn lights(args: LightsArgs) -> Result<()> {
    let calibration_path = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let (chrome_dir, matte_dir) = sphere_scans(&args, &calibration_path).await?;
    let chrome_radius = args
        .chrome_radius
        .or_else(|| simulated_sphere_radius(&chrome_dir))
        .context("say the chrome sphere's radius: --chrome-radius MM")?;
    let matte_radius = args
        .matte_radius
        .or_else(|| matte_dir.as_deref().and_then(simulated_sphere_radius));
    let rig = rig_calibration(&calibration_path, &chrome_dir)?;
    let chrome_folder = ScanFolder::open(&chrome_dir)?;
    let (chrome, matte) = read_captures(
        &rig,
        &chrome_dir,
        &chrome_folder,
        matte_dir.as_deref(),
        chrome_radius,
        matte_radius,
    )?;
    let positions = chrome.len();
    let kind = match args.kind {
        LightModelArg::Distant => calibration::file::LightKind::Distant,
        LightModelArg::Near => calibration::file::LightKind::Near,
    };
    let input = calibration::lights::LightCaptureSet {
        kind,
        chrome,
        chrome_radius_mm: chrome_radius,
        matte,
        object_centre_mm: rig.centre,
        profile_exponent: args.profile_exponent,
        saturation_level: 1.0,
    };
    let report = calibration::lights::calibrate_lights(&input, &rig.camera.model)
        .with_context(|| format!("calibrating the lights from {}", chrome_dir.display()))?;
    let leds = chrome_folder.manifest().lights.clone();
    let lights = report.calibration.clone();
    let triangulation: Vec<f64> = report
        .per_light
        .iter()
        .filter_map(|r| r.triangulation_rms_mm)
        .collect();
    let worst_triangulation = triangulation.iter().copied().fold(0.0, f64::max);

    let truth_errors = truth_errors(&chrome_dir, &leds, &lights);
    save_section(
        &args.out,
        rig.camera,
        "lights",
        format!(
            "chrome sphere r {chrome_radius} mm at {positions} positions{}, {}",
            match matte_radius.filter(|_| matte_dir.is_some()) {
                Some(r) => format!(", matte sphere r {r} mm"),
                None => String::new(),
            },
            rig.source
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
    let figures = Figures {
        kind,
        lights: &lights,
        report: &report,
        positions,
        worst_triangulation,
        truth_errors,
    };
    figures.print(&args, &chrome_dir, matte_dir.as_deref());
    Ok(())
}

/// The chrome and (optional) matte sphere scans: the folders the flags name, or captured now
/// (on a real rig the operator swaps the spheres between the two captures).
async fn sphere_scans(
    args: &LightsArgs,
    calibration_path: &Path,
) -> Result<(PathBuf, Option<PathBuf>)> {
    Ok(match (&args.chrome, args.capture.captures()) {
        (Some(chrome), _) => (chrome.clone(), args.matte.clone()),
        (None, true) => {
            let existing = calibration_path
                .exists()
                .then(|| calibration_path.to_path_buf());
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
    })
}

/// What the light solve takes from the rig's calibration: the camera, the nominal object
/// centre (the turntable's origin) and the radiometry; the simulator's exact ones for a
/// simulated capture when the file does not exist yet.
struct RigCalibration {
    camera: CameraCalibration,
    /// Where they came from, for the history record.
    source: String,
    centre: Point3<f64>,
    radiometry: Option<RadiometricCalibration>,
}

/// The [`RigCalibration`] from `calibration_path`, or from the simulated capture in `chrome_dir`.
fn rig_calibration(calibration_path: &Path, chrome_dir: &Path) -> Result<RigCalibration> {
    let (camera, source, centre, radiometry) = if calibration_path.exists() {
        let file = CalibrationFile::load(calibration_path)?;
        let turntable = *file.require_turntable(calibration_path)?;
        (
            file.camera,
            format!("{}", calibration_path.display()),
            turntable.origin,
            file.radiometry,
        )
    } else {
        let truth = simulated_truth(chrome_dir).with_context(|| {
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

    Ok(RigCalibration {
        camera,
        source,
        centre,
        radiometry,
    })
}

/// Every chrome-sphere position's light frames (and silhouette where ambient light shows it),
/// and the matte sphere's, read through the camera's response and flat field: the intensities
/// are ratios of light, read as the priors read the scans.
fn read_captures(
    rig: &RigCalibration,
    chrome_dir: &Path,
    chrome_folder: &ScanFolder,
    matte_dir: Option<&Path>,
    chrome_radius: f64,
    matte_radius: Option<f64>,
) -> Result<(Vec<ChromePosition>, Option<MatteCapture>)> {
    // The intensities are ratios of light: read the spheres through the camera's response and
    // flat-field where they are calibrated, as the priors read the scans.
    let corrector = calibration::radiometry::FrameCorrector::new(
        rig.radiometry.as_ref(),
        chrome_folder.manifest().width,
        chrome_folder.manifest().height,
    )
    .with_context(|| format!("{} against {}", rig.source, chrome_dir.display()))?;
    let positions = chrome_folder.manifest().view_angles_deg.len();
    let bar = progress(
        positions + usize::from(matte_dir.is_some()),
        "reading captures",
    );
    let chrome = (0..positions)
        .map(|view| {
            let images = view_light_images(chrome_folder, view, &corrector)?;
            bar.inc(1);
            Ok(ChromePosition {
                silhouette: ambient_silhouette(
                    chrome_folder,
                    view,
                    &rig.camera.model,
                    chrome_radius,
                )?,
                light_images: images,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let matte = match matte_dir {
        Some(dir) => {
            let radius_mm =
                matte_radius.context("say the matte sphere's radius: --matte-radius MM")?;
            let folder = ScanFolder::open(dir)?;
            let images = view_light_images(&folder, 0, &corrector)?;
            bar.inc(1);
            Some(MatteCapture {
                silhouette: ambient_silhouette(&folder, 0, &rig.camera.model, radius_mm)?,
                light_images: images,
                radius_mm,
            })
        }
        None => None,
    };
    bar.finish_and_clear();
    Ok((chrome, matte))
}

/// Against the simulator's ground truth, when the capture is simulated: the median direction
/// error (degrees), the median and worst position error (mm) and the median relative
/// intensity error of the LEDs `leds`.
fn truth_errors(
    chrome_dir: &Path,
    leds: &[u16],
    lights: &LightCalibration,
) -> Option<(f64, f64, f64, f64)> {
    let truth = simulated_truth(chrome_dir).and_then(|t| t.lights)?;
    let t = &truth;
    Some({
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
            upper_median(&mut direction_deg),
            upper_median(&mut position_mm),
            max_of(&position_mm),
            upper_median(&mut intensity),
        )
    })
}

/// The solve's figures, for the report.
struct Figures<'a> {
    kind: LightKind,
    lights: &'a LightCalibration,
    report: &'a LightCalibrationReport,
    positions: usize,
    worst_triangulation: f64,
    truth_errors: Option<(f64, f64, f64, f64)>,
}

impl Figures<'_> {
    /// `--json`, or the operator's lines.
    fn print(&self, args: &LightsArgs, chrome_dir: &Path, matte_dir: Option<&Path>) {
        let Self {
            kind,
            lights,
            report,
            positions,
            worst_triangulation,
            truth_errors,
        } = *self;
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
    }
}

/// The radius of the sphere a simulated capture shows (from its recorded settings), if `dir`
/// is a simulated sphere capture.
fn simulated_sphere_radius(dir: &Path) -> Option<f64> {
    let manifest = crate::store::read_manifest(dir).ok()?;
    let simulation = manifest.simulation?;
    let rig = sim_scene((manifest.width, manifest.height), simulation.leds)
        .ok()?
        .rig_geometry();
    match crate::scan::sim_target(simulation.target.as_deref()?, &rig).ok()? {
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

fn max_of(values: &[f64]) -> f64 {
    values.iter().copied().fold(f64::NAN, f64::max)
}
