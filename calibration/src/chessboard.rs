//! Chessboard detection for camera calibration, written here so the crate needs no OpenCV.
//!
//! [`detect_chessboard`] finds the inner corners of a printed chessboard of a known pattern
//! (e.g. 9×6 inner corners) and returns them sub-pixel accurate, in the board convention the
//! simulator renders and Zhang's calibration expects. It is for calibration targets only: it
//! finds one board per image and refuses anything it cannot order with certainty.
//!
//! The method, stage by stage:
//! 1. **Corner candidates.** On a lightly smoothed copy of the image, a saddle response
//!    `√(−det H)` (H the Hessian) peaks at X-junctions and is zero on straight edges and blobs;
//!    it is linear in local contrast, so a 3:1 illumination gradient only scales it by 3.
//!    Local maxima above a fraction of the strongest one are kept.
//! 2. **X-junction test.** A ring of samples around each candidate must show exactly two dark
//!    and two light arcs whose four boundaries lie on two straight lines through the candidate
//!    (so L- and T-junctions at the board's outline, occluder edges and texture drop out). The
//!    two lines are the board's edges through that corner, i.e. the directions to its grid
//!    neighbours.
//! 3. **Structure recovery.** From a seed whose four neighbours lie along its own edge lines, a
//!    grid grows cell by cell: each empty cell's position is predicted by a homography fitted
//!    to the placed corners within two cells, the nearest candidate within a third of the local
//!    spacing is accepted if the step to it runs along both corners' edge lines, and where no
//!    candidate was detected (a weak corner) the prediction itself is refined and tested.
//!    Every corner that joins must also continue the board's colours: two dark squares facing
//!    each other and two light ones, the dark pair on the diagonal the alternation predicts
//!    (so a junction beyond the board's edge — margin, frame, background — cannot join).
//!    Growth may run past the pattern: stray X-junctions beside a real board (a hand, a
//!    clipboard, a monitor showing a board) are cut away when exactly one pattern-sized window
//!    of the grid is complete and no run of corners outside it is long enough to be a row of
//!    a larger board. Anything else (occlusion, cropping, another pattern) is an error, never
//!    a partial answer; a board that runs out of the image says so.
//! 4. **Ordering.** The grid's axes are assigned to the pattern by their lengths (which is why
//!    square patterns are refused), made right-handed in the image, and of the two orderings
//!    180° apart, the one whose corner 0 has the dark outer diagonal square is chosen by
//!    comparing the diagonal and anti-diagonal squares at every corner (a local comparison, so
//!    uneven light does not matter; every corner must agree or the board is refused).
//! 5. **Sub-pixel refinement.** The gradient-orthogonality iteration (OpenCV's `cornerSubPix`
//!    idea): the corner is where every gradient in a window is orthogonal to the vector from
//!    the corner to its pixel. An X-junction blurred by any symmetric kernel stays point
//!    symmetric about the corner, so this fixed point is unbiased under blur and perspective.
//!
//! # Board convention
//! Corner (c, r) lies at board (c·s, r·s, 0); the camera sees the printed face from board −z,
//! so a frontal view shows +x to the right and +y down. The square diagonally outside corner 0
//! (x∈[−s,0], y∈[−s,0]) is dark and colours alternate. Detected corners are indexed
//! `r·columns + c`, with c along board +x, the order right-handed in the image (x right,
//! y down), and corner 0 the end whose outer diagonal square is dark.
//!
//! When `columns + rows` is even, the two ends look alike (both outer diagonal squares are
//! dark), so the detector picks the ordering whose corner 0 is nearest the image's top-left.
//! Such patterns cannot give an order that is consistent across views of a turning board;
//! use a pattern with an odd sum (9×6, 7×4, …) for anything that relates views.
//!
//! # Measured
//! On OpenCV's 26 sample photographs (`tests/real_photographs.rs`) every board is found and
//! the corners differ from OpenCV's `cornerSubPix` by 0.15 px RMS while fitting one camera
//! better than OpenCV's do. On rendered boards (the `stress_*` tests, which print a table per
//! condition) tilts to 60°, blur σ 2.5 px, noise σ 0.06, 4:1 light and clutter are all found
//! with corner errors of 0.01–0.06 px RMS.
//!
//! # Limits
//! Squares must be at least about 8 px across in the image (also along a foreshortened axis);
//! the ring test and the refinement window assume it.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::f64::consts::{PI, TAU};
use std::fmt;
use std::str::FromStr;

use nalgebra::{Matrix3, Point2, Point3, Vector2, Vector3};
use thiserror::Error;

use crate::GrayImage;
use crate::geometry::{apply, view_homography};
use crate::image::gaussian_blur;
use crate::stats::upper_median;

/// Fewest inner corners along either side of a pattern: below three, a side has no interior
/// corner and the grid's spacing cannot be checked.
pub const MIN_CORNERS_PER_SIDE: u32 = 3;

/// Smoothing before the saddle response, px: suppresses sensor noise and pixel-scale texture
/// while leaving squares of 8 px and more well separated.
const RESPONSE_SMOOTHING_SIGMA_PX: f64 = 1.5;
/// Candidates are local maxima within this radius, px: closer than this, two corners would
/// be less than one smallest square apart.
const PEAK_SUPPRESSION_RADIUS_PX: i64 = 3;
/// A candidate's response must reach this fraction of the image's strongest: corners in the
/// dark third of a 3:1 light gradient, blurred, still reach ~0.3 of the brightest.
const RESPONSE_THRESHOLD_FRACTION: f32 = 0.05;
/// At most this many candidates (strongest first) enter the X-junction test: a 9×6 board
/// has 54, so this is only a bound on cluttered images.
const MAX_CANDIDATES: usize = 6000;
/// Pixels from the image border where no candidate is taken: the ring test needs room.
const CANDIDATE_BORDER_PX: usize = 8;

/// Ring radii of the X-junction test, px, tried in order: the small ring fits the smallest
/// (foreshortened) squares, the larger one survives heavy blur.
const RING_RADII_PX: [f64; 2] = [3.5, 5.5];
/// Samples around the ring: ~0.7 px apart at the small radius.
const RING_SAMPLES: usize = 32;
/// A ring value changes class only past this fraction of the ring's amplitude from the
/// midrange, so noise near an edge does not count as extra arcs.
const RING_HYSTERESIS_FRACTION: f64 = 0.15;
/// Least Michelson contrast (max−min)/(max+min) on the ring: a printed board gives ~0.8;
/// faint texture, shading and noise stay below.
const RING_MIN_CONTRAST: f64 = 0.2;
/// The arcs' boundaries must be opposite within this angle (two straight edges through the
/// corner); also the tolerance for a grid step to run along a corner's edge line.
const EDGE_ANGLE_TOLERANCE_RAD: f64 = 0.35;
/// The two edge lines must differ by at least this angle: a 50° tilt leaves ~55°.
const MIN_EDGE_SEPARATION_RAD: f64 = 0.4;

/// Grid neighbours closer than this are not two corners of one board, px.
const MIN_SPACING_PX: f64 = 6.0;
/// A predicted corner accepts a candidate within this fraction of the local spacing.
const SEARCH_RADIUS_FRACTION: f64 = 0.35;
/// Opposite seed neighbours may differ in distance by at most this ratio (perspective).
const MAX_SEED_STEP_RATIO: f64 = 1.6;
/// Seeds tried (strongest candidates first) before giving up on an image.
const MAX_SEEDS: usize = 300;
/// A grid may grow to this many times the pattern's longer side before growth stops: corners
/// beyond the pattern (clutter at the board's edge, a larger board) must be seen to be told
/// apart from the board, but growth need not follow them across the whole image.
const GROWTH_LIMIT_FACTOR: u32 = 2;
/// Corners outside the pattern-sized window, along any one line parallel to a window side,
/// must be fewer than this fraction of that side: more, and they are a row of a larger board
/// rather than a few stray X-junctions in the clutter beside it.
const MAX_STRAY_LINE_FRACTION: f64 = 0.5;

/// Where the four squares around a corner are sampled, as fractions of the local grid
/// spacing along the bisectors of its edge lines: beyond the blurred edges near the corner,
/// and inside even a foreshortened outer square (whose centre lies at ≈0.7).
const SQUARE_SAMPLE_DISTANCES: [f64; 3] = [0.25, 0.35, 0.45];
/// The two squares of one colour around a corner must be separated from the two of the other
/// colour by at least this fraction of the colours' mean difference: a true inner corner
/// has four board squares (≈0.9 even under a 3:1 light gradient), while a junction beyond the
/// board's edge has margin or background in two of them (≈0).
const MIN_SQUARE_GAP_FRACTION: f64 = 0.5;
/// The two squares of one colour must agree within this fraction of the colours' mean
/// difference: a 4:1 light gradient leaves ≈0.2 between opposite squares, while the outer
/// corner of a square at the board's edge has margin, and beyond it the frame or background,
/// where one of a pair's squares should be.
const MAX_SQUARE_PAIR_SPREAD_FRACTION: f64 = 0.3;

/// Refinement window half-size as a fraction of the local spacing: the window then holds the
/// corner's own four edges and, blurred, barely touches its neighbours' edges.
const REFINE_WINDOW_FRACTION: f64 = 0.5;
/// Refinement window half-size bounds, px.
const MIN_REFINE_HALF_WINDOW_PX: i64 = 4;
const MAX_REFINE_HALF_WINDOW_PX: i64 = 18;
/// Iterations of the gradient-orthogonality refinement; it converges in a handful.
const REFINE_MAX_ITERATIONS: usize = 50;
/// The refinement stops once a step is shorter than this, px.
const REFINE_CONVERGED_STEP_PX: f64 = 1e-4;
/// An unconverged refinement is still accepted if its last step was below this, px (noise
/// can make the fixed point wobble at that level).
const REFINE_ACCEPTED_STEP_PX: f64 = 1e-2;
/// The gradient structure tensor must have λmin/λmax above roughly this (as det/trace²):
/// below, the window holds one edge or none, not a corner.
const REFINE_MIN_CONDITION: f64 = 0.02;
/// A refined corner may lie at most this fraction of the local spacing from its coarse
/// position; further, it ran off to another feature.
const MAX_REFINE_DRIFT_FRACTION: f64 = 0.25;

/// Offset (in grid steps along each axis) of the samples that tell a corner's diagonal squares
/// from its anti-diagonal ones: half-way to the squares' centres, clear of blurred edges.
const PARITY_SAMPLE_OFFSET: f64 = 0.25;
/// A corner whose diagonal/anti-diagonal contrast is below this fraction of the board's
/// median does not vote on the ordering.
const PARITY_UNDECIDED_FRACTION: f64 = 0.2;

/// Inner-corner pattern, e.g. 9×6: `columns` corners along board x, `rows` along board y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChessboardPattern {
    /// Inner corners along board x.
    pub columns: u32,
    /// Inner corners along board y.
    pub rows: u32,
}

impl ChessboardPattern {
    /// A pattern of `columns × rows` inner corners. Refuses sides below
    /// [`MIN_CORNERS_PER_SIDE`], and square patterns, whose 90° rotations look alike so the
    /// detector could not tell columns from rows.
    pub fn new(columns: u32, rows: u32) -> Result<Self, ChessboardError> {
        let bad = |reason: &str| ChessboardError::BadPattern {
            pattern: format!("{columns}x{rows}"),
            reason: reason.to_string(),
        };
        if columns < MIN_CORNERS_PER_SIDE || rows < MIN_CORNERS_PER_SIDE {
            return Err(bad(&format!(
                "each side needs at least {MIN_CORNERS_PER_SIDE} inner corners"
            )));
        }
        if columns == rows {
            return Err(bad(
                "columns and rows must differ: a square pattern looks the same turned by 90°",
            ));
        }
        Ok(Self { columns, rows })
    }

    /// Number of inner corners, `columns · rows`.
    pub fn corner_count(&self) -> usize {
        self.columns as usize * self.rows as usize
    }

