//! The procedural demo object, so a scan runs from a clean clone with no mesh file: a
//! sphere-like body with broad lobes, fine relief and a ring of deep dimples (concavities that
//! cast shadows and inter-reflect), built as a displaced icosphere.

use crate::mesh::TriangleMesh;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;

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

/// Unit icosphere with `subdivisions` levels of 4-to-1 triangle splitting, outward-facing.
pub fn icosphere(subdivisions: u32) -> TriangleMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut positions: Vec<Point3<f64>> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Point3::from(Vector3::new(x, y, z).normalize()))
    .collect();
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut midpoints: HashMap<(u32, u32), u32> = HashMap::new();
        let mut midpoint = |a: u32, b: u32, positions: &mut Vec<Point3<f64>>| {
            let key = (a.min(b), a.max(b));
            *midpoints.entry(key).or_insert_with(|| {
                let m = (positions[a as usize].coords + positions[b as usize].coords).normalize();
                positions.push(Point3::from(m));
                (positions.len() - 1) as u32
            })
        };
        let mut finer = Vec::with_capacity(triangles.len() * 4);
        for [a, b, c] in triangles {
            let ab = midpoint(a, b, &mut positions);
            let bc = midpoint(b, c, &mut positions);
            let ca = midpoint(c, a, &mut positions);
            finer.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = finer;
    }
    // The index table above winds counter-clockwise seen from outside, and so does every split.
    TriangleMesh {
        positions,
        triangles,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_icosphere_is_closed_outward_and_close_to_the_unit_sphere() {
        let sphere = icosphere(3);
        assert_eq!(sphere.triangles.len(), 20 * 64);
        let volume = sphere.volume();
        let exact = 4.0 / 3.0 * std::f64::consts::PI;
        assert!(volume > 0.0, "faces must point outward");
        assert!((volume / exact - 1.0).abs() < 0.02, "{volume}");
    }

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
