//! The light procedures measured against the ground truth of the analytic renderer in
//! `render` (and, where the data set is present, against DiLiGenT's ball).

mod render;

use super::calibrate::mean_image;
use super::highlight::highlight_in_disc;
use super::sphere::Disc;
use super::*;
use crate::camera::{CameraModel, Distortion, Intrinsics};
use crate::file::LightKind;
use crate::image::GrayImage;
use crate::stats::upper_median;
use nalgebra::{Point2, Point3, Unit, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use render::*;

/// 800×600, 1600 px focal length, mild barrel distortion and an off-centre principal point.
fn camera() -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics {
            fx: 1600.0,
            fy: 1601.0,
            cx: 402.3,
            cy: 297.6,
            skew: 0.0,
        },
        distortion: Distortion {
            k1: -0.08,
            k2: 0.02,
            p1: 0.0004,
            p2: -0.0003,
            k3: 0.0,
        },
        width: 800,
        height: 600,
    }
}

/// The nominal object centre all tests use.
fn object_centre() -> Point3<f64> {
    Point3::new(0.0, 0.0, 500.0)
}

/// LEDs on two rings around the viewing axis, `distance_mm` from the object centre at 25°
/// and 40° off the axis (toward the camera), pointing at the centre as on a dome.
fn dome(count: usize, distance_mm: f64) -> Vec<Point3<f64>> {
    (0..count)
        .map(|k| {
            let polar = if k % 2 == 0 { 25f64 } else { 40f64 }.to_radians();
            let azimuth = std::f64::consts::TAU * k as f64 / count as f64 + 0.3;
            object_centre()
                + Vector3::new(
                    polar.sin() * azimuth.cos(),
                    polar.sin() * azimuth.sin(),
                    -polar.cos(),
                ) * distance_mm
        })
        .collect()
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.angle(b).to_degrees()
}

#[test]
fn a_sphere_is_located_within_half_a_millimetre_at_half_a_metre() {
    let model = camera();
    let radius = 25.0;
    let mut worst = 0.0f64;
    for (i, centre) in [
        Point3::new(0.0, 0.0, 500.0),
        Point3::new(-70.0, -35.0, 480.0),
        Point3::new(70.0, 40.0, 540.0),
    ]
    .iter()
    .enumerate()
    {
        let (ambient, _) = render_chrome(&model, centre, radius, &[], 10 + i as u64);
        let fit = locate_sphere(&ambient, &model, radius).unwrap();
        let error = (fit.centre_mm - centre).norm();
        let reprojected = model.project(centre).unwrap();
        eprintln!(
            "sphere at {centre:?}: centre error {error:.3} mm, {} edge points, edge RMS {:.3} px, centre_px off by {:.3} px",
            fit.edge_points,
            fit.rms_px,
            (fit.centre_px - reprojected).norm()
        );
        assert!(error < 0.5, "centre {:?} vs {centre:?}", fit.centre_mm);
        assert!(fit.rms_px < 0.1, "edge RMS {}", fit.rms_px);
        assert!(
            (fit.centre_px - reprojected).norm() < 0.05,
            "{:?}",
            fit.centre_px - reprojected
        );
        worst = worst.max(error);
    }
    eprintln!("worst sphere centre error {worst:.3} mm");
}

