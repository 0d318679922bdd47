//! `rig calibrate turntable`: the turntable axis from a chessboard standing on the turntable
//! at several angles, in steps: which board, where its images come from (captured now, a scan
//! folder, or loose images with their angles), detect it in every view, fit the axis, record
//! the section, report (against the simulator's truth where the capture is simulated).

use super::{
    BOARD_CAPTURE_LEDS, TurntableArgs, camera_for, capture_target, expand_glob, load_gray,
    mean_view_image, save_section, sim_scene, simulated_truth,
};
use crate::store::ScanFolder;
use anyhow::{Context, Result, bail};
use calibration::GrayImage;
use calibration::chessboard::{ChessboardPattern, detect_chessboard};
use calibration::file::TurntableAxis;
use calibration::turntable::TurntableCalibration;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Runs `rig calibrate turntable`.
pub(super) async fn turntable(args: TurntableArgs) -> Result<()> {
    let (pattern, square) = board_of(&args)?;
    let camera_path = args.calibration.clone().unwrap_or_else(|| args.out.clone());
    let (capture_dir, images, angles_deg) = board_images(&args, &camera_path).await?;
    let (camera, camera_source) = camera_for(&camera_path, capture_dir.as_deref())?;
    let (views, angles_rad) = detect_views(&images, &angles_deg, pattern);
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
    let views_used = views.len();
    report(
        &args,
        &fit,
        truth_errors,
        views_used,
        images.len(),
        capture_dir.as_deref(),
    );
    Ok(())
}

/// The board's inner-corner pattern and square size: from the flags, or (simulated rig) the
/// board the simulator shows.
fn board_of(args: &TurntableArgs) -> Result<(ChessboardPattern, f64)> {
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
    Ok((pattern, square))
}

/// The board images with their turntable angles, degrees, and the capture folder they came
/// from (none for loose images): `--images GLOB --angles LIST`, `--scan DIR`, or captured now.
async fn board_images(
    args: &TurntableArgs,
    camera_path: &Path,
) -> Result<(Option<PathBuf>, Vec<(String, GrayImage)>, Vec<f64>)> {
    Ok(if let Some(glob) = &args.images {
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
                let calibration = camera_path.exists().then(|| camera_path.to_path_buf());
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
    })
}

/// The board's corners in every image where it is found, with that view's angle in radians;
/// an image without it is skipped, saying so.
fn detect_views(
    images: &[(String, GrayImage)],
    angles_deg: &[f64],
    pattern: ChessboardPattern,
) -> (Vec<Vec<nalgebra::Point2<f64>>>, Vec<f64>) {
    let detections: Vec<_> = images
        .par_iter()
        .map(|(_, image)| detect_chessboard(image, pattern))
        .collect();
    let mut views = Vec::new();
    let mut angles_rad = Vec::new();
    for ((name, _), (detection, angle)) in images.iter().zip(detections.into_iter().zip(angles_deg))
    {
        match detection {
            Ok(d) => {
                views.push(d.corners);
                angles_rad.push(angle.to_radians());
            }
            Err(e) => eprintln!("skipped {name} ({angle}°): {e}"),
        }
    }
    (views, angles_rad)
}

/// `--json`, or the operator's lines: the axis, the residuals and the views used.
fn report(
    args: &TurntableArgs,
    fit: &TurntableCalibration,
    truth_errors: Option<(f64, f64)>,
    views_used: usize,
    views_total: usize,
    capture_dir: Option<&Path>,
) {
    let axis: TurntableAxis = fit.axis;
    if args.json {
        let mut summary = serde_json::json!({
            "axis": [axis.axis.x, axis.axis.y, axis.axis.z],
            "origin_mm": [axis.origin.x, axis.origin.y, axis.origin.z],
            "zero_direction": [axis.zero_direction.x, axis.zero_direction.y, axis.zero_direction.z],
            "rms_px": fit.rms_px,
            "angle_rms_deg": axis.rms_deg,
            "per_view_angle_residual_deg": fit.per_view_angle_residual_deg,
            "views_used": views_used,
            "views_total": views_total,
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
            views_used,
            views_total,
            args.out.display()
        );
        if let Some((angle, distance)) = truth_errors {
            println!(
                "against the simulator's ground truth: axis direction off by {angle:.4}°, axis {distance:.3} mm away"
            );
        }
    }
}
