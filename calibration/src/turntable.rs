//! The turntable's rotation axis in the camera frame, from a planar board fixed on the table
//! and seen by a calibrated camera at several commanded table angles.
//!
//! Model: `camera_from_board(θ_k) = camera_from_lab · Ry(θ_k) · lab_from_board`, with `Ry`
//! right-handed about the lab's +Y (the axis, up): positive table angles turn the board
//! counter-clockwise seen from above, as [`TurntableAxis::camera_from_world`] has it. The fit
//! starts from each view's board pose ([`estimate_board_pose`]): the axis from the relative
//! rotations, a point on it from the translations (least squares); then Levenberg–Marquardt
//! minimises the reprojection error of every corner of every view under the constrained model,
//! the camera's intrinsics held fixed.
//!
//! The result fixes the world (turntable) frame's gauge, which the images cannot:
//! - origin: the point on the axis closest to the board's centroid, averaged over the views;
//! - +Y: the fitted axis, oriented so the commanded angles are right-handed about it;
//! - +X (`zero_direction`): the unit vector orthogonal to the axis closest to the camera's +x;
//! - `angle_offset_rad` = 0, so world angle = commanded angle.

use crate::camera::CameraModel;
use crate::file::TurntableAxis;
use crate::intrinsics::{
    CalibrationError, check_board, check_view, estimate_board_pose, pose_from_parameters,
    reprojection_residuals,
};
use crate::lm::{self, LeastSquaresProblem, LmOptions};
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion,
    Vector3,
};
use std::f64::consts::{PI, TAU};

/// Fewest views: two relative rotations are needed to check one another.
pub const MIN_TURNTABLE_VIEWS: usize = 3;

/// Smallest arc of table angles accepted: below it the axis direction is poorly fixed (the
/// relative rotations are small against the pose noise).
pub const MIN_ANGLE_SPAN_DEG: f64 = 60.0;

/// Pairs of views turned by less than this (or within it of a half turn, where the rotation
/// axis's sign is ambiguous) do not vote for the initial axis direction.
const MIN_PAIR_ROTATION_RAD: f64 = 5.0 * PI / 180.0;

/// The axis may point at most this far (as a component along camera +y, down the image) below
/// the image's horizontal before the angles are called clockwise: a margin for a camera that
/// looks almost straight down, where the axis lies near the image plane's normal.
const AXIS_DOWN_TOLERANCE: f64 = 0.1;

/// A turntable calibration and its quality figures.
#[derive(Debug, Clone, PartialEq)]
pub struct TurntableCalibration {
    /// The axis, in the gauge the module documentation gives; `rms_deg` is filled.
    pub axis: TurntableAxis,
    /// The board's pose at table angle 0 as the fitted model predicts it.
    pub camera_from_board_at_zero: Isometry3<f64>,
    /// Reprojection RMS of the constrained model over all corners of all views, pixels
    /// (OpenCV's definition: RMS of the per-corner distance).
    pub rms_px: f64,
    /// Per view: the rotation angle about the fitted axis that best explains the view alone,
    /// minus the commanded angle, degrees.
    pub per_view_angle_residual_deg: Vec<f64>,
}

