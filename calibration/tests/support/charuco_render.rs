//! A small projective renderer of a planar ChArUco board for the detection tests, so they
//! need neither the simulator nor OpenCV: a pinhole camera's rays hit the board plane, each
//! pixel straddling an edge is averaged over 8×8 sheared sub-samples (64 distinct x and y
//! offsets, so the truth is not biased by a coarse sub-sample grid), then blur, an occluding
//! rectangle and noise are applied as asked. The background behind the board is a flat grey or,
//! with [`Scene::with_clutter`], a desk of random rectangles, dark squares and decoy ArUco
//! markers (ids the board does not carry, and markers of another dictionary).

use std::collections::HashMap;
use std::f64::consts::TAU;

use calibration::charuco::CharucoBoard;
use calibration::image::gaussian_blur;
use calibration::{CameraModel, GrayImage};
use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

pub const DARK: f32 = 0.06;
pub const LIGHT: f32 = 0.9;
pub const BACKGROUND: f32 = 0.45;
/// Grey of the occluding rectangle (a hand, a clamp).
pub const OCCLUDER: f32 = 0.25;
const SUPERSAMPLES: usize = 8;

/// What is printed: the ChArUco board, or the same chessboard without markers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Print {
    Charuco,
    PlainChessboard,
}

pub struct Scene {
    pub camera: CameraModel,
    pub board: CharucoBoard,
    pub camera_from_board: Isometry3<f64>,
    pub print: Print,
    /// Square (x, y) → marker id.
    marker_at: HashMap<(u32, u32), usize>,
    /// What lies behind the board, image space, later patches on top.
    background: Vec<Patch>,
}

/// One thing on the desk behind the board, an axis-aligned square or rectangle in the image.
#[derive(Debug, Clone, Copy)]
enum Patch {
    Rectangle {
        x0: f64,
        y0: f64,
        x1: f64,
        y1: f64,
        value: f32,
    },
    /// An ArUco marker of `n × n` bits (plus its black border), `size` px wide, light margin
    /// of one cell around it.
    Marker {
        x0: f64,
        y0: f64,
        size: f64,
        bits: u64,
        n: u32,
    },
}

impl Patch {
    fn value_at(&self, x: f64, y: f64) -> Option<f32> {
        match *self {
            Patch::Rectangle {
                x0,
                y0,
                x1,
                y1,
                value,
            } => (x >= x0 && x < x1 && y >= y0 && y < y1).then_some(value),
            Patch::Marker {
                x0,
                y0,
                size,
                bits,
                n,
            } => {
                let cells = n + 2;
                let cell = size / cells as f64;
                let (u, v) = (x - x0, y - y0);
                if u < -cell || v < -cell || u >= size + cell || v >= size + cell {
                    return None;
                }
                if u < 0.0 || v < 0.0 || u >= size || v >= size {
                    return Some(LIGHT);
                }
                let (column, row) = ((u / cell) as u32, (v / cell) as u32);
                if column == 0 || row == 0 || column >= cells - 1 || row >= cells - 1 {
                    return Some(DARK);
                }
                let index = (row - 1) * n + column - 1;
                Some(if (bits >> (n * n - 1 - index)) & 1 == 1 {
                    LIGHT
                } else {
                    DARK
                })
            }
        }
    }
}

/// How the view is degraded.
#[derive(Debug, Clone, Copy, Default)]
pub struct Look {
    pub blur_sigma_px: f64,
    pub noise_sigma: f32,
    /// Image rectangle (x0, y0, x1, y1) painted over the board, px.
    pub occluder: Option<(f64, f64, f64, f64)>,
    pub seed: u64,
}

