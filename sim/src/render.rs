//! The renderer: ray-traces the object for one turntable view, then shades that view under any
//! LED, with cast shadows (shadow rays) and optionally one bounce of inter-reflection.
//!
//! Rendering is split in two because a scan lights each view with 72–96 LEDs: [`trace_view`]
//! casts the primary rays once per view (in parallel over rows) and keeps what shading needs;
//! [`shade`] then costs one shadow ray per lit pixel and LED. The traced view also yields the
//! ground truth (mask, normals, depth).
//!
//! Output is radiance in photometric-stereo units (see [`crate::material`]): a Lambertian
//! surface of albedo ρ under a distant light of intensity I renders `I·ρ·max(n·l, 0)`.

use crate::lights::LightRig;
use crate::material::{Material, ShadingFrame};
use crate::scene::RigGeometry;
use formats::bvh::{MeshBvh, Ray};
use formats::mesh::TriangleMesh;
use nalgebra::{Isometry3, Point2, Point3, Unit, Vector3};
use rayon::prelude::*;

/// Offset of secondary-ray origins along the geometric normal, mm: far above f64 round-off at
/// rig scale (≈1e-13 mm), far below any feature that matters (0.01 mm).
const RAY_EPSILON_MM: f64 = 1e-4;

/// An object ready to render: its mesh (world frame, mm) in a BVH, smooth vertex normals, and
/// its material.
pub struct Scene {
    bvh: MeshBvh,
    vertex_normals: Vec<Vector3<f64>>,
    /// The surface's reflectance.
    pub material: Material,
    /// Tangents follow circles around this object-frame axis (brushed around the turntable
    /// axis, like a lathe-turned part), for anisotropic materials.
    pub tangent_axis: Vector3<f64>,
}

impl Scene {
    /// Builds the acceleration structure and normals for `mesh` (world frame, mm).
    pub fn new(mesh: TriangleMesh, material: Material) -> Self {
        let vertex_normals = mesh.vertex_normals();
        Self {
            bvh: MeshBvh::build(mesh),
            vertex_normals,
            material,
            tangent_axis: Vector3::y(),
        }
    }

    /// The mesh being rendered.
    pub fn mesh(&self) -> &TriangleMesh {
        self.bvh.mesh()
    }

    /// The acceleration structure (for ray queries such as evaluation).
    pub fn bvh(&self) -> &MeshBvh {
        &self.bvh
    }
}

/// What a primary ray found on the surface; vectors in both frames, as shading needs camera
/// coordinates (lights are fixed to the camera) and secondary rays need world coordinates.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceSample {
    /// Hit point, world frame (= object frame), mm.
    pub point_world: Point3<f64>,
    /// Geometric (face) normal, world frame, facing the camera.
    pub face_normal_world: Unit<Vector3<f64>>,
    /// Hit point, camera frame, mm.
    pub point_camera: Point3<f64>,
    /// Smooth shading normal, camera frame, facing the camera.
    pub normal_camera: Unit<Vector3<f64>>,
    /// Anisotropy tangent, camera frame.
    pub tangent_camera: Unit<Vector3<f64>>,
}

/// One turntable view, traced.
pub struct ViewTrace {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The turntable angle of this view, radians.
    pub angle_rad: f64,
    /// `x_cam = camera_from_world · x_world` for this view.
    pub camera_from_world: Isometry3<f64>,
    /// Per pixel (row-major): the surface seen there, if any.
    pub samples: Vec<Option<SurfaceSample>>,
}

/// Per-pixel ground truth of one view.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Whether the pixel sees the object.
    pub mask: Vec<bool>,
    /// Unit surface normal in the camera frame (OpenCV axes); zero outside the mask.
    pub normals: Vec<[f32; 3]>,
    /// Depth (camera-frame z), mm; zero outside the mask.
    pub depth_mm: Vec<f32>,
}

/// Shading switches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShadeOptions {
    /// Trace shadow rays (cast shadows).
    pub shadows: bool,
    /// Add one bounce of inter-reflection with this many hemisphere samples per pixel (0: off).
    pub interreflection_samples: u32,
}

impl Default for ShadeOptions {
    fn default() -> Self {
        Self {
            shadows: true,
            interreflection_samples: 0,
        }
    }
}

