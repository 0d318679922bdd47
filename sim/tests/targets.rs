//! Calibration targets as the calibration procedures meet them: a chessboard whose squares sit
//! exactly where the board convention and the camera model put them, antialiased by area;
//! chrome spheres whose highlights sit at the analytic mirror point; matte spheres shaded exactly
//! as `sim::lights` says; and the simulated rig showing a target through the `Rig` traits.

use calibration::{CameraModel, Distortion, GrayImage};
use firmware_protocol::ControllerConfig;
use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use sim::camera::RadianceSource;
use sim::lights::LightModel;
use sim::sensor::SensorModel;
use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use sim::targets::{
    BoardRenderOptions, CalibrationScene, CalibrationTarget, ChessboardTarget, SphereSurface,
    random_board_poses, render_chessboard, render_sphere, render_sphere_through_lens,
    turntable_board_pose,
};
use sim::{CameraBehaviour, SimControllerConfig, SimulatedRig, SimulatedRigConfig};
use std::sync::Arc;

/// A 640×480 camera with a real lens's barrel distortion and an off-centre principal point.
fn distorted_camera() -> CameraModel {
    let mut camera = CameraModel::pinhole(640, 480, 55f64.to_radians());
    camera.intrinsics.cx += 7.3;
    camera.intrinsics.cy -= 4.1;
    camera.intrinsics.fy *= 1.002;
    camera.distortion = Distortion {
        k1: -0.18,
        k2: 0.09,
        p1: 0.0009,
        p2: -0.0006,
        k3: 0.0,
    };
    camera
}

fn frontal(distance_mm: f64, target: &ChessboardTarget) -> Isometry3<f64> {
    // Board centre on the optical axis.
    Isometry3::from_parts(
        Translation3::from(Vector3::new(0.0, 0.0, distance_mm) - target.centre().coords),
        UnitQuaternion::identity(),
    )
}

/// Checks every square's colour at the projection of its centre; returns how many were checked.
fn assert_squares_follow_the_convention(
    camera: &CameraModel,
    target: &ChessboardTarget,
    pose: &Isometry3<f64>,
    image: &GrayImage,
    options: &BoardRenderOptions,
) -> usize {
    let dark = (target.dark_albedo * options.irradiance) as f32;
    let light = (target.light_albedo * options.irradiance) as f32;
    let mut checked = 0;
    for b in -1..target.rows as i64 {
        for a in -1..target.columns as i64 {
            let s = target.square_mm;
            let centre = Point3::new((a as f64 + 0.5) * s, (b as f64 + 0.5) * s, 0.0);
            let pixel = camera.project(&(pose * centre)).unwrap();
            let value = image.sample(pixel.x, pixel.y);
            let expected = if target.is_dark(a, b) { dark } else { light };
            assert!(
                (value - expected).abs() < 0.02 * (light - dark),
                "square ({a}, {b}) at {pixel:?}: {value} where {expected} belongs"
            );
            checked += 1;
        }
    }
    checked
}

/// Where a dark–light edge crosses image row `v`, measured from the rendered pixels of that row
/// between columns `a` and `b`: with area sampling, the row's sum is each side's value times its
/// share of the strip, so the sum pins the crossing (exactly, for a straight edge).
fn edge_crossing(image: &GrayImage, v: i64, a: i64, b: i64) -> f64 {
    let left = image.get(a, v) as f64;
    let right = image.get(b, v) as f64;
    let sum: f64 = (a..=b).map(|u| image.get(u, v) as f64).sum();
    (sum + left * (a as f64 - 0.5) - right * (b as f64 + 0.5)) / (left - right)
}

