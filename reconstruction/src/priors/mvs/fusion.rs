//! From per-view depth maps to one point cloud: geometric consistency across views, then the
//! confident, consistent depths as world points with normals, written as PLY.
//!
//! Consistency is the forward–backward check of MVSNet-style fusion: a reference depth is moved
//! into another view, that view's depth at the landing pixel is moved back, and the two agree
//! when the round trip lands within a pixel and the depths within a relative tolerance.

use super::{DepthMap, MvsOptions, MvsView};
use crate::files::write_atomically;
use anyhow::{Result, bail};
use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;
use std::path::Path;

/// A fused point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedPoint {
    /// Position, world frame, mm.
    pub position_in_world: Point3<f32>,
    /// Unit outward normal (toward the camera that saw it), world frame; zero when the depth
    /// map had no neighbours to take it from.
    pub normal_in_world: Vector3<f32>,
    /// The depth's confidence (eq. 5).
    pub confidence: f32,
    /// The view it came from.
    pub view: u32,
}

/// Per-pixel rays of a view, scaled to z = 1 (so `ray · depth` is the camera-frame point).
fn unit_z_rays(view: &MvsView) -> Vec<Vector3<f64>> {
    let width = view.camera.width as usize;
    (0..view.pixel_count())
        .map(|i| {
            let ray = view
                .camera
                .ray(&Point2::new((i % width) as f64, (i / width) as f64))
                .into_inner();
            ray / ray.z
        })
        .collect()
}

/// For each view with a depth map, which of its depths agree with at least
/// `options.min_consistent_views` other views' depth maps (views without one are not asked).
pub fn geometric_consistency(
    views: &[MvsView],
    maps: &[Option<DepthMap>],
    options: &MvsOptions,
) -> Result<Vec<Option<Vec<bool>>>> {
    if maps.len() != views.len() {
        bail!("{} depth maps for {} views", maps.len(), views.len());
    }
    let rays: Vec<Option<Vec<Vector3<f64>>>> = views
        .par_iter()
        .zip(maps)
        .map(|(v, m)| m.as_ref().map(|_| unit_z_rays(v)))
        .collect();
    Ok((0..views.len())
        .map(|r| {
            let map = maps[r].as_ref()?;
            let reference = &views[r];
            let reference_rays = rays[r].as_ref()?;
            let world_from_reference = reference.camera_from_world.inverse();
            let width = reference.camera.width as usize;
            let others: Vec<usize> = (0..views.len())
                .filter(|&s| s != r && maps[s].is_some())
                .collect();
            Some(
                (0..map.depth_mm.len())
                    .into_par_iter()
                    .map(|i| {
                        let depth = map.depth_mm[i] as f64;
                        if depth <= 0.0 {
                            return false;
                        }
                        let pixel = Point2::new((i % width) as f64, (i / width) as f64);
                        let point_in_world =
                            world_from_reference * Point3::from(reference_rays[i] * depth);
                        let agreeing = others
                            .iter()
                            .filter(|&&s| {
                                round_trip_agrees(
                                    (reference, &pixel, depth),
                                    (&views[s], maps[s].as_ref(), rays[s].as_deref()),
                                    &point_in_world,
                                    options,
                                )
                            })
                            .count();
                        agreeing >= options.min_consistent_views
                    })
                    .collect(),
            )
        })
        .collect())
}

/// Whether the reference depth at `pixel` survives the round trip through `other`.
fn round_trip_agrees(
    (reference, pixel, depth): (&MvsView, &Point2<f64>, f64),
    (other, other_map, other_rays): (&MvsView, Option<&DepthMap>, Option<&[Vector3<f64>]>),
    point_in_world: &Point3<f64>,
    options: &MvsOptions,
) -> bool {
    let (Some(other_map), Some(other_rays)) = (other_map, other_rays) else {
        return false;
    };
    let Some(landing) = other
        .camera
        .project(&(other.camera_from_world * point_in_world))
    else {
        return false;
    };
    if !other.camera.contains(&landing) {
        return false;
    }
    let j = landing.y.round() as usize * other.camera.width as usize + landing.x.round() as usize;
    let other_depth = other_map.depth_mm[j] as f64;
    if other_depth <= 0.0 {
        return false;
    }
    let back_in_world =
        other.camera_from_world.inverse() * Point3::from(other_rays[j] * other_depth);
    let back_in_reference = reference.camera_from_world * back_in_world;
    let Some(back_pixel) = reference.camera.project(&back_in_reference) else {
        return false;
    };
    (back_pixel - *pixel).norm() <= options.consistency_px
        && (back_in_reference.z - depth).abs() <= options.consistency_relative_depth * depth
}

/// The world points of the pixels of `map` that are confident (≥ `tau`) and `consistent`,
/// with normals from the depth map's neighbours.
pub fn fuse_view(
    view_index: usize,
    view: &MvsView,
    map: &DepthMap,
    consistent: &[bool],
    tau: f32,
) -> Vec<FusedPoint> {
    let (w, h) = (map.width as usize, map.height as usize);
    let rays = unit_z_rays(view);
    let point_at = |x: usize, y: usize| {
        let i = y * w + x;
        let d = map.depth_mm[i] as f64;
        (d > 0.0).then(|| Point3::from(rays[i] * d))
    };
    let world_from_camera = view.camera_from_world.inverse();
    let mut points = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !consistent[i] || map.confidence[i] < tau {
                continue;
            }
            let Some(centre) = point_at(x, y) else {
                continue;
            };
            let normal_in_camera = surface_normal(&centre, x, y, w, h, &point_at);
            points.push(FusedPoint {
                position_in_world: (world_from_camera * centre).cast::<f32>(),
                normal_in_world: (world_from_camera.rotation * normal_in_camera).cast::<f32>(),
                confidence: map.confidence[i],
                view: view_index as u32,
            });
        }
    }
    points
}

