//! Finding ArUco markers in a grayscale image: the first half of ChArUco detection (see
//! [`crate::charuco`]), usable alone for marker-only targets.
//!
//! [`detect_markers`] returns every marker of one dictionary that it can identify, with its
//! id and its four outer corners in the marker's own order, sub-pixel accurate. It is for
//! calibration targets: markers must be printed black-bordered on a light quiet zone (as
//! every ArUco and ChArUco board is) and be at least [`MIN_MARKER_SIDE_PX`] across.
//!
//! The method, stage by stage (OpenCV's, in outline, so boards behave as users expect):
//! 1. **Adaptive threshold.** A pixel is dark when it is darker than its box mean by a
//!    relative margin, at a few window sizes: a relative test does not care about uneven light,
//!    and the window sizes cover thin borders (small markers) and thick ones (close-ups).
//! 2. **Quadrilaterals.** Each 4-connected dark region (a marker's black border with the black
//!    bits that touch it) is reduced to its convex hull, the hull to the quadrilateral of its
//!    farthest points, and kept only if every hull vertex lies on that quadrilateral.
//! 3. **Corner refinement.** The 50 % crossings of the intensity across each side, sampled
//!    along its middle, are fitted with a straight line; the corners are the intersections of
//!    adjacent lines. An edge crossing is unbiased under symmetric blur, where the corner of a
//!    blurred square (what an L-junction refinement would find) is not.
//! 4. **Bits and identity.** The cells are read through the homography of the refined corners
//!    ([`crate::aruco::read_marker`]) and identified in any of the four orientations with at
//!    most the dictionary's correction bits wrong ([`crate::aruco::Dictionary::identify`]).
//! 5. **One answer per marker.** The same marker found at several window sizes, and dark
//!    regions inside a marker that happen to read as one, are reduced to one detection.
//!
//! It does not judge whether markers belong together (a board's layout does that, see
//! [`crate::charuco`]); two markers of one id are both returned.

use nalgebra::{Matrix2, Point2, Vector2};

use crate::GrayImage;
use crate::aruco::{BORDER_CELLS, Dictionary, read_marker};
use crate::stats::upper_median;

/// Smallest marker side the detector looks for, px: below, a 6×6 marker's cells are under
/// 1.5 px and cannot be read reliably anyway.
pub const MIN_MARKER_SIDE_PX: f64 = 12.0;

/// Adaptive threshold windows, px (full width): small ones separate thin borders from the
/// squares next to them, the large one keeps the border of a close-up marker whole.
const THRESHOLD_WINDOWS_PX: [usize; 3] = [7, 17, 33];

/// A pixel is dark when below its window's mean by this fraction of the mean: 10 % is well
/// above sensor noise on a lit board, well below the contrast of ink on paper.
const THRESHOLD_RELATIVE_OFFSET: f32 = 0.1;

/// Largest distance from a hull vertex to the fitted quadrilateral, px, and as a fraction of
/// its shortest side: the hull of dark pixel centres is rounded at the corners by blur.
const QUAD_FIT_MIN_TOLERANCE_PX: f64 = 1.5;
const QUAD_FIT_TOLERANCE_FRACTION: f64 = 0.06;

/// Longest to shortest side of a candidate: beyond, a square is seen at more than ~75°.
const MAX_SIDE_RATIO: f64 = 4.0;

/// Part of each side sampled for the edge fit (its middle), clear of the rounded corners.
const EDGE_SAMPLE_SPAN: (f64, f64) = (0.15, 0.85);

/// Edge samples per pixel of side, and their bounds.
const EDGE_SAMPLES_PER_PX: f64 = 1.0;
const MIN_EDGE_SAMPLES: usize = 6;
const MAX_EDGE_SAMPLES: usize = 60;

/// How far across an edge the intensity profile reaches, as a fraction of a cell (so it stays
/// inside the black border and the quiet zone), and its bounds in px.
const EDGE_REACH_CELL_FRACTION: f64 = 0.6;