#[test]
fn board_squares_and_edges_land_where_the_convention_and_the_lens_put_them() {
    let target = ChessboardTarget::new(9, 6, 20.0);
    let options = BoardRenderOptions {
        supersampling: 8,
        ..BoardRenderOptions::default()
    };
    let pinhole = CameraModel::pinhole(640, 480, 55f64.to_radians());
    let lens = distorted_camera();
    let tilted = Isometry3::from_parts(
        Translation3::from(Vector3::new(-95.0, -40.0, 520.0)),
        UnitQuaternion::from_euler_angles(0.45, -0.5, 0.25),
    );
    for (name, camera, pose) in [
        ("frontal pinhole", pinhole, frontal(450.0, &target)),
        ("tilted, distorted", lens, tilted),
    ] {
        let image = GrayImage::new(
            camera.width,
            camera.height,
            render_chessboard(&camera, &target, &pose, &options),
        );
        let squares =
            assert_squares_follow_the_convention(&camera, &target, &pose, &image, &options);
        assert_eq!(squares, 70, "{name}");
        // Vertical square edges (x = c·s) halfway between inner corners: where the rendered
        // row crosses each edge is where the edge projects in that row.
        let mut worst: f64 = 0.0;
        for r in 0..target.rows - 1 {
            for c in 0..target.columns {
                let s = target.square_mm;
                let edge_at = |y: f64| {
                    camera
                        .project(&(pose * Point3::new(c as f64 * s, y, 0.0)))
                        .unwrap()
                };
                let row = edge_at((r as f64 + 0.5) * s).y.round();
                // Board y where the edge meets that row (secant iterations).
                let (mut y0, mut y1) = (r as f64 * s + 0.3 * s, r as f64 * s + 0.7 * s);
                for _ in 0..30 {
                    let (f0, f1) = (edge_at(y0).y - row, edge_at(y1).y - row);
                    if (f1 - f0).abs() < 1e-15 {
                        break;
                    }
                    (y0, y1) = (y1, y1 - f1 * (y1 - y0) / (f1 - f0));
                }
                let projected = edge_at(y1).x;
                let centre = projected.floor() as i64;
                let crossing = edge_crossing(&image, row as i64, centre - 3, centre + 3);
                worst = worst.max((crossing - projected).abs());
            }
        }
        println!("{name}: worst edge offset {worst:.4} px");
        assert!(
            worst < 0.05,
            "{name}: an edge is {worst} px off its projection"
        );
    }
}

/// Area of the intersection of [x0, x1]×[y0, y1] with the dark squares of `target`.
fn dark_area(target: &ChessboardTarget, (x0, x1): (f64, f64), (y0, y1): (f64, f64)) -> f64 {
    let s = target.square_mm;
    let mut area = 0.0;
    for b in -1..target.rows as i64 {
        for a in -1..target.columns as i64 {
            if !target.is_dark(a, b) {
                continue;
            }
            let w = (x1.min((a + 1) as f64 * s) - x0.max(a as f64 * s)).max(0.0);
            let h = (y1.min((b + 1) as f64 * s) - y0.max(b as f64 * s)).max(0.0);
            area += w * h;
        }
    }
    area
}

