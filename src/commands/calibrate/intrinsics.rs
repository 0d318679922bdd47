//! `rig calibrate intrinsics`: the camera's intrinsics from images of a chessboard or a
//! ChArUco board, in steps: detect the board in every image (in parallel), check they share
//! one camera mode, solve, refuse poor corner coverage, record the camera section, report.

use super::{BoardKindArg, IntrinsicsArgs, expand_glob, load_gray, open_or_new, progress};
use crate::store::rfc3339;
use anyhow::{Context, Result, bail};
use calibration::aruco::DictionaryName;
use calibration::charuco::CharucoBoard;
use calibration::file::CameraCalibration;
use calibration::intrinsics::{
    BoardView, IntrinsicsCalibration, IntrinsicsOptions, calibrate_camera_from_views,
};
use calibration::quality::QualityReport;
use calibration::target::CalibrationTarget;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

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
pub(super) fn focus_of_scans<'a>(images: impl Iterator<Item = &'a Path>) -> Result<Option<i64>> {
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

/// Runs `rig calibrate intrinsics`.
pub(super) fn intrinsics(args: IntrinsicsArgs) -> Result<()> {
    let target = intrinsics_target(&args)?;
    let paths = expand_glob(&args.images)?;
    let outcomes = detect_boards(&target, &paths);
    let found: Vec<&ImageOutcome> = outcomes.iter().filter(|o| o.corners.is_ok()).collect();
    let size = one_camera_mode(&found, &target, paths.len(), &args.images)?;
    let views: Vec<BoardView> = found
        .iter()
        .map(|o| o.corners.clone().expect("filtered to found boards"))
        .collect();
    let result = solve(&args, &target, &views, size)?;
    let image_points: Vec<Vec<nalgebra::Point2<f64>>> =
        views.iter().map(|v| v.image_points.clone()).collect();
    let solved = Solved {
        used: views.len() - result.outlier_views.len() * usize::from(!args.keep_outliers),
        quality: calibration::quality::assess(&result, &image_points),
        target,
        outcomes: &outcomes,
        found,
        size,
        result,
    };
    solved.check_coverage(&args)?;
    let had_dependents = solved.record(&args, paths.len())?;
    if args.json {
        solved.print_json(&args, paths.len())?;
    } else {
        solved.print_text(&args);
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

/// Detects `target` in every image of `paths`, in parallel, with a progress bar; an image
/// that cannot be read is an outcome too (skipped, with its reason).
fn detect_boards(target: &CalibrationTarget, paths: &[PathBuf]) -> Vec<ImageOutcome> {
    let what = match target {
        CalibrationTarget::Chessboard { .. } => "chessboards",
        CalibrationTarget::Charuco(_) => "ChArUco boards",
    };
    let bar = progress(paths.len(), &format!("detecting {what}"));
    let outcomes = paths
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
    outcomes
}

/// The one image size every found board was seen at: none found, or two sizes (two camera
/// modes), is an error naming the images.
fn one_camera_mode(
    found: &[&ImageOutcome],
    target: &CalibrationTarget,
    total: usize,
    pattern: &str,
) -> Result<(u32, u32)> {
    let Some(first) = found.first() else {
        match target {
            CalibrationTarget::Chessboard { pattern: board, .. } => bail!(
                "no {}×{} chessboard was found in any of the {total} images matching {pattern:?}",
                board.columns,
                board.rows,
            ),
            CalibrationTarget::Charuco(_) => bail!(
                "no usable view of the {target} was found in any of the {total} images matching {pattern:?}"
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
    Ok(size)
}

/// Solves the intrinsics from `views` with the options the flags choose.
fn solve(
    args: &IntrinsicsArgs,
    target: &CalibrationTarget,
    views: &[BoardView],
    (width, height): (u32, u32),
) -> Result<IntrinsicsCalibration> {
    let options = IntrinsicsOptions {
        estimate_skew: args.skew,
        estimate_tangential: !args.no_tangential,
        estimate_k3: !args.no_k3,
        exclude_outliers: !args.keep_outliers,
        ..IntrinsicsOptions::default()
    };
    calibrate_camera_from_views(views, width, height, &options).with_context(|| {
        format!(
            "calibrating from {} {} images",
            views.len(),
            match target {
                CalibrationTarget::Chessboard { .. } => "chessboard",
                CalibrationTarget::Charuco(_) => "ChArUco board",
            }
        )
    })
}

/// A solved calibration and what it was solved from.
struct Solved<'a> {
    target: CalibrationTarget,
    outcomes: &'a [ImageOutcome],
    found: Vec<&'a ImageOutcome>,
    size: (u32, u32),
    result: IntrinsicsCalibration,
    quality: QualityReport,
    /// Views the solution used (outliers excluded unless kept).
    used: usize,
}

impl Solved<'_> {
    /// Where the corners fell, as a text map.
    fn coverage_text(&self) -> String {
        let coverage = &self.quality.coverage;
        format!(
            "where the corners fell ({}×{} cells, . = none, digits on a log scale):\n{}",
            coverage.columns,
            coverage.rows,
            coverage.to_text()
        )
    }

    /// Refuses a calibration whose corners cover too little of the image (nothing written),
    /// unless the operator accepts it.
    fn check_coverage(&self, args: &IntrinsicsArgs) -> Result<()> {
        if let Err(refusal) = self.quality.refusal() {
            if !args.accept_poor_coverage {
                eprint!("{}", self.coverage_text());
                bail!(
                    "{refusal}\nnothing was written to {}; --accept-poor-coverage writes it anyway",
                    args.out.display()
                );
            }
            eprintln!("warning (written anyway, --accept-poor-coverage): {refusal}");
        }
        Ok(())
    }

    /// Writes the camera section (with its focus and a history record) into `args.out`.
    /// Returns whether the file already held sections measured with the previous intrinsics.
    fn record(&self, args: &IntrinsicsArgs, total: usize) -> Result<bool> {
        let focus = match args.focus {
            Some(focus) => Some(focus),
            None => focus_of_scans(self.found.iter().map(|o| o.path.as_path()))?,
        };
        let now = rfc3339(SystemTime::now());
        let camera = CameraCalibration {
            model: self.result.model,
            rms_px: Some(self.result.rms_px),
            focus,
        };
        let mut file = open_or_new(&args.out, &now, camera)?;
        let had_dependents = file.turntable.is_some() || file.lights.is_some();
        file.camera = camera;
        file.record(
            "camera",
            &now,
            format!("{}, {} of {total} images", self.target, self.used),
            format!(
                "rms {:.3} px, corners in {:.0} % of the image, reaching {:.0} % of its half-diagonal",
                self.result.rms_px,
                100.0 * self.quality.coverage.covered_fraction(),
                100.0 * self.quality.radial_reach
            ),
        );
        file.save(&args.out)?;
        Ok(had_dependents)
    }

    /// `--json`: the model, the figures and every image's outcome, one document.
    fn print_json(&self, args: &IntrinsicsArgs, total: usize) -> Result<()> {
        let Self {
            outcomes,
            found,
            size,
            result,
            quality,
            used,
            ..
        } = self;
        let (k, d) = (&result.model.intrinsics, &result.model.distortion);
        let outlier_paths: Vec<&Path> = result
            .outlier_views
            .iter()
            .map(|&i| found[i].path.as_path())
            .collect();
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
            "images_total": total,
            "width": size.0, "height": size.1,
            "outliers": outlier_paths,
            "quality": serde_json::to_value(quality).context("encoding the quality report")?,
            "images": images,
            "out": args.out,
        });
        println!("{summary}");
        Ok(())
    }

    /// The operator's report: skipped images, every view's residual, the coverage map, the
    /// model.
    fn print_text(&self, args: &IntrinsicsArgs) {
        let Self {
            target,
            outcomes,
            found,
            size,
            result,
            quality,
            used,
        } = self;
        let (k, d) = (&result.model.intrinsics, &result.model.distortion);
        let coverage_text = self.coverage_text();
        for o in outcomes.iter() {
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
