//! The renderer against geometry and radiometry worked out by hand: a Lambertian sphere under a
//! distant light, a sphere's shadow on a plane, ground truth against the analytic surface, the
//! inverse-square law of a near light, determinism, and the DiLiGenT-MV export read back.

use calibration::CameraModel;
use formats::diligent::{DiligentDataset, DiligentView, write_object, write_view};
use formats::mesh::TriangleMesh;
use formats::mesh::icosphere;
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use sim::lights::{Led, LightModel, LightRig};
use sim::material::{Albedo, Material};
use sim::render::{Scene, ShadeOptions, shade, trace_view};
use sim::scene::{RigGeometry, look_at};
use sim::sensor::SensorModel;

const ALBEDO: f64 = 0.6;

fn lambertian() -> Material {
    Material::Lambertian {
        albedo: Albedo::Constant(ALBEDO),
    }
}

fn sphere(radius: f64, centre: Vector3<f64>) -> TriangleMesh {
    icosphere(6).transformed(radius, &nalgebra::Rotation3::identity(), &centre)
}

fn merge(a: TriangleMesh, b: TriangleMesh) -> TriangleMesh {
    let offset = a.positions.len() as u32;
    let mut mesh = a;
    mesh.positions.extend(b.positions);
    mesh.triangles
        .extend(b.triangles.into_iter().map(|t| t.map(|i| i + offset)));
    mesh
}

/// A horizontal square of side `size` at height `y`, facing up.
fn floor(size: f64, y: f64) -> TriangleMesh {
    let h = size / 2.0;
    TriangleMesh {
        positions: vec![
            Point3::new(-h, y, -h),
            Point3::new(h, y, -h),
            Point3::new(h, y, h),
            Point3::new(-h, y, h),
        ],
        triangles: vec![[0, 2, 1], [0, 3, 2]],
    }
}

/// A camera 400 mm from the origin, looking at it from 20° above the table.
fn rig(width: u32, height: u32) -> RigGeometry {
    RigGeometry::framing(width, height, 40.0, 400.0, 20.0, 0.9)
}

/// One distant light from `direction_camera` (toward the light), intensity 1.
fn one_distant_light(rig: &RigGeometry, direction_camera: Vector3<f64>) -> LightRig {
    let centre = rig.object_centre_in_camera();
    let d = direction_camera.normalize();
    LightRig {
        leds: vec![Led {
            position: centre + d * 1000.0,
            axis: -d,
            intensity: 1.0,
        }],
        model: LightModel::Distant,
        object_centre: centre,
    }
}

#[test]
fn a_lambertian_sphere_under_a_distant_light_follows_albedo_times_cosine_within_the_noise() {
    let rig = rig(160, 120);
    let scene = Scene::new(sphere(30.0, Vector3::zeros()), lambertian());
    let lights = one_distant_light(&rig, Vector3::new(0.4, -0.5, -0.77));
    let view = trace_view(&scene, &rig, 0.3);
    let sensor = SensorModel::default();
    let frame = sensor.expose(
        &shade(&scene, &lights, &view, 0, ShadeOptions::default()),
        11,
    );
    let l = lights.direction(0);
    let (mut count, mut sum_z, mut sum_abs_z, mut outliers) = (0usize, 0.0, 0.0, 0usize);
    for (pixel, sample) in view.samples.iter().enumerate() {
        let Some(sample) = sample else { continue };
        // The analytic normal of the true sphere at the hit point, in the camera frame.
        let normal = view.camera_from_world * sample.point_world.coords.normalize();
        let expected_radiance = ALBEDO * normal.dot(&l).max(0.0);
        let z = (frame[pixel] as f64 - sensor.expected_value(expected_radiance))
            / sensor.noise_sigma(expected_radiance);
        count += 1;
        sum_z += z;
        sum_abs_z += z.abs();
        outliers += usize::from(z.abs() > 4.5);
    }
    assert!(count > 3000, "the sphere covers {count} pixels");
    let (mean_z, mean_abs_z) = (sum_z / count as f64, sum_abs_z / count as f64);
    // Residuals are the noise model's: unbiased, E|z| = 0.80 for a Gaussian.
    assert!(mean_z.abs() < 0.08, "bias of {mean_z} σ");
    assert!((mean_abs_z - 0.798).abs() < 0.06, "mean |z| {mean_abs_z}");
    assert!(outliers <= count / 1000, "{outliers} pixels beyond 4.5 σ");
}