impl Scene {
    /// The board's centre `distance_mm` in front of the camera, turned by `roll_deg` in its
    /// plane and tilted about the camera's x and y axes.
    pub fn new(
        camera: CameraModel,
        board: CharucoBoard,
        (roll_deg, tilt_x_deg, tilt_y_deg): (f64, f64, f64),
        distance_mm: f64,
        offset_mm: (f64, f64),
    ) -> Self {
        let rotation = Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_x_deg.to_radians())
            * Rotation3::from_axis_angle(&Vector3::y_axis(), tilt_y_deg.to_radians())
            * Rotation3::from_axis_angle(&Vector3::z_axis(), roll_deg.to_radians());
        let (sx, sy) = board.squares();
        let centre = Vector3::new(
            sx as f64 * board.square_mm() / 2.0,
            sy as f64 * board.square_mm() / 2.0,
            0.0,
        );
        let translation = Vector3::new(offset_mm.0, offset_mm.1, distance_mm) - rotation * centre;
        let marker_at = (0..board.marker_count())
            .filter_map(|id| Some((board.marker_square(id)?, id)))
            .collect();
        Self {
            camera,
            board,
            camera_from_board: Isometry3::from_parts(
                Translation3::from(translation),
                UnitQuaternion::from_rotation_matrix(&rotation),
            ),
            print: Print::Charuco,
            marker_at,
            background: Vec::new(),
        }
    }

    /// The scene with a cluttered desk behind the board: 60 grey rectangles, 6 dark squares of
    /// about the board's square size in the image, 6 decoy markers of the board's dictionary
    /// with ids the board does not carry and 4 markers of `other` (another dictionary).
    pub fn with_clutter(mut self, seed: u64, other: &calibration::aruco::Dictionary) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let (width, height) = (self.camera.width as f64, self.camera.height as f64);
        let square_px = self.camera.intrinsics.fx * self.board.square_mm()
            / self.camera_from_board.translation.vector.z;
        for _ in 0..60 {
            let (w, h) = (rng.random_range(8.0..120.0), rng.random_range(8.0..120.0));
            let (x0, y0) = (rng.random_range(-w..width), rng.random_range(-h..height));
            self.background.push(Patch::Rectangle {
                x0,
                y0,
                x1: x0 + w,
                y1: y0 + h,
                value: rng.random_range(0.05..0.95),
            });
        }
        for _ in 0..6 {
            let side = square_px * rng.random_range(0.8..1.2);
            let (x0, y0) = (rng.random_range(0.0..width), rng.random_range(0.0..height));
            self.background.push(Patch::Rectangle {
                x0,
                y0,
                x1: x0 + side,
                y1: y0 + side,
                value: DARK,
            });
        }
        let own = self.board.dictionary().clone();
        let mut decoys = Vec::new();
        for _ in 0..6 {
            decoys.push((
                &own,
                rng.random_range(self.board.marker_count()..own.markers.len()),
            ));
        }
        for _ in 0..4 {
            decoys.push((other, rng.random_range(0..other.markers.len())));
        }
        for (dictionary, id) in decoys {
            let size = square_px * rng.random_range(0.6..1.0);
            self.background.push(Patch::Marker {
                x0: rng.random_range(0.0..width - size),
                y0: rng.random_range(0.0..height - size),
                size,
                bits: dictionary.markers[id],
                n: dictionary.marker_size,
            });
        }
        self
    }

    /// What the desk shows at image position `pixel` behind the board.
    fn background_at(&self, pixel: Point2<f64>) -> f32 {
        self.background
            .iter()
            .rev()
            .find_map(|patch| patch.value_at(pixel.x, pixel.y))
            .unwrap_or(BACKGROUND)
    }

    pub fn project(&self, point: &Point3<f64>) -> Option<Point2<f64>> {
        self.camera.project(&(self.camera_from_board * point))
    }

    /// The board's reflectance at board point (x, y), mm, with a light margin of one square;
    /// `None` beyond it (the background shows).
    fn board_value(&self, x: f64, y: f64) -> Option<f32> {
        let s = self.board.square_mm();
        let (sx, sy) = self.board.squares();
        let (i, j) = ((x / s).floor(), (y / s).floor());
        if i < 0.0 || j < 0.0 || i >= sx as f64 || j >= sy as f64 {
            let beyond = (-x).max(x - sx as f64 * s).max(-y).max(y - sy as f64 * s);
            return (beyond < s).then_some(LIGHT);
        }
        let (i, j) = (i as u32, j as u32);
        if (i + j) % 2 == 0 {
            return Some(DARK);
        }
        let Some(&id) = self.marker_at.get(&(i, j)) else {
            return Some(LIGHT);
        };
        if self.print == Print::PlainChessboard {
            return Some(LIGHT);
        }
        let m = self.board.marker_mm();
        let quiet = (s - m) / 2.0;
        let (u, v) = (x - i as f64 * s - quiet, y - j as f64 * s - quiet);
        if u < 0.0 || v < 0.0 || u >= m || v >= m {
            return Some(LIGHT);
        }
        let dictionary = self.board.dictionary();
        let n = dictionary.marker_size;
        let cells = n + 2;
        let (column, row) = ((u / m * cells as f64) as u32, (v / m * cells as f64) as u32);
        if column == 0 || row == 0 || column >= cells - 1 || row >= cells - 1 {
            return Some(DARK);
        }
        let index = (row - 1) * n + column - 1;
        let bit = (dictionary.markers[id] >> (n * n - 1 - index)) & 1;
        Some(if bit == 1 { LIGHT } else { DARK })
    }

    /// What the pixel position sees.
    fn value_at(&self, pixel: Point2<f64>) -> f32 {
        let ray = self.camera.ray(&pixel).into_inner();
        let normal = self.camera_from_board.rotation * Vector3::z();
        let origin = self.camera_from_board.translation.vector;
        let denominator = normal.dot(&ray);
        if denominator.abs() < 1e-12 {
            return self.background_at(pixel);
        }
        let distance = normal.dot(&origin) / denominator;
        if distance <= 0.0 {
            return self.background_at(pixel);
        }
        let on_board = self
            .camera_from_board
            .inverse_transform_point(&Point3::from(ray * distance));
        self.board_value(on_board.x, on_board.y)
            .unwrap_or_else(|| self.background_at(pixel))
    }
}

