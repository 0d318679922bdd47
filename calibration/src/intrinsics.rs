//! Camera intrinsics and distortion from views of a planar target (Zhang's method), and the
//! pose of a planar target seen by a known camera.
//!
//! [`calibrate_camera`] takes the target's corners (board frame, z = 0) and their detected
//! pixels in each view. It initialises with normalised-DLT homographies, Zhang's closed form
//! for K (the zero-skew constraint unless skew is estimated) and poses from the homographies,
//! distortion at zero; then Levenberg–Marquardt ([`crate::lm`]) refines the intrinsics, the
//! chosen distortion coefficients and every view's pose, minimising the reprojection error
//! through [`CameraModel::project`]. Views that reproject much worse than the rest are
//! reported and, by default, left out of the final fit.
//!
//! Reprojection RMS follows OpenCV (`calibrateCamera`): the root mean square of the per-corner
//! distance ‖projected − detected‖, so with independent Gaussian noise σ on each coordinate it
//! comes out near σ·√2.
//!
//! It does not detect corners (see [`crate::chessboard`]) and does not handle non-planar
//! targets.

use crate::camera::{CameraModel, Distortion, Intrinsics};
use crate::geometry::{homography, smallest_singular_vector};
use crate::lm::{self, LeastSquaresProblem, LmOptions, difference_step};
use crate::stats::upper_median;
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion,
    Vector2, Vector3,
};

/// Fewest views Zhang's closed form can solve with zero skew (two constraints per view, five
/// unknowns); skew makes six, which three views also give.
pub const MIN_VIEWS: usize = 3;

/// Fewest corners that fix a homography (and so a board pose).
pub const MIN_BOARD_POINTS: usize = 4;

/// Board normals must differ by at least this much somewhere among the views: with every
/// board parallel (or only turned in its plane) Zhang's constraints repeat and the focal
/// length is undetermined; close to it the estimate is dominated by noise.
pub const MIN_NORMAL_SPREAD_DEG: f64 = 5.0;

/// A board point counts as planar when |z| is below this, mm.
const PLANAR_TOLERANCE_MM: f64 = 1e-6;

/// A view is an outlier only if its RMS also exceeds this, px: with a near-perfect fit
/// (synthetic data, 0.02 px RMS) a factor alone would flag harmless views.
pub const OUTLIER_FLOOR_PX: f64 = 0.5;

/// Rounds of outlier exclusion; each round refits without the views it flagged.
const MAX_OUTLIER_ROUNDS: usize = 3;

/// What to estimate and how to treat bad views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsOptions {
    /// Estimate the skew (default false: zero for every modern sensor).
    pub estimate_skew: bool,
    /// Estimate p1, p2 (default true); otherwise they are fixed at 0.
    pub estimate_tangential: bool,
    /// Estimate k3 (default true); otherwise fixed at 0 (wise for narrow lenses and few views).
    pub estimate_k3: bool,
    /// Most Levenberg–Marquardt iterations per solve (default 100).
    pub max_iterations: usize,
    /// A view whose RMS exceeds this factor times the median view RMS (and
    /// [`OUTLIER_FLOOR_PX`]) is an outlier (default 3).
    pub outlier_factor: f64,
    /// Leave outlier views out of the fit (default true); otherwise they are only reported.
    pub exclude_outliers: bool,
}

impl Default for IntrinsicsOptions {
    fn default() -> Self {
        Self {
            estimate_skew: false,
            estimate_tangential: true,
            estimate_k3: true,
            max_iterations: 100,
            outlier_factor: 3.0,
            exclude_outliers: true,
        }
    }
}

/// Standard deviations of the camera parameters from the fit's covariance, in the same units
/// as the parameters; 0 for a parameter that was held fixed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParameterStd {
    /// Of fx, fy, cx, cy, skew, pixels.
    pub intrinsics: Intrinsics,
    /// Of k1, k2, p1, p2, k3.
    pub distortion: Distortion,
}

/// A finished camera calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct IntrinsicsCalibration {
    /// The camera; width and height as given.
    pub model: CameraModel,
    /// Board pose per input view (`x_cam = camera_from_board · x_board`); `None` for views
    /// excluded as outliers.
    pub camera_from_board: Vec<Option<Isometry3<f64>>>,
    /// Reprojection RMS over all corners of the views used, pixels (OpenCV's definition).
    pub rms_px: f64,
    /// Reprojection RMS of every input view with the final model, pixels; an excluded view is
    /// measured at its best pose for the final camera (NaN if no pose could be found).
    pub per_view_rms_px: Vec<f64>,
    /// Input indices of the views judged outliers (excluded when the options asked).
    pub outlier_views: Vec<usize>,
    /// Uncertainty of the camera parameters.
    pub parameter_std: ParameterStd,
    /// Levenberg–Marquardt iterations, summed over the refits.
    pub iterations: usize,
}

