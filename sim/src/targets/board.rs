//! The printed chessboard: its geometry and albedos, and its radiance image at any pose, with
//! the footprint test that lets a pixel inside one square take a single sample.

use super::lens::gaussian_blur;
use super::pixels::render_pixels;
use super::scene::visible_half_height_mm;
use crate::scene::RigGeometry;
use calibration::CameraModel;
use nalgebra::{Isometry3, Point2, Point3, Vector3};

/// Radiance of an occluder disc (an unlit clamp or finger in front of the board): dark, but not
/// black, as such things are under room light.
const OCCLUDER_RADIANCE: f64 = 0.03;

/// A pixel footprint counts as inside a region only when its corners clear the region's edges by
/// this share of the footprint's size: the footprint's edges are images of straight pixel edges
/// through the lens and bulge by far less (≈1e-6 of a pixel for any real distortion).
const FOOTPRINT_CLEARANCE: f64 = 1e-3;

/// A printed chessboard.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChessboardTarget {
    /// Inner corners along the board's x axis.
    pub columns: u32,
    /// Inner corners along the board's y axis.
    pub rows: u32,
    /// Side of a square, mm.
    pub square_mm: f64,
    /// Width of the light border around the squares, mm.
    pub margin_mm: f64,
    /// Albedo of the dark squares.
    pub dark_albedo: f64,
    /// Albedo of the light squares and the margin.
    pub light_albedo: f64,
}

impl ChessboardTarget {
    /// A board of `columns`×`rows` inner corners, `square_mm` squares, a one-square margin, and
    /// the albedos of laser-printed matte paper.
    pub fn new(columns: u32, rows: u32, square_mm: f64) -> Self {
        Self {
            columns,
            rows,
            square_mm,
            margin_mm: square_mm,
            dark_albedo: 0.05,
            light_albedo: 0.85,
        }
    }

    /// Inner corner (c, r) in the board frame, mm.
    pub fn corner(&self, column: u32, row: u32) -> Point3<f64> {
        Point3::new(
            column as f64 * self.square_mm,
            row as f64 * self.square_mm,
            0.0,
        )
    }

    /// All inner corners in the board frame, row by row (column index fastest).
    pub fn corners(&self) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|r| (0..self.columns).map(move |c| (c, r)))
            .map(|(c, r)| self.corner(c, r))
            .collect()
    }

    /// The centre of the inner-corner grid, board frame, mm.
    pub fn centre(&self) -> Point3<f64> {
        Point3::new(
            (self.columns as f64 - 1.0) * self.square_mm / 2.0,
            (self.rows as f64 - 1.0) * self.square_mm / 2.0,
            0.0,
        )
    }

    /// Whether the square whose lower corner (smallest x and y) is inner corner (a, b) is dark;
    /// a and b run from −1 to columns−1 and rows−1. The square at (−1, −1) is dark.
    pub fn is_dark(&self, a: i64, b: i64) -> bool {
        (a + b).rem_euclid(2) == 0
    }

    /// The board's outer edge (squares and margin): x range and y range, board frame, mm.
    pub fn outline(&self) -> ((f64, f64), (f64, f64)) {
        let s = self.square_mm;
        let m = self.margin_mm;
        (
            (-s - m, self.columns as f64 * s + m),
            (-s - m, self.rows as f64 * s + m),
        )
    }

    /// Width and height of the whole board (squares and margin), mm.
    pub fn size_mm(&self) -> (f64, f64) {
        let ((x0, x1), (y0, y1)) = self.outline();
        (x1 - x0, y1 - y0)
    }

    /// Points along the board's outer edge, `per_side` to a side, board frame: what must stay
    /// inside the image for the whole board to be seen (edges bend under distortion, so the
    /// corners alone do not suffice).
    pub fn outline_points(&self, per_side: usize) -> Vec<Point3<f64>> {
        let ((x0, x1), (y0, y1)) = self.outline();
        let per_side = per_side.max(1);
        let mut points = Vec::with_capacity(4 * per_side);
        for k in 0..per_side {
            let t = k as f64 / per_side as f64;
            points.push(Point3::new(x0 + (x1 - x0) * t, y0, 0.0));
            points.push(Point3::new(x1, y0 + (y1 - y0) * t, 0.0));
            points.push(Point3::new(x1 - (x1 - x0) * t, y1, 0.0));
            points.push(Point3::new(x0, y1 - (y1 - y0) * t, 0.0));
        }
        points
    }

    /// A board sized for a rig's field of view at the turntable: 8×5 inner corners (one count
    /// even, one odd, so its orientation is unambiguous) spanning 60 % of the visible height.
    pub fn for_rig(rig: &RigGeometry) -> Self {
        let (columns, rows) = (8, 5);
        let half_height = visible_half_height_mm(rig);
        // (rows + 1) squares plus a one-square margin on each side.
        let square_mm = 1.2 * half_height / (rows as f64 + 3.0);
        Self::new(columns, rows, square_mm)
    }
}

