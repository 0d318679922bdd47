//! ChArUco boards: a chessboard whose light squares carry ArUco markers, so that every
//! chessboard corner can be identified from the markers around it and a board that is only
//! partly visible (occluded, cropped, seen at a steep angle) still gives identified corners.
//!
//! [`CharucoBoard`] is the board's layout in OpenCV's convention (OpenCV 4.6 and later, not
//! its "legacy" pattern), so a board printed from `cv2.aruco.CharucoBoard` reads here with
//! the same corner ids and board coordinates:
//! - squares `squares_x × squares_y`, board frame origin at the outer top-left corner of the
//!   squares, x along the rows to the right and y down the printed board, z = 0;
//! - square (0, 0) is dark; the light squares, (x + y) odd, each hold a marker centred in it;
//!   marker ids count 0, 1, 2, … over the light squares row by row (y outer, x inner), and a
//!   marker's corners run top-left, top-right, bottom-right, bottom-left as printed;
//! - inner corner (c, r), c < squares_x − 1, r < squares_y − 1, lies at ((c+1)·s, (r+1)·s) and
//!   has id `r·(squares_x − 1) + c`.
//!
//! [`detect_charuco`] finds the board's markers ([`crate::aruco_detect`]) and interpolates
//! its corners: each inner corner touches exactly two light squares, and when both of their
//! markers are seen (OpenCV's `minMarkers = 2`) the homography of their eight corners predicts
//! the chessboard corner, which is then refined as an X-junction
//! ([`crate::chessboard`]'s gradient-orthogonality refinement) in a window small enough to
//! leave the markers' bits out, and checked for the chessboard's colours around it. Corners
//! next to an occluded or missing marker are not returned; every other corner is, whatever
//! happens elsewhere on the board.
//!
//! It is not a board generator (print boards with OpenCV or any tool that uses its
//! dictionaries) and does not estimate the board's pose (see [`crate::intrinsics`]).

use std::collections::HashMap;

use nalgebra::{Matrix3, Point2, Point3, Vector2};
use thiserror::Error;

use crate::GrayImage;
use crate::aruco::{ArucoError, BORDER_CELLS, Dictionary, DictionaryName};
use crate::aruco_detect::{DetectedMarker, detect_markers};
use crate::chessboard::refine_corner;
use crate::geometry::{apply, view_homography};

/// Largest distance between a marker corner and where the homography of both markers around
/// a chessboard corner puts it, as a fraction of the marker's side in the image: farther, the
/// two markers are not where the board has them (a false or misplaced detection, which is off
/// by a square or more, about 1.6 marker sides on common boards). Rendered boards fit within
/// 0.57 px (0.03 of the side); OpenCV's photographed tutorial board, with its phone lens's
/// distortion and JPEG artefacts, within 1.21 px (0.055 of a 22 px side), so 0.04 refused one
/// of its corners that OpenCV finds.
const MAX_PAIR_FIT_FRACTION: f64 = 0.08;

/// Floor of that distance, px: corner noise on small markers.
const MIN_PAIR_FIT_TOLERANCE_PX: f64 = 1.0;

/// The refinement window reaches at most this fraction of the way from the corner to the
/// nearest marker bit: the bits differ between the two markers, so they would pull the corner
/// off its point symmetry.
const WINDOW_TO_BITS_FRACTION: f64 = 0.9;

/// A refined corner may move from its prediction by at most this fraction of the quiet zone
/// between a square's corner and its marker: farther, it found a marker's corner instead.
const MAX_REFINE_DRIFT_FRACTION: f64 = 0.5;

/// Least contrast between the light and the dark squares next to a corner, as a fraction of
/// the lighter: an occluder over the corner, with both markers still seen, fails it.
const MIN_CORNER_CONTRAST: f64 = 0.25;