/// Casts one primary ray through every pixel centre of the view at `angle_rad`.
pub fn trace_view(scene: &Scene, rig: &RigGeometry, angle_rad: f64) -> ViewTrace {
    let (width, height) = (rig.camera.width, rig.camera.height);
    let camera_from_world = rig.camera_from_world(angle_rad);
    let world_from_camera = camera_from_world.inverse();
    let eye_world = world_from_camera * Point3::origin();
    let mut samples = vec![None; (width * height) as usize];
    samples
        .par_chunks_mut(width as usize)
        .enumerate()
        .for_each(|(row, pixels)| {
            for (column, sample) in pixels.iter_mut().enumerate() {
                let ray_camera = rig.camera.ray(&Point2::new(column as f64, row as f64));
                let ray = Ray {
                    origin: eye_world,
                    direction: world_from_camera * ray_camera.into_inner(),
                };
                *sample = scene
                    .bvh
                    .intersect(&ray, 0.0, f64::INFINITY)
                    .map(|hit| surface_sample(scene, &camera_from_world, &ray, hit));
            }
        });
    ViewTrace {
        width,
        height,
        angle_rad,
        camera_from_world,
        samples,
    }
}

fn surface_sample(
    scene: &Scene,
    camera_from_world: &Isometry3<f64>,
    ray: &Ray,
    hit: formats::bvh::Hit,
) -> SurfaceSample {
    let mesh = scene.bvh.mesh();
    let [a, b, c] = mesh.triangles[hit.triangle as usize].map(|i| i as usize);
    let point_world = ray.origin + ray.direction * hit.t;
    let mut face = mesh.face_normal(hit.triangle as usize);
    let w = 1.0 - hit.u - hit.v;
    let mut smooth = scene.vertex_normals[a] * w
        + scene.vertex_normals[b] * hit.u
        + scene.vertex_normals[c] * hit.v;
    // Both normals face the viewer: an open mesh seen from behind shades like its front.
    if face.dot(&ray.direction) > 0.0 {
        face = -face;
    }
    if smooth.dot(&face) < 0.0 {
        smooth = -smooth;
    }
    let smooth = if smooth.norm_squared() > 0.0 {
        smooth.normalize()
    } else {
        face
    };
    let tangent_world = tangent_around(&scene.tangent_axis, &smooth);
    SurfaceSample {
        point_world,
        face_normal_world: Unit::new_normalize(face),
        point_camera: camera_from_world * point_world,
        normal_camera: Unit::new_normalize(camera_from_world * smooth),
        tangent_camera: Unit::new_normalize(camera_from_world * tangent_world),
    }
}

/// A unit tangent circling `axis`, orthogonal to `normal`.
fn tangent_around(axis: &Vector3<f64>, normal: &Vector3<f64>) -> Vector3<f64> {
    let t = axis.cross(normal);
    if t.norm_squared() > 1e-12 {
        return t.normalize();
    }
    // At the poles any tangent will do.
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::z()
    };
    helper.cross(normal).normalize()
}

impl ViewTrace {
    /// Mask, normals and depth of this view.
    pub fn ground_truth(&self) -> GroundTruth {
        let mask = self.samples.iter().map(Option::is_some).collect();
        let normals = self
            .samples
            .iter()
            .map(|s| {
                s.map_or([0.0; 3], |s| {
                    s.normal_camera.into_inner().map(|v| v as f32).into()
                })
            })
            .collect();
        let depth_mm = self
            .samples
            .iter()
            .map(|s| s.map_or(0.0, |s| s.point_camera.z as f32))
            .collect();
        GroundTruth {
            width: self.width,
            height: self.height,
            mask,
            normals,
            depth_mm,
        }
    }
}

/// Radiance of every pixel of `view` lit by LED `led` alone (intensity as calibrated).
pub fn shade(
    scene: &Scene,
    lights: &LightRig,
    view: &ViewTrace,
    led: usize,
    options: ShadeOptions,
) -> Vec<f32> {
    let world_from_camera = view.camera_from_world.inverse();
    let mut radiance = vec![0.0f32; view.samples.len()];
    radiance
        .par_chunks_mut(view.width as usize)
        .enumerate()
        .for_each(|(row, out)| {
            let start = row * view.width as usize;
            for (column, value) in out.iter_mut().enumerate() {
                let pixel = start + column;
                if let Some(sample) = &view.samples[pixel] {
                    let mut total = direct(
                        scene,
                        lights,
                        &world_from_camera,
                        sample,
                        led,
                        options.shadows,
                    );
                    if options.interreflection_samples > 0 {
                        total += bounce(
                            scene,
                            lights,
                            view,
                            &world_from_camera,
                            sample,
                            led,
                            options,
                            pixel as u64,
                        );
                    }
                    *value = total as f32;
                }
            }
        });
    radiance
}