#[test]
fn a_sphere_casts_its_shadow_where_ray_geometry_says() {
    let rig = rig(200, 150);
    let (centre, radius) = (Vector3::new(0.0, 5.0, 0.0), 14.0);
    let mesh = merge(floor(160.0, -20.0), sphere(radius, centre));
    let scene = Scene::new(mesh, lambertian());
    // Light from high up and to the side, so the shadow falls on the visible floor.
    let light_world = Vector3::new(0.5, 1.0, 0.3).normalize();
    let view = trace_view(&scene, &rig, 0.0);
    let lights = one_distant_light(&rig, view.camera_from_world * light_world);
    let radiance = shade(&scene, &lights, &view, 0, ShadeOptions::default());
    let (mut floor_pixels, mut agree, mut shadowed) = (0usize, 0usize, 0usize);
    for (pixel, sample) in view.samples.iter().enumerate() {
        let Some(sample) = sample else { continue };
        let p = sample.point_world;
        if (p.y + 20.0).abs() > 1e-6 {
            continue; // on the sphere
        }
        floor_pixels += 1;
        // Analytic: does the ray from p toward the light meet the sphere?
        let oc = p.coords - centre;
        let b = oc.dot(&light_world);
        let c = oc.norm_squared() - radius * radius;
        let in_shadow = b * b - c > 0.0 && -b > 0.0;
        shadowed += usize::from(in_shadow);
        let rendered_dark = radiance[pixel] == 0.0;
        agree += usize::from(in_shadow == rendered_dark);
    }
    assert!(shadowed > 200, "the shadow covers {shadowed} floor pixels");
    // Only pixels on the tessellated sphere's shadow edge may disagree.
    assert!(
        agree as f64 / floor_pixels as f64 > 0.995,
        "{agree} of {floor_pixels} floor pixels agree"
    );
}

#[test]
fn ground_truth_normals_and_depth_lie_on_the_mesh() {
    let rig = rig(160, 120);
    let radius = 30.0;
    let scene = Scene::new(sphere(radius, Vector3::zeros()), lambertian());
    let view = trace_view(&scene, &rig, 1.0);
    let gt = view.ground_truth();
    let world_from_camera = view.camera_from_world.inverse();
    let mut checked = 0;
    for row in 0..gt.height {
        for col in 0..gt.width {
            let i = (row * gt.width + col) as usize;
            if !gt.mask[i] {
                assert_eq!(gt.depth_mm[i], 0.0);
                continue;
            }
            // Back-project the pixel to its depth: the point must be on the sphere.
            let ray = rig.camera.ray(&Point2::new(col as f64, row as f64));
            let point_camera = Point3::from(ray.into_inner() * (gt.depth_mm[i] as f64 / ray.z));
            let point_world = world_from_camera * point_camera;
            // Tessellation of a level-6 icosphere: chords sag at most ~0.015 % of the radius.
            assert!(
                (point_world.coords.norm() - radius).abs() < 0.02,
                "pixel {col},{row}: |p| = {}",
                point_world.coords.norm()
            );
            let n = Vector3::from(gt.normals[i].map(f64::from));
            let analytic = view.camera_from_world * point_world.coords.normalize();
            assert!(
                n.dot(&analytic) > 0.1f64.to_radians().cos(),
                "normal off by more than 0.1° at {col},{row}"
            );
            checked += 1;
        }
    }
    assert!(checked > 3000);
}

