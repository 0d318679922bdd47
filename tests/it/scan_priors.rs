//! Photometric stereo on scans written by the capture side: a colour camera's scan, and the
//! radiometric corrections and ambient-light warnings on the simulator's rendered frames. These
//! need the scan store's writer and the simulator, so they live here rather than in the
//! reconstruction crate, which knows neither.

use calibration::file::CalibrationFile;
use calibration::radiometry::{DriftReference, FrameCorrector, region_level};
use calibration::stats::upper_median_f32;
use reconstruction::priors::preprocess::{PsStack, SATURATED, ViewRadiometry};
use std::path::Path;

/// Writes a one-view scan folder: `dark` then one frame per light, `channels` interleaved
/// samples a pixel, with `calibration` as its calibration.toml.
fn write_scan(
    dir: &Path,
    (width, height): (u32, u32),
    channels: u8,
    dark: &[u16],
    lights: &[Vec<u16>],
    calibration: &CalibrationFile,
) {
    use formats::png16::encode_png16_channels;
    use mvps_rig::store::{FrameKind, ScanManifest, ScanWriter};
    let plan = rig::sequencer::ScanPlan {
        views: vec![0.0],
        lights: (0..lights.len() as u16).collect(),
        level: 100,
        exposure: rig::sequencer::ExposurePlan::Fixed(1000),
        dark_frames: true,
        settle: std::time::Duration::ZERO,
        discard_frames: 0,
        retries: 0,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let now = std::time::SystemTime::now();
    let manifest = ScanManifest::for_plan("colour", &plan, (width, height), now);
    let mut writer = ScanWriter::create(dir, manifest, calibration).unwrap();
    let frames = std::iter::once((FrameKind::Dark, dark)).chain(
        (0u16..)
            .map(FrameKind::Light)
            .zip(lights.iter().map(Vec::as_slice)),
    );
    for (kind, samples) in frames {
        let png = encode_png16_channels(width, height, channels, samples).unwrap();
        writer.commit_encoded(0, kind, &png, 1000, now).unwrap();
    }
    writer.finish().unwrap();
}

#[test]
fn a_colour_scan_gives_the_normals_of_its_mono_equivalent() {
    use reconstruction::priors::photometric::{angular_error, least_squares};
    use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
    let config = SyntheticScanConfig {
        views: 1,
        lights: 12,
        width: 96,
        height: 80,
        ..SyntheticScanConfig::default()
    };
    let size = (config.width, config.height);
    let scan = SyntheticScan::new(&config).unwrap();
    let trace = scan.trace(0);
    let dark = scan.dark_frame(0);
    let mono: Vec<Vec<u16>> = (0..config.lights)
        .map(|led| scan.frame(&trace, led, 1 + led as u64))
        .collect();
    let mono_calibration = scan.calibration("2026-12-17T00:00:00Z");

    // The same surface, coloured, under LEDs of unequal colours: channel c of light j is
    // the mono frame's signal above black times albedo[c] and tint(j)[c].
    let albedo = [0.9, 0.6, 0.3];
    let tint = |j: usize| {
        let t = j as f64 * 0.7;
        [
            0.75 + 0.25 * t.sin(),
            0.8 + 0.2 * (1.3 * t).cos(),
            0.6 + 0.4 * (0.5 * t).sin().abs(),
        ]
    };
    let colour: Vec<Vec<u16>> = mono
        .iter()
        .enumerate()
        .map(|(j, frame)| {
            frame
                .iter()
                .zip(&dark)
                .flat_map(|(&m, &d)| {
                    (0..3).map(move |c| match m >= SATURATED {
                        true => u16::MAX,
                        false => {
                            let signal = m.saturating_sub(d) as f64 * albedo[c] * tint(j)[c];
                            d + signal.round() as u16
                        }
                    })
                })
                .collect()
        })
        .collect();
    let colour_dark: Vec<u16> = dark.iter().flat_map(|&d| [d; 3]).collect();
    let with_intensities = |per_channel: bool| {
        let mut calibration = mono_calibration.clone();
        let lights = calibration.lights.as_mut().unwrap();
        for (j, light) in lights.lights.iter_mut().enumerate() {
            let rgb = tint(j).map(|t| light.intensity * t);
            // What a calibration that averaged the channels would hold.
            light.intensity = rgb.iter().sum::<f64>() / 3.0;
            light.intensity_rgb = per_channel.then_some(rgb);
        }
        calibration
    };

    let root = crate::support::scratch("colour-ps");
    let normals_of = |name: &str, channels, dark: &[u16], frames: &[Vec<u16>], c: &_| {
        let dir = root.join(name);
        write_scan(&dir, size, channels, dark, frames, c);
        let stack = PsStack::from_scan_view(&dir, 0).unwrap();
        least_squares(&stack).normals
    };
    let mono_normals = normals_of("mono", 1, &dark, &mono, &mono_calibration);
    let colour_normals = normals_of("rgb", 3, &colour_dark, &colour, &with_intensities(true));
    let averaged_normals = normals_of(
        "rgb-mean",
        3,
        &colour_dark,
        &colour,
        &with_intensities(false),
    );
    std::fs::remove_dir_all(&root).unwrap();

    let per_channel = angular_error(&colour_normals, &mono_normals);
    let averaged = angular_error(&averaged_normals, &mono_normals);
    eprintln!(
        "colour vs mono normals over {} pixels: per-channel intensities mean {:.4}° \
         median {:.4}°; channel-mean intensities mean {:.3}° median {:.3}°",
        per_channel.pixels,
        per_channel.mean_deg,
        per_channel.median_deg,
        averaged.mean_deg,
        averaged.median_deg
    );
    assert!(per_channel.pixels > 1000, "{per_channel:?}");
    assert!(per_channel.mean_deg < 0.2, "{per_channel:?}");
    // The control: dividing the channels' mean by the lights' mean intensity, a coloured
    // surface under coloured LEDs tilts the normals; the per-channel division removes it.
    assert!(
        averaged.mean_deg > 5.0 * per_channel.mean_deg,
        "{averaged:?} vs {per_channel:?}"
    );
}

/// Mean angular error (degrees) of the least-squares normals of `dir`'s view against the
/// renderer's normals, the stack's albedo, and what the radiometric corrections measured.
fn ps_of(
    dir: &Path,
    truth: &[[f32; 3]],
) -> (
    f64,
    reconstruction::priors::photometric::NormalMap,
    ViewRadiometry,
) {
    use reconstruction::priors::photometric::{angular_error, least_squares};
    let (stack, radiometry) = PsStack::from_scan_view_with_radiometry(dir, 0).unwrap();
    let map = least_squares(&stack);
    (angular_error(&map.normals, truth).mean_deg, map, radiometry)
}

/// The median over `mask` of |a / b − 1|.
fn median_ratio_error(a: &[f32], b: &[f32], mask: &[bool]) -> f64 {
    let mut errors: Vec<f32> = a
        .iter()
        .zip(b)
        .zip(mask)
        .filter(|((a, b), m)| **m && a.is_finite() && b.is_finite() && **b > 0.0)
        .map(|((a, b), _)| (a / b - 1.0).abs())
        .collect();
    upper_median_f32(&mut errors) as f64
}

#[test]
fn radiometric_calibration_on_the_simulator_recovers_the_injected_camera_and_fixes_the_normals() {
    use calibration::GrayImage;
    use calibration::radiometry::{
        ExposureImage, RadiometricCalibration, ResponseOptions, calibrate_flat_field,
        calibrate_response,
    };
    use sim::sensor::{Response, SensorModel};
    use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
    let lights = 12;
    let config = SyntheticScanConfig {
        views: 1,
        lights,
        width: 96,
        height: 80,
        ..SyntheticScanConfig::default()
    };
    let (w, h) = (config.width, config.height);
    let n = (w * h) as usize;
    let scan = SyntheticScan::new(&config).unwrap();
    let clean = scan.sensor;
    // The injected camera: a webcam-like gamma 2.2 and a lens whose corners get 66 %.
    let camera = SensorModel {
        response: Response::Gamma { gamma: 2.2 },
        vignetting: 0.6,
        ..clean
    };
    let trace = scan.trace(0);
    let truth = trace.ground_truth();
    let radiance: Vec<Vec<f32>> = (0..lights).map(|j| scan.radiance(&trace, j)).collect();
    let dark = camera.dark_frame(n, 1);
    let black = calibration::radiometry::black_level_of(
        &dark.iter().map(|&v| v as f32 / 65535.0).collect::<Vec<_>>(),
    );

    // 1. The response, from an exposure series of the object under one LED, four frames
    // at each exposure.
    let exposures = [600u32, 1000, 1600, 2600, 4200, 6800, 11_000, 18_000, 30_000];
    let series: Vec<(f64, GrayImage)> = exposures
        .iter()
        .flat_map(|&exposure_us| (0..4).map(move |k| (exposure_us, k)))
        .map(|(exposure_us, k)| {
            let sensor = SensorModel {
                exposure_us,
                ..camera
            };
            let seed = exposure_us as u64 * 10 + k;
            let frame = sensor.expose_image(&radiance[0], w, seed);
            (exposure_us as f64, GrayImage::from_u16(w, h, &frame))
        })
        .collect();
    let shots: Vec<ExposureImage> = series
        .iter()
        .map(|(exposure, image)| ExposureImage {
            exposure: *exposure,
            image,
        })
        .collect();
    let response = calibrate_response(&shots, black, &ResponseOptions::default()).unwrap();
    let response_error = (0..=200)
        .map(|i| i as f64 / 200.0)
        .map(|u| (response.inverse_at(u) - camera.response.decode(u)).abs())
        .fold(0.0, f64::max);

    // 2. The flat-field, from four frames of a uniform target, linearised by that response.
    let only_response = RadiometricCalibration {
        response: Some(response.clone()),
        ..RadiometricCalibration::default()
    };
    let linearise = FrameCorrector::new(Some(&only_response), w, h).unwrap();
    let flats: Vec<Vec<f32>> = (0..4)
        .map(|k| {
            let frame = camera.expose_image(&vec![0.5; n], w, 20 + k);
            linearise.frame_light(&frame, Some(&dark), 1)
        })
        .collect();
    let flat_field = calibrate_flat_field(&flats, w, h, 6).unwrap();
    let flat_error = (0..n)
        .map(|i| {
            let (x, y) = ((i % w as usize) as f64, (i / w as usize) as f64);
            (flat_field.gain(x, y) / camera.vignetting_gain(x, y, w, h) - 1.0).abs()
        })
        .fold(0.0, f64::max);

    // 3. The drift reference: a static white tile in the image's corner, its level under
    // each LED recorded with the intensities (LEDs at their calibrated output).
    let region = [2u32, 2, 14, 12];
    let with_tile = |j: usize, output: f32| -> Vec<f32> {
        let mut r = radiance[j].clone();
        for y in region[1]..region[3] {
            for x in region[0]..region[2] {
                r[(y * w + x) as usize] = 0.25 + 0.03 * j as f32;
            }
        }
        r.iter().map(|v| v * output).collect()
    };
    let mut radiometry = RadiometricCalibration {
        flat_field: Some(flat_field.clone()),
        ..only_response.clone()
    };
    let corrector = FrameCorrector::new(Some(&radiometry), w, h).unwrap();
    let levels: Vec<f64> = (0..lights)
        .map(|j| {
            let frame = camera.expose_image(&with_tile(j, 1.0), w, 30 + j as u64);
            region_level(&corrector.frame_light(&frame, Some(&dark), 1), w, region)
        })
        .collect();
    let without_drift = radiometry.clone();
    radiometry.drift = Some(DriftReference {
        region,
        levels,
        warn_above: 0.2,
        capture_drift: None,
    });

    // The scan: LEDs still warming up (8 % bright at first, settling) and sagging a little.
    let output = |j: usize| (1.0 + 0.08 * (-(j as f64) / 3.0).exp() - 0.004 * j as f64) as f32;
    let frames: Vec<Vec<u16>> = (0..lights)
        .map(|j| camera.expose_image(&with_tile(j, output(j)), w, 40 + j as u64))
        .collect();
    let scan_dark = camera.dark_frame(n, 60);
    let clean_frames: Vec<Vec<u16>> = (0..lights)
        .map(|j| clean.expose_image(&with_tile(j, 1.0), w, 40 + j as u64))
        .collect();
    let clean_dark = clean.dark_frame(n, 60);

    let root = crate::support::scratch("radiometry-ps");
    let exact = scan.calibration("2026-12-17T00:00:00Z");
    let with = |radiometry: Option<&RadiometricCalibration>| CalibrationFile {
        radiometry: radiometry.cloned(),
        ..exact.clone()
    };
    let folder = |name: &str, dark: &[u16], frames: &[Vec<u16>], calibration: &CalibrationFile| {
        let dir = root.join(name);
        write_scan(&dir, (w, h), 1, dark, frames, calibration);
        ps_of(&dir, &truth.normals)
    };
    let (clean_deg, clean_map, _) = folder("clean", &clean_dark, &clean_frames, &with(None));
    let (raw_deg, raw_map, _) = folder("raw", &scan_dark, &frames, &with(None));
    let (full_deg, full_map, measured) =
        folder("full", &scan_dark, &frames, &with(Some(&radiometry)));
    let (no_drift_deg, no_drift_map, _) =
        folder("no-drift", &scan_dark, &frames, &with(Some(&without_drift)));
    // Against the same estimator on ideal frames: what the radiometry alone changes.
    let versus_clean = |map: &reconstruction::priors::photometric::NormalMap| {
        reconstruction::priors::photometric::angular_error(&map.normals, &clean_map.normals)
            .mean_deg
    };
    let (raw_vs, full_vs, no_drift_vs) = (
        versus_clean(&raw_map),
        versus_clean(&full_map),
        versus_clean(&no_drift_map),
    );
    let no_flat = RadiometricCalibration {
        flat_field: None,
        drift: radiometry.drift.clone(),
        ..only_response.clone()
    };
    let (_, no_flat_map, _) = folder("no-flat", &scan_dark, &frames, &with(Some(&no_flat)));
    std::fs::remove_dir_all(&root).unwrap();

    let drift_error = measured
        .drift
        .iter()
        .enumerate()
        .map(|(j, d)| (d.unwrap() / output(j) as f64 - 1.0).abs())
        .fold(0.0, f64::max);
    let full_albedo_error = median_ratio_error(&full_map.albedo, &clean_map.albedo, &truth.mask);
    let no_flat_albedo_error =
        median_ratio_error(&no_flat_map.albedo, &clean_map.albedo, &truth.mask);
    eprintln!(
        "response (gamma 2.2): max error {response_error:.4} of full scale, nonlinearity \
         {:.3}; flat-field: max error {:.4} (corner gain {:.3}, residual {:.4}); drift: max \
         error {:.4}; normals vs truth: clean {clean_deg:.3}°, uncorrected {raw_deg:.3}°, \
         corrected {full_deg:.3}°, without drift correction {no_drift_deg:.3}°; normals vs \
         the clean frames' normals: uncorrected {raw_vs:.3}°, corrected {full_vs:.3}°, \
         without drift correction {no_drift_vs:.3}°; albedo vs clean: corrected {:.4}, \
         without flat-field {:.4}",
        response.nonlinearity,
        flat_error,
        flat_field.corner_gain,
        flat_field.residual_rms,
        drift_error,
        full_albedo_error,
        no_flat_albedo_error,
    );
    // Bounds about 1.5–2× what this test measured (response 0.009 of full scale, flat-field
    // 1.5 %, drift 0.9 %), so noise does not flip it and a real regression does.
    assert!(!response.is_linear(), "{response:?}");
    assert!(
        response_error < 0.015,
        "response max error {response_error}"
    );
    assert!(flat_error < 0.025, "flat-field max error {flat_error}");
    assert!(drift_error < 0.015, "drift max error {drift_error}");
    assert!(measured.warnings.is_empty(), "{:?}", measured.warnings);
    // The normals: uncorrected frames are far off, corrected ones close to what ideal frames
    // give, and the drift correction is part of that.
    assert!(raw_vs > 5.0 * full_vs, "{raw_vs}° vs {full_vs}°");
    assert!(full_vs < 2.0, "{full_vs}°");
    assert!(no_drift_vs > full_vs + 0.3, "{no_drift_vs}° vs {full_vs}°");
    assert!(raw_deg > full_deg + 3.0, "{raw_deg}° vs {full_deg}°");
    assert!(
        full_deg < clean_deg + 0.5,
        "{full_deg}° vs clean {clean_deg}°"
    );
    // A per-pixel gain leaves Lambertian normals alone; the flat-field shows in the albedo.
    assert!(full_albedo_error < 0.02, "{full_albedo_error}");
    assert!(
        no_flat_albedo_error > 3.0 * full_albedo_error,
        "{no_flat_albedo_error}"
    );
}

#[test]
fn ambient_light_in_the_dark_frames_is_measured_and_warned_about() {
    use calibration::radiometry::{RadiometricCalibration, ResponseCalibration};
    use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
    let config = SyntheticScanConfig {
        views: 1,
        lights: 4,
        width: 64,
        height: 48,
        ..SyntheticScanConfig::default()
    };
    let (w, h) = (config.width, config.height);
    let n = (w * h) as usize;
    let scan = SyntheticScan::new(&config).unwrap();
    let sensor = scan.sensor;
    let trace = scan.trace(0);
    let mut calibration = scan.calibration("2026-12-17T00:00:00Z");
    calibration.radiometry = Some(RadiometricCalibration {
        response: Some(ResponseCalibration::linear(sensor.black_level / 65535.0)),
        ..RadiometricCalibration::default()
    });
    let root = crate::support::scratch("ambient");
    let measure = |name: &str, ambient: f32| {
        let frames: Vec<Vec<u16>> = (0..4)
            .map(|j| {
                let radiance: Vec<f32> = scan
                    .radiance(&trace, j)
                    .iter()
                    .map(|r| r + ambient)
                    .collect();
                sensor.expose(&radiance, 1 + j as u64)
            })
            .collect();
        let dark = sensor.expose(&vec![ambient; n], 9);
        let dir = root.join(name);
        write_scan(&dir, (w, h), 1, &dark, &frames, &calibration);
        PsStack::from_scan_view_with_radiometry(&dir, 0).unwrap().1
    };
    let lit = measure("room-light", 0.02);
    let dark = measure("dark-room", 0.0);
    std::fs::remove_dir_all(&root).unwrap();
    let expected = sensor.mean_electrons(0.02) * sensor.gain / 65535.0;
    let measured = lit.ambient.unwrap();
    eprintln!(
        "ambient: measured {measured:.5} of full scale (expected {expected:.5}), {:.1} % of \
         the lit signal; dark room {:.6}",
        100.0 * lit.ambient_ratio.unwrap(),
        dark.ambient.unwrap()
    );
    assert!(
        (measured / expected - 1.0).abs() < 0.02,
        "{measured} vs {expected}"
    );
    assert!(
        lit.warnings.iter().any(|w| w.contains("ambient light")),
        "{:?}",
        lit.warnings
    );
    assert!(dark.ambient.unwrap().abs() < 2e-4, "{dark:?}");
    assert!(dark.warnings.is_empty(), "{:?}", dark.warnings);
}
