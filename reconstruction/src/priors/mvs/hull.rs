//! A coarse visual hull from the views' silhouettes, to bound where the sweep looks: a cube of
//! voxels around the world origin (the object's nominal centre on the turntable axis) is carved
//! by every mask, and each reference view's depth range is the hull's extent along its z.
//!
//! The carving is conservative: each mask is first dilated by the footprint of a voxel, so a
//! voxel survives when any part of it may project into every silhouette.

use super::MvsView;
use anyhow::{Result, bail};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

/// The carved hull: centres of the occupied voxels and their side, and the grid they are in.
#[derive(Debug, Clone, PartialEq)]
pub struct VisualHull {
    /// Occupied voxel centres, world frame, mm.
    pub voxels_in_world: Vec<Point3<f64>>,
    /// Voxel side, mm.
    pub voxel_mm: f64,
    /// The grid: `resolution`³ voxels filling the cube of half-side `half_mm` about the world
    /// origin, x fastest.
    resolution: usize,
    half_mm: f64,
    occupied: Vec<bool>,
}

/// Carves a `resolution`³ grid. The grid's half-side is the largest half-extent the first view
/// can see at the world origin's distance (an object must fit in every view to be scanned).
pub fn carve_visual_hull(views: &[MvsView], resolution: usize) -> Result<VisualHull> {
    let Some(first) = views.first() else {
        bail!("no views to carve a visual hull from");
    };
    let distance = first.camera_from_world.translation.vector.norm();
    let k = &first.camera.intrinsics;
    let half_mm = distance
        * (first.camera.width as f64 / 2.0 / k.fx).max(first.camera.height as f64 / 2.0 / k.fy);
    let voxel_mm = 2.0 * half_mm / resolution as f64;
    // A voxel's bounding sphere, in pixels, at each view's nearest point of the grid.
    let dilated: Vec<Vec<bool>> = views
        .iter()
        .map(|v| {
            let nearest = (v.camera_from_world.translation.vector.norm() - half_mm * 3f64.sqrt())
                .max(voxel_mm);
            let radius_px =
                (v.camera.intrinsics.fx.max(v.camera.intrinsics.fy) * voxel_mm * 0.5 * 3f64.sqrt()
                    / nearest)
                    .ceil() as usize;
            crate::masks::dilate_square(
                &v.mask,
                v.camera.width as usize,
                v.camera.height as usize,
                radius_px,
            )
        })
        .collect();
    let centre = |i: usize| -half_mm + (i as f64 + 0.5) * voxel_mm;
    let voxel_centre = |index: usize| {
        let (x, y, z) = (
            index % resolution,
            (index / resolution) % resolution,
            index / (resolution * resolution),
        );
        Point3::new(centre(x), centre(y), centre(z))
    };
    let occupied: Vec<bool> = (0..resolution * resolution * resolution)
        .into_par_iter()
        .map(|index| {
            let point = voxel_centre(index);
            views
                .iter()
                .zip(&dilated)
                .all(|(view, mask)| inside_silhouette(view, mask, &point))
        })
        .collect();
    let voxels_in_world: Vec<Point3<f64>> = (0..occupied.len())
        .filter(|&index| occupied[index])
        .map(voxel_centre)
        .collect();
    if voxels_in_world.is_empty() {
        bail!(
            "the silhouettes of the {} views have no common volume within ±{half_mm:.0} mm of \
             the turntable origin: are the masks and the turntable calibration right?",
            views.len()
        );
    }
    Ok(VisualHull {
        voxels_in_world,
        voxel_mm,
        resolution,
        half_mm,
        occupied,
    })
}

/// Whether `point` projects onto a (dilated) mask pixel of `view`.
fn inside_silhouette(view: &MvsView, mask: &[bool], point_in_world: &Point3<f64>) -> bool {
    let point_in_camera = view.camera_from_world * point_in_world;
    let Some(pixel) = view.camera.project(&point_in_camera) else {
        return false;
    };
    if !view.camera.contains(&pixel) {
        return false;
    }
    let (x, y) = (pixel.x.round() as usize, pixel.y.round() as usize);
    mask[y * view.camera.width as usize + x]
}

