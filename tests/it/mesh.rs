//! Meshing as the reconstruction pipeline uses it: analytic fields meshed watertight with the
//! right topology, area and volume; stray blobs dropped; and the visual-hull baseline of a small
//! simulated scan, evaluated against the scan's ground-truth mesh from the command line.

use formats::mesh::TriangleMesh;
use nalgebra::Point3;
use reconstruction::mesh::{
    MeshSummary, ScalarGrid, euler_characteristic, is_watertight, largest_component,
    marching_cubes, sample_grid,
};
use std::f64::consts::PI;

use std::process::Command;

/// Relative tolerance on area and volume of the analytic shapes at ~60 cells across: the
/// piecewise-linear surface's chords cut inside a curved surface by O(h²/r), well under 1 %.
const SHAPE_TOLERANCE: f64 = 0.01;

fn relative_error(measured: f64, expected: f64) -> f64 {
    (measured - expected).abs() / expected
}

fn sphere_field(centre: Point3<f64>, radius: f64) -> impl Fn(&Point3<f64>) -> f32 + Sync {
    move |p| ((p - centre).norm() - radius) as f32
}

#[test]
fn a_sphere_meshes_watertight_with_genus_zero_and_its_area_and_volume() {
    let r = 10.0;
    let grid = ScalarGrid::from_fn(
        Point3::new(-12.0, -12.0, -12.0),
        Point3::new(12.0, 12.0, 12.0),
        64,
        sphere_field(Point3::origin(), r),
    )
    .unwrap();
    let mesh = marching_cubes(&grid, 0.0);
    let summary = MeshSummary::of(&mesh);
    let (area, volume) = (4.0 * PI * r * r, 4.0 / 3.0 * PI * r.powi(3));
    eprintln!(
        "sphere r = {r} at 64 cells: {} vertices, {} triangles, area error {:.3} %, volume error {:.3} %",
        summary.vertices,
        summary.triangles,
        100.0 * relative_error(summary.area_mm2, area),
        100.0 * relative_error(summary.volume_mm3, volume)
    );
    assert!(summary.watertight);
    assert_eq!(euler_characteristic(&mesh), 2);
    assert!(relative_error(summary.area_mm2, area) < SHAPE_TOLERANCE);
    // Positive volume: the triangles face outward.
    assert!(relative_error(summary.volume_mm3, volume) < SHAPE_TOLERANCE);
    // Vertices lie on the surface up to the linear interpolation's error.
    let worst = mesh
        .positions
        .iter()
        .map(|p| (p.coords.norm() - r).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 0.05 * grid.spacing,
        "vertex off the sphere by {worst} mm"
    );
}

#[test]
fn a_torus_meshes_watertight_with_genus_one_and_its_area_and_volume() {
    let (major, minor) = (10.0, 4.0);
    // The batched path, as the neural SDF drives it.
    let grid = sample_grid(
        Point3::new(-15.0, -5.0, -15.0),
        Point3::new(15.0, 5.0, 15.0),
        72,
        4096,
        |points| {
            Ok(points
                .iter()
                .map(|&[x, y, z]| {
                    let ring = (x * x + z * z).sqrt() - major as f32;
                    (ring * ring + y * y).sqrt() - minor as f32
                })
                .collect())
        },
    )
    .unwrap();
    let mesh = marching_cubes(&grid, 0.0);
    let summary = MeshSummary::of(&mesh);
    let area = 4.0 * PI * PI * major * minor;
    let volume = 2.0 * PI * PI * major * minor * minor;
    eprintln!(
        "torus R = {major}, r = {minor} at 72 cells: {} triangles, area error {:.3} %, volume error {:.3} %",
        summary.triangles,
        100.0 * relative_error(summary.area_mm2, area),
        100.0 * relative_error(summary.volume_mm3, volume)
    );
    assert!(summary.watertight);
    assert_eq!(euler_characteristic(&mesh), 0);
    assert!(relative_error(summary.area_mm2, area) < SHAPE_TOLERANCE);
    assert!(relative_error(summary.volume_mm3, volume) < SHAPE_TOLERANCE);
}

#[test]
fn the_iso_value_selects_the_level_set() {
    // The sphere field's level 2 is the sphere of radius r + 2.
    let grid = ScalarGrid::from_fn(
        Point3::new(-10.0, -10.0, -10.0),
        Point3::new(10.0, 10.0, 10.0),
        48,
        sphere_field(Point3::origin(), 5.0),
    )
    .unwrap();
    let mesh = marching_cubes(&grid, 2.0);
    let volume = 4.0 / 3.0 * PI * 7.0f64.powi(3);
    assert!(is_watertight(&mesh));
    assert!(relative_error(mesh.volume(), volume) < SHAPE_TOLERANCE);
}

