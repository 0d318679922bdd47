//! The multi-view-stereo prior on a simulated scan with exact ground truth: a textured object,
//! 12 views around the turntable, recovered depth within a stated bound on the confident pixels;
//! a textureless copy of the same views that the sweep must not be confident about; and
//! `rig mvs` writing its files.

use burn::tensor::Device;
use reconstruction::priors::mvs::{
    MvsImage, MvsOptions, MvsView, depth_error, load_scan_views, reconstruct, select_sources,
};
use std::path::{Path, PathBuf};

use std::sync::OnceLock;

const VIEWS: &str = "12";
const WIDTH: &str = "160";
const HEIGHT: &str = "128";

use crate::support::quiet_rig as rig;

/// One simulated textured scan shared by the tests (rendering is the slow part).
fn textured_scan() -> &'static Path {
    static SCAN: OnceLock<PathBuf> = OnceLock::new();
    SCAN.get_or_init(|| {
        let root = crate::support::scratch("mvs");
        let output = rig()
            .args(["sim", "render", "--mesh", "demo", "--material", "textured"])
            .args([
                "--views", VIEWS, "--lights", "4", "--width", WIDTH, "--height", HEIGHT,
            ])
            .arg("--out")
            .arg(&root)
            .output()
            .expect("run rig scan");
        assert!(
            output.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
        root
    })
}

fn ground_truth_depth(scan: &Path, view: usize) -> Vec<f32> {
    let (_, depth) = formats::npy::read_f32(
        &scan
            .join("gt")
            .join(format!("v{view:03}"))
            .join("depth.npy"),
    )
    .unwrap();
    depth
}

/// Camera distance of a view: the world origin's depth, mm.
fn camera_distance_mm(view: &MvsView) -> f64 {
    view.camera_from_world.translation.vector.norm()
}