    /// Board-frame corner positions, mm: corner (c, r) at (c·square, r·square, 0), index
    /// r·columns + c — the order [`detect_chessboard`] returns.
    pub fn board_points(&self, square_mm: f64) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|r| {
                (0..self.columns)
                    .map(move |c| Point3::new(c as f64 * square_mm, r as f64 * square_mm, 0.0))
            })
            .collect()
    }
}

impl fmt::Display for ChessboardPattern {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.columns, self.rows)
    }
}

impl FromStr for ChessboardPattern {
    type Err = ChessboardError;

    /// Parses `"9x6"` or `"9×6"` (inner corners, columns first; `X` and spaces allowed).
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || ChessboardError::BadPattern {
            pattern: text.to_string(),
            reason: "expected inner corners as COLUMNSxROWS, e.g. 9x6 or 9×6".to_string(),
        };
        let (columns, rows) = text.split_once(['x', 'X', '×']).ok_or_else(bad)?;
        let columns = columns.trim().parse::<u32>().map_err(|_| bad())?;
        let rows = rows.trim().parse::<u32>().map_err(|_| bad())?;
        Self::new(columns, rows)
    }
}

/// Why no chessboard came out of an image.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ChessboardError {
    /// The pattern itself is unusable (or did not parse).
    #[error("bad chessboard pattern {pattern:?}: {reason}")]
    BadPattern {
        /// The pattern as given.
        pattern: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The image cannot hold a board at all.
    #[error("image {width}×{height} px is too small to hold a chessboard")]
    ImageTooSmall {
        /// Image width, px.
        width: u32,
        /// Image height, px.
        height: u32,
    },
    /// No corners formed even the smallest piece of a grid.
    #[error("no chessboard found: {candidates} corner candidates, none with four grid neighbours")]
    NoBoardFound {
        /// X-junction candidates in the image.
        candidates: usize,
    },
    /// A grid was found but it is smaller than the pattern or has holes: the board is
    /// occluded, cropped by the image edge, too dark or blurred in places, or a smaller board.
    #[error(
        "found {found} of the {expected} corners of the {pattern} chessboard{}",
        if *cut_by_image_edge {
            ": the board runs out of the image, keep all of it in view"
        } else {
            " (occluded, too dark or blurred in places, or a smaller board)"
        }
    )]
    Incomplete {
        /// Most corners of the grid found that fit in one pattern-sized window.
        found: usize,
        /// `pattern.corner_count()`.
        expected: usize,
        /// The pattern looked for.
        pattern: ChessboardPattern,
        /// Corners missing from the grid would lie outside the image (or too near its edge
        /// to be tested): the board is cropped, not occluded.
        cut_by_image_edge: bool,
    },
    /// A grid larger than the pattern was found: more than one pattern-sized window of it is
    /// complete, or rows of corners run on beyond the one that is — a larger board (or a
    /// pattern given wrongly), which could not be ordered with certainty.
    #[error(
        "found a {found_columns}×{found_rows} corner grid, larger than the {pattern} pattern \
         (a larger board, or the pattern given wrongly?)"
    )]
    WrongGrid {
        /// Extent of the grid found along its first axis.
        found_columns: u32,
        /// Extent along its second axis.
        found_rows: u32,
        /// The pattern looked for.
        pattern: ChessboardPattern,
    },
    /// The grid's square colours do not fix its order.
    #[error("chessboard order is ambiguous: {reason}")]
    Ambiguous {
        /// What did not fit.
        reason: String,
    },
    /// A corner of an otherwise complete grid would not refine to sub-pixel accuracy.
    #[error(
        "sub-pixel refinement failed at chessboard corner (column {column}, row {row}): {reason}"
    )]
    RefinementFailed {
        /// Corner column c.
        column: u32,
        /// Corner row r.
        row: u32,
        /// What went wrong.
        reason: &'static str,
    },
}

/// The corners of one detected board.
#[derive(Debug, Clone, PartialEq)]
pub struct ChessboardDetection {
    /// Image positions of the inner corners, px (pixel centres at integers), index
    /// `r·columns + c` as in [`ChessboardPattern::board_points`].
    pub corners: Vec<Point2<f64>>,
    /// Mean over corners of the refinement residual, px: the gradient-weighted RMS distance
    /// between the refined corner and the edge lines through its window's pixels. It measures
    /// how wide the edges are: about 1.3 px on a sharp image (the detector's own 1.5 px
    /// smoothing), more with defocus, motion blur or noise, so a view whose value stands out
    /// from its siblings' is worth a look before it enters a calibration.
    pub refinement_residual_px: f64,
    /// Weakest corner's Michelson contrast on the X-junction ring (0–1): how well lit and
    /// focused the worst part of the board is.
    pub min_corner_contrast: f64,
}

/// Finds the `pattern` chessboard in `image` and returns its inner corners in the board
/// convention (see the module documentation), sub-pixel accurate.
///
/// A board that is not found whole — occluded, cropped, of another pattern — is an error,
/// never a partial or possibly mis-ordered answer. The result depends only on the image.
/// A 1920×1080 image takes about 0.15 s in a release build (one core, shared machine).
pub fn detect_chessboard(
    image: &GrayImage,
    pattern: ChessboardPattern,
) -> Result<ChessboardDetection, ChessboardError> {
    let pattern = ChessboardPattern::new(pattern.columns, pattern.rows)?;
    let min_side = (2 * CANDIDATE_BORDER_PX + 3 * MIN_SPACING_PX as usize) as u32;
    if image.width < min_side || image.height < min_side {
        return Err(ChessboardError::ImageTooSmall {
            width: image.width,
            height: image.height,
        });
    }
    let smoothed = gaussian_blur(image, RESPONSE_SMOOTHING_SIGMA_PX);
    let response = saddle_response(&smoothed);
    let candidates: Vec<Candidate> = response_peaks(&response, image.width, image.height)
        .into_iter()
        .filter_map(|peak| {
            let junction = x_junction(image, peak.position)?;
            Some(Candidate {
                position: peak.position,
                junction,
            })
        })
        .collect();
    let candidate_count = candidates.len();
    let mut detector = GridDetector::new(image, &smoothed, candidates);

    let growth_limit = GROWTH_LIMIT_FACTOR * pattern.columns.max(pattern.rows);
    let mut seeded = HashSet::new();
    let mut best_partial: Option<(Grid, Window)> = None;
    let mut too_large: Option<(u32, u32)> = None;
    for seed in 0..candidate_count.min(MAX_SEEDS) {
        if seeded.contains(&seed) {
            continue;
        }
        let Some(mut grid) = detector.seed_grid(seed) else {
            continue;
        };
        detector.grow(&mut grid, growth_limit);
        // Every corner of this grid would grow the same grid again.
        seeded.extend(grid.cells.values().copied());
        match grid.fit_pattern(pattern) {
            PatternFit::Board(board) => return detector.finish(&board, pattern),
            PatternFit::LargerBoard => too_large = too_large.or(Some(grid.extent())),
            PatternFit::Partial(window) => {
                if best_partial
                    .as_ref()
                    .is_none_or(|(_, best)| window.filled > best.filled)
                {
                    best_partial = Some((grid, window));
                }
            }
        }
    }
    if let Some((found_columns, found_rows)) = too_large {
        return Err(ChessboardError::WrongGrid {
            found_columns,
            found_rows,
            pattern,
        });
    }
    Err(match best_partial {
        None => ChessboardError::NoBoardFound {
            candidates: candidate_count,
        },
        Some((grid, window)) => {
            let cut = detector.runs_out_of_image(&grid, &window);
            ChessboardError::Incomplete {
                found: window.filled,
                expected: pattern.corner_count(),
                pattern,
                cut_by_image_edge: cut,
            }
        }
    })
}

/// `√(−det H)` where the Hessian's determinant is negative (a saddle), else 0.
fn saddle_response(smoothed: &GrayImage) -> Vec<f32> {
    let (width, height) = (smoothed.width as usize, smoothed.height as usize);
    let pixels = &smoothed.pixels;
    let mut response = vec![0.0f32; width * height];
    for y in 1..height - 1 {
        for x in 1..width - 1 {
            let at = |dx: isize, dy: isize| {
                pixels[(y as isize + dy) as usize * width + (x as isize + dx) as usize]
            };
            let centre = at(0, 0);
            let ixx = at(1, 0) - 2.0 * centre + at(-1, 0);
            let iyy = at(0, 1) - 2.0 * centre + at(0, -1);
            let ixy = (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1)) * 0.25;
            let det = ixx * iyy - ixy * ixy;
            if det < 0.0 {
                response[y * width + x] = (-det).sqrt();
            }
        }
    }
    response
}

/// A local maximum of the saddle response.
struct Peak {
    position: Point2<f64>,
    response: f32,
}

/// Local maxima of the response above the threshold, strongest first, with the position
/// refined by a parabola through the 3×3 neighbourhood.
fn response_peaks(response: &[f32], width: u32, height: u32) -> Vec<Peak> {
    let (width, height) = (width as usize, height as usize);
    let strongest = response.iter().copied().fold(0.0f32, f32::max);
    if strongest <= 0.0 {
        return Vec::new();
    }
    let threshold = strongest * RESPONSE_THRESHOLD_FRACTION;
    let radius = PEAK_SUPPRESSION_RADIUS_PX as isize;
    let mut peaks = Vec::new();
    for y in CANDIDATE_BORDER_PX..height - CANDIDATE_BORDER_PX {
        for x in CANDIDATE_BORDER_PX..width - CANDIDATE_BORDER_PX {
            let value = response[y * width + x];
            if value < threshold {
                continue;
            }
            let at = |dx: isize, dy: isize| {
                response[(y as isize + dy) as usize * width + (x as isize + dx) as usize]
            };
            // Ties go to the first pixel in raster order, so a plateau yields one peak.
            let is_maximum = (-radius..=radius).all(|dy| {
                (-radius..=radius).all(|dx| {
                    let other = at(dx, dy);
                    let earlier = (dy, dx) < (0, 0);
                    other < value || (other == value && !earlier)
                })
            });
            if !is_maximum {
                continue;
            }
            let offset = |minus: f32, plus: f32| {
                let curvature = minus - 2.0 * value + plus;
                if curvature < 0.0 {
                    (0.5 * (minus - plus) / curvature).clamp(-0.5, 0.5) as f64
                } else {
                    0.0
                }
            };
            peaks.push(Peak {
                position: Point2::new(
                    x as f64 + offset(at(-1, 0), at(1, 0)),
                    y as f64 + offset(at(0, -1), at(0, 1)),
                ),
                response: value,
            });
        }
    }
    // Stable sort: equal responses keep raster order, so the result is deterministic.
    peaks.sort_by(|a, b| b.response.total_cmp(&a.response));
    peaks.truncate(MAX_CANDIDATES);
    peaks
}

/// What the ring test learnt about an X-junction.
#[derive(Debug, Clone, Copy)]
struct XJunction {
    /// Directions of the two edge lines through the corner, radians in [0, π).
    line_angles_rad: [f64; 2],
    /// Michelson contrast on the ring.
    contrast: f64,
}

impl XJunction {
    /// Whether `step` runs along one of the corner's edge lines.
    fn has_edge_along(&self, step: Vector2<f64>) -> bool {
        let angle = step.y.atan2(step.x);
        self.line_angles_rad
            .iter()
            .any(|&line| line_angle_difference(angle, line) < EDGE_ANGLE_TOLERANCE_RAD)
    }
}

/// Angle between two undirected lines, radians in [0, π/2].
fn line_angle_difference(a: f64, b: f64) -> f64 {
    let difference = (a - b).rem_euclid(PI);
    difference.min(PI - difference)
}

/// The X-junction test at the first ring radius that passes.
fn x_junction(image: &GrayImage, centre: Point2<f64>) -> Option<XJunction> {
    RING_RADII_PX
        .iter()
        .find_map(|&radius| x_junction_on_ring(image, centre, radius))
}