/// The hull runs through the centres of the outermost dark pixels, about half a pixel inside
/// the edge: profiles are centred that much further out.
const HULL_INSET_PX: f64 = 0.5;
const MIN_EDGE_REACH_PX: f64 = 1.5;
const MAX_EDGE_REACH_PX: f64 = 8.0;

/// Profile step across an edge, px.
const EDGE_PROFILE_STEP_PX: f64 = 0.25;

/// Least contrast across an edge, as a fraction of its light side: less is no edge.
const MIN_EDGE_CONTRAST: f64 = 0.2;

/// Edge points farther than this from their first line (and than 3× the median distance) are
/// dropped before the final fit: a speck of dirt or the end of a bit on the border.
const EDGE_OUTLIER_PX: f64 = 0.5;

/// Refined corners may move this many cells from the hull's at most: farther, the lines did
/// not come from this quadrilateral's sides.
const MAX_CORNER_SHIFT_CELLS: f64 = 0.6;

/// Two detections whose centres are closer than this fraction of the smaller one's side are
/// the same marker.
const SAME_MARKER_FRACTION: f64 = 0.5;

/// A marker found in an image.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectedMarker {
    /// Id in the dictionary.
    pub id: usize,
    /// Outer corners of the black border, px (pixel centres at integers), in the marker's own
    /// order as printed: top-left, top-right, bottom-right, bottom-left.
    pub corners: [Point2<f64>; 4],
    /// Bits corrected to identify it.
    pub bit_errors: u32,
}

impl DetectedMarker {
    /// Mean of the four corners, px.
    pub fn centre(&self) -> Point2<f64> {
        Point2::from(self.corners.iter().map(|p| p.coords).sum::<Vector2<f64>>() / 4.0)
    }

    /// Shortest side, px.
    pub fn shortest_side_px(&self) -> f64 {
        (0..4)
            .map(|k| (self.corners[(k + 1) % 4] - self.corners[k]).norm())
            .fold(f64::INFINITY, f64::min)
    }
}

/// Finds the markers of `dictionary` in `image` (see the module documentation). The result is
/// ordered by id, then by position; it depends only on the image.
pub fn detect_markers(image: &GrayImage, dictionary: &Dictionary) -> Vec<DetectedMarker> {
    let min_side = MIN_MARKER_SIDE_PX as u32 + 2;
    if image.width < min_side || image.height < min_side {
        return Vec::new();
    }
    let cells = dictionary.marker_size + 2 * BORDER_CELLS;
    let integral = IntegralImage::new(image);
    let mut found: Vec<DetectedMarker> = Vec::new();
    for window in THRESHOLD_WINDOWS_PX {
        let dark = adaptive_threshold(image, &integral, window);
        for region in dark_regions(&dark, image.width as usize, image.height as usize) {
            let Some(quad) = quadrilateral(&region) else {
                continue;
            };
            let Some(refined) = refine_quad(image, &quad, cells) else {
                continue;
            };
            let Some(bits) = read_marker(image, &refined, dictionary) else {
                continue;
            };
            let Some(identified) = dictionary.identify(bits) else {
                continue;
            };
            // The read's first corner is the marker's corner `rotation`.
            let corners =
                std::array::from_fn(|k| refined[(k + 4 - identified.rotation as usize) % 4]);
            found.push(DetectedMarker {
                id: identified.id,
                corners,
                bit_errors: identified.bit_errors,
            });
        }
    }
    one_per_marker(found)
}

/// Keeps one detection per marker: of detections at one place the fewest bit errors (then the
/// first found), and drops detections centred inside a larger one (dark bits inside a marker
/// that happen to read as a marker of their own).
fn one_per_marker(mut found: Vec<DetectedMarker>) -> Vec<DetectedMarker> {
    // Larger first, so a marker is kept before what lies inside it.
    found.sort_by(|a, b| {
        b.shortest_side_px()
            .total_cmp(&a.shortest_side_px())
            .then(a.bit_errors.cmp(&b.bit_errors))
    });
    let mut kept: Vec<DetectedMarker> = Vec::new();
    for marker in found {
        let centre = marker.centre();
        let duplicate = kept.iter_mut().find(|k| {
            let limit = SAME_MARKER_FRACTION * k.shortest_side_px().min(marker.shortest_side_px());
            (k.centre() - centre).norm() < limit
        });
        match duplicate {
            Some(existing) => {
                if marker.bit_errors < existing.bit_errors && marker.id == existing.id {
                    *existing = marker;
                }
            }
            None => {
                if !kept.iter().any(|k| inside(&k.corners, centre)) {
                    kept.push(marker);
                }
            }
        }
    }
    kept.sort_by(|a, b| {
        a.id.cmp(&b.id)
            .then(a.corners[0].x.total_cmp(&b.corners[0].x))
            .then(a.corners[0].y.total_cmp(&b.corners[0].y))
    });
    kept
}

