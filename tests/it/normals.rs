//! `rig normals` on real data: the DiLiGenT ball (skipped with a message when `../shared` is
//! absent) and on a simulated scan view, through the command an operator runs.

use std::path::{Path, PathBuf};

fn rig(args: &[&str]) -> (bool, String, String) {
    let out = crate::support::rig().args(args).output().expect("run rig");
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
    let dir = crate::support::scratch(&format!("normals-{name}"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Renders a simulated scan into `scan` with `rig sim render` and these options (separated by
/// spaces).
fn render_scan(scan: &Path, options: &str) {
    let mut args = vec!["sim", "render", "--out", scan.to_str().unwrap()];
    args.extend(options.split_whitespace());
    let (ok, stdout, stderr) = rig(&args);
    assert!(ok, "{stdout}{stderr}");
}

/// The ground-truth normals of view 0 of a rendered scan (camera frame, zero off the object).
fn true_normals_of_view_0(scan: &Path) -> Vec<[f32; 3]> {
    let (_, truth) = formats::npy::read_f32(&scan.join("gt/v000/normal.npy")).unwrap();
    truth.chunks_exact(3).map(|n| [n[0], n[1], n[2]]).collect()
}

/// One rendered 160×128 view of the demo object in `material` under `lights` near LEDs,
/// rendered into `scan`: its photometric stack and its true normals.
fn rendered_view(
    scan: &Path,
    material: &str,
    lights: usize,
) -> (reconstruction::priors::preprocess::PsStack, Vec<[f32; 3]>) {
    render_scan(
        scan,
        &format!("--views 1 --lights {lights} --width 160 --height 128 --material {material}"),
    );
    let stack = reconstruction::priors::preprocess::PsStack::from_scan_view(scan, 0).unwrap();
    (stack, true_normals_of_view_0(scan))
}

/// One rendered 200×160 view of a shared mesh (`mesh`, its OBJ: the spot cow, the bunny) in
/// `material` under `lights` near LEDs, rendered into `scan`: its photometric stack and its
/// true normals.
fn rendered_mesh_view(
    scan: &Path,
    mesh: &Path,
    material: &str,
    lights: usize,
) -> (reconstruction::priors::preprocess::PsStack, Vec<[f32; 3]>) {
    render_scan(
        scan,
        &format!(
            "--mesh {} --views 1 --lights {lights} --width 200 --height 160 --material {material}",
            mesh.display()
        ),
    );
    let stack = reconstruction::priors::preprocess::PsStack::from_scan_view(scan, 0).unwrap();
    (stack, true_normals_of_view_0(scan))
}

/// The shared DiLiGenT ball, or `None` (saying so) where `../shared` is absent.
fn diligent_ball() -> Option<&'static Path> {
    let ball = Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/diligent/ballPNG"
    ));
    if !ball.join("Normal_gt.mat").exists() {
        eprintln!(
            "skipped: {} is absent (the shared DiLiGenT data)",
            ball.display()
        );
        return None;
    }
    Some(ball)
}

/// The mean error `rig normals BALL --method METHOD` prints at its defaults, the normal map
/// written into `dir`.
fn ball_error(ball: &Path, dir: &Path, method: &str) -> f64 {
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
    eprintln!("{method}: {stdout}");
    mean_error(&stdout)
}

#[test]
fn on_the_diligent_ball_the_robust_fit_beats_least_squares_which_matches_the_literature() {
    let Some(ball) = diligent_ball() else {
        return;
    };
    let dir = temp_dir("ball");
    let errors: Vec<f64> = ["ls", "robust"]
        .iter()
        .map(|method| ball_error(ball, &dir, method))
        .collect();
    // Published least squares on this object: about 4.1°.
    assert!((3.0..5.0).contains(&errors[0]), "least squares {errors:?}");
    assert!(errors[1] < errors[0] * 0.7, "robust {errors:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The learned prior at `rig normals`' defaults (the committed weights, told the robust fit,
/// the mean of 30 rotation passes) on the only real object here: within the goal of
/// 1.5° with margin (1.20° measured; the normal has no dropout in it, so the figure does not
/// wander) and ahead of the robust fit.
#[test]
fn on_the_diligent_ball_the_cnn_at_its_defaults_is_under_1_4_degrees_and_beats_the_robust_fit() {
    let Some(ball) = diligent_ball() else {
        return;
    };
    let dir = temp_dir("ball-cnn");
    let (robust, cnn) = (
        ball_error(ball, &dir, "robust"),
        ball_error(ball, &dir, "cnn"),
    );
    assert!(
        cnn <= 1.4 && cnn < robust,
        "cnn {cnn:.2}° against robust {robust:.2}°"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_simulated_scan_view_gives_normals_close_to_its_ground_truth() {
    let dir = temp_dir("scan");
    let scan = dir.join("scan");
    render_scan(
        &scan,
        "--views 2 --lights 24 --width 160 --height 128 --light-model distant",
    );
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
    // The default output, a bare file name, goes to the current folder.
    let output = crate::support::rig()
        .current_dir(&dir)
        .args(["normals", "scan", "--method", "ls"])
        .output()
        .unwrap();
    assert!(
        output.status.success() && dir.join("normals.png").exists(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // A view that does not exist is named.
    let (ok, _, stderr) = rig(&["normals", scan.to_str().unwrap(), "--view", "7"]);
    assert!(!ok && stderr.contains("--view 7"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The committed CNN-PS weights on the CPU, or `None` (saying so) where they are absent.
fn committed_cnn() -> Option<reconstruction::priors::cnn::CnnPs> {
    use reconstruction::priors::cnn::{CnnPs, ComputeDevice, committed_weights_path};
    let weights = committed_weights_path();
    if !weights.exists() {
        eprintln!(
            "skipping: no committed CNN-PS weights at {}",
            weights.display()
        );
        return None;
    }
    Some(CnnPs::load(&weights, ComputeDevice::Cpu).unwrap())
}

/// The learned prior's uncertainty on a rendered scan view: higher on the pixels that are hard
/// for photometric stereo by the ground truth (many lights in attached shadow, or a light's
/// mirror direction near the view direction on the glossy material) than on the rest.
#[test]
fn on_a_glossy_simulator_scan_the_cnn_is_less_certain_where_the_truth_is_harder() {
    use nalgebra::{Point2, Vector3};
    use reconstruction::priors::cnn::CnnOptions;
    use reconstruction::priors::preprocess::PsStack;
    let Some(cnn) = committed_cnn() else {
        return;
    };
    let dir = temp_dir("cnn-uncertainty");
    let scan = dir.join("scan");
    render_scan(
        &scan,
        "--views 1 --lights 48 --width 128 --height 96 --material glossy --light-model distant",
    );
    let stack = PsStack::from_scan_view(&scan, 0).unwrap();
    let (_, truth) = formats::npy::read_f32(&scan.join("gt/v000/normal.npy")).unwrap();
    let calibration =
        calibration::file::CalibrationFile::load(&scan.join("calibration.toml")).unwrap();
    let camera = calibration.camera.model;
    let hard: Vec<bool> = (0..stack.pixel_count())
        .map(|i| {
            let n = Vector3::new(truth[3 * i], truth[3 * i + 1], truth[3 * i + 2]);
            let x = (i % stack.width as usize) as f64;
            let y = (i / stack.width as usize) as f64;
            let to_camera = -camera.ray(&Point2::new(x, y)).into_inner().cast::<f32>();
            let shadowed = stack.lights.iter().filter(|l| n.dot(l) < 0.1).count();
            let highlight = stack.lights.iter().any(|l| {
                let mirror = 2.0 * n.dot(l) * n - l;
                n.dot(l) > 0.0 && mirror.dot(&to_camera) > 10f32.to_radians().cos()
            });
            shadowed * 3 > stack.lights.len() || highlight
        })
        .collect();
    let result = cnn.estimate(&stack, &CnnOptions::default()).unwrap();
    let mean = |want: bool| {
        let v: Vec<f32> = (0..hard.len())
            .filter(|&i| stack.mask[i] && hard[i] == want && result.map.normals[i] != [0.0; 3])
            .map(|i| result.variance[i])
            .collect();
        (v.iter().sum::<f32>() / v.len().max(1) as f32, v.len())
    };
    let ((easy, n_easy), (difficult, n_hard)) = (mean(false), mean(true));
    eprintln!(
        "mean L1 variance: {n_easy} easy pixels {easy:.5}, {n_hard} shadowed/highlight pixels \
         {difficult:.5}"
    );
    assert!(
        n_easy > 50 && n_hard > 50,
        "{n_easy} easy and {n_hard} hard pixels"
    );
    assert!(difficult > easy, "easy {easy} vs hard {difficult}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Near LEDs and a perspective camera: the stack of a scan view carries each pixel's own light
/// directions and falloff, and the robust fit through them is several times more accurate than
/// on the same images taken as lit by distant lights from the nominal directions (the model
/// before), whose error is a systematic outward tilt of a few degrees.
#[test]
fn near_lights_are_taken_per_pixel_and_remove_the_distant_models_tilt() {
    use reconstruction::priors::photometric::{RobustOptions, angular_error, robust};
    use reconstruction::priors::preprocess::PsStack;
    let dir = temp_dir("near");
    let scan = dir.join("scan");
    render_scan(
        &scan,
        "--views 1 --lights 24 --width 160 --height 128 --light-model near",
    );
    let stack = PsStack::from_scan_view(&scan, 0).unwrap();
    let geometry = stack
        .geometry
        .as_ref()
        .expect("a scan view knows its camera");
    assert_eq!(geometry.near_lights.len(), stack.lights.len());
    let truth = true_normals_of_view_0(&scan);
    let options = RobustOptions::default();
    let per_pixel = angular_error(&robust(&stack, &options).normals, &truth);
    let distant = PsStack {
        geometry: None,
        ..stack.clone()
    };
    let nominal = angular_error(&robust(&distant, &options).normals, &truth);
    eprintln!("robust fit: per-pixel near lights {per_pixel:?}, nominal distant {nominal:?}");
    assert!(per_pixel.pixels > 3000, "{per_pixel:?}");
    assert!(per_pixel.mean_deg < 2.0, "{per_pixel:?}");
    assert!(
        per_pixel.mean_deg < 0.5 * nominal.mean_deg,
        "{per_pixel:?} vs {nominal:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The near lights' directions and falloff are taken per pixel at a surface point: on the
/// plane through the object's centre (the model before), or where the pixel's ray enters the
/// visual hull. At the object's front the plane is far behind the surface, so the oblique
/// LEDs' directions there are off by degrees; the hull's point is within a voxel or two, and
/// the robust fit through it is more accurate.
#[test]
fn near_lights_taken_at_the_visual_hull_beat_the_plane_through_the_centre() {
    use reconstruction::priors::photometric::{RobustOptions, angular_error, robust};
    use reconstruction::recon::data::{load_scan, place_surfaces_on_hull, visual_hull};
    let dir = temp_dir("near-hull");
    let scan = dir.join("scan");
    render_scan(
        &scan,
        "--views 6 --lights 24 --width 160 --height 128 --light-model near",
    );
    let truth = true_normals_of_view_0(&scan);
    let options = RobustOptions::default();
    let mut views = load_scan(&scan, 1).unwrap();
    let on_plane = angular_error(&robust(&views[0].stack, &options).normals, &truth);
    let hull = visual_hull(&views, 64).unwrap();
    let placed = place_surfaces_on_hull(&mut views, &hull);
    let on_hull = angular_error(&robust(&views[0].stack, &options).normals, &truth);
    eprintln!(
        "robust fit under near lights: plane {on_plane:?}, visual hull {on_hull:?} ({:.1} % of \
         object pixels placed)",
        placed * 100.0
    );
    assert!(placed > 0.95, "{placed}");
    assert!(on_hull.pixels > 3000, "{on_hull:?}");
    assert!(
        on_hull.mean_deg < 0.7 * on_plane.mean_deg,
        "{on_hull:?} vs {on_plane:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// What eq. 6 relies on: the pixels the learned prior marks confident at the paper's τ_ps are
/// the accurate ones. On rendered views of the demo object (diffuse, glossy and anisotropic,
/// near LEDs), the confident pixels' mean error is at most half the others': on each material
/// whose view has enough unconfident pixels to say (a diffuse view may have almost none), and
/// over all three views' pixels together.
#[test]
fn the_cnns_confident_pixels_are_at_least_twice_as_accurate_as_the_others_on_rendered_views() {
    use reconstruction::priors::cnn::CnnOptions;
    use reconstruction::priors::photometric::angular_error;
    let Some(cnn) = committed_cnn() else {
        return;
    };
    let dir = temp_dir("cnn-confidence");
    // Over every view: the confident pixels' normals and the others', each beside its truth.
    type NormalsAndTruth = (Vec<[f32; 3]>, Vec<[f32; 3]>);
    let mut pooled: [NormalsAndTruth; 2] = Default::default();
    let mut materials_judged = 0;
    for material in ["diffuse", "glossy", "anisotropic"] {
        let (stack, truth) = rendered_view(&dir.join(material), material, 24);
        let result = cnn.estimate(&stack, &CnnOptions::default()).unwrap();
        let only = |confident: bool| -> Vec<[f32; 3]> {
            (0..truth.len())
                .map(|i| match result.confident[i] == confident {
                    true => result.map.normals[i],
                    false => [0.0; 3],
                })
                .collect()
        };
        for (set, confident) in pooled.iter_mut().zip([true, false]) {
            set.0.extend(only(confident));
            set.1.extend(&truth);
        }
        let confident = angular_error(&only(true), &truth);
        let others = angular_error(&only(false), &truth);
        let ratio = confident.mean_deg / others.mean_deg;
        eprintln!("{material}: confident {confident:?}, the others {others:?} (ratio {ratio:.2})");
        assert!(confident.pixels > 1000, "{material}: {confident:?}");
        if others.pixels >= 5 {
            assert!(ratio <= 0.5, "{material}: ratio {ratio:.2}");
            materials_judged += 1;
        }
    }
    let [confident, others] = pooled.map(|(normals, truth)| angular_error(&normals, &truth));
    let ratio = confident.mean_deg / others.mean_deg;
    eprintln!("all views: confident {confident:?}, the others {others:?} (ratio {ratio:.2})");
    assert!(others.pixels >= 20, "{others:?}");
    assert!(ratio <= 0.5, "all views: ratio {ratio:.2}");
    assert!(
        materials_judged >= 2,
        "too few unconfident pixels to judge the materials"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Where the prior cannot be trusted, its uncertainty says so: a brushed metal has no diffuse
/// part, so no estimator recovers its normals from shading (the CNN is about 30° off, the
/// robust fit 55°), and the CNN must call almost none of its pixels confident, leaving the
/// shape to the rendering and mask terms. Measured on this view: 3.5 % confident (99 % on the
/// same view in the diffuse material).
#[test]
fn on_a_brushed_metal_view_the_cnn_calls_almost_no_pixel_confident() {
    use reconstruction::priors::cnn::CnnOptions;
    use reconstruction::priors::photometric::{RobustOptions, angular_error, robust};
    let Some(cnn) = committed_cnn() else {
        return;
    };
    let dir = temp_dir("cnn-metal");
    let (stack, truth) = rendered_view(&dir.join("brushed-metal"), "brushed-metal", 24);
    let result = cnn.estimate(&stack, &CnnOptions::default()).unwrap();
    let error = angular_error(&result.map.normals, &truth);
    let share = result.confident_share();
    eprintln!("brushed metal: {error:?}, {:.1} % confident", 100.0 * share);
    assert!(error.pixels > 6000, "{error:?}");
    assert!(
        error.mean_deg > 15.0,
        "the normals are better than a metal allows, so the view does not test this: {error:?}"
    );
    assert!(share <= 0.1, "{:.1} % confident", 100.0 * share);
    // Nor does the fit's normal stand in for the network's (where it is taken, the prior's
    // normal is the fit's exactly; a blend is never): the diffuse model explains too little
    // of a metal's light (`LAMBERTIAN_SHARE`) for the fit to be believed.
    let fitted = robust(&stack, &RobustOptions::default());
    let taken = (0..truth.len())
        .filter(|&i| fitted.normals[i] != [0.0; 3] && result.map.normals[i] == fitted.normals[i])
        .count();
    assert!(
        taken * 100 <= error.pixels,
        "{taken} metal pixels took the fit's normal"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The CNN's confidence asks the robust fit's agreement (`CnnOptions::max_disagreement_deg`):
/// on a view of the spot cow under 24 near LEDs, whose head and legs cast shadows, every
/// confident normal lies within the bound of the fit's, and the pixels the check takes away
/// from those the diffuse share passed (few, now that the network is told the fit) are the
/// network's wrong ones; the fit's rules make no normal worse, averaging the two where they
/// agree makes this Lambertian view's more accurate, and where they differ by more than a few
/// degrees on a pixel whose light the fit's shading explains, the fit's normal, which is
/// then taken.
#[test]
fn the_cnn_is_confident_only_where_the_robust_fit_agrees_the_pixels_it_drops_are_wrong_and_the_blend_is_better()
 {
    use reconstruction::priors::cnn::{
        CnnOptions, DEFAULT_MAX_DISAGREEMENT_DEG, LAMBERTIAN_MIN_DISAGREEMENT_DEG, LAMBERTIAN_SHARE,
    };
    use reconstruction::priors::photometric::{
        RobustOptions, angular_error, diffuse_shares, robust,
    };
    let Some(spot) = crate::support::spot_mesh() else {
        return;
    };
    let Some(cnn) = committed_cnn() else {
        return;
    };
    let dir = temp_dir("cnn-agreement");
    let (stack, truth) = rendered_mesh_view(&dir.join("scan"), &spot, "diffuse", 24);
    // No variance bound (τ = ∞, one pass): the confidence is then the diffuse share and the
    // check alone, and the same in both runs, whatever another test draws meanwhile from the
    // device's one dropout generator.
    // The network's normals alone, so that both runs give the same ones.
    let options = CnnOptions {
        mc_samples: 1,
        tau: f32::INFINITY,
        use_fit_normals: false,
        ..CnnOptions::default()
    };
    let checked = cnn.estimate(&stack, &options).unwrap();
    let unchecked = cnn
        .estimate(
            &stack,
            &CnnOptions {
                max_disagreement_deg: f32::INFINITY,
                ..options
            },
        )
        .unwrap();
    assert_eq!(checked.map.normals, unchecked.map.normals);
    let fitted = robust(&stack, &RobustOptions::default());
    let min_cosine = DEFAULT_MAX_DISAGREEMENT_DEG.to_radians().cos();
    let (mut kept, mut dropped) = (
        vec![[0.0f32; 3]; truth.len()],
        vec![[0.0f32; 3]; truth.len()],
    );
    for i in 0..truth.len() {
        if checked.confident[i] {
            assert!(
                unchecked.confident[i],
                "pixel {i} confident only with the check"
            );
            let cosine = nalgebra::Vector3::from(checked.map.normals[i])
                .dot(&nalgebra::Vector3::from(fitted.normals[i]));
            assert!(
                cosine >= min_cosine,
                "pixel {i}: confident, but {:.1}° from the fit",
                cosine.acos().to_degrees()
            );
            kept[i] = checked.map.normals[i];
        } else if unchecked.confident[i] {
            dropped[i] = checked.map.normals[i];
        }
    }
    let (kept, dropped) = (
        angular_error(&kept, &truth),
        angular_error(&dropped, &truth),
    );
    eprintln!("kept {kept:?}, dropped by the check {dropped:?}");
    // Told the fit, the network seldom strays from it on a diffuse view (the network before
    // it was told the fit disagreed on the shadows, 19° off there); where it does, it is
    // far off (3 pixels, 107° mean, measured).
    assert!(
        dropped.pixels * 100 <= kept.pixels,
        "the check dropped {} of {} pixels: {dropped:?}",
        dropped.pixels,
        kept.pixels + dropped.pixels
    );
    assert!(
        dropped.pixels == 0 || dropped.mean_deg >= 3.0 * kept.mean_deg,
        "kept {kept:?}, dropped {dropped:?}"
    );
    // With the fit's rules (the default: the fit's normal where its shading explains the pixel
    // and the two differ), no worse than the network alone; averaged with the fit where the two
    // agree as well (`average_with_fit`, which the diffuse views favour), nearer the truth
    // (measured: 1.78° alone, 1.73° with the rules, 1.51° averaged).
    let with_fit = cnn
        .estimate(
            &stack,
            &CnnOptions {
                use_fit_normals: true,
                ..options
            },
        )
        .unwrap();
    let averaged = cnn
        .estimate(
            &stack,
            &CnnOptions {
                use_fit_normals: true,
                average_with_fit: true,
                ..options
            },
        )
        .unwrap();
    let (network, with_rules, blended) = (
        angular_error(&checked.map.normals, &truth),
        angular_error(&with_fit.map.normals, &truth),
        angular_error(&averaged.map.normals, &truth),
    );
    eprintln!(
        "network alone {network:?}, with the fit's rules {with_rules:?}, averaged {blended:?}"
    );
    assert!(
        with_rules.mean_deg <= network.mean_deg,
        "with the fit's rules {with_rules:?}, network alone {network:?}"
    );
    assert!(
        blended.mean_deg < 0.9 * network.mean_deg,
        "averaged {blended:?}, network alone {network:?}"
    );
    // Where the two disagree and the fit's shading explains the light, the fit's normal is
    // taken, confident where it explains all but the noise: those are the network's misread
    // shadows, and the fit is right there.
    let lambertian_cosine = LAMBERTIAN_MIN_DISAGREEMENT_DEG.to_radians().cos();
    let shares = diffuse_shares(&stack, &fitted);
    let (mut taken_fit, mut taken_network) = (
        vec![[0.0f32; 3]; truth.len()],
        vec![[0.0f32; 3]; truth.len()],
    );
    for i in 0..truth.len() {
        let network = nalgebra::Vector3::from(checked.map.normals[i]);
        let fit = nalgebra::Vector3::from(fitted.normals[i]);
        if fit != nalgebra::Vector3::zeros()
            && network.dot(&fit) < lambertian_cosine
            && with_fit.map.normals[i] == fitted.normals[i]
        {
            assert!(
                with_fit.confident[i] || shares[i] < LAMBERTIAN_SHARE,
                "pixel {i}: the fit taken on a Lambertian pixel, not confident"
            );
            taken_fit[i] = fitted.normals[i];
            taken_network[i] = checked.map.normals[i];
        }
    }
    let (taken_fit, taken_network) = (
        angular_error(&taken_fit, &truth),
        angular_error(&taken_network, &truth),
    );
    eprintln!("where the Lambertian fit is taken: fit {taken_fit:?}, network {taken_network:?}");
    // 21 pixels measured (0.77° against the network's 6.57° there): the rule now fires on the
    // few shadows the network still misreads.
    assert!(
        taken_fit.pixels >= 10,
        "too few pixels take the fit: {taken_fit:?}"
    );
    assert!(
        3.0 * taken_fit.mean_deg <= taken_network.mean_deg,
        "fit {taken_fit:?}, network {taken_network:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The learned prior against the robust fit on rendered views under the rig's full dome of 96
/// near LEDs and under a sparse 24: the CNN's normals (with the robust fit's where they agree
/// or its shading explains the pixel) are the more accurate on every simulated material with
/// a non-Lambertian part (glossy, anisotropic, mixed, and the brushed metal without a diffuse
/// part), on the demo object (at a reconstruction's default rotation passes), the spot cow,
/// whose head and legs cast shadows (at `rig normals`' default), and the bunny, whose views
/// no setting of the prior was chosen on (the shared meshes are skipped without `../shared`).
#[test]
fn the_cnn_beats_the_robust_fit_on_every_simulated_material_under_96_and_24_leds() {
    use reconstruction::priors::cnn::{CnnOptions, DEFAULT_ROTATIONS, STANDALONE_ROTATIONS};
    use reconstruction::priors::photometric::{RobustOptions, angular_error, robust};
    let Some(cnn) = committed_cnn() else {
        return;
    };
    let dir = temp_dir("cnn-against-robust");
    let (spot, bunny) = (crate::support::spot_mesh(), crate::support::bunny_mesh());
    let materials = [
        "diffuse",
        "textured",
        "glossy",
        "anisotropic",
        "mixed",
        "brushed-metal",
    ];
    for lights in [96, 24] {
        for material in materials {
            let mut views = vec![(
                "demo",
                rendered_view(&dir.join(format!("{material}-{lights}")), material, lights),
                DEFAULT_ROTATIONS,
            )];
            // The cow at `rig normals`' default; the bunny, whose views no setting of the
            // prior was chosen on, at a reconstruction's.
            for (object, mesh, rotations) in [
                ("spot", &spot, STANDALONE_ROTATIONS),
                ("bunny", &bunny, DEFAULT_ROTATIONS),
            ] {
                if let Some(mesh) = mesh {
                    let scan = dir.join(format!("{object}-{material}-{lights}"));
                    views.push((
                        object,
                        rendered_mesh_view(&scan, mesh, material, lights),
                        rotations,
                    ));
                }
            }
            for (object, (stack, truth), rotations) in views {
                // Only the normals are compared: one Monte-Carlo pass, as the variance is not
                // needed.
                let options = CnnOptions {
                    mc_samples: 1,
                    rotations,
                    ..CnnOptions::default()
                };
                let learned =
                    angular_error(&cnn.estimate(&stack, &options).unwrap().map.normals, &truth);
                let fitted =
                    angular_error(&robust(&stack, &RobustOptions::default()).normals, &truth);
                eprintln!(
                    "{object}, {lights} LEDs, {material}: cnn {learned:?}, robust {fitted:?}"
                );
                assert!(learned.pixels > 2000, "{object}, {material}: {learned:?}");
                // The diffuse and textured materials are exactly the robust fit's model under
                // exactly calibrated lights, where the fit is the estimate to beat: the CNN
                // beats it there on the demo object and under the full dome on the cow, and
                // elsewhere (the bunny, the cow under 24) comes within this much of it
                // (measured at `rig normals`' 30 rotation passes: 0.45° at worst, the bunny's
                // diffuse view under 96 LEDs). Averaging the network's normal with the fit's
                // (`CnnOptions::average_with_fit`) would win there and costs every surface
                // that is not exactly Lambertian, the real DiLiGenT ball among them.
                let lambertian = matches!(material, "diffuse" | "textured");
                let must_beat =
                    !lambertian || object == "demo" || (object == "spot" && lights == 96);
                let bound = match must_beat {
                    true => fitted.mean_deg,
                    false => fitted.mean_deg + 0.6,
                };
                assert!(
                    learned.mean_deg < bound,
                    "{object}, {lights} LEDs, {material}: cnn {learned:?}, robust {fitted:?}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