/// Two dark and two light arcs on a ring around `centre`, bounded by two straight lines
/// through it.
fn x_junction_on_ring(image: &GrayImage, centre: Point2<f64>, radius: f64) -> Option<XJunction> {
    let step = TAU / RING_SAMPLES as f64;
    let raw: [f64; RING_SAMPLES] = std::array::from_fn(|k| {
        let angle = k as f64 * step;
        image.sample(
            centre.x + radius * angle.cos(),
            centre.y + radius * angle.sin(),
        ) as f64
    });
    // A [1 2 1] smoothing along the ring tames noise without moving the arcs' boundaries.
    let ring: [f64; RING_SAMPLES] = std::array::from_fn(|k| {
        let previous = raw[(k + RING_SAMPLES - 1) % RING_SAMPLES];
        let next = raw[(k + 1) % RING_SAMPLES];
        (previous + 2.0 * raw[k] + next) / 4.0
    });
    let (low, high) = ring
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let amplitude = high - low;
    let contrast = amplitude / (high.abs() + low.abs()).max(f64::MIN_POSITIVE);
    if !(high > 0.0 && contrast >= RING_MIN_CONTRAST) {
        return None;
    }
    let midrange = (high + low) / 2.0;
    let hysteresis = RING_HYSTERESIS_FRACTION * amplitude;
    let offset: [f64; RING_SAMPLES] = std::array::from_fn(|k| ring[k] - midrange);
    let start = (0..RING_SAMPLES).find(|&k| offset[k].abs() > hysteresis)?;

    let mut state = offset[start].signum();
    let mut last_on_side = start;
    let mut boundaries = Vec::with_capacity(4);
    for walked in 1..=RING_SAMPLES {
        let k = (start + walked) % RING_SAMPLES;
        if offset[k] * state > 0.0 {
            last_on_side = k;
        } else if offset[k].abs() > hysteresis {
            // The arc changed: its boundary is the last zero crossing before this sample.
            let next = (last_on_side + 1) % RING_SAMPLES;
            let fraction = offset[last_on_side] / (offset[last_on_side] - offset[next]);
            boundaries.push(((last_on_side as f64 + fraction) * step).rem_euclid(TAU));
            if boundaries.len() > 4 {
                return None;
            }
            state = -state;
            last_on_side = k;
        }
    }
    if boundaries.len() != 4 {
        return None;
    }
    boundaries.sort_by(f64::total_cmp);
    // How far b misses being exactly opposite a, radians in [−π, π).
    let opposite = |a: f64, b: f64| (b - a).rem_euclid(TAU) - PI;
    let first_miss = opposite(boundaries[0], boundaries[2]);
    let second_miss = opposite(boundaries[1], boundaries[3]);
    if first_miss.abs() > EDGE_ANGLE_TOLERANCE_RAD || second_miss.abs() > EDGE_ANGLE_TOLERANCE_RAD {
        return None;
    }
    let line_angles_rad = [
        (boundaries[0] + first_miss / 2.0).rem_euclid(PI),
        (boundaries[1] + second_miss / 2.0).rem_euclid(PI),
    ];
    if line_angle_difference(line_angles_rad[0], line_angles_rad[1]) < MIN_EDGE_SEPARATION_RAD {
        return None;
    }
    Some(XJunction {
        line_angles_rad,
        contrast,
    })
}

/// A corner candidate that passed the X-junction test.
#[derive(Debug, Clone)]
struct Candidate {
    /// Coarse image position, px.
    position: Point2<f64>,
    junction: XJunction,
}

/// A sub-pixel corner.
pub(crate) struct RefinedCorner {
    pub(crate) position: Point2<f64>,
    pub(crate) residual_px: f64,
}

/// Refinement window half-size for a local corner spacing, px.
fn refine_half_window(spacing_px: f64) -> i64 {
    ((spacing_px * REFINE_WINDOW_FRACTION).floor() as i64)
        .clamp(MIN_REFINE_HALF_WINDOW_PX, MAX_REFINE_HALF_WINDOW_PX)
}

/// Gradient-orthogonality refinement: the corner q minimises Σ w(pᵢ − q) (gᵢ·(q − pᵢ))² over
/// the pixels pᵢ around it with gradients gᵢ, re-weighting around q until it stops moving.
/// `None` when the window does not hold a corner (an edge or a flat patch) or the iteration
/// runs away.
///
/// Why it is unbiased: an X-junction, blurred by any symmetric kernel, is point symmetric about
/// its corner, so at the true corner the weighted sum vanishes as an integral. The sum runs
/// over whole pixels (no resampling, whose bilinear kernel is lopsided at fractional shifts)
/// with a Gaussian weight that fades to ~1 % at the window's edge, so on a smooth image the
/// pixel sum equals that integral to far below 0.01 px. Uneven light breaks the symmetry
/// (a brightness slope adds an even part to the gradients), so each iteration first divides
/// the image by the light slope estimated around the current corner, see [`light_slope`];
/// at the true corner that estimate is exact, so the true corner stays the fixed point.
pub(crate) fn refine_corner(
    image: &GrayImage,
    start: Point2<f64>,
    spacing_px: f64,
) -> Option<RefinedCorner> {
    let half_window = refine_half_window(spacing_px);
    let weight_sigma = half_window as f64 / 3.0;
    let weight_scale = 2.0 * weight_sigma * weight_sigma;
    let mut corner = start;
    for iteration in 0..REFINE_MAX_ITERATIONS {
        let slope = light_slope(image, corner, half_window, weight_scale);
        let light = |x: i64, y: i64| {
            1.0 + slope.dot(&Vector2::new(x as f64 - corner.x, y as f64 - corner.y))
        };
        let value = |x: i64, y: i64| image.get(x, y) as f64 / light(x, y);
        let gradient = |x: i64, y: i64| {
            Vector2::new(
                (value(x + 1, y) - value(x - 1, y)) / 2.0,
                (value(x, y + 1) - value(x, y - 1)) / 2.0,
            )
        };
        let (centre_x, centre_y) = (corner.x.round() as i64, corner.y.round() as i64);
        let mut structure = nalgebra::Matrix2::<f64>::zeros();
        let mut pull = Vector2::<f64>::zeros();
        let mut samples =
            Vec::with_capacity(((2 * half_window + 1) * (2 * half_window + 1)) as usize);
        for y in centre_y - half_window..=centre_y + half_window {
            for x in centre_x - half_window..=centre_x + half_window {
                let offset = Vector2::new(x as f64 - corner.x, y as f64 - corner.y);
                let weight = (-offset.norm_squared() / weight_scale).exp();
                let g = gradient(x, y);
                let outer = weight * g * g.transpose();
                structure += outer;
                pull += outer * offset;
                samples.push((weight, g, offset));
            }
        }
        let det = structure.determinant();
        let trace = structure.trace();
        if !(trace > 0.0 && det > REFINE_MIN_CONDITION * trace * trace) {
            return None;
        }
        let shift = structure.try_inverse()? * pull;
        if shift.norm() > half_window as f64 {
            return None;
        }
        corner += shift;
        if (corner - start).norm() > 2.0 * half_window as f64 {
            return None;
        }
        let last_iteration = iteration + 1 == REFINE_MAX_ITERATIONS;
        let step = shift.norm();
        if step < REFINE_CONVERGED_STEP_PX || (last_iteration && step < REFINE_ACCEPTED_STEP_PX) {
            let (mut squared, mut energy) = (0.0, 0.0);
            for (weight, g, offset) in samples {
                squared += weight * g.dot(&(offset - shift)).powi(2);
                energy += weight * g.norm_squared();
            }
            return Some(RefinedCorner {
                position: corner,
                residual_px: (squared / energy).sqrt(),
            });
        }
    }
    None
}

/// Largest plausible relative brightness change across a refinement window: beyond, the
/// slope estimate is not illumination but something else, and is not applied.
const MAX_LIGHT_CHANGE_ACROSS_WINDOW: f64 = 0.5;

/// The relative brightness slope κ around `corner` (image ≈ G0·(1 + κ·d)·B(d) with the board
/// pattern B point symmetric about the corner). Around the true corner the even part of the
/// image is G0·B(d) and the odd part G0·(κ·d)·B(d), so κ is the weighted least-squares ratio
/// of odd part to d·(even part), whatever the pattern's shape under perspective. Zero where
/// it cannot be estimated.
fn light_slope(
    image: &GrayImage,
    corner: Point2<f64>,
    half_window: i64,
    weight_scale: f64,
) -> Vector2<f64> {
    let (centre_x, centre_y) = (corner.x.round() as i64, corner.y.round() as i64);
    let mut normal = nalgebra::Matrix2::<f64>::zeros();
    let mut right = Vector2::<f64>::zeros();
    for y in centre_y - half_window..=centre_y + half_window {
        for x in centre_x - half_window..=centre_x + half_window {
            let offset = Vector2::new(x as f64 - corner.x, y as f64 - corner.y);
            let weight = (-offset.norm_squared() / weight_scale).exp();
            let here = image.get(x, y) as f64;
            let mirrored = image.sample(corner.x - offset.x, corner.y - offset.y) as f64;
            let regressor = offset * ((here + mirrored) / 2.0);
            normal += weight * regressor * regressor.transpose();
            right += weight * regressor * ((here - mirrored) / 2.0);
        }
    }
    let slope = normal
        .try_inverse()
        .map_or(Vector2::zeros(), |inverse| inverse * right);
    if slope.norm() * half_window as f64 > MAX_LIGHT_CHANGE_ACROSS_WINDOW {
        return Vector2::zeros();
    }
    slope
}

/// Candidates bucketed by position for radius queries.
struct SpatialIndex {
    buckets: HashMap<(i64, i64), Vec<usize>>,
}

/// Bucket side of the spatial index, px: about one small square.
const BUCKET_PX: f64 = 16.0;

impl SpatialIndex {
    fn new(candidates: &[Candidate]) -> Self {
        let mut index = Self {
            buckets: HashMap::new(),
        };
        for (id, candidate) in candidates.iter().enumerate() {
            index.insert(id, candidate.position);
        }
        index
    }

    fn bucket(position: Point2<f64>) -> (i64, i64) {
        (
            (position.x / BUCKET_PX).floor() as i64,
            (position.y / BUCKET_PX).floor() as i64,
        )
    }

    fn insert(&mut self, id: usize, position: Point2<f64>) {
        self.buckets
            .entry(Self::bucket(position))
            .or_default()
            .push(id);
    }

    /// Candidates within `radius` of `centre`, nearest first (ties by id).
    fn within(&self, candidates: &[Candidate], centre: Point2<f64>, radius: f64) -> Vec<usize> {
        let low = Self::bucket(centre - Vector2::repeat(radius));
        let high = Self::bucket(centre + Vector2::repeat(radius));
        let mut found: Vec<(f64, usize)> = (low.1..=high.1)
            .flat_map(|by| (low.0..=high.0).map(move |bx| (bx, by)))
            .filter_map(|bucket| self.buckets.get(&bucket))
            .flatten()
            .map(|&id| ((candidates[id].position - centre).norm(), id))
            .filter(|&(distance, _)| distance <= radius)
            .collect();
        found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        found.into_iter().map(|(_, id)| id).collect()
    }
}

/// A grid cell, (i, j) in grid steps from the seed.
type Cell = (i32, i32);

/// The four grid neighbours of a cell.
const NEIGHBOUR_STEPS: [Cell; 4] = [(1, 0), (-1, 0), (0, 1), (0, -1)];

/// Corners placed on the grid so far.
#[derive(Debug, Clone, Default)]
struct Grid {
    /// Cell → candidate id; ordered, so that growth is deterministic.
    cells: BTreeMap<Cell, usize>,
    used: HashSet<usize>,
    /// Whether the squares along the (+i, +j) diagonal of cell (0, 0) are the dark ones: it
    /// fixes which diagonal is dark at every cell, so growth accepts only corners whose
    /// square colours continue the board's.
    origin_dark_diagonal: bool,
}

/// A pattern-sized window over a grid.
#[derive(Debug, Clone, Copy)]
struct Window {
    /// Lowest (i, j) of the window.
    origin: Cell,
    /// Cells along i and j.
    size: (u32, u32),
    /// Grid corners inside it.
    filled: usize,
}