/// Why a calibration could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Fewer views than the method needs.
    #[error("{found} usable views; this calibration needs at least {needed}")]
    TooFewViews {
        /// Views available.
        found: usize,
        /// Views required.
        needed: usize,
    },
    /// The board has too few corners.
    #[error("the board has {found} points; at least {MIN_BOARD_POINTS} are needed")]
    TooFewBoardPoints {
        /// Points given.
        found: usize,
    },
    /// A board point is not on the z = 0 plane.
    #[error("board point {index} has z = {z} mm; the board must be planar with z = 0")]
    BoardNotPlanar {
        /// Index in the board's point list.
        index: usize,
        /// Its z.
        z: f64,
    },
    /// A view has a different number of points than the board.
    #[error("view {view} has {found} image points but the board has {expected}")]
    PointCountMismatch {
        /// Input index of the view.
        view: usize,
        /// Points in the view.
        found: usize,
        /// Points on the board.
        expected: usize,
    },
    /// A board point is NaN or infinite.
    #[error("board point {index} is not finite")]
    BoardNotFinite {
        /// Index in the board's point list.
        index: usize,
    },
    /// An image point is NaN or infinite.
    #[error("view {view}, point {index} is not finite")]
    NotFinite {
        /// Input index of the view.
        view: usize,
        /// Index of the point.
        index: usize,
    },
    /// The data cannot determine the parameters.
    #[error("degenerate data: {0}")]
    Degenerate(String),
    /// The optimiser hit its iteration limit.
    #[error(
        "the fit did not converge in {iterations} iterations (reprojection RMS {rms_px:.3} px)"
    )]
    DidNotConverge {
        /// Iterations made.
        iterations: usize,
        /// RMS where it stopped, pixels.
        rms_px: f64,
    },
    /// The number of table angles differs from the number of views.
    #[error("{views} views but {angles} table angles; give one angle per view")]
    AngleCountMismatch {
        /// Views given.
        views: usize,
        /// Angles given.
        angles: usize,
    },
    /// The table angles cover too small an arc to fix the axis.
    #[error(
        "the table angles cover {span_deg:.1}°; the axis fit needs at least {needed_deg:.0}° of rotation"
    )]
    AngleSpanTooSmall {
        /// Arc covered, degrees.
        span_deg: f64,
        /// Arc required, degrees.
        needed_deg: f64,
    },
    /// The board turns the opposite way to the commanded angles.
    #[error(
        "the commanded table angles turn the board clockwise seen from above (the fitted axis \
         points down the image, camera +y = {axis_down:.2}); positive angles must turn \
         counter-clockwise: negate the angles or check the controller's direction setting"
    )]
    AnglesClockwise {
        /// Component of the fitted axis along camera +y (down); positive means it points down.
        axis_down: f64,
    },
}

/// Camera parameters in a fixed order, so a subset can be chosen by index.
const CAMERA_PARAMETERS: usize = 10;
const FX: usize = 0;
const FY: usize = 1;
const CX: usize = 2;
const CY: usize = 3;
const SKEW: usize = 4;
const K1: usize = 5;
const K2: usize = 6;
const P1: usize = 7;
const P2: usize = 8;
const K3: usize = 9;

fn camera_values(model: &CameraModel) -> [f64; CAMERA_PARAMETERS] {
    let (k, d) = (&model.intrinsics, &model.distortion);
    [k.fx, k.fy, k.cx, k.cy, k.skew, d.k1, d.k2, d.p1, d.p2, d.k3]
}

fn camera_from_values(values: &[f64; CAMERA_PARAMETERS], width: u32, height: u32) -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics {
            fx: values[FX],
            fy: values[FY],
            cx: values[CX],
            cy: values[CY],
            skew: values[SKEW],
        },
        distortion: Distortion {
            k1: values[K1],
            k2: values[K2],
            p1: values[P1],
            p2: values[P2],
            k3: values[K3],
        },
        width,
        height,
    }
}

fn free_camera_parameters(options: &IntrinsicsOptions) -> Vec<usize> {
    let mut free = vec![FX, FY, CX, CY];
    if options.estimate_skew {
        free.push(SKEW);
    }
    free.extend([K1, K2]);
    if options.estimate_tangential {
        free.extend([P1, P2]);
    }
    if options.estimate_k3 {
        free.push(K3);
    }
    free
}

/// One view of a planar board: the board points it shows (board frame, z = 0, mm) and their
/// pixels, pair by pair. Views of one board may show different subsets of its points (a
/// ChArUco board partly occluded or out of the frame).
#[derive(Debug, Clone, PartialEq)]
pub struct BoardView {
    /// Board points seen, mm.
    pub board_points: Vec<Point3<f64>>,
    /// Their pixels (pixel centres at integers, as [`CameraModel`] has them).
    pub image_points: Vec<Point2<f64>>,
}

/// Calibrates a camera from views of a planar board that each show the whole board.
///
/// `board_points` are the board's corners (board frame, z = 0, mm); `views[i][j]` is the
/// pixel of corner j in view i (pixel centres at integers, as [`CameraModel`] has them).
pub fn calibrate_camera(
    board_points: &[Point3<f64>],
    views: &[Vec<Point2<f64>>],
    width: u32,
    height: u32,
    options: &IntrinsicsOptions,
) -> Result<IntrinsicsCalibration, CalibrationError> {
    check_board(board_points)?;
    for (view, points) in views.iter().enumerate() {
        check_view(view, points, board_points.len())?;
    }
    let views: Vec<BoardView> = views
        .iter()
        .map(|points| BoardView {
            board_points: board_points.to_vec(),
            image_points: points.clone(),
        })
        .collect();
    calibrate_camera_from_views(&views, width, height, options)
}

/// Calibrates a camera from views of a planar board that each show their own subset of its
/// points (see [`BoardView`]); otherwise as [`calibrate_camera`].
pub fn calibrate_camera_from_views(
    views: &[BoardView],
    width: u32,
    height: u32,
    options: &IntrinsicsOptions,
) -> Result<IntrinsicsCalibration, CalibrationError> {
    if views.len() < MIN_VIEWS {
        return Err(CalibrationError::TooFewViews {
            found: views.len(),
            needed: MIN_VIEWS,
        });
    }
    for (index, view) in views.iter().enumerate() {
        check_board(&view.board_points)?;
        check_view(index, &view.image_points, view.board_points.len())?;
    }
    if width == 0 || height == 0 {
        return Err(CalibrationError::Degenerate(format!(
            "image size {width}×{height} has no pixels"
        )));
    }

    let initial = initial_calibration(views, width, height, options)?;
    let free = free_camera_parameters(options);
    let mut model = initial.model;
    let mut poses: Vec<Option<Isometry3<f64>>> = initial.poses.into_iter().map(Some).collect();
    let mut used: Vec<usize> = (0..views.len()).collect();
    let mut outlier_views = Vec::new();
    let mut iterations = 0;
    let mut rounds = 0;
    let solution = loop {
        let fit = refine(views, &used, &poses, model, &free, options)?;
        iterations += fit.iterations;
        model = fit.model;
        for (slot, pose) in used.iter().zip(&fit.poses) {
            poses[*slot] = Some(*pose);
        }
        rounds += 1;
        if !options.exclude_outliers || rounds > MAX_OUTLIER_ROUNDS {
            break fit;
        }
        let flagged = flag_outliers(&used, &fit.per_view_rms_px, options.outlier_factor);
        if flagged.is_empty() {
            break fit;
        }
        used.retain(|view| !flagged.contains(view));
        for view in &flagged {
            poses[*view] = None;
        }
        outlier_views.extend(flagged);
        if used.len() < MIN_VIEWS {
            return Err(CalibrationError::TooFewViews {
                found: used.len(),
                needed: MIN_VIEWS,
            });
        }
    };

    let mut per_view_rms_px = vec![f64::NAN; views.len()];
    for (view, rms) in used.iter().zip(&solution.per_view_rms_px) {
        per_view_rms_px[*view] = *rms;
    }
    for view in 0..views.len() {
        if poses[view].is_none() {
            per_view_rms_px[view] =
                estimate_board_pose(&model, &views[view].board_points, &views[view].image_points)
                    .map_or(f64::NAN, |(_, rms)| rms);
        }
    }
    if !options.exclude_outliers {
        outlier_views = flag_outliers(&used, &solution.per_view_rms_px, options.outlier_factor);
    }
    outlier_views.sort_unstable();
    Ok(IntrinsicsCalibration {
        model,
        camera_from_board: poses,
        rms_px: solution.rms_px,
        per_view_rms_px,
        outlier_views,
        parameter_std: solution.parameter_std,
        iterations,
    })
}