#[test]
fn distant_light_directions_come_within_a_fifth_of_a_degree() {
    let model = camera();
    let radius = 25.0;
    let directions: Vec<Unit<Vector3<f64>>> = dome(8, 500.0)
        .iter()
        .map(|p| Unit::new_normalize(p - object_centre()))
        .collect();
    let emitters: Vec<Option<Emitter>> = directions
        .iter()
        .map(|&direction| {
            Some(Emitter::Distant {
                direction,
                angular_radius_rad: 0.3f64.to_radians(),
            })
        })
        .collect();
    let positions = [
        Point3::new(-40.0, 10.0, 500.0),
        Point3::new(45.0, -20.0, 520.0),
    ];
    let chrome = positions
        .iter()
        .enumerate()
        .map(|(i, centre)| {
            let (ambient, light_images) =
                render_chrome(&model, centre, radius, &emitters, 100 * i as u64);
            ChromePosition {
                silhouette: Some(ambient),
                light_images,
            }
        })
        .collect();
    let input = LightCaptureSet {
        kind: LightKind::Distant,
        chrome,
        chrome_radius_mm: radius,
        matte: None,
        object_centre_mm: object_centre(),
        profile_exponent: 0.0,
        saturation_level: 1.0,
    };
    let report = calibrate_lights(&input, &model).unwrap();
    let errors: Vec<f64> = report
        .calibration
        .lights
        .iter()
        .zip(&directions)
        .map(|(light, truth)| angle_deg(&light.direction, truth))
        .collect();
    let worst = errors.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "distant directions: median error {:.4}°, worst {worst:.4}°, reported spread (median) {:?}°",
        upper_median(&mut errors.clone()),
        report.calibration.direction_error_deg
    );
    assert!(worst < 0.2, "errors {errors:?}");
    assert_eq!(report.calibration.kind, LightKind::Distant);
    assert!(!report.intensities_measured);
    assert!(
        report
            .per_light
            .iter()
            .all(|r| r.highlight_positions == [0, 1])
    );
    // Both positions saw the same directions, so their spread is small too.
    assert!(report.calibration.direction_error_deg.unwrap() < 0.2);
}

#[test]
fn a_saturated_highlight_is_centred_to_a_twentieth_of_a_pixel() {
    let model = camera();
    let centre = Point3::new(10.0, -5.0, 500.0);
    let radius = 25.0;
    let led = Point3::new(120.0, -90.0, 90.0);
    let emitter = Emitter::Near {
        position: led,
        radius_mm: 3.0,
    };
    let (ambient, images) = render_chrome(&model, &centre, radius, &[Some(emitter)], 7);
    assert!(images[0].pixels.contains(&1.0), "the highlight saturates");
    let sphere = locate_sphere(&ambient, &model, radius).unwrap();
    let found = locate_highlight(&images[0], &model, &sphere).unwrap();
    // Truth: the surface point whose normal bisects the directions to camera and LED, by
    // bisection along the great circle through the view and LED directions.
    let c = centre.coords;
    let toward = |n: &Vector3<f64>| {
        let p = centre + n * radius;
        let view = (-p.coords).normalize();
        let light = (led - p).normalize();
        (view + light).normalize()
    };
    let mut normal = (toward(&(-c.normalize())) + (-c.normalize())).normalize();
    for _ in 0..100 {
        normal = toward(&normal);
    }
    let truth = model.project(&(centre + normal * radius)).unwrap();
    let error = (found - truth).norm();
    eprintln!("saturated highlight: {error:.4} px from the true reflection point");
    for y in 270..277 {
        let row: Vec<String> = (442..451)
            .map(|x| format!("{:.3}", images[0].get(x, y)))
            .collect();
        eprintln!("{y}: {}", row.join(" "));
    }
    assert!(error < 0.05, "found {found:?}, truth {truth:?}");
}

#[test]
fn a_clipped_spot_under_a_non_gaussian_psf_is_centred_to_three_hundredths_of_a_pixel() {
    // A point source 80× brighter than full scale through a PSF with a wide halo (85 % in
    // σ = 0.8 px, 15 % in σ = 2 px), integrated over each pixel, clipped and noisy, at
    // sub-pixel positions all over a pixel: the profile fit assumes only symmetry.
    let (width, height) = (61usize, 61usize);
    let psf = |d2: f64| {
        [(0.8f64, 0.85f64), (2.0, 0.15)]
            .iter()
            .map(|(s, share)| share * (-d2 / (2.0 * s * s)).exp() / (std::f64::consts::TAU * s * s))
            .sum::<f64>()
    };
    let disc = Disc {
        width,
        pixels: (0..width * height).collect(),
    };
    let mut rng = StdRng::seed_from_u64(3);
    let mut worst = 0.0f64;
    for _ in 0..12 {
        let truth = Point2::new(30.0 + rng.random::<f64>(), 30.0 + rng.random::<f64>());
        let pixels: Vec<f32> = (0..width * height)
            .map(|i| {
                let (x, y) = (i % width, i / width);
                let irradiance: f64 = subsamples(x, y, 8)
                    .map(|s| psf((s - truth).norm_squared()))
                    .sum::<f64>()
                    / 64.0;
                let value = 0.1 + 400.0 * irradiance + NOISE_SIGMA * gaussian(&mut rng);
                value.clamp(0.0, 1.0) as f32
            })
            .collect();
        let image = GrayImage::new(width as u32, height as u32, pixels);
        assert!(image.pixels.contains(&1.0), "the spot saturates");
        let found = highlight_in_disc(&image, &disc).unwrap();
        worst = worst.max((found - truth).norm());
    }
    eprintln!("clipped spot, haloed PSF: worst error {worst:.4} px");
    assert!(worst < 0.03, "worst error {worst} px");
}