impl Window {
    fn contains(&self, (i, j): Cell) -> bool {
        (self.origin.0..self.origin.0 + self.size.0 as i32).contains(&i)
            && (self.origin.1..self.origin.1 + self.size.1 as i32).contains(&j)
    }
}

/// How a grown grid relates to the pattern.
enum PatternFit {
    /// Exactly one window is complete and the corners outside it are strays: the board,
    /// cut down to the window.
    Board(Grid),
    /// The grid holds more board than the pattern.
    LargerBoard,
    /// No window is complete; the fullest one.
    Partial(Window),
}

impl Grid {
    fn insert(&mut self, cell: Cell, id: usize) {
        self.cells.insert(cell, id);
        self.used.insert(id);
    }

    /// (min i, min j, max i, max j).
    fn bounds(&self) -> (i32, i32, i32, i32) {
        self.cells.keys().fold(
            (i32::MAX, i32::MAX, i32::MIN, i32::MIN),
            |(i0, j0, i1, j1), &(i, j)| (i0.min(i), j0.min(j), i1.max(i), j1.max(j)),
        )
    }

    /// Cells spanned along i and j.
    fn extent(&self) -> (u32, u32) {
        let (i0, j0, i1, j1) = self.bounds();
        ((i1 - i0 + 1) as u32, (j1 - j0 + 1) as u32)
    }

    /// Whether the squares along cell's (+i, +j) diagonal should be the dark ones.
    fn dark_diagonal_at(&self, (i, j): Cell) -> bool {
        self.origin_dark_diagonal ^ ((i + j).rem_euclid(2) == 1)
    }

    /// Finds the pattern in the grid: every placement of a pattern-sized window (both axis
    /// assignments) that overlaps it. A grid larger than the pattern is not refused outright:
    /// stray X-junctions beside a board (a hand, the clipboard's edge, a monitor) can join a
    /// grid that is otherwise the board, and one complete window with only strays around it
    /// is the board. Two complete windows, or a line of corners beyond the window, are a
    /// larger board.
    fn fit_pattern(&self, pattern: ChessboardPattern) -> PatternFit {
        let (i0, j0, i1, j1) = self.bounds();
        let mut sizes = vec![(pattern.columns, pattern.rows)];
        if pattern.columns != pattern.rows {
            sizes.push((pattern.rows, pattern.columns));
        }
        let mut complete: Vec<Window> = Vec::new();
        let mut fullest: Option<Window> = None;
        for size in sizes {
            let (w, h) = (size.0 as i32, size.1 as i32);
            let (first_i, last_i) = ((i1 - w + 1).min(i0), (i1 - w + 1).max(i0));
            let (first_j, last_j) = ((j1 - h + 1).min(j0), (j1 - h + 1).max(j0));
            for oj in first_j..=last_j {
                for oi in first_i..=last_i {
                    let mut window = Window {
                        origin: (oi, oj),
                        size,
                        filled: 0,
                    };
                    window.filled = self.cells.keys().filter(|&&c| window.contains(c)).count();
                    if window.filled == pattern.corner_count() {
                        complete.push(window);
                    }
                    if fullest.is_none_or(|best| window.filled > best.filled) {
                        fullest = Some(window);
                    }
                }
            }
        }
        match complete.as_slice() {
            [] => match fullest {
                Some(window) => PatternFit::Partial(window),
                None => PatternFit::LargerBoard,
            },
            [window] if self.strays_only(window) => {
                let mut board = Grid {
                    origin_dark_diagonal: self.origin_dark_diagonal,
                    ..Grid::default()
                };
                for (&cell, &id) in self.cells.iter().filter(|(c, _)| window.contains(**c)) {
                    board.insert(cell, id);
                }
                PatternFit::Board(board)
            }
            _ => PatternFit::LargerBoard,
        }
    }

    /// Whether the corners outside `window` are strays: on no line parallel to its sides do
    /// they form a run of neighbours as long as [`MAX_STRAY_LINE_FRACTION`] of that side, as
    /// a row of a larger board would (the outer corners of a board's edge squares, where a
    /// dark frame lies close beyond a thin margin, fill every other cell of the next line).
    fn strays_only(&self, window: &Window) -> bool {
        let outside: HashSet<Cell> = self
            .cells
            .keys()
            .copied()
            .filter(|&c| !window.contains(c))
            .collect();
        let run_along = |start: Cell, step: Cell| {
            (0..)
                .map(|k| (start.0 + k * step.0, start.1 + k * step.1))
                .take_while(|c| outside.contains(c))
                .count()
        };
        let too_long = |run: usize, side: u32| run as f64 >= MAX_STRAY_LINE_FRACTION * side as f64;
        !outside.iter().any(|&(i, j)| {
            too_long(run_along((i, j), (1, 0)), window.size.0)
                || too_long(run_along((i, j), (0, 1)), window.size.1)
        })
    }

    /// Placed corners within two cells of `cell`: how well its position can be predicted.
    fn support(&self, cell: Cell) -> usize {
        (-2..=2)
            .flat_map(|dj| (-2..=2).map(move |di| (cell.0 + di, cell.1 + dj)))
            .filter(|c| self.cells.contains_key(c))
            .count()
    }
}

/// Where the next corner is expected, and the grid spacing there.
struct Prediction {
    position: Point2<f64>,
    spacing_px: f64,
    /// The grid's (+i, +j) direction there, see [`dark_diagonal`].
    diagonal: Vector2<f64>,
}

/// Which diagonal's squares are dark around a corner: `Some(true)` when the two squares
/// along ±`diagonal` (the grid's (+i, +j) direction) are the dark ones, `None` when the four
/// squares do not read as two dark ones facing each other and two light ones (a junction at
/// the board's edge, in the background, or in the margin). The squares are sampled along
/// the bisectors of the corner's own edge lines, a fraction of `spacing_px` out, so the
/// samples stay inside the squares under any perspective and lens distortion.
fn dark_diagonal(
    image: &GrayImage,
    corner: Point2<f64>,
    junction: &XJunction,
    diagonal: Vector2<f64>,
    spacing_px: f64,
) -> Option<bool> {
    let [alpha, beta] = junction.line_angles_rad;
    let bisector = (alpha + beta) / 2.0;
    let unit = |angle: f64| Vector2::new(angle.cos(), angle.sin());
    // Of the two bisectors (90° apart), the one nearer the grid's diagonal runs through the
    // (+i, +j) and (−i, −j) squares.
    let (along, across) =
        if unit(bisector).dot(&diagonal).abs() >= unit(bisector + PI / 2.0).dot(&diagonal).abs() {
            (unit(bisector), unit(bisector + PI / 2.0))
        } else {
            (unit(bisector + PI / 2.0), unit(bisector))
        };
    let level = |direction: Vector2<f64>| {
        SQUARE_SAMPLE_DISTANCES
            .iter()
            .map(|&fraction| {
                let p = corner + direction * (fraction * spacing_px);
                image.sample(p.x, p.y) as f64
            })
            .sum::<f64>()
            / SQUARE_SAMPLE_DISTANCES.len() as f64
    };
    let diagonal_levels = [level(along), level(-along)];
    let anti_diagonal_levels = [level(across), level(-across)];
    let reads_as = |dark: [f64; 2], light: [f64; 2]| {
        let gap = light[0].min(light[1]) - dark[0].max(dark[1]);
        let (dark_mean, light_mean) = ((dark[0] + dark[1]) / 2.0, (light[0] + light[1]) / 2.0);
        let difference = light_mean - dark_mean;
        let contrast = difference / (light_mean.abs() + dark_mean.abs()).max(f64::MIN_POSITIVE);
        let spread = (dark[0] - dark[1]).abs().max((light[0] - light[1]).abs());
        gap > 0.0
            && gap >= MIN_SQUARE_GAP_FRACTION * difference
            && spread <= MAX_SQUARE_PAIR_SPREAD_FRACTION * difference
            && contrast >= RING_MIN_CONTRAST
    };
    if reads_as(diagonal_levels, anti_diagonal_levels) {
        Some(true)
    } else if reads_as(anti_diagonal_levels, diagonal_levels) {
        Some(false)
    } else {
        None
    }
}

/// The grid-building state: the image, the candidates (growing as weak corners are probed)
/// and their index.
struct GridDetector<'a> {
    image: &'a GrayImage,
    /// The image smoothed for the saddle response, also what refinement reads: on a sharp
    /// image the gradient of a one-pixel edge ramp is too coarsely sampled for the
    /// orthogonality condition to be unbiased, while a symmetric blur leaves the corner's
    /// point symmetry, and so the fixed point, where it was.
    smoothed: &'a GrayImage,
    candidates: Vec<Candidate>,
    index: SpatialIndex,
}

impl<'a> GridDetector<'a> {
    fn new(image: &'a GrayImage, smoothed: &'a GrayImage, candidates: Vec<Candidate>) -> Self {
        let index = SpatialIndex::new(&candidates);
        Self {
            image,
            smoothed,
            candidates,
            index,
        }
    }

