//! The evaluation protocol on shapes whose answer is known: a mesh against itself scores
//! perfectly, and two concentric spheres d apart are d apart by Chamfer, with the F-score
//! switching from 0 to 1 as τ passes d.

use calibration::camera::CameraModel;
use formats::mesh::TriangleMesh;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use reconstruction::eval::{EvalOptions, SurfaceIndex, evaluate};
use reconstruction::mesh::MaskedView;

/// Icosphere subdivisions: 20·4⁵ triangles, whose chords sit within 0.003 mm of a 20 mm sphere,
/// far below the tolerances asserted here.
const SUBDIVISIONS: usize = 5;

/// A geodesic sphere of `radius` mm centred on the origin (the formats crate's unit icosphere,
/// scaled), wound outward.
fn icosphere(radius: f64, subdivisions: usize) -> TriangleMesh {
    let unit = formats::mesh::icosphere(subdivisions as u32);
    TriangleMesh {
        positions: unit.positions.iter().map(|p| p * radius).collect(),
        triangles: unit.triangles,
    }
}

/// A camera at `eye` looking at the world origin, OpenCV axes (x right, y down, z forward),
/// world +Y up.
fn looking_at_origin(eye: Point3<f64>) -> Isometry3<f64> {
    let forward = (-eye.coords).normalize();
    let right = forward.cross(&Vector3::y()).normalize();
    let down = forward.cross(&right);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        right.transpose(),
        down.transpose(),
        forward.transpose(),
    ]));
    let translation = -(rotation * eye.coords);
    Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// Eight views in a ring 150 mm from the origin, slightly above, every pixel in the mask.
fn ring_of_views() -> Vec<MaskedView> {
    let camera = CameraModel::pinhole(96, 80, 0.5);
    (0..8)
        .map(|v| {
            let angle = v as f64 * std::f64::consts::TAU / 8.0;
            let eye = Point3::new(150.0 * angle.cos(), 30.0, 150.0 * angle.sin());
            MaskedView::new(camera, looking_at_origin(eye), vec![true; 96 * 80]).unwrap()
        })
        .collect()
}

#[test]
fn a_mesh_against_itself_has_zero_chamfer_and_perfect_fscore() {
    let sphere = icosphere(20.0, SUBDIVISIONS);
    let views = ring_of_views();
    let evaluation = evaluate(&sphere, &sphere, &views, &EvalOptions::default()).unwrap();
    let (rec, gt) = evaluation.point_counts();
    eprintln!(
        "self-evaluation: {rec} + {gt} points, Chamfer {:e} mm",
        evaluation.chamfer_mm
    );
    assert_eq!(rec, gt);
    assert!(
        rec > 8 * 500,
        "the sphere fills a good part of every view: {rec} hits"
    );
    assert!(evaluation.chamfer_mm < 1e-9, "{}", evaluation.chamfer_mm);
    for f in &evaluation.fscores {
        assert_eq!(f.fscore, 1.0, "τ = {}", f.tau_mm);
    }
    assert!(evaluation.normal_error_deg.unwrap() < 1e-4);
    let json = evaluation.to_json();
    assert_eq!(json["fscore"]["0.5"], 1.0);
    assert_eq!(json["fscore"]["1"], 1.0);
    assert_eq!(json["fscore"]["2"], 1.0);
    assert_eq!(json["views"].as_array().unwrap().len(), 8);
}

#[test]
fn spheres_d_apart_have_chamfer_d_and_fscore_switching_at_d() {
    let (r, d) = (20.0, 1.0);
    let truth = icosphere(r, SUBDIVISIONS);
    let reconstructed = icosphere(r + d, SUBDIVISIONS);
    let views = ring_of_views();
    let options = EvalOptions {
        stride: 2,
        taus_mm: vec![0.5, 0.9, 1.1, 2.0],
    };
    let evaluation = evaluate(&reconstructed, &truth, &views, &options).unwrap();
    eprintln!(
        "spheres {r} and {} mm: Chamfer {:.4} mm (accuracy {:.4}, completeness {:.4}), normal error {:.3}°",
        r + d,
        evaluation.chamfer_mm,
        evaluation.accuracy_mm,
        evaluation.completeness_mm,
        evaluation.normal_error_deg.unwrap()
    );
    // Tessellation moves each surface by < 0.003 mm; 0.01 mm covers both with margin.
    assert!(
        (evaluation.chamfer_mm - d).abs() < 0.01,
        "{}",
        evaluation.chamfer_mm
    );
    assert!((evaluation.accuracy_mm - d).abs() < 0.01);
    assert!((evaluation.completeness_mm - d).abs() < 0.01);
    for (tau, expected) in [(0.5, 0.0), (0.9, 0.0), (1.1, 1.0), (2.0, 1.0)] {
        let f = evaluation.fscore_at(tau).unwrap();
        assert_eq!(f.fscore, expected, "τ = {tau}: {f:?}");
    }
    // The same pixel meets the two spheres at nearby points with nearly parallel normals.
    assert!(evaluation.normal_error_deg.unwrap() < 5.0);
}

