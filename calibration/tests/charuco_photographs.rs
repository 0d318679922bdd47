//! The ChArUco detector on real photographs of a board seen at an angle: the photographs of
//! OpenCV's ChArUco tutorials (`tests/data/opencv-charuco`: a 5×7-square board of DICT_6X6_250
//! markers printed on A4 paper, lying on a desk, photographed at 21–25° from frontal with a phone at
//! 640×480, one of them with a computer mouse over part of the board; see the README there for
//! their origin and licence), measured against OpenCV's own `CharucoDetector` on the same
//! images (`opencv_reference.json`, made by `benches/calibration-vs-opencv/charuco_reference.py`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use calibration::GrayImage;
use calibration::aruco::DictionaryName;
use calibration::charuco::{CharucoBoard, CharucoDetection, detect_charuco};
use calibration::intrinsics::{BoardView, IntrinsicsOptions, calibrate_camera_from_views};
use nalgebra::Point2;

/// The board of OpenCV's tutorials (`-w=5 -h=7 -sl=0.04 -ml=0.02 -d=10`), in mm.
fn board() -> CharucoBoard {
    CharucoBoard::new(5, 7, 40.0, 20.0, DictionaryName::Aruco6x6_250).unwrap()
}

/// A corner of ours may lie this far from OpenCV's corner of the same id, px.
const MAX_CORNER_DIFFERENCE_PX: f64 = 0.5;
/// Bound on the RMS of those differences over all photographs, px.
const MAX_CORNER_RMS_PX: f64 = 0.25;
/// A marker corner of ours may lie this far from OpenCV's, px. Neither is refined (OpenCV's
/// default is `CORNER_REFINE_NONE`; both are fitted to a thresholded border), so they differ
/// by up to 1.6 px on these photographs; the bound only says it is the same marker in the
/// same place (a wrong one is off by a square, 30–50 px here).
const MAX_MARKER_CORNER_DIFFERENCE_PX: f64 = 2.0;

const WHOLE_BOARD_VIEWS: [&str; 4] = ["img_00.jpg", "img_01.jpg", "img_02.jpg", "img_03.jpg"];
const OCCLUDED_VIEW: &str = "chocclusion_original.jpg";

fn folder() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/opencv-charuco")
}