    /// The seed and its four neighbours along its own edge lines, or `None` when the seed is
    /// not an interior corner of a grid.
    fn seed_grid(&self, seed: usize) -> Option<Grid> {
        let origin = &self.candidates[seed];
        let max_distance = self.image.width.min(self.image.height) as f64 / 2.0;
        let [alpha, beta] = origin.junction.line_angles_rad;
        let directions = [alpha, alpha + PI, beta, beta + PI];
        let mut neighbours = [(0usize, 0.0f64); 4];
        for (slot, direction) in neighbours.iter_mut().zip(directions) {
            let unit = Vector2::new(direction.cos(), direction.sin());
            let nearest = self
                .candidates
                .iter()
                .enumerate()
                .filter(|&(id, _)| id != seed)
                .filter_map(|(id, candidate)| {
                    let step = candidate.position - origin.position;
                    let distance = step.norm();
                    let along = distance >= MIN_SPACING_PX
                        && distance <= max_distance
                        && step.dot(&unit) >= distance * EDGE_ANGLE_TOLERANCE_RAD.cos()
                        && candidate.junction.has_edge_along(step);
                    along.then_some((distance, id))
                })
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))?;
            *slot = (nearest.1, nearest.0);
        }
        let balanced = |a: f64, b: f64| a.max(b) <= MAX_SEED_STEP_RATIO * a.min(b);
        if !balanced(neighbours[0].1, neighbours[1].1)
            || !balanced(neighbours[2].1, neighbours[3].1)
        {
            return None;
        }
        // The squares around the seed and each neighbour, along the seed's local axes: the
        // colours must alternate from the seed to each neighbour.
        let position = |slot: usize| self.candidates[neighbours[slot].0].position;
        let diagonal = (position(0) - position(1)) + (position(2) - position(3));
        let spacing_px = neighbours.iter().map(|n| n.1).fold(f64::INFINITY, f64::min);
        let colour = |candidate: &Candidate| {
            dark_diagonal(
                self.image,
                candidate.position,
                &candidate.junction,
                diagonal,
                spacing_px,
            )
        };
        let origin_dark_diagonal = colour(origin)?;
        for &(id, _) in &neighbours {
            if colour(&self.candidates[id])? == origin_dark_diagonal {
                return None;
            }
        }
        let mut grid = Grid {
            origin_dark_diagonal,
            ..Grid::default()
        };
        grid.insert((0, 0), seed);
        for (&cell, &(id, _)) in NEIGHBOUR_STEPS.iter().zip(&neighbours) {
            grid.insert(cell, id);
        }
        Some(grid)
    }

    /// Fills cells next to the grid until none can be filled, or the grid outgrows
    /// `max_extent` along an axis (then it cannot be the pattern).
    fn grow(&mut self, grid: &mut Grid, max_extent: u32) {
        // A cell that failed is retried only once more corners surround it.
        let mut failed_with_support: HashMap<Cell, usize> = HashMap::new();
        loop {
            let mut frontier: Vec<(Cell, usize)> = Vec::new();
            for &(i, j) in grid.cells.keys() {
                for (di, dj) in NEIGHBOUR_STEPS {
                    let cell = (i + di, j + dj);
                    if grid.cells.contains_key(&cell) || frontier.iter().any(|f| f.0 == cell) {
                        continue;
                    }
                    let support = grid.support(cell);
                    if failed_with_support
                        .get(&cell)
                        .is_some_and(|&s| s >= support)
                    {
                        continue;
                    }
                    frontier.push((cell, support));
                }
            }
            if frontier.is_empty() {
                return;
            }
            // Best-supported cells first: their predictions are the most reliable.
            frontier.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            for (cell, support) in frontier {
                if self.try_fill(grid, cell) {
                    let (wide, high) = grid.extent();
                    if wide > max_extent || high > max_extent {
                        return;
                    }
                } else {
                    failed_with_support.insert(cell, support);
                }
            }
        }
    }

    /// Places a corner in `cell` if one is where the grid predicts it.
    fn try_fill(&mut self, grid: &mut Grid, cell: Cell) -> bool {
        let Some(prediction) = self.predict(grid, cell) else {
            return false;
        };
        let radius = SEARCH_RADIUS_FRACTION * prediction.spacing_px;
        let nearby = self
            .index
            .within(&self.candidates, prediction.position, radius);
        let expected_dark_diagonal = grid.dark_diagonal_at(cell);
        let colours_continue = |candidate: &Candidate| {
            dark_diagonal(
                self.image,
                candidate.position,
                &candidate.junction,
                prediction.diagonal,
                prediction.spacing_px,
            ) == Some(expected_dark_diagonal)
        };
        if !nearby.is_empty() {
            let chosen = nearby
                .into_iter()
                .filter(|id| !grid.used.contains(id))
                .find(|&id| {
                    let candidate = &self.candidates[id];
                    self.steps_follow_edges(grid, cell, candidate) && colours_continue(candidate)
                });
            return match chosen {
                Some(id) => {
                    grid.insert(cell, id);
                    true
                }
                None => false,
            };
        }
        // No candidate was detected there (a weak corner, e.g. in the dark part of uneven
        // light): refine the prediction itself and test it like any candidate.
        let Some(refined) =
            refine_corner(self.smoothed, prediction.position, prediction.spacing_px)
        else {
            return false;
        };
        if (refined.position - prediction.position).norm() > radius {
            return false;
        }
        let Some(junction) = x_junction(self.image, refined.position) else {
            return false;
        };
        let candidate = Candidate {
            position: refined.position,
            junction,
        };
        if !self.steps_follow_edges(grid, cell, &candidate) || !colours_continue(&candidate) {
            return false;
        }
        let id = self.candidates.len();
        self.index.insert(id, candidate.position);
        self.candidates.push(candidate);
        grid.insert(cell, id);
        true
    }

    /// Whether the steps from `cell`'s placed neighbours to `candidate` run along both
    /// corners' edge lines (grid neighbours are joined by a printed edge).
    fn steps_follow_edges(&self, grid: &Grid, cell: Cell, candidate: &Candidate) -> bool {
        NEIGHBOUR_STEPS.iter().all(|&(di, dj)| {
            let Some(&id) = grid.cells.get(&(cell.0 + di, cell.1 + dj)) else {
                return true;
            };
            let neighbour = &self.candidates[id];
            let step = candidate.position - neighbour.position;
            step.norm() >= MIN_SPACING_PX
                && candidate.junction.has_edge_along(step)
                && neighbour.junction.has_edge_along(step)
        })
    }

    /// Position of `cell` from a homography (or, with few corners, an affine map) fitted to
    /// the placed corners within two cells.
    fn predict(&self, grid: &Grid, cell: Cell) -> Option<Prediction> {
        let mut grid_points = Vec::new();
        let mut image_points = Vec::new();
        for dj in -2..=2 {
            for di in -2..=2 {
                if let Some(&id) = grid.cells.get(&(cell.0 + di, cell.1 + dj)) {
                    grid_points.push(Point2::new(di as f64, dj as f64));
                    image_points.push(self.candidates[id].position);
                }
            }
        }
        // Four points fit a homography exactly, noise and all: with so few, an affine map
        // predicts better.
        let map = (grid_points.len() >= 5)
            .then(|| view_homography(&grid_points, &image_points))
            .flatten()
            .or_else(|| fit_affine(&grid_points, &image_points))?;
        let at = |i: f64, j: f64| apply(&map, Point2::new(i, j));
        let position = at(0.0, 0.0)?;
        let step_i = (at(0.5, 0.0)? - at(-0.5, 0.0)?).norm();
        let step_j = (at(0.0, 0.5)? - at(0.0, -0.5)?).norm();
        let spacing_px = step_i.min(step_j);
        let diagonal = at(0.5, 0.5)? - at(-0.5, -0.5)?;
        (spacing_px.is_finite() && spacing_px >= MIN_SPACING_PX).then_some(Prediction {
            position,
            spacing_px,
            diagonal,
        })
    }

    /// Whether the cells of `window` that the grid lacks would lie outside the image, or too
    /// near its edge to be tested, by a homography fitted to the corners it has.
    fn runs_out_of_image(&self, grid: &Grid, window: &Window) -> bool {
        let (cells, positions): (Vec<Point2<f64>>, Vec<Point2<f64>>) = grid
            .cells
            .iter()
            .filter(|(cell, _)| window.contains(**cell))
            .map(|(&(i, j), &id)| {
                (
                    Point2::new(i as f64, j as f64),
                    self.candidates[id].position,
                )
            })
            .unzip();
        let Some(map) = view_homography(&cells, &positions) else {
            return false;
        };
        let margin = CANDIDATE_BORDER_PX as f64;
        let inside = |p: Point2<f64>| {
            p.x >= margin
                && p.y >= margin
                && p.x <= self.image.width as f64 - 1.0 - margin
                && p.y <= self.image.height as f64 - 1.0 - margin
        };
        let (oi, oj) = window.origin;
        (oj..oj + window.size.1 as i32)
            .flat_map(|j| (oi..oi + window.size.0 as i32).map(move |i| (i, j)))
            .filter(|cell| !grid.cells.contains_key(cell))
            .any(|(i, j)| apply(&map, Point2::new(i as f64, j as f64)).is_none_or(|p| !inside(p)))
    }

    /// The ordered, refined corners of a grid that matches the pattern.
    fn finish(
        &self,
        grid: &Grid,
        pattern: ChessboardPattern,
    ) -> Result<ChessboardDetection, ChessboardError> {
        let (i0, j0, _, _) = grid.bounds();
        let coarse = |i: u32, j: u32| -> &Candidate {
            &self.candidates[grid.cells[&(i0 + i as i32, j0 + j as i32)]]
        };
        let orientation = orient(self.image, grid.extent(), pattern, |i, j| {
            coarse(i, j).position
        })?;
        let (columns, rows) = (pattern.columns, pattern.rows);
        let board = |c: u32, r: u32| {
            let (i, j) = orientation.grid_cell(c, r, pattern);
            coarse(i, j)
        };
        let mut corners = Vec::with_capacity(pattern.corner_count());
        let mut residual_sum = 0.0;
        let mut min_corner_contrast = f64::INFINITY;
        for r in 0..rows {
            for c in 0..columns {
                let candidate = board(c, r);
                let neighbours = [
                    (c + 1 < columns).then(|| board(c + 1, r)),
                    (c > 0).then(|| board(c - 1, r)),
                    (r + 1 < rows).then(|| board(c, r + 1)),
                    (r > 0).then(|| board(c, r - 1)),
                ];
                let spacing_px = neighbours
                    .iter()
                    .flatten()
                    .map(|n| (n.position - candidate.position).norm())
                    .fold(f64::INFINITY, f64::min);
                let failed = |reason| ChessboardError::RefinementFailed {
                    column: c,
                    row: r,
                    reason,
                };
                let refined = refine_corner(self.smoothed, candidate.position, spacing_px)
                    .ok_or_else(|| {
                        failed("the window around it holds no corner, or it ran away")
                    })?;
                if (refined.position - candidate.position).norm()
                    > MAX_REFINE_DRIFT_FRACTION * spacing_px
                {
                    return Err(failed("it moved too far from the detected corner"));
                }
                residual_sum += refined.residual_px;
                min_corner_contrast = min_corner_contrast.min(candidate.junction.contrast);
                corners.push(refined.position);
            }
        }
        Ok(ChessboardDetection {
            refinement_residual_px: residual_sum / corners.len() as f64,
            corners,
            min_corner_contrast,
        })
    }
}

/// How board (c, r) maps onto the grid's (i, j), both counted from 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Orientation {
    /// The grid's i axis runs along board rows (r), not columns.
    transposed: bool,
    /// Board c runs against the grid axis it lies on.
    reverse_columns: bool,
    /// Board r runs against the grid axis it lies on.
    reverse_rows: bool,
}

impl Orientation {
    fn grid_cell(&self, c: u32, r: u32, pattern: ChessboardPattern) -> (u32, u32) {
        let c = if self.reverse_columns {
            pattern.columns - 1 - c
        } else {
            c
        };
        let r = if self.reverse_rows {
            pattern.rows - 1 - r
        } else {
            r
        };
        if self.transposed { (r, c) } else { (c, r) }
    }

    /// The same order turned by 180° on the board.
    fn turned(self) -> Self {
        Self {
            reverse_columns: !self.reverse_columns,
            reverse_rows: !self.reverse_rows,
            ..self
        }
    }
}

/// Fixes the board order on a complete grid of `extent` (see the module documentation):
/// axes by length, right-handed in the image, corner 0 at the dark outer diagonal square.
fn orient(
    image: &GrayImage,
    extent: (u32, u32),
    pattern: ChessboardPattern,
    grid_position: impl Fn(u32, u32) -> Point2<f64>,
) -> Result<Orientation, ChessboardError> {
    let mut orientation = Orientation {
        transposed: extent != (pattern.columns, pattern.rows),
        reverse_columns: false,
        reverse_rows: false,
    };
    let (columns, rows) = (pattern.columns, pattern.rows);
    let position = |o: &Orientation, c: u32, r: u32| {
        let (i, j) = o.grid_cell(c, r, pattern);
        grid_position(i, j)
    };
    let along_columns = position(&orientation, columns - 1, 0) - position(&orientation, 0, 0);
    let along_rows = position(&orientation, 0, rows - 1) - position(&orientation, 0, 0);
    if along_columns.perp(&along_rows) < 0.0 {
        orientation.reverse_columns = true;
    }

    // At corner (c, r) the diagonal squares (along ±(a + b)) are dark when c + r is even.
    let mut contrasts = Vec::with_capacity(pattern.corner_count());
    for r in 0..rows {
        for c in 0..columns {
            let step = |forward: Option<Point2<f64>>, backward: Option<Point2<f64>>, here| match (
                forward, backward,
            ) {
                (Some(f), Some(b)) => (f - b) / 2.0,
                (Some(f), None) => f - here,
                (None, Some(b)) => here - b,
                (None, None) => Vector2::zeros(),
            };
            let here = position(&orientation, c, r);
            let a = step(
                (c + 1 < columns).then(|| position(&orientation, c + 1, r)),
                (c > 0).then(|| position(&orientation, c - 1, r)),
                here,
            );
            let b = step(
                (r + 1 < rows).then(|| position(&orientation, c, r + 1)),
                (r > 0).then(|| position(&orientation, c, r - 1)),
                here,
            );
            let value = |offset: Vector2<f64>| {
                let p = here + PARITY_SAMPLE_OFFSET * offset;
                image.sample(p.x, p.y) as f64
            };
            let diagonal = value(a + b) + value(-(a + b));
            let anti_diagonal = value(a - b) + value(b - a);
            // Positive when the diagonal is dark, as it should be at even c + r.
            let expected_sign = if (c + r) % 2 == 0 { 1.0 } else { -1.0 };
            contrasts.push(expected_sign * (anti_diagonal - diagonal));
        }
    }
    let mut magnitudes: Vec<f64> = contrasts.iter().map(|v| v.abs()).collect();
    let undecided_below = PARITY_UNDECIDED_FRACTION * upper_median(&mut magnitudes);
    let agree = contrasts.iter().filter(|&&v| v > undecided_below).count();
    let disagree = contrasts.iter().filter(|&&v| v < -undecided_below).count();
    if 2 * (agree + disagree) < contrasts.len() {
        return Err(ChessboardError::Ambiguous {
            reason: format!(
                "square colours could be told at only {} of {} corners",
                agree + disagree,
                contrasts.len()
            ),
        });
    }
    if agree > 0 && disagree > 0 {
        return Err(ChessboardError::Ambiguous {
            reason: format!(
                "square colours do not alternate like a chessboard's ({agree} corners agree, \
                 {disagree} disagree): not a single board"
            ),
        });
    }
    if (columns + rows) % 2 == 1 {
        // The 180° turn swaps the parity of c + r: exactly one order puts dark squares
        // where the convention does.
        if disagree > 0 {
            orientation = orientation.turned();
        }
        return Ok(orientation);
    }
    if disagree > 0 {
        return Err(ChessboardError::Ambiguous {
            reason: format!(
                "the {pattern} board's outer corner squares are light, the convention needs them dark"
            ),
        });
    }
    // Both ends look alike: corner 0 nearest the image's top-left.
    let turned = orientation.turned();
    let first = position(&orientation, 0, 0).coords.norm();
    let first_turned = position(&turned, 0, 0).coords.norm();
    Ok(if first_turned < first {
        turned
    } else {
        orientation
    })
}