/// How a board image is rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardRenderOptions {
    /// Sub-samples per pixel along each axis (1: one sample at the pixel centre).
    pub supersampling: u32,
    /// Gaussian blur of the rendered image (defocus, lens), pixels; 0 for none.
    pub blur_sigma_px: f64,
    /// Brightness ratio from the dimmest to the brightest corner of the board (uneven lighting
    /// rising along the board's x+y diagonal); 1 for even lighting.
    pub illumination_gradient: f64,
    /// A dark disc in front of the board: centre and radius in pixels.
    pub occluder: Option<(Point2<f64>, f64)>,
    /// Radiance beyond the board.
    pub background: f64,
    /// Irradiance on the board (its mean when there is a gradient).
    pub irradiance: f64,
}

impl Default for BoardRenderOptions {
    /// 4×4 supersampling, sharp, evenly lit so that light squares read ≈65 % of full scale with
    /// the default sensor, a dim background.
    fn default() -> Self {
        Self {
            supersampling: 4,
            blur_sigma_px: 0.0,
            illumination_gradient: 1.0,
            occluder: None,
            background: 0.15,
            irradiance: 1.25,
        }
    }
}

/// Radiance image (row-major f32, photometric-stereo units) of the board at `camera_from_board`
/// (`x_cam = camera_from_board · x_board`).
pub fn render_chessboard(
    camera: &CameraModel,
    target: &ChessboardTarget,
    camera_from_board: &Isometry3<f64>,
    options: &BoardRenderOptions,
) -> Vec<f32> {
    let board = BoardGeometry::new(target, camera_from_board);
    let ((x0, x1), (y0, y1)) = target.outline();
    let gradient = options.illumination_gradient.max(f64::MIN_POSITIVE);
    let span = (x1 - x0) + (y1 - y0);
    let irradiance = options.irradiance;
    let illumination = move |q: &Point2<f64>, _: &Point3<f64>| {
        // 0 at the (x0, y0) corner, 1 at the opposite one; the mean stays `irradiance`.
        let along = ((q.x - x0) + (q.y - y0)) / span;
        irradiance * gradient.powf(along - 0.5)
    };
    render_board(camera, &board, options, &illumination)
}

/// A board placed in the camera frame.
pub(super) struct BoardGeometry {
    target: ChessboardTarget,
    board_from_camera: Isometry3<f64>,
    /// Board +z (into the board), camera frame.
    pub(super) normal: Vector3<f64>,
    /// Distance along `normal` from the camera to the board plane (positive when the camera
    /// faces the printed side).
    plane_offset: f64,
}

impl BoardGeometry {
    pub(super) fn new(target: &ChessboardTarget, camera_from_board: &Isometry3<f64>) -> Self {
        let normal = camera_from_board.rotation * Vector3::z();
        Self {
            target: *target,
            board_from_camera: camera_from_board.inverse(),
            normal,
            plane_offset: normal.dot(&camera_from_board.translation.vector),
        }
    }

    /// Where a camera ray meets the printed face: board coordinates and camera-frame point.
    fn hit(&self, ray: &Vector3<f64>) -> Option<(Point2<f64>, Point3<f64>)> {
        let approach = self.normal.dot(ray);
        // The printed face is seen from board −z: the ray must travel along +z.
        if approach <= 0.0 || self.plane_offset <= 0.0 {
            return None;
        }
        let point = Point3::from(ray * (self.plane_offset / approach));
        let q = self.board_from_camera * point;
        Some((Point2::new(q.x, q.y), point))
    }

    /// The surface at board point `q` and the convex region of that surface containing it.
    fn region(&self, q: &Point2<f64>) -> (BoardSurface, Rect) {
        let t = &self.target;
        let s = t.square_mm;
        let (sx1, sy1) = (t.columns as f64 * s, t.rows as f64 * s);
        let ((ox0, ox1), (oy0, oy1)) = t.outline();
        let inf = f64::INFINITY;
        if q.x >= -s && q.x < sx1 && q.y >= -s && q.y < sy1 {
            let a = ((q.x / s).floor() as i64).clamp(-1, t.columns as i64 - 1);
            let b = ((q.y / s).floor() as i64).clamp(-1, t.rows as i64 - 1);
            let surface = if t.is_dark(a, b) {
                BoardSurface::Dark
            } else {
                BoardSurface::Light
            };
            let rect = Rect {
                x: (a as f64 * s, (a + 1) as f64 * s),
                y: (b as f64 * s, (b + 1) as f64 * s),
            };
            return (surface, rect);
        }
        if q.x >= ox0 && q.x <= ox1 && q.y >= oy0 && q.y <= oy1 {
            // The margin, as four strips (each convex).
            let rect = if q.y < -s {
                Rect {
                    x: (ox0, ox1),
                    y: (oy0, -s),
                }
            } else if q.y >= sy1 {
                Rect {
                    x: (ox0, ox1),
                    y: (sy1, oy1),
                }
            } else if q.x < -s {
                Rect {
                    x: (ox0, -s),
                    y: (-s, sy1),
                }
            } else {
                Rect {
                    x: (sx1, ox1),
                    y: (-s, sy1),
                }
            };
            return (BoardSurface::Light, rect);
        }
        // Beyond the board, as four half-planes.
        let rect = if q.x < ox0 {
            Rect {
                x: (-inf, ox0),
                y: (-inf, inf),
            }
        } else if q.x > ox1 {
            Rect {
                x: (ox1, inf),
                y: (-inf, inf),
            }
        } else if q.y < oy0 {
            Rect {
                x: (-inf, inf),
                y: (-inf, oy0),
            }
        } else {
            Rect {
                x: (-inf, inf),
                y: (oy1, inf),
            }
        };
        (BoardSurface::Beyond, rect)
    }