/// Pose of a planar (z = 0) board seen by a known camera: homography initialisation on the
/// undistorted rays, then Levenberg–Marquardt on the reprojection error. Returns the pose
/// (`x_cam = pose · x_board`) and the reprojection RMS in pixels. Errors about the image
/// points name them view 0.
pub fn estimate_board_pose(
    model: &CameraModel,
    board_points: &[Point3<f64>],
    image_points: &[Point2<f64>],
) -> Result<(Isometry3<f64>, f64), CalibrationError> {
    check_board(board_points)?;
    check_view(0, image_points, board_points.len())?;
    let board_xy: Vec<Point2<f64>> = board_points.iter().map(|p| p.xy()).collect();
    let normalised: Vec<Point2<f64>> = image_points
        .iter()
        .map(|pixel| {
            let ray = model.ray(pixel);
            Point2::new(ray.x / ray.z, ray.y / ray.z)
        })
        .collect();
    let homography = homography(&board_xy, &normalised).ok_or_else(|| {
        CalibrationError::Degenerate(
            "the image points do not fix a homography (collinear or repeated points)".into(),
        )
    })?;
    let initial = pose_from_homography(&Matrix3::identity(), &homography);
    let problem = PoseProblem {
        model,
        board_points,
        image_points,
        reference: initial.rotation,
    };
    let start = DVector::from_vec(vec![
        0.0,
        0.0,
        0.0,
        initial.translation.x,
        initial.translation.y,
        initial.translation.z,
    ]);
    let solution = lm::minimise(&problem, start, &LmOptions::default()).map_err(|e| {
        CalibrationError::Degenerate(format!("the board pose cannot be refined: {e}"))
    })?;
    if !solution.converged() {
        return Err(CalibrationError::DidNotConverge {
            iterations: solution.iterations,
            rms_px: (solution.cost / image_points.len() as f64).sqrt(),
        });
    }
    let pose = problem.pose(&solution.parameters);
    Ok((pose, (solution.cost / image_points.len() as f64).sqrt()))
}

/// Checks the board is usable: enough points, planar, finite.
pub(crate) fn check_board(board_points: &[Point3<f64>]) -> Result<(), CalibrationError> {
    if board_points.len() < MIN_BOARD_POINTS {
        return Err(CalibrationError::TooFewBoardPoints {
            found: board_points.len(),
        });
    }
    for (index, point) in board_points.iter().enumerate() {
        if !point.coords.iter().all(|v| v.is_finite()) {
            return Err(CalibrationError::BoardNotFinite { index });
        }
        if point.z.abs() > PLANAR_TOLERANCE_MM {
            return Err(CalibrationError::BoardNotPlanar { index, z: point.z });
        }
    }
    Ok(())
}

/// Checks a view has one finite pixel per board point.
pub(crate) fn check_view(
    view: usize,
    points: &[Point2<f64>],
    expected: usize,
) -> Result<(), CalibrationError> {
    if points.len() != expected {
        return Err(CalibrationError::PointCountMismatch {
            view,
            found: points.len(),
            expected,
        });
    }
    if let Some(index) = points
        .iter()
        .position(|p| !(p.x.is_finite() && p.y.is_finite()))
    {
        return Err(CalibrationError::NotFinite { view, index });
    }
    Ok(())
}

/// Views whose RMS is above `factor` × the median of `rms` and the absolute floor.
fn flag_outliers(views: &[usize], rms: &[f64], factor: f64) -> Vec<usize> {
    let median = upper_median(&mut rms.to_vec());
    let threshold = (factor * median).max(OUTLIER_FLOOR_PX);
    views
        .iter()
        .zip(rms)
        .filter(|(_, rms)| **rms > threshold)
        .map(|(view, _)| *view)
        .collect()
}

/// Zhang's closed-form start: intrinsics without distortion and a pose per view.
struct InitialCalibration {
    model: CameraModel,
    poses: Vec<Isometry3<f64>>,
}

