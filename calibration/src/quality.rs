//! Quality gates for an intrinsics calibration: what a user needs to trust it, or to know what
//! to capture next.
//!
//! [`assess`] takes a finished [`IntrinsicsCalibration`] and the corners it was made from and
//! reports the per-image reprojection errors, a [`CoverageMap`] of where in the image the
//! corners fell, and every reason the set is too poor to constrain the parameters
//! ([`QualityProblem`]): a principal point the fit cannot pin down (its standard deviation,
//! from the fit's covariance, above a pixel), or a lens distortion it cannot (corners that
//! never reach the image's outer region, where the radial polynomial is otherwise an
//! extrapolation). [`QualityReport::refusal`] turns the problems into an error that names
//! them and says what to capture; the command line refuses to write such a calibration unless
//! told to.
//!
//! It does not judge single detections (the detector refuses what it cannot order) nor
//! outlier views (the solver reports and excludes them).

use nalgebra::Point2;
use serde::Serialize;

use crate::intrinsics::IntrinsicsCalibration;

/// Cells of the coverage map across the image: coarse enough that a good set of 10–20
/// views fills every cell, fine enough to name the region still missing.
pub const COVERAGE_COLUMNS: u32 = 8;
/// Cells of the coverage map down the image (the 4:3 aspect of most sensors).
pub const COVERAGE_ROWS: u32 = 6;

/// The principal point is unobservable when its standard deviation from the fit exceeds this,
/// px: the bound against an established tool is 1.5 px, so the estimate's own
/// uncertainty must stay well inside it.
pub const MAX_PRINCIPAL_POINT_STD_PX: f64 = 1.0;

/// Distortion is unobservable unless corners reach this fraction of the distance from the
/// image centre to its corners: beyond the last corner, the fitted radial polynomial
/// (k1 r² + k2 r⁴ + k3 r⁶) is an extrapolation that diverges quickly. OpenCV's 13-view sample
/// sets, whose distortion this crate and OpenCV agree on, reach 73 % and more.
pub const MIN_RADIAL_REACH: f64 = 0.6;

/// Distortion is unobservable unless at least this many of the image's four outer corner
/// regions (the map's corner 2×2 cells) hold corners: reach towards one corner alone does not
/// separate radial from tangential distortion or from the principal point. (OpenCV's right
/// sample set covers two; the empty ones are reported as advice either way.)
pub const MIN_OUTER_CORNERS_COVERED: usize = 2;

/// Where the corners of all views fell: counts per cell of a `columns × rows` grid over the
/// image, row-major from the top-left.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoverageMap {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Cells across.
    pub columns: u32,
    /// Cells down.
    pub rows: u32,
    /// Corners per cell, row-major.
    pub counts: Vec<u32>,
}

impl CoverageMap {
    /// The map of `views` (corner pixels) over a `width × height` image.
    pub fn new(width: u32, height: u32, views: &[Vec<Point2<f64>>]) -> Self {
        let (columns, rows) = (COVERAGE_COLUMNS, COVERAGE_ROWS);
        let mut counts = vec![0u32; (columns * rows) as usize];
        for corner in views.iter().flatten() {
            let column = (corner.x + 0.5) / width as f64 * columns as f64;
            let row = (corner.y + 0.5) / height as f64 * rows as f64;
            if column >= 0.0 && row >= 0.0 && column < columns as f64 && row < rows as f64 {
                counts[row as usize * columns as usize + column as usize] += 1;
            }
        }
        Self {
            width,
            height,
            columns,
            rows,
            counts,
        }
    }

    /// Corners in cell (column, row).
    pub fn count(&self, column: u32, row: u32) -> u32 {
        self.counts[(row * self.columns + column) as usize]
    }

    /// Share of cells holding at least one corner.
    pub fn covered_fraction(&self) -> f64 {
        self.counts.iter().filter(|&&n| n > 0).count() as f64 / self.counts.len() as f64
    }

    /// The image's outer corner regions (2×2 cells each) holding no corner, by name.
    pub fn empty_outer_corners(&self) -> Vec<&'static str> {
        let (last_column, last_row) = (self.columns - 2, self.rows - 2);
        [
            ("top-left", 0, 0),
            ("top-right", last_column, 0),
            ("bottom-left", 0, last_row),
            ("bottom-right", last_column, last_row),
        ]
        .into_iter()
        .filter(|&(_, c, r)| (0..2).all(|dr| (0..2).all(|dc| self.count(c + dc, r + dr) == 0)))
        .map(|(name, _, _)| name)
        .collect()
    }

    /// The map as text, one line per row: `.` for an empty cell, else a digit for the
    /// corners it holds on a log scale (1: 1–2, 2: 3–8, 3: 9–26, …, 9: 6561 and more), so the empty
    /// regions stand out.
    pub fn to_text(&self) -> String {
        let mut text = String::new();
        for row in 0..self.rows {
            for column in 0..self.columns {
                let n = self.count(column, row);
                text.push(if n == 0 {
                    '.'
                } else {
                    let level = 1 + ((n as f64).ln() / 3f64.ln()).floor() as u32;
                    char::from_digit(level.min(9), 10).unwrap_or('9')
                });
            }
            text.push('\n');
        }
        text
    }
}