#[test]
fn antialiasing_gives_each_pixel_and_region_its_area_fraction_of_dark() {
    let target = ChessboardTarget::new(7, 5, 10.0);
    let camera = CameraModel::pinhole(320, 240, 30f64.to_radians());
    // Frontal, off-centre by a fraction of a pixel: the board maps to the image by a scale, so
    // each pixel's footprint on the board is an exact square.
    let distance = 400.0;
    let pose = Isometry3::from_parts(
        Translation3::from(Vector3::new(-31.37, -19.81, distance)),
        UnitQuaternion::identity(),
    );
    let options = BoardRenderOptions {
        supersampling: 4,
        ..BoardRenderOptions::default()
    };
    let image = render_chessboard(&camera, &target, &pose, &options);
    let k = camera.intrinsics;
    let mm_per_px = distance / k.fx;
    let to_board = |u: f64, v: f64| {
        (
            (u - k.cx) * mm_per_px - pose.translation.x,
            (v - k.cy) * mm_per_px - pose.translation.y,
        )
    };
    let dark = target.dark_albedo * options.irradiance;
    let light = target.light_albedo * options.irradiance;
    let s = target.square_mm;
    let on_squares = |x: f64, y: f64| {
        x >= -s && y >= -s && x <= target.columns as f64 * s && y <= target.rows as f64 * s
    };
    let expected_mean = |u0: f64, u1: f64, v0: f64, v1: f64| {
        let (x0, y0) = to_board(u0, v0);
        let (x1, y1) = to_board(u1, v1);
        let fraction = dark_area(&target, (x0, x1), (y0, y1)) / ((x1 - x0) * (y1 - y0));
        light + (dark - light) * fraction
    };
    // Every pixel on the squares: one crossed by a single (axis-aligned) edge within the rotated
    // 4×4 grid's resolution of that edge (16 distinct sample columns: 1/32 of the pixel) of its
    // exact area fraction; one holding a corner, where two edges cross, within a quarter.
    let (width, height) = (camera.width as usize, camera.height as usize);
    let mut worst_pixel: f64 = 0.0;
    let mut worst_corner_pixel: f64 = 0.0;
    let mut straddling = 0;
    for y in 0..height {
        for x in 0..width {
            let (bx0, by0) = to_board(x as f64 - 0.5, y as f64 - 0.5);
            let (bx1, by1) = to_board(x as f64 + 0.5, y as f64 + 0.5);
            if !on_squares(bx0, by0) || !on_squares(bx1, by1) {
                continue;
            }
            let expected = expected_mean(
                x as f64 - 0.5,
                x as f64 + 0.5,
                y as f64 - 0.5,
                y as f64 + 0.5,
            );
            let got = image[y * width + x] as f64;
            if (expected - dark).abs() > 1e-9 && (expected - light).abs() > 1e-9 {
                straddling += 1;
            }
            let error = (got - expected).abs() / (light - dark);
            let crosses_x = (bx0 / s).floor() != (bx1 / s).floor();
            let crosses_y = (by0 / s).floor() != (by1 / s).floor();
            if crosses_x && crosses_y {
                worst_corner_pixel = worst_corner_pixel.max(error);
            } else {
                worst_pixel = worst_pixel.max(error);
            }
        }
    }
    assert!(
        straddling > 300,
        "only {straddling} pixels straddle an edge"
    );
    assert!(
        worst_pixel <= 1.0 / 32.0 + 1e-6,
        "a pixel is {worst_pixel} of the contrast off"
    );
    assert!(
        worst_corner_pixel <= 0.25,
        "a corner pixel is {worst_corner_pixel} of the contrast off"
    );
    // Regions: the mean over a block of pixels matches the area fraction far more closely.
    let mut worst_region: f64 = 0.0;
    for (x0, y0, size) in [(100, 78, 17), (120, 100, 23), (150, 80, 31), (200, 140, 13)] {
        let mut sum = 0.0;
        for y in y0..y0 + size {
            for x in x0..x0 + size {
                sum += image[y * width + x] as f64;
            }
        }
        let mean = sum / (size * size) as f64;
        let expected = expected_mean(
            x0 as f64 - 0.5,
            (x0 + size) as f64 - 0.5,
            y0 as f64 - 0.5,
            (y0 + size) as f64 - 0.5,
        );
        worst_region = worst_region.max((mean - expected).abs() / (light - dark));
    }
    println!(
        "worst edge pixel {worst_pixel:.4}, corner pixel {worst_corner_pixel:.4}, region {worst_region:.5} of the contrast"
    );
    assert!(
        worst_region < 0.01,
        "a region mean is {worst_region} of the contrast off"
    );
    assert_eq!(image.len(), width * height);
}