fn initial_calibration(
    views: &[BoardView],
    width: u32,
    height: u32,
    options: &IntrinsicsOptions,
) -> Result<InitialCalibration, CalibrationError> {
    // Pixels conditioned to about [-1, 1] so Zhang's linear system is well scaled; a
    // similarity keeps a zero skew zero.
    let scale = (width as f64 + height as f64) / 2.0;
    let centre = Vector2::new(width as f64 - 1.0, height as f64 - 1.0) / 2.0;
    let mut conditioned_homographies = Vec::with_capacity(views.len());
    for (view, seen) in views.iter().enumerate() {
        let board_xy: Vec<Point2<f64>> = seen.board_points.iter().map(|p| p.xy()).collect();
        let conditioned: Vec<Point2<f64>> = seen
            .image_points
            .iter()
            .map(|p| Point2::from((p.coords - centre) / scale))
            .collect();
        let h = homography(&board_xy, &conditioned).ok_or_else(|| {
            CalibrationError::Degenerate(format!(
                "view {view}: its points do not fix a homography (collinear or repeated points)"
            ))
        })?;
        conditioned_homographies.push(h);
    }
    let conditioned_k = zhang_intrinsics(&conditioned_homographies, options.estimate_skew)
        .ok_or_else(|| {
            CalibrationError::Degenerate(
                "Zhang's closed form has no solution: the boards are (nearly) parallel or only \
                 turned in their own plane; tilt the board differently between views"
                    .into(),
            )
        })?;
    let intrinsics = Intrinsics {
        fx: conditioned_k.fx * scale,
        fy: conditioned_k.fy * scale,
        cx: conditioned_k.cx * scale + centre.x,
        cy: conditioned_k.cy * scale + centre.y,
        skew: conditioned_k.skew * scale,
    };
    let conditioned_matrix = conditioned_k.matrix();
    let poses: Vec<Isometry3<f64>> = conditioned_homographies
        .iter()
        .map(|h| pose_from_homography(&conditioned_matrix, h))
        .collect();
    check_normal_spread(&poses)?;
    Ok(InitialCalibration {
        model: CameraModel {
            intrinsics,
            distortion: Distortion::NONE,
            width,
            height,
        },
        poses,
    })
}

/// Refuses views whose board normals all lie within [`MIN_NORMAL_SPREAD_DEG`] of each other.
fn check_normal_spread(poses: &[Isometry3<f64>]) -> Result<(), CalibrationError> {
    let normals: Vec<Vector3<f64>> = poses.iter().map(|p| p.rotation * Vector3::z()).collect();
    let mut largest = 0.0f64;
    for (i, a) in normals.iter().enumerate() {
        for b in &normals[i + 1..] {
            largest = largest.max(a.angle(b));
        }
    }
    let largest_deg = largest.to_degrees();
    if largest_deg < MIN_NORMAL_SPREAD_DEG {
        return Err(CalibrationError::Degenerate(format!(
            "the board normals differ by at most {largest_deg:.2}° across the views (at least \
             {MIN_NORMAL_SPREAD_DEG}° needed): the boards are parallel; tilt the board \
             differently between views"
        )));
    }
    Ok(())
}

/// A second null direction of Zhang's system below this (relative) means the views repeat
/// each other's constraints: parallel boards.
const ZHANG_RANK_TOLERANCE: f64 = 1e-10;

/// Zhang's `v_ij` row for homography columns i and j (0-based).
fn zhang_row(h: &Matrix3<f64>, i: usize, j: usize) -> [f64; 6] {
    let (hi, hj) = (h.column(i), h.column(j));
    [
        hi[0] * hj[0],
        hi[0] * hj[1] + hi[1] * hj[0],
        hi[1] * hj[1],
        hi[2] * hj[0] + hi[0] * hj[2],
        hi[2] * hj[1] + hi[1] * hj[2],
        hi[2] * hj[2],
    ]
}

/// Zhang's closed-form intrinsics from board→image homographies; `None` if the homographies
/// do not determine them.
fn zhang_intrinsics(homographies: &[Matrix3<f64>], estimate_skew: bool) -> Option<Intrinsics> {
    // b = (B11, B12, B22, B13, B23, B33) with B = K⁻ᵀK⁻¹; without skew B12 = 0 and its
    // column is dropped, which is the constraint form of "skew = 0".
    let columns: Vec<usize> = if estimate_skew {
        (0..6).collect()
    } else {
        vec![0, 2, 3, 4, 5]
    };
    let mut v = DMatrix::zeros(2 * homographies.len(), columns.len());
    for (k, h) in homographies.iter().enumerate() {
        let h = h / h.norm();
        let v12 = zhang_row(&h, 0, 1);
        let v11 = zhang_row(&h, 0, 0);
        let v22 = zhang_row(&h, 1, 1);
        for (c, &column) in columns.iter().enumerate() {
            v[(2 * k, c)] = v12[column];
            v[(2 * k + 1, c)] = v11[column] - v22[column];
        }
    }
    let solution = smallest_singular_vector(&v, ZHANG_RANK_TOLERANCE)?;
    let mut b = [0.0; 6];
    for (c, &column) in columns.iter().enumerate() {
        b[column] = solution[c];
    }
    // B is positive definite; the null vector's sign is arbitrary.
    if b[0] < 0.0 {
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let [b11, b12, b22, b13, b23, b33] = b;
    let w = b11 * b22 - b12 * b12;
    if !(b11 > 0.0 && w > 0.0) {
        return None;
    }
    let v0 = (b12 * b13 - b11 * b23) / w;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    if !(lambda.is_finite() && lambda > 0.0) {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / w).sqrt();
    let gamma = -b12 * alpha * alpha * beta / lambda;
    let u0 = gamma * v0 / beta - b13 * alpha * alpha / lambda;
    let intrinsics = Intrinsics {
        fx: alpha,
        fy: beta,
        cx: u0,
        cy: v0,
        skew: if estimate_skew { gamma } else { 0.0 },
    };
    [alpha, beta, u0, v0, gamma]
        .iter()
        .all(|x| x.is_finite())
        .then_some(intrinsics)
}

/// Board pose from a board→image homography and the camera matrix that produced the image
/// coordinates; the rotation is the nearest rotation (SVD) to the homography's columns.
fn pose_from_homography(k: &Matrix3<f64>, h: &Matrix3<f64>) -> Isometry3<f64> {
    let a = k.try_inverse().unwrap_or_else(Matrix3::identity) * h;
    let (a1, a2, a3) = (a.column(0), a.column(1), a.column(2));
    let mut scale = 2.0 / (a1.norm() + a2.norm());
    // The board is in front of the camera: positive depth of its origin.
    if a3.z * scale < 0.0 {
        scale = -scale;
    }
    let r1: Vector3<f64> = a1 * scale;
    let r2: Vector3<f64> = a2 * scale;
    let r3 = r1.cross(&r2);
    let t: Vector3<f64> = a3 * scale;
    let rotation = nearest_rotation(&Matrix3::from_columns(&[r1, r2, r3]));
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The rotation nearest a matrix in the Frobenius norm.
pub(crate) fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Rotation3::identity();
    };
    let mut correction = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        correction[(2, 2)] = -1.0;
    }
    Rotation3::from_matrix_unchecked(u * correction * v_t)
}