/// Why a set of views cannot be trusted to constrain the camera.
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "problem", rename_all = "snake_case")]
pub enum QualityProblem {
    /// The fit leaves the principal point uncertain.
    #[error(
        "the principal point is not constrained: its standard deviation is ({std_x_px:.2}, \
         {std_y_px:.2}) px, more than {limit_px} px; add views with the board tilted 30–50° in \
         different directions, not only turned in its plane"
    )]
    PrincipalPointUnobservable {
        /// Standard deviation of cx, px.
        std_x_px: f64,
        /// Standard deviation of cy, px.
        std_y_px: f64,
        /// [`MAX_PRINCIPAL_POINT_STD_PX`].
        limit_px: f64,
    },
    /// The corners do not reach far enough out for the radial distortion.
    #[error(
        "the lens distortion is not constrained: corners reach only {reach:.0} % of the way \
         from the image centre to its corners (at least {needed:.0} % needed); add views with \
         the board near the image's edges and corners"
    )]
    DistortionReachTooShort {
        /// Farthest corner from the image centre, as a percentage of the half-diagonal.
        reach: f64,
        /// [`MIN_RADIAL_REACH`] as a percentage.
        needed: f64,
    },
    /// Too few of the image's outer corners hold corners.
    #[error(
        "the lens distortion is not constrained: no corners in the image's {} region{}; add \
         views with the board there",
        empty.join(", "),
        if empty.len() == 1 { "" } else { "s" }
    )]
    DistortionCornersUncovered {
        /// The empty outer corner regions, e.g. "top-left".
        empty: Vec<&'static str>,
    },
}

/// What [`assess`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QualityReport {
    /// Reprojection RMS over the views used, px.
    pub rms_px: f64,
    /// Reprojection RMS of every input view, px (excluded outliers measured at their best
    /// pose; NaN when none was found).
    pub per_view_rms_px: Vec<f64>,
    /// Input indices of the outlier views.
    pub outlier_views: Vec<usize>,
    /// Where the corners of the views used fell.
    pub coverage: CoverageMap,
    /// Farthest corner from the image centre, as a fraction of the half-diagonal.
    pub radial_reach: f64,
    /// Standard deviations of (cx, cy) from the fit, px.
    pub principal_point_std_px: (f64, f64),
    /// Every reason the set is too poor; empty when it is good.
    pub problems: Vec<QualityProblem>,
}

/// A calibration refused for its quality, with every reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "the board views do not constrain the camera well enough:\n  - {}",
    problems.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n  - ")
)]
pub struct QualityRefusal {
    /// What is wrong, at least one.
    pub problems: Vec<QualityProblem>,
}

impl QualityReport {
    /// `Err` naming every problem, when there is one.
    pub fn refusal(&self) -> Result<(), QualityRefusal> {
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(QualityRefusal {
                problems: self.problems.clone(),
            })
        }
    }
}

