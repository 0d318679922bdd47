//! A user calibrates with a ChArUco board (7×5 squares of 30 mm, 22 mm markers of 5×5_100,
//! as `--board charuco --squares 7x5 --square 30 --marker 22 --dictionary 5x5_100` would
//! give) held at angles up to ~50°, sometimes blurred, noisy or partly covered by a hand: every
//! corner whose two markers are visible comes back with its id and sub-pixel accurate, no id is
//! ever wrong, images without the board give nothing, and the camera calibrates from the
//! partial views.

mod support;

use std::collections::HashSet;

use calibration::aruco::{Dictionary, DictionaryName};
use calibration::aruco_detect::detect_markers;
use calibration::charuco::{CharucoBoard, CharucoDetection, detect_charuco};
use calibration::intrinsics::{BoardView, IntrinsicsOptions, calibrate_camera_from_views};
use calibration::{CameraModel, Distortion};
use nalgebra::Point2;
use support::charuco_render::{Look, Print, Scene, noise_image, render};

const WIDTH: u32 = 960;
const HEIGHT: u32 = 720;

/// A detected marker's corners must lie this close to the truth, px: farther is a wrong
/// detection, whatever its id.
const MAX_MARKER_CORNER_ERROR_PX: f64 = 1.0;

/// A returned ChArUco corner must lie this close to the truth of its id, px.
const MAX_CORNER_ERROR_PX: f64 = 0.3;

/// Margin around the occluder inside which a corner or marker does not count as visible, px:
/// the refinement window and the blur reach that far.
const OCCLUDER_MARGIN_PX: f64 = 8.0;

fn board() -> CharucoBoard {
    CharucoBoard::new(7, 5, 30.0, 22.0, DictionaryName::Aruco5x5_100).unwrap()
}

fn camera() -> CameraModel {
    CameraModel::pinhole(WIDTH, HEIGHT, 60f64.to_radians())
}

/// Poses (roll, tilt about x, tilt about y) from frontal to ~50° off-axis.
const POSES: [(f64, f64, f64); 5] = [
    (5.0, 0.0, 0.0),
    (-10.0, 30.0, 0.0),
    (20.0, 0.0, 45.0),
    (0.0, 35.0, -35.0),
    (-15.0, -50.0, 0.0),
];

/// Poses tilted 55–60° off-axis (the angle between the board's normal and the optical axis),
/// about x, y and between them.
const STEEP_POSES: [(f64, f64, f64); 5] = [
    (10.0, 55.0, 0.0),
    (-5.0, 0.0, 58.0),
    (0.0, 43.0, -43.0),
    (20.0, -60.0, 0.0),
    (-10.0, 0.0, -60.0),
];

/// What the test knows is visible in a rendered view.
struct Truth {
    markers: HashSet<usize>,
    corners: HashSet<usize>,
}

fn distance_to_rectangle(p: Point2<f64>, (x0, y0, x1, y1): (f64, f64, f64, f64)) -> f64 {
    let dx = (x0 - p.x).max(p.x - x1).max(0.0);
    let dy = (y0 - p.y).max(p.y - y1).max(0.0);
    dx.hypot(dy)
}

fn inside_image(p: Point2<f64>, margin: f64) -> bool {
    p.x >= margin
        && p.y >= margin
        && p.x <= WIDTH as f64 - 1.0 - margin
        && p.y <= HEIGHT as f64 - 1.0 - margin
}

fn truth(scene: &Scene, look: &Look) -> Truth {
    let board = &scene.board;
    let clear = |p: Point2<f64>| {
        inside_image(p, OCCLUDER_MARGIN_PX)
            && look
                .occluder
                .is_none_or(|r| distance_to_rectangle(p, r) > OCCLUDER_MARGIN_PX)
    };
    let markers: HashSet<usize> = (0..board.marker_count())
        .filter(|&id| {
            let corners = board.marker_corners(id).unwrap();
            // The whole marker, sampled along its outline and inside, must be clear.
            (0..=8).all(|a| {
                (0..=8).all(|b| {
                    let (u, v) = (a as f64 / 8.0, b as f64 / 8.0);
                    let p = corners[0].coords * (1.0 - u) * (1.0 - v)
                        + corners[1].coords * u * (1.0 - v)
                        + corners[2].coords * u * v
                        + corners[3].coords * (1.0 - u) * v;
                    clear(scene.project(&p.into()).unwrap())
                })
            })
        })
        .collect();
    let corners = (0..board.corner_count())
        .filter(|&id| {
            let [a, b] = board.adjacent_markers(id).unwrap();
            markers.contains(&a)
                && markers.contains(&b)
                && clear(scene.project(&board.corner_point(id).unwrap()).unwrap())
        })
        .collect();
    Truth { markers, corners }
}