/// Pose from 6 parameters: a rotation vector applied on top of a reference rotation (so the
/// parametrisation is far from its singularity at π), and a translation.
pub(crate) fn pose_from_parameters(
    parameters: &[f64],
    reference: &UnitQuaternion<f64>,
) -> Isometry3<f64> {
    let rotation =
        UnitQuaternion::from_scaled_axis(Vector3::new(parameters[0], parameters[1], parameters[2]))
            * reference;
    Isometry3::from_parts(
        Translation3::new(parameters[3], parameters[4], parameters[5]),
        rotation,
    )
}

/// Writes the reprojection residuals (u, v interleaved) of one board view; `false` if a
/// point falls behind the camera.
pub(crate) fn reprojection_residuals(
    model: &CameraModel,
    camera_from_board: &Isometry3<f64>,
    board_points: &[Point3<f64>],
    image_points: &[Point2<f64>],
    out: &mut [f64],
) -> bool {
    for (k, (point, observed)) in board_points.iter().zip(image_points).enumerate() {
        let Some(projected) = model.project(&(camera_from_board * point)) else {
            return false;
        };
        out[2 * k] = projected.x - observed.x;
        out[2 * k + 1] = projected.y - observed.y;
    }
    true
}

/// One board pose against a fixed camera.
struct PoseProblem<'a> {
    model: &'a CameraModel,
    board_points: &'a [Point3<f64>],
    image_points: &'a [Point2<f64>],
    reference: UnitQuaternion<f64>,
}

impl PoseProblem<'_> {
    fn pose(&self, parameters: &DVector<f64>) -> Isometry3<f64> {
        pose_from_parameters(parameters.as_slice(), &self.reference)
    }
}

impl LeastSquaresProblem for PoseProblem<'_> {
    fn residual_count(&self) -> usize {
        2 * self.board_points.len()
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        reprojection_residuals(
            self.model,
            &self.pose(parameters),
            self.board_points,
            self.image_points,
            residuals.as_mut_slice(),
        )
    }
}

/// The full calibration: free camera parameters, then 6 pose parameters per used view.
struct CalibrationProblem<'a> {
    views: Vec<&'a BoardView>,
    /// First residual row of each view (and the total at the end).
    row_starts: Vec<usize>,
    /// Supplies the values of the camera parameters that are held fixed.
    template: CameraModel,
    /// Indices (into [`camera_values`]) of the parameters being estimated.
    free: &'a [usize],
    reference_rotations: Vec<UnitQuaternion<f64>>,
}

impl CalibrationProblem<'_> {
    fn camera(&self, parameters: &[f64]) -> CameraModel {
        let mut values = camera_values(&self.template);
        for (k, &index) in self.free.iter().enumerate() {
            values[index] = parameters[k];
        }
        camera_from_values(&values, self.template.width, self.template.height)
    }

    fn pose_offset(&self, view: usize) -> usize {
        self.free.len() + 6 * view
    }

    fn pose(&self, parameters: &[f64], view: usize) -> Isometry3<f64> {
        let offset = self.pose_offset(view);
        pose_from_parameters(
            &parameters[offset..offset + 6],
            &self.reference_rotations[view],
        )
    }

    fn rows(&self, view: usize) -> std::ops::Range<usize> {
        self.row_starts[view]..self.row_starts[view + 1]
    }

    fn view_residuals(&self, parameters: &[f64], view: usize, out: &mut [f64]) -> bool {
        reprojection_residuals(
            &self.camera(parameters),
            &self.pose(parameters, view),
            &self.views[view].board_points,
            &self.views[view].image_points,
            out,
        )
    }
}

impl LeastSquaresProblem for CalibrationProblem<'_> {
    fn residual_count(&self) -> usize {
        self.row_starts[self.views.len()]
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        let camera = self.camera(parameters.as_slice());
        (0..self.views.len()).all(|view| {
            reprojection_residuals(
                &camera,
                &self.pose(parameters.as_slice(), view),
                &self.views[view].board_points,
                &self.views[view].image_points,
                &mut residuals.as_mut_slice()[self.rows(view)],
            )
        })
    }

    /// Central differences, view by view: a pose parameter moves only its own view's
    /// residuals, so each perturbation re-projects one view rather than all of them.
    fn jacobian(&self, parameters: &DVector<f64>, jacobian: &mut DMatrix<f64>) -> bool {
        jacobian.fill(0.0);
        let mut shifted = parameters.as_slice().to_vec();
        for view in 0..self.views.len() {
            let rows = self.rows(view);
            let mut plus = vec![0.0; rows.len()];
            let mut minus = vec![0.0; rows.len()];
            let offset = self.pose_offset(view);
            for column in (0..self.free.len()).chain(offset..offset + 6) {
                let original = shifted[column];
                let h = difference_step(original);
                shifted[column] = original + h;
                let ok_plus = self.view_residuals(&shifted, view, &mut plus);
                shifted[column] = original - h;
                let ok_minus = self.view_residuals(&shifted, view, &mut minus);
                shifted[column] = original;
                if !(ok_plus && ok_minus) {
                    return false;
                }
                for (k, row) in rows.clone().enumerate() {
                    jacobian[(row, column)] = (plus[k] - minus[k]) / (2.0 * h);
                }
            }
        }
        true
    }
}

/// The outcome of one refinement over a set of views.
struct Refined {
    model: CameraModel,
    /// Per used view, in the order given.
    poses: Vec<Isometry3<f64>>,
    /// Per used view, in the order given.
    per_view_rms_px: Vec<f64>,
    rms_px: f64,
    parameter_std: ParameterStd,
    iterations: usize,
}

