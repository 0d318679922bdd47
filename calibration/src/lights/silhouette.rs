//! A sphere's silhouette in pixels: the largest bright blob and sub-pixel edge points on radial
//! profiles through its rim (the half-level crossing between the local background and
//! foreground), which `sphere` fits its cone to.

use crate::image::GrayImage;
use crate::stats::median_f32;
use nalgebra::{Point2, Vector2};

/// Step along a radial edge profile, pixels: fine enough that linear interpolation between
/// bilinear samples adds no measurable bias.
const PROFILE_STEP_PX: f64 = 0.25;
/// The local background and foreground levels of an edge are read between these distances (px)
/// from the rough crossing: clear of an optical blur of about a pixel, close enough to be local.
const EDGE_LEVEL_NEAR_PX: f64 = 2.0;
/// See [`EDGE_LEVEL_NEAR_PX`].
const EDGE_LEVEL_FAR_PX: f64 = 4.0;
/// A profile whose local contrast is below this fraction of the global (Otsu) contrast is not
/// a clean edge (it crosses a dark patch of a chrome sphere's reflection, say) and is skipped.
const MIN_EDGE_CONTRAST_FRACTION: f64 = 0.1;

/// A connected region of pixels above a threshold.
pub(super) struct Blob {
    pub(super) area: usize,
    pub(super) centroid: Vector2<f64>,
    pub(super) min_x: u32,
    pub(super) max_x: u32,
    pub(super) min_y: u32,
    pub(super) max_y: u32,
}

/// The largest 4-connected region of pixels above `threshold`.
pub(super) fn largest_blob(image: &GrayImage, threshold: f64) -> Blob {
    let (width, height) = (image.width as usize, image.height as usize);
    let mut visited = vec![false; width * height];
    let mut stack = Vec::new();
    let mut best = Blob {
        area: 0,
        centroid: Vector2::zeros(),
        min_x: 0,
        max_x: 0,
        min_y: 0,
        max_y: 0,
    };
    let threshold = threshold as f32;
    for start in 0..width * height {
        if visited[start] || image.pixels[start] <= threshold {
            continue;
        }
        visited[start] = true;
        stack.push(start);
        let mut blob = Blob {
            area: 0,
            centroid: Vector2::zeros(),
            min_x: u32::MAX,
            max_x: 0,
            min_y: u32::MAX,
            max_y: 0,
        };
        while let Some(index) = stack.pop() {
            let (x, y) = (index % width, index / width);
            blob.area += 1;
            blob.centroid += Vector2::new(x as f64, y as f64);
            blob.min_x = blob.min_x.min(x as u32);
            blob.max_x = blob.max_x.max(x as u32);
            blob.min_y = blob.min_y.min(y as u32);
            blob.max_y = blob.max_y.max(y as u32);
            let neighbours = [
                (x > 0).then(|| index - 1),
                (x + 1 < width).then(|| index + 1),
                (y > 0).then(|| index - width),
                (y + 1 < height).then(|| index + width),
            ];
            for next in neighbours.into_iter().flatten() {
                if !visited[next] && image.pixels[next] > threshold {
                    visited[next] = true;
                    stack.push(next);
                }
            }
        }
        if blob.area > best.area {
            blob.centroid /= blob.area as f64;
            best = blob;
        }
    }
    best
}

