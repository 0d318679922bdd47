//! Synthetic training data for the CNN-PS prior (`rig train-ps`): pixels drawn from random
//! normals, light sets (DiLiGenT-like caps and grids, the rig's dome) and the simulator's
//! analytic BRDFs ([`Material`], so rendering and training share one reflectance code), with
//! cast shadows, inter-reflection, sensor noise and saturation, turned into observation maps.
//!
//! It lives in the application, not in the reconstruction crate, because it needs the
//! simulator; the reconstruction trains from any [`TrainingSource`].

use nalgebra::{Point3, Unit, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use reconstruction::priors::cnn::{TrainingBatch, TrainingSource};
use sim::lights::LightRig;
use sim::material::{Albedo, Material, ShadingFrame, Specular};

/// One synthetic training pixel.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Unit directions toward the lights, camera frame.
    pub lights: Vec<Vector3<f32>>,
    /// Observations (light-intensity normalised; NaN where saturated).
    pub values: Vec<f32>,
    /// The true unit normal, camera frame.
    pub normal: Vector3<f32>,
    /// Whether some lights were cast-shadowed or the BRDF has a specular lobe: the hard cases.
    pub hard: bool,
}

/// What kind of surface a [`Synthesizer`] draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SurfaceKind {
    /// Any of the mixture below, with shadows, inter-reflection, noise and saturation.
    Any,
    /// Lambertian, no cast shadow, no inter-reflection, little noise: the easy case.
    PlainLambertian,
}

/// Seeded source of synthetic observation pixels (see the module documentation).
#[derive(Debug)]
pub struct Synthesizer {
    rng: StdRng,
    dome_sizes: Vec<usize>,
}