/// What is wrong with a board's parameters.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CharucoError {
    /// Fewer than two squares along a side: no inner corner.
    #[error("a ChArUco board needs at least 2×2 squares, got {squares_x}×{squares_y}")]
    TooFewSquares {
        /// Squares along x.
        squares_x: u32,
        /// Squares along y.
        squares_y: u32,
    },
    /// Square or marker size not positive, or the marker does not fit in its square.
    #[error(
        "square {square_mm} mm and marker {marker_mm} mm: both must be positive and the marker \
         smaller than the square"
    )]
    BadLengths {
        /// Square side, mm.
        square_mm: f64,
        /// Marker side, mm.
        marker_mm: f64,
    },
    /// The board has more markers than the dictionary.
    #[error("a {squares_x}×{squares_y} board has {needed} markers, {dictionary} only {available}")]
    DictionaryTooSmall {
        /// Squares along x.
        squares_x: u32,
        /// Squares along y.
        squares_y: u32,
        /// Markers the board needs.
        needed: usize,
        /// Dictionary name.
        dictionary: DictionaryName,
        /// Markers in it.
        available: usize,
    },
    /// The dictionary could not be loaded.
    #[error(transparent)]
    Dictionary(#[from] ArucoError),
}

/// A ChArUco board's layout (see the module documentation for the convention).
#[derive(Debug, Clone, PartialEq)]
pub struct CharucoBoard {
    squares_x: u32,
    squares_y: u32,
    square_mm: f64,
    marker_mm: f64,
    dictionary: Dictionary,
    /// Square (x, y) of each marker id.
    marker_squares: Vec<(u32, u32)>,
}

impl CharucoBoard {
    /// A board of `squares_x × squares_y` squares of `square_mm`, markers of `marker_mm` from
    /// `dictionary`.
    pub fn new(
        squares_x: u32,
        squares_y: u32,
        square_mm: f64,
        marker_mm: f64,
        dictionary: DictionaryName,
    ) -> Result<Self, CharucoError> {
        if squares_x < 2 || squares_y < 2 {
            return Err(CharucoError::TooFewSquares {
                squares_x,
                squares_y,
            });
        }
        let lengths_ok = square_mm.is_finite()
            && marker_mm.is_finite()
            && marker_mm > 0.0
            && marker_mm < square_mm;
        if !lengths_ok {
            return Err(CharucoError::BadLengths {
                square_mm,
                marker_mm,
            });
        }
        let dictionary = Dictionary::predefined(dictionary)?;
        let marker_squares: Vec<(u32, u32)> = (0..squares_y)
            .flat_map(|y| (0..squares_x).map(move |x| (x, y)))
            .filter(|&(x, y)| (x + y) % 2 == 1)
            .collect();
        if marker_squares.len() > dictionary.markers.len() {
            return Err(CharucoError::DictionaryTooSmall {
                squares_x,
                squares_y,
                needed: marker_squares.len(),
                dictionary: dictionary.name,
                available: dictionary.markers.len(),
            });
        }
        Ok(Self {
            squares_x,
            squares_y,
            square_mm,
            marker_mm,
            dictionary,
            marker_squares,
        })
    }

    /// Squares along x and y.
    pub fn squares(&self) -> (u32, u32) {
        (self.squares_x, self.squares_y)
    }

    /// Square side, mm.
    pub fn square_mm(&self) -> f64 {
        self.square_mm
    }

    /// Marker side, mm.
    pub fn marker_mm(&self) -> f64 {
        self.marker_mm
    }

    /// The markers' dictionary.
    pub fn dictionary(&self) -> &Dictionary {
        &self.dictionary
    }

    /// Markers on the board (ids 0 to this − 1).
    pub fn marker_count(&self) -> usize {
        self.marker_squares.len()
    }

    /// Inner chessboard corners (ids 0 to this − 1).
    pub fn corner_count(&self) -> usize {
        ((self.squares_x - 1) * (self.squares_y - 1)) as usize
    }

    /// The square (x, y) that marker `id` sits in.
    pub fn marker_square(&self, id: usize) -> Option<(u32, u32)> {
        self.marker_squares.get(id).copied()
    }

    /// Marker `id`'s outer corners on the board, mm, in its own order (top-left, top-right,
    /// bottom-right, bottom-left as printed).
    pub fn marker_corners(&self, id: usize) -> Option<[Point3<f64>; 4]> {
        let (x, y) = self.marker_square(id)?;
        let quiet = self.quiet_zone_mm();
        let left = x as f64 * self.square_mm + quiet;
        let top = y as f64 * self.square_mm + quiet;
        let m = self.marker_mm;
        Some([
            Point3::new(left, top, 0.0),
            Point3::new(left + m, top, 0.0),
            Point3::new(left + m, top + m, 0.0),
            Point3::new(left, top + m, 0.0),
        ])
    }