#[test]
fn near_light_irradiance_falls_off_with_the_square_of_distance() {
    // A large plane facing the camera 300 mm away; one LED at the camera centre with a flat
    // emission profile. Radiance = ρ · I · (r0/r)² · cos θ, with cos θ = z0/r.
    let camera = CameraModel::pinhole(120, 90, 60f64.to_radians());
    let camera_from_lab = look_at(
        &Point3::new(0.0, 0.0, -300.0),
        &Point3::origin(),
        &Vector3::y(),
    );
    let rig = RigGeometry {
        camera,
        camera_from_lab,
    };
    let plane = TriangleMesh {
        positions: vec![
            Point3::new(-400.0, -400.0, 0.0),
            Point3::new(400.0, -400.0, 0.0),
            Point3::new(400.0, 400.0, 0.0),
            Point3::new(-400.0, 400.0, 0.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let scene = Scene::new(plane, lambertian());
    let centre = rig.object_centre_in_camera();
    let lights = LightRig {
        leds: vec![Led {
            position: Point3::origin(),
            axis: Vector3::z(),
            intensity: 1.0,
        }],
        model: LightModel::Near {
            profile_exponent: 0.0,
        },
        object_centre: centre,
    };
    let view = trace_view(&scene, &rig, 0.0);
    let radiance = shade(&scene, &lights, &view, 0, ShadeOptions::default());
    let z0: f64 = 300.0;
    let mut checked = 0;
    for (pixel, sample) in view.samples.iter().enumerate() {
        let Some(sample) = sample else { continue };
        let r = sample.point_camera.coords.norm();
        let expected = ALBEDO * (z0 / r).powi(2) * (z0 / r);
        assert!(
            (radiance[pixel] as f64 - expected).abs() < 1e-5,
            "r = {r}: {} vs {expected}",
            radiance[pixel]
        );
        checked += 1;
    }
    assert_eq!(checked, 120 * 90, "the plane fills the view");
}

#[test]
fn renders_repeat_exactly_for_a_seed() {
    let rig = rig(64, 48);
    let scene = Scene::new(
        sim::demo::demo_object(40.0),
        Material::preset("mixed").unwrap(),
    );
    let lights = LightRig::dome(8, 400.0, 400.0, 40.0).with_model(LightModel::Near {
        profile_exponent: 1.0,
    });
    let options = ShadeOptions {
        shadows: true,
        interreflection_samples: 4,
    };
    let render = |seed| {
        let view = trace_view(&scene, &rig, 0.7);
        SensorModel {
            seed,
            ..SensorModel::default()
        }
        .expose(&shade(&scene, &lights, &view, 3, options), 5)
    };
    assert_eq!(render(42), render(42));
    assert_ne!(render(42), render(43));
}

#[test]
fn a_diligent_mv_export_reads_back_identically() {
    let root = std::env::temp_dir().join(format!("diligent-readback-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let rig = rig(48, 40);
    let scene = Scene::new(sphere(30.0, Vector3::zeros()), lambertian());
    let lights = LightRig::dome(6, 400.0, 400.0, 40.0);
    let sensor = SensorModel::default();
    let mut written = Vec::new();
    let mut poses = Vec::new();
    for view_index in 0..2 {
        let view = trace_view(&scene, &rig, view_index as f64 * 0.9);
        let gt = view.ground_truth();
        let images = (0..6)
            .map(|led| {
                sensor.expose(
                    &shade(&scene, &lights, &view, led, ShadeOptions::default()),
                    led as u64,
                )
            })
            .collect();
        let pose: Isometry3<f64> = view.camera_from_world;
        let data = DiligentView {
            width: 48,
            height: 40,
            images,
            light_directions: (0..6).map(|i| lights.direction(i).into_inner()).collect(),
            light_intensities: lights.leds.iter().map(|l| [l.intensity; 3]).collect(),
            mask: gt.mask,
            normals: Some(gt.normals),
            rotation: *pose.rotation.to_rotation_matrix().matrix(),
            translation: pose.translation.vector,
        };
        write_view(&root, view_index, &data).unwrap();
        poses.push((data.rotation, data.translation));
        written.push(data);
    }
    write_object(
        &root,
        &rig.camera.intrinsics.matrix(),
        &poses,
        Some(scene.mesh()),
    )
    .unwrap();

    let dataset = DiligentDataset::open(&root).unwrap();
    assert_eq!(dataset.views(), 2);
    assert_eq!(dataset.intrinsics, rig.camera.intrinsics.matrix());
    for (i, original) in written.iter().enumerate() {
        let back = dataset.view(i).unwrap();
        assert_eq!(back.images, original.images, "view {i} images");
        assert_eq!(back.mask, original.mask);
        assert_eq!(
            back.normals, original.normals,
            "normals go through f64 exactly"
        );
        assert_eq!(
            (back.rotation, back.translation),
            (original.rotation, original.translation)
        );
        for (a, b) in back.light_directions.iter().zip(&original.light_directions) {
            assert!(
                (a - b).norm() < 1e-11,
                "light directions survive the text file"
            );
        }
        assert_eq!(back.light_intensities.len(), 6);
    }
    let mesh = TriangleMesh::load(&root.join("mesh_Gt.ply")).unwrap();
    assert_eq!(mesh.triangles, scene.mesh().triangles);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn the_shared_real_meshes_render_when_present() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/meshes");
    if !dir.exists() {
        eprintln!("skipping: ../shared/data/meshes not found");
        return;
    }
    for name in ["spot.obj", "stanford-bunny.obj"] {
        let config = sim::synthetic::SyntheticScanConfig {
            object: sim::synthetic::ObjectSource::Mesh(dir.join(name)),
            views: 2,
            lights: 4,
            width: 80,
            height: 64,
            ..Default::default()
        };
        let scan = sim::synthetic::SyntheticScan::new(&config).unwrap();
        let (lo, hi) = scan.mesh().bounds();
        assert!(
            ((hi - lo).norm() / 2.0 - config.object_radius_mm).abs() < 1e-6,
            "{name} normalised to the working volume"
        );
        let gt = scan.trace(1).ground_truth();
        let covered = gt.mask.iter().filter(|&&m| m).count();
        assert!(covered > 300, "{name} covers {covered} pixels");
    }
}