#[test]
fn a_mesh_in_another_frame_is_reported_not_scored() {
    let truth = icosphere(20.0, 2);
    let elsewhere = truth.transformed(1.0, &Rotation3::identity(), &Vector3::new(0.0, 500.0, 0.0));
    let error = evaluate(
        &elsewhere,
        &truth,
        &ring_of_views(),
        &EvalOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(error.contains("reconstructed mesh"), "{error}");
    assert!(error.contains("frame"), "{error}");
}

#[test]
fn surface_distance_is_to_the_surface_not_to_its_vertices() {
    // A point above a face centre of a coarse sphere: nearer the face than any vertex.
    let sphere = icosphere(10.0, 0);
    let index = SurfaceIndex::build(&sphere);
    let [a, b, c] = sphere.triangles[0].map(|i| sphere.positions[i as usize]);
    let centre = Point3::from((a.coords + b.coords + c.coords) / 3.0);
    let outward = (b - a).cross(&(c - a)).normalize();
    let p = centre + outward * 0.5;
    let distance = index.distance(&p).unwrap();
    assert!((distance - 0.5).abs() < 1e-9, "{distance}");
    let nearest_vertex = sphere
        .positions
        .iter()
        .map(|v| (v - p).norm())
        .fold(f64::INFINITY, f64::min);
    assert!(nearest_vertex > 2.0 * distance);
}

fn run_rig(args: &[&std::ffi::OsStr]) -> String {
    let output = crate::support::rig()
        .env("RUST_LOG", "error")
        .args(args)
        .output()
        .expect("run rig");
    assert!(
        output.status.success(),
        "rig {args:?}\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

#[test]
fn rig_eval_scores_a_diligent_mv_folder_against_its_own_mesh() {
    let root = crate::support::scratch("eval-dmv");
    let object = root.join("demoPNG");
    let os = |s: &'static str| std::ffi::OsStr::new(s);
    run_rig(&[
        os("sim"),
        os("render"),
        os("--layout"),
        os("diligent-mv"),
        os("--views"),
        os("6"),
        os("--lights"),
        os("3"),
        os("--width"),
        os("120"),
        os("--height"),
        os("96"),
        os("--out"),
        object.as_os_str(),
    ]);
    // The ground truth against itself through the dataset's own masks and poses: a perfect score
    // shows the folder's cameras, masks and mesh_Gt.ply were read in one frame.
    let truth = object.join("mesh_Gt.ply");
    let stdout = run_rig(&[
        os("eval"),
        os("--mesh"),
        truth.as_os_str(),
        os("--dataset"),
        object.as_os_str(),
    ]);
    let json: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(json["chamfer_mm"].as_f64().unwrap() < 1e-9, "{json}");
    assert_eq!(json["fscore"]["0.5"], 1.0);
    // Nearly every in-mask pixel sees the mesh: the masks are the renderer's own, and only the
    // simulator's mild lens distortion, which the DiLiGenT-MV format does not carry, moves the
    // silhouette edge by a fraction of a pixel.
    let views = json["views"].as_array().unwrap();
    for view in views {
        let (rays, hits) = (
            view["rays"].as_u64().unwrap(),
            view["ground_truth_hits"].as_u64().unwrap(),
        );
        assert!(rays > 0 && hits as f64 >= 0.95 * rays as f64, "{view}");
    }

    let hull = root.join("hull.ply");
    run_rig(&[
        os("hull"),
        object.as_os_str(),
        os("--out"),
        hull.as_os_str(),
        os("--resolution"),
        os("48"),
    ]);
    let stdout = run_rig(&[
        os("eval"),
        os("--mesh"),
        hull.as_os_str(),
        os("--dataset"),
        object.as_os_str(),
        os("--tau"),
        os("3"),
    ]);
    let json: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let chamfer = json["chamfer_mm"].as_f64().unwrap();
    eprintln!(
        "visual hull of the demo object from 6 DiLiGenT-MV views: Chamfer {chamfer:.3} mm, F@3mm {}",
        json["fscore"]["3"]
    );
    assert!(chamfer.is_finite() && chamfer > 0.0);
    assert!(
        json["fscore"]["3"].as_f64().is_some(),
        "the requested τ is reported: {json}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