    /// Inner corner `id` on the board, mm.
    pub fn corner_point(&self, id: usize) -> Option<Point3<f64>> {
        let (c, r) = self.corner_cell(id)?;
        Some(Point3::new(
            (c + 1) as f64 * self.square_mm,
            (r + 1) as f64 * self.square_mm,
            0.0,
        ))
    }

    /// All inner corners by id, mm.
    pub fn corner_points(&self) -> Vec<Point3<f64>> {
        (0..self.corner_count())
            .filter_map(|id| self.corner_point(id))
            .collect()
    }

    /// The two markers whose squares touch inner corner `id` (each inner corner touches two
    /// light squares diagonally opposite).
    pub fn adjacent_markers(&self, id: usize) -> Option<[usize; 2]> {
        let (c, r) = self.corner_cell(id)?;
        let mut found = [0usize; 2];
        let mut count = 0;
        for (x, y) in [(c, r), (c + 1, r), (c, r + 1), (c + 1, r + 1)] {
            if (x + y) % 2 == 1 {
                found[count] = self.marker_id(x, y)?;
                count += 1;
            }
        }
        (count == 2).then_some(found)
    }

    /// Corner id's (column, row) among the inner corners.
    fn corner_cell(&self, id: usize) -> Option<(u32, u32)> {
        (id < self.corner_count()).then(|| {
            let columns = (self.squares_x - 1) as usize;
            ((id % columns) as u32, (id / columns) as u32)
        })
    }

    /// The marker in square (x, y): light squares counted row by row.
    fn marker_id(&self, x: u32, y: u32) -> Option<usize> {
        if x >= self.squares_x || y >= self.squares_y || (x + y).is_multiple_of(2) {
            return None;
        }
        self.marker_squares
            .binary_search_by_key(&(y, x), |&(sx, sy)| (sy, sx))
            .ok()
    }

    /// Light margin between a square's edge and its marker, mm.
    fn quiet_zone_mm(&self) -> f64 {
        (self.square_mm - self.marker_mm) / 2.0
    }

    /// Distance from an inner corner to the nearest bit of an adjacent marker, along each
    /// board axis, mm.
    fn corner_to_bits_mm(&self) -> f64 {
        let cells = (self.dictionary.marker_size + 2 * BORDER_CELLS) as f64;
        self.quiet_zone_mm() + BORDER_CELLS as f64 * self.marker_mm / cells
    }
}

/// An identified chessboard corner of a ChArUco board.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CharucoCorner {
    /// Corner id (see the module documentation).
    pub id: usize,
    /// Image position, px (pixel centres at integers), sub-pixel.
    pub position: Point2<f64>,
}

/// What was found of a ChArUco board in one image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CharucoDetection {
    /// The board's markers seen, by id (ids not on the board and ids seen twice left out).
    pub markers: Vec<DetectedMarker>,
    /// Identified inner corners, by id.
    pub corners: Vec<CharucoCorner>,
}

impl CharucoDetection {
    /// The detected corners as (board point, image point) pairs, for calibration.
    pub fn point_pairs(&self, board: &CharucoBoard) -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
        self.corners
            .iter()
            .filter_map(|corner| Some((board.corner_point(corner.id)?, corner.position)))
            .unzip()
    }
}

/// Finds `board` in `image`: its markers and every inner corner both of whose adjacent
/// markers are seen (see the module documentation). An image without the board gives an empty
/// detection. The result depends only on the image.
pub fn detect_charuco(image: &GrayImage, board: &CharucoBoard) -> CharucoDetection {
    let markers = board_markers(detect_markers(image, &board.dictionary), board);
    let by_id: HashMap<usize, &DetectedMarker> = markers.iter().map(|m| (m.id, m)).collect();
    let corners = (0..board.corner_count())
        .filter_map(|id| interpolate_corner(image, board, &by_id, id))
        .collect();
    CharucoDetection { markers, corners }
}

