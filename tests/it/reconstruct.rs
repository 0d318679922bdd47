//! The neural-SDF reconstruction on small simulated scans: the fitted field's zero level set
//! lies on the ground-truth surface (mean |f| at ground-truth surface points, mm), much closer
//! than the initial sphere does.

use nalgebra::Point3;
use reconstruction::priors::cnn::{CnnOptions, ComputeDevice};
use reconstruction::priors::mvs::{MvsImage, MvsOptions};
use reconstruction::recon::data::{PriorOptions, PsPrior, depth_point, load_scan};
use reconstruction::recon::field::Architecture;
use reconstruction::recon::optimise::{LossTerms, OptimiseOptions};
use reconstruction::recon::pipeline::{
    FieldConfig, ReconstructOptions, reconstruct, surface_error_mm,
};
use std::path::{Path, PathBuf};

use crate::support::rig;

fn render_scan(dir: &Path, views: usize, lights: usize, width: u32, height: u32) {
    let status = rig()
        .args(["sim", "render", "--mesh", "demo", "--material", "textured"])
        .args([
            "--views",
            &views.to_string(),
            "--lights",
            &lights.to_string(),
        ])
        .args([
            "--width",
            &width.to_string(),
            "--height",
            &height.to_string(),
        ])
        .arg("--out")
        .arg(dir)
        .status()
        .unwrap();
    assert!(status.success());
}

/// Ground-truth surface points: every `stride`-th object pixel's depth of every view.
fn ground_truth_points(dir: &Path, stride: usize) -> Vec<Point3<f64>> {
    let views = load_scan(dir, 1).unwrap();
    let mut points = Vec::new();
    for (v, view) in views.iter().enumerate() {
        let path = dir.join("gt").join(format!("v{v:03}")).join("depth.npy");
        let (_, depth) = formats::npy::read_f32(&path).unwrap();
        for (i, &d) in depth.iter().enumerate().step_by(stride) {
            if d > 0.0 && d.is_finite() {
                points.push(depth_point(view, i, d as f64));
            }
        }
    }
    points
}

fn options(iterations: usize) -> ReconstructOptions {
    ReconstructOptions {
        downsample: 1,
        architecture: Architecture::fast(14, 256),
        config: FieldConfig::Fast,
        optimise: OptimiseOptions {
            iterations,
            rays_per_view: 96,
            views_per_batch: 4,
            samples: 24,
            coarse_samples: 48,
            eikonal_points: 512,
            learning_rate: 5e-3,
            lambda_mask: 0.5,
            lambda_eikonal: 1.0,
            terms: LossTerms::all(),
            single_light: false,
            fd_step: 2e-3,
            seed: 1,
            final_beta: 0.005,
            inside_ray_share: 0.7,
            mask_inside: true,
        },
        priors: PriorOptions {
            ps: PsPrior::Robust,
            cnn: CnnOptions::default(),
            compute: ComputeDevice::Cpu,
            mvs: MvsOptions {
                depths: 48,
                ..MvsOptions::default()
            },
            mvs_image: MvsImage::Albedo,
            skip_mvs: false,
            skip_ps: false,
            use_uncertainty: true,
        },
        mesh_resolution: 64,
        resume: true,
        checkpoint_every: 50,
        log_every: 25,
        device_name: "cpu (flex)".into(),
    }
}

fn temp(name: &str) -> PathBuf {
    crate::support::scratch(&format!("recon-{name}"))
}