#[test]
fn a_near_light_is_recovered_from_its_mirror_images_by_reprojection() {
    let model = camera();
    let light = Point3::new(150.0, -260.0, 180.0);
    let spheres: Vec<SphereFit> = [
        Point3::new(-60.0, -40.0, 480.0),
        Point3::new(60.0, -40.0, 520.0),
        Point3::new(0.0, 50.0, 500.0),
    ]
    .iter()
    .map(|&centre_mm| SphereFit {
        centre_mm,
        radius_mm: 25.0,
        centre_px: model.project(&centre_mm).unwrap(),
        edge_points: 0,
        rms_px: 0.0,
    })
    .collect();
    let observed: Vec<(SphereFit, Point2<f64>)> = spheres
        .iter()
        .map(|sphere| {
            let point = mirror_point(sphere, &light);
            // The law of reflection holds there: the normal bisects camera and light.
            let normal = (point - sphere.centre_mm).normalize();
            let bisector = ((-point.coords).normalize() + (light - point).normalize()).normalize();
            assert!(
                (normal - bisector).norm() < 1e-12,
                "{normal:?} vs {bisector:?}"
            );
            (*sphere, model.project(&point).unwrap())
        })
        .collect();
    let start = light + Vector3::new(15.0, -10.0, 20.0);
    let (found, rms_px) = refine_near_light(&model, &observed, &start).unwrap();
    assert!((found - light).norm() < 1e-6, "{found:?} vs {light:?}");
    assert!(rms_px < 1e-8, "{rms_px}");
    assert!(matches!(
        refine_near_light(&model, &observed[..1], &start),
        Err(LightCalibrationError::TooFewRays { count: 1 })
    ));
}