/// The detected markers that can be this board's: ids on it, each seen once (a second marker
/// of one id is another board or a misread, and either way not to be trusted).
fn board_markers(detected: Vec<DetectedMarker>, board: &CharucoBoard) -> Vec<DetectedMarker> {
    let mut count: HashMap<usize, usize> = HashMap::new();
    for marker in &detected {
        *count.entry(marker.id).or_default() += 1;
    }
    detected
        .into_iter()
        .filter(|m| m.id < board.marker_count() && count.get(&m.id) == Some(&1))
        .collect()
}

/// Corner `id` from its two adjacent markers, or `None` when one is missing, they disagree
/// with the board's layout, or the corner does not refine and show the board's colours.
fn interpolate_corner(
    image: &GrayImage,
    board: &CharucoBoard,
    markers: &HashMap<usize, &DetectedMarker>,
    id: usize,
) -> Option<CharucoCorner> {
    let adjacent = board.adjacent_markers(id)?;
    let mut on_board = Vec::with_capacity(8);
    let mut in_image = Vec::with_capacity(8);
    let mut marker_side_px = f64::INFINITY;
    for marker_id in adjacent {
        let marker = markers.get(&marker_id)?;
        let corners = board.marker_corners(marker_id)?;
        on_board.extend(corners.iter().map(|p| p.xy()));
        in_image.extend(marker.corners);
        marker_side_px = marker_side_px.min(marker.shortest_side_px());
    }
    let map = view_homography(&on_board, &in_image)?;
    let tolerance = (MAX_PAIR_FIT_FRACTION * marker_side_px).max(MIN_PAIR_FIT_TOLERANCE_PX);
    for (b, i) in on_board.iter().zip(&in_image) {
        if (apply(&map, *b)? - i).norm() > tolerance {
            return None;
        }
    }
    let corner_mm = board.corner_point(id)?.xy();
    let predicted = apply(&map, corner_mm)?;
    let to_bits = board.corner_to_bits_mm();
    let to_bits_px = nearest_mapped_distance(&map, corner_mm, to_bits)?;
    // refine_corner's window is half the spacing it is given.
    let refined = refine_corner(image, predicted, 2.0 * WINDOW_TO_BITS_FRACTION * to_bits_px)?;
    let quiet_px = nearest_mapped_distance(&map, corner_mm, board.quiet_zone_mm())?;
    if (refined.position - predicted).norm() > MAX_REFINE_DRIFT_FRACTION * quiet_px {
        return None;
    }
    let shift = refined.position - predicted;
    let cell = board.corner_cell(id)?;
    let in_squares = scale_to_squares(&map, board.square_mm);
    let quiet_in_squares = board.quiet_zone_mm() / board.square_mm;
    shows_board_colours(image, &in_squares, cell, quiet_in_squares / 2.0, shift).then_some(
        CharucoCorner {
            id,
            position: refined.position,
        },
    )
}

/// `map` (board mm to image) taking board coordinates in squares instead.
fn scale_to_squares(map: &Matrix3<f64>, square_mm: f64) -> Matrix3<f64> {
    map * Matrix3::new(square_mm, 0.0, 0.0, 0.0, square_mm, 0.0, 0.0, 0.0, 1.0)
}

/// The shortest image distance from `centre` to the four points `offset_mm` away from it
/// diagonally on the board, px.
fn nearest_mapped_distance(map: &Matrix3<f64>, centre: Point2<f64>, offset_mm: f64) -> Option<f64> {
    let at = apply(map, centre)?;
    let mut nearest = f64::INFINITY;
    for (dx, dy) in [(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)] {
        let p = apply(map, centre + Vector2::new(dx, dy) * offset_mm)?;
        nearest = nearest.min((p - at).norm());
    }
    Some(nearest)
}