fn reference() -> serde_json::Value {
    let path = folder().join("opencv_reference.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn load(name: &str) -> GrayImage {
    let path = folder().join(name);
    let image = image::open(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_luma32f();
    GrayImage::new(image.width(), image.height(), image.into_raw())
}

fn detect(name: &str) -> CharucoDetection {
    detect_charuco(&load(name), &board())
}

fn point(xy: &serde_json::Value) -> Point2<f64> {
    Point2::new(xy[0].as_f64().unwrap(), xy[1].as_f64().unwrap())
}

/// OpenCV's ChArUco corners of one image, by id.
fn opencv_corners(reference: &serde_json::Value, name: &str) -> BTreeMap<usize, Point2<f64>> {
    reference["images"][name]["corners"]
        .as_object()
        .unwrap_or_else(|| panic!("{name} is not in opencv_reference.json"))
        .iter()
        .map(|(id, xy)| (id.parse().unwrap(), point(xy)))
        .collect()
}

/// OpenCV's markers of one image, by id, corners in the marker's own order.
fn opencv_markers(reference: &serde_json::Value, name: &str) -> BTreeMap<usize, Vec<Point2<f64>>> {
    reference["images"][name]["markers"]
        .as_object()
        .unwrap_or_else(|| panic!("{name} is not in opencv_reference.json"))
        .iter()
        .map(|(id, quad)| {
            let corners = quad.as_array().unwrap().iter().map(point).collect();
            (id.parse().unwrap(), corners)
        })
        .collect()
}

/// One photograph's detection against OpenCV's.
struct Comparison {
    name: String,
    markers: BTreeSet<usize>,
    their_markers: BTreeSet<usize>,
    corners: BTreeSet<usize>,
    their_corners: BTreeSet<usize>,
    /// Differences to OpenCV's corner of the same id, px, over the ids both found.
    corner_differences_px: Vec<(usize, f64)>,
    /// Largest difference of a marker corner to OpenCV's, px, over the ids both found.
    marker_worst_px: f64,
}

fn compare(reference: &serde_json::Value, name: &str) -> Comparison {
    let ours = detect(name);
    let theirs = opencv_corners(reference, name);
    let their_markers = opencv_markers(reference, name);
    let mut marker_worst_px = 0.0f64;
    for marker in &ours.markers {
        if let Some(quad) = their_markers.get(&marker.id) {
            for (a, b) in marker.corners.iter().zip(quad) {
                marker_worst_px = marker_worst_px.max((a - b).norm());
            }
        }
    }
    let corner_differences_px = ours
        .corners
        .iter()
        .filter_map(|c| Some((c.id, (c.position - theirs.get(&c.id)?).norm())))
        .collect();
    Comparison {
        name: name.to_string(),
        markers: ours.markers.iter().map(|m| m.id).collect(),
        their_markers: their_markers.keys().copied().collect(),
        corners: ours.corners.iter().map(|c| c.id).collect(),
        their_corners: theirs.keys().copied().collect(),
        corner_differences_px,
        marker_worst_px,
    }
}

#[test]
fn every_corner_and_marker_opencv_identifies_is_identified_with_the_same_id_and_place() {
    let reference = reference();
    let rows: Vec<Comparison> = WHOLE_BOARD_VIEWS
        .iter()
        .chain([&OCCLUDED_VIEW])
        .map(|name| compare(&reference, name))
        .collect();
    eprintln!(
        "\n{:<26} {:>13} {:>13} {:>12} {:>12} {:>16}",
        "photograph", "markers o/cv", "corners o/cv", "corner RMS", "corner max", "marker max diff"
    );
    let (mut squared, mut count, mut worst) = (0.0, 0usize, (0.0f64, String::new()));
    for row in &rows {
        let image_squared: f64 = row.corner_differences_px.iter().map(|(_, d)| d * d).sum();
        let image_worst = row
            .corner_differences_px
            .iter()
            .copied()
            .fold((0, 0.0f64), |a, b| if b.1 > a.1 { b } else { a });
        squared += image_squared;
        count += row.corner_differences_px.len();
        if image_worst.1 > worst.0 {
            worst = (
                image_worst.1,
                format!("{} corner {}", row.name, image_worst.0),
            );
        }
        eprintln!(
            "{:<26} {:>13} {:>13} {:>9.3} px {:>9.3} px {:>13.3} px",
            row.name,
            format!("{}/{}", row.markers.len(), row.their_markers.len()),
            format!("{}/{}", row.corners.len(), row.their_corners.len()),
            (image_squared / row.corner_differences_px.len().max(1) as f64).sqrt(),
            image_worst.1,
            row.marker_worst_px
        );
        let missing: Vec<_> = row.their_corners.difference(&row.corners).collect();
        let extra: Vec<_> = row.corners.difference(&row.their_corners).collect();
        if !missing.is_empty() || !extra.is_empty() {
            eprintln!("    corners only OpenCV found {missing:?}, only ours {extra:?}");
        }
    }
    let rms = (squared / count.max(1) as f64).sqrt();
    eprintln!(
        "corners vs OpenCV CharucoDetector over {count}: RMS {rms:.3} px, max {:.3} px ({})",
        worst.0, worst.1
    );
    for row in &rows {
        assert_eq!(
            row.markers, row.their_markers,
            "{}: marker ids, ours vs OpenCV's",
            row.name
        );
        assert!(
            row.marker_worst_px < MAX_MARKER_CORNER_DIFFERENCE_PX,
            "{}: a marker corner {:.2} px from OpenCV's",
            row.name,
            row.marker_worst_px
        );
        assert_eq!(
            row.corners, row.their_corners,
            "{}: corner ids, ours vs OpenCV's",
            row.name
        );
    }
    assert!(rms < MAX_CORNER_RMS_PX, "RMS difference {rms:.3} px");
    assert!(
        worst.0 < MAX_CORNER_DIFFERENCE_PX,
        "largest difference {:.3} px at {}",
        worst.0,
        worst.1
    );
}

/// The mouse hides part of the board: the corners it covers are not returned, every other is,
/// and what is returned lies where OpenCV puts it (checked above).
#[test]
fn the_board_under_the_mouse_gives_only_the_uncovered_corners() {
    let occluded = detect(OCCLUDED_VIEW);
    let whole = board().corner_count();
    assert!(
        occluded.corners.len() >= whole / 2 && occluded.corners.len() < whole,
        "{} of {whole} corners under the mouse",
        occluded.corners.len()
    );
    for name in WHOLE_BOARD_VIEWS {
        assert_eq!(detect(name).corners.len(), whole, "{name}");
    }
}

fn views(names: &[&str]) -> Vec<BoardView> {
    let board = board();
    names
        .iter()
        .map(|name| {
            let (board_points, image_points) = detect(name).point_pairs(&board);
            BoardView {
                board_points,
                image_points,
            }
        })
        .collect()
}

/// Four views of one board, the paper turned on the desk under a phone held the same way (the
/// board normals within 3.9° of each other in the camera frame), constrain the camera poorly:
/// OpenCV's own fit gives fx 457 ± 16 px and cy 276 ± 11 px, and holding k3 at 0 moves fx to
/// 326 px for 0.001 px more RMS. Intrinsics from them cannot be compared to the 0.5 %
/// and 1.5 px (the chessboard photographs in `real_photographs.rs` are where that is shown).
/// What is asserted: this crate's corners fit a camera as well as OpenCV's corners do (the same
/// solver on both, and OpenCV's own RMS), and the quality gate refuses the set, naming the
/// principal point and the uncovered image corners.
#[test]
fn four_similar_photographs_fit_as_well_as_opencvs_and_the_gate_refuses_them() {
    let reference = reference();
    let theirs = &reference["cameras"]["default"];
    let value = |key: &str| theirs[key].as_f64().unwrap();
    assert!(
        value("std_fx") / value("fx") > 0.005 && value("std_cy") > 1.5,
        "OpenCV's fit of the four views is tighter than expected: update this test"
    );
    let views = views(&WHOLE_BOARD_VIEWS);
    let options = IntrinsicsOptions::default();
    let result =
        calibrate_camera_from_views(&views, 640, 480, &options).unwrap_or_else(|e| panic!("{e}"));
    let board = board();
    let their_views: Vec<BoardView> = WHOLE_BOARD_VIEWS
        .iter()
        .map(|name| {
            let (board_points, image_points) = opencv_corners(&reference, name)
                .into_iter()
                .map(|(id, xy)| (board.corner_point(id).unwrap(), xy))
                .unzip();
            BoardView {
                board_points,
                image_points,
            }
        })
        .collect();
    let on_theirs = calibrate_camera_from_views(&their_views, 640, 480, &options)
        .unwrap_or_else(|e| panic!("on OpenCV's corners: {e}"));
    let (k, s) = (result.model.intrinsics, result.parameter_std.intrinsics);
    let t = on_theirs.model.intrinsics;
    let image_points: Vec<Vec<Point2<f64>>> =
        views.iter().map(|v| v.image_points.clone()).collect();
    let report = calibration::quality::assess(&result, &image_points);
    eprintln!(
        "ours: fx {:.1} ± {:.1}, fy {:.1}, cx {:.1} ± {:.1}, cy {:.1} ± {:.1}, rms {:.3} px\n\
         our solver on OpenCV's corners: fx {:.1}, fy {:.1}, cx {:.1}, cy {:.1}, rms {:.3} px\n\
         OpenCV: fx {:.1} ± {:.1}, fy {:.1}, cx {:.1} ± {:.1}, cy {:.1} ± {:.1}, rms {:.3} px\n\
         gate: {}",
        k.fx,
        s.fx,
        k.fy,
        k.cx,
        s.cx,
        k.cy,
        s.cy,
        result.rms_px,
        t.fx,
        t.fy,
        t.cx,
        t.cy,
        on_theirs.rms_px,
        value("fx"),
        value("std_fx"),
        value("fy"),
        value("cx"),
        value("std_cx"),
        value("cy"),
        value("std_cy"),
        value("rms_px"),
        report
            .refusal()
            .err()
            .map_or("accepted".to_string(), |r| r.to_string()),
    );
    assert!(
        result.rms_px < value("rms_px") + 0.01 && result.rms_px < on_theirs.rms_px + 0.01,
        "our corners fit a camera worse ({:.3} px) than OpenCV's ({:.3} px with OpenCV, {:.3} \
         px with our solver)",
        result.rms_px,
        value("rms_px"),
        on_theirs.rms_px
    );
    let problems = &report.problems;
    assert!(
        problems.iter().any(|p| matches!(
            p,
            calibration::quality::QualityProblem::PrincipalPointUnobservable { .. }
        )),
        "the gate let the four similar views through: {problems:?}"
    );
    assert!(
        problems.iter().any(|p| matches!(
            p,
            calibration::quality::QualityProblem::DistortionCornersUncovered { .. }
        )),
        "{problems:?}"
    );
}