pub fn render(scene: &Scene, look: Look) -> GrayImage {
    let (width, height) = (scene.camera.width as usize, scene.camera.height as usize);
    let corners: Vec<f32> = (0..=height)
        .flat_map(|v| (0..=width).map(move |u| (u, v)))
        .map(|(u, v)| scene.value_at(Point2::new(u as f64 - 0.5, v as f64 - 0.5)))
        .collect();
    let mut pixels = vec![0.0f32; width * height];
    for v in 0..height {
        for u in 0..width {
            let corner = |du: usize, dv: usize| corners[(v + dv) * (width + 1) + u + du];
            let uniform = [corner(1, 0), corner(0, 1), corner(1, 1)]
                .iter()
                .all(|&value| value == corner(0, 0));
            pixels[v * width + u] = if uniform {
                corner(0, 0)
            } else {
                let n = SUPERSAMPLES as f64;
                let mut sum = 0.0;
                for sv in 0..SUPERSAMPLES {
                    for su in 0..SUPERSAMPLES {
                        let offset = |major: usize, minor: usize| {
                            (major as f64 + (minor as f64 + 0.5) / n) / n - 0.5
                        };
                        sum += scene.value_at(Point2::new(
                            u as f64 + offset(su, sv),
                            v as f64 + offset(sv, su),
                        ));
                    }
                }
                sum / (SUPERSAMPLES * SUPERSAMPLES) as f32
            };
        }
    }
    if let Some((x0, y0, x1, y1)) = look.occluder {
        for v in 0..height {
            for u in 0..width {
                let (x, y) = (u as f64, v as f64);
                if x >= x0 && x < x1 && y >= y0 && y < y1 {
                    pixels[v * width + u] = OCCLUDER;
                }
            }
        }
    }
    let mut image = GrayImage::new(width as u32, height as u32, pixels);
    if look.blur_sigma_px > 0.0 {
        image = gaussian_blur(&image, look.blur_sigma_px);
    }
    if look.noise_sigma > 0.0 {
        let mut rng = StdRng::seed_from_u64(look.seed);
        for value in &mut image.pixels {
            *value += look.noise_sigma * gaussian(&mut rng);
        }
    }
    image
}

/// Uniform noise of mean 0.5: an image with no board at all.
pub fn noise_image(width: u32, height: u32, seed: u64) -> GrayImage {
    let mut rng = StdRng::seed_from_u64(seed);
    let pixels = (0..width * height).map(|_| rng.random::<f32>()).collect();
    GrayImage::new(width, height, pixels)
}

/// A standard normal sample (Box–Muller).
pub fn gaussian(rng: &mut StdRng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()) as f32
}