/// Fits the turntable axis to views of a board fixed on the table.
///
/// `views[k]` holds the pixels of `board_points` (board frame, z = 0, mm) at the commanded
/// table angle `table_angles_rad[k]`; `model` is the calibrated camera, held fixed.
pub fn calibrate_turntable(
    model: &CameraModel,
    board_points: &[Point3<f64>],
    views: &[Vec<Point2<f64>>],
    table_angles_rad: &[f64],
) -> Result<TurntableCalibration, CalibrationError> {
    check_board(board_points)?;
    if views.len() < MIN_TURNTABLE_VIEWS {
        return Err(CalibrationError::TooFewViews {
            found: views.len(),
            needed: MIN_TURNTABLE_VIEWS,
        });
    }
    if table_angles_rad.len() != views.len() {
        return Err(CalibrationError::AngleCountMismatch {
            views: views.len(),
            angles: table_angles_rad.len(),
        });
    }
    for (view, points) in views.iter().enumerate() {
        check_view(view, points, board_points.len())?;
    }
    if let Some(view) = table_angles_rad.iter().position(|a| !a.is_finite()) {
        return Err(CalibrationError::Degenerate(format!(
            "the table angle of view {view} is not finite"
        )));
    }
    let span_deg = angular_coverage(table_angles_rad).to_degrees();
    if span_deg < MIN_ANGLE_SPAN_DEG {
        return Err(CalibrationError::AngleSpanTooSmall {
            span_deg,
            needed_deg: MIN_ANGLE_SPAN_DEG,
        });
    }

    let mut poses = Vec::with_capacity(views.len());
    for (view, points) in views.iter().enumerate() {
        let (pose, _) = estimate_board_pose(model, board_points, points).map_err(|e| {
            CalibrationError::Degenerate(format!("view {view}: no board pose: {e}"))
        })?;
        poses.push(pose);
    }
    let axis = initial_axis(&poses, table_angles_rad)?;
    let point_on_axis = initial_point_on_axis(&poses, &axis, board_points)?;
    let lab_rotation = lab_rotation(&axis);
    let camera_from_lab = Isometry3::from_parts(
        Translation3::from(point_on_axis.coords),
        UnitQuaternion::from_rotation_matrix(&lab_rotation),
    );
    let lab_from_board = mean_lab_from_board(&camera_from_lab, &poses, table_angles_rad);

    let problem = TurntableProblem {
        model,
        board_points,
        views,
        table_angles_rad,
        camera_from_lab,
        board_reference: lab_from_board.rotation,
    };
    let t = lab_from_board.translation.vector;
    let start = DVector::from_vec(vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, t.x, t.y, t.z]);
    let solution = lm::minimise(&problem, start, &LmOptions::default()).map_err(|e| {
        CalibrationError::Degenerate(format!("the turntable model cannot be refined: {e}"))
    })?;
    let corners = (board_points.len() * views.len()) as f64;
    let rms_px = (solution.cost / corners).sqrt();
    if !solution.converged() {
        return Err(CalibrationError::DidNotConverge {
            iterations: solution.iterations,
            rms_px,
        });
    }
    let (camera_from_lab, lab_from_board) = problem.model_poses(&solution.parameters);

    let axis = camera_from_lab.rotation * Vector3::y();
    if axis.y > AXIS_DOWN_TOLERANCE {
        return Err(CalibrationError::AnglesClockwise { axis_down: axis.y });
    }
    let per_view_angle_residual_deg = (0..views.len())
        .map(|view| free_angle_residual(&problem, &camera_from_lab, &lab_from_board, view))
        .collect::<Result<Vec<f64>, CalibrationError>>()?;
    let rms_deg = (per_view_angle_residual_deg
        .iter()
        .map(|r| r * r)
        .sum::<f64>()
        / views.len() as f64)
        .sqrt();
    let axis = gauge_fixed_axis(
        &camera_from_lab,
        &lab_from_board,
        board_points,
        table_angles_rad,
        rms_deg,
    );
    Ok(TurntableCalibration {
        axis,
        camera_from_board_at_zero: camera_from_lab * lab_from_board,
        rms_px,
        per_view_angle_residual_deg,
    })
}

/// Arc covered by the angles on the circle: a full turn minus the largest gap between them.
fn angular_coverage(angles_rad: &[f64]) -> f64 {
    let mut wrapped: Vec<f64> = angles_rad.iter().map(|a| a.rem_euclid(TAU)).collect();
    wrapped.sort_by(f64::total_cmp);
    let mut largest_gap = wrapped[0] + TAU - wrapped[wrapped.len() - 1];
    for pair in wrapped.windows(2) {
        largest_gap = largest_gap.max(pair[1] - pair[0]);
    }
    TAU - largest_gap
}

/// An angle wrapped to (−π, π].
fn wrap_angle(angle: f64) -> f64 {
    let wrapped = angle.rem_euclid(TAU);
    if wrapped > PI { wrapped - TAU } else { wrapped }
}