#[test]
fn near_lights_are_triangulated_within_two_millimetres_and_intensities_within_a_percent() {
    let model = camera();
    let radius = 25.0;
    let profile_exponent = 1.0;
    let leds = dome(8, 500.0);
    let intensities: Vec<f64> = (0..leds.len())
        .map(|k| 1.0 + 0.08 * (k as f64 * 2.399).sin())
        .collect();
    let emitters: Vec<Option<Emitter>> = leds
        .iter()
        .map(|&position| {
            Some(Emitter::Near {
                position,
                radius_mm: 3.0,
            })
        })
        .collect();
    // Four positions spread about 150 mm across and 80 mm in depth.
    let positions = [
        Point3::new(-70.0, -35.0, 480.0),
        Point3::new(70.0, -30.0, 520.0),
        Point3::new(-10.0, 45.0, 540.0),
        Point3::new(40.0, 10.0, 450.0),
    ];
    let chrome = positions
        .iter()
        .enumerate()
        .map(|(i, centre)| {
            let (ambient, light_images) =
                render_chrome(&model, centre, radius, &emitters, 1000 * i as u64);
            ChromePosition {
                silhouette: Some(ambient),
                light_images,
            }
        })
        .collect();
    let truth = LightGeometry::Near {
        positions_mm: leds.clone(),
        axes: leds
            .iter()
            .map(|p| Unit::new_normalize(object_centre() - p))
            .collect(),
        profile_exponent,
        object_centre_mm: object_centre(),
    };
    let matte_radius = 40.0;
    let matte_images = render_matte(
        &model,
        &Point3::new(15.0, -10.0, 510.0),
        matte_radius,
        0.5,
        &truth,
        &intensities,
        77,
    );
    let input = LightCaptureSet {
        kind: LightKind::Near,
        chrome,
        chrome_radius_mm: radius,
        matte: Some(MatteCapture {
            silhouette: None,
            light_images: matte_images,
            radius_mm: matte_radius,
        }),
        object_centre_mm: object_centre(),
        profile_exponent,
        saturation_level: 1.0,
    };
    let report = calibrate_lights(&input, &model).unwrap();
    let calibration = &report.calibration;
    let position_errors: Vec<f64> = calibration
        .lights
        .iter()
        .zip(&leds)
        .map(|(light, truth)| (light.position_mm.unwrap() - truth).norm())
        .collect();
    let direction_errors: Vec<f64> = calibration
        .lights
        .iter()
        .zip(&leds)
        .map(|(light, truth)| angle_deg(&light.direction, &(truth - object_centre())))
        .collect();
    let mean_truth = intensities.iter().sum::<f64>() / intensities.len() as f64;
    let intensity_errors: Vec<f64> = calibration
        .lights
        .iter()
        .zip(&intensities)
        .map(|(light, truth)| (light.intensity / (truth / mean_truth) - 1.0).abs())
        .collect();
    let rms: Vec<f64> = report
        .per_light
        .iter()
        .map(|r| r.triangulation_rms_mm.unwrap())
        .collect();
    let worst = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "near lights at ~500 mm: position error median {:.3} mm, worst {:.3} mm; direction error worst {:.4}°; triangulation RMS worst {:.3} mm; intensity error worst {:.3} %",
        upper_median(&mut position_errors.clone()),
        worst(&position_errors),
        worst(&direction_errors),
        worst(&rms),
        100.0 * worst(&intensity_errors)
    );
    assert!(worst(&position_errors) < 2.0, "{position_errors:?}");
    assert!(worst(&intensity_errors) < 0.01, "{intensity_errors:?}");
    assert_eq!(calibration.profile_exponent, Some(profile_exponent));
    assert!(report.intensities_measured);
    for light in &calibration.lights {
        let axis = light.axis.unwrap();
        let to_centre = (object_centre() - light.position_mm.unwrap()).normalize();
        assert!((axis - to_centre).norm() < 1e-9);
    }
}

#[test]
fn intensities_from_a_matte_sphere_with_known_geometry_come_within_a_percent() {
    let model = camera();
    let directions: Vec<Unit<Vector3<f64>>> = dome(12, 500.0)
        .iter()
        .map(|p| Unit::new_normalize(p - object_centre()))
        .collect();
    let intensities: Vec<f64> = (0..directions.len())
        .map(|k| 0.7 + 0.05 * k as f64)
        .collect();
    let geometry = LightGeometry::Distant { directions };
    let centre = Point3::new(-20.0, 15.0, 480.0);
    let images = render_matte(&model, &centre, 40.0, 0.6, &geometry, &intensities, 5);
    let sphere = locate_sphere(&mean_image(&images).unwrap(), &model, 40.0).unwrap();
    let surface = LitSurface::from_sphere(&model, &sphere);
    let found = relative_intensities(&images, &surface, &geometry, 1.0).unwrap();
    let mean = intensities.iter().sum::<f64>() / intensities.len() as f64;
    let worst = found
        .iter()
        .zip(&intensities)
        .map(|(f, t)| (f / (t / mean) - 1.0).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "distant intensities: worst relative error {:.3} %",
        100.0 * worst
    );
    assert!(worst < 0.01, "{found:?}");
    assert!((found.iter().sum::<f64>() / found.len() as f64 - 1.0).abs() < 1e-12);
}

#[test]
fn triangulation_recovers_a_point_and_refuses_parallel_rays() {
    let target = Point3::new(10.0, -20.0, 30.0);
    let rays: Vec<_> = [
        Point3::new(0.0, 0.0, 500.0),
        Point3::new(100.0, 0.0, 480.0),
        Point3::new(0.0, 90.0, 520.0),
    ]
    .iter()
    .map(|o| (*o, Unit::new_normalize(target - o)))
    .collect();
    let (point, rms) = triangulate(&rays).unwrap();
    assert!((point - target).norm() < 1e-9 && rms < 1e-9);
    let parallel = [
        (Point3::new(0.0, 0.0, 0.0), Vector3::z_axis()),
        (Point3::new(1.0, 0.0, 0.0), Vector3::z_axis()),
    ];
    assert!(matches!(
        triangulate(&parallel),
        Err(LightCalibrationError::RaysNearlyParallel { .. })
    ));
    assert!(matches!(
        triangulate(&rays[..1]),
        Err(LightCalibrationError::TooFewRays { count: 1 })
    ));
}