#[test]
fn blur_gradient_and_occluder_change_the_image_as_asked() {
    let target = ChessboardTarget::new(7, 5, 10.0);
    let camera = CameraModel::pinhole(320, 240, 50f64.to_radians());
    let pose = frontal(400.0, &target);
    let plain = BoardRenderOptions::default();
    let base = render_chessboard(&camera, &target, &pose, &plain);
    // Gradient: light squares at the board's two extreme corners differ by the ratio asked.
    let ratio = 2.0;
    let graded = render_chessboard(
        &camera,
        &target,
        &pose,
        &BoardRenderOptions {
            illumination_gradient: ratio,
            ..plain
        },
    );
    let ((x0, x1), (y0, y1)) = target.outline();
    let inset = 1.0;
    let corner_value = |image: &[f32], x: f64, y: f64| {
        let p = camera.project(&(pose * Point3::new(x, y, 0.0))).unwrap();
        GrayImage::new(camera.width, camera.height, image.to_vec()).sample(p.x, p.y) as f64
    };
    let low = corner_value(&graded, x0 + inset, y0 + inset);
    let high = corner_value(&graded, x1 - inset, y1 - inset);
    let span = (x1 - x0) + (y1 - y0);
    let expected = ratio.powf((span - 4.0 * inset) / span);
    assert!(
        (high / low / expected - 1.0).abs() < 0.01,
        "{high}/{low} vs {expected}"
    );
    // Occluder: dark inside the disc, untouched well outside it.
    let centre = Point2::new(160.0, 120.0);
    let occluded = render_chessboard(
        &camera,
        &target,
        &pose,
        &BoardRenderOptions {
            occluder: Some((centre, 20.0)),
            ..plain
        },
    );
    let w = camera.width as usize;
    assert!(occluded[120 * w + 160] < 0.05 && occluded[120 * w + 175] < 0.05);
    assert_eq!(occluded[120 * w + 200], base[120 * w + 200]);
    // Blur keeps the mean, lowers the contrast.
    let blurred = render_chessboard(
        &camera,
        &target,
        &pose,
        &BoardRenderOptions {
            blur_sigma_px: 2.0,
            ..plain
        },
    );
    let mean = |image: &[f32]| image.iter().map(|&v| v as f64).sum::<f64>() / image.len() as f64;
    assert!((mean(&blurred) / mean(&base) - 1.0).abs() < 1e-3);
    let max = |image: &[f32]| image.iter().fold(0.0f32, |m, &v| m.max(v));
    let min = |image: &[f32]| image.iter().fold(f32::MAX, |m, &v| m.min(v));
    assert!(max(&blurred) - min(&blurred) < max(&base) - min(&base));
}

#[test]
fn generated_board_poses_keep_the_board_in_view_and_cover_the_image() {
    let camera = distorted_camera();
    let target = ChessboardTarget::new(9, 6, 15.0);
    let poses = random_board_poses(&camera, &target, 18, 7);
    assert_eq!(poses.len(), 18);
    assert_eq!(poses, random_board_poses(&camera, &target, 18, 7), "seeded");
    let outline = target.outline_points(40);
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut tilts = Vec::new();
    let mut reached = [false; 4];
    for pose in &poses {
        for p in &outline {
            let px = camera.project(&(pose * p)).unwrap();
            assert!(
                px.x > -0.5 && px.y > -0.5 && px.x < w - 0.5 && px.y < h - 0.5,
                "board outside the image at {px:?}"
            );
            // Which image corners the boards reach (within 12 % of the size).
            let near_left = px.x < 0.12 * w;
            let near_right = px.x > 0.88 * w;
            let near_top = px.y < 0.12 * h;
            let near_bottom = px.y > 0.88 * h;
            reached[0] |= near_left && near_top;
            reached[1] |= near_right && near_top;
            reached[2] |= near_left && near_bottom;
            reached[3] |= near_right && near_bottom;
        }
        let normal = pose.rotation * Vector3::z();
        tilts.push(normal.angle(&Vector3::z()).to_degrees());
    }
    assert!(
        reached.iter().all(|&r| r),
        "image corners reached: {reached:?}"
    );
    let max_tilt = tilts.iter().cloned().fold(0.0, f64::max);
    let min_tilt = tilts.iter().cloned().fold(90.0, f64::min);
    assert!(
        max_tilt <= 45.0 + 1e-9 && max_tilt > 30.0,
        "tilts {tilts:?}"
    );
    assert!(min_tilt < 20.0, "tilts {tilts:?}");
}

/// The point on a sphere where a camera ray reflects toward the light: a fixed-point iteration
/// on the half-vector, independent of the renderer's ray tracing.
fn mirror_point(
    centre: &Point3<f64>,
    radius: f64,
    toward_light: impl Fn(&Point3<f64>) -> Vector3<f64>,
) -> Point3<f64> {
    let mut point = centre - centre.coords.normalize() * radius;
    for _ in 0..200 {
        let to_camera = -point.coords.normalize();
        let normal = (to_camera + toward_light(&point)).normalize();
        point = centre + normal * radius;
    }
    point
}

fn brightest_pixel(image: &[f32], width: u32) -> Point2<f64> {
    let (index, _) =
        image.iter().enumerate().fold(
            (0, f32::MIN),
            |best, (i, &v)| if v > best.1 { (i, v) } else { best },
        );
    Point2::new(
        (index % width as usize) as f64,
        (index / width as usize) as f64,
    )
}