/// The axis direction from the relative rotations of every pair of views, each oriented so
/// its commanded angle difference is a right-handed turn about it.
fn initial_axis(
    poses: &[Isometry3<f64>],
    table_angles_rad: &[f64],
) -> Result<Vector3<f64>, CalibrationError> {
    let mut sum = Vector3::zeros();
    for j in 0..poses.len() {
        for k in j + 1..poses.len() {
            let commanded = wrap_angle(table_angles_rad[k] - table_angles_rad[j]);
            if commanded.abs() < MIN_PAIR_ROTATION_RAD
                || commanded.abs() > PI - MIN_PAIR_ROTATION_RAD
            {
                continue;
            }
            // x_cam(k) = M · x_cam(j): a turn about the axis (in the camera frame) by the
            // commanded difference.
            let relative = poses[k].rotation * poses[j].rotation.inverse();
            let Some((direction, angle)) = relative.axis_angle() else {
                continue;
            };
            // Weight by sin of the angle: small turns and near half turns fix the direction
            // worst.
            sum += direction.into_inner() * commanded.signum() * angle.sin().abs();
        }
    }
    let norm = sum.norm();
    if !(norm.is_finite() && norm > 1e-9) {
        return Err(CalibrationError::Degenerate(
            "the board does not turn between the views: no turntable axis can be fitted".into(),
        ));
    }
    Ok(sum / norm)
}

/// A point on the axis (camera frame): `(I − M_k)·c = t_k − M_k·t_0` for every view k against
/// view 0 in least squares, plus one row that picks, along the axis, the level of the board's
/// centroid (the system itself is blind along the axis).
fn initial_point_on_axis(
    poses: &[Isometry3<f64>],
    axis: &Vector3<f64>,
    board_points: &[Point3<f64>],
) -> Result<Point3<f64>, CalibrationError> {
    let reference = &poses[0];
    let rows = 3 * (poses.len() - 1) + 1;
    let mut a = DMatrix::zeros(rows, 3);
    let mut b = DVector::zeros(rows);
    for (i, pose) in poses[1..].iter().enumerate() {
        let relative = (pose.rotation * reference.rotation.inverse()).to_rotation_matrix();
        let lhs = Matrix3::identity() - relative.matrix();
        let rhs = pose.translation.vector - relative * reference.translation.vector;
        a.view_mut((3 * i, 0), (3, 3)).copy_from(&lhs);
        b.rows_mut(3 * i, 3).copy_from(&rhs);
    }
    let centroid = board_centroid(board_points);
    let level = axis.dot(&(reference * centroid).coords);
    a.row_mut(rows - 1).copy_from(&axis.transpose());
    b[rows - 1] = level;
    let solution = a.svd(true, true).solve(&b, 1e-12).map_err(|e| {
        CalibrationError::Degenerate(format!("no point on the axis fits the poses: {e}"))
    })?;
    Ok(Point3::new(solution[0], solution[1], solution[2]))
}

fn board_centroid(board_points: &[Point3<f64>]) -> Point3<f64> {
    Point3::from(
        board_points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / board_points.len() as f64,
    )
}

/// The world frame's axes in the camera frame: +Y along `axis`, +X the unit vector orthogonal
/// to it closest to the camera's +x (its +z when the axis runs along the camera's x).
fn lab_rotation(axis: &Vector3<f64>) -> Rotation3<f64> {
    let y = axis.normalize();
    let x_guess = Vector3::x() - y * y.x;
    let x = if x_guess.norm() > 1e-6 {
        x_guess.normalize()
    } else {
        (Vector3::z() - y * y.z).normalize()
    };
    let z = x.cross(&y);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

fn table_rotation(angle_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle_rad),
    )
}