/// Judges `calibration`, made from `views` (the same slice that was calibrated, one corner
/// list per view) of a `width × height` image.
pub fn assess(calibration: &IntrinsicsCalibration, views: &[Vec<Point2<f64>>]) -> QualityReport {
    let (width, height) = (calibration.model.width, calibration.model.height);
    let used: Vec<Vec<Point2<f64>>> = views
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            calibration
                .camera_from_board
                .get(*i)
                .is_some_and(Option::is_some)
        })
        .map(|(_, v)| v.clone())
        .collect();
    let coverage = CoverageMap::new(width, height, &used);
    let centre = Point2::new((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let half_diagonal = (width as f64).hypot(height as f64) / 2.0;
    let radial_reach = used
        .iter()
        .flatten()
        .map(|p| (p - centre).norm() / half_diagonal)
        .fold(0.0, f64::max);
    let std = calibration.parameter_std.intrinsics;
    let principal_point_std_px = (std.cx, std.cy);

    let mut problems = Vec::new();
    if !(std.cx <= MAX_PRINCIPAL_POINT_STD_PX && std.cy <= MAX_PRINCIPAL_POINT_STD_PX) {
        problems.push(QualityProblem::PrincipalPointUnobservable {
            std_x_px: std.cx,
            std_y_px: std.cy,
            limit_px: MAX_PRINCIPAL_POINT_STD_PX,
        });
    }
    if radial_reach < MIN_RADIAL_REACH {
        problems.push(QualityProblem::DistortionReachTooShort {
            reach: 100.0 * radial_reach,
            needed: 100.0 * MIN_RADIAL_REACH,
        });
    }
    let empty = coverage.empty_outer_corners();
    if 4 - empty.len() < MIN_OUTER_CORNERS_COVERED {
        problems.push(QualityProblem::DistortionCornersUncovered { empty });
    }
    QualityReport {
        rms_px: calibration.rms_px,
        per_view_rms_px: calibration.per_view_rms_px.clone(),
        outlier_views: calibration.outlier_views.clone(),
        coverage,
        radial_reach,
        principal_point_std_px,
        problems,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intrinsics::test_support::*;
    use crate::intrinsics::{IntrinsicsOptions, calibrate_camera};

    #[test]
    fn the_coverage_map_counts_corners_per_cell_and_names_empty_corners() {
        let views = vec![vec![
            Point2::new(0.0, 0.0),
            Point2::new(5.0, 5.0),
            Point2::new(639.0, 479.0),
            Point2::new(-3.0, 10.0),
        ]];
        let map = CoverageMap::new(640, 480, &views);
        assert_eq!(map.count(0, 0), 2);
        assert_eq!(map.count(7, 5), 1);
        assert_eq!(
            map.counts.iter().sum::<u32>(),
            3,
            "the corner outside is not counted"
        );
        assert_eq!(map.empty_outer_corners(), vec!["top-right", "bottom-left"]);
        let text = map.to_text();
        assert_eq!(text.lines().count(), 6);
        assert!(text.starts_with("1......."), "{text}");
        assert!(text.ends_with(".......1\n"), "{text}");
    }

    #[test]
    fn a_varied_set_passes_every_gate() {
        let (_, views) = synthetic_views(5, 15, 0.1);
        let camera = true_camera();
        let result = calibrate_camera(
            &board(),
            &views,
            camera.width,
            camera.height,
            &IntrinsicsOptions::default(),
        )
        .unwrap();
        let report = assess(&result, &views);
        eprintln!("{}", report.coverage.to_text());
        eprintln!("{report:?}");
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        assert!(report.refusal().is_ok());
        assert_eq!(report.per_view_rms_px.len(), 15);
    }

    #[test]
    fn boards_kept_near_the_centre_leave_the_distortion_unobservable() {
        // The same views drawn in towards the image centre (as a camera of less than half
        // the focal length would see them): the corners never reach the outer image.
        let camera = true_camera();
        let (_, views) = synthetic_views(5, 15, 0.1);
        let centre = Point2::new(camera.width as f64 / 2.0, camera.height as f64 / 2.0);
        let central: Vec<Vec<Point2<f64>>> = views
            .iter()
            .map(|v| v.iter().map(|p| centre + (p - centre) * 0.45).collect())
            .collect();
        assert!(central.len() >= 3, "{} central views", central.len());
        let result = calibrate_camera(
            &board(),
            &central,
            camera.width,
            camera.height,
            &IntrinsicsOptions::default(),
        )
        .unwrap();
        let report = assess(&result, &central);
        let refusal = report.refusal().unwrap_err();
        eprintln!("{refusal}");
        assert!(
            report
                .problems
                .iter()
                .any(|p| matches!(p, QualityProblem::DistortionReachTooShort { .. })),
            "{:?}",
            report.problems
        );
        assert!(
            refusal.to_string().contains("edges and corners"),
            "{refusal}"
        );
    }

    #[test]
    fn nearly_frontal_boards_leave_the_principal_point_unobservable() {
        use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
        // Four views tilted only 6–8°, spread over the image so distortion is reached: the
        // principal point trades off against the poses.
        let camera = true_camera();
        let board = board();
        let centroid = board.iter().map(|p| p.coords).sum::<Vector3<f64>>() / board.len() as f64;
        let mut rng = rng(8);
        let mut views = Vec::new();
        for (k, (x, y)) in [
            (-60.0, -40.0),
            (60.0, -40.0),
            (-60.0, 40.0),
            (60.0, 40.0),
            (0.0, 0.0),
        ]
        .iter()
        .enumerate()
        {
            let angle = k as f64 * 1.3;
            let tilt = (6.0 + k as f64 * 0.5f64).to_radians();
            let rotation = UnitQuaternion::from_scaled_axis(
                Vector3::new(angle.cos(), angle.sin(), 0.0) * tilt,
            );
            let pose = Isometry3::from_parts(
                Translation3::from(Vector3::new(*x, *y, 560.0) - rotation * centroid),
                rotation,
            );
            let mut pixels = project_view(&camera, &board, &pose).expect("board in view");
            add_noise(&mut rng, &mut pixels, 0.2);
            views.push(pixels);
        }
        let options = IntrinsicsOptions::default();
        let result =
            calibrate_camera(&board, &views, camera.width, camera.height, &options).unwrap();
        let report = assess(&result, &views);
        eprintln!("{:?}", report.problems);
        assert!(
            report
                .problems
                .iter()
                .any(|p| matches!(p, QualityProblem::PrincipalPointUnobservable { .. })),
            "principal point std {:?} px: {:?}",
            report.principal_point_std_px,
            report.problems
        );
    }
}