impl VisualHull {
    /// The hull's extent along `view`'s z, widened by a voxel's half-diagonal: the wide sweep's
    /// depth range, mm.
    pub fn depth_range(&self, view: &MvsView) -> (f64, f64) {
        let margin = self.voxel_mm * 0.5 * 3f64.sqrt();
        let (near, far) = self
            .voxels_in_world
            .iter()
            .map(|p| (view.camera_from_world * p).z)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), z| {
                (lo.min(z), hi.max(z))
            });
        ((near - margin).max(1e-3), far + margin)
    }

    /// Whether the voxel holding `point` (world frame, mm) is occupied; false outside the grid.
    pub fn contains(&self, point: &Point3<f64>) -> bool {
        let cell = |v: f64| {
            let i = ((v + self.half_mm) / self.voxel_mm).floor();
            (i >= 0.0 && i < self.resolution as f64).then_some(i as usize)
        };
        match (cell(point.x), cell(point.y), cell(point.z)) {
            (Some(x), Some(y), Some(z)) => {
                self.occupied[(z * self.resolution + y) * self.resolution + x]
            }
            _ => false,
        }
    }

    /// How far along the ray from `origin` in unit `direction` (world frame, mm) it first
    /// enters the hull, to a quarter of a voxel; `None` when it misses. The hull is
    /// conservative, so this is at most about a voxel in front of the surface.
    pub fn first_hit(&self, origin: &Point3<f64>, direction: &Vector3<f64>) -> Option<f64> {
        // The ray's interval inside the grid's cube (slab test).
        let (mut near, mut far) = (0.0f64, f64::INFINITY);
        for axis in 0..3 {
            let (o, d) = (origin[axis], direction[axis]);
            if d.abs() < 1e-12 {
                if o.abs() > self.half_mm {
                    return None;
                }
                continue;
            }
            let (a, b) = ((-self.half_mm - o) / d, (self.half_mm - o) / d);
            near = near.max(a.min(b));
            far = far.min(a.max(b));
        }
        let step = self.voxel_mm / 4.0;
        let mut t = near;
        while t <= far {
            if self.contains(&(origin + direction * t)) {
                return Some(t);
            }
            t += step;
        }
        None
    }

    /// The hull's bounding box, world frame, mm.
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let half = Vector3::repeat(self.voxel_mm / 2.0);
        let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
        let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
        for p in &self.voxels_in_world {
            lo = lo.inf(&(p - half));
            hi = hi.sup(&(p + half));
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hull of one occupied cube, |x|, |y|, |z| ≤ 10 mm, on a 1 mm grid of ±32 mm.
    fn cube_hull() -> VisualHull {
        let (resolution, half_mm) = (64usize, 32.0);
        let voxel_mm = 2.0 * half_mm / resolution as f64;
        let centre = |i: usize| -half_mm + (i as f64 + 0.5) * voxel_mm;
        let occupied: Vec<bool> = (0..resolution.pow(3))
            .map(|i| {
                let c = [
                    i % resolution,
                    (i / resolution) % resolution,
                    i / resolution.pow(2),
                ];
                c.iter().all(|&k| centre(k).abs() < 10.0)
            })
            .collect();
        VisualHull {
            voxels_in_world: Vec::new(),
            voxel_mm,
            resolution,
            half_mm,
            occupied,
        }
    }

    #[test]
    fn a_ray_enters_the_hull_at_its_face_and_one_that_misses_finds_nothing() {
        let hull = cube_hull();
        assert!(hull.contains(&Point3::new(9.5, -9.5, 0.0)));
        assert!(!hull.contains(&Point3::new(10.5, 0.0, 0.0)));
        assert!(
            !hull.contains(&Point3::new(0.0, 0.0, 40.0)),
            "outside the grid"
        );
        // From 100 mm out on z toward the origin: the face at z = 10, 90 mm away.
        let origin = Point3::new(2.0, 3.0, 100.0);
        let hit = hull.first_hit(&origin, &-Vector3::z()).unwrap();
        assert!((hit - 90.0).abs() <= hull.voxel_mm / 4.0 + 1e-9, "{hit}");
        // Obliquely, to the face at x = -10.
        let direction = Vector3::new(1.0, 0.0, 0.2).normalize();
        let origin = Point3::new(-80.0, 0.0, -16.0);
        let hit = hull.first_hit(&origin, &direction).unwrap();
        let expected = 70.0 / direction.x;
        assert!(
            (hit - expected).abs() <= hull.voxel_mm / 2.0,
            "{hit} vs {expected}"
        );
        assert_eq!(
            hull.first_hit(&Point3::new(0.0, 20.0, 100.0), &-Vector3::z()),
            None
        );
        assert_eq!(
            hull.first_hit(&Point3::new(0.0, 0.0, 100.0), &Vector3::z()),
            None
        );
    }
}