impl Synthesizer {
    /// A generator whose output depends only on `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: StdRng::seed_from_u64(seed),
            // The rig's dome at its full 72–96 LEDs and at the subsets scans light (16–48).
            dome_sizes: vec![16, 24, 32, 48, 72, 96],
        }
    }

    /// A light set: DiLiGenT-like (72–96 lights within 35–60° of the view axis, random on a
    /// spherical cap or on a planar grid) or the rig's dome, turned by a random angle about the
    /// view axis (the rotation augmentation).
    pub fn light_set(&mut self) -> Vec<Vector3<f64>> {
        let rng = &mut self.rng;
        let max_polar = rng.random_range(35.0f64..60.0).to_radians();
        let lights: Vec<Vector3<f64>> = match rng.random_range(0..3) {
            0 => {
                let count = rng.random_range(72..=96);
                (0..count)
                    .map(|_| {
                        let cos = rng.random_range(max_polar.cos()..1.0);
                        let sin = (1.0 - cos * cos).sqrt();
                        let phi = rng.random_range(0.0..std::f64::consts::TAU);
                        Vector3::new(sin * phi.cos(), sin * phi.sin(), -cos)
                    })
                    .collect()
            }
            1 => {
                // A planar LED board in front of the object, as DiLiGenT's 8×12 array.
                let rows = rng.random_range(6..=10);
                let cols = rng.random_range(8..=12);
                let half_extent = max_polar.tan() / 2f64.sqrt();
                let jitter = 0.15 * 2.0 * half_extent / rows.max(cols) as f64;
                let mut set = Vec::with_capacity(rows * cols);
                for r in 0..rows {
                    for c in 0..cols {
                        let x = -half_extent + 2.0 * half_extent * c as f64 / (cols - 1) as f64;
                        let y = -half_extent + 2.0 * half_extent * r as f64 / (rows - 1) as f64;
                        let (jx, jy) = (
                            rng.random_range(-jitter..=jitter),
                            rng.random_range(-jitter..=jitter),
                        );
                        set.push(Vector3::new(x + jx, y + jy, -1.0).normalize());
                    }
                }
                set
            }
            _ => {
                let count = self.dome_sizes[rng.random_range(0..self.dome_sizes.len())];
                let rig = LightRig::dome(count, 500.0, 450.0, max_polar.to_degrees());
                (0..count)
                    .map(|led| rig.direction(led).into_inner())
                    .collect()
            }
        };
        let angle = self.rng.random_range(0.0..std::f64::consts::TAU);
        let (s, c) = angle.sin_cos();
        lights
            .into_iter()
            .map(|l| Vector3::new(c * l.x - s * l.y, s * l.x + c * l.y, l.z))
            .collect()
    }

    /// A normal facing the camera, up to 89° from the view axis (a silhouette's normals are
    /// at 90°): half of them uniform on that cap, which favours oblique normals, and half as
    /// an object's image has them (uniform over the projected disk, as a sphere's pixels),
    /// which favours the front-facing normals whose highlights the lights reach.
    fn normal(&mut self) -> Vector3<f64> {
        let max_polar = 89f64.to_radians();
        let cos = match self.rng.random_bool(0.5) {
            true => self.rng.random_range(max_polar.cos()..1.0),
            false => {
                let sin = max_polar.sin() * self.rng.random_range(0.0f64..1.0).sqrt();
                (1.0 - sin * sin).sqrt()
            }
        };
        let sin = (1.0 - cos * cos).sqrt();
        let phi = self.rng.random_range(0.0..std::f64::consts::TAU);
        Vector3::new(sin * phi.cos(), sin * phi.sin(), -cos)
    }

    fn log_uniform(&mut self, low: f64, high: f64) -> f64 {
        (self.rng.random_range(low.ln()..high.ln())).exp()
    }

    /// A random BRDF: Lambertian, isotropic or anisotropic GGX dielectric, metal-like, or a
    /// mixture of two of these; and whether it has a specular lobe.
    fn material(&mut self, allow_mix: bool) -> Material {
        let choice = self.rng.random_range(0..if allow_mix { 100 } else { 85 });
        let albedo = Albedo::Constant(self.rng.random_range(0.1..1.0));
        match choice {
            0..25 => Material::Lambertian { albedo },
            25..55 => {
                let alpha = self.log_uniform(0.03, 0.5);
                Material::Microfacet {
                    albedo: Albedo::Constant(self.rng.random_range(0.05..0.9)),
                    specular: Specular {
                        alpha_t: alpha,
                        alpha_b: alpha,
                        ior: self.rng.random_range(1.3..2.0),
                        weight: self.rng.random_range(0.3..2.0),
                    },
                }
            }
            55..70 => Material::Microfacet {
                albedo: Albedo::Constant(self.rng.random_range(0.05..0.8)),
                specular: Specular {
                    alpha_t: self.log_uniform(0.03, 0.5),
                    alpha_b: self.log_uniform(0.03, 0.5),
                    ior: self.rng.random_range(1.3..2.2),
                    weight: self.rng.random_range(0.3..2.0),
                },
            },
            70..85 => {
                // A metal: little diffuse light, a strong Fresnel reflectance (f0 0.25–0.8).
                let alpha = self.log_uniform(0.05, 0.5);
                Material::Microfacet {
                    albedo: Albedo::Constant(self.rng.random_range(0.0..0.15)),
                    specular: Specular {
                        alpha_t: alpha,
                        alpha_b: alpha * self.rng.random_range(0.5..2.0),
                        ior: self.rng.random_range(3.0..15.0),
                        weight: self.rng.random_range(0.5..1.5),
                    },
                }
            }
            _ => Material::Mix {
                a: Box::new(self.material(false)),
                b: Box::new(self.material(false)),
                weight: Albedo::Constant(self.rng.random_range(0.0..1.0)),
            },
        }
    }

    fn gaussian(&mut self) -> f64 {
        // Box–Muller.
        let u: f64 = self.rng.random_range(f64::EPSILON..1.0);
        let v: f64 = self.rng.random_range(0.0..std::f64::consts::TAU);
        (-2.0 * u.ln()).sqrt() * v.cos()
    }

    /// One pixel under `lights`.
    pub fn sample(&mut self, lights: &[Vector3<f64>], kind: SurfaceKind) -> Sample {
        loop {
            if let Some(sample) = self.try_sample(lights, kind) {
                return sample;
            }
        }
    }

    fn try_sample(&mut self, lights: &[Vector3<f64>], kind: SurfaceKind) -> Option<Sample> {
        let normal = self.normal();
        let any = kind == SurfaceKind::Any;
        let material = match any {
            true => self.material(true),
            false => Material::Lambertian {
                albedo: Albedo::Constant(self.rng.random_range(0.2..1.0)),
            },
        };
        let has_lobe = !matches!(material, Material::Lambertian { .. });
        let helper = if normal.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let tangent = normal.cross(&helper).normalize();
        let phi = self.rng.random_range(0.0..std::f64::consts::TAU);
        let tangent = (tangent * phi.cos() + normal.cross(&tangent) * phi.sin()).normalize();
        let frame = ShadingFrame {
            object_point: Point3::origin(),
            normal: Unit::new_normalize(normal),
            tangent: Unit::new_normalize(tangent),
        };
        let to_viewer = Vector3::new(0.0, 0.0, -1.0);
        // Cast shadows: cones of directions blocked by other parts of the object. Small ones
        // about a light (a thin occluder: an ear, a leg) and wide ones about a direction near
        // the surface's horizon (a wall of the object beside the point: the body over the
        // belly, a head over the neck, the other leg), which block the low lights of one side.
        let mut occluders: Vec<(Vector3<f64>, f64)> = Vec::new();
        if any && self.rng.random_bool(0.4) {
            for _ in 0..self.rng.random_range(1..=3) {
                let centre = lights[self.rng.random_range(0..lights.len())];
                let half_angle = self.rng.random_range(5f64..30.0).to_radians();
                occluders.push((centre, half_angle.cos()));
            }
        }
        if any && self.rng.random_bool(0.3) {
            let azimuth = self.rng.random_range(0.0..std::f64::consts::TAU);
            let bitangent = normal.cross(&tangent);
            let along_horizon = tangent * azimuth.cos() + bitangent * azimuth.sin();
            let elevation = self.rng.random_range(0f64..45.0).to_radians();
            let centre = (along_horizon * elevation.cos() + normal * elevation.sin()).normalize();
            let half_angle = self.rng.random_range(20f64..60.0).to_radians();
            occluders.push((centre, half_angle.cos()));
        }
        let calibration_error = if any {
            self.rng.random_range(0.0..0.03)
        } else {
            0.005
        };
        let ambient = match any && self.rng.random_bool(0.5) {
            true => material.albedo(&Point3::origin()) * self.rng.random_range(0.0..0.05),
            false => 0.0,
        };
        let mut values = Vec::with_capacity(lights.len());
        let mut shadowed_any = false;
        for l in lights {
            let shading = normal.dot(l);
            let mut value = if shading > 0.0 {
                material.reflectance(&frame, l, &to_viewer) * shading
            } else {
                0.0
            };
            if occluders.iter().any(|(c, cos)| c.dot(l) > *cos) {
                if shading > 0.0 {
                    shadowed_any = true;
                }
                // The shadowed point still sees light bounced off the occluder.
                value *= self.rng.random_range(0.0..0.15);
            }
            value = value * (1.0 + calibration_error * self.gaussian()) + ambient;
            values.push(value.max(0.0));
        }
        let brightest = values.iter().copied().fold(0.0, f64::max);
        if values
            .iter()
            .filter(|&&v| v > 1e-3 * brightest.max(1e-9))
            .count()
            < 3
        {
            return None;
        }
        let noise = match any {
            true => self.log_uniform(1e-3, 0.02),
            false => 1e-3,
        } * brightest;
        let saturation = match any && self.rng.random_bool(0.25) {
            true => self.rng.random_range(0.5..1.0) * brightest,
            false => f64::INFINITY,
        };
        let mut observed = Vec::with_capacity(values.len());
        for v in values {
            let noisy = (v + noise * self.gaussian()).max(0.0);
            observed.push(if noisy >= saturation {
                f32::NAN
            } else {
                noisy as f32
            });
        }
        Some(Sample {
            lights: lights.iter().map(|l| l.cast::<f32>()).collect(),
            values: observed,
            normal: normal.cast::<f32>(),
            hard: shadowed_any || has_lobe,
        })
    }

    /// A batch of `size` pixels, a new light set every 16 pixels.
    pub fn batch(&mut self, size: usize) -> TrainingBatch {
        let mut batch = TrainingBatch::default();
        let mut lights = self.light_set();
        for k in 0..size {
            if k % 16 == 15 {
                lights = self.light_set();
            }
            let sample = self.sample(&lights, SurfaceKind::Any);
            batch.push(&sample.values, &sample.lights, &sample.normal);
        }
        batch
    }
}