/// Depth jumps larger than this share of the depth are edges, not surface, for normals.
const NORMAL_NEIGHBOUR_RELATIVE_DEPTH: f64 = 0.01;

/// Normal from central differences of the back-projected neighbours, facing the camera; zero
/// where a neighbour is missing or across a depth edge.
fn surface_normal(
    centre: &Point3<f64>,
    x: usize,
    y: usize,
    w: usize,
    h: usize,
    point_at: &impl Fn(usize, usize) -> Option<Point3<f64>>,
) -> Vector3<f64> {
    if x == 0 || y == 0 || x + 1 >= w || y + 1 >= h {
        return Vector3::zeros();
    }
    let near = |p: Option<Point3<f64>>| {
        p.filter(|p| (p.z - centre.z).abs() <= NORMAL_NEIGHBOUR_RELATIVE_DEPTH * centre.z)
    };
    let (Some(left), Some(right), Some(up), Some(down)) = (
        near(point_at(x - 1, y)),
        near(point_at(x + 1, y)),
        near(point_at(x, y - 1)),
        near(point_at(x, y + 1)),
    ) else {
        return Vector3::zeros();
    };
    let normal = (right - left).cross(&(down - up));
    let Some(normal) = normal.try_normalize(1e-12) else {
        return Vector3::zeros();
    };
    if normal.dot(&centre.coords) > 0.0 {
        -normal
    } else {
        normal
    }
}

/// Writes `points` as a binary little-endian PLY: x y z nx ny nz (float, world mm) and
/// confidence (float) per vertex.
pub fn write_ply(path: &Path, points: &[FusedPoint]) -> Result<()> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment mvps-rig MVS prior: world frame, mm\n\
         element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\nproperty float confidence\n\
         end_header\n",
        points.len()
    );
    let mut bytes = header.into_bytes();
    bytes.reserve(points.len() * 28);
    for p in points {
        let values = [
            p.position_in_world.x,
            p.position_in_world.y,
            p.position_in_world.z,
            p.normal_in_world.x,
            p.normal_in_world.y,
            p.normal_in_world.z,
            p.confidence,
        ];
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomically(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calibration::camera::CameraModel;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    /// Three cameras 400 mm from a flat wall at z = 0 (world), looking at it from slightly
    /// different angles.
    fn wall_views() -> Vec<MvsView> {
        (0..3)
            .map(|i| {
                let angle = (i as f64 - 1.0) * 0.15;
                let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle);
                let centre = rotation * Vector3::new(0.0, 0.0, -400.0);
                let world_from_camera = Isometry3::from_parts(Translation3::from(centre), rotation);
                let camera = CameraModel::pinhole(40, 30, 0.5);
                MvsView::new(
                    camera,
                    world_from_camera.inverse(),
                    vec![1.0; 1200],
                    vec![true; 1200],
                )
                .unwrap()
            })
            .collect()
    }

    /// Each view's exact depth of the wall z_world = 0, with `bump` added to view 0's centre.
    fn wall_maps(views: &[MvsView], bump_mm: f32) -> Vec<Option<DepthMap>> {
        views
            .iter()
            .enumerate()
            .map(|(v, view)| {
                let rays = unit_z_rays(view);
                let world_from_camera = view.camera_from_world.inverse();
                let origin = world_from_camera * Point3::origin();
                let mut depth_mm: Vec<f32> = rays
                    .iter()
                    .map(|r| {
                        let direction = world_from_camera.rotation * r;
                        // origin.z + t·direction.z = 0; the depth is t (rays have unit z).
                        (-origin.z / direction.z) as f32
                    })
                    .collect();
                if v == 0 {
                    depth_mm[15 * 40 + 20] += bump_mm;
                }
                Some(DepthMap {
                    width: 40,
                    height: 30,
                    depth_mm,
                    confidence: vec![1.0; 1200],
                })
            })
            .collect()
    }

    #[test]
    fn agreeing_depths_are_consistent_and_a_wrong_one_is_not() {
        let views = wall_views();
        let maps = wall_maps(&views, 20.0);
        let consistent = geometric_consistency(&views, &maps, &MvsOptions::default()).unwrap();
        let view0 = consistent[0].as_ref().unwrap();
        assert!(
            !view0[15 * 40 + 20],
            "a 20 mm bump must fail the round trip"
        );
        // The middle of the wall is seen by all three views.
        assert!(view0[15 * 40 + 10] && view0[15 * 40 + 30]);
        let points = fuse_view(0, &views[0], maps[0].as_ref().unwrap(), view0, 0.9);
        let on_wall = points
            .iter()
            .filter(|p| p.position_in_world.z.abs() < 0.01)
            .count();
        assert_eq!(on_wall, points.len(), "every fused point lies on the wall");
        let facing = points
            .iter()
            .filter(|p| p.normal_in_world != Vector3::zeros())
            .all(|p| p.normal_in_world.z < -0.999);
        assert!(facing, "normals face the cameras (world −z)");
    }
}