#[test]
fn an_image_without_a_sphere_is_refused() {
    let model = camera();
    let mut rng = StdRng::seed_from_u64(3);
    let noise = GrayImage::new(
        model.width,
        model.height,
        (0..model.width * model.height)
            .map(|_| (BACKGROUND + NOISE_SIGMA * gaussian(&mut rng)) as f32)
            .collect(),
    );
    let error = locate_sphere(&noise, &model, 25.0).unwrap_err();
    assert!(
        matches!(error, LightCalibrationError::NoSphere { .. }),
        "{error}"
    );
    let flat = GrayImage::new(model.width, model.height, vec![0.3; 480_000]);
    assert!(matches!(
        locate_sphere(&flat, &model, 25.0),
        Err(LightCalibrationError::NoSphere { .. })
    ));
}

#[test]
fn a_sphere_cut_by_the_border_is_refused() {
    let model = camera();
    // 150 mm right of the axis at 500 mm: the disc runs past the right edge.
    let (ambient, _) = render_chrome(&model, &Point3::new(125.0, 0.0, 500.0), 25.0, &[], 4);
    let error = locate_sphere(&ambient, &model, 25.0).unwrap_err();
    assert!(
        matches!(
            error,
            LightCalibrationError::SphereTouchesBorder { max_x: 799, .. }
        ),
        "{error}"
    );
    assert!(error.to_string().contains("border"), "{error}");
}

#[test]
fn a_light_without_a_highlight_is_named() {
    let model = camera();
    let radius = 25.0;
    let leds = dome(4, 500.0);
    let mut emitters: Vec<Option<Emitter>> = leds
        .iter()
        .map(|&position| {
            Some(Emitter::Near {
                position,
                radius_mm: 3.0,
            })
        })
        .collect();
    // LED 2 is dead.
    emitters[2] = None;
    let chrome: Vec<ChromePosition> = [
        Point3::new(-60.0, 0.0, 500.0),
        Point3::new(60.0, 20.0, 500.0),
    ]
    .iter()
    .enumerate()
    .map(|(i, centre)| {
        let (ambient, light_images) =
            render_chrome(&model, centre, radius, &emitters, 50 * i as u64);
        ChromePosition {
            silhouette: Some(ambient),
            light_images,
        }
    })
    .collect();
    let sphere = locate_sphere(chrome[0].silhouette.as_ref().unwrap(), &model, radius).unwrap();
    assert!(matches!(
        locate_highlight(&chrome[0].light_images[2], &model, &sphere),
        Err(LightCalibrationError::NoHighlight { .. })
    ));
    let input = LightCaptureSet {
        kind: LightKind::Near,
        chrome,
        chrome_radius_mm: radius,
        matte: None,
        object_centre_mm: object_centre(),
        profile_exponent: 1.0,
        saturation_level: 1.0,
    };
    let error = calibrate_lights(&input, &model).unwrap_err();
    assert!(
        matches!(&error, LightCalibrationError::HighlightMissing { light: 2, missing, .. } if missing == &[0, 1]),
        "{error}"
    );
    assert!(error.to_string().contains("light 2"), "{error}");
}