    fn albedo(&self, surface: BoardSurface) -> Option<f64> {
        match surface {
            BoardSurface::Dark => Some(self.target.dark_albedo),
            BoardSurface::Light => Some(self.target.light_albedo),
            BoardSurface::Beyond => None,
        }
    }

    /// Whether a pixel's footprint (its four corner rays) lies in one region of the board or
    /// wholly off it.
    fn footprint_is_uniform(&self, corners: &[Vector3<f64>; 4]) -> bool {
        let hits = corners.map(|c| self.hit(&c).map(|(q, _)| q));
        if hits.iter().all(Option::is_none) {
            // Rays that miss the plane form a half-space of directions: all four miss, all miss.
            return true;
        }
        let Some(points) = hits.iter().copied().collect::<Option<Vec<_>>>() else {
            return false;
        };
        let size = (points[0] - points[3])
            .norm()
            .max((points[1] - points[2]).norm());
        let (_, rect) = self.region(&points[0]);
        points
            .iter()
            .all(|q| rect.contains_with_clearance(q, FOOTPRINT_CLEARANCE * size))
    }
}

/// What a point of the board plane shows.
#[derive(Debug, Clone, Copy, PartialEq)]
enum BoardSurface {
    Dark,
    Light,
    Beyond,
}

/// An axis-aligned rectangle of the board plane (possibly unbounded), convex.
#[derive(Debug, Clone, Copy)]
struct Rect {
    x: (f64, f64),
    y: (f64, f64),
}

impl Rect {
    fn contains_with_clearance(&self, q: &Point2<f64>, clearance: f64) -> bool {
        q.x >= self.x.0 + clearance
            && q.x <= self.x.1 - clearance
            && q.y >= self.y.0 + clearance
            && q.y <= self.y.1 - clearance
    }
}

/// Renders a placed board: albedo × `illumination(board point, camera point)` on the board,
/// `options.background` beyond it; `options.irradiance` and `illumination_gradient` are the
/// caller's business (they live in `illumination`).
pub(super) fn render_board<L>(
    camera: &CameraModel,
    board: &BoardGeometry,
    options: &BoardRenderOptions,
    illumination: &L,
) -> Vec<f32>
where
    L: Fn(&Point2<f64>, &Point3<f64>) -> f64 + Sync,
{
    let occluder = options.occluder;
    // A pixel reaches at most ≈0.71 px from its centre.
    const PIXEL_REACH: f64 = std::f64::consts::FRAC_1_SQRT_2 + 1e-6;
    let needs_supersampling =
        |centre: &Point2<f64>, _: &Vector3<f64>, corners: &[Vector3<f64>; 4]| {
            let occluder_edge =
                occluder.is_some_and(|(c, r)| ((centre - c).norm() - r).abs() <= PIXEL_REACH);
            occluder_edge || !board.footprint_is_uniform(corners)
        };
    let sample = |pixel: &Point2<f64>, ray: &Vector3<f64>| {
        if occluder.is_some_and(|(c, r)| (pixel - c).norm() < r) {
            return OCCLUDER_RADIANCE;
        }
        match board.hit(ray) {
            Some((q, point)) => match board.albedo(board.region(&q).0) {
                Some(albedo) => albedo * illumination(&q, &point),
                None => options.background,
            },
            None => options.background,
        }
    };
    let image = render_pixels(camera, options.supersampling, needs_supersampling, sample);
    gaussian_blur(&image, camera.width, camera.height, options.blur_sigma_px)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_regions_follow_the_convention() {
        let target = ChessboardTarget::new(5, 4, 10.0);
        let board = BoardGeometry::new(&target, &Isometry3::identity());
        let at = |x: f64, y: f64| board.region(&Point2::new(x, y)).0;
        assert_eq!(at(-5.0, -5.0), BoardSurface::Dark);
        assert_eq!(at(5.0, -5.0), BoardSurface::Light);
        assert_eq!(at(-5.0, 5.0), BoardSurface::Light);
        assert_eq!(at(5.0, 5.0), BoardSurface::Dark);
        // Last square (4, 3) → a + b = 7, light; margin light; beyond is beyond.
        assert_eq!(at(45.0, 35.0), BoardSurface::Light);
        assert_eq!(at(-15.0, 20.0), BoardSurface::Light);
        assert_eq!(at(-25.0, 20.0), BoardSurface::Beyond);
        assert_eq!(at(20.0, 65.0), BoardSurface::Beyond);
    }
}