/// Detection figures of one condition over all poses.
#[derive(Default)]
struct Tally {
    markers_found: usize,
    markers_visible: usize,
    corners_found: usize,
    corners_visible: usize,
    errors_px: Vec<f64>,
}

impl Tally {
    fn mean(&self) -> f64 {
        self.errors_px.iter().sum::<f64>() / self.errors_px.len().max(1) as f64
    }
    fn max(&self) -> f64 {
        self.errors_px.iter().copied().fold(0.0, f64::max)
    }
}

/// Detects the board in one rendered view, checks it against the truth (panicking with the
/// condition's name on any failure) and adds the figures to `tally`.
fn check_view(name: &str, scene: &Scene, look: Look, tally: &mut Tally) -> CharucoDetection {
    let image = render(scene, look);
    let detection = detect_charuco(&image, &scene.board);
    let truth = truth(scene, &look);
    let board = &scene.board;
    for marker in &detection.markers {
        assert!(
            marker.id < board.marker_count(),
            "{name}: marker id {}",
            marker.id
        );
        let expected = board.marker_corners(marker.id).unwrap();
        for (found, truth) in marker.corners.iter().zip(&expected) {
            let error = (found - scene.project(truth).unwrap()).norm();
            assert!(
                error < MAX_MARKER_CORNER_ERROR_PX,
                "{name}: marker {} corner off by {error:.2} px (a false id)",
                marker.id
            );
        }
    }
    let found_markers: HashSet<usize> = detection.markers.iter().map(|m| m.id).collect();
    let missed: Vec<_> = truth.markers.difference(&found_markers).collect();
    assert!(
        missed.is_empty(),
        "{name}: visible markers {missed:?} not found"
    );
    for corner in &detection.corners {
        let expected = scene
            .project(&board.corner_point(corner.id).unwrap())
            .unwrap();
        let error = (corner.position - expected).norm();
        assert!(
            error < MAX_CORNER_ERROR_PX,
            "{name}: corner {} off by {error:.3} px",
            corner.id
        );
        tally.errors_px.push(error);
    }
    let found_corners: HashSet<usize> = detection.corners.iter().map(|c| c.id).collect();
    let missed: Vec<_> = truth.corners.difference(&found_corners).collect();
    assert!(
        missed.is_empty(),
        "{name}: visible corners {missed:?} not found"
    );
    tally.markers_found += found_markers.len();
    tally.markers_visible += truth.markers.len();
    tally.corners_found += found_corners.len();
    tally.corners_visible += truth.corners.len();
    detection
}

/// A rectangle over the middle third of the board's image and beyond its top: it cuts some
/// markers, hides others, leaves the rest whole.
fn occluder_over(scene: &Scene) -> (f64, f64, f64, f64) {
    let (sx, sy) = scene.board.squares();
    let s = scene.board.square_mm();
    let outline: Vec<Point2<f64>> = [
        (0.0, 0.0),
        (sx as f64, 0.0),
        (sx as f64, sy as f64),
        (0.0, sy as f64),
    ]
    .iter()
    .map(|&(x, y)| {
        scene
            .project(&nalgebra::Point3::new(x * s, y * s, 0.0))
            .unwrap()
    })
    .collect();
    let (x_min, x_max) = outline
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.x), b.max(p.x))
        });
    let (y_min, y_max) = outline
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.y), b.max(p.y))
        });
    let (w, h) = (x_max - x_min, y_max - y_min);
    (
        x_min + 0.4 * w,
        y_min - 20.0,
        x_min + 0.62 * w,
        y_min + 0.7 * h,
    )
}

