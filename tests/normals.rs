//! `rig normals` on real data: the DiLiGenT ball (skipped with a message when `../shared` is
//! absent) and on a simulated scan view, through the command an operator runs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn rig(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rig"))
        .args(args)
        .output()
        .expect("run rig");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The mean angular error `rig normals` prints.
fn mean_error(stdout: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.starts_with("angular error"))
        .unwrap_or_else(|| panic!("no error line in {stdout}"));
    let after = line.split("mean ").nth(1).unwrap();
    after.split('°').next().unwrap().parse().unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rig-normals-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn on_the_diligent_ball_the_robust_fit_beats_least_squares_which_matches_the_literature() {
    let ball = Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/diligent/ballPNG"
    ));
    if !ball.join("Normal_gt.mat").exists() {
        eprintln!(
            "skipped: {} is absent (the shared DiLiGenT data)",
            ball.display()
        );
        return;
    }
    let dir = temp_dir("ball");
    let mut errors = Vec::new();
    for method in ["ls", "robust"] {
        let out = dir.join(format!("{method}.png"));
        let (ok, stdout, stderr) = rig(&[
            "normals",
            ball.to_str().unwrap(),
            "--method",
            method,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{stdout}{stderr}");
        assert!(out.exists());
        errors.push(mean_error(&stdout));
        eprintln!("{method}: {stdout}");
    }
    // Published least squares on this object: about 4.1°.
    assert!((3.0..5.0).contains(&errors[0]), "least squares {errors:?}");
    assert!(errors[1] < errors[0] * 0.7, "robust {errors:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_simulated_scan_view_gives_normals_close_to_its_ground_truth() {
    let dir = temp_dir("scan");
    let scan = dir.join("scan");
    let (ok, stdout, stderr) = rig(&[
        "sim",
        "render",
        "--views",
        "2",
        "--lights",
        "24",
        "--width",
        "160",
        "--height",
        "128",
        "--light-model",
        "distant",
        "--out",
        scan.to_str().unwrap(),
    ]);
    assert!(ok, "{stdout}{stderr}");
    let out = dir.join("v1.png");
    let (ok, stdout, stderr) = rig(&[
        "normals",
        scan.to_str().unwrap(),
        "--view",
        "1",
        "--method",
        "robust",
        "--out",
        out.to_str().unwrap(),
        "--npy",
    ]);
    assert!(ok, "{stdout}{stderr}");
    assert!(out.with_extension("npy").exists());
    // Distant lights, a diffuse object: the error left is cast shadows and the object's
    // silhouette pixels.
    let error = mean_error(&stdout);
    assert!(error < 3.0, "{stdout}");
    // A view that does not exist is named.
    let (ok, _, stderr) = rig(&["normals", scan.to_str().unwrap(), "--view", "7"]);
    assert!(!ok && stderr.contains("--view 7"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
