//! rig.toml as an operator meets it: `rig config check` points at each mistake by
//! `file:line:col`, a valid file passes, and the store root follows `--store` > rig.toml >
//! `./scans` for `rig scan`.

use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp_dir(name: &str) -> PathBuf {
    let dir = crate::support::scratch(&format!("config-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `rig` run in `cwd`, with a user config folder that has no rig.toml.
fn rig_in(cwd: &Path, args: &[&str]) -> Output {
    crate::support::rig()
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

/// Runs the cluster task script (docs/slurm/reconstruct-array.sbatch) for one array index.
fn task(list: &Path, env: (&str, &str)) -> Output {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/slurm/reconstruct-array.sbatch"
    );
    Command::new("bash")
        .arg(script)
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("JOB_COMPLETION_INDEX")
        .env(env.0, env.1)
        .env("RIG_SCAN_LIST", list)
        .env("RIG_BIN", env!("CARGO_BIN_EXE_rig"))
        .output()
        .expect("run bash")
}

#[test]
fn the_cluster_task_script_picks_its_line_and_skips_what_is_done() {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/slurm/reconstruct-array.sbatch"
    );
    let syntax = Command::new("bash").args(["-n", script]).output().unwrap();
    assert!(syntax.status.success(), "{}", text(&syntax));

    let dir = temp_dir("cluster");
    let finished = dir.join("scans/cup/20260101-000000");
    std::fs::create_dir_all(finished.join("recon")).unwrap();
    for file in ["scan.toml", "recon/mesh.ply", "recon/metrics.json"] {
        std::fs::write(finished.join(file), "").unwrap();
    }
    std::fs::create_dir_all(dir.join("not-a-scan")).unwrap();
    let list = dir.join("scans.txt");
    std::fs::write(
        &list,
        "# tonight's scans\nscans/cup/20260101-000000\n  not-a-scan  \n",
    )
    .unwrap();

    // Slurm counts from 1: line 1 is a comment.
    let out = task(&list, ("SLURM_ARRAY_TASK_ID", "1"));
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("scans.txt:1: blank or comment"),
        "{}",
        text(&out)
    );
    // Kubernetes counts from 0: index 1 is line 2, finished, so skipped without running rig.
    let out = task(&list, ("JOB_COMPLETION_INDEX", "1"));
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("scans.txt:2:") && text(&out).contains("already reconstructed"),
        "{}",
        text(&out)
    );
    // A line that is no scan folder is an error naming the line and folder (blanks trimmed).
    let out = task(&list, ("SLURM_ARRAY_TASK_ID", "3"));
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(
        text(&out).contains("scans.txt:3:")
            && text(&out).contains("not-a-scan is not a scan folder"),
        "{}",
        text(&out)
    );
    // An array longer than the list.
    let out = task(&list, ("SLURM_ARRAY_TASK_ID", "9"));
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("only 3 line(s)"), "{}", text(&out));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_kubernetes_job_is_an_indexed_gpu_job_on_the_shared_volume() {
    let manifest = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/k8s/reconstruct-job.yaml"
    ))
    .unwrap();
    // No YAML parser in the tree: check the keys the steps in docs/cluster.md rely on, and
    // that indentation is spaces (a tab makes the whole file invalid YAML).
    assert!(!manifest.contains('\t'));
    for needle in [
        "kind: Job",
        "completionMode: Indexed",
        "completions:",
        "nvidia.com/gpu: 1",
        "persistentVolumeClaim:",
        "mountPath: /scans",
        "/scans/bin/reconstruct-array.sbatch",
        "restartPolicy: Never",
    ] {
        assert!(manifest.contains(needle), "{needle} missing");
    }
}