/// Sub-pixel silhouette points: on radial profiles from the blob's centroid, walking inward from
/// outside, the crossing of the half-level between the local background and foreground.
pub(super) fn silhouette_edges(
    image: &GrayImage,
    blob: &Blob,
    departure: f32,
    global_contrast: f32,
) -> Vec<Point2<f64>> {
    let centre = blob.centroid;
    let reach = [
        centre.x - blob.min_x as f64,
        blob.max_x as f64 - centre.x,
        centre.y - blob.min_y as f64,
        blob.max_y as f64 - centre.y,
    ]
    .into_iter()
    .fold(0.0, f64::max);
    let outer = reach * 1.15 + EDGE_LEVEL_FAR_PX + 2.0;
    let inner = (blob.area as f64 / std::f64::consts::PI).sqrt() * 0.5;
    let steps = ((outer - inner) / PROFILE_STEP_PX) as usize;
    let profiles = ((std::f64::consts::TAU * reach) as usize).clamp(90, 1440);
    let in_image = |p: Vector2<f64>| {
        p.x >= 0.0
            && p.y >= 0.0
            && p.x <= image.width as f64 - 1.0
            && p.y <= image.height as f64 - 1.0
    };
    let mut edges = Vec::with_capacity(profiles);
    let mut values = Vec::with_capacity(steps + 1);
    for p in 0..profiles {
        let angle = std::f64::consts::TAU * p as f64 / profiles as f64;
        let direction = Vector2::new(angle.cos(), angle.sin());
        // values[j] is at radius outer − j·step: index grows inward.
        if !in_image(centre + direction * outer) {
            continue;
        }
        values.clear();
        values.extend((0..=steps).map(|j| {
            let at = centre + direction * (outer - j as f64 * PROFILE_STEP_PX);
            image.sample(at.x, at.y)
        }));
        let Some(rough) = values.iter().position(|&v| v > departure) else {
            continue;
        };
        // The levels are read either side of the current crossing estimate, and the half-level
        // crossing between them becomes the next estimate: the first estimate (where the
        // profile leaves the background) lies outside the edge by up to the blur's width.
        let mut crossing = Some(rough as f64);
        for _ in 0..EDGE_REFINEMENTS {
            crossing = crossing.and_then(|at| half_level_crossing(&values, at, global_contrast));
        }
        let Some(crossing) = crossing else {
            continue;
        };
        let radius = outer - crossing * PROFILE_STEP_PX;
        let edge = centre + direction * radius;
        edges.push(Point2::new(edge.x, edge.y));
    }
    edges
}

/// Rounds of level reading and half-level crossing per profile; the crossing moves by under
/// 0.01 px in a third round.
const EDGE_REFINEMENTS: usize = 2;

/// The fractional profile index where the profile crosses the half-level between the local
/// background (just outside `at`) and foreground (just inside it, extrapolated to `at`), or
/// `None` when the profile there is no clean edge.
fn half_level_crossing(values: &[f32], at: f64, global_contrast: f32) -> Option<f64> {
    let near = EDGE_LEVEL_NEAR_PX / PROFILE_STEP_PX;
    let far = EDGE_LEVEL_FAR_PX / PROFILE_STEP_PX;
    let background = level_window(values, at - far, at - near)?;
    let foreground = extrapolated_level(values, at + near, at + 2.0 * far - near, at)?;
    if foreground - background < MIN_EDGE_CONTRAST_FRACTION as f32 * global_contrast {
        return None;
    }
    let level = 0.5 * (background + foreground);
    let search_from = ((at - near).max(1.0)) as usize;
    let search_to = ((at + near) as usize).min(values.len() - 1);
    let j = (search_from..=search_to).find(|&j| values[j] >= level)?;
    let (before, after) = (values[j - 1], values[j]);
    if after <= before {
        return None;
    }
    Some(j as f64 - 1.0 + ((level - before) / (after - before)) as f64)
}

/// Median of the profile samples whose index lies in `from..to`.
fn level_window(values: &[f32], from: f64, to: f64) -> Option<f32> {
    let (a, b) = (
        from.max(0.0) as usize,
        (to.max(0.0) as usize).min(values.len()),
    );
    (a < b).then(|| median_f32(values[a..b].to_vec()))
}

/// The foreground level at the edge: a straight line fitted to the profile samples whose index
/// lies in `from..to`, evaluated at index `at`. Inside a chrome sphere's rim the reflection
/// sweeps quickly across the surroundings, so the level a few pixels in differs from the level
/// at the edge; a constant level there biases the half-level crossing by a tenth of a pixel,
/// in opposite directions on opposite sides, which moves the centre.
fn extrapolated_level(values: &[f32], from: f64, to: f64, at: f64) -> Option<f32> {
    let (a, b) = (
        from.max(0.0) as usize,
        (to.max(0.0) as usize).min(values.len()),
    );
    if b < a + 3 {
        return None;
    }
    let n = (b - a) as f64;
    let mean_x = (a + b - 1) as f64 / 2.0;
    let mean_y = values[a..b].iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (j, &v) in values[a..b].iter().enumerate() {
        let dx = (a + j) as f64 - mean_x;
        sxy += dx * (v as f64 - mean_y);
        sxx += dx * dx;
    }
    Some((mean_y + sxy / sxx * (at - mean_x)) as f32)
}
