//! Board poses a camera calibration wants: tilted, rolled, at several distances, and placed in
//! turn over the whole image, every one keeping the whole board in view.

use super::board::ChessboardTarget;
use calibration::CameraModel;
use nalgebra::{Isometry3, Point2, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::TAU;

/// Generated board poses keep every point of the board (margin included) this far inside the
/// image, so blur and antialiasing never reach the border.
const POSE_IMAGE_MARGIN_PX: f64 = 4.0;

/// Tilt of generated board poses, degrees: enough for Zhang's method to separate focal length
/// from distance, no more than a corner detector still handles.
const POSE_TILT_DEG: (f64, f64) = (5.0, 45.0);

/// In-plane rotation of generated board poses, degrees either way.
const POSE_ROLL_DEG: f64 = 20.0;

/// Share of the image width a generated board spans (before tilt), smallest and largest.
const POSE_FILL: (f64, f64) = (0.35, 0.75);

/// Generated poses look at the board no more obliquely than this (degrees between the view ray
/// and the board normal), beyond which the squares shrink to slivers.
const POSE_MAX_VIEW_ANGLE_DEG: f64 = 65.0;

/// Attempts per generated pose before giving up on its image cell.
const POSE_ATTEMPTS: usize = 400;

/// `count` board poses (`camera_from_board`, reproducible for a `seed`) that keep the whole
/// board, margin included, inside the image: tilted 5–45° about axes in every direction, rolled
/// up to ±20° in the image plane, at distances where the board spans 35–75 % of the image width,
/// and placed in turn at the centre, the edges and the corners of the image so the poses
/// together cover all of it (what a calibration needs to pin down distortion).
///
/// # Panics
/// When the board cannot fit in the image at all (a board far too large for the camera).
pub fn random_board_poses(
    camera: &CameraModel,
    target: &ChessboardTarget,
    count: usize,
    seed: u64,
) -> Vec<Isometry3<f64>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let outline = target.outline_points(12);
    let (board_width, board_height) = target.size_mm();
    let (width, height) = (camera.width as f64, camera.height as f64);
    let k = &camera.intrinsics;
    // Image cells visited in turn: centre, then corners and edges.
    const CELLS: [(f64, f64); 9] = [
        (0.5, 0.5),
        (0.0, 0.0),
        (1.0, 1.0),
        (1.0, 0.0),
        (0.0, 1.0),
        (0.5, 0.0),
        (1.0, 0.5),
        (0.5, 1.0),
        (0.0, 0.5),
    ];
    let mut poses = Vec::with_capacity(count);
    for index in 0..count {
        let (cell_u, cell_v) = CELLS[index % CELLS.len()];
        let pose = (0..POSE_ATTEMPTS).find_map(|attempt| {
            // Later attempts shrink the board in the image so that hard cells still fill.
            let shrink = 1.0 - 0.6 * attempt as f64 / POSE_ATTEMPTS as f64;
            let fill = rng.random_range(POSE_FILL.0..POSE_FILL.1) * shrink;
            let tilt = rng
                .random_range(POSE_TILT_DEG.0..POSE_TILT_DEG.1)
                .to_radians();
            let tilt_axis_angle = rng.random_range(0.0..TAU);
            let roll = rng.random_range(-POSE_ROLL_DEG..POSE_ROLL_DEG).to_radians();
            let jitter_u: f64 = rng.random_range(-0.08..0.08);
            let jitter_v: f64 = rng.random_range(-0.08..0.08);
            // Distance at which the untilted board spans `fill` of the width (and fits the height).
            let distance =
                (k.fx * board_width / (fill * width)).max(k.fy * board_height / (fill * height));
            let half_u = k.fx * board_width / distance / 2.0;
            let half_v = k.fy * board_height / distance / 2.0;
            let u =
                half_u + ((cell_u + jitter_u).clamp(0.0, 1.0)) * (width - 2.0 * half_u).max(0.0);
            let v =
                half_v + ((cell_v + jitter_v).clamp(0.0, 1.0)) * (height - 2.0 * half_v).max(0.0);
            let axis = Unit::new_normalize(Vector3::new(
                tilt_axis_angle.cos(),
                tilt_axis_angle.sin(),
                0.0,
            ));
            let rotation = UnitQuaternion::from_axis_angle(&axis, tilt)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
            let ray = camera.ray(&Point2::new(u - 0.5, v - 0.5));
            let centre_in_camera = Point3::from(ray.into_inner() * (distance / ray.z));
            let translation = centre_in_camera - rotation * target.centre();
            let pose = Isometry3::from_parts(Translation3::from(translation), rotation);
            board_pose_is_usable(camera, &pose, &outline).then_some(pose)
        });
        match pose {
            Some(pose) => poses.push(pose),
            None => panic!(
                "random_board_poses: a {}×{} board of {} mm squares does not fit a {}×{} image",
                target.columns, target.rows, target.square_mm, camera.width, camera.height
            ),
        }
    }
    poses
}

/// Whether the whole board outline projects inside the image (with margin) and the printed face
/// is seen not too obliquely.
fn board_pose_is_usable(
    camera: &CameraModel,
    camera_from_board: &Isometry3<f64>,
    outline: &[Point3<f64>],
) -> bool {
    let normal = camera_from_board.rotation * Vector3::z();
    let centre = camera_from_board.translation.vector;
    // The printed face (board −z) must face the camera: board +z points away from it.
    let cos_view = normal.dot(&centre.normalize());
    if cos_view < POSE_MAX_VIEW_ANGLE_DEG.to_radians().cos() {
        return false;
    }
    let (w, h) = (camera.width as f64, camera.height as f64);
    outline.iter().all(|p| {
        camera.project(&(camera_from_board * p)).is_some_and(|px| {
            px.x >= POSE_IMAGE_MARGIN_PX - 0.5
                && px.y >= POSE_IMAGE_MARGIN_PX - 0.5
                && px.x <= w - 0.5 - POSE_IMAGE_MARGIN_PX
                && px.y <= h - 0.5 - POSE_IMAGE_MARGIN_PX
        })
    })
}