#[test]
fn rendered_boards_give_every_visible_corner_with_its_id_under_tilt_blur_noise_and_occlusion() {
    /// A condition: its name, its poses, whether the desk behind is cluttered, and its look.
    type Condition = (
        &'static str,
        &'static [(f64, f64, f64)],
        bool,
        fn(&Scene, u64) -> Look,
    );
    let conditions: [Condition; 9] = [
        ("clean", &POSES, false, |_, _| Look::default()),
        ("tilt 55–60°", &STEEP_POSES, false, |_, _| {
            Look::default()
        }),
        ("blur σ 1.5 px", &POSES, false, |_, _| Look {
            blur_sigma_px: 1.5,
            ..Look::default()
        }),
        ("noise σ 0.03", &POSES, false, |_, seed| Look {
            noise_sigma: 0.03,
            seed,
            ..Look::default()
        }),
        ("blur 1.0 + noise 0.02", &POSES, false, |_, seed| Look {
            blur_sigma_px: 1.0,
            noise_sigma: 0.02,
            seed,
            ..Look::default()
        }),
        ("occluded", &POSES, false, |scene, _| Look {
            occluder: Some(occluder_over(scene)),
            ..Look::default()
        }),
        (
            "occluded + blur 1.0 + noise 0.02",
            &POSES,
            false,
            |scene, seed| Look {
                blur_sigma_px: 1.0,
                noise_sigma: 0.02,
                occluder: Some(occluder_over(scene)),
                seed,
            },
        ),
        ("clutter with decoy markers", &POSES, true, |_, _| {
            Look::default()
        }),
        (
            "all: clutter, blur 1.0, noise 0.02, occluded",
            &POSES,
            true,
            |scene, seed| Look {
                blur_sigma_px: 1.0,
                noise_sigma: 0.02,
                occluder: Some(occluder_over(scene)),
                seed,
            },
        ),
    ];
    let other = Dictionary::predefined(DictionaryName::Aruco4x4_50).unwrap();
    let mut decoys_seen = 0;
    let mut rows = Vec::new();
    for (name, poses, clutter, look) in conditions {
        let mut tally = Tally::default();
        for (k, &pose) in poses.iter().enumerate() {
            let mut scene = Scene::new(camera(), board(), pose, 420.0, (0.0, 0.0));
            if clutter {
                scene = scene.with_clutter(100 + k as u64, &other);
            }
            let label = format!("{name}, pose {pose:?}");
            let look = look(&scene, k as u64 + 1);
            check_view(&label, &scene, look, &mut tally);
            if clutter {
                // The decoys are there to be seen: the marker detector finds some of them, and
                // check_view has shown none reached the board's detection.
                let image = render(&scene, look);
                decoys_seen += detect_markers(&image, scene.board.dictionary())
                    .iter()
                    .filter(|m| m.id >= scene.board.marker_count())
                    .count();
            }
        }
        rows.push((name, tally));
    }
    eprintln!(
        "\n{:<50} {:>15} {:>15} {:>10} {:>10}",
        "condition (5 poses, 0–50° tilt unless said)",
        "markers f/v",
        "corners f/v",
        "mean px",
        "max px"
    );
    for (name, t) in &rows {
        eprintln!(
            "{:<50} {:>15} {:>15} {:>10.3} {:>10.3}",
            name,
            format!("{}/{}", t.markers_found, t.markers_visible),
            format!("{}/{}", t.corners_found, t.corners_visible),
            t.mean(),
            t.max()
        );
    }
    // The occluder must really have hidden something, or the occlusion rows prove nothing.
    let clean = &rows[0].1;
    let occluded = &rows[5].1;
    assert!(occluded.corners_visible < clean.corners_visible);
    assert!(occluded.corners_visible > clean.corners_visible / 3);
    eprintln!("decoy markers of the board's dictionary seen in the clutter: {decoys_seen}");
    assert!(decoys_seen > 0, "the clutter rows had no decoy to resist");
}

