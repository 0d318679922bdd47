//! Surface reflectance for the renderer: Lambertian with a procedural albedo texture, glossy
//! (diffuse + isotropic GGX microfacet specular with dielectric Fresnel), anisotropic (GGX with
//! separate roughness along and across a tangent field, as brushed metal or wood), and spatial
//! mixtures of these.
//!
//! Values are returned in *photometric-stereo units*: `π · f_r(ω_i, ω_o)`. With a light of unit
//! irradiance the reflected radiance is then `reflectance · (n·l)`, so a Lambertian surface of
//! albedo ρ renders exactly `ρ · max(n·l, 0)`, the image model photometric stereo inverts.

use nalgebra::{Point3, Unit, Vector3};
use std::f64::consts::PI;

/// Albedo (diffuse reflectance, 0–1) as a function of the object-space position, millimetres.
#[derive(Debug, Clone, PartialEq)]
pub enum Albedo {
    /// The same everywhere.
    Constant(f64),
    /// A 3-D checkerboard of cubes `cell_mm` wide alternating between two albedos.
    Checker {
        /// Albedo of even cells.
        a: f64,
        /// Albedo of odd cells.
        b: f64,
        /// Cell size, mm.
        cell_mm: f64,
    },
    /// Smooth band-limited value noise around `base` — texture for stereo matching.
    Noise {
        /// Mean albedo.
        base: f64,
        /// Peak deviation.
        amplitude: f64,
        /// Feature size, mm.
        scale_mm: f64,
        /// Pattern seed.
        seed: u32,
    },
}

impl Albedo {
    /// Albedo at an object-space point.
    pub fn at(&self, point: &Point3<f64>) -> f64 {
        match *self {
            Albedo::Constant(value) => value,
            Albedo::Checker { a, b, cell_mm } => {
                let cell = |x: f64| (x / cell_mm).floor() as i64;
                if (cell(point.x) + cell(point.y) + cell(point.z)).rem_euclid(2) == 0 {
                    a
                } else {
                    b
                }
            }
            Albedo::Noise {
                base,
                amplitude,
                scale_mm,
                seed,
            } => {
                // Three octaves: features at scale_mm, scale_mm/2, scale_mm/4.
                let p = point.coords / scale_mm;
                let n = value_noise(p, seed) * 0.57
                    + value_noise(p * 2.0, seed.wrapping_add(1)) * 0.29
                    + value_noise(p * 4.0, seed.wrapping_add(2)) * 0.14;
                (base + amplitude * n).clamp(0.0, 1.0)
            }
        }
    }
}

/// Microfacet specular lobe on top of a diffuse base.
#[derive(Debug, Clone, PartialEq)]
pub struct Specular {
    /// GGX roughness α along the tangent (equal to `alpha_b` for an isotropic lobe).
    pub alpha_t: f64,
    /// GGX roughness α along the bitangent.
    pub alpha_b: f64,
    /// Index of refraction of the dielectric (Fresnel); 1.5 for plastics and varnish.
    pub ior: f64,
    /// Scale of the specular lobe (1 = physically energy-consistent Fresnel).
    pub weight: f64,
}

/// A surface's reflectance.
#[derive(Debug, Clone, PartialEq)]
pub enum Material {
    /// Ideal diffuse.
    Lambertian {
        /// Diffuse albedo.
        albedo: Albedo,
    },
    /// Diffuse plus GGX specular (isotropic when `alpha_t == alpha_b`).
    Microfacet {
        /// Diffuse albedo under the coating.
        albedo: Albedo,
        /// The specular lobe.
        specular: Specular,
    },
    /// `weight(x)` of `a` and `1 − weight(x)` of `b`, with the weight a texture.
    Mix {
        /// First material.
        a: Box<Material>,
        /// Second material.
        b: Box<Material>,
        /// Share of `a` at each point (0–1).
        weight: Albedo,
    },
}

