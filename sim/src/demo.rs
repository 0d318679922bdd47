//! The procedural demo object, so a scan runs from a clean clone with no mesh file: a
//! sphere-like body with broad lobes, fine relief and a ring of deep dimples (concavities that
//! cast shadows and inter-reflect), built as a displaced icosphere.

use formats::mesh::{TriangleMesh, icosphere};
use nalgebra::{Point3, Vector3};

/// Subdivision level of the demo icosphere: 20·4⁵ = 20 480 triangles, about 0.6 mm edges at
/// the demo's 40 mm radius — fine enough for the relief, light enough to trace quickly.
pub const DEMO_SUBDIVISIONS: u32 = 5;

/// The demo object, `radius_mm` across its bounding sphere (approximately), centred at the
/// origin.
pub fn demo_object(radius_mm: f64) -> TriangleMesh {
    let sphere = icosphere(DEMO_SUBDIVISIONS);
    let positions = sphere
        .positions
        .iter()
        .map(|p| {
            let d = p.coords.normalize();
            Point3::from(d * (radius_mm * demo_radius(&d) / DEMO_MAX_RADIUS))
        })
        .collect();
    TriangleMesh {
        positions,
        triangles: sphere.triangles,
    }
}

/// Largest value `demo_radius` takes (so the object stays within the requested radius).
const DEMO_MAX_RADIUS: f64 = 1.12;

/// Radius of the demo surface in direction `d` (unit), relative.
fn demo_radius(d: &Vector3<f64>) -> f64 {
    let polar = d.y.clamp(-1.0, 1.0).acos();
    let azimuth = d.z.atan2(d.x);
    // Broad lobes: a squashed, four-lobed body.
    let lobes = 0.07 * (4.0 * azimuth).cos() * polar.sin().powi(2) - 0.08 * d.y * d.y;
    // Fine relief: ridges a few millimetres apart.
    let relief = 0.012 * (23.0 * azimuth + 5.0 * polar).sin() * (17.0 * polar).sin();
    // Six dimples around the equator, each a Gaussian pit.
    let dimples: f64 = (0..6)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / 6.0 + 0.3;
            let centre = Vector3::new(a.cos() * 0.94, 0.34, a.sin() * 0.94).normalize();
            let distance2 = (d - centre).norm_squared();
            -0.16 * (-distance2 / (2.0 * 0.11f64.powi(2))).exp()
        })
        .sum();
    1.0 + lobes + relief + dimples
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_object_fits_its_radius_and_has_concavities() {
        let demo = demo_object(40.0);
        let radii: Vec<f64> = demo.positions.iter().map(|p| p.coords.norm()).collect();
        let max = radii.iter().cloned().fold(0.0, f64::max);
        let min = radii.iter().cloned().fold(f64::MAX, f64::min);
        assert!(max <= 40.0 + 1e-9, "{max}");
        assert!(min < 0.8 * max, "no deep features: radii {min}..{max}");
        assert!(demo.volume() > 0.0);
    }
}
