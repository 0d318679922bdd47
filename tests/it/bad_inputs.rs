//! Files the program reads, damaged or edited: each bad value gives one error naming the file,
//! the field and the value, never a panic or an allocation of what a header claims.

use mvps_rig::store::{FrameKind, ScanFolder, ScanManifest, ScanWriter, read_manifest};
use rig::sequencer::{ExposurePlan, ScanPlan};
use std::path::PathBuf;
use std::time::{Duration, SystemTime};

fn folder(name: &str) -> PathBuf {
    crate::support::scratch(&format!("bad-{name}"))
}

/// A real scan folder of 2 views × 2 lights of 4×3 frames, nothing committed.
fn a_scan(name: &str) -> PathBuf {
    let dir = folder(name);
    let plan = ScanPlan {
        views: vec![0.0, 1.0],
        lights: vec![0, 1],
        level: 3000,
        exposure: ExposurePlan::Fixed(5_000),
        dark_frames: true,
        settle: Duration::ZERO,
        discard_frames: 0,
        retries: 3,
        hardware_trigger: false,
        hdr_brackets: Vec::new(),
        reference_led: None,
    };
    let mut manifest = ScanManifest::for_plan(name, &plan, (4, 3), SystemTime::now());
    manifest.simulation = Some(mvps_rig::store::SimulationSettings {
        mesh: "demo".into(),
        material: "diffuse".into(),
        fast: true,
        camera_fps: None,
        leds: 8,
        target: None,
        ambient: None,
        led_drift: None,
    });
    let calibration = sim::synthetic::SyntheticScan::new(&sim::synthetic::SyntheticScanConfig {
        views: 2,
        lights: 8,
        width: 4,
        height: 3,
        ..Default::default()
    })
    .unwrap()
    .calibration("test");
    drop(ScanWriter::create(&dir, manifest, &calibration).unwrap());
    dir
}