/// Where and how a surface is lit and seen (all vectors in one frame, unit length).
#[derive(Debug, Clone, Copy)]
pub struct ShadingFrame {
    /// Object-space position (textures are fixed to the object), mm.
    pub object_point: Point3<f64>,
    /// Shading normal.
    pub normal: Unit<Vector3<f64>>,
    /// Tangent (anisotropy direction), orthogonal to the normal.
    pub tangent: Unit<Vector3<f64>>,
}

impl Material {
    /// A named preset, as `rig sim render --material` offers them.
    pub fn preset(name: &str) -> Option<Material> {
        let iso = |alpha| Specular {
            alpha_t: alpha,
            alpha_b: alpha,
            ior: 1.5,
            weight: 1.0,
        };
        Some(match name {
            "diffuse" => Material::Lambertian {
                albedo: Albedo::Constant(0.7),
            },
            "textured" => Material::Lambertian {
                albedo: Albedo::Noise {
                    base: 0.55,
                    amplitude: 0.35,
                    scale_mm: 4.0,
                    seed: 7,
                },
            },
            "glossy" => Material::Microfacet {
                albedo: Albedo::Constant(0.5),
                specular: iso(0.1),
            },
            "anisotropic" => Material::Microfacet {
                albedo: Albedo::Constant(0.35),
                specular: Specular {
                    alpha_t: 0.08,
                    alpha_b: 0.4,
                    ior: 1.8,
                    weight: 1.5,
                },
            },
            // A conductor: no light enters, so no diffuse part at all; its Fresnel
            // reflectance is high at every angle (F0 0.82 from an index of 20 stands in for a
            // metal's complex index) and its lobe is stretched across the brushing.
            "brushed-metal" => Material::Microfacet {
                albedo: Albedo::Constant(0.0),
                specular: Specular {
                    alpha_t: 0.06,
                    alpha_b: 0.35,
                    ior: 20.0,
                    weight: 1.0,
                },
            },
            "mixed" => Material::Mix {
                a: Box::new(Material::Microfacet {
                    albedo: Albedo::Constant(0.6),
                    specular: iso(0.1),
                }),
                b: Box::new(Material::Lambertian {
                    albedo: Albedo::Noise {
                        base: 0.5,
                        amplitude: 0.3,
                        scale_mm: 6.0,
                        seed: 3,
                    },
                }),
                weight: Albedo::Checker {
                    a: 1.0,
                    b: 0.0,
                    cell_mm: 12.0,
                },
            },
            _ => return None,
        })
    }

    /// The preset names, for help texts.
    pub const PRESETS: &'static [&'static str] = &[
        "diffuse",
        "textured",
        "glossy",
        "anisotropic",
        "brushed-metal",
        "mixed",
    ];

    /// Diffuse albedo at a point (for ground truth and the Lambertian part).
    pub fn albedo(&self, point: &Point3<f64>) -> f64 {
        match self {
            Material::Lambertian { albedo } | Material::Microfacet { albedo, .. } => {
                albedo.at(point)
            }
            Material::Mix { a, b, weight } => {
                let w = weight.at(point);
                w * a.albedo(point) + (1.0 - w) * b.albedo(point)
            }
        }
    }

    /// `π · f_r` for light arriving from `to_light` and leaving toward `to_viewer`; zero when
    /// either is below the surface.
    pub fn reflectance(
        &self,
        frame: &ShadingFrame,
        to_light: &Vector3<f64>,
        to_viewer: &Vector3<f64>,
    ) -> f64 {
        let n = frame.normal.as_ref();
        let (n_l, n_v) = (n.dot(to_light), n.dot(to_viewer));
        if n_l <= 0.0 || n_v <= 0.0 {
            return 0.0;
        }
        match self {
            Material::Lambertian { albedo } => albedo.at(&frame.object_point),
            Material::Microfacet { albedo, specular } => {
                let f0 = ((specular.ior - 1.0) / (specular.ior + 1.0)).powi(2);
                // The light that enters the coating and comes back out is diffused.
                let diffuse = albedo.at(&frame.object_point)
                    * (1.0 - schlick(f0, n_l))
                    * (1.0 - schlick(f0, n_v));
                diffuse
                    + PI * specular.weight
                        * ggx_specular(frame, specular, f0, to_light, to_viewer, n_l, n_v)
            }
            Material::Mix { a, b, weight } => {
                let w = weight.at(&frame.object_point);
                w * a.reflectance(frame, to_light, to_viewer)
                    + (1.0 - w) * b.reflectance(frame, to_light, to_viewer)
            }
        }
    }
}

