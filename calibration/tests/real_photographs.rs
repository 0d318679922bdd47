//! The chessboard detector and the intrinsics calibration on real photographs: OpenCV's
//! sample calibration images (`tests/data/opencv-samples`, 9×6 inner corners, 640×480, two
//! cameras of a stereo pair; see the README there for their origin and licence), measured
//! against OpenCV's own answer on the same images (`opencv_reference.json`, made by
//! `benches/calibration-vs-opencv/opencv_reference.py`).
//!
//! These are the photographs the calibration issue was reported on: a hand-held board with a
//! white margin and a clipboard frame, a cluttered office behind it (monitors showing more
//! chessboards), strong barrel distortion, JPEG artefacts.

use calibration::GrayImage;
use calibration::chessboard::{ChessboardDetection, ChessboardPattern, detect_chessboard};
use calibration::intrinsics::{IntrinsicsOptions, calibrate_camera};
use nalgebra::Point2;
use std::path::{Path, PathBuf};

/// The issue's bounds against OpenCV: focal length within 0.5 %, principal point within 1.5 px.
const MAX_FOCAL_DIFFERENCE: f64 = 0.005;
const MAX_PRINCIPAL_POINT_DIFFERENCE_PX: f64 = 1.5;

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/opencv-samples")
}

fn reference() -> serde_json::Value {
    let path = samples().join("opencv_reference.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The sample photographs of one camera ("left" or "right"), sorted by name.
fn photographs(camera: &str) -> Vec<PathBuf> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(samples())
        .expect("the sample photographs are committed under calibration/tests/data")
        .map(|entry| entry.unwrap().path())
        .filter(|path| {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            name.starts_with(camera) && name.ends_with(".jpg")
        })
        .collect();
    paths.sort();
    paths
}

fn load(path: &Path) -> GrayImage {
    let image = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_luma32f();
    GrayImage::new(image.width(), image.height(), image.into_raw())
}

fn nine_by_six() -> ChessboardPattern {
    "9x6".parse().unwrap()
}

fn detect(path: &Path) -> ChessboardDetection {
    detect_chessboard(&load(path), nine_by_six())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn file_name(path: &Path) -> String {
    path.file_name().unwrap().to_string_lossy().into_owned()
}

/// OpenCV's refined corners of one image, in its own order.
fn opencv_corners(reference: &serde_json::Value, name: &str) -> Vec<Point2<f64>> {
    let image = &reference["images"][name];
    assert_eq!(image["found"], true, "OpenCV found no board in {name}");
    image["corners"]
        .as_array()
        .unwrap()
        .iter()
        .map(|xy| Point2::new(xy[0].as_f64().unwrap(), xy[1].as_f64().unwrap()))
        .collect()
}

#[test]
fn every_board_in_opencvs_sample_photographs_is_found() {
    let mut missed = Vec::new();
    let all: Vec<PathBuf> = ["left", "right"]
        .iter()
        .flat_map(|c| photographs(c))
        .collect();
    assert_eq!(all.len(), 26, "the 26 sample photographs");
    for path in &all {
        if let Err(e) = detect_chessboard(&load(path), nine_by_six()) {
            missed.push(format!("{}: {e}", file_name(path)));
        }
    }
    assert!(
        missed.is_empty(),
        "boards not found:\n{}",
        missed.join("\n")
    );
}

/// Regression: the grid grew by one stray X-junction beside the board (the clipboard's edge,
/// the background) and the board was refused as "a 7×9 corner grid, which is not the 9x6
/// pattern". These are the images it happened on.
#[test]
fn a_stray_corner_beside_the_board_does_not_make_it_a_wrong_grid() {
    for name in [
        "left02.jpg",
        "left04.jpg",
        "left12.jpg",
        "right05.jpg",
        "right12.jpg",
    ] {
        let detection = detect(&samples().join(name));
        assert_eq!(detection.corners.len(), 54, "{name}");
    }
}

#[test]
fn corners_agree_with_opencvs_corner_subpix() {
    let reference = reference();
    let (mut squared, mut count, mut worst) = (0.0, 0usize, (0.0f64, String::new()));
    let mut offset_sum = nalgebra::Vector2::zeros();
    for path in ["left", "right"].iter().flat_map(|c| photographs(c)) {
        let name = file_name(&path);
        let theirs = opencv_corners(&reference, &name);
        let ours = detect(&path).corners;
        assert_eq!(ours.len(), theirs.len(), "{name}");
        // The two orders differ by convention; pair each corner with OpenCV's nearest, and
        // insist the pairing is one-to-one (no corner of ours lies between two of theirs).
        let mut taken = vec![false; theirs.len()];
        for corner in &ours {
            let (index, distance) = theirs
                .iter()
                .enumerate()
                .map(|(i, t)| (i, (t - corner).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(
                !taken[index],
                "{name}: two corners pair with OpenCV's {index}"
            );
            taken[index] = true;
            squared += distance * distance;
            offset_sum += corner - theirs[index];
            count += 1;
            if distance > worst.0 {
                worst = (distance, name.clone());
            }
        }
    }
    let rms = (squared / count as f64).sqrt();
    let mean_offset = offset_sum / count as f64;
    eprintln!(
        "corners vs OpenCV cornerSubPix over {count}: RMS {rms:.3} px, max {:.3} px ({}), \
         mean offset ({:.3}, {:.3}) px",
        worst.0, worst.1, mean_offset.x, mean_offset.y
    );
    assert!(rms < 0.2, "RMS difference {rms:.3} px");
    assert!(
        worst.0 < 0.6,
        "largest difference {:.3} px in {}",
        worst.0,
        worst.1
    );
}

#[test]
fn intrinsics_from_the_photographs_are_within_the_issue_bounds_of_opencvs() {
    let reference = reference();
    let board = nine_by_six().board_points(1.0);
    for camera in ["left", "right"] {
        let paths = photographs(camera);
        let views: Vec<Vec<Point2<f64>>> = paths.iter().map(|p| detect(p).corners).collect();
        let result = calibrate_camera(&board, &views, 640, 480, &IntrinsicsOptions::default())
            .unwrap_or_else(|e| panic!("{camera}: {e}"));
        let theirs = &reference["cameras"][camera];
        let value = |key: &str| theirs[key].as_f64().unwrap();
        let k = result.model.intrinsics;
        let d = result.model.distortion;
        eprintln!(
            "{camera}: ours fx {:.2} fy {:.2} cx {:.2} cy {:.2} k1 {:.4} k2 {:.4} rms {:.3} px \
             ({} of {} views, outliers {:?}); OpenCV fx {:.2} fy {:.2} cx {:.2} cy {:.2} \
             rms {:.3} px",
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            d.k1,
            d.k2,
            result.rms_px,
            views.len() - result.outlier_views.len(),
            views.len(),
            result.outlier_views,
            value("fx"),
            value("fy"),
            value("cx"),
            value("cy"),
            value("rms_px"),
        );
        // The same solver on OpenCV's corners: how well each set of corners fits one camera.
        let their_views: Vec<Vec<Point2<f64>>> = paths
            .iter()
            .map(|p| opencv_corners(&reference, &file_name(p)))
            .collect();
        let on_theirs = calibrate_camera(
            &board,
            &their_views,
            640,
            480,
            &IntrinsicsOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{camera} on OpenCV's corners: {e}"));
        eprintln!(
            "{camera}: our solver on OpenCV's corners: fx {:.2} fy {:.2} cx {:.2} cy {:.2}, \
             rms {:.3} px (on ours {:.3} px)",
            on_theirs.model.intrinsics.fx,
            on_theirs.model.intrinsics.fy,
            on_theirs.model.intrinsics.cx,
            on_theirs.model.intrinsics.cy,
            on_theirs.rms_px,
            result.rms_px
        );
        assert!(
            result.rms_px <= on_theirs.rms_px,
            "{camera}: our corners fit a camera worse ({:.3} px) than OpenCV's ({:.3} px)",
            result.rms_px,
            on_theirs.rms_px
        );
        let report = calibration::quality::assess(&result, &views);
        eprintln!(
            "{camera}: coverage {:.0} % of cells, reach {:.0} %, principal point std \
             ({:.2}, {:.2}) px, problems {:?}\n{}",
            100.0 * report.coverage.covered_fraction(),
            100.0 * report.radial_reach,
            report.principal_point_std_px.0,
            report.principal_point_std_px.1,
            report.problems,
            report.coverage.to_text()
        );
        assert!(
            report.problems.is_empty(),
            "{camera}: {:?}",
            report.problems
        );
        // What `rig calibrate intrinsics --json` prints under "quality".
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["coverage"]["counts"].as_array().unwrap().len(), 48);
        assert_eq!(json["per_view_rms_px"].as_array().unwrap().len(), 13);
        assert!(json["problems"].as_array().unwrap().is_empty());
        for (ours, key) in [(k.fx, "fx"), (k.fy, "fy")] {
            let relative = (ours - value(key)).abs() / value(key);
            assert!(
                relative < MAX_FOCAL_DIFFERENCE,
                "{camera} {key}: {ours:.2} vs OpenCV {:.2} ({:.2} %)",
                value(key),
                100.0 * relative
            );
        }
        for (ours, key) in [(k.cx, "cx"), (k.cy, "cy")] {
            let difference = (ours - value(key)).abs();
            assert!(
                difference < MAX_PRINCIPAL_POINT_DIFFERENCE_PX,
                "{camera} {key}: {ours:.2} vs OpenCV {:.2} ({difference:.2} px)",
                value(key)
            );
        }
    }
}
