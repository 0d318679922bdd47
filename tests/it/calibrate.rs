//! Calibration against the simulator's ground truth, end to end: the simulator renders the
//! captures (chessboards at many poses, a board on the turntable, chrome and matte spheres), the
//! `rig calibrate` commands or the `calibration` crate solve them, and the results are compared
//! with the exact calibration the simulator rendered with.
//!
//! Bounds (the calibration issue's): focal length within 0.2 %, principal point within 1 px,
//! turntable axis within 0.1°, light directions within 0.5° (median), near-light positions within
//! 2 mm at 500 mm.

use calibration::GrayImage;
use calibration::camera::{CameraModel, Distortion, Intrinsics};
use calibration::file::{CalibrationFile, LightKind};
use calibration::lights::{
    ChromePosition, LightCaptureSet, MatteCapture, SphereFit, calibrate_lights, locate_highlight,
    mirror_point,
};
use nalgebra::Vector3;
use sim::lights::{LightModel, LightRig};
use sim::sensor::SensorModel;
use sim::targets::{
    BoardRenderOptions, ChessboardTarget, SphereSurface, random_board_poses, render_chessboard,
    render_sphere_through_lens,
};
use std::path::{Path, PathBuf};

/// The calibration crate's ChArUco test renderer (a pinhole camera's rays onto the printed
/// board; occluders, noise), shared so both crates test against the same boards.
#[allow(dead_code)]
#[path = "../../calibration/tests/support/charuco_render.rs"]
mod charuco_render;

fn rig(args: &[&str], dir: &Path) -> (String, String) {
    let out = crate::support::rig()
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run rig");
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(
        out.status.success(),
        "rig {args:?} failed:\n{stdout}\n{stderr}"
    );
    (stdout, stderr)
}

/// Runs `rig` expecting it to fail; its stderr.
fn rig_failing(args: &[&str], dir: &Path) -> String {
    let out = crate::support::rig()
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run rig");
    assert!(!out.status.success(), "rig {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = crate::support::scratch(&format!("calibration-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn json(stdout: &str) -> serde_json::Value {
    let line = stdout.lines().last().expect("a JSON line");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {stdout}"))
}

/// A 640×480 camera with a wide-ish lens and visible barrel distortion.
fn lab_camera() -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics {
            fx: 812.0,
            fy: 809.5,
            cx: 324.3,
            cy: 236.8,
            skew: 0.0,
        },
        distortion: Distortion {
            k1: -0.11,
            k2: 0.06,
            p1: 4e-4,
            p2: -3e-4,
            k3: 0.0,
        },
        width: 640,
        height: 480,
    }
}