/// `lab_from_board` averaged over the views: `Ry(−θ_k)·lab_from_camera·camera_from_board_k`.
fn mean_lab_from_board(
    camera_from_lab: &Isometry3<f64>,
    poses: &[Isometry3<f64>],
    table_angles_rad: &[f64],
) -> Isometry3<f64> {
    let estimates: Vec<Isometry3<f64>> = poses
        .iter()
        .zip(table_angles_rad)
        .map(|(pose, angle)| table_rotation(*angle).inverse() * camera_from_lab.inverse() * pose)
        .collect();
    let first = estimates[0].rotation;
    let mut quaternion_sum = nalgebra::Vector4::zeros();
    let mut translation_sum = Vector3::zeros();
    for estimate in &estimates {
        let q = estimate.rotation.into_inner().coords;
        // q and −q are the same rotation: align signs before averaging.
        let sign = if q.dot(&first.coords) < 0.0 {
            -1.0
        } else {
            1.0
        };
        quaternion_sum += q * sign;
        translation_sum += estimate.translation.vector;
    }
    let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(quaternion_sum));
    Isometry3::from_parts(
        Translation3::from(translation_sum / estimates.len() as f64),
        rotation,
    )
}

/// The constrained model as least squares. Parameters: α, β (turn of the lab frame about its
/// own x and z), dx, dz (shift of the lab origin along its own x and z), then 6 for
/// `lab_from_board` (rotation vector on its reference rotation, translation). A turn about the
/// lab's y or a shift along it commutes with the table's rotation and could be absorbed by
/// `lab_from_board`; leaving those out removes the gauge freedom from the problem.
struct TurntableProblem<'a> {
    model: &'a CameraModel,
    board_points: &'a [Point3<f64>],
    views: &'a [Vec<Point2<f64>>],
    table_angles_rad: &'a [f64],
    camera_from_lab: Isometry3<f64>,
    board_reference: UnitQuaternion<f64>,
}

impl TurntableProblem<'_> {
    fn model_poses(&self, p: &DVector<f64>) -> (Isometry3<f64>, Isometry3<f64>) {
        let adjustment = Isometry3::from_parts(
            Translation3::new(p[2], 0.0, p[3]),
            UnitQuaternion::from_scaled_axis(Vector3::new(p[0], 0.0, p[1])),
        );
        let lab_from_board = pose_from_parameters(&p.as_slice()[4..10], &self.board_reference);
        (self.camera_from_lab * adjustment, lab_from_board)
    }

    fn rows(&self, view: usize) -> std::ops::Range<usize> {
        let length = 2 * self.board_points.len();
        view * length..(view + 1) * length
    }
}

impl LeastSquaresProblem for TurntableProblem<'_> {
    fn residual_count(&self) -> usize {
        2 * self.board_points.len() * self.views.len()
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        let (camera_from_lab, lab_from_board) = self.model_poses(parameters);
        (0..self.views.len()).all(|view| {
            let pose =
                camera_from_lab * table_rotation(self.table_angles_rad[view]) * lab_from_board;
            reprojection_residuals(
                self.model,
                &pose,
                self.board_points,
                &self.views[view],
                &mut residuals.as_mut_slice()[self.rows(view)],
            )
        })
    }
}

/// One view's table angle, free, with the rest of the model fixed.
struct FreeAngleProblem<'a> {
    model: &'a CameraModel,
    board_points: &'a [Point3<f64>],
    image_points: &'a [Point2<f64>],
    camera_from_lab: Isometry3<f64>,
    lab_from_board: Isometry3<f64>,
}

impl LeastSquaresProblem for FreeAngleProblem<'_> {
    fn residual_count(&self) -> usize {
        2 * self.board_points.len()
    }

    fn residuals(&self, parameters: &DVector<f64>, residuals: &mut DVector<f64>) -> bool {
        let pose = self.camera_from_lab * table_rotation(parameters[0]) * self.lab_from_board;
        reprojection_residuals(
            self.model,
            &pose,
            self.board_points,
            self.image_points,
            residuals.as_mut_slice(),
        )
    }
}