#[test]
fn a_bad_value_in_scan_toml_is_refused_naming_the_file_the_field_and_the_value() {
    let dir = a_scan("manifest");
    let path = dir.join("scan.toml");
    let good = std::fs::read_to_string(&path).unwrap();
    read_manifest(&dir).unwrap();
    let cases: [(&str, toml::Value, &str); 9] = [
        ("gain", toml::Value::Float(f64::NAN), "gain = NaN"),
        ("width", toml::Value::Integer(0), "width = 0"),
        (
            "view_angles_deg",
            toml::Value::Array(vec![0.0.into(), 1e300.into()]),
            "view_angles_deg[1] = 1e300",
        ),
        (
            "view_angles_deg",
            toml::Value::Array(vec![]),
            "view_angles_deg = 0",
        ),
        (
            "lights",
            toml::Value::Array(vec![0.into(), 1.into(), 1.into()]),
            "lights = 1: listed twice",
        ),
        ("plan.level", toml::Value::Integer(0), "plan.level = 0"),
        (
            "plan.exposure",
            toml::Value::Table(toml::toml! { PerLight = [1000] }),
            "plan.exposure.PerLight = 1: one exposure per light, and there are 2",
        ),
        (
            "plan.hdr_brackets",
            toml::Value::Array(vec![1.0.into(), f64::INFINITY.into()]),
            "plan.hdr_brackets = inf",
        ),
        (
            "lights",
            toml::Value::Array(vec![0.into(), 9.into()]),
            "lights = 9: the simulated rig has 8 LEDs",
        ),
    ];
    for (field, value, expected) in cases {
        let mut table: toml::Table = good.parse().unwrap();
        let (section, key) = match field.split_once('.') {
            Some((section, key)) => (table[section].as_table_mut().unwrap(), key),
            None => (&mut table, field),
        };
        section.insert(key.to_string(), value);
        std::fs::write(&path, toml::to_string(&table).unwrap()).unwrap();
        let error = format!("{:#}", read_manifest(&dir).unwrap_err());
        assert!(
            error.contains(&path.display().to_string()) && error.contains(expected),
            "{field}: {error}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The standard CRC-32 of PNG chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in bytes {
        crc ^= byte as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn a_frame_whose_header_claims_another_size_is_refused_before_it_is_decoded() {
    let dir = a_scan("png");
    // A valid 4×3 PNG whose header is made to claim 60000×50000 (6 GB of samples).
    let mut png = formats::png16::encode_png16(4, 3, &[1000; 12]).unwrap();
    assert_eq!(&png[12..16], b"IHDR");
    png[16..20].copy_from_slice(&60_000u32.to_be_bytes());
    png[20..24].copy_from_slice(&50_000u32.to_be_bytes());
    let crc = crc32(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    let frame = dir.join("views/v000/l000.png");
    std::fs::create_dir_all(frame.parent().unwrap()).unwrap();
    std::fs::write(&frame, &png).unwrap();
    let scan = ScanFolder::open(&dir).unwrap();
    for error in [
        scan.read_frame(0, FrameKind::Light(0)).unwrap_err(),
        scan.read_frame_rgb(0, FrameKind::Light(0)).unwrap_err(),
        scan.read_frame_channels(0, FrameKind::Light(0))
            .unwrap_err(),
    ] {
        let error = format!("{error:#}");
        assert!(
            error.contains(&frame.display().to_string())
                && error.contains("its header says 60000×50000; the expected size is 4×3"),
            "{error}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_npy_header_claiming_more_than_the_file_holds_is_refused_without_overflow_or_allocation() {
    let dir = folder("npy");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("depth.npy");
    formats::npy::write_f32(&path, &[2, 3], &[0.0; 6]).unwrap();
    assert_eq!(formats::npy::read_f32(&path).unwrap().0, vec![2, 3]);
    for (shape, expected) in [
        // The product overflows 64 bits: it used to panic (overflow) before comparing.
        (
            "(4294967296, 4294967296, 16)",
            "shape [4294967296, 4294967296, 16] needs more than addressable bytes of data, but the file has 24",
        ),
        (
            "(2, 4)",
            "shape [2, 4] needs 32 bytes of data, but the file has 24",
        ),
    ] {
        // An .npy file as NumPy lays it out, with this shape and six floats of data.
        let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}\n");
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0u8; 24]);
        std::fs::write(&path, &bytes).unwrap();
        let error = formats::npy::read_f32(&path).unwrap_err().to_string();
        assert!(
            error.contains(&path.display().to_string()) && error.contains(expected),
            "{error}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_value_in_a_scans_calibration_toml_is_refused_naming_the_file_the_field_and_the_value() {
    let dir = a_scan("calibration");
    let path = dir.join("calibration.toml");
    let good = std::fs::read_to_string(&path).unwrap();
    reconstruction::scan::scan_camera_and_turntable(&dir, 4, 3).unwrap();
    let cases: [(&[&str], toml::Value, &str); 5] = [
        (
            &["camera", "intrinsics", "fx"],
            toml::Value::Float(f64::NAN),
            "camera.intrinsics.fx = NaN: not a positive finite number",
        ),
        (
            &["camera", "intrinsics", "fy"],
            toml::Value::Float(0.0),
            "camera.intrinsics.fy = 0: not a positive finite number",
        ),
        (
            &["camera", "distortion", "k1"],
            toml::Value::Float(f64::INFINITY),
            "camera.distortion.k1 = inf: not a finite number",
        ),
        (
            &["turntable", "axis"],
            toml::Value::Array(vec![0.0.into(), 0.0.into(), 0.0.into()]),
            "turntable.axis = [0, 0, 0]: not a direction",
        ),
        (
            &["camera", "width"],
            toml::Value::Integer(0),
            "camera.width = 0",
        ),
    ];
    for (keys, value, expected) in cases {
        let mut table: toml::Table = good.parse().unwrap();
        let mut section = &mut table;
        for key in &keys[..keys.len() - 1] {
            section = section.get_mut(*key).unwrap().as_table_mut().unwrap();
        }
        section.insert(keys[keys.len() - 1].to_string(), value);
        std::fs::write(&path, toml::to_string(&table).unwrap()).unwrap();
        let error = format!(
            "{:#}",
            reconstruction::scan::scan_camera_and_turntable(&dir, 4, 3).unwrap_err()
        );
        assert!(
            error.contains(&path.display().to_string()) && error.contains(expected),
            "{keys:?}: {error}"
        );
    }
    // A light of intensity 0 would divide every pixel it lit by zero.
    let mut table: toml::Table = good.parse().unwrap();
    table["lights"]["lights"].as_array_mut().unwrap()[3]
        .as_table_mut()
        .unwrap()
        .insert("intensity".into(), toml::Value::Float(0.0));
    std::fs::write(&path, toml::to_string(&table).unwrap()).unwrap();
    let error = format!(
        "{:#}",
        calibration::file::CalibrationFile::load(&path).unwrap_err()
    );
    assert!(
        error.contains("lights.lights[3].intensity = 0: not a positive finite number"),
        "{error}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_profile_with_an_absurd_view_count_or_angle_is_refused_before_anything_is_allocated() {
    let dir = folder("profile");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("rig.toml");
    for (profile, expected) in [
        // Four billion views used to be allocated (32 GB of angles) before anything else.
        (
            "views = 4000000000",
            "the profile's `views` = 4000000000: a scan has 1 to 10000 views",
        ),
        (
            "angles_deg = [0.0, nan]",
            "the profile's `angles_deg` holds NaN: not a turntable angle",
        ),
    ] {
        std::fs::write(&path, format!("[profiles.odd]\n{profile}\n")).unwrap();
        let profile = mvps_rig::profile::load_profile("odd", Some(&path)).unwrap();
        let error = format!("{:#}", profile.plan(8).unwrap_err());
        assert!(error.contains(expected), "{error}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

// The fuzz targets' functions (`fuzz/src/`), included so that CI replays on the stable
// toolchain every seed and every input a fuzzer once broke a reader with. Including the files
// keeps one copy of what each target does; the fuzz crate itself needs nightly and libFuzzer.
#[path = "../../fuzz/src/app.rs"]
mod fuzz_app;
#[path = "../../fuzz/src/readers.rs"]
mod fuzz_readers;

#[test]
fn every_fuzz_seed_and_regression_replays_through_its_reader_without_a_panic() {
    let fuzz = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let scratch = fuzz_app::scratch_dir("replay");
    let rig_toml = scratch.join("rig.toml");
    type Reader<'a> = Box<dyn Fn(&[u8]) + 'a>;
    let targets: [(&str, Reader); 8] = [
        ("frame_decoder", Box::new(fuzz_readers::frame_decoder)),
        ("mat", Box::new(fuzz_readers::mat)),
        ("mesh", Box::new(fuzz_readers::mesh)),
        ("image", Box::new(fuzz_readers::image)),
        ("diligent_text", Box::new(fuzz_readers::diligent_text)),
        ("calibration_toml", Box::new(fuzz_readers::calibration_toml)),
        (
            "scan_store",
            Box::new(|data: &[u8]| fuzz_app::scan_store(data, &scratch)),
        ),
        (
            "rig_toml",
            Box::new(|data: &[u8]| fuzz_app::rig_toml(data, &rig_toml)),
        ),
    ];
    for (target, read) in &targets {
        let mut replayed = 0;
        for kind in ["seeds", "regressions"] {
            let Ok(entries) = std::fs::read_dir(fuzz.join(kind).join(target)) else {
                continue;
            };
            for entry in entries {
                let path = entry.unwrap().path();
                let data = std::fs::read(&path).unwrap();
                let outcome =
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&data)));
                assert!(outcome.is_ok(), "{} panics {target}", path.display());
                replayed += 1;
            }
        }
        assert!(
            replayed > 0,
            "no seeds for the fuzz target {target} in {}",
            fuzz.display()
        );
    }
    std::fs::remove_dir_all(&scratch).unwrap();
}