/// Whether `point` lies inside the convex quadrilateral `quad` (either orientation).
fn inside(quad: &[Point2<f64>; 4], point: Point2<f64>) -> bool {
    let sides: Vec<f64> = (0..4)
        .map(|k| cross(quad[(k + 1) % 4] - quad[k], point - quad[k]))
        .collect();
    sides.iter().all(|&s| s > 0.0) || sides.iter().all(|&s| s < 0.0)
}

fn cross(a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Summed-area table, for box means in constant time.
struct IntegralImage {
    width: usize,
    sums: Vec<f64>,
}

impl IntegralImage {
    fn new(image: &GrayImage) -> Self {
        let (width, height) = (image.width as usize, image.height as usize);
        let stride = width + 1;
        let mut sums = vec![0.0; stride * (height + 1)];
        for y in 0..height {
            let mut row = 0.0;
            for x in 0..width {
                row += f64::from(image.pixels[y * width + x]);
                sums[(y + 1) * stride + x + 1] = sums[y * stride + x + 1] + row;
            }
        }
        Self { width, sums }
    }

    /// Mean over the pixels x0..x1, y0..y1 (exclusive ends).
    fn mean(&self, (x0, x1): (usize, usize), (y0, y1): (usize, usize)) -> f32 {
        let stride = self.width + 1;
        let at = |x: usize, y: usize| self.sums[y * stride + x];
        let total = at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0);
        (total / ((x1 - x0) * (y1 - y0)) as f64) as f32
    }
}

/// Dark pixels: below their window's mean by [`THRESHOLD_RELATIVE_OFFSET`] of it.
fn adaptive_threshold(image: &GrayImage, integral: &IntegralImage, window: usize) -> Vec<bool> {
    let (width, height) = (image.width as usize, image.height as usize);
    let half = window / 2;
    let mut dark = vec![false; width * height];
    for y in 0..height {
        let rows = (y.saturating_sub(half), (y + half + 1).min(height));
        for x in 0..width {
            let columns = (x.saturating_sub(half), (x + half + 1).min(width));
            let mean = integral.mean(columns, rows);
            dark[y * width + x] =
                image.pixels[y * width + x] < mean - THRESHOLD_RELATIVE_OFFSET * mean.abs();
        }
    }
    dark
}

/// A dark region's outline: the pixels of it with a light 4-neighbour.
struct Region {
    boundary: Vec<(i64, i64)>,
}