#[test]
fn chrome_highlights_sit_at_the_analytic_mirror_point_for_distant_and_near_leds() {
    let config = SyntheticScanConfig::default();
    let rig = config.rig_geometry();
    let camera = rig.camera;
    let centre = Point3::new(14.0, -6.0, 505.0);
    let radius = 22.0;
    for model in [
        LightModel::Distant,
        LightModel::Near {
            profile_exponent: 1.0,
        },
    ] {
        let lights = config.light_rig().with_model(model);
        for led in [0, 17, 60, 95] {
            let image = render_sphere(
                &camera,
                &centre,
                radius,
                &SphereSurface::CHROME,
                &lights,
                led,
                2.0,
                8,
            );
            let expected = mirror_point(&centre, radius, |p| match model {
                LightModel::Distant => lights.direction(led).into_inner(),
                LightModel::Near { .. } => (lights.leds[led].position - p).normalize(),
            });
            let expected_px = camera.project(&expected).unwrap();
            let found = brightest_pixel(&image, camera.width);
            let offset = (found - expected_px).norm();
            assert!(
                offset <= 1.0,
                "{model:?} LED {led}: brightest pixel {found:?}, mirror point at {expected_px:?}"
            );
            // Bright enough to saturate the default sensor; the rest of the disc shows the dim
            // surround, the rest of the image is black.
            let peak = image.iter().cloned().fold(0.0f32, f32::max);
            assert!(
                SensorModel::default().expected_value(peak as f64) > 60_000.0,
                "{peak}"
            );
            let centre_px = camera.project(&centre).unwrap();
            let w = camera.width as usize;
            let disc = image[centre_px.y.round() as usize * w + centre_px.x.round() as usize];
            if (centre_px - expected_px).norm() > 5.0 {
                assert!((disc - 0.6 * 0.2).abs() < 1e-6, "disc {disc}");
            }
            assert_eq!(image[0], 0.0);
        }
    }
}

/// Where a camera ray meets a sphere (the test's own intersection).
fn ray_sphere(ray: &Vector3<f64>, centre: &Point3<f64>, radius: f64) -> Option<Point3<f64>> {
    let b = ray.dot(&centre.coords);
    let d = b * b - centre.coords.norm_squared() + radius * radius;
    (d >= 0.0).then(|| Point3::from(ray * (b - d.sqrt())))
}

#[test]
fn matte_spheres_shade_as_albedo_times_irradiance_times_cosine() {
    let config = SyntheticScanConfig::default();
    let camera = config.rig_geometry().camera;
    let lights = config.light_rig();
    let centre = Point3::new(-10.0, 8.0, 480.0);
    let radius = 30.0;
    let albedo = 0.7;
    let led = 40;
    let image = render_sphere(
        &camera,
        &centre,
        radius,
        &SphereSurface::Matte { albedo },
        &lights,
        led,
        4.0,
        1,
    );
    let mut checked = 0;
    for y in (0..camera.height).step_by(7) {
        for x in (0..camera.width).step_by(7) {
            let ray = camera.ray(&Point2::new(x as f64, y as f64)).into_inner();
            let got = image[(y * camera.width + x) as usize] as f64;
            let Some(point) = ray_sphere(&ray, &centre, radius) else {
                assert_eq!(got, 0.0, "({x}, {y}) is off the sphere");
                continue;
            };
            let normal = (point - centre) / radius;
            let incident = lights.incident(led, &point);
            let expected = albedo * incident.irradiance * normal.dot(&incident.direction).max(0.0);
            assert!(
                (got - expected).abs() < 1e-5,
                "({x}, {y}): {got} vs {expected}"
            );
            checked += 1;
        }
    }
    assert!(checked > 500, "{checked} pixels on the sphere");
}