#[test]
fn largest_component_drops_a_second_blob() {
    let big = sphere_field(Point3::new(-7.0, 0.0, 0.0), 6.0);
    let small = sphere_field(Point3::new(9.0, 0.0, 0.0), 3.0);
    let grid = ScalarGrid::from_fn(
        Point3::new(-14.0, -7.0, -7.0),
        Point3::new(13.0, 7.0, 7.0),
        90,
        |p| big(p).min(small(p)),
    )
    .unwrap();
    let both = marching_cubes(&grid, 0.0);
    assert_eq!(euler_characteristic(&both), 4, "two spheres");
    let kept = largest_component(&both);
    assert!(is_watertight(&kept));
    assert_eq!(euler_characteristic(&kept), 2);
    assert!(relative_error(kept.volume(), 4.0 / 3.0 * PI * 216.0) < SHAPE_TOLERANCE);
    assert!(
        kept.positions.iter().all(|p| p.x < 1.0),
        "the small blob's vertices are gone"
    );
    assert!(
        kept.triangles
            .iter()
            .flatten()
            .all(|&i| (i as usize) < kept.positions.len())
    );
    assert!(kept.positions.len() < both.positions.len());
}

/// A benchmark, not a test: `cargo test -p mvps-rig --test it mesh:: -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark: meshes a 256³ grid and prints the time"]
fn benchmark_meshing_a_256_cubed_grid() {
    let field = sphere_field(Point3::origin(), 40.0);
    let started = std::time::Instant::now();
    let grid = ScalarGrid::from_fn(
        Point3::new(-50.0, -50.0, -50.0),
        Point3::new(50.0, 50.0, 50.0),
        256,
        field,
    )
    .unwrap();
    let sampled = started.elapsed();
    let mesh = marching_cubes(&grid, 0.0);
    let meshed = started.elapsed() - sampled;
    let kept = largest_component(&mesh);
    let cleaned = started.elapsed() - sampled - meshed;
    let watertight = is_watertight(&kept);
    eprintln!(
        "{:?} grid: sampling {sampled:.2?}, meshing {meshed:.2?}, largest component {cleaned:.2?}, \
         watertight check {:.2?}; {} triangles",
        grid.dims,
        started.elapsed() - sampled - meshed - cleaned,
        mesh.triangles.len()
    );
    assert!(watertight);
}

use crate::support::quiet_rig as rig;
use crate::support::spot_mesh;

fn run_ok(command: &mut Command) -> String {
    let output = command.output().expect("run rig");
    assert!(
        output.status.success(),
        "{command:?}\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

#[test]
fn rig_hull_of_a_simulated_scan_is_watertight_and_close_to_the_ground_truth() {
    let Some(spot) = spot_mesh() else {
        return;
    };
    let root = crate::support::scratch("hull");
    let scan = root.join("scan");
    run_ok(
        rig()
            .args(["sim", "render", "--views", "8", "--lights", "4"])
            .args(["--width", "160", "--height", "128", "--mesh"])
            .arg(&spot)
            .arg("--out")
            .arg(&scan),
    );
    let hull = root.join("hull.ply");
    let stdout = run_ok(rig().arg("hull").arg(&scan).arg("--out").arg(&hull).args([
        "--resolution",
        "64",
        "--obj",
    ]));
    eprintln!("{stdout}");
    let mesh = TriangleMesh::load(&hull).unwrap();
    assert!(is_watertight(&mesh));
    assert!(hull.with_extension("obj").exists());
    let truth = TriangleMesh::load(&scan.join("gt/mesh.ply")).unwrap();
    // The hull contains the object: never less volume.
    assert!(
        mesh.volume() > truth.volume(),
        "hull {} mm³ < object {} mm³",
        mesh.volume(),
        truth.volume()
    );

    let json_path = root.join("eval.json");
    let stdout = run_ok(
        rig()
            .args(["eval", "--mesh"])
            .arg(&hull)
            .arg("--dataset")
            .arg(&scan)
            .args(["--stride", "2", "--json"])
            .arg(&json_path),
    );
    let printed: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    assert_eq!(printed, written);
    let chamfer = printed["chamfer_mm"].as_f64().unwrap();
    let (lo, hi) = truth.bounds();
    let size = (hi - lo).max();
    eprintln!(
        "visual hull of spot, 8 views at 160×128, 64 cells: Chamfer {chamfer:.3} mm (object {size:.0} mm), F@1mm {}, F@2mm {}",
        printed["fscore"]["1"], printed["fscore"]["2"]
    );
    assert!(chamfer.is_finite() && chamfer > 0.0);
    // Eight silhouettes leave concavities uncarved, but the hull hugs the object: a loose bound.
    assert!(
        chamfer < 0.05 * size,
        "Chamfer {chamfer} mm for a {size} mm object"
    );
    let fscore_2 = printed["fscore"]["2"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&fscore_2));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn rig_hull_names_a_folder_that_is_not_a_dataset() {
    let output = rig()
        .args([
            "hull",
            "/nonexistent/rig-hull-dataset",
            "--out",
            "/tmp/x.ply",
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("/nonexistent/rig-hull-dataset"), "{stderr}");
}