#[test]
fn the_fitted_field_passes_through_the_ground_truth_surface() {
    let root = temp("fit");
    let scan = root.join("scan");
    render_scan(&scan, 8, 8, 120, 96);
    let iterations: usize = std::env::var("RECON_TEST_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let device = ComputeDevice::Cpu.device();
    let started = std::time::Instant::now();
    let result = reconstruct(
        &scan,
        &root.join("recon"),
        &options(iterations),
        &device,
        |m| eprintln!("{m}"),
        |i, p| eprintln!("{i}: {p:?}"),
    )
    .unwrap();
    eprintln!(
        "reconstruction took {:.1} s",
        started.elapsed().as_secs_f64()
    );
    // The batches are drawn on the device: per iteration only the list of views and a few
    // constants go up (the bound is 64 KB; the rays' taps alone would be 442 KB), and
    // the loss comes back once per log interval (25 iterations), plus once per checkpoint (50).
    let transfers = result.metrics.transfers;
    eprintln!("per iteration: {transfers:?}");
    assert_eq!(transfers.iterations, iterations);
    assert!(
        transfers.host_to_device_bytes <= 64.0 * 1024.0,
        "{transfers:?}"
    );
    assert!(
        transfers.syncs <= 1.0 / 25.0 + 1.0 / 50.0 + 1e-9 && transfers.syncs > 0.0,
        "{transfers:?}"
    );
    let points = ground_truth_points(&scan, 7);
    let fitted = surface_error_mm(&result.field, &result.normalisation, &points, &device).unwrap();
    let initial =
        reconstruction::recon::field::SceneField::new(*result.field.architecture(), 1, &device);
    let before = surface_error_mm(&initial, &result.normalisation, &points, &device).unwrap();
    eprintln!(
        "mean |f| at {} ground-truth surface points: {fitted:.3} mm (initial sphere {before:.3} mm; \
         bounding radius {:.1} mm)",
        points.len(),
        result.normalisation.radius
    );
    assert!(
        fitted < before / 3.0,
        "{fitted} mm vs {before} mm at the start"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// The optimisation on wgpu (in CI: Mesa's software Vulkan) computes what flex computes: the
/// same seed gives the same initial field and batches, so the first steps' losses agree.
#[test]
fn the_optimisation_runs_on_wgpu_as_on_flex() {
    // Skips without a Vulkan driver, or fails when MVPS_REQUIRE_VULKAN is set (CI sets it).
    if reconstruction::priors::cnn::wgpu_device_for_test("the optimisation on wgpu").is_none() {
        return;
    }
    let root = temp("wgpu");
    let scan = root.join("scan");
    render_scan(&scan, 4, 4, 64, 48);
    let mut options = options(3);
    options.optimise.rays_per_view = 32;
    options.optimise.samples = 8;
    options.optimise.coarse_samples = 16;
    options.optimise.eikonal_points = 64;
    options.priors.skip_mvs = true;
    let mut curves = Vec::new();
    for (name, compute) in [("flex", ComputeDevice::Cpu), ("wgpu", ComputeDevice::Wgpu)] {
        options.log_every = 1;
        let device = compute.device();
        let result = reconstruct(
            &scan,
            &root.join(name),
            &options,
            &device,
            |_| {},
            |_, _| {},
        )
        .unwrap();
        let totals: Vec<f64> = result.metrics.loss_curve.iter().map(|p| p.total).collect();
        eprintln!("{name}: losses {totals:?}");
        curves.push(totals);
    }
    assert_eq!(curves[0].len(), 3);
    // The first step sees identical weights and batches (the device generator draws the same
    // numbers on both backends): the losses agree to float rounding. Later steps agree less
    // tightly: the backends' rounding differs in the last bits, and the importance sampler,
    // which reads the field, can then place a sample in the neighbouring interval.
    for (step, (a, b)) in curves[0].iter().zip(&curves[1]).enumerate() {
        let tolerance = if step == 0 { 1e-4 } else { 1e-2 };
        assert!(
            (a - b).abs() < tolerance * a.abs().max(1.0),
            "step {}: flex {a} vs wgpu {b}",
            step + 1
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// The Chamfer distance the small CLI reconstruction must reach (its object is about 60 mm
/// across, seen at 96×80 pixels: a pixel covers about 0.8 mm). It measured 0.369 mm before the
/// near-light priors and the focused, two-sided mask term, 0.131 mm after.
const CLI_CHAMFER_BOUND_MM: f64 = 0.4;

/// `rig reconstruct` end to end on a small scan: killed mid-optimisation, started again with
/// the same command it continues its checkpoint (and reuses its cached priors), and writes a
/// watertight mesh near the truth with `metrics.json` (stages, loss curve) beside it.
#[test]
fn rig_reconstruct_resumes_after_a_kill_and_writes_a_watertight_mesh() {
    let root = temp("cli");
    let scan = root.join("scan");
    render_scan(&scan, 6, 8, 96, 80);
    let args = [
        "reconstruct",
        "--iters",
        "120",
        "--resolution",
        "64",
        "--ps",
        "robust",
        "--rays",
        "64",
        "--samples",
        "24",
        "--checkpoint-every",
        "20",
        "--log-every",
        "10",
    ];
    let mut child = rig().args(args).arg(&scan).spawn().unwrap();
    let state = scan.join("recon").join("checkpoint.json");
    let started = std::time::Instant::now();
    let killed_at = loop {
        if let Ok(text) = std::fs::read_to_string(&state) {
            let json: serde_json::Value = serde_json::from_str(&text).unwrap();
            let iteration = json["iteration"].as_u64().unwrap();
            if iteration >= 20 {
                child.kill().unwrap();
                child.wait().unwrap();
                break iteration;
            }
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("rig reconstruct ended ({status}) before its first checkpoint");
        }
        assert!(
            started.elapsed().as_secs() < 1200,
            "no checkpoint after 20 minutes"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert!(!scan.join("recon").join("mesh.ply").exists());
    let output = rig().args(args).arg(&scan).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    let metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(scan.join("recon").join("metrics.json")).unwrap(),
    )
    .unwrap();
    let resumed = metrics["resumed_from"]
        .as_u64()
        .expect("the second run resumed");
    assert!(
        resumed >= killed_at,
        "resumed from {resumed}, killed at {killed_at}"
    );
    assert_eq!(
        metrics["priors"]["reused_from_cache"], true,
        "the second run reads the priors the first one cached instead of recomputing them"
    );
    assert_eq!(metrics["iterations"], 120);
    assert_eq!(metrics["mesh"]["watertight"], true);
    let curve = metrics["loss_curve"].as_array().unwrap();
    assert_eq!(
        curve.len(),
        12,
        "one point per 10 iterations across both runs"
    );
    let stages: Vec<&str> = metrics["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    for stage in ["load", "ps_prior", "mvs_prior", "optimise", "mesh"] {
        assert!(stages.contains(&stage), "{stages:?}");
    }
    let mesh = formats::mesh::TriangleMesh::load(&scan.join("recon").join("mesh.ply")).unwrap();
    assert!(reconstruction::mesh::is_watertight(&mesh));
    // Against the simulator's ground truth, by rig eval's protocol (written by the command).
    let chamfer = metrics["evaluation"]["chamfer_mm"].as_f64().unwrap();
    let fscore = metrics["evaluation"]["fscore"]["1"].as_f64().unwrap();
    eprintln!("Chamfer {chamfer:.3} mm, F-score at 1 mm {fscore:.3}");
    assert!(
        chamfer < CLI_CHAMFER_BOUND_MM,
        "Chamfer {chamfer} mm (bound {CLI_CHAMFER_BOUND_MM} mm)"
    );
    for view in 0..6 {
        let normals = scan.join(format!("recon/priors/v{view:03}/normals.png"));
        assert!(normals.exists(), "{}", normals.display());
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// `rig reconstruct` on a DiLiGenT-MV object folder (here rendered by the simulator in that
/// layout): it imports the folder, reconstructs, and hands the mesh back in the dataset's own
/// frame, where `rig eval` against the folder's mesh_Gt.ply scores it as metrics.json did in
/// the imported scan's frame.
#[test]
fn rig_reconstruct_takes_a_diligent_mv_folder_and_answers_in_its_frame() {
    let root = temp("diligent-mv");
    let object = root.join("demoPNG");
    let status = rig()
        .args(["sim", "render", "--layout", "diligent-mv", "--mesh", "demo"])
        .args(["--material", "textured", "--views", "4", "--lights", "6"])
        .args(["--width", "80", "--height", "64", "--out"])
        .arg(&object)
        .status()
        .unwrap();
    assert!(status.success());
    let mesh = root.join("out").join("mesh.ply");
    let output = rig()
        .arg("reconstruct")
        .arg(&object)
        .arg("--out")
        .arg(&mesh)
        .args([
            "--iters",
            "40",
            "--resolution",
            "48",
            "--ps",
            "least-squares",
        ])
        .args(["--rays", "48", "--samples", "16"])
        .current_dir(&root)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(mesh.exists() && mesh.with_extension("obj").exists());
    let metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("out").join("metrics.json")).unwrap(),
    )
    .unwrap();
    let in_scan_frame = metrics["evaluation"]["chamfer_mm"].as_f64().unwrap();
    let eval = rig()
        .args(["eval", "--mesh"])
        .arg(&mesh)
        .arg("--dataset")
        .arg(&object)
        .output()
        .unwrap();
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let in_dataset_frame = json["chamfer_mm"].as_f64().unwrap();
    eprintln!(
        "Chamfer {in_scan_frame:.3} mm (imported scan) vs {in_dataset_frame:.3} mm (dataset)"
    );
    // The same surfaces through the same pixels: equal up to the f32 of the PLY files.
    assert!(
        (in_scan_frame - in_dataset_frame).abs() < 0.02 * in_scan_frame.max(0.1),
        "{in_scan_frame} vs {in_dataset_frame}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
