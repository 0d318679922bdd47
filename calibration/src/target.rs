//! The calibration target a user shows the camera, as one type: what `rig calibrate
//! intrinsics` turns each board image into (board points and their pixels) whatever the board.
//!
//! A chessboard must be seen whole ([`crate::chessboard`] refuses anything less); a ChArUco
//! board gives whatever corners it can identify ([`crate::charuco`]), so a view that is partly
//! occluded or out of the frame still counts, provided its corners fix a homography.

use std::fmt;

use nalgebra::{Matrix2, Point3, Vector2};
use thiserror::Error;

use crate::GrayImage;
use crate::charuco::{CharucoBoard, detect_charuco};
use crate::chessboard::{ChessboardError, ChessboardPattern, detect_chessboard};
use crate::intrinsics::BoardView;

/// Fewest identified ChArUco corners a view must give to be used: four fix a homography, a
/// couple more keep one misplaced corner from deciding the view's pose.
pub const MIN_CHARUCO_CORNERS: usize = 6;

/// Least RMS distance of a view's corners from their best-fit line, in squares: corners on
/// one row (or a diagonal) of the board fix no homography.
const MIN_SPREAD_SQUARES: f64 = 0.25;

/// RMS distance of the points from their total-least-squares line, mm.
fn spread_across_line_mm(points: &[Point3<f64>]) -> f64 {
    let count = points.len().max(1) as f64;
    let centroid = points.iter().map(|p| p.xy().coords).sum::<Vector2<f64>>() / count;
    let scatter = points.iter().fold(Matrix2::zeros(), |sum, p| {
        let d = p.xy().coords - centroid;
        sum + d * d.transpose()
    });
    let eigen = scatter.symmetric_eigen();
    (eigen.eigenvalues.min().max(0.0) / count).sqrt()
}

/// A calibration board.
#[derive(Debug, Clone, PartialEq)]
pub enum CalibrationTarget {
    /// A plain chessboard of `pattern` inner corners, squares of `square_mm`.
    Chessboard {
        /// Inner corners.
        pattern: ChessboardPattern,
        /// Square side, mm.
        square_mm: f64,
    },
    /// A ChArUco board.
    Charuco(CharucoBoard),
}

/// Why an image gave no usable view.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TargetError {
    /// The chessboard detector's refusal.
    #[error(transparent)]
    Chessboard(#[from] ChessboardError),
    /// Too few ChArUco corners were identified.
    #[error(
        "only {found} ChArUco corners identified ({markers} markers), at least {needed} needed"
    )]
    TooFewCorners {
        /// Corners identified.
        found: usize,
        /// Markers identified.
        markers: usize,
        /// Corners needed.
        needed: usize,
    },
    /// The corners lie (nearly) on one line of the board and fix no homography.
    #[error("the {found} ChArUco corners identified lie on one line of the board")]
    Collinear {
        /// Corners identified.
        found: usize,
    },
}

impl CalibrationTarget {
    /// The board points and pixels this image shows of the target.
    pub fn detect(&self, image: &GrayImage) -> Result<BoardView, TargetError> {
        match self {
            Self::Chessboard { pattern, square_mm } => {
                let detection = detect_chessboard(image, *pattern)?;
                Ok(BoardView {
                    board_points: pattern.board_points(*square_mm),
                    image_points: detection.corners,
                })
            }
            Self::Charuco(board) => {
                let detection = detect_charuco(image, board);
                let found = detection.corners.len();
                if found < MIN_CHARUCO_CORNERS {
                    return Err(TargetError::TooFewCorners {
                        found,
                        markers: detection.markers.len(),
                        needed: MIN_CHARUCO_CORNERS,
                    });
                }
                let (board_points, image_points) = detection.point_pairs(board);
                if spread_across_line_mm(&board_points) < MIN_SPREAD_SQUARES * board.square_mm() {
                    return Err(TargetError::Collinear { found });
                }
                Ok(BoardView {
                    board_points,
                    image_points,
                })
            }
        }
    }
}

impl fmt::Display for CalibrationTarget {
    /// How the calibration history names the board, e.g. `chessboard 9x6 25 mm` or
    /// `ChArUco 7x5 squares 30 mm, markers 22 mm 5X5_100`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Chessboard { pattern, square_mm } => {
                write!(f, "chessboard {pattern} {square_mm} mm")
            }
            Self::Charuco(board) => {
                let (x, y) = board.squares();
                write!(
                    f,
                    "ChArUco {x}x{y} squares {} mm, markers {} mm {}",
                    board.square_mm(),
                    board.marker_mm(),
                    board.dictionary().name
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aruco::DictionaryName;

    #[test]
    fn corners_along_one_row_are_refused_and_a_blank_image_is_too_few() {
        let row: Vec<Point3<f64>> = (0..6)
            .map(|k| Point3::new(k as f64 * 30.0, 60.0, 0.0))
            .collect();
        assert!(spread_across_line_mm(&row) < 1e-9);
        let mut block = row.clone();
        block.push(Point3::new(0.0, 90.0, 0.0));
        block.push(Point3::new(30.0, 90.0, 0.0));
        assert!(spread_across_line_mm(&block) > MIN_SPREAD_SQUARES * 30.0);

        let board = CharucoBoard::new(7, 5, 30.0, 22.0, DictionaryName::Aruco5x5_100).unwrap();
        let target = CalibrationTarget::Charuco(board);
        let blank = GrayImage::new(64, 48, vec![0.5; 64 * 48]);
        assert!(matches!(
            target.detect(&blank),
            Err(TargetError::TooFewCorners { found: 0, .. })
        ));
        assert_eq!(
            target.to_string(),
            "ChArUco 7x5 squares 30 mm, markers 22 mm 5X5_100"
        );
    }
}