fn refine(
    views: &[BoardView],
    used: &[usize],
    poses: &[Option<Isometry3<f64>>],
    model: CameraModel,
    free: &[usize],
    options: &IntrinsicsOptions,
) -> Result<Refined, CalibrationError> {
    let used_poses: Vec<Isometry3<f64>> = used
        .iter()
        .map(|&view| poses[view].unwrap_or_else(Isometry3::identity))
        .collect();
    let mut row_starts = vec![0];
    for &view in used {
        let end = row_starts[row_starts.len() - 1] + 2 * views[view].board_points.len();
        row_starts.push(end);
    }
    let problem = CalibrationProblem {
        views: used.iter().map(|&view| &views[view]).collect(),
        row_starts,
        template: model,
        free,
        reference_rotations: used_poses.iter().map(|p| p.rotation).collect(),
    };
    let values = camera_values(&model);
    let mut start: Vec<f64> = free.iter().map(|&index| values[index]).collect();
    for pose in &used_poses {
        let t = pose.translation.vector;
        start.extend([0.0, 0.0, 0.0, t.x, t.y, t.z]);
    }
    let lm_options = LmOptions {
        max_iterations: options.max_iterations,
        ..LmOptions::default()
    };
    let solution = lm::minimise(&problem, DVector::from_vec(start), &lm_options).map_err(|e| {
        CalibrationError::Degenerate(format!(
            "the initial estimate puts the board behind the camera: {e}"
        ))
    })?;
    let corners = (problem.residual_count() / 2) as f64;
    let rms_px = (solution.cost / corners).sqrt();
    if !solution.converged() {
        return Err(CalibrationError::DidNotConverge {
            iterations: solution.iterations,
            rms_px,
        });
    }
    let parameters = solution.parameters.as_slice();
    let per_view_rms_px = (0..used.len())
        .map(|view| {
            let block = &solution.residuals.as_slice()[problem.rows(view)];
            (block.iter().map(|r| r * r).sum::<f64>() / (block.len() / 2) as f64).sqrt()
        })
        .collect();
    let mut std_values = [0.0; CAMERA_PARAMETERS];
    if let Some(covariance) = solution.covariance() {
        for (k, &index) in free.iter().enumerate() {
            std_values[index] = covariance[(k, k)].max(0.0).sqrt();
        }
    }
    let std_model = camera_from_values(&std_values, model.width, model.height);
    Ok(Refined {
        model: problem.camera(parameters),
        poses: (0..used.len())
            .map(|view| problem.pose(parameters, view))
            .collect(),
        per_view_rms_px,
        rms_px,
        parameter_std: ParameterStd {
            intrinsics: std_model.intrinsics,
            distortion: std_model.distortion,
        },
        iterations: solution.iterations,
    })
}

