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

/// The carved hull: centres of the occupied voxels and their side.
#[derive(Debug, Clone, PartialEq)]
pub struct VisualHull {
    /// Occupied voxel centres, world frame, mm.
    pub voxels_in_world: Vec<Point3<f64>>,
    /// Voxel side, mm.
    pub voxel_mm: f64,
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
    let voxels_in_world: Vec<Point3<f64>> = (0..resolution * resolution * resolution)
        .into_par_iter()
        .filter_map(|index| {
            let (x, y, z) = (
                index % resolution,
                (index / resolution) % resolution,
                index / (resolution * resolution),
            );
            let point = Point3::new(centre(x), centre(y), centre(z));
            views
                .iter()
                .zip(&dilated)
                .all(|(view, mask)| inside_silhouette(view, mask, &point))
                .then_some(point)
        })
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