/// Least-squares affine map from `from` to `to`; `None` with fewer than three points or when
/// they are collinear.
fn fit_affine(from: &[Point2<f64>], to: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    if from.len() < 3 {
        return None;
    }
    let mut normal = Matrix3::<f64>::zeros();
    let mut right_x = Vector3::<f64>::zeros();
    let mut right_y = Vector3::<f64>::zeros();
    for (g, p) in from.iter().zip(to) {
        let row = Vector3::new(g.x, g.y, 1.0);
        normal += row * row.transpose();
        right_x += row * p.x;
        right_y += row * p.y;
    }
    if normal.determinant().abs() < 1e-9 {
        return None;
    }
    let inverse = normal.try_inverse()?;
    let x = inverse * right_x;
    let y = inverse * right_y;
    Some(Matrix3::new(
        x[0], x[1], x[2], y[0], y[1], y[2], 0.0, 0.0, 1.0,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CameraModel;
    use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    const DARK: f32 = 0.06;
    const LIGHT: f32 = 0.92;
    const BACKGROUND: f32 = 0.45;
    /// Sub-samples per pixel side where a pixel straddles an edge.
    const SUPERSAMPLES: usize = 8;

    fn nine_by_six() -> ChessboardPattern {
        ChessboardPattern::new(9, 6).unwrap()
    }

    /// What a test pixel sees on the board plane.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Region {
        Square(i64, i64),
        Margin,
        /// The board's mount beyond the margin (a clipboard's edge).
        Frame,
        Background,
        /// A clutter rectangle of the background, by index.
        Clutter(usize),
    }

    /// Grey of the board's frame beyond its margin.
    const FRAME: f32 = 0.3;

    /// An axis-aligned grey rectangle of the background, image px.
    #[derive(Debug, Clone, Copy)]
    struct ClutterRectangle {
        x: (f64, f64),
        y: (f64, f64),
        value: f32,
    }

    /// A board in front of a pinhole camera.
    struct Scene {
        camera: CameraModel,
        pattern: ChessboardPattern,
        square_mm: f64,
        board_to_camera: Isometry3<f64>,
        /// Light margin around the squares, in squares.
        margin_squares: f64,
        /// Dark frame beyond the margin, in squares (0: none).
        frame_squares: f64,
        /// Background clutter, later rectangles on top.
        clutter: Vec<ClutterRectangle>,
    }

    impl Scene {
        /// The board centred `distance_mm` in front of a 60° camera, turned by `roll_deg`
        /// in its plane, then tilted about the camera's x and y axes.
        fn new(
            (width, height): (u32, u32),
            pattern: ChessboardPattern,
            square_mm: f64,
            (roll_deg, tilt_x_deg, tilt_y_deg): (f64, f64, f64),
            distance_mm: f64,
        ) -> Self {
            let rotation = Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_x_deg.to_radians())
                * Rotation3::from_axis_angle(&Vector3::y_axis(), tilt_y_deg.to_radians())
                * Rotation3::from_axis_angle(&Vector3::z_axis(), roll_deg.to_radians());
            let centre = Vector3::new(
                (pattern.columns - 1) as f64 * square_mm / 2.0,
                (pattern.rows - 1) as f64 * square_mm / 2.0,
                0.0,
            );
            let translation = Vector3::new(0.0, 0.0, distance_mm) - rotation * centre;
            Self {
                camera: CameraModel::pinhole(width, height, 60f64.to_radians()),
                pattern,
                square_mm,
                board_to_camera: Isometry3::from_parts(
                    Translation3::from(translation),
                    UnitQuaternion::from_rotation_matrix(&rotation),
                ),
                margin_squares: 1.0,
                frame_squares: 0.0,
                clutter: Vec::new(),
            }
        }

        fn true_corners(&self) -> Vec<Point2<f64>> {
            self.pattern
                .board_points(self.square_mm)
                .iter()
                .map(|p| self.camera.project(&(self.board_to_camera * p)).unwrap())
                .collect()
        }

        /// The board-plane point a pixel position sees, by casting its ray.
        fn region_at(&self, pixel: Point2<f64>) -> (Region, f32) {
            let ray = self.camera.ray(&pixel).into_inner();
            let normal = self.board_to_camera.rotation * Vector3::z();
            let origin = self.board_to_camera.translation.vector;
            let denominator = normal.dot(&ray);
            let distance = normal.dot(&origin) / denominator;
            if denominator.abs() < 1e-12 || distance <= 0.0 {
                return self.background_at(pixel);
            }
            let on_board = self
                .board_to_camera
                .inverse_transform_point(&Point3::from(ray * distance));
            let s = self.square_mm;
            let (m, n) = (
                (on_board.x / s).floor() as i64,
                (on_board.y / s).floor() as i64,
            );
            let (columns, rows) = (self.pattern.columns as i64, self.pattern.rows as i64);
            if (-1..columns).contains(&m) && (-1..rows).contains(&n) {
                let dark = (m + n).rem_euclid(2) == 0;
                return (Region::Square(m, n), if dark { DARK } else { LIGHT });
            }
            // How far beyond the squares, in squares (Chebyshev).
            let (u, v) = (on_board.x / s, on_board.y / s);
            let beyond = (-1.0 - u)
                .max(u - columns as f64)
                .max(-1.0 - v)
                .max(v - rows as f64);
            if beyond < self.margin_squares {
                (Region::Margin, LIGHT)
            } else if beyond < self.margin_squares + self.frame_squares {
                (Region::Frame, FRAME)
            } else {
                self.background_at(pixel)
            }
        }

        /// What the background shows at a pixel position: the topmost clutter rectangle, or
        /// plain grey.
        fn background_at(&self, pixel: Point2<f64>) -> (Region, f32) {
            self.clutter
                .iter()
                .enumerate()
                .rev()
                .find(|(_, r)| {
                    (r.x.0..r.x.1).contains(&pixel.x) && (r.y.0..r.y.1).contains(&pixel.y)
                })
                .map_or((Region::Background, BACKGROUND), |(k, r)| {
                    (Region::Clutter(k), r.value)
                })
        }

        /// A cluttered background, reproducible for `seed`: grey rectangles of every size
        /// (L- and T-junctions, some crossing into X-like ones) and two small axis-aligned
        /// chessboards, like a monitor showing a board.
        fn with_clutter(mut self, seed: u64) -> Self {
            let mut rng = StdRng::seed_from_u64(seed);
            let (width, height) = (self.camera.width as f64, self.camera.height as f64);
            for _ in 0..80 {
                let (x, y) = (rng.random_range(0.0..width), rng.random_range(0.0..height));
                let (w, h) = (rng.random_range(4.0..90.0), rng.random_range(4.0..90.0));
                self.clutter.push(ClutterRectangle {
                    x: (x, x + w),
                    y: (y, y + h),
                    value: rng.random_range(0.02..0.98),
                });
            }
            for _ in 0..2 {
                let square = rng.random_range(9.0..16.0);
                let (x0, y0) = (
                    rng.random_range(0.0..width - 5.0 * square),
                    rng.random_range(0.0..height - 4.0 * square),
                );
                for b in 0..4 {
                    for a in 0..5 {
                        let (x, y) = (x0 + a as f64 * square, y0 + b as f64 * square);
                        self.clutter.push(ClutterRectangle {
                            x: (x, x + square),
                            y: (y, y + square),
                            value: if (a + b) % 2 == 0 { 0.1 } else { 0.85 },
                        });
                    }
                }
            }
            self
        }
    }

    /// How the rendered view is degraded.
    #[derive(Debug, Clone, Copy, Default)]
    struct Look {
        blur_sigma_px: f64,
        /// Brightness ratio from the board's left edge to its right (1 = even light).
        light_ratio: f32,
        noise_sigma: f32,
        /// A disc of background grey in front of the board: centre and radius, px.
        occluder: Option<(Point2<f64>, f64)>,
        /// A second, dark disc in front of the board (a finger): centre and radius, px.
        dark_occluder: Option<(Point2<f64>, f64)>,
        seed: u64,
    }

    /// Renders the scene antialiased: pixels whose four corners see the same square are
    /// uniform; others average 8×8 sub-sample rays.
    fn render(scene: &Scene, look: Look) -> GrayImage {
        let (width, height) = (scene.camera.width as usize, scene.camera.height as usize);
        let pixel_corners: Vec<Region> = (0..=height)
            .flat_map(|v| (0..=width).map(move |u| (u, v)))
            .map(|(u, v)| {
                scene
                    .region_at(Point2::new(u as f64 - 0.5, v as f64 - 0.5))
                    .0
            })
            .collect();
        let mut pixels = vec![0.0f32; width * height];
        for v in 0..height {
            for u in 0..width {
                let corner = |du: usize, dv: usize| pixel_corners[(v + dv) * (width + 1) + u + du];
                let uniform = [corner(1, 0), corner(0, 1), corner(1, 1)]
                    .iter()
                    .all(|&region| region == corner(0, 0));
                pixels[v * width + u] = if uniform {
                    scene.region_at(Point2::new(u as f64, v as f64)).1
                } else {
                    let mut sum = 0.0;
                    // A sheared 8×8 grid: its 64 samples take 64 distinct x and y positions,
                    // so an axis-aligned edge is resolved to 1/64 px rather than 1/8 px
                    // (which would bias the truth itself by up to 0.06 px).
                    let n = SUPERSAMPLES as f64;
                    for sv in 0..SUPERSAMPLES {
                        for su in 0..SUPERSAMPLES {
                            let offset = |major: usize, minor: usize| {
                                (major as f64 + (minor as f64 + 0.5) / n) / n - 0.5
                            };
                            let sample =
                                Point2::new(u as f64 + offset(su, sv), v as f64 + offset(sv, su));
                            sum += scene.region_at(sample).1;
                        }
                    }
                    sum / (SUPERSAMPLES * SUPERSAMPLES) as f32
                };
            }
        }
        for (disc, value) in [(look.occluder, BACKGROUND), (look.dark_occluder, DARK)] {
            let Some((centre, radius)) = disc else {
                continue;
            };
            for v in 0..height {
                for u in 0..width {
                    if (Point2::new(u as f64, v as f64) - centre).norm() <= radius {
                        pixels[v * width + u] = value;
                    }
                }
            }
        }
        let mut image = GrayImage::new(width as u32, height as u32, pixels);
        if look.blur_sigma_px > 0.0 {
            image = gaussian_blur(&image, look.blur_sigma_px);
        }
        if look.light_ratio > 1.0 {
            let truth = scene.true_corners();
            let left = truth.iter().map(|p| p.x).fold(f64::INFINITY, f64::min);
            let right = truth.iter().map(|p| p.x).fold(f64::NEG_INFINITY, f64::max);
            for v in 0..height {
                for u in 0..width {
                    let t = ((u as f64 - left) / (right - left)).clamp(0.0, 1.0) as f32;
                    image.pixels[v * width + u] *= 1.0 - t * (1.0 - 1.0 / look.light_ratio);
                }
            }
        }
        if look.noise_sigma > 0.0 {
            let mut rng = StdRng::seed_from_u64(look.seed);
            for value in &mut image.pixels {
                *value += look.noise_sigma * gaussian(&mut rng);
            }
        }
        image
    }

    /// A standard normal sample (Box–Muller).
    fn gaussian(rng: &mut StdRng) -> f32 {
        let u1: f64 = rng.random::<f64>().max(1e-12);
        let u2: f64 = rng.random::<f64>();
        ((-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()) as f32
    }

    /// RMS and largest distance between detected and true corners, index by index.
    fn corner_errors(detected: &[Point2<f64>], truth: &[Point2<f64>]) -> (f64, f64) {
        assert_eq!(detected.len(), truth.len());
        let distances: Vec<f64> = detected
            .iter()
            .zip(truth)
            .map(|(d, t)| (d - t).norm())
            .collect();
        let rms = (distances.iter().map(|d| d * d).sum::<f64>() / distances.len() as f64).sqrt();
        (rms, distances.iter().copied().fold(0.0, f64::max))
    }

    /// Detects the scene's board and returns (RMS, max) corner error, px.
    fn detect_and_measure(scene: &Scene, look: Look) -> (f64, f64) {
        let image = render(scene, look);
        let detection = detect_chessboard(&image, scene.pattern)
            .unwrap_or_else(|e| panic!("no detection for {look:?}: {e}"));
        corner_errors(&detection.corners, &scene.true_corners())
    }

    fn frontal() -> Scene {
        Scene::new((640, 480), nine_by_six(), 25.0, (0.0, 0.0, 0.0), 450.0)
    }

    #[test]
    fn patterns_parse_in_both_spellings_and_bad_ones_are_refused() {
        assert_eq!("9x6".parse::<ChessboardPattern>().unwrap(), nine_by_six());
        assert_eq!("9×6".parse::<ChessboardPattern>().unwrap(), nine_by_six());
        assert_eq!(" 7 X 4 ".parse::<ChessboardPattern>().unwrap().rows, 4);
        for text in ["9", "9x", "x6", "nine×six", "9x6x3", "-9x6", ""] {
            let error = text.parse::<ChessboardPattern>().unwrap_err();
            assert!(
                error.to_string().contains("COLUMNSxROWS"),
                "{text:?} gave {error}"
            );
        }
        let square = "6x6".parse::<ChessboardPattern>().unwrap_err();
        assert!(square.to_string().contains("must differ"), "{square}");
        let thin = ChessboardPattern::new(2, 6).unwrap_err();
        assert!(thin.to_string().contains("at least 3"), "{thin}");
        assert_eq!(nine_by_six().to_string(), "9x6");
    }

    #[test]
    fn board_points_are_indexed_row_by_row_along_board_x() {
        let points = nine_by_six().board_points(25.0);
        assert_eq!(points.len(), nine_by_six().corner_count());
        assert_eq!(points[1], Point3::new(25.0, 0.0, 0.0));
        assert_eq!(points[9], Point3::new(0.0, 25.0, 0.0));
        assert_eq!(points[53], Point3::new(200.0, 125.0, 0.0));
    }

    #[test]
    fn clean_frontal_board_corners_are_within_a_twentieth_of_a_pixel() {
        let scene = frontal();
        let (rms, max) = detect_and_measure(&scene, Look::default());
        eprintln!("clean frontal: RMS {rms:.4} px, max {max:.4} px");
        assert!(rms < 0.05, "RMS {rms} px");
        // Frontal, corner 0 is the top-left one and corner 1 lies to its right.
        let truth = scene.true_corners();
        assert!(truth[0].x < truth[1].x && truth[0].y < truth[9].y);
    }

    #[test]
    fn tilted_boards_keep_corners_within_a_twentieth_of_a_pixel() {
        for angles in [(0.0, 50.0, 0.0), (0.0, 0.0, -50.0), (20.0, 35.0, 35.0)] {
            let scene = Scene::new((640, 480), nine_by_six(), 25.0, angles, 450.0);
            let (rms, max) = detect_and_measure(&scene, Look::default());
            eprintln!("tilted {angles:?}: RMS {rms:.4} px, max {max:.4} px");
            assert!(rms < 0.05, "{angles:?}: RMS {rms} px");
        }
    }

    #[test]
    fn blur_noise_and_uneven_light_keep_corners_within_015_px() {
        let scene = Scene::new((640, 480), nine_by_six(), 25.0, (10.0, 25.0, 0.0), 450.0);
        let look = Look {
            blur_sigma_px: 1.0,
            light_ratio: 3.0,
            noise_sigma: 0.01,
            seed: 7,
            ..Look::default()
        };
        let (rms, max) = detect_and_measure(&scene, look);
        eprintln!("blur 1 + noise 0.01 + light 3:1: RMS {rms:.4} px, max {max:.4} px");
        assert!(rms < 0.15, "RMS {rms} px");

        let heavy = Look {
            blur_sigma_px: 1.5,
            noise_sigma: 0.02,
            ..look
        };
        let (rms, max) = detect_and_measure(&scene, heavy);
        eprintln!("blur 1.5 + noise 0.02 + light 3:1: RMS {rms:.4} px, max {max:.4} px");
        assert!(rms < 0.15, "RMS {rms} px");
    }

    #[test]
    fn order_follows_the_board_whatever_its_rotation_in_the_image() {
        for roll in [0.0, 90.0, 180.0, 270.0] {
            for (tilt_x, tilt_y) in [(0.0, 0.0), (30.0, -25.0)] {
                let angles = (roll, tilt_x, tilt_y);
                let scene = Scene::new((640, 480), nine_by_six(), 20.0, angles, 400.0);
                let (rms, max) = detect_and_measure(&scene, Look::default());
                assert!(max < 0.2, "{angles:?}: max error {max} px, RMS {rms} px");
            }
        }
    }

    #[test]
    fn even_patterns_put_corner_zero_nearest_the_top_left() {
        let pattern = ChessboardPattern::new(8, 5).unwrap();
        let pattern_even = ChessboardPattern::new(7, 5).unwrap();
        for (pattern, roll) in [(pattern, 180.0), (pattern_even, 0.0), (pattern_even, 180.0)] {
            let scene = Scene::new((640, 480), pattern, 25.0, (roll, 20.0, 0.0), 450.0);
            let detection = detect_chessboard(&render(&scene, Look::default()), pattern).unwrap();
            let truth = scene.true_corners();
            let last = truth.len() - 1;
            let nearest_top_left_first = if truth[0].coords.norm() <= truth[last].coords.norm() {
                truth.clone()
            } else {
                truth.iter().rev().copied().collect()
            };
            let expected = if (pattern.columns + pattern.rows) % 2 == 0 {
                nearest_top_left_first
            } else {
                truth
            };
            let (_, max) = corner_errors(&detection.corners, &expected);
            assert!(max < 0.2, "{pattern} rolled {roll}°: max error {max} px");
        }
    }

    #[test]
    fn occluded_boards_are_refused() {
        let scene = Scene::new((640, 480), nine_by_six(), 25.0, (0.0, 20.0, 0.0), 450.0);
        let truth = scene.true_corners();
        let spacing = (truth[1] - truth[0]).norm();
        // One corner in the middle, then the last column's end, hidden.
        for hidden in [22, 53] {
            let look = Look {
                occluder: Some((truth[hidden], 0.6 * spacing)),
                ..Look::default()
            };
            let result = detect_chessboard(&render(&scene, look), scene.pattern);
            assert!(
                matches!(result, Err(ChessboardError::Incomplete { .. })),
                "corner {hidden} hidden: {result:?}"
            );
        }
    }

    #[test]
    fn a_board_of_another_pattern_is_refused_not_partly_returned() {
        let seven_by_five = ChessboardPattern::new(7, 5).unwrap();
        let small = Scene::new((640, 480), seven_by_five, 25.0, (0.0, 10.0, 0.0), 450.0);
        let error = detect_chessboard(&render(&small, Look::default()), nine_by_six()).unwrap_err();
        assert_eq!(
            error,
            ChessboardError::Incomplete {
                found: 35,
                expected: 54,
                pattern: nine_by_six(),
                cut_by_image_edge: false,
            }
        );
        // The other way round, the grid outgrows the pattern.
        let large = render(&frontal(), Look::default());
        let error = detect_chessboard(&large, seven_by_five).unwrap_err();
        assert!(
            matches!(error, ChessboardError::WrongGrid { .. }),
            "{error}"
        );
    }

    #[test]
    fn images_without_a_board_are_refused_every_time() {
        let (width, height) = (320u32, 240u32);
        let mut rng = StdRng::seed_from_u64(11);
        let noise = GrayImage::new(
            width,
            height,
            (0..width * height).map(|_| rng.random::<f32>()).collect(),
        );
        let blurred_noise = gaussian_blur(&noise, 2.0);
        // Random grey rectangles: plenty of L- and T-junctions, some X-like crossings.
        let mut rectangles = vec![0.5f32; (width * height) as usize];
        for _ in 0..60 {
            let (x0, y0) = (rng.random_range(0..width), rng.random_range(0..height));
            let (w, h) = (rng.random_range(5..60), rng.random_range(5..60));
            let value = rng.random::<f32>();
            for y in y0..(y0 + h).min(height) {
                for x in x0..(x0 + w).min(width) {
                    rectangles[(y * width + x) as usize] = value;
                }
            }
        }
        let rectangles = GrayImage::new(width, height, rectangles);
        let flat = GrayImage::new(width, height, vec![0.3; (width * height) as usize]);
        for image in [&noise, &blurred_noise, &rectangles, &flat] {
            let first = detect_chessboard(image, nine_by_six());
            assert!(first.is_err(), "found a board in a board-free image");
            assert_eq!(first, detect_chessboard(image, nine_by_six()));
        }
    }

    #[test]
    fn a_small_board_in_a_full_hd_image_is_found() {
        let scene = Scene::new((1920, 1080), nine_by_six(), 25.0, (15.0, 30.0, 0.0), 1600.0);
        let look = Look {
            noise_sigma: 0.005,
            seed: 3,
            ..Look::default()
        };
        let image = render(&scene, look);
        let started = std::time::Instant::now();
        let detection = detect_chessboard(&image, scene.pattern).unwrap();
        let elapsed = started.elapsed();
        let (rms, max) = corner_errors(&detection.corners, &scene.true_corners());
        eprintln!(
            "1920×1080, squares ~{:.0} px: RMS {rms:.4} px, max {max:.4} px, residual {:.3} px, \
             detection took {elapsed:?}",
            (scene.true_corners()[1] - scene.true_corners()[0]).norm(),
            detection.refinement_residual_px
        );
        assert!(rms < 0.05, "RMS {rms} px");
    }

    #[test]
    fn refinement_is_unbiased_on_a_blurred_corner() {
        // A lone X-junction at a known sub-pixel position, blurred: the fixed point must
        // land on it, whatever the start within the window.
        let scene = Scene::new(
            (200, 160),
            ChessboardPattern::new(4, 3).unwrap(),
            30.0,
            (7.0, 0.0, 0.0),
            260.0,
        );
        let image = render(
            &scene,
            Look {
                blur_sigma_px: 1.5,
                ..Look::default()
            },
        );
        let truth = scene.true_corners()[5];
        for start in [Vector2::new(1.5, -1.0), Vector2::new(-2.0, 2.0)] {
            let refined = refine_corner(&image, truth + start, 12.0).unwrap();
            let error = (refined.position - truth).norm();
            assert!(error < 0.03, "from {start:?}: {error} px");
        }
    }

    /// One stress condition: how the scenes are posed and degraded.
    struct Condition {
        name: &'static str,
        tilt_deg: (f64, f64),
        look: Look,
        clutter: bool,
        /// Margin and frame, in squares.
        border: (f64, f64),
    }

    /// What the detector did over a condition's scenes.
    #[derive(Debug, Default)]
    struct Tally {
        scenes: usize,
        found: usize,
        /// Found, but with a corner more than [`WRONG_CORNER_PX`] from the truth: a board
        /// mis-ordered or grown past its edge. Must never happen.
        wrong: usize,
        squared_error: f64,
        corners: usize,
        max_error: f64,
    }

    /// A detected corner this far from the truth is a wrong answer, not an inaccurate one.
    const WRONG_CORNER_PX: f64 = 2.0;

    impl Tally {
        fn rms(&self) -> f64 {
            (self.squared_error / self.corners.max(1) as f64).sqrt()
        }

        fn rate(&self) -> f64 {
            self.found as f64 / self.scenes as f64
        }
    }

    /// A 9×6 board rolled at random, tilted by an angle in `tilt_deg` about a random axis in
    /// the image plane, as near the camera as it fits whole (margin and frame included).
    fn random_scene(rng: &mut StdRng, tilt_deg: (f64, f64), border: (f64, f64)) -> Scene {
        let roll = rng.random_range(0.0..360.0);
        let tilt = rng.random_range(tilt_deg.0..=tilt_deg.1);
        let axis = rng.random_range(0.0..TAU);
        let mut distance = 380.0;
        loop {
            let mut scene = Scene::new(
                (640, 480),
                nine_by_six(),
                25.0,
                (roll, tilt * axis.cos(), tilt * axis.sin()),
                distance,
            );
            scene.margin_squares = border.0;
            scene.frame_squares = border.1;
            if scene.fits_whole(6.0) || distance > 2000.0 {
                return scene;
            }
            distance *= 1.08;
        }
    }

    impl Scene {
        /// Whether the whole board (squares, margin, frame) lies at least `border_px` inside
        /// the image.
        fn fits_whole(&self, border_px: f64) -> bool {
            let s = self.square_mm;
            let out = self.margin_squares + self.frame_squares;
            let (x0, x1) = (-(1.0 + out) * s, (self.pattern.columns as f64 + out) * s);
            let (y0, y1) = (-(1.0 + out) * s, (self.pattern.rows as f64 + out) * s);
            (0..=40).all(|k| {
                let t = k as f64 / 40.0;
                [
                    (x0 + (x1 - x0) * t, y0),
                    (x0 + (x1 - x0) * t, y1),
                    (x0, y0 + (y1 - y0) * t),
                    (x1, y0 + (y1 - y0) * t),
                ]
                .iter()
                .all(|&(x, y)| {
                    self.camera
                        .project(&(self.board_to_camera * Point3::new(x, y, 0.0)))
                        .is_some_and(|p| {
                            p.x >= border_px
                                && p.y >= border_px
                                && p.x <= self.camera.width as f64 - 1.0 - border_px
                                && p.y <= self.camera.height as f64 - 1.0 - border_px
                        })
                })
            })
        }
    }

    fn run_condition(condition: &Condition, scenes: usize, seed: u64) -> Tally {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut tally = Tally::default();
        for k in 0..scenes {
            let mut scene = random_scene(&mut rng, condition.tilt_deg, condition.border);
            if condition.clutter {
                scene = scene.with_clutter(seed * 1000 + k as u64);
            }
            let look = Look {
                seed: seed * 1000 + k as u64,
                ..condition.look
            };
            let image = render(&scene, look);
            tally.scenes += 1;
            let detection = match detect_chessboard(&image, scene.pattern) {
                Ok(detection) => detection,
                Err(e) => {
                    eprintln!("  {} scene {k}: {e}", condition.name);

                    continue;
                }
            };
            tally.found += 1;
            let truth = scene.true_corners();
            let errors: Vec<f64> = detection
                .corners
                .iter()
                .zip(&truth)
                .map(|(d, t)| (d - t).norm())
                .collect();
            let max = errors.iter().copied().fold(0.0, f64::max);
            if max > WRONG_CORNER_PX {
                tally.wrong += 1;
                continue;
            }
            tally.squared_error += errors.iter().map(|e| e * e).sum::<f64>();
            tally.corners += errors.len();
            tally.max_error = tally.max_error.max(max);
        }
        tally
    }

    /// Scenes per stress condition.
    const STRESS_SCENES: usize = 12;

    /// A condition on a one-square margin without a frame or clutter.
    fn uncluttered(name: &'static str, tilt_deg: (f64, f64), look: Look) -> Condition {
        Condition {
            name,
            tilt_deg,
            look,
            clutter: false,
            border: (1.0, 0.0),
        }
    }

    /// A condition among clutter, on a thin margin inside a frame.
    fn cluttered(name: &'static str, tilt_deg: (f64, f64), look: Look) -> Condition {
        Condition {
            name,
            tilt_deg,
            look,
            clutter: true,
            border: (0.3, 0.3),
        }
    }

    /// The stress conditions: (condition, least detection rate, largest RMS corner error px).
    fn stress_conditions() -> [(Condition, f64, f64); 10] {
        let plain = Look {
            light_ratio: 1.0,
            ..Look::default()
        };
        let blurred = |blur_sigma_px| Look {
            blur_sigma_px,
            ..plain
        };
        let noisy = |noise_sigma| Look {
            noise_sigma,
            ..plain
        };
        [
            (uncluttered("tilt 0-30°", (0.0, 30.0), plain), 1.0, 0.05),
            (uncluttered("tilt 30-50°", (30.0, 50.0), plain), 1.0, 0.05),
            (uncluttered("tilt 50-60°", (50.0, 60.0), plain), 0.9, 0.08),
            (
                uncluttered("blur σ 1.5 px", (0.0, 40.0), blurred(1.5)),
                1.0,
                0.08,
            ),
            (
                uncluttered("blur σ 2.5 px", (0.0, 40.0), blurred(2.5)),
                0.9,
                0.15,
            ),
            (
                uncluttered("noise σ 0.03", (0.0, 40.0), noisy(0.03)),
                1.0,
                0.1,
            ),
            (
                uncluttered("noise σ 0.06", (0.0, 40.0), noisy(0.06)),
                0.9,
                0.2,
            ),
            (
                uncluttered(
                    "light 4:1",
                    (0.0, 40.0),
                    Look {
                        light_ratio: 4.0,
                        ..plain
                    },
                ),
                1.0,
                0.08,
            ),
            (
                cluttered("clutter, thin margin, frame", (0.0, 40.0), plain),
                1.0,
                0.06,
            ),
            (
                cluttered(
                    "all: tilt 0-45°, blur 1, noise 0.02, light 3:1, clutter",
                    (0.0, 45.0),
                    Look {
                        blur_sigma_px: 1.0,
                        noise_sigma: 0.02,
                        light_ratio: 3.0,
                        ..plain
                    },
                ),
                0.9,
                0.15,
            ),
        ]
    }

    /// The rendered stress test: random poses under each degradation, with the detection rate
    /// and the corner error against the rendering's truth (printed with `--nocapture`; the
    /// bounds are what each condition must keep).
    #[test]
    fn stress_detection_rate_and_corner_error_per_condition() {
        let mut failures = Vec::new();
        eprintln!(
            "{:<58} {:>8} {:>6} {:>9} {:>9}",
            "condition", "found", "wrong", "RMS px", "max px"
        );
        for (seed, (condition, least_rate, largest_rms)) in stress_conditions().iter().enumerate() {
            let tally = run_condition(condition, STRESS_SCENES, seed as u64 + 1);
            eprintln!(
                "{:<58} {:>3}/{:<4} {:>6} {:>9.4} {:>9.4}",
                condition.name,
                tally.found,
                tally.scenes,
                tally.wrong,
                tally.rms(),
                tally.max_error
            );
            if tally.wrong > 0 || tally.rate() < *least_rate || tally.rms() > *largest_rms {
                failures.push(format!("{}: {tally:?}", condition.name));
            }
        }
        assert!(
            failures.is_empty(),
            "conditions out of bounds:\n{}",
            failures.join("\n")
        );
    }

    /// Partly hidden boards are refused cleanly (an error, never a partial or shifted grid):
    /// a dark finger over a corner, and a board running out of the image, which says so.
    #[test]
    fn stress_occluded_and_cropped_boards_are_refused_cleanly() {
        let mut rng = StdRng::seed_from_u64(99);
        let (mut occluded_refused, mut cropped_refused, mut said_cropped) = (0, 0, 0);
        for k in 0..STRESS_SCENES {
            let mut scene = random_scene(&mut rng, (0.0, 40.0), (0.3, 0.3)).with_clutter(k as u64);
            let truth = scene.true_corners();
            let spacing = (truth[1] - truth[0]).norm();
            let hidden = truth[rng.random_range(0..truth.len())];
            let look = Look {
                light_ratio: 1.0,
                dark_occluder: Some((hidden, 0.7 * spacing)),
                ..Look::default()
            };
            match detect_chessboard(&render(&scene, look), scene.pattern) {
                Err(ChessboardError::Incomplete { .. }) => occluded_refused += 1,
                other => eprintln!("occluded scene {k}: {other:?}"),
            }
            // Slide the board sideways until a quarter of its corners leave the image.
            let direction = if k % 2 == 0 { 1.0 } else { -1.0 };
            let step = scene.board_to_camera.translation.vector.z * 0.02;
            let outside = |scene: &Scene| {
                let (w, h) = (scene.camera.width as f64, scene.camera.height as f64);
                scene
                    .true_corners()
                    .iter()
                    .filter(|p| p.x < 0.0 || p.y < 0.0 || p.x > w - 1.0 || p.y > h - 1.0)
                    .count()
            };
            while outside(&scene) < truth.len() / 4 {
                scene.board_to_camera.translation.vector.x += direction * step;
            }
            let plain = Look {
                light_ratio: 1.0,
                ..Look::default()
            };
            match detect_chessboard(&render(&scene, plain), scene.pattern) {
                Err(ChessboardError::Incomplete {
                    cut_by_image_edge, ..
                }) => {
                    cropped_refused += 1;
                    said_cropped += usize::from(cut_by_image_edge);
                }
                Err(ChessboardError::NoBoardFound { .. }) => cropped_refused += 1,
                other => eprintln!("cropped scene {k}: {other:?}"),
            }
        }
        eprintln!(
            "occluded: {occluded_refused}/{STRESS_SCENES} refused as incomplete; cropped: \
             {cropped_refused}/{STRESS_SCENES} refused, {said_cropped} saying the board runs out \
             of the image"
        );
        assert_eq!(occluded_refused, STRESS_SCENES);
        assert_eq!(cropped_refused, STRESS_SCENES);
        assert!(
            said_cropped >= STRESS_SCENES * 3 / 4,
            "{said_cropped} said cropped"
        );
    }

    /// Regression for the issue's photographs, rendered: a chessboard-like pattern right
    /// beside the board (a monitor showing a board), its rows on the board's row lines, must
    /// not extend the grid past the board's edge. (A pattern of the board's own square size
    /// and phase there would be a larger board, and is refused as one.)
    #[test]
    fn a_checker_pattern_beside_the_board_is_not_grown_into() {
        let mut scene = Scene::new((640, 480), nine_by_six(), 25.0, (0.0, 0.0, 0.0), 520.0);
        scene.margin_squares = 0.3;
        let truth = scene.true_corners();
        let spacing = truth[1].x - truth[0].x;
        let square = 0.6 * spacing;
        let left = truth[8].x + spacing * 1.35;
        for b in 0..9i32 {
            for a in 0..4i32 {
                let x = left + a as f64 * square;
                let y = truth[0].y - spacing + b as f64 * square;
                scene.clutter.push(ClutterRectangle {
                    x: (x, x + square),
                    y: (y, y + square),
                    value: if (a + b).rem_euclid(2) == 0 {
                        DARK
                    } else {
                        LIGHT
                    },
                });
            }
        }
        let detection = detect_chessboard(&render(&scene, Look::default()), scene.pattern)
            .unwrap_or_else(|e| panic!("{e}"));
        let (_, max) = corner_errors(&detection.corners, &truth);
        assert!(max < 0.2, "max error {max} px");
    }
}