/// Synthetic boards, cameras and views shared by this crate's solver tests.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// 1280×960, principal point ~10 px off centre, a noticeable barrel distortion.
    pub fn true_camera() -> CameraModel {
        CameraModel {
            intrinsics: Intrinsics {
                fx: 1500.0,
                fy: 1497.0,
                cx: 649.5,
                cy: 469.5,
                skew: 0.0,
            },
            distortion: Distortion {
                k1: -0.12,
                k2: 0.05,
                p1: 1e-4,
                p2: -2e-4,
                k3: 0.01,
            },
            width: 1280,
            height: 960,
        }
    }

    /// A 9×6 inner-corner chessboard with 30 mm squares, origin at a corner.
    pub fn board() -> Vec<Point3<f64>> {
        (0..6)
            .flat_map(|row| {
                (0..9).map(move |col| Point3::new(col as f64 * 30.0, row as f64 * 30.0, 0.0))
            })
            .collect()
    }

    pub fn rng(seed: u64) -> StdRng {
        StdRng::seed_from_u64(seed)
    }

    /// Standard normal sample (Box–Muller; rand itself has no normal distribution).
    pub fn gaussian(rng: &mut StdRng) -> f64 {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Pixels of the board at `pose`, or `None` if a corner leaves the image (20 px margin).
    pub fn project_view(
        camera: &CameraModel,
        board: &[Point3<f64>],
        pose: &Isometry3<f64>,
    ) -> Option<Vec<Point2<f64>>> {
        let margin = 20.0;
        board
            .iter()
            .map(|p| {
                camera.project(&(pose * p)).filter(|pixel| {
                    pixel.x > margin
                        && pixel.y > margin
                        && pixel.x < camera.width as f64 - margin
                        && pixel.y < camera.height as f64 - margin
                })
            })
            .collect()
    }

    /// A random board pose fully in view: 300–700 mm away, tilted 15–45° about a random
    /// in-plane axis, turned up to ±30° in its plane.
    pub fn random_pose(
        rng: &mut StdRng,
        camera: &CameraModel,
        board: &[Point3<f64>],
    ) -> Isometry3<f64> {
        let centroid = board.iter().map(|p| p.coords).sum::<Vector3<f64>>() / board.len() as f64;
        loop {
            let distance = rng.random_range(300.0..700.0);
            let tilt_axis_angle = rng.random_range(0.0..std::f64::consts::TAU);
            let tilt = rng.random_range(15f64..45.0).to_radians();
            let spin = rng.random_range(-30f64..30.0).to_radians();
            let tilt_axis = Vector3::new(tilt_axis_angle.cos(), tilt_axis_angle.sin(), 0.0);
            let rotation = UnitQuaternion::from_scaled_axis(tilt_axis * tilt)
                * UnitQuaternion::from_scaled_axis(Vector3::z() * spin);
            let half_width = 0.25 * distance;
            let centre = Vector3::new(
                rng.random_range(-half_width..half_width),
                rng.random_range(-0.7 * half_width..0.7 * half_width),
                distance,
            );
            let pose =
                Isometry3::from_parts(Translation3::from(centre - rotation * centroid), rotation);
            if project_view(camera, board, &pose).is_some() {
                return pose;
            }
        }
    }

    /// Adds Gaussian noise of `sigma_px` to each coordinate.
    pub fn add_noise(rng: &mut StdRng, points: &mut [Point2<f64>], sigma_px: f64) {
        for point in points {
            point.x += sigma_px * gaussian(rng);
            point.y += sigma_px * gaussian(rng);
        }
    }

    /// `count` random views of the board, with noise; the true poses alongside.
    pub fn synthetic_views(
        seed: u64,
        count: usize,
        sigma_px: f64,
    ) -> (Vec<Isometry3<f64>>, Vec<Vec<Point2<f64>>>) {
        let (camera, board) = (true_camera(), board());
        let mut rng = rng(seed);
        let poses: Vec<Isometry3<f64>> = (0..count)
            .map(|_| random_pose(&mut rng, &camera, &board))
            .collect();
        let views = poses
            .iter()
            .map(|pose| {
                let mut pixels = project_view(&camera, &board, pose).unwrap();
                add_noise(&mut rng, &mut pixels, sigma_px);
                pixels
            })
            .collect();
        (poses, views)
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::*;
    use super::*;

    fn relative_error(estimate: f64, truth: f64) -> f64 {
        (estimate - truth).abs() / truth.abs()
    }

    #[test]
    fn twenty_noisy_views_give_the_focal_length_within_a_fifth_of_a_percent() {
        let sigma = 0.1;
        let (_, views) = synthetic_views(1, 20, sigma);
        let truth = true_camera();
        let calibration =
            calibrate_camera(&board(), &views, 1280, 960, &IntrinsicsOptions::default()).unwrap();
        let (k, t) = (calibration.model.intrinsics, truth.intrinsics);
        let (fx_error, fy_error) = (relative_error(k.fx, t.fx), relative_error(k.fy, t.fy));
        let (cx_error, cy_error) = ((k.cx - t.cx).abs(), (k.cy - t.cy).abs());
        eprintln!(
            "fx error {:.4} %, fy error {:.4} %, cx error {cx_error:.3} px, cy error {cy_error:.3} px, \
             k1 {:.4} (true {:.4}), RMS {:.4} px, {} iterations, std {:?}",
            100.0 * fx_error,
            100.0 * fy_error,
            calibration.model.distortion.k1,
            truth.distortion.k1,
            calibration.rms_px,
            calibration.iterations,
            calibration.parameter_std,
        );
        assert!(fx_error < 0.002 && fy_error < 0.002, "{k:?}");
        assert!(cx_error < 1.0 && cy_error < 1.0, "{k:?}");
        // Per-corner distance RMS of 2-D noise σ per coordinate is σ√2 (less the fitted
        // degrees of freedom).
        let expected_rms = sigma * std::f64::consts::SQRT_2;
        assert!(
            (calibration.rms_px / expected_rms - 1.0).abs() < 0.1,
            "RMS {} px for noise σ = {sigma} px",
            calibration.rms_px
        );
        assert!((calibration.model.distortion.k1 - truth.distortion.k1).abs() < 0.01);
        assert!(calibration.outlier_views.is_empty());
        assert!(calibration.camera_from_board.iter().all(Option::is_some));
        // The covariance's standard deviation is of the size of the actual error.
        let std_fx = calibration.parameter_std.intrinsics.fx;
        assert!(
            std_fx > 0.0 && (k.fx - t.fx).abs() < 5.0 * std_fx,
            "std(fx) {std_fx}"
        );
        assert_eq!(calibration.parameter_std.intrinsics.skew, 0.0);
    }

    #[test]
    fn noiseless_views_are_recovered_almost_exactly() {
        let (poses, views) = synthetic_views(2, 12, 0.0);
        let truth = true_camera();
        let calibration =
            calibrate_camera(&board(), &views, 1280, 960, &IntrinsicsOptions::default()).unwrap();
        let (got, want) = (camera_values(&calibration.model), camera_values(&truth));
        for (index, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() < 1e-6 * w.abs().max(1.0),
                "parameter {index}: {g} vs {w}"
            );
        }
        assert!(calibration.rms_px < 1e-6, "RMS {}", calibration.rms_px);
        for (estimated, truth) in calibration.camera_from_board.iter().zip(&poses) {
            let estimated = estimated.unwrap();
            assert!((estimated.translation.vector - truth.translation.vector).norm() < 1e-5);
            assert!(estimated.rotation.angle_to(&truth.rotation) < 1e-8);
        }
    }

    #[test]
    fn a_view_with_shifted_corners_is_reported_and_excluded() {
        let (_, mut views) = synthetic_views(3, 15, 0.1);
        let mut rng = rng(33);
        for point in &mut views[4] {
            point.x += 4.0 * gaussian(&mut rng);
            point.y += 4.0 * gaussian(&mut rng);
        }
        let calibration =
            calibrate_camera(&board(), &views, 1280, 960, &IntrinsicsOptions::default()).unwrap();
        assert_eq!(calibration.outlier_views, vec![4]);
        assert!(calibration.camera_from_board[4].is_none());
        assert!(
            calibration.per_view_rms_px[4] > 2.0,
            "{:?}",
            calibration.per_view_rms_px
        );
        assert!(
            calibration
                .per_view_rms_px
                .iter()
                .enumerate()
                .all(|(i, rms)| i == 4 || *rms < 0.3)
        );
        let error = relative_error(calibration.model.intrinsics.fx, true_camera().intrinsics.fx);
        assert!(error < 0.002, "fx error {error}");
    }

    #[test]
    fn an_outlier_is_only_reported_when_exclusion_is_off() {
        let (_, mut views) = synthetic_views(4, 10, 0.1);
        for (k, point) in views[7].iter_mut().enumerate() {
            // A 5 px shear: the kind of error a mis-ordered corner row gives.
            point.x += if k % 9 < 4 { 5.0 } else { -5.0 };
        }
        let options = IntrinsicsOptions {
            exclude_outliers: false,
            ..IntrinsicsOptions::default()
        };
        let calibration = calibrate_camera(&board(), &views, 1280, 960, &options).unwrap();
        assert_eq!(calibration.outlier_views, vec![7]);
        assert!(calibration.camera_from_board.iter().all(Option::is_some));
    }

    #[test]
    fn two_views_are_too_few() {
        let (_, views) = synthetic_views(5, 2, 0.1);
        let error = calibrate_camera(&board(), &views, 1280, 960, &IntrinsicsOptions::default())
            .unwrap_err();
        assert_eq!(
            error,
            CalibrationError::TooFewViews {
                found: 2,
                needed: 3
            }
        );
    }

    #[test]
    fn parallel_boards_are_refused_as_degenerate() {
        let (camera, board) = (true_camera(), board());
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 0.2, 0.0));
        let mut rng = rng(6);
        // Same tilt in every view, only translated and (second set) also turned in-plane.
        for spin_deg in [0.0, 20.0] {
            let views: Vec<Vec<Point2<f64>>> = (0..6)
                .map(|k| {
                    let spin = UnitQuaternion::from_scaled_axis(
                        Vector3::z() * (spin_deg * k as f64 / 6.0).to_radians(),
                    );
                    let pose = Isometry3::from_parts(
                        Translation3::new(-100.0 + 10.0 * k as f64, -60.0, 450.0 + 30.0 * k as f64),
                        rotation * spin,
                    );
                    let mut pixels = project_view(&camera, &board, &pose).unwrap();
                    add_noise(&mut rng, &mut pixels, 0.1);
                    pixels
                })
                .collect();
            let error = calibrate_camera(&board, &views, 1280, 960, &IntrinsicsOptions::default())
                .unwrap_err();
            assert!(matches!(error, CalibrationError::Degenerate(_)), "{error}");
            assert!(error.to_string().contains("parallel"), "{error}");
        }
    }

    #[test]
    fn a_view_with_a_missing_corner_is_named() {
        let (_, mut views) = synthetic_views(7, 5, 0.1);
        views[2].pop();
        let error = calibrate_camera(&board(), &views, 1280, 960, &IntrinsicsOptions::default())
            .unwrap_err();
        assert_eq!(
            error,
            CalibrationError::PointCountMismatch {
                view: 2,
                found: 53,
                expected: 54
            }
        );
        assert!(error.to_string().contains("view 2"), "{error}");
    }

    #[test]
    fn a_board_off_its_plane_is_refused() {
        let (_, views) = synthetic_views(8, 4, 0.1);
        let mut board = board();
        board[10].z = 2.0;
        let error =
            calibrate_camera(&board, &views, 1280, 960, &IntrinsicsOptions::default()).unwrap_err();
        assert_eq!(
            error,
            CalibrationError::BoardNotPlanar { index: 10, z: 2.0 }
        );
    }

    #[test]
    fn fixing_k3_and_the_tangential_terms_leaves_them_at_zero() {
        let (_, views) = synthetic_views(9, 10, 0.1);
        let options = IntrinsicsOptions {
            estimate_tangential: false,
            estimate_k3: false,
            ..IntrinsicsOptions::default()
        };
        let calibration = calibrate_camera(&board(), &views, 1280, 960, &options).unwrap();
        let d = calibration.model.distortion;
        assert_eq!((d.p1, d.p2, d.k3), (0.0, 0.0, 0.0));
        assert_eq!(calibration.parameter_std.distortion.k3, 0.0);
        // The true lens has k3 and tangential terms, so the fit is a little worse but close.
        let error = relative_error(calibration.model.intrinsics.fx, true_camera().intrinsics.fx);
        assert!(error < 0.005, "fx error {error}");
    }

    #[test]
    fn skew_is_estimated_when_asked_and_found_near_zero() {
        let (_, views) = synthetic_views(10, 15, 0.1);
        let options = IntrinsicsOptions {
            estimate_skew: true,
            ..IntrinsicsOptions::default()
        };
        let calibration = calibrate_camera(&board(), &views, 1280, 960, &options).unwrap();
        let k = calibration.model.intrinsics;
        assert!(k.skew.abs() < 0.5, "skew {}", k.skew);
        assert!(calibration.parameter_std.intrinsics.skew > 0.0);
        assert!(relative_error(k.fx, 1500.0) < 0.002, "{k:?}");
    }

    #[test]
    fn the_board_pose_of_a_known_camera_is_recovered() {
        let camera = true_camera();
        let (poses, views) = synthetic_views(11, 3, 0.0);
        for (pose, view) in poses.iter().zip(&views) {
            let (estimated, rms) = estimate_board_pose(&camera, &board(), view).unwrap();
            assert!(rms < 1e-8, "rms {rms}");
            assert!((estimated.translation.vector - pose.translation.vector).norm() < 1e-6);
            assert!(estimated.rotation.angle_to(&pose.rotation) < 1e-9);
        }
        let (poses, views) = synthetic_views(12, 3, 0.1);
        for (pose, view) in poses.iter().zip(&views) {
            let (estimated, rms) = estimate_board_pose(&camera, &board(), view).unwrap();
            assert!(rms < 0.25, "rms {rms}");
            // 0.1 px at ~500 mm and f = 1500: about 0.03 mm laterally, more in depth.
            assert!((estimated.translation.vector - pose.translation.vector).norm() < 1.0);
            assert!(estimated.rotation.angle_to(&pose.rotation).to_degrees() < 0.1);
        }
    }

    #[test]
    fn a_board_of_collinear_points_gives_no_pose() {
        let camera = true_camera();
        let line: Vec<Point3<f64>> = (0..20)
            .map(|k| Point3::new(k as f64 * 25.0, 0.0, 0.0))
            .collect();
        let pose = Isometry3::translation(-200.0, 0.0, 500.0);
        let pixels: Vec<Point2<f64>> = line
            .iter()
            .map(|p| camera.project(&(pose * p)).unwrap())
            .collect();
        let error = estimate_board_pose(&camera, &line, &pixels).unwrap_err();
        assert!(matches!(error, CalibrationError::Degenerate(_)), "{error}");
    }
}