#[test]
fn the_turntable_helpers_keep_targets_in_view_over_the_angles_a_calibration_uses() {
    let config = SyntheticScanConfig::default();
    let rig = config.rig_geometry();
    let camera = rig.camera;
    let board = ChessboardTarget::for_rig(&rig);
    let world_from_board = turntable_board_pose(&board);
    for degrees in (-60..=60).step_by(10) {
        let pose = rig.camera_from_world((degrees as f64).to_radians()) * world_from_board;
        // Printed face toward the camera, not too obliquely.
        let normal = pose.rotation * Vector3::z();
        let view = (pose * board.centre()).coords.normalize();
        assert!(normal.dot(&view) > 75f64.to_radians().cos(), "{degrees}°");
        for p in board.outline_points(10) {
            let px = camera.project(&(pose * p)).unwrap();
            assert!(
                camera.contains(&px),
                "{degrees}°: board leaves the image at {px:?}"
            );
        }
        // Squares stay large enough for a corner detector (≥ 8 px across).
        let a = camera.project(&(pose * board.corner(3, 2))).unwrap();
        let b = camera.project(&(pose * board.corner(4, 2))).unwrap();
        assert!(
            (a - b).norm() > 8.0,
            "{degrees}°: squares {} px",
            (a - b).norm()
        );
    }
    // Chrome sphere: at several table angles the sphere stays in view and mirrors every LED on
    // its visible side.
    let CalibrationTarget::ChromeSphereOnTurntable {
        radius_mm,
        centre_world,
    } = CalibrationTarget::chrome_sphere_on_turntable(&rig)
    else {
        unreachable!()
    };
    let lights = config.light_rig();
    let mut positions = Vec::new();
    for degrees in [0.0f64, 60.0, 120.0, 180.0, 240.0, 300.0] {
        let centre = rig.camera_from_world(degrees.to_radians()) * centre_world;
        let centre_px = camera.project(&centre).unwrap();
        positions.push(centre_px);
        let mut visible = 0;
        for led in 0..lights.leds.len() {
            let point = mirror_point(&centre, radius_mm, |p| {
                (lights.leds[led].position - p).normalize()
            });
            let normal = (point - centre) / radius_mm;
            let px = camera.project(&point).unwrap();
            if normal.dot(&(-point.coords.normalize())) > 0.05 && camera.contains(&px) {
                visible += 1;
            }
        }
        assert_eq!(visible, lights.leds.len(), "{degrees}°");
        let edge = camera
            .project(&(centre + Vector3::new(radius_mm, 0.0, 0.0)))
            .unwrap();
        assert!(camera.contains(&edge) && camera.contains(&centre_px));
    }
    // Turning the table moves the sphere.
    assert!(
        (positions[0] - positions[3]).norm() > 100.0,
        "{positions:?}"
    );
}

fn fast_controller() -> SimControllerConfig {
    SimControllerConfig {
        controller: ControllerConfig {
            steps_per_rev: 36_000,
            max_speed_steps_per_s: 400_000,
            accel_steps_per_s2: 4_000_000,
            ..ControllerConfig::default()
        },
        ..SimControllerConfig::default()
    }
}