impl TrainingSource for Synthesizer {
    fn batch(&mut self, pixels: usize) -> TrainingBatch {
        Synthesizer::batch(self, pixels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;
    use reconstruction::priors::cnn::{
        CnnOptions, CnnPs, CnnPsNet, ComputeDevice, TrainConfig, committed_weights_path, train,
        validation_error,
    };

    /// Held by every test here that seeds the flex device and then draws from it (training,
    /// weight initialisation, MC dropout): the device's generator is one per process, so two
    /// such tests running side by side would reseed each other's draws and the outcomes would
    /// depend on the schedule.
    fn flex_generator() -> std::sync::MutexGuard<'static, ()> {
        static GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
        rig::lock_unpoisoned(&GENERATOR)
    }
    use reconstruction::priors::preprocess::PsStack;

    #[test]
    fn synthetic_pixels_follow_the_lambertian_model_when_plain() {
        let mut synthesizer = Synthesizer::new(3);
        let lights = synthesizer.light_set();
        assert!((16..=120).contains(&lights.len()));
        assert!(
            lights
                .iter()
                .all(|l| l.z < 0.0 && (l.norm() - 1.0).abs() < 1e-9)
        );
        for _ in 0..20 {
            let sample = synthesizer.sample(&lights, SurfaceKind::PlainLambertian);
            assert!(sample.normal.z < 0.0 && !sample.hard);
            // ρ·max(n·l, 0) with 0.5 % calibration error and 0.1 % noise: the ratio of two lit
            // observations follows the ratio of their shadings.
            let lit: Vec<(f32, f32)> = sample
                .values
                .iter()
                .zip(&sample.lights)
                .map(|(&v, l)| (v, sample.normal.dot(l)))
                .filter(|&(_, s)| s > 0.3)
                .collect();
            if lit.len() >= 2 {
                let albedo: Vec<f32> = lit.iter().map(|(v, s)| v / s).collect();
                let spread = albedo.iter().cloned().fold(f32::MIN, f32::max)
                    - albedo.iter().cloned().fold(f32::MAX, f32::min);
                assert!(
                    spread < 0.1 * albedo[0],
                    "albedo spread {spread} of {albedo:?}"
                );
            }
        }
    }

    #[test]
    fn training_normals_reach_the_silhouette_and_favour_the_front_as_an_image_does() {
        let mut synthesizer = Synthesizer::new(9);
        let n = 20_000;
        let polar: Vec<f64> = (0..n)
            .map(|_| {
                let normal = synthesizer.normal();
                assert!(normal.z < 0.0 && (normal.norm() - 1.0).abs() < 1e-9);
                (-normal.z).acos().to_degrees()
            })
            .collect();
        assert!(polar.iter().all(|&p| p <= 89.0 + 1e-9));
        assert!(
            polar.iter().any(|&p| p > 87.0),
            "no normal near the silhouette"
        );
        // Within 30° of the view axis: 13.6 % of a uniform cap to 89°, 25.0 % of an image's
        // disk; half of each gives 19.3 %.
        let front = polar.iter().filter(|&&p| p < 30.0).count() as f64 / n as f64;
        let expected = 0.5 * (1.0 - 30f64.to_radians().cos()) / (1.0 - 89f64.to_radians().cos())
            + 0.5 * (30f64.to_radians().sin() / 89f64.to_radians().sin()).powi(2);
        let bound = 4.0 * (expected * (1.0 - expected) / n as f64).sqrt();
        assert!(
            (front - expected).abs() < bound,
            "{front:.3} of the normals within 30°, expected {expected:.3}"
        );
    }

    #[test]
    fn a_few_training_steps_reduce_the_validation_error() {
        let _generator = flex_generator();
        let config = TrainConfig {
            steps: 40,
            batch: 64,
            seed: 5,
            learning_rate: 2e-3,
            weight_decay: 1e-5,
            init_weights: None,
            loss: Default::default(),
        };
        let mut errors = Vec::new();
        train(
            &config,
            &Device::flex(),
            Synthesizer::new,
            1,
            |progress, _| {
                assert!(progress.loss.is_finite());
                errors.push(progress.validation_deg);
                Ok(())
            },
        )
        .expect("training runs");
        let (first, last) = (errors[0], *errors.last().unwrap());
        eprintln!("validation error after 1 step {first:.1}°, after 40 steps {last:.1}°");
        assert!(last < 0.8 * first, "{first:.1}° → {last:.1}°");
    }

    #[test]
    fn training_from_init_weights_continues_them() {
        let _generator = flex_generator();
        let device = Device::flex();
        device.seed(13);
        let start = CnnPsNet::new(&device);
        let dir = std::env::temp_dir().join(format!("rig-train-init-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("start.bin");
        start.save(&path).expect("saves");
        let batch = Synthesizer::new(3).batch(64);
        let error_of = |net: &CnnPsNet| validation_error(net, &batch, &device);
        // At learning rate 0 the steps change nothing: what comes out is what went in.
        let config = TrainConfig {
            steps: 2,
            batch: 16,
            seed: 5,
            learning_rate: 0.0,
            weight_decay: 0.0,
            init_weights: Some(path.clone()),
            loss: Default::default(),
        };
        let continued = train(&config, &device, Synthesizer::new, 1, |_, _| Ok(())).unwrap();
        assert!(
            (error_of(&continued) - error_of(&start)).abs() < 1e-6,
            "{} against {}",
            error_of(&continued),
            error_of(&start)
        );
        let fresh = train(
            &TrainConfig {
                init_weights: None,
                ..config.clone()
            },
            &device,
            Synthesizer::new,
            1,
            |_, _| Ok(()),
        )
        .unwrap();
        assert!((error_of(&fresh) - error_of(&start)).abs() > 1e-3);
        let missing = TrainConfig {
            init_weights: Some(dir.join("missing.bin")),
            ..config
        };
        let error = train(&missing, &device, Synthesizer::new, 1, |_, _| Ok(())).unwrap_err();
        assert!(format!("{error:#}").contains("missing.bin"), "{error:#}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn saved_weights_load_back_to_identical_outputs() {
        let _generator = flex_generator();
        let device = Device::flex();
        device.seed(11);
        let net = CnnPsNet::new(&device);
        let bytes = net.to_bytes().expect("serialises");
        let other = CnnPsNet::new(&device);
        let loaded = CnnPsNet::from_bytes(bytes, &device, "test buffer").expect("loads");
        let batch = Synthesizer::new(2).batch(32);
        let out = |n: &CnnPsNet| {
            let (maps, fits) = batch.inputs(&device);
            n.forward(maps, fits, false)
                .into_data()
                .as_slice::<f32>()
                .unwrap()
                .to_vec()
        };
        assert_eq!(out(&net), out(&loaded));
        assert_ne!(out(&net), out(&other), "a fresh network must differ");
        let error = CnnPsNet::from_bytes(vec![1, 2, 3], &device, "junk.bin").unwrap_err();
        assert!(error.to_string().contains("junk.bin"), "{error}");
    }

    fn committed() -> Option<CnnPs> {
        let path = committed_weights_path();
        if !path.exists() {
            eprintln!("skipped: no committed weights at {}", path.display());
            return None;
        }
        Some(CnnPs::load(&path, ComputeDevice::Cpu).expect("the committed weights load"))
    }

    /// A sphere (orthographic, radius 20 pixels) under a DiLiGenT-like grid of lights: the left
    /// half Lambertian and unshadowed, the right half glossy, and below the equator lights from
    /// the right blocked (a cast shadow). Returns the stack and, per pixel, whether it is hard.
    fn sphere_stack() -> (PsStack, Vec<bool>) {
        let size = 44u32;
        let mut lights = Vec::new();
        for r in 0..8 {
            for c in 0..12 {
                let (x, y) = (-0.7 + 1.4 * c as f64 / 11.0, -0.5 + 1.0 * r as f64 / 7.0);
                lights.push(Vector3::new(x, y, -1.0).normalize());
            }
        }
        let diffuse = Material::preset("diffuse").unwrap();
        let glossy = Material::preset("glossy").unwrap();
        let mut images = vec![vec![0.0f32; (size * size) as usize]; lights.len()];
        let (mut mask, mut hard) = (vec![false; images[0].len()], vec![false; images[0].len()]);
        for py in 0..size {
            for px in 0..size {
                let (x, y) = ((px as f64 - 21.5) / 20.0, (py as f64 - 21.5) / 20.0);
                let r2 = x * x + y * y;
                if r2 > 0.95 {
                    continue;
                }
                let i = (py * size + px) as usize;
                let normal = Vector3::new(x, y, -(1.0 - r2).sqrt());
                let frame = ShadingFrame {
                    object_point: Point3::origin(),
                    normal: Unit::new_normalize(normal),
                    tangent: Unit::new_normalize(normal.cross(&Vector3::y())),
                };
                let shadowed = y > 0.15;
                let material = if x > 0.0 { &glossy } else { &diffuse };
                mask[i] = true;
                hard[i] = x > 0.0 || shadowed;
                for (k, l) in lights.iter().enumerate() {
                    let blocked = shadowed && l.x > 0.2;
                    let value = match blocked {
                        true => 0.0,
                        false => {
                            material.reflectance(&frame, l, &Vector3::new(0.0, 0.0, -1.0))
                                * normal.dot(l).max(0.0)
                        }
                    };
                    images[k][i] = value as f32;
                }
            }
        }
        let stack = PsStack {
            width: size,
            height: size,
            images,
            lights: lights.iter().map(|l| l.cast::<f32>()).collect(),
            mask,
            geometry: None,
        };
        (stack, hard)
    }

    #[test]
    fn the_committed_model_is_less_certain_on_shadows_and_highlights() {
        let _generator = flex_generator();
        let Some(cnn) = committed() else { return };
        let (stack, hard) = sphere_stack();
        let result = cnn
            .estimate(&stack, &CnnOptions::default())
            .expect("inference runs");
        let mean_variance = |want_hard: bool| {
            let values: Vec<f32> = (0..hard.len())
                .filter(|&i| stack.mask[i] && hard[i] == want_hard)
                .map(|i| result.variance[i])
                .collect();
            values.iter().sum::<f32>() / values.len() as f32
        };
        let (plain, difficult) = (mean_variance(false), mean_variance(true));
        eprintln!("mean L1 variance: plain Lambertian {plain:.5}, shadowed/glossy {difficult:.5}");
        assert!(difficult > plain, "plain {plain} vs hard {difficult}");
    }
}