/// The 4-connected dark regions big enough to be a marker and clear of the image's edge (a
/// marker the edge cuts cannot be read).
fn dark_regions(dark: &[bool], width: usize, height: usize) -> Vec<Region> {
    let mut seen = vec![false; dark.len()];
    let mut regions = Vec::new();
    let mut stack = Vec::new();
    for start in 0..dark.len() {
        if !dark[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut boundary = Vec::new();
        let (mut x_min, mut x_max, mut y_min, mut y_max) = (usize::MAX, 0, usize::MAX, 0);
        while let Some(index) = stack.pop() {
            let (x, y) = (index % width, index / width);
            x_min = x_min.min(x);
            x_max = x_max.max(x);
            y_min = y_min.min(y);
            y_max = y_max.max(y);
            let neighbours = [
                (x > 0).then(|| index - 1),
                (x + 1 < width).then(|| index + 1),
                (y > 0).then(|| index - width),
                (y + 1 < height).then(|| index + width),
            ];
            let mut on_boundary = false;
            for neighbour in neighbours {
                match neighbour {
                    Some(n) if dark[n] => {
                        if !seen[n] {
                            seen[n] = true;
                            stack.push(n);
                        }
                    }
                    _ => on_boundary = true,
                }
            }
            if on_boundary {
                boundary.push((x as i64, y as i64));
            }
        }
        let touches_edge = x_min == 0 || y_min == 0 || x_max + 1 == width || y_max + 1 == height;
        let big_enough = (x_max - x_min) as f64 >= MIN_MARKER_SIDE_PX * 0.7
            && (y_max - y_min) as f64 >= MIN_MARKER_SIDE_PX * 0.7;
        if big_enough && !touches_edge {
            regions.push(Region { boundary });
        }
    }
    regions
}

/// The quadrilateral a region's outline is, clockwise in the image (y down); `None` when the
/// outline is not one.
fn quadrilateral(region: &Region) -> Option<[Point2<f64>; 4]> {
    let hull = convex_hull(&region.boundary);
    if hull.len() < 4 {
        return None;
    }
    let points: Vec<Point2<f64>> = hull
        .iter()
        .map(|&(x, y)| Point2::new(x as f64, y as f64))
        .collect();
    // The farthest pair is a diagonal; the farthest points on either side of it the others.
    let (mut a, mut b, mut longest) = (0, 0, 0.0);
    for i in 0..points.len() {
        for j in i + 1..points.len() {
            let d = (points[j] - points[i]).norm_squared();
            if d > longest {
                (a, b, longest) = (i, j, d);
            }
        }
    }
    let diagonal = points[b] - points[a];
    let farthest = |range: &mut dyn Iterator<Item = usize>| {
        range
            .map(|k| (k, cross(diagonal, points[k] - points[a]).abs()))
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .map(|(k, _)| k)
    };
    let c = farthest(&mut (a + 1..b))?;
    let d = farthest(&mut (b + 1..points.len()).chain(0..a))?;
    let mut quad = [points[a], points[c], points[b], points[d]];
    if signed_area(&quad) < 0.0 {
        quad.swap(1, 3);
    }
    let sides: Vec<f64> = (0..4)
        .map(|k| (quad[(k + 1) % 4] - quad[k]).norm())
        .collect();
    let shortest = sides.iter().copied().fold(f64::INFINITY, f64::min);
    let longest_side = sides.iter().copied().fold(0.0, f64::max);
    if shortest < MIN_MARKER_SIDE_PX || longest_side > MAX_SIDE_RATIO * shortest {
        return None;
    }
    // Convex: every turn the same way.
    if !(0..4).all(|k| {
        cross(
            quad[(k + 1) % 4] - quad[k],
            quad[(k + 2) % 4] - quad[(k + 1) % 4],
        ) > 0.0
    }) {
        return None;
    }
    let tolerance = QUAD_FIT_MIN_TOLERANCE_PX.max(QUAD_FIT_TOLERANCE_FRACTION * shortest);
    let on_quad = points.iter().all(|&p| {
        (0..4)
            .map(|k| segment_distance(p, quad[k], quad[(k + 1) % 4]))
            .fold(f64::INFINITY, f64::min)
            <= tolerance
    });
    on_quad.then_some(quad)
}

/// Twice the signed area; positive for clockwise order in an image (y down).
fn signed_area(quad: &[Point2<f64>; 4]) -> f64 {
    (0..4)
        .map(|k| cross(quad[k].coords, quad[(k + 1) % 4].coords))
        .sum()
}

fn segment_distance(p: Point2<f64>, a: Point2<f64>, b: Point2<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Convex hull (Andrew's monotone chain), counter-clockwise in x-right/y-up terms, without
/// collinear points.
fn convex_hull(points: &[(i64, i64)]) -> Vec<(i64, i64)> {
    let mut sorted = points.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() < 3 {
        return sorted;
    }
    let turn = |o: (i64, i64), a: (i64, i64), b: (i64, i64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(i64, i64)> = Vec::with_capacity(2 * sorted.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(i64, i64)>> = if pass == 0 {
            Box::new(sorted.iter())
        } else {
            Box::new(sorted.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && turn(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// A straight line n·x = offset with unit normal n.
#[derive(Debug, Clone, Copy)]
struct Line {
    normal: Vector2<f64>,
    offset: f64,
}

impl Line {
    fn intersect(&self, other: &Line) -> Option<Point2<f64>> {
        let system = Matrix2::new(self.normal.x, self.normal.y, other.normal.x, other.normal.y);
        let solved = system.try_inverse()? * Vector2::new(self.offset, other.offset);
        Some(Point2::from(solved))
    }
}

/// Sub-pixel corners: each side's edge fitted by a line through its intensity crossings, the
/// corners where adjacent lines meet (see the module documentation). `None` when a side shows
/// no clean edge (an occluded or broken border) or the corners move implausibly far.
fn refine_quad(image: &GrayImage, quad: &[Point2<f64>; 4], cells: u32) -> Option<[Point2<f64>; 4]> {
    let mut lines = Vec::with_capacity(4);
    let mut cell_px = f64::INFINITY;
    let side_length = |k: usize| (quad[(k + 1) % 4] - quad[k % 4]).norm();
    for side in 0..4 {
        let (from, to) = (quad[side], quad[(side + 1) % 4]);
        // The border's thickness across this side is set by the sides that meet it.
        let across_px = side_length(side + 1).min(side_length(side + 3)) / cells as f64;
        cell_px = cell_px.min(across_px);
        lines.push(edge_line(image, from, to, across_px)?);
    }
    let mut refined = [Point2::origin(); 4];
    for (k, corner) in refined.iter_mut().enumerate() {
        *corner = lines[(k + 3) % 4].intersect(&lines[k])?;
        if (*corner - quad[k]).norm() > MAX_CORNER_SHIFT_CELLS * cell_px + 1.0 {
            return None;
        }
    }
    Some(refined)
}

/// The line of the dark-to-light edge along the side `from`→`to` of a clockwise quadrilateral
/// (the dark border inside, to the right of the direction of travel in an image).
fn edge_line(image: &GrayImage, from: Point2<f64>, to: Point2<f64>, cell_px: f64) -> Option<Line> {
    let length = (to - from).norm();
    let along = (to - from) / length;
    // Clockwise with y down: the outside is to the left of travel, i.e. (dy, −dx).
    let outward = Vector2::new(along.y, -along.x);
    let reach = (EDGE_REACH_CELL_FRACTION * cell_px).clamp(MIN_EDGE_REACH_PX, MAX_EDGE_REACH_PX);
    let steps = (2.0 * reach / EDGE_PROFILE_STEP_PX).round() as usize;
    let count = ((length * EDGE_SAMPLES_PER_PX) as usize).clamp(MIN_EDGE_SAMPLES, MAX_EDGE_SAMPLES);
    let mut points = Vec::with_capacity(count);
    let mut profile = vec![0.0f64; steps + 1];
    for sample in 0..count {
        let t = EDGE_SAMPLE_SPAN.0
            + (EDGE_SAMPLE_SPAN.1 - EDGE_SAMPLE_SPAN.0) * (sample as f64 + 0.5) / count as f64;
        let base = from + (to - from) * t;
        for (k, value) in profile.iter_mut().enumerate() {
            let offset = HULL_INSET_PX - reach + k as f64 * EDGE_PROFILE_STEP_PX;
            let p = base + outward * offset;
            // Three samples along the edge average the noise without blurring across it.
            *value = [-0.5, 0.0, 0.5]
                .iter()
                .map(|&s| f64::from(image.sample(p.x + along.x * s, p.y + along.y * s)))
                .sum::<f64>()
                / 3.0;
        }
        if let Some(offset) = crossing(&profile, reach) {
            points.push(base + outward * (offset + HULL_INSET_PX));
        }
    }
    fit_line(&points, count / 2)
}

/// Where a dark-inside, light-outside profile crosses midway between its extremes, as an
/// offset from its middle, px; `None` without enough contrast or when it is light inside.
fn crossing(profile: &[f64], reach: f64) -> Option<f64> {
    let (low, high) = profile
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if !(high > 0.0 && high - low >= MIN_EDGE_CONTRAST * high) {
        return None;
    }
    let middle = (low + high) / 2.0;
    // Inside must be dark and outside light, or this is not the border's outer edge.
    let (first, last) = (profile[0], profile[profile.len() - 1]);
    if !(first < middle && last > middle) {
        return None;
    }
    let k = profile
        .windows(2)
        .position(|w| w[0] < middle && w[1] >= middle)?;
    let fraction = (middle - profile[k]) / (profile[k + 1] - profile[k]);
    Some(-reach + (k as f64 + fraction) * EDGE_PROFILE_STEP_PX)
}

/// Total-least-squares line through `points`, refitted once without the outliers; `None`
/// with fewer than `min_points` left.
fn fit_line(points: &[Point2<f64>], min_points: usize) -> Option<Line> {
    let first = fit_line_once(points)?;
    let mut distances: Vec<f64> = points
        .iter()
        .map(|p| (first.normal.dot(&p.coords) - first.offset).abs())
        .collect();
    let limit = (3.0 * upper_median(&mut distances.clone())).max(EDGE_OUTLIER_PX);
    let kept: Vec<Point2<f64>> = points
        .iter()
        .zip(distances.drain(..))
        .filter(|(_, d)| *d <= limit)
        .map(|(p, _)| *p)
        .collect();
    if kept.len() < min_points.max(2) {
        return None;
    }
    fit_line_once(&kept)
}

fn fit_line_once(points: &[Point2<f64>]) -> Option<Line> {
    if points.len() < 2 {
        return None;
    }
    let count = points.len() as f64;
    let centroid = points.iter().map(|p| p.coords).sum::<Vector2<f64>>() / count;
    let mut scatter = Matrix2::<f64>::zeros();
    for p in points {
        let d = p.coords - centroid;
        scatter += d * d.transpose();
    }
    let eigen = scatter.symmetric_eigen();
    let smallest = if eigen.eigenvalues[0] <= eigen.eigenvalues[1] {
        0
    } else {
        1
    };
    let normal: Vector2<f64> = eigen.eigenvectors.column(smallest).into_owned();
    if normal.norm() <= 0.5 || normal.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(Line {
        normal,
        offset: normal.dot(&centroid),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hull_of_a_square_outline_is_its_four_corners() {
        let mut outline = Vec::new();
        for k in 0..=20 {
            outline.extend([(k, 0), (k, 20), (0, k), (20, k)]);
        }
        let mut hull = convex_hull(&outline);
        hull.sort_unstable();
        assert_eq!(hull, vec![(0, 0), (0, 20), (20, 0), (20, 20)]);
        let quad = quadrilateral(&Region { boundary: outline }).unwrap();
        assert!(signed_area(&quad) > 0.0);
    }

    #[test]
    fn an_l_shaped_outline_is_not_a_quadrilateral() {
        let mut outline = Vec::new();
        for k in 0..=30 {
            outline.extend([(k, 0), (0, k)]);
        }
        for k in 0..=15 {
            outline.extend([(30, k), (k, 30), (15 + k, 15), (15, 15 + k)]);
        }
        assert_eq!(quadrilateral(&Region { boundary: outline }), None);
    }

    #[test]
    fn a_blurred_edge_is_found_at_its_half_way_crossing() {
        // Light for x > 10.3, dark below, blurred by a ramp of ±1 px.
        let (width, height) = (24u32, 24u32);
        let pixels = (0..width * height)
            .map(|i| {
                let x = (i % width) as f64;
                (0.1 + 0.8 * ((x - 10.3 + 1.0) / 2.0).clamp(0.0, 1.0)) as f32
            })
            .collect();
        let image = GrayImage::new(width, height, pixels);
        // Travelling down the edge, the outside (left of travel in y-down terms) is +x.
        let line = edge_line(&image, Point2::new(10.0, 3.0), Point2::new(10.0, 20.0), 3.0).unwrap();
        let x = line.offset / line.normal.x;
        assert!((x - 10.3).abs() < 0.02, "edge at {x}");
    }
}