/// Direct light from one LED at one surface sample, toward the camera.
fn direct(
    scene: &Scene,
    lights: &LightRig,
    world_from_camera: &Isometry3<f64>,
    sample: &SurfaceSample,
    led: usize,
    shadows: bool,
) -> f64 {
    let incident = lights.incident(led, &sample.point_camera);
    let to_light = incident.direction.into_inner();
    let normal = sample.normal_camera.as_ref();
    let n_l = normal.dot(&to_light);
    if n_l <= 0.0 || incident.irradiance <= 0.0 {
        return 0.0;
    }
    let to_viewer = (-sample.point_camera.coords).normalize();
    let frame = ShadingFrame {
        object_point: sample.point_world,
        normal: sample.normal_camera,
        tangent: sample.tangent_camera,
    };
    let reflectance = scene.material.reflectance(&frame, &to_light, &to_viewer);
    if reflectance <= 0.0 {
        return 0.0;
    }
    if shadows
        && occluded(
            scene,
            world_from_camera,
            sample,
            &to_light,
            incident.distance,
        )
    {
        return 0.0;
    }
    incident.irradiance * reflectance * n_l
}

fn occluded(
    scene: &Scene,
    world_from_camera: &Isometry3<f64>,
    sample: &SurfaceSample,
    to_light_camera: &Vector3<f64>,
    distance: f64,
) -> bool {
    let direction = world_from_camera * to_light_camera;
    let mut offset = sample.face_normal_world.into_inner() * RAY_EPSILON_MM;
    if offset.dot(&direction) < 0.0 {
        offset = -offset;
    }
    let ray = Ray {
        origin: sample.point_world + offset,
        direction,
    };
    scene.bvh.occluded(&ray, 0.0, distance)
}

/// One diffuse bounce: light from the LED reflected once by other parts of the object.
#[allow(clippy::too_many_arguments)]
fn bounce(
    scene: &Scene,
    lights: &LightRig,
    view: &ViewTrace,
    world_from_camera: &Isometry3<f64>,
    sample: &SurfaceSample,
    led: usize,
    options: ShadeOptions,
    pixel: u64,
) -> f64 {
    let normal_world = world_from_camera * sample.normal_camera.into_inner();
    let to_viewer = (-sample.point_camera.coords).normalize();
    let frame = ShadingFrame {
        object_point: sample.point_world,
        normal: sample.normal_camera,
        tangent: sample.tangent_camera,
    };
    let n = options.interreflection_samples;
    let mut sum = 0.0;
    for k in 0..n {
        let (u1, u2) = stratified(pixel, k, n);
        let direction_world = cosine_hemisphere(&normal_world, u1, u2);
        let origin = sample.point_world + sample.face_normal_world.into_inner() * RAY_EPSILON_MM;
        let ray = Ray {
            origin,
            direction: direction_world,
        };
        let Some(hit) = scene.bvh.intersect(&ray, 0.0, f64::INFINITY) else {
            continue;
        };
        let other = surface_sample(scene, &view.camera_from_world, &ray, hit);
        // The surface seen from here, lit by the LED, treated as diffuse for the bounce.
        let incident = lights.incident(led, &other.point_camera);
        let n_l = other.normal_camera.dot(&incident.direction);
        if n_l <= 0.0
            || occluded(
                scene,
                world_from_camera,
                &other,
                &incident.direction,
                incident.distance,
            )
        {
            continue;
        }
        let outgoing = incident.irradiance * scene.material.albedo(&other.point_world) * n_l;
        let direction_camera = view.camera_from_world * direction_world;
        // Cosine-weighted sampling cancels the cosine and π of the estimator.
        sum += scene
            .material
            .reflectance(&frame, &direction_camera, &to_viewer)
            * outgoing;
    }
    sum / n as f64
}

/// A low-discrepancy point in the unit square, different for every pixel.
fn stratified(pixel: u64, k: u32, n: u32) -> (f64, f64) {
    let golden = 0.618_033_988_749_894_9;
    let jitter = ((pixel.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 11) as f64) / (1u64 << 53) as f64;
    let u1 = (k as f64 + 0.5) / n as f64;
    let u2 = (jitter + k as f64 * golden).fract();
    (u1, u2)
}

fn cosine_hemisphere(normal: &Vector3<f64>, u1: f64, u2: f64) -> Vector3<f64> {
    let r = u1.sqrt();
    let phi = std::f64::consts::TAU * u2;
    let tangent = tangent_around(&Vector3::y(), normal);
    let bitangent = normal.cross(&tangent);
    (tangent * (r * phi.cos()) + bitangent * (r * phi.sin()) + normal * (1.0 - u1).max(0.0).sqrt())
        .normalize()
}
