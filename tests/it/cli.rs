//! The `rig` binary as an operator meets it: help that lists what it can do, errors that name
//! the device at fault, and the simulated rig's scan sequence from the command line.

use std::process::Output;

fn rig(args: &[&str]) -> Output {
    crate::support::rig().args(args).output().expect("run rig")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn help_lists_every_command_with_its_purpose() {
    let out = rig(&["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for command in ["controller", "sim", "ports", "calibrate", "normals", "scan"] {
        assert!(
            help.contains(&format!("  {command} ")),
            "`{command}` missing from:\n{help}"
        );
    }
}

#[test]
fn a_missing_port_is_named_in_the_error() {
    let out = rig(&["controller", "--port", "/dev/rig-cli-missing", "status"]);
    assert!(!out.status.success());
    let error = text(&out.stderr);
    assert!(
        error.contains("/dev/rig-cli-missing") && error.contains("does not exist"),
        "{error}"
    );
}

#[test]
fn the_simulated_scan_sequence_runs_and_verifies_itself() {
    // Home, then per view a move, 8 LEDs on and off, all off: 1 + 3 × 18 commands.
    let out = rig(&[
        "sim", "exercise", "--views", "3", "--lights", "8", "--speed", "200000", "--accel",
        "2000000",
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.contains("3 views × 8 lights: 55 commands"),
        "{stdout}"
    );
    assert!(stdout.contains("exactly once"), "{stdout}");
}

#[test]
fn bad_fault_rates_are_refused_with_the_flag_named() {
    let out = rig(&["sim", "exercise", "--corrupt", "1.5"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--corrupt 1.5"),
        "{}",
        text(&out.stderr)
    );
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    crate::support::scratch(&format!("cli-{name}"))
}

#[test]
fn sim_render_writes_a_scan_store_folder_whose_journal_checks_out() {
    use sha2::Digest;
    let out = temp_dir("render-store");
    let run = rig(&[
        "sim",
        "render",
        "--views",
        "2",
        "--lights",
        "4",
        "--width",
        "64",
        "--height",
        "48",
        "--material",
        "glossy",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let journal = mvps_rig::store::read_journal(&out).unwrap();
    assert_eq!(
        journal.len(),
        2 * (4 + 1),
        "4 lights and a dark frame per view"
    );
    for entry in &journal {
        let bytes = std::fs::read(out.join(&entry.file)).unwrap();
        let digest: String = sha2::Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(digest, entry.sha256, "{}", entry.file);
    }
    let manifest = mvps_rig::store::read_manifest(&out).unwrap();
    assert_eq!(manifest.state, mvps_rig::store::ScanState::Complete);
    assert_eq!(manifest.view_angles_deg, vec![0.0, 180.0]);
    let calibration =
        calibration::file::CalibrationFile::load(&out.join("calibration.toml")).unwrap();
    assert_eq!(calibration.lights.unwrap().lights.len(), 4);
    for file in [
        "gt/mesh.ply",
        "gt/v000/mask.png",
        "gt/v001/normal.npy",
        "gt/v001/depth.npy",
    ] {
        assert!(out.join(file).exists(), "{file} missing");
    }
    assert!(
        !std::fs::read_dir(out.join("views/v000")).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".tmp"))
    );
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn sim_render_writes_the_diligent_mv_layout() {
    let out = temp_dir("render-diligent");
    let run = rig(&[
        "sim",
        "render",
        "--views",
        "3",
        "--lights",
        "5",
        "--width",
        "40",
        "--height",
        "32",
        "--layout",
        "diligent-mv",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let dataset = formats::diligent::DiligentDataset::open(&out).unwrap();
    assert_eq!(dataset.views(), 3);
    let view = dataset.view(2).unwrap();
    assert_eq!((view.width, view.height, view.images.len()), (40, 32, 5));
    assert!(view.mask.iter().any(|&m| m), "the object is in view");
    assert!(out.join("view_03/Normal_gt.png").exists() && out.join("mesh_Gt.ply").exists());
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn sim_render_names_a_missing_mesh_file() {
    let run = rig(&[
        "sim",
        "render",
        "--mesh",
        "/nonexistent/cow.obj",
        "--out",
        "/tmp/never-written",
    ]);
    assert!(!run.status.success());
    assert!(
        text(&run.stderr).contains("/nonexistent/cow.obj"),
        "{}",
        text(&run.stderr)
    );
}

#[test]
fn exporting_a_rendered_scan_gives_the_same_dataset_as_rendering_diligent_mv_directly() {
    let (store, direct, exported) = (
        temp_dir("export-store"),
        temp_dir("export-direct"),
        temp_dir("export-out"),
    );
    let scene = [
        "sim",
        "render",
        "--views",
        "2",
        "--lights",
        "3",
        "--width",
        "40",
        "--height",
        "32",
        "--material",
        "textured",
    ];
    assert!(
        rig(&[&scene[..], &["--out", store.to_str().unwrap()]].concat())
            .status
            .success()
    );
    assert!(
        rig(&[
            &scene[..],
            &["--layout", "diligent-mv", "--out", direct.to_str().unwrap()]
        ]
        .concat())
        .status
        .success()
    );
    let run = rig(&[
        "export",
        store.to_str().unwrap(),
        "--layout",
        "diligent-mv",
        "--out",
        exported.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let (a, b) = (
        formats::diligent::DiligentDataset::open(&direct).unwrap(),
        formats::diligent::DiligentDataset::open(&exported).unwrap(),
    );
    assert_eq!(a.intrinsics, b.intrinsics);
    for view in 0..2 {
        let (va, vb) = (a.view(view).unwrap(), b.view(view).unwrap());
        assert_eq!(va.images, vb.images, "the same dark-subtracted frames");
        assert_eq!(va.mask, vb.mask);
        assert_eq!(va.normals, vb.normals);
        assert!(
            (va.rotation - vb.rotation).norm() < 1e-9
                && (va.translation - vb.translation).norm() < 1e-9
        );
        for (x, y) in va.light_directions.iter().zip(&vb.light_directions) {
            assert!((x - y).norm() < 1e-9);
        }
    }
    for dir in [store, direct, exported] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn an_incomplete_scan_is_not_exported() {
    let store = temp_dir("export-incomplete");
    assert!(
        rig(&[
            "sim",
            "render",
            "--views",
            "1",
            "--lights",
            "2",
            "--width",
            "16",
            "--height",
            "16",
            "--out",
            store.to_str().unwrap()
        ])
        .status
        .success()
    );
    std::fs::remove_file(store.join("views/v000/l001.png")).unwrap();
    let run = rig(&[
        "export",
        store.to_str().unwrap(),
        "--out",
        "/tmp/never-exported",
    ]);
    assert!(!run.status.success());
    assert!(
        text(&run.stderr).contains("not a complete scan"),
        "{}",
        text(&run.stderr)
    );
    std::fs::remove_dir_all(store).unwrap();
}

#[test]
fn importing_diligent_mv_recovers_the_turntable_and_keeps_every_frame() {
    let (source, imported) = (temp_dir("import-src"), temp_dir("import-out"));
    let render = [
        "sim",
        "render",
        "--views",
        "5",
        "--lights",
        "3",
        "--width",
        "40",
        "--height",
        "32",
        "--layout",
        "diligent-mv",
        "--out",
    ];
    assert!(
        rig(&[&render[..], &[source.to_str().unwrap()]].concat())
            .status
            .success()
    );
    let run = rig(&[
        "import",
        source.to_str().unwrap(),
        "--out",
        imported.to_str().unwrap(),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let dataset = formats::diligent::DiligentDataset::open(&source).unwrap();
    let manifest = mvps_rig::store::read_manifest(&imported).unwrap();
    let calibration =
        calibration::file::CalibrationFile::load(&imported.join("calibration.toml")).unwrap();
    // The views were rendered a fifth of a turn apart.
    for (view, angle) in manifest.view_angles_deg.iter().enumerate() {
        assert!(
            (angle - 72.0 * view as f64).abs() < 1e-6,
            "view {view} at {angle}°"
        );
    }
    // The imported mesh, posed by the fitted turntable, lands where the dataset's poses put it.
    let original = formats::mesh::TriangleMesh::load(&source.join("mesh_Gt.ply")).unwrap();
    let moved = formats::mesh::TriangleMesh::load(&imported.join("gt/mesh.ply")).unwrap();
    for (view, (rotation, translation)) in dataset.poses.iter().enumerate() {
        let pose = calibration
            .turntable
            .unwrap()
            .camera_from_world(manifest.view_angles_deg[view].to_radians());
        for (p, q) in original.positions.iter().zip(&moved.positions).step_by(97) {
            let expected = rotation * p.coords + translation;
            // PLY stores f32: positions survive to about 1e-5 mm at the 40 mm scale.
            assert!(
                ((pose * q).coords - expected).norm() < 1e-3,
                "view {view}: {:?} vs {:?}",
                (pose * q).coords,
                expected
            );
        }
    }
    let folder = mvps_rig::store::ScanFolder::open(&imported).unwrap();
    let view = dataset.view(3).unwrap();
    assert_eq!(
        folder
            .read_frame(3, mvps_rig::store::FrameKind::Light(2))
            .unwrap(),
        view.images[2]
    );
    assert!(
        mvps_rig::store::inspect(&imported)
            .unwrap()
            .problems
            .is_empty()
    );
    for dir in [source, imported] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}