/// Times a full 96-light near calibration at 612×512 (three chrome positions and a matte
/// sphere); a measurement, not an assertion on time. Run with
/// `cargo test -p calibration --release -- --ignored --nocapture calibration_of_96`.
#[test]
#[ignore = "benchmark: renders 384 frames"]
fn calibration_of_96_lights_at_612_by_512() {
    let model = CameraModel::pinhole(612, 512, 40f64.to_radians());
    let radius = 30.0;
    let leds = dome(96, 500.0);
    let emitters: Vec<Option<Emitter>> = leds
        .iter()
        .map(|&position| {
            Some(Emitter::Near {
                position,
                radius_mm: 5.0,
            })
        })
        .collect();
    let chrome = [
        Point3::new(-70.0, -30.0, 500.0),
        Point3::new(70.0, -20.0, 520.0),
        Point3::new(0.0, 60.0, 480.0),
    ]
    .iter()
    .enumerate()
    .map(|(i, centre)| {
        let (ambient, light_images) =
            render_chrome(&model, centre, radius, &emitters, 10_000 * i as u64);
        ChromePosition {
            silhouette: Some(ambient),
            light_images,
        }
    })
    .collect();
    let truth = LightGeometry::Near {
        positions_mm: leds.clone(),
        axes: leds
            .iter()
            .map(|p| Unit::new_normalize(object_centre() - p))
            .collect(),
        profile_exponent: 1.0,
        object_centre_mm: object_centre(),
    };
    let intensities = vec![1.0; leds.len()];
    let matte_images = render_matte(
        &model,
        &Point3::new(0.0, 0.0, 500.0),
        40.0,
        0.5,
        &truth,
        &intensities,
        9,
    );
    let input = LightCaptureSet {
        kind: LightKind::Near,
        chrome,
        chrome_radius_mm: radius,
        matte: Some(MatteCapture {
            silhouette: None,
            light_images: matte_images,
            radius_mm: 40.0,
        }),
        object_centre_mm: object_centre(),
        profile_exponent: 1.0,
        saturation_level: 1.0,
    };
    let started = std::time::Instant::now();
    let report = calibrate_lights(&input, &model).unwrap();
    let elapsed = started.elapsed();
    let errors: Vec<f64> = report
        .calibration
        .lights
        .iter()
        .zip(&leds)
        .map(|(l, t)| (l.position_mm.unwrap() - t).norm())
        .collect();
    eprintln!(
        "96 near lights, 3 chrome positions + matte, 612×512: calibrate_lights took {elapsed:.2?}; position error median {:.2} mm, worst {:.2} mm",
        upper_median(&mut errors.clone()),
        errors.iter().copied().fold(0.0, f64::max)
    );
    assert_eq!(report.calibration.lights.len(), 96);
}

/// The DiLiGenT ball (`ballPNG`): real images, published light directions, intensities and
/// ground-truth normals.
mod diligent {
    use super::*;
    use std::path::{Path, PathBuf};