fn small_rig(light_model: LightModel, sensor: SensorModel) -> SimulatedRigConfig {
    SimulatedRigConfig {
        scene: SyntheticScanConfig {
            views: 4,
            lights: 8,
            width: 160,
            height: 128,
            light_model,
            sensor,
            ..SyntheticScanConfig::default()
        },
        controller: fast_controller(),
        camera: CameraBehaviour {
            frame_interval: None,
            stale_frames: 0,
            ..CameraBehaviour::default()
        },
        ..SimulatedRigConfig::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_simulated_rig_shows_a_chrome_sphere_where_the_table_turned_it() {
    let config = small_rig(
        LightModel::Near {
            profile_exponent: 1.0,
        },
        SensorModel {
            noiseless: true,
            ..SensorModel::default()
        },
    );
    let rig_geometry = config.scene.rig_geometry();
    let scene = CalibrationScene::from_config(
        &config.scene,
        CalibrationTarget::chrome_sphere_on_turntable(&rig_geometry),
    );
    let source: Arc<dyn RadianceSource> = Arc::new(scene.clone());
    let sim = SimulatedRig::with_source(config.clone(), source)
        .await
        .unwrap();
    assert!(sim.rig.camera.describe().contains("chrome sphere"));
    // Its ground truth is the object scan's calibration.
    let truth = scene.ground_truth("test");
    let scan = SyntheticScan::new(&config.scene)
        .unwrap()
        .calibration("test");
    assert_eq!(truth.camera, scan.camera);
    assert_eq!(truth.turntable, scan.turntable);
    assert_eq!(truth.lights, scan.lights);

    let rig = &sim.rig;
    rig.turntable.home().await.unwrap();
    let angle = 50f64.to_radians();
    rig.turntable.move_to(angle).await.unwrap();
    let led = 3;
    rig.lights
        .set_light(led, rig.lights.max_level())
        .await
        .unwrap();
    let frame = rig.camera.capture().await.unwrap();

    let CalibrationTarget::ChromeSphereOnTurntable {
        radius_mm,
        centre_world,
    } = scene.target
    else {
        unreachable!()
    };
    let centre = scene.rig.camera_from_world(angle) * centre_world;
    let expected = render_sphere_through_lens(
        &scene.rig.camera,
        &centre,
        radius_mm,
        &SphereSurface::Chrome {
            reflectance: scene.rendering.chrome_reflectance,
            environment: scene.rendering.chrome_environment,
        },
        &scene.lights,
        led as usize,
        scene.rendering.led_radius_mm,
        scene.rendering.sphere_supersampling,
        scene.rendering.sphere_psf_sigma_px,
    );
    let mut saturated = 0;
    for (got, radiance) in frame.data.iter().zip(&expected) {
        let want = scene.sensor.expected_value(*radiance as f64);
        assert!((*got as f64 - want).abs() <= 1.0, "{got} vs {want}");
        saturated += (*got == u16::MAX) as usize;
    }
    assert!(saturated >= 1, "the highlight saturates");
    // A sphere elsewhere: the frame differs from the sphere at table angle 0.
    let at_zero = render_sphere(
        &scene.rig.camera,
        &(scene.rig.camera_from_world(0.0) * centre_world),
        radius_mm,
        &SphereSurface::CHROME,
        &scene.lights,
        led as usize,
        scene.rendering.led_radius_mm,
        1,
    );
    let moved = expected
        .iter()
        .zip(&at_zero)
        .filter(|(a, b)| (**a > 0.0) != (**b > 0.0))
        .count();
    assert!(moved > 500, "{moved} pixels changed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_simulated_rig_shows_the_board_on_the_turned_table_within_the_sensor_noise() {
    let config = small_rig(LightModel::Distant, SensorModel::default());
    let rig_geometry = config.scene.rig_geometry();
    let mut scene = CalibrationScene::from_config(
        &config.scene,
        CalibrationTarget::board_on_turntable(&rig_geometry),
    );
    scene.rendering.background = 0.05;
    let sim = SimulatedRig::with_source(config, Arc::new(scene.clone()))
        .await
        .unwrap();
    let rig = &sim.rig;
    rig.turntable.home().await.unwrap();
    let angle = -40f64.to_radians();
    rig.turntable.move_to(angle).await.unwrap();
    let led = 5;
    rig.lights
        .set_light(led, rig.lights.max_level())
        .await
        .unwrap();
    let frame = rig.camera.capture().await.unwrap();

    // Distant light on a plane is uniform irradiance: intensity × cos(normal, light).
    let pose = scene.camera_from_board(angle).unwrap();
    let face = -(pose.rotation * Vector3::z());
    let irradiance = scene.lights.leds[led as usize].intensity
        * face.dot(&scene.lights.direction(led as usize)).max(0.0);
    let CalibrationTarget::BoardOnTurntable { target, .. } = scene.target else {
        unreachable!()
    };
    let expected = render_chessboard(
        &scene.rig.camera,
        &target,
        &pose,
        &BoardRenderOptions {
            supersampling: scene.rendering.board_supersampling,
            background: scene.rendering.background,
            irradiance,
            ..BoardRenderOptions::default()
        },
    );
    let sensor = scene.sensor;
    let (mut sum, mut sum_sq) = (0.0, 0.0);
    for (got, radiance) in frame.data.iter().zip(&expected) {
        let r = *radiance as f64;
        let z = (*got as f64 - sensor.expected_value(r)) / sensor.noise_sigma(r).hypot(0.3);
        sum += z;
        sum_sq += z * z;
    }
    let n = expected.len() as f64;
    let (mean, rms) = (sum / n, (sum_sq / n).sqrt());
    assert!(
        mean.abs() < 0.05 && (rms - 1.0).abs() < 0.1,
        "residual mean {mean}, rms {rms}"
    );
    // The board is really there: light and dark squares both present in the frame.
    let lightest = expected.iter().cloned().fold(0.0f32, f32::max) as f64;
    assert!((lightest - target.light_albedo * irradiance).abs() < 1e-4);
}