fn schlick(f0: f64, cos: f64) -> f64 {
    f0 + (1.0 - f0) * (1.0 - cos.clamp(0.0, 1.0)).powi(5)
}

/// Anisotropic GGX: D·G·F / (4 (n·l)(n·v)), with Smith's separable masking–shadowing.
fn ggx_specular(
    frame: &ShadingFrame,
    lobe: &Specular,
    f0: f64,
    to_light: &Vector3<f64>,
    to_viewer: &Vector3<f64>,
    n_l: f64,
    n_v: f64,
) -> f64 {
    let n = frame.normal.as_ref();
    let t = frame.tangent.as_ref();
    let b = n.cross(t);
    let h = (to_light + to_viewer).normalize();
    let (ax, ay) = (lobe.alpha_t.max(1e-4), lobe.alpha_b.max(1e-4));
    let (h_t, h_b, h_n) = (h.dot(t) / ax, h.dot(&b) / ay, h.dot(n));
    let d_denominator = h_t * h_t + h_b * h_b + h_n * h_n;
    let d = 1.0 / (PI * ax * ay * d_denominator * d_denominator);
    let lambda = |w: &Vector3<f64>, n_w: f64| {
        let (w_t, w_b) = (w.dot(t) * ax, w.dot(&b) * ay);
        let tan2 = (w_t * w_t + w_b * w_b) / (n_w * n_w);
        ((1.0 + tan2).sqrt() - 1.0) / 2.0
    };
    let g = 1.0 / (1.0 + lambda(to_light, n_l) + lambda(to_viewer, n_v));
    let f = schlick(f0, h.dot(to_light));
    d * g * f / (4.0 * n_l * n_v)
}

/// Smooth value noise in [−1, 1]: trilinear interpolation (smoothstep-weighted) of hashed
/// lattice values.
fn value_noise(p: Vector3<f64>, seed: u32) -> f64 {
    let base = p.map(f64::floor);
    let frac = p - base;
    let smooth = frac.map(|t| t * t * (3.0 - 2.0 * t));
    let corner = |dx: i64, dy: i64, dz: i64| {
        lattice_hash(
            base.x as i64 + dx,
            base.y as i64 + dy,
            base.z as i64 + dz,
            seed,
        )
    };
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), smooth.x);
    let x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), smooth.x);
    let x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), smooth.x);
    let x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), smooth.x);
    lerp(lerp(x00, x10, smooth.y), lerp(x01, x11, smooth.y), smooth.z)
}

