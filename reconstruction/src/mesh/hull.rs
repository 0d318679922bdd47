//! The visual-hull baseline: the largest shape consistent with every silhouette, meshed with its
//! surface on the silhouette boundaries rather than on a voxel staircase.
//!
//! Each mask becomes a signed distance map in pixels (exact Euclidean distance transform,
//! negative inside, zero on the pixel boundary between object and background, lightly smoothed
//! against the mask's pixel staircase). A world point's value in one view is that map, bilinearly
//! sampled at the point's projection and scaled to millimetres by depth / focal length: roughly
//! its distance to the view's silhouette cone. The hull's field is the maximum over the views
//! (the intersection of the cones), whose zero set is exactly the carved surface; marching
//! tetrahedra on it interpolate the boundary to sub-voxel precision. Points that project outside
//! an image, or lie behind a camera, are outside (an unseen point cannot be confirmed).
//!
//! The grid's box is found by a coarse pass over the cube the first view sees around the world
//! origin (as the MVS prior's coarse hull does), so `resolution` cells span the object itself.

use super::marching_cubes::{ScalarGrid, largest_component, marching_cubes};
use super::views::MaskedView;
use crate::priors::mvs::MvsView;
use anyhow::{Result, bail};
use formats::mesh::TriangleMesh;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

/// Cells along the longest axis of the coarse pass that finds the object's box.
const COARSE_RESOLUTION: usize = 48;

/// The field is exact only within this many fine cells of the surface and clamped beyond:
/// marching tetrahedra need signs everywhere but values only next to the surface, and stopping
/// at the first view that puts a point this far out saves most projections.
const BAND_CELLS: f64 = 3.0;

/// Passes of a [1 2 1]/4 blur over each signed distance map: rounds the mask's pixel staircase
/// (a straight slanted edge) without moving a smooth boundary by more than a small fraction of
/// a pixel.
const SMOOTHING_PASSES: usize = 1;

/// Far away, for "no distance known" (squared-distance transform's infinity).
const FAR: f32 = 1e10;

/// One view's silhouette as a signed distance map in pixels, padded by one background pixel on
/// every side so the image border is a silhouette boundary too.
struct SilhouetteDistance {
    /// Padded width and height.
    width: usize,
    height: usize,
    /// Signed distance, pixels, row-major over the padded image.
    distance_px: Vec<f32>,
}

impl SilhouetteDistance {
    fn new(mask: &[bool], width: usize, height: usize) -> Self {
        let (pw, ph) = (width + 2, height + 2);
        let inside: Vec<bool> = (0..pw * ph)
            .map(|i| {
                let (x, y) = (i % pw, i / pw);
                (1..=width).contains(&x)
                    && (1..=height).contains(&y)
                    && mask[(y - 1) * width + x - 1]
            })
            .collect();
        let to_inside = distance_transform(&inside, pw, ph, true);
        let to_outside = distance_transform(&inside, pw, ph, false);
        // Half a pixel puts the zero on the boundary between an object pixel and its neighbour.
        let mut distance_px: Vec<f32> = (0..pw * ph)
            .map(|i| {
                if inside[i] {
                    -(to_outside[i].sqrt() - 0.5)
                } else {
                    to_inside[i].sqrt() - 0.5
                }
            })
            .collect();
        for _ in 0..SMOOTHING_PASSES {
            distance_px = blur_121(&distance_px, pw, ph);
        }
        Self {
            width: pw,
            height: ph,
            distance_px,
        }
    }

