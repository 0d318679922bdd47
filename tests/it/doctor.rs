//! `rig doctor` on a machine without a rig says what is missing as WARNs and exits 0; a broken
//! rig.toml is a FAIL; a disk too small for the profile's scans and an old calibration are
//! WARNs (judged by the pure verdict functions, so no full disk or old file is needed).

use mvps_rig::commands::doctor::{
    Status, calibration_age_check, calibration_file_check, disk_check, expected_scan_bytes,
    profile_scan_bytes,
};
use mvps_rig::profile::ScanProfile;
use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, SystemTime};

const DAY: Duration = Duration::from_secs(86_400);

fn temp_dir(name: &str) -> PathBuf {
    let dir = crate::support::scratch(&format!("doctor-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn doctor_in(cwd: &Path) -> Output {
    crate::support::rig()
        .arg("doctor")
        .current_dir(cwd)
        .env("XDG_CONFIG_HOME", cwd.join("no-user-config"))
        .env("RUST_LOG", "off")
        .output()
        .expect("run rig doctor")
}

/// Writes the simulated rig's calibration (8 LEDs, 64×48) dated `created`.
fn write_calibration(path: &Path, created: SystemTime) {
    let scan = SyntheticScan::new(&SyntheticScanConfig {
        lights: 8,
        width: 64,
        height: 48,
        views: 1,
        ..SyntheticScanConfig::default()
    })
    .unwrap();
    scan.calibration(&mvps_rig::store::rfc3339(created))
        .save(path)
        .unwrap();
}

#[test]
fn doctor_runs_without_a_rig_and_only_warns() {
    let dir = temp_dir("bare");
    let out = doctor_in(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for line in stdout.lines() {
        assert!(
            line.starts_with("OK ") || line.starts_with("WARN "),
            "every line is a verdict, none a failure: {line:?}"
        );
    }
    for subject in [
        "rig.toml",
        "camera backends",
        "serial ports",
        "GPU (burn wgpu)",
        "disk scans",
        "calibration",
    ] {
        assert!(
            stdout.contains(&format!("  {subject}")),
            "{subject} missing:\n{stdout}"
        );
    }
    // No rig.toml, so nothing names a calibration: that is a warning.
    assert!(stdout.contains("WARN  calibration"), "{stdout}");
    // The default build has every backend (on Linux, V4L2 too).
    assert!(
        stdout.contains("camera backends: in this build: v4l2, nokhwa, aravis"),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_old_calibration_in_rig_toml_is_a_warning_and_a_broken_rig_toml_a_failure() {
    let dir = temp_dir("configured");
    write_calibration(&dir.join("calibration.toml"), SystemTime::now() - 45 * DAY);
    std::fs::write(
        dir.join("rig.toml"),
        "calibration = \"calibration.toml\"\nstore = \"store\"\n",
    )
    .unwrap();
    let out = doctor_in(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{stdout}");
    let line = stdout
        .lines()
        .find(|l| l.contains("calibration") && l.contains("days ago"))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(
        line.starts_with("WARN") && line.contains("45 days"),
        "{line}"
    );
    // The store is rig.toml's, and the scan size is the calibration's 8 LEDs at 64×48.
    assert_eq!(expected_scan_bytes(20, 8 + 1, 64, 48), 663_552);
    assert!(stdout.contains("disk store"), "{stdout}");
    assert!(stdout.contains("of about 663.6 KB"), "{stdout}");

    std::fs::write(dir.join("rig.toml"), "calibration = [\n").unwrap();
    let out = doctor_in(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(!out.status.success(), "{stdout}");
    assert!(
        stdout
            .lines()
            .any(|l| l.starts_with("FAIL  rig.toml") && l.contains("rig.toml:")),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_disk_too_small_for_the_profile_is_a_warning() {
    // The default profile: 20 views × (96 LEDs + dark) of 612×512 16-bit at 0.6 for PNG.
    let profile = ScanProfile::builtin("default").unwrap();
    let needed = profile_scan_bytes(&profile, 96, 612, 512);
    assert_eq!(
        needed,
        (20.0 * 97.0 * 612.0 * 512.0 * 2.0 * 0.6f64).ceil() as u64
    );
    let root = Path::new("/data/scans");
    let small = disk_check(root, Some(needed / 2), needed);
    assert_eq!(small.status, Status::Warn, "{small}");
    assert!(
        small.detail.contains("needs about 729.5 MB"),
        "{}",
        small.detail
    );
    let roomy = disk_check(root, Some(needed * 10), needed);
    assert_eq!(roomy.status, Status::Ok, "{roomy}");
    assert!(roomy.detail.contains("room for 10 scan(s)"), "{roomy}");
    assert_eq!(disk_check(root, None, needed).status, Status::Warn);
}

#[test]
fn calibration_age_is_judged_against_thirty_days() {
    let now = SystemTime::now();
    let stamp = |t: SystemTime| mvps_rig::store::rfc3339(t);
    let old = calibration_age_check(&stamp(now - 40 * DAY), now);
    assert_eq!(old.status, Status::Warn, "{old}");
    assert!(old.detail.contains("40 days ago"), "{old}");
    assert_eq!(
        calibration_age_check(&stamp(now - 2 * DAY), now).status,
        Status::Ok
    );
    let future = calibration_age_check(&stamp(now + DAY), now);
    assert_eq!(future.status, Status::Warn);
    assert!(future.detail.contains("future"), "{future}");
    assert_eq!(
        calibration_age_check("last tuesday", now).status,
        Status::Warn
    );

    // A file: its path is named, and a fresh complete one is OK.
    let dir = temp_dir("age");
    let path = dir.join("calibration.toml");
    write_calibration(&path, now - DAY);
    let fresh = calibration_file_check(&path, now);
    assert_eq!(fresh.status, Status::Ok, "{fresh}");
    assert!(fresh.subject.contains("calibration.toml"), "{fresh}");
    std::fs::write(&path, "not toml [").unwrap();
    assert_eq!(calibration_file_check(&path, now).status, Status::Fail);
    std::fs::remove_dir_all(&dir).ok();
}
