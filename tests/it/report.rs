//! `rig report` on a real simulated scan with a reconstruction folder as the contract fixes it
//! (the demo mesh, metrics.json, per-view priors written by the project's own writers): the
//! page is self-contained, every piece is in it, and headless Chromium renders it with every
//! image decoded. A half-finished reconstruction still gets a report that says what is missing.

use formats::png16::encode_png16;
use reconstruction::priors::output::write_normal_png;
use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

const VIEWS: usize = 3;
const LIGHTS: usize = 4;
const SIZE: (u32, u32) = (80, 64);

fn temp_dir(name: &str) -> PathBuf {
    let dir = crate::support::scratch(&format!("report-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn rig(args: &[&str]) -> std::process::Output {
    crate::support::rig()
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .expect("run rig")
}

/// A simulated scan (`rig scan --sim`) into `store`; returns its folder.
fn simulated_scan(store: &Path) -> PathBuf {
    let (w, h) = SIZE;
    let out = rig(&[
        "scan",
        "--object",
        "demo",
        "--sim",
        "--fast-sim",
        "--views",
        &VIEWS.to_string(),
        "--lights",
        &LIGHTS.to_string(),
        "--resolution",
        &format!("{w}x{h}"),
        "--material",
        "textured",
        "--store",
        store.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let object = store.join("demo");
    let dir = std::fs::read_dir(&object).unwrap().next().unwrap().unwrap();
    dir.path()
}

fn gray16(path: &Path, width: u32, height: u32, values: &[u16]) {
    std::fs::write(path, encode_png16(width, height, values).unwrap()).unwrap();
}

/// `recon/` as `rig reconstruct` writes it: the priors from the simulator's exact ground truth
/// of the same views, the demo object as the mesh, and a metrics.json.
fn write_recon(scan_dir: &Path) {
    let (w, h) = SIZE;
    let scan = SyntheticScan::new(&SyntheticScanConfig {
        views: VIEWS,
        lights: LIGHTS,
        width: w,
        height: h,
        ..SyntheticScanConfig::default()
    })
    .unwrap();
    let recon = scan_dir.join("recon");
    for view in 0..VIEWS {
        let truth = scan.trace(view).ground_truth();
        let dir = recon.join("priors").join(format!("v{view:03}"));
        std::fs::create_dir_all(&dir).unwrap();
        write_normal_png(&dir.join("normals.png"), w, h, &truth.normals).unwrap();
        // PS confidence: confident inside the mask; MVS confidence: rising left to right.
        let ps: Vec<u16> = truth
            .mask
            .iter()
            .map(|&m| if m { 65535 } else { 0 })
            .collect();
        gray16(&dir.join("ps_confidence.png"), w, h, &ps);
        let mvs: Vec<u16> = (0..w * h)
            .map(|i| match truth.mask[i as usize] {
                true => ((i % w) as f32 / w as f32 * 65535.0) as u16,
                false => 0,
            })
            .collect();
        gray16(&dir.join("mvs_confidence.png"), w, h, &mvs);
        formats::npy::write_f32(
            &dir.join("depth.npy"),
            &[h as usize, w as usize],
            &truth.depth_mm,
        )
        .unwrap();
    }
    scan.mesh().write_ply(&recon.join("mesh.ply")).unwrap();
    let metrics = serde_json::json!({
        "software": "mvps-rig 0.1.0", "config": "fast", "device": "flex", "iterations": 200,
        "input": {"views": VIEWS, "lights": LIGHTS, "width": w, "height": h},
        "stages": [{"name": "load", "seconds": 1.2}, {"name": "ps_prior", "seconds": 3.4},
                   {"name": "optimise", "seconds": 300.0}],
        "loss_curve": (0..20).map(|i| serde_json::json!({
            "iter": i * 10, "total": 1.0 / (1.0 + i as f64), "mvs": 0.1 / (1.0 + i as f64),
            "ps": 0.2, "eikonal": 0.05 * 0.9f64.powi(i)})).collect::<Vec<_>>(),
        "priors": {"ps_confident_share": 0.6, "mvs_confident_share": 0.3, "mvs_points": 12345},
        "mesh": {"vertices": 1000, "triangles": 2000, "watertight": true},
        "evaluation": {"chamfer_mm": 0.3125, "fscore": {"0.5": 0.9, "1": 0.95, "2": 0.99}}
    });
    std::fs::write(
        recon.join("metrics.json"),
        serde_json::to_string_pretty(&metrics).unwrap(),
    )
    .unwrap();
}

/// Images the full report holds: a thumbnail per view, four priors per view, four mesh renders.
const EXPECTED_IMAGES: usize = VIEWS + 4 * VIEWS + 4;

#[test]
fn the_report_holds_every_piece_and_chromium_decodes_every_image() {
    let store = temp_dir("full");
    let scan_dir = simulated_scan(&store);
    write_recon(&scan_dir);
    // A calibrated rig's file has a history; the simulator's exact one has none.
    let calibration_path = scan_dir.join("calibration.toml");
    let mut calibration = calibration::file::CalibrationFile::load(&calibration_path).unwrap();
    calibration.record(
        "lights",
        "2026-01-02T03:04:05Z",
        "chrome sphere".into(),
        "direction error 0.41°".into(),
    );
    calibration.save(&calibration_path).unwrap();
    let out = rig(&["report", scan_dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = scan_dir.join("recon").join("report.html");
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        report.display().to_string()
    );
    let html = std::fs::read_to_string(&report).unwrap();

    // Self-contained: every image is embedded, nothing is fetched.
    assert_eq!(html.matches("<img ").count(), EXPECTED_IMAGES);
    assert_eq!(
        html.matches("src=\"data:image/png;base64,").count(),
        EXPECTED_IMAGES
    );
    assert!(!html.contains("src=\"http") && !html.contains("href=\"http"));
    for piece in [
        "Views",
        "PS normals",
        "MVS confidence",
        "Mesh",
        "turntable 270°",
        "<svg",
        ">eikonal<",
        "optimise",
        "chamfer_mm",
        "fscore 0.5",
        "History",
        "direction error 0.41°",
        "Scan warnings",
    ] {
        assert!(html.contains(piece), "{piece} is missing");
    }
    // Everything was there, so nothing is reported missing, and the scan verifies clean.
    assert!(!html.contains("not available"), "something is missing");
    assert!(html.contains("every frame is committed"));
    // The mesh facts come from the mesh itself.
    let mesh = formats::mesh::TriangleMesh::load(&scan_dir.join("recon/mesh.ply")).unwrap();
    assert!(html.contains(&format!(
        "{} vertices, {} triangles",
        mesh.positions.len(),
        mesh.triangles.len()
    )));

    let Some(dom) = chromium_dom(&report, &store) else {
        return;
    };
    let expected = format!("data-images-decoded=\"{EXPECTED_IMAGES}/{EXPECTED_IMAGES}\"");
    assert!(
        dom.contains(&expected),
        "Chromium did not decode every image ({expected} expected): {}",
        dom.lines()
            .find(|l| l.contains("data-images-decoded"))
            .unwrap_or("no marker")
    );
    std::fs::remove_dir_all(&store).ok();
}

/// The rendered DOM of `page` from headless Chromium; `None` (with a note) where Chromium is
/// not installed. CI installs it (`.ci/run`).
fn chromium_dom(page: &Path, scratch: &Path) -> Option<String> {
    let binary = ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|name| {
            Command::new(name)
                .arg("--version")
                .output()
                .is_ok_and(|o| o.status.success())
        });
    let Some(binary) = binary else {
        eprintln!(
            "SKIPPED the browser check: no chromium here (apt-get install chromium); CI installs it"
        );
        return None;
    };
    let profile = scratch.join("chromium-profile");
    let out = Command::new(binary)
        .args([
            "--headless",
            "--disable-gpu",
            "--no-sandbox",
            "--no-first-run",
            // Gives the load event (which sets the marker) time to run before the dump.
            "--virtual-time-budget=10000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg("--dump-dom")
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("run chromium");
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(String::from_utf8_lossy(&out.stdout).to_string())
}

#[test]
fn a_half_finished_reconstruction_gets_a_report_that_says_what_is_missing() {
    let store = temp_dir("partial");
    let scan_dir = simulated_scan(&store);
    std::fs::create_dir_all(scan_dir.join("recon")).unwrap();
    // Only the metrics, and those without most keys.
    std::fs::write(
        scan_dir.join("recon/metrics.json"),
        r#"{"device": "flex", "stages": [{"name": "load", "seconds": 0.5}]}"#,
    )
    .unwrap();
    let path = mvps_rig::report::write_report(&scan_dir).unwrap();
    let html = std::fs::read_to_string(path).unwrap();
    for missing in [
        "recon/mesh.ply",
        "recon/priors/ (3 views expected)",
        "loss_curve",
        "metrics.json evaluation",
    ] {
        assert!(
            html.contains(missing) && html.contains("not available"),
            "{missing} should be reported not available"
        );
    }
    assert!(html.contains("recon/mesh.ply is missing: the reconstruction did not finish"));
    // The views are still shown.
    assert_eq!(html.matches("<img ").count(), VIEWS);

    // No recon/ at all: nothing to report, and the error says what to run.
    std::fs::remove_dir_all(scan_dir.join("recon")).unwrap();
    let error = mvps_rig::report::write_report(&scan_dir)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("no recon/") && error.contains("rig reconstruct"),
        "{error}"
    );
    std::fs::remove_dir_all(&store).ok();
}