#[test]
fn intrinsics_from_simulated_chessboard_images_are_within_the_issue_bounds() {
    let dir = temp_dir("intrinsics");
    let camera = lab_camera();
    let target = ChessboardTarget::new(9, 6, 20.0);
    let sensor = SensorModel::default();
    let poses = random_board_poses(&camera, &target, 14, 7);
    for (i, pose) in poses.iter().enumerate() {
        let options = BoardRenderOptions {
            blur_sigma_px: 0.6,
            illumination_gradient: 1.8,
            ..BoardRenderOptions::default()
        };
        let radiance = render_chessboard(&camera, &target, pose, &options);
        let frame = sensor.expose(&radiance, i as u64);
        let image = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(640, 480, frame).unwrap();
        image.save(dir.join(format!("board_{i:02}.png"))).unwrap();
    }
    let (stdout, _) = rig(
        &[
            "calibrate",
            "intrinsics",
            "--images",
            "board_*.png",
            "--pattern",
            "9x6",
            "--square",
            "20",
            "--json",
        ],
        &dir,
    );
    let result = json(&stdout);
    let k = camera.intrinsics;
    let fx = result["fx"].as_f64().unwrap();
    let fy = result["fy"].as_f64().unwrap();
    let (cx, cy) = (
        result["cx"].as_f64().unwrap(),
        result["cy"].as_f64().unwrap(),
    );
    let focal_error = ((fx - k.fx) / k.fx).abs().max(((fy - k.fy) / k.fy).abs());
    let principal_error = (cx - k.cx).hypot(cy - k.cy);
    eprintln!(
        "intrinsics: focal error {:.4} %, principal point error {principal_error:.3} px, rms {} px, {} images",
        focal_error * 100.0,
        result["rms_px"],
        result["images_used"]
    );
    assert!(focal_error < 0.002, "{result}");
    assert!(principal_error < 1.0, "{result}");
    assert!(result["images_used"].as_u64().unwrap() >= 12, "{result}");
    assert_eq!(result["dist"].as_array().unwrap().len(), 5);
    // The file it wrote holds the camera and records how it was made.
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    assert_eq!(file.camera.model.width, 640);
    assert!(file.turntable.is_none() && file.lights.is_none());
    assert_eq!(file.history.last().unwrap().section, "camera");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_turntable_axis_from_a_simulated_capture_is_within_a_tenth_of_a_degree() {
    let dir = temp_dir("turntable");
    let (stdout, _) = rig(
        &[
            "calibrate",
            "turntable",
            "--sim",
            "--resolution",
            "400x320",
            "--json",
        ],
        &dir,
    );
    let result = json(&stdout);
    let error_deg = result["truth_axis_error_deg"].as_f64().unwrap();
    let offset_mm = result["truth_axis_offset_mm"].as_f64().unwrap();
    eprintln!("turntable: axis error {error_deg:.5}°, axis offset {offset_mm:.4} mm");
    assert!(error_deg < 0.1, "{result}");
    assert!(offset_mm < 0.5, "{result}");
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    assert!(file.turntable.is_some());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn lights_from_a_simulated_turntable_capture_have_accurate_directions_and_intensities() {
    let dir = temp_dir("lights");
    // The turntable first: the lights refer to its origin.
    rig(
        &["calibrate", "turntable", "--sim", "--resolution", "400x320"],
        &dir,
    );
    let (stdout, _) = rig(
        &[
            "calibrate",
            "lights",
            "--sim",
            "--resolution",
            "400x320",
            "--lights",
            "8",
            "--json",
        ],
        &dir,
    );
    let result = json(&stdout);
    let direction = result["truth_median_direction_error_deg"].as_f64().unwrap();
    let intensity = result["truth_median_intensity_error"].as_f64().unwrap();
    let position = result["truth_median_position_error_mm"].as_f64().unwrap();
    eprintln!(
        "lights on the turntable: direction median {direction:.3}°, intensity median {:.2} %, position median {position:.2} mm",
        intensity * 100.0
    );
    assert!(direction < 0.5, "{result}");
    assert!(intensity < 0.01, "{result}");
    // The sphere turned on the table moves over a circle only ~75 mm wide, a short baseline for
    // LEDs 450 mm away, and this capture is small (400×320): still within the 2 mm the issue
    // asks at 500 mm (1.1 mm measured).
    assert!(position < 2.0, "{result}");
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    let lights = file.lights.unwrap();
    assert_eq!(lights.kind, LightKind::Near);
    assert_eq!(lights.lights.len(), 8);
    let sections: Vec<&str> = file.history.iter().map(|r| r.section.as_str()).collect();
    assert_eq!(sections, ["turntable", "lights"]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn near_lights_from_a_chrome_sphere_at_spread_positions_are_within_two_millimetres() {
    /// Radius of each LED's emitting disc, mm (a diffused 5 mm LED).
    const LED_RADIUS_MM: f64 = 3.0;
    /// The lens's point-spread function, px.
    const PSF_SIGMA_PX: f64 = 0.8;
    // A dome of 8 near LEDs 450 mm from the object centre 500 mm in front of the camera; the
    // chrome sphere is placed at four positions ~150 mm apart (on a stand moved around the
    // working volume), and a matte sphere at the centre gives the intensities. The LEDs are
    // 3 mm discs (a diffused 5 mm LED); the lens spreads their mirror images with a PSF of
    // 0.8 px before the pixels integrate them, and the default sensor saturates the highlights.
    let camera = CameraModel::pinhole(800, 600, 0.6);
    let mut lights = LightRig::dome(8, 500.0, 450.0, 40.0).with_model(LightModel::Near {
        profile_exponent: 1.0,
    });
    for (i, led) in lights.leds.iter_mut().enumerate() {
        led.intensity = 0.8 + 0.05 * i as f64;
    }
    let sensor = SensorModel::default();
    let exposure = |radiance: &[f32], index: u64| {
        GrayImage::from_u16(800, 600, &sensor.expose(radiance, index))
    };
    let centre = lights.object_centre;
    let radius = 30.0;
    let offsets = [
        Vector3::new(-75.0, -55.0, 0.0),
        Vector3::new(75.0, -55.0, 40.0),
        Vector3::new(-75.0, 55.0, 40.0),
        Vector3::new(75.0, 55.0, 0.0),
    ];
    let chrome_surface = SphereSurface::CHROME;
    let chrome: Vec<ChromePosition> = offsets
        .iter()
        .enumerate()
        .map(|(p, offset)| {
            let position = centre + offset;
            ChromePosition {
                silhouette: None,
                light_images: (0..lights.leds.len())
                    .map(|led| {
                        let radiance = render_sphere_through_lens(
                            &camera,
                            &position,
                            radius,
                            &chrome_surface,
                            &lights,
                            led,
                            LED_RADIUS_MM,
                            8,
                            PSF_SIGMA_PX,
                        );
                        exposure(&radiance, (p * 100 + led) as u64)
                    })
                    .collect(),
            }
        })
        .collect();
    let matte_radius = 40.0;
    let matte = MatteCapture {
        silhouette: None,
        light_images: (0..lights.leds.len())
            .map(|led| {
                let radiance = render_sphere_through_lens(
                    &camera,
                    &centre,
                    matte_radius,
                    &SphereSurface::MATTE,
                    &lights,
                    led,
                    LED_RADIUS_MM,
                    2,
                    PSF_SIGMA_PX,
                );
                exposure(&radiance, 1000 + led as u64)
            })
            .collect(),
        radius_mm: matte_radius,
    };
    let input = LightCaptureSet {
        kind: LightKind::Near,
        chrome,
        chrome_radius_mm: radius,
        matte: Some(matte),
        object_centre_mm: centre,
        profile_exponent: 1.0,
        saturation_level: 1.0,
    };
    let report = calibrate_lights(&input, &camera).unwrap();
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for (fit, offset) in report.chrome_spheres.iter().zip(&offsets) {
        let error = fit.centre_mm - (centre + offset);
        eprintln!(
            "chrome sphere centre error {error:?} mm (edge rms {:.3} px)",
            fit.rms_px
        );
    }
    // Diagnostic: each located highlight against the mirror image of the LED's centre on the
    // true sphere (the localisation and the rendering together; the sphere fit apart).
    let mut highlight_errors: Vec<f64> = Vec::new();
    for (capture, (fit, offset)) in input
        .chrome
        .iter()
        .zip(report.chrome_spheres.iter().zip(&offsets))
    {
        let truth = SphereFit {
            centre_mm: centre + offset,
            ..*fit
        };
        for (image, led) in capture.light_images.iter().zip(&lights.leds) {
            let found = locate_highlight(image, &camera, fit).unwrap();
            let expected = camera
                .project(&mirror_point(&truth, &led.position))
                .unwrap();
            highlight_errors.push((found - expected).norm());
        }
    }
    let worst_highlight = highlight_errors.iter().copied().fold(0.0, f64::max);
    let reprojection = report
        .per_light
        .iter()
        .filter_map(|r| r.reprojection_rms_px)
        .fold(0.0, f64::max);
    eprintln!(
        "highlights vs analytic mirror points: median {:.4} px, worst {worst_highlight:.4} px; worst reprojection rms {reprojection:.4} px",
        median(&mut highlight_errors)
    );
    let mut position_errors: Vec<f64> = Vec::new();
    let mut direction_errors: Vec<f64> = Vec::new();
    let mean_intensity: f64 =
        lights.leds.iter().map(|l| l.intensity).sum::<f64>() / lights.leds.len() as f64;
    let mut intensity_errors: Vec<f64> = Vec::new();
    for (led, (got, truth)) in report
        .calibration
        .lights
        .iter()
        .zip(&lights.leds)
        .enumerate()
    {
        position_errors.push((got.position_mm.unwrap() - truth.position).norm());
        direction_errors.push(got.direction.angle(&lights.direction(led)).to_degrees());
        let relative = truth.intensity / mean_intensity;
        intensity_errors.push((got.intensity - relative).abs() / relative);
    }
    let worst = position_errors.iter().copied().fold(0.0, f64::max);
    let (position, direction, intensity) = (
        median(&mut position_errors),
        median(&mut direction_errors),
        median(&mut intensity_errors),
    );
    eprintln!(
        "near lights at 450–500 mm: position median {position:.2} mm (worst {worst:.2}), direction median {direction:.3}°, intensity median {:.3} %",
        intensity * 100.0
    );
    assert!(position < 2.0, "position errors {position_errors:?}");
    assert!(direction < 0.5, "direction errors {direction_errors:?}");
    assert!(intensity < 0.01, "intensity errors {intensity_errors:?}");
}

/// The issue's real-photograph check, through the command a user runs: OpenCV's sample
/// photographs (committed in calibration/tests/data/opencv-samples) give every board and
/// intrinsics within 0.5 % focal length and 1.5 px principal point of OpenCV's own answer.
#[test]
fn intrinsics_from_real_photographs_agree_with_opencv_through_the_cli() {
    let dir = temp_dir("real-photographs");
    let samples =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("calibration/tests/data/opencv-samples");
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(samples.join("opencv_reference.json")).unwrap(),
    )
    .unwrap();
    let images = samples.join("left*.jpg");
    let (stdout, _) = rig(
        &[
            "calibrate",
            "intrinsics",
            "--images",
            images.to_str().unwrap(),
            "--pattern",
            "9x6",
            "--square",
            "25",
            "--json",
        ],
        &dir,
    );
    let result = json(&stdout);
    let opencv = &reference["cameras"]["left"];
    assert_eq!(result["images_found"], 13, "{result}");
    for key in ["fx", "fy"] {
        let (ours, theirs) = (result[key].as_f64().unwrap(), opencv[key].as_f64().unwrap());
        assert!(
            (ours - theirs).abs() / theirs < 0.005,
            "{key}: {ours} vs OpenCV {theirs}"
        );
    }
    for key in ["cx", "cy"] {
        let (ours, theirs) = (result[key].as_f64().unwrap(), opencv[key].as_f64().unwrap());
        assert!(
            (ours - theirs).abs() < 1.5,
            "{key}: {ours} vs OpenCV {theirs}"
        );
    }
    let quality = &result["quality"];
    assert!(
        quality["problems"].as_array().unwrap().is_empty(),
        "{quality}"
    );
    assert_eq!(quality["coverage"]["counts"].as_array().unwrap().len(), 48);
    assert_eq!(quality["per_view_rms_px"].as_array().unwrap().len(), 13);
    std::fs::remove_dir_all(&dir).ok();
}

/// Boards kept small in the middle of the image cannot pin the lens distortion down: the
/// command refuses, says why and what to capture, shows where the corners fell, and writes
/// nothing — unless told to accept it.
#[test]
fn a_set_that_cannot_constrain_the_distortion_is_refused_with_the_reason() {
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    let dir = temp_dir("poor-coverage");
    let camera = lab_camera();
    let target = ChessboardTarget::new(9, 6, 20.0);
    let sensor = SensorModel::default();
    for (i, (ax, ay)) in [
        (0.5, 0.0),
        (-0.5, 0.1),
        (0.1, 0.5),
        (-0.2, -0.5),
        (0.35, 0.35),
    ]
    .iter()
    .enumerate()
    {
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(*ax, *ay, 0.0));
        let pose = Isometry3::from_parts(
            Translation3::from(Vector3::new(0.0, 0.0, 900.0) - rotation * target.centre().coords),
            rotation,
        );
        let radiance = render_chessboard(&camera, &target, &pose, &BoardRenderOptions::default());
        let frame = sensor.expose(&radiance, i as u64);
        let image = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(640, 480, frame).unwrap();
        image.save(dir.join(format!("board_{i:02}.png"))).unwrap();
    }
    let args = [
        "calibrate",
        "intrinsics",
        "--images",
        "board_*.png",
        "--pattern",
        "9x6",
        "--square",
        "20",
    ];
    let stderr = rig_failing(&args, &dir);
    assert!(stderr.contains("distortion is not constrained"), "{stderr}");
    assert!(stderr.contains("where the corners fell"), "{stderr}");
    assert!(!dir.join("calibration.toml").exists(), "{stderr}");
    let mut accepting = args.to_vec();
    accepting.push("--accept-poor-coverage");
    let (_, stderr) = rig(&accepting, &dir);
    assert!(stderr.contains("written anyway"), "{stderr}");
    assert!(dir.join("calibration.toml").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// A photographed ChArUco board through the command a user runs, with the board given on the
/// command line: OpenCV's tutorial photographs (calibration/tests/data/opencv-charuco, 5×7
/// squares of 40 mm, 20 mm markers of 6X6_250, tilted 21–25°) give every corner of every
/// view, and since the paper was only turned on the desk between them, the command refuses
/// the set naming the principal point, shows where the corners fell and writes nothing.
#[test]
fn a_photographed_charuco_board_is_found_and_its_too_similar_views_refused_through_the_cli() {
    let dir = temp_dir("charuco-photographs");
    let photographs =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("calibration/tests/data/opencv-charuco");
    let images = photographs.join("img_0*.jpg");
    let mut args = vec![
        "calibrate",
        "intrinsics",
        "--images",
        images.to_str().unwrap(),
        "--board",
        "charuco",
        "--squares",
        "5x7",
        "--square",
        "40",
        "--marker",
        "20",
        "--dictionary",
        "6x6_250",
    ];
    let stderr = rig_failing(&args, &dir);
    assert!(
        stderr.contains("the principal point is not constrained"),
        "{stderr}"
    );
    assert!(stderr.contains("where the corners fell"), "{stderr}");
    assert!(!dir.join("calibration.toml").exists(), "{stderr}");
    args.extend(["--accept-poor-coverage", "--json"]);
    let (stdout, _) = rig(&args, &dir);
    let result = json(&stdout);
    assert_eq!(result["images_found"], 4, "{result}");
    for image in result["images"].as_array().unwrap() {
        assert_eq!(image["corners"], 24, "{image}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A ChArUco board (7×5 squares of 30 mm, 22 mm markers of 5X5_100) through the command a
/// user runs: views tilted every way, some running out of the image, some partly covered,
/// calibrate a 960×720 camera with barrel distortion to within the issue's bounds, and the
/// file's history names the board.
#[test]
fn intrinsics_from_partly_visible_charuco_boards_through_the_cli() {
    use calibration::aruco::DictionaryName;
    use calibration::charuco::CharucoBoard;
    use charuco_render::{Look, Scene, render};

    let dir = temp_dir("charuco");
    let board = || CharucoBoard::new(7, 5, 30.0, 22.0, DictionaryName::Aruco5x5_100).unwrap();
    let mut truth = CameraModel::pinhole(960, 720, 60f64.to_radians());
    truth.distortion = Distortion {
        k1: -0.08,
        k2: 0.02,
        ..Distortion::NONE
    };
    // (roll, tilt about x, tilt about y) degrees, board centre offset mm, occluded.
    type Pose = (f64, f64, f64);
    let views: [(Pose, (f64, f64), bool); 16] = [
        ((0.0, 30.0, 0.0), (-90.0, -60.0), false),
        ((10.0, -30.0, 0.0), (90.0, 60.0), true),
        ((0.0, 0.0, 35.0), (110.0, -70.0), false),
        ((-10.0, 0.0, -35.0), (-110.0, 70.0), true),
        ((5.0, 25.0, 25.0), (0.0, 0.0), false),
        ((-5.0, -25.0, 25.0), (-200.0, 0.0), false),
        ((15.0, 20.0, -30.0), (180.0, 90.0), true),
        ((0.0, -40.0, -10.0), (40.0, -110.0), false),
        // Into the image's corners, cut by its border.
        ((0.0, 20.0, 25.0), (-160.0, -110.0), false),
        ((-20.0, -20.0, 25.0), (160.0, -110.0), true),
        ((10.0, 25.0, -20.0), (-160.0, 110.0), false),
        ((0.0, -20.0, -25.0), (160.0, 110.0), false),
        // Steeper tilts near the middle, which pin the principal point down.
        ((0.0, 45.0, 10.0), (-40.0, 30.0), false),
        ((-10.0, -10.0, 45.0), (30.0, 40.0), true),
        ((5.0, -45.0, -15.0), (20.0, -30.0), false),
        ((10.0, 10.0, -45.0), (-30.0, -40.0), false),
    ];
    for (i, (pose, offset, occlude)) in views.into_iter().enumerate() {
        let scene = Scene::new(truth, board(), pose, 420.0, offset);
        // A hand over the middle of the board's image, reaching past its top edge.
        let occluder = occlude.then(|| {
            let s = scene.board.square_mm();
            let outline: Vec<_> = [(0.0, 0.0), (7.0, 0.0), (7.0, 5.0), (0.0, 5.0)]
                .iter()
                .filter_map(|&(x, y)| scene.project(&nalgebra::Point3::new(x * s, y * s, 0.0)))
                .collect();
            let min = |f: fn(&nalgebra::Point2<f64>) -> f64| {
                outline.iter().map(f).fold(f64::INFINITY, f64::min)
            };
            let max = |f: fn(&nalgebra::Point2<f64>) -> f64| {
                outline.iter().map(f).fold(f64::NEG_INFINITY, f64::max)
            };
            let (x0, x1, y0, y1) = (min(|p| p.x), max(|p| p.x), min(|p| p.y), max(|p| p.y));
            let (w, h) = (x1 - x0, y1 - y0);
            (x0 + 0.4 * w, y0 - 20.0, x0 + 0.62 * w, y0 + 0.7 * h)
        });
        let look = Look {
            occluder,
            noise_sigma: 0.01,
            seed: i as u64,
            ..Look::default()
        };
        let image = render(&scene, look);
        let pixels: Vec<u16> = image
            .pixels
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16)
            .collect();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(960, 720, pixels)
            .unwrap()
            .save(dir.join(format!("charuco_{i:02}.png")))
            .unwrap();
    }
    let (stdout, _) = rig(
        &[
            "calibrate",
            "intrinsics",
            "--images",
            "charuco_*.png",
            "--board",
            "charuco",
            "--squares",
            "7x5",
            "--square",
            "30",
            "--marker",
            "22",
            "--dictionary",
            "5x5_100",
            "--json",
        ],
        &dir,
    );
    let result = json(&stdout);
    let corners: Vec<u64> = result["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|image| image["corners"].as_u64().unwrap_or(0))
        .collect();
    let all = board().corner_count() as u64;
    let partial = corners.iter().filter(|&&c| c > 0 && c < all).count();
    let k = truth.intrinsics;
    let value = |key: &str| result[key].as_f64().unwrap();
    let focal_error = ((value("fx") - k.fx) / k.fx)
        .abs()
        .max(((value("fy") - k.fy) / k.fy).abs());
    let principal_error = (value("cx") - k.cx).hypot(value("cy") - k.cy);
    eprintln!(
        "ChArUco intrinsics: corners per image {corners:?} of {all} ({partial} partial), focal \
         error {:.4} %, principal point error {principal_error:.3} px (cx {:+.3}, cy {:+.3}; \
         std {}), k1 {} (true {}), rms {} px",
        focal_error * 100.0,
        value("cx") - k.cx,
        value("cy") - k.cy,
        result["quality"]["principal_point_std_px"],
        result["dist"][0],
        truth.distortion.k1,
        result["rms_px"]
    );
    assert_eq!(result["images_found"], 16, "{result}");
    assert!(partial >= 3, "only {partial} partial views: {corners:?}");
    assert!(focal_error < 0.002, "{result}");
    assert!(principal_error < 1.0, "{result}");
    assert!(value("rms_px") < 0.15, "{result}");
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    assert_eq!(file.camera.model.width, 960);
    let record = file.history.last().unwrap();
    assert_eq!(record.section, "camera");
    assert!(
        record
            .method
            .starts_with("ChArUco 7x5 squares 30 mm, markers 22 mm 5X5_100, 16 of 16 images"),
        "{}",
        record.method
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A ChArUco board needs its marker size; without it the command says which flag is missing
/// before reading any image. So with the other flags a board needs, or that belong to the
/// other kind of board.
#[test]
fn a_charuco_board_without_its_marker_size_is_refused_naming_the_flag() {
    let dir = temp_dir("charuco-no-marker");
    let stderr = rig_failing(
        &[
            "calibrate",
            "intrinsics",
            "--images",
            "none_*.png",
            "--board",
            "charuco",
            "--squares",
            "7x5",
            "--square",
            "30",
        ],
        &dir,
    );
    assert!(stderr.contains("--marker"), "{stderr}");
    assert!(!stderr.contains("no files match"), "{stderr}");
    assert!(!dir.join("calibration.toml").exists());
    // The other misfits name their flag and value too.
    let base = ["calibrate", "intrinsics", "--images", "none_*.png"];
    for (extra, wanted) in [
        (&["--square", "25"][..], &["--pattern"][..]),
        (
            &["--pattern", "9x6", "--square", "25", "--marker", "18"][..],
            &["--marker", "--board charuco"][..],
        ),
        (
            &[
                "--board",
                "charuco",
                "--squares",
                "7",
                "--square",
                "30",
                "--marker",
                "22",
            ][..],
            &["--squares", "'7'"][..],
        ),
        (
            &[
                "--board",
                "charuco",
                "--squares",
                "7x5",
                "--square",
                "30",
                "--marker",
                "31",
            ][..],
            &["--marker 31", "--square 30"][..],
        ),
        (
            &[
                "--board",
                "charuco",
                "--squares",
                "7x5",
                "--square",
                "30",
                "--marker",
                "22",
                "--dictionary",
                "7x7_9",
            ][..],
            &["--dictionary", "7x7_9"][..],
        ),
    ] {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let stderr = rig_failing(&args, &dir);
        for text in wanted {
            assert!(stderr.contains(text), "{args:?}: {stderr}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Writes 16-bit gray PNGs.
fn write_png16(path: &Path, width: u32, height: u32, samples: &[u16]) {
    image::ImageBuffer::<image::Luma<u16>, _>::from_raw(width, height, samples.to_vec())
        .unwrap()
        .save(path)
        .unwrap();
}

#[test]
fn radiometric_steps_through_the_cli_recover_an_srgb_camera_and_a_vignetting_lens() {
    use sim::sensor::Response;
    use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
    let dir = temp_dir("radiometry-cli");
    let config = SyntheticScanConfig {
        views: 2,
        lights: 4,
        width: 96,
        height: 80,
        ..SyntheticScanConfig::default()
    };
    let (w, h) = (config.width, config.height);
    let n = (w * h) as usize;
    let scan = SyntheticScan::new(&config).unwrap();
    let camera = SensorModel {
        response: Response::Srgb,
        vignetting: 0.5,
        ..scan.sensor
    };
    let calibration = scan.calibration("2026-12-17T00:00:00Z");
    calibration.save(&dir.join("calibration.toml")).unwrap();
    let trace = scan.trace(0);
    let radiance = scan.radiance(&trace, 0);
    write_png16(&dir.join("dark.png"), w, h, &camera.dark_frame(n, 1));

    // The exposure series: 4 frames at each of 9 exposures.
    std::fs::create_dir_all(dir.join("series")).unwrap();
    let exposures = [600u32, 1000, 1600, 2600, 4200, 6800, 11_000, 18_000, 30_000];
    let mut listed = Vec::new();
    for (e, &exposure_us) in exposures.iter().enumerate() {
        let sensor = SensorModel {
            exposure_us,
            ..camera
        };
        for k in 0..4u64 {
            let frame = sensor.expose_image(&radiance, w, 100 + 10 * e as u64 + k);
            let name = format!("series/e{e}-{k}.png");
            write_png16(&dir.join(&name), w, h, &frame);
            listed.push(exposure_us.to_string());
        }
    }
    let list = listed.join(",");
    let message = rig_failing(
        &[
            "calibrate",
            "response",
            "--images",
            "series/*.png",
            "--exposures",
            "1000,2000",
            "--dark",
            "dark.png",
        ],
        &dir,
    );
    assert!(
        message.contains("36 images") && message.contains("--exposures gives 2"),
        "{message}"
    );
    let (stdout, _) = rig(
        &[
            "calibrate",
            "response",
            "--images",
            "series/*.png",
            "--exposures",
            &list,
            "--dark",
            "dark.png",
            "--json",
        ],
        &dir,
    );
    let summary = json(&stdout);
    assert_eq!(summary["linear"], false, "{summary}");
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    let response = file.radiometry.as_ref().unwrap().response.clone().unwrap();
    let response_error = (0..=200)
        .map(|i| i as f64 / 200.0)
        .map(|u| (response.inverse_at(u) - Response::Srgb.decode(u)).abs())
        .fold(0.0, f64::max);

    // The flat-field: 4 frames of a uniform target; a dark frame of another size is refused.
    std::fs::create_dir_all(dir.join("flat")).unwrap();
    for k in 0..4u64 {
        let frame = camera.expose_image(&vec![0.5; n], w, 200 + k);
        write_png16(&dir.join(format!("flat/f{k}.png")), w, h, &frame);
    }
    write_png16(&dir.join("small-dark.png"), 4, 4, &[256; 16]);
    let message = rig_failing(
        &[
            "calibrate",
            "flat-field",
            "--images",
            "flat/*.png",
            "--dark",
            "small-dark.png",
        ],
        &dir,
    );
    assert!(
        message.contains("small-dark.png") && message.contains("4×4"),
        "{message}"
    );
    rig(
        &[
            "calibrate",
            "flat-field",
            "--images",
            "flat/*.png",
            "--dark",
            "dark.png",
        ],
        &dir,
    );
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    let flat = file
        .radiometry
        .as_ref()
        .unwrap()
        .flat_field
        .clone()
        .unwrap();
    let flat_error = (0..n)
        .map(|i| {
            let (x, y) = ((i % w as usize) as f64, (i / w as usize) as f64);
            (flat.gain(x, y) / camera.vignetting_gain(x, y, w, h) - 1.0).abs()
        })
        .fold(0.0, f64::max);

    // The drift reference, from a two-view capture of a static tile whose LEDs dim by 3 % in
    // the second view; a region outside the frame is refused naming it.
    let region = [2u32, 2, 14, 12];
    let tile = |led: usize, output: f32| -> Vec<f32> {
        let mut r = vec![0.0f32; n];
        for y in region[1]..region[3] {
            for x in region[0]..region[2] {
                r[(y * w + x) as usize] = (0.3 + 0.05 * led as f32) * output;
            }
        }
        r
    };
    let plan = rig::sequencer::ScanPlan {
        views: vec![0.0, 1.0],
        lights: (0..4).collect(),
        level: 100,
        exposure: rig::sequencer::ExposurePlan::Fixed(10_000),
        dark_frames: true,
        settle: std::time::Duration::ZERO,
        discard_frames: 0,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let now = std::time::SystemTime::now();
    let manifest = mvps_rig::store::ScanManifest::for_plan("tile", &plan, (w, h), now);
    let capture = dir.join("tile-capture");
    let mut writer = mvps_rig::store::ScanWriter::create(&capture, manifest, &calibration).unwrap();
    for view in 0..2 {
        let dark = camera.dark_frame(n, 300 + view as u64);
        let png = formats::png16::encode_png16_channels(w, h, 1, &dark).unwrap();
        writer
            .commit_encoded(view, rig::sequencer::FrameKind::Dark, &png, 10_000, now)
            .unwrap();
        for led in 0..4usize {
            let output = if view == 0 { 1.0 } else { 0.97 };
            let frame =
                camera.expose_image(&tile(led, output), w, 310 + 10 * view as u64 + led as u64);
            let png = formats::png16::encode_png16_channels(w, h, 1, &frame).unwrap();
            writer
                .commit_encoded(
                    view,
                    rig::sequencer::FrameKind::Light(led as u16),
                    &png,
                    10_000,
                    now,
                )
                .unwrap();
        }
    }
    writer.finish().unwrap();
    let message = rig_failing(
        &[
            "calibrate",
            "drift",
            "--scan",
            "tile-capture",
            "--region",
            "90,2,100,12",
        ],
        &dir,
    );
    assert!(
        message.contains("90,2,100,12") && message.contains("96×80"),
        "{message}"
    );
    let (stdout, _) = rig(
        &[
            "calibrate",
            "drift",
            "--scan",
            "tile-capture",
            "--region",
            "2,2,14,12",
            "--json",
        ],
        &dir,
    );
    let summary = json(&stdout);
    let capture_drift = summary["capture_drift"].as_f64().unwrap();
    let file = CalibrationFile::load(&dir.join("calibration.toml")).unwrap();
    let radiometry = file.radiometry.clone().unwrap();
    let drift = radiometry.drift.clone().unwrap();
    assert_eq!(drift.levels.len(), 4);
    // The recorded level of LED 3 is the tile's light, linearised and flat-fielded: its
    // radiance times the sensor's scale, independent of the encoding.
    let expected = camera.mean_electrons(0.45) * camera.gain / 65535.0;
    let level_error = drift.levels[3] / expected - 1.0;
    eprintln!(
        "through the CLI: sRGB response max error {response_error:.4}, flat-field max error \
         {flat_error:.4} (corner gain {:.3}), drift during the capture {capture_drift:.4} \
         (injected 0.03), LED 3 reference level off by {:.4}",
        flat.corner_gain, level_error
    );
    // Bounds about 1.5× what this test measured (sRGB 0.013 of full scale; flat-field 2.8 %,
    // at the corners, where the response's error shows; drift 0.035 for 0.03 injected).
    assert!(response_error < 0.02, "{response_error}");
    assert!(flat_error < 0.04, "{flat_error}");
    assert!((capture_drift - 0.03).abs() < 0.01, "{capture_drift}");
    assert!(level_error.abs() < 0.02, "{level_error}");
    let history: Vec<&str> = file.history.iter().map(|r| r.section.as_str()).collect();
    assert_eq!(
        history,
        [
            "radiometry.response",
            "radiometry.flat_field",
            "radiometry.drift"
        ]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Scans the simulated demo object into `root/<name>` (4 views × 12 LEDs at 96×80) with
/// `extra` arguments; the scan folder.
fn sim_scan(root: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let mut args = vec![
        "scan",
        "--object",
        name,
        "--sim",
        "--fast-sim",
        "--resolution",
        "96x80",
        "--views",
        "4",
        "--lights",
        "12",
        "--out",
    ];
    let out = root.to_string_lossy().into_owned();
    args.push(&out);
    args.extend_from_slice(extra);
    rig(&args, root);
    let folders: Vec<PathBuf> = std::fs::read_dir(root.join(name))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(folders.len(), 1, "{folders:?}");
    folders[0].clone()
}

/// The median over `mask` of |a / b − 1|.
fn median_ratio_error(a: &[f32], b: &[f32], mask: &[bool]) -> f64 {
    let mut errors: Vec<f64> = a
        .iter()
        .zip(b)
        .zip(mask)
        .filter(|((a, b), m)| **m && a.is_finite() && **b > 0.0)
        .map(|((a, b), _)| (*a as f64 / *b as f64 - 1.0).abs())
        .collect();
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

/// The repeated reference LED on the simulator: LEDs injected 8 % bright at the first lit
/// frame and settling to 4 % dim. The scan records the drift curve from its reference frames,
/// it follows the injected output at every light frame, and the priors' correction brings the
/// normals and albedo back to those of a scan of steady LEDs; and room light injected into the
/// simulator is what the scan records from its dark frames, warned about.
#[test]
fn the_reference_led_recovers_the_injected_drift_and_the_dark_frames_the_ambient_light() {
    use mvps_rig::store::{FrameKind, read_journal, read_manifest};
    use reconstruction::priors::photometric::{angular_error, least_squares};
    use reconstruction::priors::preprocess::PsStack;
    let root = crate::support::scratch("led-drift");
    std::fs::create_dir_all(&root).unwrap();
    let injected = sim::LedDrift {
        start: 0.08,
        end: -0.04,
        frames: 30.0,
    };
    let steady = sim_scan(&root, "steady", &[]);
    let drifting = sim_scan(&root, "drifting", &["--sim-led-drift", "0.08,-0.04,30"]);
    let manifest = read_manifest(&drifting).unwrap();
    assert_eq!(
        manifest.reference_led,
        Some(0),
        "the first light by default"
    );
    let curve = manifest
        .radiometry
        .as_ref()
        .and_then(|r| r.led_drift.clone())
        .expect("the scan records its drift curve");
    assert_eq!(curve.points.len(), 2 * 4);

    // The truth: the k-th lit frame the virtual camera took had output factor(k), and the
    // curve is relative to the first (the first reference frame).
    let mut lit = 0u64;
    let mut recovery_error = 0.0f64;
    for (order, entry) in read_journal(&drifting).unwrap().iter().enumerate() {
        if entry.frame == FrameKind::Dark {
            continue;
        }
        let truth = injected.factor(lit) / injected.factor(0);
        lit += 1;
        if let FrameKind::Light(_) = entry.frame {
            recovery_error =
                recovery_error.max((curve.factor_at(order as f64) / truth - 1.0).abs());
        }
    }
    let injected_range = injected.factor(lit - 1) / injected.factor(0) - 1.0;

    // Normals and albedo of every view against the steady scan's, with the correction and
    // without it (the record taken out of scan.toml).
    let maps = |dir: &Path| -> Vec<(reconstruction::priors::photometric::NormalMap, Vec<bool>)> {
        (0..4)
            .map(|view| {
                let stack = PsStack::from_scan_view(dir, view).unwrap();
                (least_squares(&stack), stack.mask)
            })
            .collect()
    };
    let reference = maps(&steady);
    let corrected = maps(&drifting);
    let mut stripped = manifest.clone();
    stripped.radiometry = None;
    std::fs::write(
        drifting.join("scan.toml"),
        toml::to_string_pretty(&stripped).unwrap(),
    )
    .unwrap();
    let uncorrected = maps(&drifting);
    // The curve is relative to the scan's start (the LEDs 8 % bright then), so the corrected
    // albedo is the start's: 8 % high in absolute terms. What the correction fixes is the
    // albedo's consistency across lights and views, compared here after one scale for the
    // whole scan (the median ratio over every view).
    let errors = |maps: &[(reconstruction::priors::photometric::NormalMap, Vec<bool>)]| {
        let mut ratios: Vec<f64> = Vec::new();
        for ((map, _), (truth, mask)) in maps.iter().zip(&reference) {
            for ((a, b), m) in map.albedo.iter().zip(&truth.albedo).zip(mask) {
                if *m && a.is_finite() && *b > 0.0 {
                    ratios.push(*a as f64 / *b as f64);
                }
            }
        }
        ratios.sort_by(f64::total_cmp);
        let scale = ratios[ratios.len() / 2] as f32;
        let (mut normal, mut albedo, mut raw_albedo) = (0.0, 0.0, 0.0);
        for ((map, _), (truth, mask)) in maps.iter().zip(&reference) {
            normal += angular_error(&map.normals, &truth.normals).mean_deg / 4.0;
            let scaled: Vec<f32> = map.albedo.iter().map(|a| a / scale).collect();
            albedo += median_ratio_error(&scaled, &truth.albedo, mask) / 4.0;
            raw_albedo += median_ratio_error(&map.albedo, &truth.albedo, mask) / 4.0;
        }
        (normal, albedo, raw_albedo, scale)
    };
    let (corrected_deg, corrected_albedo, corrected_raw, corrected_scale) = errors(&corrected);
    let (uncorrected_deg, uncorrected_albedo, uncorrected_raw, uncorrected_scale) =
        errors(&uncorrected);

    // Room light: 0.02 radiance units on every pixel.
    let ambient_scan = sim_scan(
        &root,
        "ambient",
        &["--sim-ambient", "0.02", "--no-reference-led"],
    );
    let ambient_manifest = read_manifest(&ambient_scan).unwrap();
    assert_eq!(ambient_manifest.reference_led, None);
    let ambient = ambient_manifest
        .radiometry
        .as_ref()
        .and_then(|r| r.ambient.clone())
        .expect("the scan records its ambient light");
    let dark_ambient = read_manifest(&steady)
        .unwrap()
        .radiometry
        .and_then(|r| r.ambient)
        .expect("and a dark room's");
    // What 0.02 radiance units read on the simulated sensor, fraction of full scale.
    let sensor = sim::synthetic::SyntheticScanConfig::default().sensor;
    let expected = sensor.expected_value(0.02) / 65535.0 - sensor.black_level / 65535.0;
    let ambient_error = (ambient.mean / expected - 1.0).abs();
    let warned = ambient_manifest
        .radiometry
        .as_ref()
        .is_some_and(|r| r.warnings.iter().any(|w| w.contains("ambient light")));
    std::fs::remove_dir_all(&root).unwrap();

    eprintln!(
        "LED drift injected +8 % → −4 % (τ 30 lit frames; {:+.2} % over the scan relative to \
         its start): curve max drift {:.4}, end drift {:+.4}, step noise {:.5}, end error \
         {:.5}; recovered at every light frame within {:.4}; normals vs the steady scan: \
         corrected {corrected_deg:.3}°, uncorrected {uncorrected_deg:.3}°; albedo (median \
         relative error after one scale for the scan): corrected {corrected_albedo:.4} (scale \
         {corrected_scale:.4}), uncorrected {uncorrected_albedo:.4} (scale \
         {uncorrected_scale:.4}); without the scale: corrected {corrected_raw:.4}, uncorrected \
         {uncorrected_raw:.4}; \
         ambient: expected {expected:.5} of full scale, recorded mean {:.5} (spread {:.6}, \
         max ratio to the lit signal {:?}), error {ambient_error:.4}; dark room {:.6}",
        100.0 * injected_range,
        curve.max_drift,
        curve.end_drift,
        curve.noise,
        curve.end_error,
        recovery_error,
        ambient.mean,
        ambient.spread,
        ambient.max_ratio,
        dark_ambient.mean,
    );
    assert!(
        recovery_error < 0.01,
        "drift recovered within {recovery_error}"
    );
    assert!(
        (curve.end_drift - injected_range).abs() < 0.01,
        "{curve:?} vs {injected_range}"
    );
    // Bounds about 2× what this test measured (drift 0.54 %, albedo 0.28 % against 2.4 %
    // uncorrected; normals 0.94° against 1.02°, the rest being the two scans' own noise).
    assert!(
        corrected_albedo < 0.006 && corrected_albedo < 0.25 * uncorrected_albedo,
        "{corrected_albedo} vs {uncorrected_albedo}"
    );
    assert!(
        corrected_deg + 0.04 < uncorrected_deg,
        "{corrected_deg}° vs {uncorrected_deg}°"
    );
    assert!(ambient_error < 0.05, "ambient {ambient:?} vs {expected}");
    assert!(ambient.spread < 0.1 * ambient.mean, "{ambient:?}");
    assert!(
        dark_ambient.mean.abs() < 0.05 * expected,
        "{dark_ambient:?}"
    );
    assert!(warned, "{:?}", ambient_manifest.radiometry);
}