#[test]
fn images_without_the_board_give_no_markers_and_no_corners() {
    let mut images = Vec::new();
    for pose in [(0.0, 0.0, 0.0), (10.0, 30.0, 20.0)] {
        let mut scene = Scene::new(camera(), board(), pose, 420.0, (0.0, 0.0));
        scene.print = Print::PlainChessboard;
        images.push(("plain chessboard", render(&scene, Look::default())));
        images.push((
            "plain chessboard, noisy",
            render(
                &scene,
                Look {
                    noise_sigma: 0.03,
                    seed: 9,
                    ..Look::default()
                },
            ),
        ));
    }
    images.push(("uniform noise", noise_image(WIDTH, HEIGHT, 3)));
    for (name, image) in &images {
        for dictionary in [
            DictionaryName::Aruco4x4_50,
            DictionaryName::Aruco5x5_100,
            DictionaryName::Aruco6x6_250,
        ] {
            let dictionary = Dictionary::predefined(dictionary).unwrap();
            let markers = detect_markers(image, &dictionary);
            assert!(
                markers.is_empty(),
                "{name}: {} markers of {} found: {:?}",
                markers.len(),
                dictionary.name,
                markers.iter().map(|m| m.id).collect::<Vec<_>>()
            );
        }
        assert!(detect_charuco(image, &board()).corners.is_empty(), "{name}");
    }
}

#[test]
fn a_board_of_another_dictionary_gives_no_corners() {
    let scene = Scene::new(camera(), board(), (0.0, 20.0, 0.0), 420.0, (0.0, 0.0));
    let image = render(&scene, Look::default());
    let other = CharucoBoard::new(7, 5, 30.0, 22.0, DictionaryName::Aruco6x6_250).unwrap();
    let detection = detect_charuco(&image, &other);
    assert!(detection.markers.is_empty() && detection.corners.is_empty());
}

#[test]
fn partly_visible_boards_calibrate_the_camera() {
    let mut truth = camera();
    truth.distortion = Distortion {
        k1: -0.08,
        k2: 0.02,
        ..Distortion::NONE
    };
    // Tilted every way, moved about the image, some running out of it, some occluded.
    type Pose = (f64, f64, f64);
    let views: [(Pose, (f64, f64), bool); 8] = [
        ((0.0, 30.0, 0.0), (-90.0, -60.0), false),
        ((10.0, -30.0, 0.0), (90.0, 60.0), true),
        ((0.0, 0.0, 35.0), (110.0, -70.0), false),
        ((-10.0, 0.0, -35.0), (-110.0, 70.0), true),
        ((5.0, 25.0, 25.0), (0.0, 0.0), false),
        ((-5.0, -25.0, 25.0), (-200.0, 0.0), false),
        ((15.0, 20.0, -30.0), (180.0, 90.0), true),
        ((0.0, -40.0, -10.0), (40.0, -110.0), false),
    ];
    let mut board_views = Vec::new();
    let mut partial = 0;
    for (pose, offset, occlude) in views {
        let scene = Scene::new(truth, board(), pose, 420.0, offset);
        let look = Look {
            occluder: occlude.then(|| occluder_over(&scene)),
            noise_sigma: 0.01,
            seed: 5,
            ..Look::default()
        };
        let detection = detect_charuco(&render(&scene, look), &scene.board);
        if detection.corners.len() < scene.board.corner_count() {
            partial += 1;
        }
        let (board_points, image_points) = detection.point_pairs(&scene.board);
        board_views.push(BoardView {
            board_points,
            image_points,
        });
    }
    let counts: Vec<usize> = board_views.iter().map(|v| v.image_points.len()).collect();
    let result =
        calibrate_camera_from_views(&board_views, WIDTH, HEIGHT, &IntrinsicsOptions::default())
            .unwrap();
    let (k, t) = (&result.model.intrinsics, &truth.intrinsics);
    eprintln!(
        "corners per view {counts:?} ({partial} partial): fx {:.2} (true {:.2}), fy {:.2}, cx {:.2} \
         (true {:.2}), cy {:.2} (true {:.2}), k1 {:.4} (true {}), rms {:.3} px",
        k.fx,
        t.fx,
        k.fy,
        k.cx,
        t.cx,
        k.cy,
        t.cy,
        result.model.distortion.k1,
        truth.distortion.k1,
        result.rms_px
    );
    assert!(partial >= 3, "only {partial} views were partial");
    assert!((k.fx / t.fx - 1.0).abs() < 0.002, "fx {}", k.fx);
    assert!((k.fy / t.fy - 1.0).abs() < 0.002, "fy {}", k.fy);
    assert!((k.cx - t.cx).abs() < 1.0 && (k.cy - t.cy).abs() < 1.0);
    assert!(result.rms_px < 0.1, "rms {}", result.rms_px);
}