    /// Bilinear sample at an image pixel position (unpadded coordinates); beyond the padded map
    /// the distance to it is added, so the value keeps growing away from the image.
    fn sample(&self, x: f64, y: f64) -> f64 {
        let (px, py) = (x + 1.0, y + 1.0);
        let (max_x, max_y) = ((self.width - 1) as f64, (self.height - 1) as f64);
        let (cx, cy) = (px.clamp(0.0, max_x), py.clamp(0.0, max_y));
        let beyond = ((px - cx).powi(2) + (py - cy).powi(2)).sqrt();
        let (x0, y0) = (cx.floor() as usize, cy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (cx - x0 as f64, cy - y0 as f64);
        let at = |x: usize, y: usize| f64::from(self.distance_px[y * self.width + x]);
        let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
        let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
        top * (1.0 - fy) + bottom * fy + beyond
    }
}

/// Squared Euclidean distance from every pixel to the nearest pixel whose `inside` equals
/// `target` (Felzenszwalb & Huttenlocher's separable transform: columns, then rows).
fn distance_transform(inside: &[bool], width: usize, height: usize, target: bool) -> Vec<f32> {
    let mut grid: Vec<f32> = inside
        .iter()
        .map(|&v| if v == target { 0.0 } else { FAR })
        .collect();
    let mut column = vec![0.0f32; height];
    for x in 0..width {
        for y in 0..height {
            column[y] = grid[y * width + x];
        }
        let transformed = distance_transform_1d(&column);
        for y in 0..height {
            grid[y * width + x] = transformed[y];
        }
    }
    grid.par_chunks_mut(width).for_each(|row| {
        let transformed = distance_transform_1d(row);
        row.copy_from_slice(&transformed);
    });
    grid
}

/// The 1-D squared distance transform: `out[q] = min_p (q − p)² + f[p]` by the lower envelope
/// of parabolas.
fn distance_transform_1d(f: &[f32]) -> Vec<f32> {
    let n = f.len();
    let mut out = vec![0.0f32; n];
    let mut vertices = vec![0usize; n];
    let mut boundaries = vec![0.0f64; n + 1];
    let mut k = 0usize;
    boundaries[0] = f64::NEG_INFINITY;
    boundaries[1] = f64::INFINITY;
    let f64_at = |i: usize| f64::from(f[i]);
    let parabola_crossing = |q: usize, p: usize| {
        ((f64_at(q) + (q * q) as f64) - (f64_at(p) + (p * p) as f64)) / (2.0 * (q - p) as f64)
    };
    for q in 1..n {
        let mut s = parabola_crossing(q, vertices[k]);
        // boundaries[0] is −∞, so this stops at k = 0 at the latest.
        while s <= boundaries[k] {
            k -= 1;
            s = parabola_crossing(q, vertices[k]);
        }
        k += 1;
        vertices[k] = q;
        boundaries[k] = s;
        boundaries[k + 1] = f64::INFINITY;
    }
    let mut k = 0usize;
    for (q, value) in out.iter_mut().enumerate() {
        while boundaries[k + 1] < q as f64 {
            k += 1;
        }
        let p = vertices[k];
        let d = q as f64 - p as f64;
        *value = (d * d + f64_at(p)) as f32;
    }
    out
}

/// One pass of the separable [1 2 1]/4 blur, edges clamped.
fn blur_121(values: &[f32], width: usize, height: usize) -> Vec<f32> {
    let blur = |a: f32, b: f32, c: f32| 0.25 * a + 0.5 * b + 0.25 * c;
    let mut rows = vec![0.0f32; values.len()];
    for y in 0..height {
        for x in 0..width {
            let at = |x: usize| values[y * width + x];
            rows[y * width + x] = blur(at(x.saturating_sub(1)), at(x), at((x + 1).min(width - 1)));
        }
    }
    let mut out = vec![0.0f32; values.len()];
    for y in 0..height {
        for x in 0..width {
            let at = |y: usize| rows[y * width + x];
            out[y * width + x] = blur(at(y.saturating_sub(1)), at(y), at((y + 1).min(height - 1)));
        }
    }
    out
}

/// The hull's signed field over world points.
struct HullField<'a> {
    views: &'a [MaskedView],
    maps: Vec<SilhouetteDistance>,
    /// Pixels per millimetre at unit depth: the mean focal length of each view.
    focal_px: Vec<f64>,
}

impl<'a> HullField<'a> {
    fn new(views: &'a [MaskedView]) -> Self {
        let maps = views
            .par_iter()
            .map(|v| {
                SilhouetteDistance::new(&v.mask, v.camera.width as usize, v.camera.height as usize)
            })
            .collect();
        let focal_px = views
            .iter()
            .map(|v| (v.camera.intrinsics.fx + v.camera.intrinsics.fy) / 2.0)
            .collect();
        Self {
            views,
            maps,
            focal_px,
        }
    }

    /// The field at `point_in_world`, mm, clamped to at most `band_mm`.
    fn value(&self, point_in_world: &Point3<f64>, band_mm: f64) -> f64 {
        let mut value = f64::NEG_INFINITY;
        for ((view, map), f) in self.views.iter().zip(&self.maps).zip(&self.focal_px) {
            let point_in_camera = view.camera_from_world * point_in_world;
            let in_view = match view.camera.project(&point_in_camera) {
                Some(pixel) if pixel.x.is_finite() && pixel.y.is_finite() => {
                    map.sample(pixel.x, pixel.y) * point_in_camera.z / f
                }
                _ => band_mm,
            };
            value = value.max(in_view);
            if value >= band_mm {
                return band_mm;
            }
        }
        value
    }
}

