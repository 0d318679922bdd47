//! The pixel loop every target shares: per-pixel corner rays, the choice between one centre
//! sample and an n×n rotated grid of sub-samples, and that grid.

use calibration::CameraModel;
use nalgebra::{Point2, Vector3};
use rayon::prelude::*;

/// Rays through the corners of every pixel: corner (i, j) at pixel position (i − ½, j − ½).
pub(super) struct CornerRays {
    stride: usize,
    rays: Vec<Vector3<f64>>,
}

impl CornerRays {
    pub(super) fn new(camera: &CameraModel) -> Self {
        let stride = camera.width as usize + 1;
        let mut rays = vec![Vector3::zeros(); stride * (camera.height as usize + 1)];
        rays.par_chunks_mut(stride)
            .enumerate()
            .for_each(|(j, row)| {
                for (i, ray) in row.iter_mut().enumerate() {
                    *ray = camera
                        .ray(&Point2::new(i as f64 - 0.5, j as f64 - 0.5))
                        .into_inner();
                }
            });
        Self { stride, rays }
    }

    /// Top-left, top-right, bottom-left, bottom-right corner rays of pixel (x, y).
    pub(super) fn of(&self, x: usize, y: usize) -> [Vector3<f64>; 4] {
        let i = y * self.stride + x;
        [
            self.rays[i],
            self.rays[i + 1],
            self.rays[i + self.stride],
            self.rays[i + self.stride + 1],
        ]
    }
}

/// Renders an image: each pixel is the mean of `sample` over an n×n grid of sub-samples, or,
/// where `needs_supersampling` (given the pixel centre, its centre ray and its four corner rays)
/// says the pixel is uniform, `sample` at its centre. `sample` gets a sub-sample's pixel
/// position and its unit ray.
pub(super) fn render_pixels<C, S>(
    camera: &CameraModel,
    supersampling: u32,
    needs_supersampling: C,
    sample: S,
) -> Vec<f32>
where
    C: Fn(&Point2<f64>, &Vector3<f64>, &[Vector3<f64>; 4]) -> bool + Sync,
    S: Fn(&Point2<f64>, &Vector3<f64>) -> f64 + Sync,
{
    let (w, h) = (camera.width as usize, camera.height as usize);
    let n = supersampling.max(1) as usize;
    let offsets = subsample_offsets(n);
    let corners = (n > 1).then(|| CornerRays::new(camera));
    let mut image = vec![0.0f32; w * h];
    image.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, value) in row.iter_mut().enumerate() {
            let centre = Point2::new(x as f64, y as f64);
            let centre_ray = camera.ray(&centre).into_inner();
            let supersample = corners
                .as_ref()
                .is_some_and(|c| needs_supersampling(&centre, &centre_ray, &c.of(x, y)));
            *value = if supersample {
                let sum: f64 = offsets
                    .iter()
                    .map(|(dx, dy)| {
                        let at = Point2::new(centre.x + dx, centre.y + dy);
                        sample(&at, &camera.ray(&at).into_inner())
                    })
                    .sum();
                (sum / offsets.len() as f64) as f32
            } else {
                sample(&centre, &centre_ray) as f32
            };
        }
    });
    image
}

/// Sub-sample offsets from the pixel centre for n×n supersampling: one in each cell of an n×n
/// grid, shifted within its cell so that all n² share no x and no y (a "rotated grid"). An edge
/// along the pixel axes — the commonest edge of a frontal board — then meets n² distinct sample
/// columns rather than n, so its coverage is resolved to 1/n² instead of 1/n.
pub(super) fn subsample_offsets(n: usize) -> Vec<(f64, f64)> {
    let cells = n as f64;
    (0..n)
        .flat_map(|j| (0..n).map(move |i| (i, j)))
        .map(|(i, j)| {
            let x = (i as f64 + (j as f64 + 0.5) / cells) / cells;
            let y = (j as f64 + (i as f64 + 0.5) / cells) / cells;
            (x - 0.5, y - 0.5)
        })
        .collect()
}

/// Angle between two unit vectors, accurate at small angles.
pub(super) fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}