#[test]
fn median_depth_error_on_confident_pixels_of_a_textured_object_is_within_a_quarter_percent_of_the_distance()
 {
    let scan = textured_scan();
    let views = load_scan_views(scan, 1, MvsImage::Albedo).unwrap();
    let options = MvsOptions::default();
    // View 0 and the views either side of it, so view 0's depths can be checked for consistency.
    let result = reconstruct(&Device::flex(), &views, &[0, 1, 11], &options).unwrap();
    let map = result.maps[0].as_ref().unwrap();
    let truth = ground_truth_depth(scan, 0);
    let confident: Vec<bool> = map.confidence.iter().map(|&c| c >= options.tau).collect();
    let error = depth_error(&map.depth_mm, &truth, &confident);
    let mask_pixels = views[0].mask.iter().filter(|&&m| m).count();
    let distance = camera_distance_mm(&views[0]);
    eprintln!(
        "view 0: {} of {mask_pixels} mask pixels confident; depth error mean {:.3} mm, median {:.3} mm \
         at {distance:.0} mm; sweep {:.2} s",
        error.pixels,
        error.mean_mm,
        error.median_mm,
        result.sweep_seconds[0].unwrap()
    );
    assert!(
        error.pixels as f64 > 0.15 * mask_pixels as f64,
        "only {} of {mask_pixels} mask pixels are confident",
        error.pixels
    );
    // The confidence predicts the error (what the uncertainty-weighted MVS term relies on):
    // the confident pixels' mean error is at most half that of the other object pixels.
    let rest: Vec<bool> = map
        .confidence
        .iter()
        .zip(&views[0].mask)
        .map(|(&c, &inside)| inside && c < options.tau)
        .collect();
    let rest_error = depth_error(&map.depth_mm, &truth, &rest);
    eprintln!(
        "view 0: confident {} px, mean error {:.3} mm; the rest {} px, mean error {:.3} mm \
         (ratio {:.2})",
        error.pixels,
        error.mean_mm,
        rest_error.pixels,
        rest_error.mean_mm,
        error.mean_mm / rest_error.mean_mm
    );
    assert!(
        error.mean_mm <= 0.5 * rest_error.mean_mm,
        "confident pixels' mean error {:.3} mm against the rest's {:.3} mm",
        error.mean_mm,
        rest_error.mean_mm
    );
    // Bound: 0.25 % of the camera distance (1.25 mm at 500 mm; measured 0.66 mm), about a
    // depth step and a half of the 96-hypothesis sweep over the hull's 82 mm.
    assert!(
        error.median_mm < 0.0025 * distance,
        "median error {:.3} mm at {distance:.0} mm",
        error.median_mm
    );
    assert!(
        // The mean is outlier-dominated (measured 5 mm): wrong but confident matches remain
        // until the consistency check.
        error.mean_mm < 0.02 * distance,
        "mean error {:.3} mm at {distance:.0} mm",
        error.mean_mm
    );
    // The fused cloud: consistent points of the three views, close to the true surface as seen
    // from view 0 (their world positions reprojected into its ground-truth depth).
    let consistent = result.consistent[0].as_ref().unwrap();
    let kept = consistent
        .iter()
        .zip(&confident)
        .filter(|&(&a, &b)| a && b)
        .count();
    eprintln!("{kept} of {} confident pixels are consistent", error.pixels);
    assert!(kept > 0, "no confident pixel is consistent");
    assert!(!result.points.is_empty());
    let from_view0: Vec<_> = result.points.iter().filter(|p| p.view == 0).collect();
    assert_eq!(from_view0.len(), kept);
    let view = &views[0];
    let mut errors: Vec<f64> = from_view0
        .iter()
        .filter_map(|p| {
            let in_camera = view.camera_from_world * p.position_in_world.cast::<f64>();
            let pixel = view.camera.project(&in_camera)?;
            let i =
                pixel.y.round() as usize * view.camera.width as usize + pixel.x.round() as usize;
            (truth[i] > 0.0).then(|| (in_camera.z - truth[i] as f64).abs())
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!("fused points of view 0: median error {median:.3} mm");
    assert!(
        median < 0.0025 * distance,
        "fused points' median error {median:.3} mm"
    );
}

#[test]
fn a_textureless_object_gets_low_confidence_where_a_textured_one_gets_high() {
    let scan = textured_scan();
    let textured = load_scan_views(scan, 1, MvsImage::Albedo).unwrap();
    // The same geometry, silhouettes and poses, but a uniform image: only the silhouette edges
    // carry any signal.
    let flat: Vec<MvsView> = textured
        .iter()
        .map(|v| {
            let image = v.mask.iter().map(|&m| if m { 1.0 } else { 0.0 }).collect();
            MvsView::new(v.camera, v.camera_from_world, image, v.mask.clone()).unwrap()
        })
        .collect();
    let options = MvsOptions {
        refine_depths: 0,
        ..MvsOptions::default()
    };
    let device = Device::flex();
    let share = |views: &[MvsView]| {
        let result = reconstruct(&device, views, &[0], &options).unwrap();
        result.maps[0]
            .as_ref()
            .unwrap()
            .confident_share(options.tau)
    };
    let (textured_share, flat_share) = (share(&textured), share(&flat));
    eprintln!(
        "confident share: textured {:.1} %, textureless {:.1} %",
        100.0 * textured_share,
        100.0 * flat_share
    );
    assert!(textured_share > 0.15, "textured: {textured_share}");
    assert!(flat_share < 0.1, "textureless: {flat_share}");
    assert!(flat_share < textured_share / 4.0);
}

#[test]
fn sources_are_the_nearest_views_around_the_turntable() {
    let views = load_scan_views(textured_scan(), 4, MvsImage::Median).unwrap();
    let sources = select_sources(&views, 0, 3);
    assert_eq!(sources.len(), 3);
    let mut first_two = sources[..2].to_vec();
    first_two.sort();
    assert_eq!(first_two, vec![1, 11], "{sources:?}");
    assert!(sources[2] == 2 || sources[2] == 10, "{sources:?}");
}

#[test]
fn rig_mvs_writes_depth_confidence_and_a_point_cloud() {
    let scan = textured_scan();
    let out = crate::support::scratch("mvs-out");
    let output = rig()
        .arg("mvs")
        .arg(scan)
        .arg("--out")
        .arg(&out)
        .args([
            "--views",
            "0,1,11",
            "--depths",
            "48",
            "--device",
            "cpu",
            "--downsample",
            "2",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains("depth error on confident pixels"),
        "{stdout}"
    );
    let (shape, depth) = formats::npy::read_f32(&out.join("depth_v000.npy")).unwrap();
    assert_eq!(shape, vec![64, 80]);
    assert!(depth.iter().any(|&d| d > 0.0));
    let confidence = image::open(out.join("confidence_v011.png")).unwrap();
    assert_eq!((confidence.width(), confidence.height()), (80, 64));
    assert!(
        !out.join("confidence_v005.png").exists(),
        "only the asked views"
    );
    let ply = std::fs::read(out.join("points.ply")).unwrap();
    let header_end = ply
        .windows(11)
        .position(|w| w == b"end_header\n")
        .expect("a PLY header")
        + 11;
    let header = String::from_utf8_lossy(&ply[..header_end]);
    let count: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(count > 0, "{header}");
    assert_eq!(ply.len() - header_end, count * 7 * 4, "7 floats per vertex");
}