fn lattice_hash(x: i64, y: i64, z: i64, seed: u32) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ (seed as u64).wrapping_mul(0x27D4_EB2F_1656_67C5);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> ShadingFrame {
        ShadingFrame {
            object_point: Point3::origin(),
            normal: Vector3::z_axis(),
            tangent: Vector3::x_axis(),
        }
    }

    fn direction(theta_deg: f64, phi_deg: f64) -> Vector3<f64> {
        let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
        Vector3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos())
    }

    #[test]
    fn lambertian_reflectance_is_the_albedo_above_the_horizon_and_zero_below() {
        let m = Material::Lambertian {
            albedo: Albedo::Constant(0.42),
        };
        assert_eq!(
            m.reflectance(&frame(), &direction(30.0, 10.0), &direction(5.0, 0.0)),
            0.42
        );
        assert_eq!(
            m.reflectance(&frame(), &direction(100.0, 0.0), &direction(5.0, 0.0)),
            0.0
        );
    }

    #[test]
    fn the_ggx_lobe_peaks_at_the_mirror_direction_and_is_reciprocal() {
        let lobe = Specular {
            alpha_t: 0.15,
            alpha_b: 0.15,
            ior: 1.5,
            weight: 1.0,
        };
        let m = Material::Microfacet {
            albedo: Albedo::Constant(0.0),
            specular: lobe,
        };
        let l = direction(40.0, 0.0);
        let mirror = direction(40.0, 180.0);
        let off = direction(20.0, 180.0);
        let f = frame();
        assert!(m.reflectance(&f, &l, &mirror) > 5.0 * m.reflectance(&f, &l, &off));
        let (a, b) = (direction(25.0, 30.0), direction(60.0, 200.0));
        let glossy = Material::preset("glossy").unwrap();
        let forward = glossy.reflectance(&f, &a, &b);
        assert!((forward - glossy.reflectance(&f, &b, &a)).abs() < 1e-12 * forward.max(1.0));
    }

    #[test]
    fn the_specular_lobe_conserves_energy() {
        // Directional albedo of the specular part alone must not exceed 1 (GGX loses a little
        // to single scattering; Fresnel at 1.5 reflects about 4–10 %).
        let lobe = Specular {
            alpha_t: 0.3,
            alpha_b: 0.3,
            ior: 1.5,
            weight: 1.0,
        };
        let m = Material::Microfacet {
            albedo: Albedo::Constant(0.0),
            specular: lobe,
        };
        let v = direction(30.0, 0.0);
        let steps = 200;
        let mut sum = 0.0;
        for i in 0..steps {
            for j in 0..steps {
                let theta = (i as f64 + 0.5) / steps as f64 * PI / 2.0;
                let phi = (j as f64 + 0.5) / steps as f64 * 2.0 * PI;
                let l = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let solid_angle =
                    theta.sin() * (PI / 2.0 / steps as f64) * (2.0 * PI / steps as f64);
                sum += m.reflectance(&frame(), &l, &v) / PI * theta.cos() * solid_angle;
            }
        }
        assert!(sum > 0.03 && sum < 0.2, "specular directional albedo {sum}");
    }

    #[test]
    fn anisotropy_stretches_the_highlight_across_the_tangent() {
        let m = Material::Microfacet {
            albedo: Albedo::Constant(0.0),
            specular: Specular {
                alpha_t: 0.05,
                alpha_b: 0.4,
                ior: 1.5,
                weight: 1.0,
            },
        };
        let l = direction(30.0, 0.0);
        let mirror_t = direction(30.0, 180.0);
        // Tilt the view 15° away from the mirror direction along the tangent and along the bitangent.
        let along_t = direction(45.0, 180.0);
        let along_b = (mirror_t + Vector3::new(0.0, 0.27, 0.0)).normalize();
        let f = frame();
        assert!(m.reflectance(&f, &l, &along_b) > 10.0 * m.reflectance(&f, &l, &along_t));
    }

    #[test]
    fn textures_stay_in_range_and_vary() {
        let noise = Albedo::Noise {
            base: 0.5,
            amplitude: 0.4,
            scale_mm: 3.0,
            seed: 1,
        };
        let values: Vec<f64> = (0..500)
            .map(|i| noise.at(&Point3::new(i as f64 * 0.37, 1.0, 2.0)))
            .collect();
        assert!(values.iter().all(|v| (0.0..=1.0).contains(v)));
        let spread = values.iter().cloned().fold(f64::MIN, f64::max)
            - values.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 0.3, "noise texture too flat: {spread}");
        let checker = Albedo::Checker {
            a: 0.2,
            b: 0.8,
            cell_mm: 1.0,
        };
        assert_eq!(checker.at(&Point3::new(0.5, 0.5, 0.5)), 0.2);
        assert_eq!(checker.at(&Point3::new(1.5, 0.5, 0.5)), 0.8);
    }
}
