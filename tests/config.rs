//! rig.toml as an operator meets it: `rig config check` points at each mistake by
//! `file:line:col`, a valid file passes, and the store root follows `--store` > rig.toml >
//! `./scans` for `rig scan`.

use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rig-config-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `rig` run in `cwd`, with a user config folder that has no rig.toml.
fn rig_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rig"))
        .args(args)
        .current_dir(cwd)
        .env("XDG_CONFIG_HOME", cwd.join("no-user-config"))
        .env("RUST_LOG", "error")
        .output()
        .expect("run rig")
}

fn text(output: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

/// A real calibration file (the simulated rig's exact one, 8 LEDs).
fn write_calibration(path: &Path) {
    let scan = SyntheticScan::new(&SyntheticScanConfig {
        lights: 8,
        width: 32,
        height: 24,
        views: 1,
        ..SyntheticScanConfig::default()
    })
    .unwrap();
    scan.calibration("2026-01-01T00:00:00Z").save(path).unwrap();
}

#[test]
fn config_check_points_at_every_mistake_by_line_and_column() {
    let dir = temp_dir("mistakes");
    let file = dir.join("rig.toml");
    std::fs::write(
        &file,
        [
            "lights = \"missing-lights.txt\"",            // 1
            "calibration = \"missing-calibration.toml\"", // 2
            "",                                           // 3
            "[controller]",                               // 4
            "port = \"ttyACM0\"",                         // 5
            "",                                           // 6
            "[camera]",                                   // 7
            "gain = -1.0",                                // 8
            "",                                           // 9
            "[profiles.bad]",                             // 10
            "views = 0",                                  // 11
        ]
        .join("\n"),
    )
    .unwrap();
    let out = rig_in(&dir, &["config", "check", "--file", file.to_str().unwrap()]);
    let report = text(&out);
    assert!(!out.status.success(), "{report}");
    let at = |line: usize, column: usize| format!("{}:{line}:{column}: error:", file.display());
    for (place, words) in [
        (at(1, 10), "missing-lights.txt"),
        (at(2, 15), "missing-calibration.toml"),
        (at(5, 8), "ttyACM0"),
        (at(8, 8), "gain"),
    ] {
        let line = report
            .lines()
            .find(|l| l.starts_with(&place))
            .unwrap_or_else(|| panic!("no finding at {place}:\n{report}"));
        assert!(line.contains(words), "{line}");
    }
    // The profile's finding points into its table and says what is wrong with it.
    let profile = report
        .lines()
        .find(|l| l.contains("profile \"bad\""))
        .unwrap_or_else(|| panic!("{report}"));
    assert!(profile.contains("views"), "{profile}");
    assert!(report.contains("5 error(s)"), "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unknown_keys_and_wrong_types_are_placed_and_named() {
    let dir = temp_dir("schema");
    let file = dir.join("rig.toml");
    std::fs::write(
        &file,
        "[rig]\nname = \"bench\"\n\n[camera]\ndevcie = \"/dev/video0\"\n",
    )
    .unwrap();
    let out = rig_in(&dir, &["config", "check"]);
    let report = text(&out);
    assert!(!out.status.success(), "{report}");
    // Found in the working directory, reported by the path it was found at.
    assert!(
        report.contains("rig.toml:5:1: error:") && report.contains("devcie"),
        "{report}"
    );
    assert!(
        report.contains("device"),
        "the known keys are suggested: {report}"
    );

    std::fs::write(&file, "[profiles.quick2]\nviews = \"ten\"\n").unwrap();
    let out = rig_in(&dir, &["config", "check"]);
    let report = text(&out);
    assert!(!out.status.success(), "{report}");
    assert!(report.contains("rig.toml:2:9: error:"), "{report}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_valid_rig_toml_passes_and_led_indices_are_checked_against_its_calibration() {
    let dir = temp_dir("valid");
    write_calibration(&dir.join("calibration.toml"));
    std::fs::write(dir.join("lights.txt"), "0 0 -1\n").unwrap();
    let valid = "lights = \"lights.txt\"\ncalibration = \"calibration.toml\"\nstore = \"scans\"\n\n[rig]\nname = \"bench-1\"\n\n[controller]\nusb_serial = \"RIG-TEST-NOT-PLUGGED\"\n\n[camera]\nexposure_us = 8000\ngain = 1.0\n\n[profiles.glossy]\nviews = 4\nlights = [0, 7]\n";
    std::fs::write(dir.join("rig.toml"), valid).unwrap();
    let out = rig_in(&dir, &["config", "check"]);
    let report = text(&out);
    assert!(out.status.success(), "{report}");
    // The controller is not plugged in here: a warning at its line, not a failure.
    assert!(
        report.contains("rig.toml:9:14: warning:") && report.contains("RIG-TEST-NOT-PLUGGED"),
        "{report}"
    );
    assert!(report.contains("valid (1 warning(s))"), "{report}");

    // The calibration has 8 LEDs: LED 8 does not exist.
    std::fs::write(dir.join("rig.toml"), valid.replace("[0, 7]", "[0, 8]")).unwrap();
    let out = rig_in(&dir, &["config", "check"]);
    let report = text(&out);
    assert!(!out.status.success(), "{report}");
    assert!(
        report.contains("LED 8") && report.contains("0–7"),
        "{report}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The scan folders under `root/vase`.
fn scans_under(root: &Path) -> usize {
    std::fs::read_dir(root.join("vase")).map_or(0, |entries| entries.count())
}

#[test]
fn the_store_root_is_the_flag_then_rig_toml_then_scans() {
    let dir = temp_dir("store");
    let scan = [
        "scan",
        "--object",
        "vase",
        "--sim",
        "--fast-sim",
        "--views",
        "1",
        "--lights",
        "2",
        "--resolution",
        "24x16",
    ];
    // No rig.toml: ./scans.
    let out = rig_in(&dir, &scan);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(scans_under(&dir.join("scans")), 1);
    // rig.toml's store, relative to rig.toml's folder.
    std::fs::write(dir.join("rig.toml"), "store = \"from-toml\"\n").unwrap();
    let out = rig_in(&dir, &scan);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(scans_under(&dir.join("from-toml")), 1);
    // --store wins, placed before or after the subcommand (it is global).
    let out = rig_in(&dir, &[&["--store", "from-flag"][..], &scan[..]].concat());
    assert!(out.status.success(), "{}", text(&out));
    let out = rig_in(&dir, &[&scan[..], &["--store", "from-flag"][..]].concat());
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(scans_under(&dir.join("from-flag")), 2);
    assert_eq!(scans_under(&dir.join("from-toml")), 1);
    assert_eq!(scans_under(&dir.join("scans")), 1);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_real_rig_scan_takes_its_devices_from_rig_toml() {
    let dir = temp_dir("devices");
    std::fs::write(
        dir.join("rig.toml"),
        "[controller]\nport = \"/dev/rig-config-test-missing\"\n\n[camera]\ndevice = \"/dev/video-rig-config-test\"\n",
    )
    .unwrap();
    // No --port or --camera: rig.toml's controller is the one that is tried (and named).
    let out = rig_in(&dir, &["scan", "--object", "vase"]);
    assert!(!out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("/dev/rig-config-test-missing"),
        "{}",
        text(&out)
    );
    std::fs::remove_dir_all(&dir).ok();
}