/// The visual hull of the views' silhouettes as a watertight mesh with `resolution` cells along
/// the longest axis of the object's box (see the module documentation).
pub fn visual_hull_from_silhouettes(
    views: &[MaskedView],
    resolution: usize,
) -> Result<TriangleMesh> {
    let Some(first) = views.first() else {
        bail!("no views to carve a visual hull from");
    };
    if resolution < 2 {
        bail!("the hull resolution must be at least 2 cells, got {resolution}");
    }
    let field = HullField::new(views);
    // The cube the first view sees at the world origin's distance: an object must fit in every
    // view to be scanned.
    let distance = first.camera_from_world.translation.vector.norm();
    let k = &first.camera.intrinsics;
    let half_mm = distance
        * (first.camera.width as f64 / 2.0 / k.fx).max(first.camera.height as f64 / 2.0 / k.fy);
    let half = Vector3::repeat(half_mm);
    let coarse = ScalarGrid::from_fn(
        Point3::origin() - half,
        Point3::origin() + half,
        COARSE_RESOLUTION,
        |p| field.value(p, 2.0 * half_mm / COARSE_RESOLUTION as f64 * BAND_CELLS) as f32,
    )?;
    // A coarse sample within one cell diagonal of the surface may have an inside neighbourhood.
    let reach = coarse.spacing * 3f64.sqrt();
    let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
    let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
    let [nx, ny, nz] = coarse.dims;
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                if f64::from(coarse.value(x, y, z)) < reach {
                    let p = coarse.point(x, y, z);
                    lo = lo.inf(&p);
                    hi = hi.sup(&p);
                }
            }
        }
    }
    if lo.x > hi.x {
        bail!(
            "the silhouettes of the {} views have no common volume within ±{half_mm:.0} mm of \
             the world origin: are the masks and the poses right?",
            views.len()
        );
    }
    let margin = Vector3::repeat(coarse.spacing);
    let (lo, hi) = (lo - margin, hi + margin);
    let spacing = (hi - lo).max() / resolution as f64;
    let band_mm = BAND_CELLS * spacing;
    let grid = ScalarGrid::from_fn(lo, hi, resolution, |p| field.value(p, band_mm) as f32)?;
    let mesh = largest_component(&marching_cubes(&grid, 0.0));
    if mesh.triangles.is_empty() {
        bail!(
            "the visual hull is empty at {resolution} cells: the silhouettes' common volume is \
             thinner than a cell"
        );
    }
    Ok(mesh)
}

/// The visual hull of the MVS prior's views (their masks, cameras and poses); see
/// [`visual_hull_from_silhouettes`].
pub fn visual_hull_mesh(views: &[MvsView], resolution: usize) -> Result<TriangleMesh> {
    let silhouettes: Vec<MaskedView> = views.iter().map(MaskedView::from).collect();
    visual_hull_from_silhouettes(&silhouettes, resolution)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_transform_is_exact_on_a_small_image() {
        let (w, h) = (7, 5);
        let inside: Vec<bool> = (0..w * h).map(|i| i == 2 * w + 3 || i == 0).collect();
        let squared = distance_transform(&inside, w, h, true);
        for y in 0..h {
            for x in 0..w {
                let brute = [(3usize, 2usize), (0, 0)]
                    .iter()
                    .map(|&(px, py)| {
                        let (dx, dy) = (x as f32 - px as f32, y as f32 - py as f32);
                        dx * dx + dy * dy
                    })
                    .fold(f32::INFINITY, f32::min);
                assert_eq!(squared[y * w + x], brute, "pixel ({x}, {y})");
            }
        }
    }

    #[test]
    fn signed_distance_is_zero_on_the_pixel_boundary() {
        // Left half inside: columns 0..4 of 8.
        let (w, h) = (8, 6);
        let mask: Vec<bool> = (0..w * h).map(|i| i % w < 4).collect();
        let map = SilhouetteDistance::new(&mask, w, h);
        // Between pixel 3 (inside) and 4 (outside) the boundary is at x = 3.5.
        assert!(
            map.sample(3.5, 2.5).abs() < 1e-6,
            "{}",
            map.sample(3.5, 2.5)
        );
        assert!(map.sample(1.0, 2.0) < -1.0);
        assert!(map.sample(6.0, 2.0) > 1.0);
        // Far outside the image the distance keeps growing.
        assert!(map.sample(40.0, 2.0) > map.sample(9.0, 2.0));
    }
}