/// The best angle for one view alone minus its commanded angle, degrees.
fn free_angle_residual(
    problem: &TurntableProblem,
    camera_from_lab: &Isometry3<f64>,
    lab_from_board: &Isometry3<f64>,
    view: usize,
) -> Result<f64, CalibrationError> {
    let commanded = problem.table_angles_rad[view];
    let free = FreeAngleProblem {
        model: problem.model,
        board_points: problem.board_points,
        image_points: &problem.views[view],
        camera_from_lab: *camera_from_lab,
        lab_from_board: *lab_from_board,
    };
    let solution = lm::minimise(
        &free,
        DVector::from_element(1, commanded),
        &LmOptions::default(),
    )
    .map_err(|e| {
        CalibrationError::Degenerate(format!("view {view}: its free table angle fails: {e}"))
    })?;
    Ok(wrap_angle(solution.parameters[0] - commanded).to_degrees())
}

/// The fitted axis in the documented gauge: origin on the axis nearest the board's mean
/// centroid, +X nearest the camera's +x, no angle offset.
fn gauge_fixed_axis(
    camera_from_lab: &Isometry3<f64>,
    lab_from_board: &Isometry3<f64>,
    board_points: &[Point3<f64>],
    table_angles_rad: &[f64],
    rms_deg: f64,
) -> TurntableAxis {
    let axis = camera_from_lab.rotation * Vector3::y();
    let centroid = board_centroid(board_points);
    let mean_centroid = table_angles_rad
        .iter()
        .map(|angle| (camera_from_lab * table_rotation(*angle) * lab_from_board * centroid).coords)
        .sum::<Vector3<f64>>()
        / table_angles_rad.len() as f64;
    let on_axis = camera_from_lab.translation.vector;
    let origin = on_axis + axis * axis.dot(&(mean_centroid - on_axis));
    let rotation = lab_rotation(&axis);
    TurntableAxis {
        axis,
        origin: Point3::from(origin),
        zero_direction: rotation * Vector3::x(),
        angle_offset_rad: 0.0,
        rms_deg: Some(rms_deg),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intrinsics::test_support::*;

    /// A turntable seen by the test camera from 35° above the table, 550 mm from the axis,
    /// slightly rolled, with a board lying flat on the table off the axis.
    struct Rig {
        camera_from_lab: Isometry3<f64>,
        lab_from_board: Isometry3<f64>,
    }

    fn rig() -> Rig {
        let elevation = 35f64.to_radians();
        let distance = 550.0;
        // Camera position in the lab, looking at a point 20 mm above the axis's origin.
        let position = Vector3::new(
            30.0,
            distance * elevation.sin(),
            -distance * elevation.cos(),
        );
        let target = Vector3::new(0.0, 20.0, 0.0);
        let forward = (target - position).normalize();
        let down = (-Vector3::y() - forward * forward.dot(&-Vector3::y())).normalize();
        let right = down.cross(&forward);
        let lab_from_camera_rotation =
            Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]))
                * Rotation3::from_axis_angle(&Vector3::z_axis(), 2f64.to_radians());
        let lab_from_camera = Isometry3::from_parts(
            Translation3::from(position),
            UnitQuaternion::from_rotation_matrix(&lab_from_camera_rotation),
        );
        // Board face up (its z, into the board, points down), centred 15 mm off the axis.
        let board_rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
            Vector3::x(),
            Vector3::z(),
            -Vector3::y(),
        ]));
        let board_centre = Vector3::new(15.0, 5.0, -10.0);
        let centroid = Vector3::new(120.0, 75.0, 0.0);
        let lab_from_board = Isometry3::from_parts(
            Translation3::from(board_centre - board_rotation * centroid),
            UnitQuaternion::from_rotation_matrix(&board_rotation),
        );
        Rig {
            camera_from_lab: lab_from_camera.inverse(),
            lab_from_board,
        }
    }

    fn true_pose(rig: &Rig, angle: f64) -> Isometry3<f64> {
        rig.camera_from_lab * table_rotation(angle) * rig.lab_from_board
    }

    /// Twelve angles 30° apart starting at 10°: 330° of coverage.
    fn angles() -> Vec<f64> {
        (0..12)
            .map(|k| (10.0 + 30.0 * k as f64).to_radians())
            .collect()
    }

    fn turntable_views(
        rig: &Rig,
        angles: &[f64],
        sigma_px: f64,
        seed: u64,
    ) -> Vec<Vec<Point2<f64>>> {
        let (camera, board) = (true_camera(), board());
        let mut rng = rng(seed);
        angles
            .iter()
            .map(|angle| {
                let mut pixels = project_view(&camera, &board, &true_pose(rig, *angle))
                    .expect("the board stays in view at every angle");
                add_noise(&mut rng, &mut pixels, sigma_px);
                pixels
            })
            .collect()
    }

    /// Distance from a point to the line through `on_line` along unit `direction`.
    fn distance_to_line(
        point: &Point3<f64>,
        on_line: &Vector3<f64>,
        direction: &Vector3<f64>,
    ) -> f64 {
        let offset = point.coords - on_line;
        (offset - direction * direction.dot(&offset)).norm()
    }

    #[test]
    fn twelve_noisy_views_fix_the_axis_within_a_tenth_of_a_degree() {
        let rig = rig();
        let angles = angles();
        let views = turntable_views(&rig, &angles, 0.1, 1);
        let fit = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap();
        let true_axis = rig.camera_from_lab.rotation * Vector3::y();
        let true_point = rig.camera_from_lab.translation.vector;
        let axis_error_deg = fit.axis.axis.angle(&true_axis).to_degrees();
        let point_error_mm = distance_to_line(&fit.axis.origin, &true_point, &true_axis);
        let worst_angle = fit
            .per_view_angle_residual_deg
            .iter()
            .fold(0.0f64, |m, r| m.max(r.abs()));
        eprintln!(
            "axis error {axis_error_deg:.4}°, origin {point_error_mm:.3} mm off the axis, \
             angle residuals RMS {:.4}° (worst {worst_angle:.4}°), {:.4} px RMS",
            fit.axis.rms_deg.unwrap(),
            fit.rms_px
        );
        assert!(axis_error_deg < 0.1, "axis error {axis_error_deg}°");
        assert!(
            point_error_mm < 0.5,
            "origin {point_error_mm} mm off the true axis"
        );
        assert!(worst_angle < 0.05, "{:?}", fit.per_view_angle_residual_deg);
        assert!(
            (fit.rms_px / (0.1 * std::f64::consts::SQRT_2) - 1.0).abs() < 0.1,
            "{}",
            fit.rms_px
        );
        // The axis points up: against the image's y for a camera above the table.
        assert!(fit.axis.axis.y < -0.5, "{:?}", fit.axis.axis);
        // Gauge: origin level with the board's centroid (5 mm above the lab origin, on the
        // axis), +X orthogonal to the axis and near the camera's +x, no offset.
        let true_origin = rig.camera_from_lab * Point3::new(0.0, 5.0, 0.0);
        assert!(
            (fit.axis.origin - true_origin).norm() < 0.5,
            "{:?}",
            fit.axis.origin
        );
        assert!(fit.axis.zero_direction.dot(&fit.axis.axis).abs() < 1e-12);
        assert!(fit.axis.zero_direction.x > 0.9);
        assert_eq!(fit.axis.angle_offset_rad, 0.0);
    }

    #[test]
    fn the_fitted_axis_predicts_the_board_at_angles_it_never_saw() {
        let rig = rig();
        let angles = angles();
        let views = turntable_views(&rig, &angles, 0.1, 2);
        let fit = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap();
        // The board in the world frame the axis defines.
        let world_from_board =
            fit.axis.camera_from_world(0.0).inverse() * fit.camera_from_board_at_zero;
        let camera = true_camera();
        for angle_deg in [-35.0f64, 25.0, 100.0, 197.0, 352.0] {
            let angle = angle_deg.to_radians();
            let predicted = fit.axis.camera_from_world(angle) * world_from_board;
            let truth = true_pose(&rig, angle);
            for corner in board() {
                let (p, t) = (predicted * corner, truth * corner);
                assert!(
                    (p - t).norm() < 0.5,
                    "{angle_deg}°: corner {corner:?} off by {} mm",
                    (p - t).norm()
                );
                let pixel_error =
                    (camera.project(&p).unwrap() - camera.project(&t).unwrap()).norm();
                assert!(pixel_error < 0.2, "{angle_deg}°: {pixel_error} px");
            }
        }
    }

    #[test]
    fn noiseless_views_give_the_axis_exactly() {
        let rig = rig();
        let angles = angles();
        let views = turntable_views(&rig, &angles, 0.0, 3);
        let fit = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap();
        let true_axis = rig.camera_from_lab.rotation * Vector3::y();
        assert!(fit.axis.axis.angle(&true_axis) < 1e-8);
        let true_origin = rig.camera_from_lab * Point3::new(0.0, 5.0, 0.0);
        assert!((fit.axis.origin - true_origin).norm() < 1e-6);
        assert!(fit.rms_px < 1e-6);
        assert!(fit.axis.rms_deg.unwrap() < 1e-6);
    }

    #[test]
    fn angles_of_the_wrong_sign_are_refused_with_the_remedy() {
        let rig = rig();
        let angles = angles();
        let views = turntable_views(&rig, &angles, 0.1, 4);
        let negated: Vec<f64> = angles.iter().map(|a| -a).collect();
        let error = calibrate_turntable(&true_camera(), &board(), &views, &negated).unwrap_err();
        assert!(
            matches!(error, CalibrationError::AnglesClockwise { .. }),
            "{error}"
        );
        assert!(error.to_string().contains("negate the angles"), "{error}");
    }

    #[test]
    fn a_small_arc_of_angles_is_refused() {
        let rig = rig();
        let angles: Vec<f64> = (0..5).map(|k| (10.0 * k as f64).to_radians()).collect();
        let views = turntable_views(&rig, &angles, 0.1, 5);
        let error = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap_err();
        let CalibrationError::AngleSpanTooSmall { span_deg, .. } = error else {
            panic!("{error}");
        };
        assert!((span_deg - 40.0).abs() < 1e-9);
    }

    #[test]
    fn an_arc_across_zero_counts_as_one_arc() {
        // 300°, 330°, 0°, 30°: 90° of coverage, not 330° or 30°.
        let angles: Vec<f64> = [300.0f64, 330.0, 0.0, 30.0]
            .iter()
            .map(|a| a.to_radians())
            .collect();
        assert!((angular_coverage(&angles).to_degrees() - 90.0).abs() < 1e-9);
        let rig = rig();
        let views = turntable_views(&rig, &angles, 0.1, 6);
        let fit = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap();
        let true_axis = rig.camera_from_lab.rotation * Vector3::y();
        assert!(fit.axis.axis.angle(&true_axis).to_degrees() < 0.5);
    }

    #[test]
    fn one_angle_per_view_is_required() {
        let rig = rig();
        let angles = angles();
        let views = turntable_views(&rig, &angles, 0.1, 7);
        let error =
            calibrate_turntable(&true_camera(), &board(), &views, &angles[..11]).unwrap_err();
        assert_eq!(
            error,
            CalibrationError::AngleCountMismatch {
                views: 12,
                angles: 11
            }
        );
    }

    #[test]
    fn a_mistyped_angle_shows_in_its_residual() {
        let rig = rig();
        let mut angles = angles();
        let views = turntable_views(&rig, &angles, 0.1, 8);
        angles[5] += 2f64.to_radians();
        let fit = calibrate_turntable(&true_camera(), &board(), &views, &angles).unwrap();
        let residuals = &fit.per_view_angle_residual_deg;
        let worst = (0..residuals.len())
            .max_by(|&i, &j| residuals[i].abs().total_cmp(&residuals[j].abs()))
            .unwrap();
        assert_eq!(worst, 5, "{residuals:?}");
        assert!(residuals[5] < -1.0, "{residuals:?}");
    }
}