    fn dataset() -> Option<PathBuf> {
        let dir = PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/data/diligent/ballPNG"
        ));
        if dir.join("filenames.txt").is_file() {
            Some(dir)
        } else {
            eprintln!(
                "skipped: the DiLiGenT ball is not at {} (copy ballPNG there to run this test)",
                dir.display()
            );
            None
        }
    }

    /// Rows of whitespace-separated numbers.
    fn table(path: &Path) -> Vec<Vec<f64>> {
        std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
            .collect()
    }

    /// The three channels of each light image, 16-bit scaled to 0–1.
    fn channels(dir: &Path) -> [Vec<GrayImage>; 3] {
        let names = std::fs::read_to_string(dir.join("filenames.txt")).unwrap();
        let mut out: [Vec<GrayImage>; 3] = Default::default();
        for name in names.lines().map(str::trim).filter(|n| !n.is_empty()) {
            let path = dir.join(name);
            let rgb = image::open(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
                .to_rgb16();
            let (w, h) = rgb.dimensions();
            for (c, channel) in out.iter_mut().enumerate() {
                let values: Vec<u16> = rgb.pixels().map(|p| p.0[c]).collect();
                channel.push(GrayImage::from_u16(w, h, &values));
            }
        }
        out
    }

    fn mask(dir: &Path) -> GrayImage {
        let mask = image::open(dir.join("mask.png")).unwrap().to_luma8();
        let (w, h) = mask.dimensions();
        GrayImage::new(w, h, mask.pixels().map(|p| p.0[0] as f32 / 255.0).collect())
    }

    #[test]
    fn intensities_recovered_from_the_ball_match_the_published_ones() {
        let Some(dir) = dataset() else {
            return;
        };
        let started = std::time::Instant::now();
        let images = channels(&dir);
        let loaded = started.elapsed();
        let (width, height) = (images[0][0].width, images[0][0].height);
        let mask = mask(&dir);
        // Both come in the OpenCV camera frame: the formats crate converts at its boundary.
        let normal_gt =
            formats::diligent::read_normals(&dir.join("Normal_gt.mat"), width, height).unwrap();
        let normals: Vec<Vector3<f64>> = normal_gt
            .iter()
            .enumerate()
            .map(|(i, n)| match mask.pixels[i] > 0.5 {
                true => Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64),
                false => Vector3::zeros(),
            })
            .collect();
        let surface = LitSurface::from_normal_map(width, height, &normals);
        let directions: Vec<Unit<Vector3<f64>>> =
            formats::diligent::read_light_directions(&dir.join("light_directions.txt"))
                .unwrap()
                .into_iter()
                .map(Unit::new_normalize)
                .collect();
        let published = table(&dir.join("light_intensities.txt"));
        assert_eq!(directions.len(), images[0].len());
        let geometry = LightGeometry::Distant { directions };
        let solve_started = std::time::Instant::now();
        for (c, channel_images) in images.iter().enumerate() {
            let found = relative_intensities(channel_images, &surface, &geometry, 1.0).unwrap();
            let truth: Vec<f64> = published.iter().map(|row| row[c]).collect();
            let mean = truth.iter().sum::<f64>() / truth.len() as f64;
            let errors: Vec<f64> = found
                .iter()
                .zip(&truth)
                .map(|(f, t)| (f / (t / mean) - 1.0).abs())
                .collect();
            let median = upper_median(&mut errors.clone());
            let worst = errors.iter().copied().fold(0.0, f64::max);
            let above_2_percent = errors.iter().filter(|&&e| e > 0.02).count();
            eprintln!(
                "DiLiGenT ball, channel {}: relative intensity error median {:.2} %, max {:.2} % ({above_2_percent} lights above 2 %) over {} lights, {} normal pixels",
                ["R", "G", "B"][c],
                100.0 * median,
                100.0 * worst,
                found.len(),
                surface.pixels.len()
            );
            // The published intensities were measured separately (on a white target) and
            // the ball has a weak specular lobe and shadows near the terminator. Measured:
            // medians 0.7–0.9 %; the worst are the four lights within 6° of the view axis,
            // 4–6.3 % low in every channel and with every n·l threshold tried (0.3, 0.6), a
            // systematic difference between ball and target, not noise. Bounds with margin.
            assert!(median < 0.015, "channel {c}: median error {median}");
            assert!(worst < 0.08, "channel {c}: max error {worst}");
        }
        eprintln!(
            "DiLiGenT ball: loading 96 RGB images {:.2?}, intensities for 3 channels {:.2?}",
            loaded,
            solve_started.elapsed()
        );
    }

    #[test]
    fn the_ball_mask_fits_a_sphere_silhouette() {
        let Some(dir) = dataset() else {
            return;
        };
        let mask = mask(&dir);
        // A pinhole so long that the projection is nearly orthographic, as DiLiGenT's is.
        let focal_px = 1e5;
        let model = CameraModel::pinhole(
            mask.width,
            mask.height,
            2.0 * (mask.width as f64 / 2.0 / focal_px).atan(),
        );
        let fit = locate_sphere(&mask, &model, 50.0).unwrap();
        let area = mask.pixels.iter().filter(|&&v| v > 0.5).count() as f64;
        let radius_px = focal_px * 50.0 / fit.centre_mm.z;
        eprintln!(
            "DiLiGenT ball mask: centre ({:.2}, {:.2}) px, radius {radius_px:.2} px (area gives {:.2}), {} edge points, edge RMS {:.3} px",
            fit.centre_px.x,
            fit.centre_px.y,
            (area / std::f64::consts::PI).sqrt(),
            fit.edge_points,
            fit.rms_px
        );
        // A binary mask's staircase edge is good to about a third of a pixel.
        assert!(fit.rms_px < 0.4, "edge RMS {}", fit.rms_px);
        assert!((radius_px - (area / std::f64::consts::PI).sqrt()).abs() < 1.0);
    }
}