/// Whether the squares around corner (c, r) show the chessboard: the two light squares
/// (their quiet zones, `offset_squares` into them diagonally) clearly lighter than the two dark
/// ones. `shift` moves the samples with the refined corner.
fn shows_board_colours(
    image: &GrayImage,
    map: &Matrix3<f64>,
    (column, row): (u32, u32),
    offset_squares: f64,
    shift: Vector2<f64>,
) -> bool {
    let corner_in_squares = Point2::new(column as f64 + 1.0, row as f64 + 1.0);
    // The squares above-left and below-right of corner (c, r) are (c, r) and (c+1, r+1),
    // light (a marker's) when c + r is odd; the other diagonal is then dark.
    let main_diagonal_light = (column + row) % 2 == 1;
    let mut light = f64::INFINITY;
    let mut dark = f64::NEG_INFINITY;
    for (dx, dy) in [(1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0)] {
        let Some(p) = apply(
            map,
            corner_in_squares + Vector2::new(dx, dy) * offset_squares,
        ) else {
            return false;
        };
        let value = f64::from(image.sample(p.x + shift.x, p.y + shift.y));
        if (dx * dy > 0.0) == main_diagonal_light {
            light = light.min(value);
        } else {
            dark = dark.max(value);
        }
    }
    light > 0.0 && light - dark >= MIN_CORNER_CONTRAST * light
}

#[cfg(test)]
mod tests {
    use super::*;

    fn board_7x5() -> CharucoBoard {
        CharucoBoard::new(7, 5, 30.0, 22.0, DictionaryName::Aruco5x5_100).unwrap()
    }

    /// The figures `cv2.aruco.CharucoBoard((7, 5), 30, 22, DICT_5X5_100)` gives in OpenCV
    /// 5.1 (`getObjPoints`, `getIds`, `getChessboardCorners`).
    #[test]
    fn the_layout_is_opencvs() {
        let board = board_7x5();
        assert_eq!(board.marker_count(), 17);
        assert_eq!(board.corner_count(), 24);
        let corners = |id| board.marker_corners(id).unwrap().map(|p| (p.x, p.y));
        assert_eq!(
            corners(0),
            [(34.0, 4.0), (56.0, 4.0), (56.0, 26.0), (34.0, 26.0)]
        );
        assert_eq!(corners(2)[0], (154.0, 4.0));
        assert_eq!(corners(3)[0], (4.0, 34.0));
        assert_eq!(corners(4)[0], (64.0, 34.0));
        assert_eq!(board.corner_point(0), Some(Point3::new(30.0, 30.0, 0.0)));
        assert_eq!(board.corner_point(6), Some(Point3::new(30.0, 60.0, 0.0)));
        assert_eq!(board.corner_point(24), None);
        // Corner 0 touches squares (1, 0) and (0, 1): markers 0 and 3.
        assert_eq!(board.adjacent_markers(0), Some([0, 3]));
        // Corner 1 touches (1, 0) and (2, 1): markers 0 and 4.
        assert_eq!(board.adjacent_markers(1), Some([0, 4]));
    }

    #[test]
    fn every_marker_square_maps_back_to_its_id_on_odd_and_even_widths() {
        for (x, y) in [(7, 5), (6, 4), (5, 8), (2, 2)] {
            let board = CharucoBoard::new(x, y, 20.0, 15.0, DictionaryName::Aruco4x4_50).unwrap();
            for id in 0..board.marker_count() {
                let (sx, sy) = board.marker_square(id).unwrap();
                assert_eq!(board.marker_id(sx, sy), Some(id), "{x}×{y} id {id}");
            }
            for corner in 0..board.corner_count() {
                let [a, b] = board.adjacent_markers(corner).unwrap();
                assert_ne!(a, b);
            }
        }
    }

    #[test]
    fn impossible_boards_are_refused() {
        let error = CharucoBoard::new(1, 5, 30.0, 22.0, DictionaryName::Aruco4x4_50);
        assert!(matches!(error, Err(CharucoError::TooFewSquares { .. })));
        let error = CharucoBoard::new(7, 5, 30.0, 30.0, DictionaryName::Aruco4x4_50);
        assert!(matches!(error, Err(CharucoError::BadLengths { .. })));
        // 11×11 squares hold 60 markers; 4×4_50 has 50.
        let error = CharucoBoard::new(11, 11, 30.0, 22.0, DictionaryName::Aruco4x4_50);
        assert!(
            matches!(
                error,
                Err(CharucoError::DictionaryTooSmall { needed: 60, .. })
            ),
            "{error:?}"
        );
    }
}
