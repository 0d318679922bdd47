//! Calibration targets for the simulator, rendered with exact ground truth: a chessboard at any
//! pose (and a generator of the poses a camera calibration wants), chrome and matte spheres lit
//! by one LED of the rig, and [`CalibrationScene`], which puts a board or a sphere on the
//! simulated turntable so the calibration procedures can drive the simulated rig through the
//! same `Rig` traits as the hardware.
//!
//! Geometry is exact: every sub-sample is a ray through [`CameraModel::ray`] (so the lens
//! distortion is the calibration's own), intersected analytically with the board plane or the
//! sphere. Pixels are area-averaged over an n×n grid of sub-samples; a pixel whose footprint
//! provably lies inside one region of constant reflectance (tested on its four corner rays) takes
//! the single sample at its centre instead, because there the image varies only with the smooth
//! illumination, whose curvature across one pixel is far below the sensor's noise.
//!
//! Radiometry follows [`crate::lights`] and [`crate::render`] (photometric-stereo units: a
//! Lambertian surface of albedo ρ under irradiance E renders `ρ·E·max(n·l, 0)`). A chrome
//! sphere mirrors the LED as a small emitting disc whose radiance is chosen so that its
//! irradiance at the object centre is exactly the LED's `intensity`, so chrome and matte renders
//! of the same LED agree with each other and with the object scans.
//!
//! Chessboard convention (the corner detector is written to it): board frame with inner corner
//! (c, r) at (c·s, r·s, 0); the board's +z points into the board, away from the camera, so a
//! frontal view shows board +x right and +y down. The square spanning x∈[−s,0], y∈[−s,0] is
//! dark and colours alternate over (columns+1)×(rows+1) squares, surrounded by a light margin.

use crate::camera::RadianceSource;
use crate::lights::{LightModel, LightRig};
use crate::scene::RigGeometry;
use crate::sensor::SensorModel;
use crate::synthetic::{SyntheticScanConfig, exact_calibration};
use calibration::CameraModel;
use calibration::file::CalibrationFile;
use nalgebra::{
    Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::f64::consts::TAU;

/// Radiance of an occluder disc (an unlit clamp or finger in front of the board): dark, but not
/// black, as such things are under room light.
const OCCLUDER_RADIANCE: f64 = 0.03;

/// A pixel footprint counts as inside a region only when its corners clear the region's edges by
/// this share of the footprint's size: the footprint's edges are images of straight pixel edges
/// through the lens and bulge by far less (≈1e-6 of a pixel for any real distortion).
const FOOTPRINT_CLEARANCE: f64 = 1e-3;

/// A chrome pixel away from the LED's reflection takes no highlight samples when its reflected
/// rays miss the LED disc by this many times their own spread across the pixel.
const HIGHLIGHT_CLEARANCE: f64 = 2.0;

/// Sub-samples across the diameter of the LED's mirror image: its position in the image is
/// then resolved to about 1/50 of its size (a few thousandths of a pixel for a 2.5–5 mm LED).
pub const HIGHLIGHT_SAMPLES_ACROSS: f64 = 16.0;

/// Most sub-samples per axis for a highlight pixel: 4096 a pixel, for the few pixels (about a
/// dozen) around the mirror image of a LED.
const MAX_HIGHLIGHT_SAMPLING: usize = 64;

/// The PSF is spread over this many standard deviations either side (its tail beyond holds
/// 1e-7 of the energy, far below a saturated highlight's noise).
const PSF_REACH_SIGMAS: f64 = 5.3;

/// Generated board poses keep every point of the board (margin included) this far inside the
/// image, so blur and antialiasing never reach the border.
const POSE_IMAGE_MARGIN_PX: f64 = 4.0;

/// Tilt of generated board poses, degrees: enough for Zhang's method to separate focal length
/// from distance, no more than a corner detector still handles.
const POSE_TILT_DEG: (f64, f64) = (5.0, 45.0);

/// In-plane rotation of generated board poses, degrees either way.
const POSE_ROLL_DEG: f64 = 20.0;

/// Share of the image width a generated board spans (before tilt), smallest and largest.
const POSE_FILL: (f64, f64) = (0.35, 0.75);

/// Generated poses look at the board no more obliquely than this (degrees between the view ray
/// and the board normal), beyond which the squares shrink to slivers.
const POSE_MAX_VIEW_ANGLE_DEG: f64 = 65.0;

/// Attempts per generated pose before giving up on its image cell.
const POSE_ATTEMPTS: usize = 400;

/// Angle of a board standing on the turntable from the table plane, degrees: leaning back from
/// vertical so it faces a camera that looks down on the table.
const TURNTABLE_BOARD_INCLINATION_DEG: f64 = 70.0;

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

/// `count` board poses (`camera_from_board`, reproducible for a `seed`) that keep the whole
/// board, margin included, inside the image: tilted 5–45° about axes in every direction, rolled
/// up to ±20° in the image plane, at distances where the board spans 35–75 % of the image width,
/// and placed in turn at the centre, the edges and the corners of the image so the poses
/// together cover all of it (what a calibration needs to pin down distortion).
///
/// # Panics
/// When the board cannot fit in the image at all (a board far too large for the camera).
pub fn random_board_poses(
    camera: &CameraModel,
    target: &ChessboardTarget,
    count: usize,
    seed: u64,
) -> Vec<Isometry3<f64>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let outline = target.outline_points(12);
    let (board_width, board_height) = target.size_mm();
    let (width, height) = (camera.width as f64, camera.height as f64);
    let k = &camera.intrinsics;
    // Image cells visited in turn: centre, then corners and edges.
    const CELLS: [(f64, f64); 9] = [
        (0.5, 0.5),
        (0.0, 0.0),
        (1.0, 1.0),
        (1.0, 0.0),
        (0.0, 1.0),
        (0.5, 0.0),
        (1.0, 0.5),
        (0.5, 1.0),
        (0.0, 0.5),
    ];
    let mut poses = Vec::with_capacity(count);
    for index in 0..count {
        let (cell_u, cell_v) = CELLS[index % CELLS.len()];
        let pose = (0..POSE_ATTEMPTS).find_map(|attempt| {
            // Later attempts shrink the board in the image so that hard cells still fill.
            let shrink = 1.0 - 0.6 * attempt as f64 / POSE_ATTEMPTS as f64;
            let fill = rng.random_range(POSE_FILL.0..POSE_FILL.1) * shrink;
            let tilt = rng
                .random_range(POSE_TILT_DEG.0..POSE_TILT_DEG.1)
                .to_radians();
            let tilt_axis_angle = rng.random_range(0.0..TAU);
            let roll = rng.random_range(-POSE_ROLL_DEG..POSE_ROLL_DEG).to_radians();
            let jitter_u: f64 = rng.random_range(-0.08..0.08);
            let jitter_v: f64 = rng.random_range(-0.08..0.08);
            // Distance at which the untilted board spans `fill` of the width (and fits the height).
            let distance =
                (k.fx * board_width / (fill * width)).max(k.fy * board_height / (fill * height));
            let half_u = k.fx * board_width / distance / 2.0;
            let half_v = k.fy * board_height / distance / 2.0;
            let u =
                half_u + ((cell_u + jitter_u).clamp(0.0, 1.0)) * (width - 2.0 * half_u).max(0.0);
            let v =
                half_v + ((cell_v + jitter_v).clamp(0.0, 1.0)) * (height - 2.0 * half_v).max(0.0);
            let axis = Unit::new_normalize(Vector3::new(
                tilt_axis_angle.cos(),
                tilt_axis_angle.sin(),
                0.0,
            ));
            let rotation = UnitQuaternion::from_axis_angle(&axis, tilt)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
            let ray = camera.ray(&Point2::new(u - 0.5, v - 0.5));
            let centre_in_camera = Point3::from(ray.into_inner() * (distance / ray.z));
            let translation = centre_in_camera - rotation * target.centre();
            let pose = Isometry3::from_parts(Translation3::from(translation), rotation);
            board_pose_is_usable(camera, &pose, &outline).then_some(pose)
        });
        match pose {
            Some(pose) => poses.push(pose),
            None => panic!(
                "random_board_poses: a {}×{} board of {} mm squares does not fit a {}×{} image",
                target.columns, target.rows, target.square_mm, camera.width, camera.height
            ),
        }
    }
    poses
}

/// Whether the whole board outline projects inside the image (with margin) and the printed face
/// is seen not too obliquely.
fn board_pose_is_usable(
    camera: &CameraModel,
    camera_from_board: &Isometry3<f64>,
    outline: &[Point3<f64>],
) -> bool {
    let normal = camera_from_board.rotation * Vector3::z();
    let centre = camera_from_board.translation.vector;
    // The printed face (board −z) must face the camera: board +z points away from it.
    let cos_view = normal.dot(&centre.normalize());
    if cos_view < POSE_MAX_VIEW_ANGLE_DEG.to_radians().cos() {
        return false;
    }
    let (w, h) = (camera.width as f64, camera.height as f64);
    outline.iter().all(|p| {
        camera.project(&(camera_from_board * p)).is_some_and(|px| {
            px.x >= POSE_IMAGE_MARGIN_PX - 0.5
                && px.y >= POSE_IMAGE_MARGIN_PX - 0.5
                && px.x <= w - 0.5 - POSE_IMAGE_MARGIN_PX
                && px.y <= h - 0.5 - POSE_IMAGE_MARGIN_PX
        })
    })
}

/// What a sphere is made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SphereSurface {
    /// A mirror.
    Chrome {
        /// Share of light reflected (0–1).
        reflectance: f64,
        /// Radiance of the dim uniform surround it reflects, so the disc is visible.
        environment: f64,
    },
    /// A Lambertian diffuser.
    Matte {
        /// Albedo.
        albedo: f64,
    },
}

impl SphereSurface {
    /// A chrome bearing ball in a dim room: polished steel reflects ≈60 %.
    pub const CHROME: SphereSurface = SphereSurface::Chrome {
        reflectance: 0.6,
        environment: 0.2,
    };
    /// A matte white sphere (sand-blasted, painted).
    pub const MATTE: SphereSurface = SphereSurface::Matte { albedo: 0.8 };
}

/// A sphere (centre in the camera frame, mm) lit by LED `led` of `lights`, as a radiance image
/// through an ideal lens (no point spread): each pixel is the mean radiance over its area.
///
/// Chrome: the LED is a disc of `led_radius_mm` facing along its axis (for the distant model, at
/// the direction from the nominal centre, far away with the same angular size), whose radiance
/// makes its irradiance at the object centre the LED's intensity; its mirror image is the
/// highlight. Matte: Lambertian under [`LightRig::incident`]. Beyond the sphere the image is
/// black. `supersampling` is per axis, for the silhouette and matte shading; pixels that may see
/// the LED's mirror image are sampled more finely, as its size demands (see
/// [`HIGHLIGHT_SAMPLES_ACROSS`]).
///
/// A lens's blur must not be applied to this image afterwards where highlights matter: a mirror
/// image smaller than a pixel has lost its position within the pixel once the pixel is
/// integrated. Use [`render_sphere_through_lens`].
#[allow(clippy::too_many_arguments)]
pub fn render_sphere(
    camera: &CameraModel,
    centre_mm: &Point3<f64>,
    radius_mm: f64,
    surface: &SphereSurface,
    lights: &LightRig,
    led: usize,
    led_radius_mm: f64,
    supersampling: u32,
) -> Vec<f32> {
    render_sphere_through_lens(
        camera,
        centre_mm,
        radius_mm,
        surface,
        lights,
        led,
        led_radius_mm,
        supersampling,
        0.0,
    )
}

/// [`render_sphere`] as a real lens images it: the radiance is spread by a Gaussian
/// point-spread function of `psf_sigma_px` before the pixels integrate it, so a highlight
/// smaller than a pixel lands on the sensor where its mirror image lies, to a small fraction of
/// a pixel. The highlight's sub-samples are spread by the exact pixel-integrated PSF; the rest of
/// the image, which varies smoothly or along edges (whose pixel coverage is linear in their
/// position), is blurred after pixel integration, which is equivalent there.
#[allow(clippy::too_many_arguments)]
pub fn render_sphere_through_lens(
    camera: &CameraModel,
    centre_mm: &Point3<f64>,
    radius_mm: f64,
    surface: &SphereSurface,
    lights: &LightRig,
    led: usize,
    led_radius_mm: f64,
    supersampling: u32,
    psf_sigma_px: f64,
) -> Vec<f32> {
    let shader = SphereShader {
        centre: *centre_mm,
        radius: radius_mm,
        surface: *surface,
        lights,
        led: Some(led),
        emitter: Some(LedDisc::new(lights, led, led_radius_mm)),
        include_environment: true,
        ambient_irradiance: 0.0,
    };
    render_sphere_with(camera, &shader, supersampling, psf_sigma_px)
}

/// What sits on (or beside) the turntable in a calibration scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CalibrationTarget {
    /// A chessboard fixed to the table: `x_world = world_from_board · x_board`.
    BoardOnTurntable {
        /// The board.
        target: ChessboardTarget,
        /// Its pose on the table (world = turntable frame).
        world_from_board: Isometry3<f64>,
    },
    /// A chrome ball on the table, off the axis so turning the table moves it.
    ChromeSphereOnTurntable {
        /// Radius, mm.
        radius_mm: f64,
        /// Centre, world frame, mm.
        centre_world: Point3<f64>,
    },
    /// A matte ball on the table.
    MatteSphere {
        /// Radius, mm.
        radius_mm: f64,
        /// Albedo.
        albedo: f64,
        /// Centre, world frame, mm.
        centre_world: Point3<f64>,
    },
}

impl CalibrationTarget {
    /// [`ChessboardTarget::for_rig`] standing on the table at [`turntable_board_pose`].
    pub fn board_on_turntable(rig: &RigGeometry) -> Self {
        let target = ChessboardTarget::for_rig(rig);
        Self::BoardOnTurntable {
            target,
            world_from_board: turntable_board_pose(&target),
        }
    }

    /// A chrome ball of 30 % of the visible half-height, 75 % of it off the axis (toward world
    /// +X), at the height of the table centre: it stays in view at every table angle and mirrors
    /// every LED of a dome within 45° of the view axis, and turning the table moves it over a
    /// circle wide enough (1.5 half-heights) to triangulate near LEDs.
    pub fn chrome_sphere_on_turntable(rig: &RigGeometry) -> Self {
        let half_height = visible_half_height_mm(rig);
        Self::ChromeSphereOnTurntable {
            radius_mm: 0.3 * half_height,
            centre_world: Point3::new(0.75 * half_height, 0.0, 0.0),
        }
    }

    /// A matte white ball on the axis at the table centre, 60 % of the visible half-height.
    pub fn matte_sphere(rig: &RigGeometry) -> Self {
        Self::MatteSphere {
            radius_mm: 0.6 * visible_half_height_mm(rig),
            albedo: 0.8,
            centre_world: Point3::origin(),
        }
    }

    fn describe(&self) -> String {
        match self {
            Self::BoardOnTurntable { target, .. } => format!(
                "{}×{} chessboard of {:.2} mm squares on the turntable",
                target.columns, target.rows, target.square_mm
            ),
            Self::ChromeSphereOnTurntable { radius_mm, .. } => {
                format!("chrome sphere of radius {radius_mm:.1} mm on the turntable")
            }
            Self::MatteSphere { radius_mm, .. } => {
                format!("matte sphere of radius {radius_mm:.1} mm on the turntable")
            }
        }
    }
}

/// Pose on the turntable (`world_from_board`) of a board standing on the table: centred on the
/// axis at the table centre, facing the camera at table angle 0 with its +x to the image right,
/// leaning back to stand 70° from the table plane so it faces a camera that looks down on the
/// table. It stays detectable over ±60° of table angle.
pub fn turntable_board_pose(target: &ChessboardTarget) -> Isometry3<f64> {
    let inclination = TURNTABLE_BOARD_INCLINATION_DEG.to_radians();
    // The camera at table angle 0 sits on the world −Z side looking toward +Z, so image right
    // is world −X. Up the board's face is up and away from the camera.
    let board_x = -Vector3::x();
    let up_the_face = Vector3::new(0.0, inclination.sin(), inclination.cos());
    let board_y = -up_the_face;
    let board_z = board_x.cross(&board_y);
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        Matrix3::from_columns(&[board_x, board_y, board_z]),
    ));
    // Board centre on the world origin.
    let translation = -(rotation * target.centre().coords);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// How a calibration scene is rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneRendering {
    /// Sub-samples per pixel along each axis for the board.
    pub board_supersampling: u32,
    /// Sub-samples per pixel along each axis for spheres (highlights need 8).
    pub sphere_supersampling: u32,
    /// Radius of each LED's emitting disc (what a chrome sphere mirrors), mm.
    pub led_radius_mm: f64,
    /// Share of light a chrome sphere reflects.
    pub chrome_reflectance: f64,
    /// Radiance of the surround a chrome sphere reflects (present whatever the LEDs do).
    pub chrome_environment: f64,
    /// Radiance of the backdrop beyond a board (present whatever the LEDs do).
    pub background: f64,
    /// Room light on the target, irradiance (present whatever the LEDs do); 0 for a dark room.
    pub ambient_irradiance: f64,
    /// Standard deviation of the lens's point-spread function on sphere renders, px: a real
    /// lens spreads a LED's mirror image over a few pixels, which is what lets a highlight be
    /// located to a small fraction of a pixel.
    pub sphere_psf_sigma_px: f64,
}

impl Default for SceneRendering {
    /// 4×4 boards, 8×8 spheres, 4 mm LED discs, polished steel in a dim room, a dark backdrop,
    /// no room light, and a lens PSF of 0.8 px on spheres.
    fn default() -> Self {
        Self {
            board_supersampling: 4,
            sphere_supersampling: 8,
            led_radius_mm: 4.0,
            chrome_reflectance: 0.6,
            chrome_environment: 0.2,
            background: 0.02,
            ambient_irradiance: 0.0,
            sphere_psf_sigma_px: 0.8,
        }
    }
}

/// A calibration target on the simulated rig: the same camera, turntable and LEDs as an object
/// scan, so its ground truth is that scan's calibration. As a [`RadianceSource`] it renders what
/// the camera sees at any table angle under any LED.
#[derive(Debug, Clone)]
pub struct CalibrationScene {
    /// Camera and turntable geometry.
    pub rig: RigGeometry,
    /// The LEDs.
    pub lights: LightRig,
    /// The sensor.
    pub sensor: SensorModel,
    /// What is on the table.
    pub target: CalibrationTarget,
    /// Render settings.
    pub rendering: SceneRendering,
}

impl CalibrationScene {
    /// `target` on the rig of `config` (camera, turntable, LEDs and sensor exactly as
    /// `SyntheticScan::new(config)` builds them), rendered with default settings.
    pub fn from_config(config: &SyntheticScanConfig, target: CalibrationTarget) -> Self {
        Self {
            rig: config.rig_geometry(),
            lights: config.light_rig(),
            sensor: config.sensor,
            target,
            rendering: SceneRendering::default(),
        }
    }

    /// The exact calibration of the rig this scene is rendered on (the same file
    /// `SyntheticScan::calibration` writes for the same configuration, but for its `source`).
    pub fn ground_truth(&self, created: &str) -> CalibrationFile {
        exact_calibration(&self.rig, &self.lights, &self.target.describe(), created)
    }

    /// `x_cam = camera_from_board · x_board` at table angle `angle_rad`, for a board scene.
    pub fn camera_from_board(&self, angle_rad: f64) -> Option<Isometry3<f64>> {
        match self.target {
            CalibrationTarget::BoardOnTurntable {
                world_from_board, ..
            } => Some(self.rig.camera_from_world(angle_rad) * world_from_board),
            _ => None,
        }
    }

    /// A sphere's centre in the camera frame at table angle `angle_rad`, for a sphere scene.
    pub fn sphere_centre_in_camera(&self, angle_rad: f64) -> Option<Point3<f64>> {
        match self.target {
            CalibrationTarget::ChromeSphereOnTurntable { centre_world, .. }
            | CalibrationTarget::MatteSphere { centre_world, .. } => {
                Some(self.rig.camera_from_world(angle_rad) * centre_world)
            }
            CalibrationTarget::BoardOnTurntable { .. } => None,
        }
    }

    /// The board options that reproduce part of this scene: supersampling, no blur or occluder,
    /// and the given backdrop.
    fn board_options(&self, background: f64) -> BoardRenderOptions {
        BoardRenderOptions {
            supersampling: self.rendering.board_supersampling,
            blur_sigma_px: 0.0,
            illumination_gradient: 1.0,
            occluder: None,
            background,
            irradiance: 0.0,
        }
    }

    /// The sphere shader of a sphere scene at `angle_rad`: LED `led` alone (without the surround
    /// it hides), or with `led` `None`, the parts present whatever the LEDs do.
    fn sphere_shader(&self, angle_rad: f64, led: Option<usize>) -> Option<SphereShader<'_>> {
        let centre = self.sphere_centre_in_camera(angle_rad)?;
        let (radius, surface) = match self.target {
            CalibrationTarget::ChromeSphereOnTurntable { radius_mm, .. } => (
                radius_mm,
                SphereSurface::Chrome {
                    reflectance: self.rendering.chrome_reflectance,
                    environment: self.rendering.chrome_environment,
                },
            ),
            CalibrationTarget::MatteSphere {
                radius_mm, albedo, ..
            } => (radius_mm, SphereSurface::Matte { albedo }),
            CalibrationTarget::BoardOnTurntable { .. } => return None,
        };
        Some(SphereShader {
            centre,
            radius,
            surface,
            lights: &self.lights,
            led,
            emitter: led.map(|led| LedDisc::new(&self.lights, led, self.rendering.led_radius_mm)),
            include_environment: led.is_none(),
            ambient_irradiance: if led.is_none() {
                self.rendering.ambient_irradiance
            } else {
                0.0
            },
        })
    }
}

impl RadianceSource for CalibrationScene {
    fn camera(&self) -> &CameraModel {
        &self.rig.camera
    }

    fn sensor(&self) -> &SensorModel {
        &self.sensor
    }

    fn led_count(&self) -> usize {
        self.lights.leds.len()
    }

    fn radiance(&self, angle_rad: f64, led: usize) -> Vec<f32> {
        match self.target {
            CalibrationTarget::BoardOnTurntable { target, .. } => {
                let pose = self.rig.camera_from_world(angle_rad) * turntable_pose_of(&self.target);
                let board = BoardGeometry::new(&target, &pose);
                // The printed face's normal, toward the camera.
                let face = -board.normal;
                let lights = &self.lights;
                let illumination = move |_: &Point2<f64>, p: &Point3<f64>| {
                    let incident = lights.incident(led, p);
                    incident.irradiance * face.dot(&incident.direction).max(0.0)
                };
                render_board(
                    &self.rig.camera,
                    &board,
                    &self.board_options(0.0),
                    &illumination,
                )
            }
            _ => match self.sphere_shader(angle_rad, Some(led)) {
                Some(shader) => render_sphere_with(
                    &self.rig.camera,
                    &shader,
                    self.rendering.sphere_supersampling,
                    self.rendering.sphere_psf_sigma_px,
                ),
                None => unreachable!("every target other than the board is a sphere"),
            },
        }
    }

    fn ambient(&self, angle_rad: f64) -> Option<Vec<f32>> {
        let rendering = &self.rendering;
        match self.target {
            CalibrationTarget::BoardOnTurntable { target, .. } => {
                if rendering.ambient_irradiance <= 0.0 && rendering.background <= 0.0 {
                    return None;
                }
                let pose = self.rig.camera_from_world(angle_rad) * turntable_pose_of(&self.target);
                let board = BoardGeometry::new(&target, &pose);
                let ambient = rendering.ambient_irradiance;
                let illumination = move |_: &Point2<f64>, _: &Point3<f64>| ambient;
                Some(render_board(
                    &self.rig.camera,
                    &board,
                    &self.board_options(rendering.background),
                    &illumination,
                ))
            }
            CalibrationTarget::ChromeSphereOnTurntable { .. }
                if rendering.chrome_environment <= 0.0 =>
            {
                None
            }
            CalibrationTarget::MatteSphere { .. } if rendering.ambient_irradiance <= 0.0 => None,
            _ => self.sphere_shader(angle_rad, None).map(|shader| {
                render_sphere_with(
                    &self.rig.camera,
                    &shader,
                    rendering.sphere_supersampling,
                    rendering.sphere_psf_sigma_px,
                )
            }),
        }
    }

    fn describe(&self) -> String {
        format!("calibration scene: {}", self.target.describe())
    }
}

/// `world_from_board` of a board target (identity for the others, which never ask).
fn turntable_pose_of(target: &CalibrationTarget) -> Isometry3<f64> {
    match target {
        CalibrationTarget::BoardOnTurntable {
            world_from_board, ..
        } => *world_from_board,
        _ => Isometry3::identity(),
    }
}

/// Half the height the camera sees at the turntable centre, mm.
fn visible_half_height_mm(rig: &RigGeometry) -> f64 {
    let distance = rig.object_centre_in_camera().coords.norm();
    rig.camera.height as f64 / 2.0 / rig.camera.intrinsics.fy * distance
}

/// Applies a separable Gaussian blur of `sigma_px` to a row-major image, clamping at the border
/// (what defocus and the lens's point-spread do to a sharp image).
pub fn gaussian_blur(image: &[f32], width: u32, height: u32, sigma_px: f64) -> Vec<f32> {
    if sigma_px <= 0.0 {
        return image.to_vec();
    }
    let (w, h) = (width as usize, height as usize);
    let radius = (3.0 * sigma_px).ceil() as i64;
    let kernel: Vec<f32> = {
        let raw: Vec<f64> = (-radius..=radius)
            .map(|k| (-(k * k) as f64 / (2.0 * sigma_px * sigma_px)).exp())
            .collect();
        let sum: f64 = raw.iter().sum();
        raw.iter().map(|k| (k / sum) as f32).collect()
    };
    let mut rows = vec![0.0f32; w * h];
    rows.par_chunks_mut(w)
        .zip(image.par_chunks(w))
        .for_each(|(out, src)| {
            for (x, value) in out.iter_mut().enumerate() {
                *value = kernel
                    .iter()
                    .enumerate()
                    .map(|(k, weight)| {
                        let sx = (x as i64 + k as i64 - radius).clamp(0, w as i64 - 1);
                        weight * src[sx as usize]
                    })
                    .sum();
            }
        });
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        for (k, weight) in kernel.iter().enumerate() {
            let sy = (y as i64 + k as i64 - radius).clamp(0, h as i64 - 1) as usize;
            let src = &rows[sy * w..(sy + 1) * w];
            for (value, s) in out.iter_mut().zip(src) {
                *value += weight * s;
            }
        }
    });
    out
}

// ---------------------------------------------------------------------------------------------
// The pixel loop shared by every target.

/// Rays through the corners of every pixel: corner (i, j) at pixel position (i − ½, j − ½).
struct CornerRays {
    stride: usize,
    rays: Vec<Vector3<f64>>,
}

impl CornerRays {
    fn new(camera: &CameraModel) -> Self {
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
    fn of(&self, x: usize, y: usize) -> [Vector3<f64>; 4] {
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
fn render_pixels<C, S>(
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
fn subsample_offsets(n: usize) -> Vec<(f64, f64)> {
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
fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

// ---------------------------------------------------------------------------------------------
// The board.

/// A board placed in the camera frame.
struct BoardGeometry {
    target: ChessboardTarget,
    board_from_camera: Isometry3<f64>,
    /// Board +z (into the board), camera frame.
    normal: Vector3<f64>,
    /// Distance along `normal` from the camera to the board plane (positive when the camera
    /// faces the printed side).
    plane_offset: f64,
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

impl BoardGeometry {
    fn new(target: &ChessboardTarget, camera_from_board: &Isometry3<f64>) -> Self {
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

/// Renders a placed board: albedo × `illumination(board point, camera point)` on the board,
/// `options.background` beyond it; `options.irradiance` and `illumination_gradient` are the
/// caller's business (they live in `illumination`).
fn render_board<L>(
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

// ---------------------------------------------------------------------------------------------
// Spheres.

/// An LED as a small emitting disc, as a mirror sees it.
#[derive(Debug, Clone, Copy)]
enum LedDisc {
    /// Far away in a fixed direction, with the angular size the disc has from the object centre.
    Distant {
        direction: Vector3<f64>,
        cos_angular_radius: f64,
        angular_radius: f64,
        radiance: f64,
    },
    /// At its position, facing along its axis.
    Near {
        position: Point3<f64>,
        axis: Vector3<f64>,
        radius: f64,
        /// Radiance seen along the axis.
        axial_radiance: f64,
        profile_exponent: f64,
    },
}

impl LedDisc {
    /// LED `led` of `lights` as a disc of `radius_mm` whose irradiance at the object centre,
    /// on a surface facing it, is the LED's intensity (photometric-stereo units, where a
    /// mirror of reflectance R shows R × this radiance).
    fn new(lights: &LightRig, led: usize, radius_mm: f64) -> Self {
        let source = &lights.leds[led];
        let distance = (source.position - lights.object_centre).norm();
        let radius = radius_mm.max(1e-6);
        match lights.model {
            LightModel::Distant => {
                // A disc of angular radius α and radiance L gives irradiance π L sin²α; the
                // photometric-stereo unit carries the π.
                let sin2 = radius * radius / (radius * radius + distance * distance);
                Self::Distant {
                    direction: lights.direction(led).into_inner(),
                    cos_angular_radius: (1.0 - sin2).sqrt(),
                    angular_radius: sin2.sqrt().asin(),
                    radiance: source.intensity / sin2,
                }
            }
            LightModel::Near { profile_exponent } => Self::Near {
                position: source.position,
                axis: source.axis.normalize(),
                radius,
                // Intensity J(φ) = J₀ cosⁿφ with J₀ = I·d²; radiance J(φ) / (π r² cos φ).
                axial_radiance: source.intensity * distance * distance / (radius * radius),
                profile_exponent,
            },
        }
    }

    /// Radiance seen from `point` along unit direction `ray` (0 when the ray misses the disc).
    fn radiance_along(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> f64 {
        match *self {
            Self::Distant {
                direction,
                cos_angular_radius,
                radiance,
                ..
            } => {
                if ray.dot(&direction) >= cos_angular_radius {
                    radiance
                } else {
                    0.0
                }
            }
            Self::Near {
                position,
                axis,
                radius,
                axial_radiance,
                profile_exponent,
            } => {
                let approach = ray.dot(&axis);
                // The disc emits along its axis: the ray must come at it against the axis.
                if approach >= 0.0 {
                    return 0.0;
                }
                let travel = (position - point).dot(&axis) / approach;
                if travel <= 0.0 {
                    return 0.0;
                }
                let on_plane = point + ray * travel;
                if (on_plane - position).norm_squared() > radius * radius {
                    return 0.0;
                }
                axial_radiance * (-approach).powf(profile_exponent - 1.0)
            }
        }
    }

    /// Angular radius of the disc (its bounding cone) seen from `point`.
    fn angular_radius_from(&self, point: &Point3<f64>) -> f64 {
        match *self {
            Self::Distant { angular_radius, .. } => angular_radius,
            Self::Near {
                position, radius, ..
            } => (radius / (position - point).norm()).min(1.0).asin(),
        }
    }

    /// Angle by which `ray` from `point` misses the disc (negative when it may hit): an
    /// underestimate, using the disc's bounding cone.
    fn angular_gap(&self, point: &Point3<f64>, ray: &Vector3<f64>) -> f64 {
        match *self {
            Self::Distant {
                direction,
                angular_radius,
                ..
            } => angle_between(ray, &direction) - angular_radius,
            Self::Near {
                position, radius, ..
            } => {
                let to_led = position - point;
                let distance = to_led.norm();
                let cone = (radius / distance).min(1.0).asin();
                angle_between(ray, &(to_led / distance)) - cone
            }
        }
    }
}

/// A sphere, its surface and what lights it.
struct SphereShader<'a> {
    centre: Point3<f64>,
    radius: f64,
    surface: SphereSurface,
    lights: &'a LightRig,
    /// The lit LED, if any.
    led: Option<usize>,
    /// The lit LED as chrome mirrors it.
    emitter: Option<LedDisc>,
    /// Whether the chrome surround is part of this image (the LED's reflection hides the part
    /// of it behind the LED either way).
    include_environment: bool,
    /// Uniform irradiance on a matte sphere besides the LED.
    ambient_irradiance: f64,
}

impl SphereShader<'_> {
    /// Where a unit camera ray first meets the sphere: point and outward normal.
    fn hit(&self, ray: &Vector3<f64>) -> Option<(Point3<f64>, Vector3<f64>)> {
        let c = self.centre.coords;
        let along = ray.dot(&c);
        let discriminant = along * along - (c.norm_squared() - self.radius * self.radius);
        if discriminant < 0.0 {
            return None;
        }
        let t = along - discriminant.sqrt();
        if t <= 0.0 {
            return None;
        }
        let point = Point3::from(ray * t);
        Some((point, (point - self.centre) / self.radius))
    }

    /// Radiance along a camera ray without the LED's mirror image: the matte shading, or the
    /// chrome's reflected surround. Smooth over the sphere but for its silhouette.
    fn base_radiance(&self, ray: &Vector3<f64>) -> f64 {
        let Some((point, normal)) = self.hit(ray) else {
            return 0.0;
        };
        match self.surface {
            SphereSurface::Matte { albedo } => {
                let led = self.led.map_or(0.0, |led| {
                    let incident = self.lights.incident(led, &point);
                    incident.irradiance * normal.dot(&incident.direction).max(0.0)
                });
                albedo * (self.ambient_irradiance + led)
            }
            SphereSurface::Chrome {
                reflectance,
                environment,
            } => {
                if self.include_environment {
                    reflectance * environment
                } else {
                    0.0
                }
            }
        }
    }

    /// What the LED's mirror image adds along a camera ray: its radiance less the surround it
    /// hides (0 off the highlight, and always for a matte sphere).
    fn highlight_excess(&self, ray: &Vector3<f64>) -> f64 {
        let (
            SphereSurface::Chrome {
                reflectance,
                environment,
            },
            Some(disc),
        ) = (self.surface, self.emitter)
        else {
            return 0.0;
        };
        let Some((point, normal)) = self.hit(ray) else {
            return 0.0;
        };
        let reflected = ray - normal * (2.0 * ray.dot(&normal));
        let radiance = disc.radiance_along(&point, &reflected);
        if radiance > 0.0 {
            reflectance * (radiance - environment)
        } else {
            0.0
        }
    }

    /// Whether a pixel (centre ray and corner rays) needs more than one sample for
    /// [`SphereShader::base_radiance`]: it straddles the silhouette, or it is matte.
    fn needs_supersampling(&self, centre: &Vector3<f64>, corners: &[Vector3<f64>; 4]) -> bool {
        let distance = self.centre.coords.norm();
        if distance <= self.radius {
            return true;
        }
        let silhouette = (self.radius / distance).asin();
        let to_centre = self.centre.coords / distance;
        let from_centre = angle_between(centre, &to_centre);
        let reach = corners
            .iter()
            .map(|c| angle_between(centre, c))
            .fold(0.0, f64::max);
        if from_centre > silhouette + reach {
            return false;
        }
        if from_centre >= silhouette - reach {
            return true;
        }
        matches!(self.surface, SphereSurface::Matte { .. })
    }

    /// Sub-samples per axis a pixel needs for the LED's mirror image, or `None` where its
    /// reflected rays (centre and corners) provably miss the LED disc: enough that
    /// [`HIGHLIGHT_SAMPLES_ACROSS`] span the mirror image's diameter, and never fewer than
    /// `supersampling`.
    fn highlight_sampling(
        &self,
        centre: &Vector3<f64>,
        corners: &[Vector3<f64>; 4],
        supersampling: usize,
    ) -> Option<usize> {
        let (SphereSurface::Chrome { .. }, Some(disc)) = (self.surface, self.emitter) else {
            return None;
        };
        let reflect = |ray: &Vector3<f64>| {
            self.hit(ray)
                .map(|(point, normal)| (point, ray - normal * (2.0 * ray.dot(&normal))))
        };
        // A pixel on the silhouette, where the reflection swings through large angles within
        // the pixel, takes the ordinary supersampling (a highlight there is a grazing sliver).
        let Some((point, centre_reflected)) = reflect(centre) else {
            return corners
                .iter()
                .any(|c| self.hit(c).is_some())
                .then_some(supersampling);
        };
        let mut spread = 0.0f64;
        let mut gap = disc.angular_gap(&point, &centre_reflected);
        for corner in corners {
            let Some((point, reflected)) = reflect(corner) else {
                return Some(supersampling);
            };
            spread = spread.max(angle_between(&reflected, &centre_reflected));
            gap = gap.min(disc.angular_gap(&point, &reflected));
        }
        if gap > HIGHLIGHT_CLEARANCE * spread {
            return None;
        }
        // The corner rays lie ≈0.71 px from the centre: the reflected rays turn by
        // spread / 0.71 per pixel, and the image of the disc spans its angular diameter over that.
        let per_px = spread / std::f64::consts::FRAC_1_SQRT_2;
        let diameter_px = 2.0 * disc.angular_radius_from(&point) / per_px.max(f64::MIN_POSITIVE);
        let wanted = (HIGHLIGHT_SAMPLES_ACROSS / diameter_px).ceil();
        Some((wanted.min(MAX_HIGHLIGHT_SAMPLING as f64) as usize).max(supersampling))
    }
}

/// Renders a sphere through a lens of Gaussian PSF `psf_sigma_px` (0: ideal lens): the base
/// radiance box-filtered over `supersampling`² sub-samples and then blurred, plus the LED's
/// mirror image from finer sub-samples, each spread by the pixel-integrated PSF from where it
/// lies (see [`render_sphere_through_lens`]).
fn render_sphere_with(
    camera: &CameraModel,
    shader: &SphereShader<'_>,
    supersampling: u32,
    psf_sigma_px: f64,
) -> Vec<f32> {
    let base = render_pixels(
        camera,
        supersampling,
        |_, centre, corners| shader.needs_supersampling(centre, corners),
        |_, ray| shader.base_radiance(ray),
    );
    let mut image = gaussian_blur(&base, camera.width, camera.height, psf_sigma_px);
    let supersampling = supersampling.max(1) as usize;
    let corners = CornerRays::new(camera);
    let (w, h) = (camera.width as usize, camera.height as usize);
    // Each highlight pixel's sub-samples that see the LED: (pixel position, excess × area).
    let samples: Vec<(Point2<f64>, f64)> = (0..h)
        .into_par_iter()
        .flat_map_iter(|y| {
            let corners = &corners;
            (0..w).flat_map(move |x| {
                let centre = Point2::new(x as f64, y as f64);
                let centre_ray = camera.ray(&centre).into_inner();
                let n = shader.highlight_sampling(&centre_ray, &corners.of(x, y), supersampling);
                let offsets = n.map(subsample_offsets).unwrap_or_default();
                let area = 1.0 / offsets.len().max(1) as f64;
                offsets.into_iter().filter_map(move |(dx, dy)| {
                    let at = Point2::new(centre.x + dx, centre.y + dy);
                    let excess = shader.highlight_excess(&camera.ray(&at).into_inner());
                    (excess != 0.0).then_some((at, excess * area))
                })
            })
        })
        .collect();
    for (at, energy) in samples {
        splat_through_psf(&mut image, w, h, &at, energy, psf_sigma_px);
    }
    image
}

/// Adds `energy` (radiance × pixel area) arriving at pixel position `at` to the pixels that a
/// Gaussian PSF of `sigma_px`, integrated over each pixel's area, spreads it onto; with no PSF
/// it falls in the pixel that holds `at`. The PSF is cut off where it drops below 1e-7 of its
/// total (beyond 5.3 σ).
fn splat_through_psf(
    image: &mut [f32],
    width: usize,
    height: usize,
    at: &Point2<f64>,
    energy: f64,
    sigma_px: f64,
) {
    let (cx, cy) = (at.x.round() as i64, at.y.round() as i64);
    if sigma_px <= 0.0 {
        if (0..width as i64).contains(&cx) && (0..height as i64).contains(&cy) {
            image[cy as usize * width + cx as usize] += energy as f32;
        }
        return;
    }
    let reach = (PSF_REACH_SIGMAS * sigma_px).ceil() as i64 + 1;
    // Share of the PSF over pixel k along one axis: Φ((k + ½ − a)/σ) − Φ((k − ½ − a)/σ).
    let weights = |centre: i64, a: f64| -> Vec<(i64, f64)> {
        (centre - reach..=centre + reach)
            .map(|k| {
                let upper = normal_cdf((k as f64 + 0.5 - a) / sigma_px);
                let lower = normal_cdf((k as f64 - 0.5 - a) / sigma_px);
                (k, upper - lower)
            })
            .collect()
    };
    let along_x = weights(cx, at.x);
    for (y, wy) in weights(cy, at.y) {
        if !(0..height as i64).contains(&y) {
            continue;
        }
        for &(x, wx) in &along_x {
            if (0..width as i64).contains(&x) {
                image[y as usize * width + x as usize] += (energy * wx * wy) as f32;
            }
        }
    }
}

/// The standard normal cumulative distribution, Φ(z) = ½(1 + erf(z/√2)).
fn normal_cdf(z: f64) -> f64 {
    0.5 * (1.0 + erf(z / std::f64::consts::SQRT_2))
}

/// The error function, to 1.2e-7 everywhere (Numerical Recipes' `erfcc`, a Chebyshev fit):
/// enough for PSF weights, whose errors then stay far below the sensor's noise.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let polynomial = -x * x - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let complement = t * polynomial.exp();
    if x >= 0.0 {
        1.0 - complement
    } else {
        complement - 1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lights::LightRig;
    use std::f64::consts::PI;

    #[test]
    fn a_mirrored_led_disc_delivers_the_led_intensity_at_the_object_centre() {
        // Integrate the disc's radiance over the directions seen from the object centre: the
        // irradiance on a surface facing the LED must be the LED's intensity (π L Ω in
        // photometric-stereo units, i.e. radiance × solid angle × cos, over π).
        for model in [
            LightModel::Distant,
            LightModel::Near {
                profile_exponent: 1.0,
            },
            LightModel::Near {
                profile_exponent: 3.0,
            },
        ] {
            let lights = LightRig::dome(12, 600.0, 450.0, 40.0).with_model(model);
            let led = 5;
            let disc = LedDisc::new(&lights, led, 4.0);
            let toward = lights.direction(led).into_inner();
            let side = toward.cross(&Vector3::y()).normalize();
            let up = toward.cross(&side);
            // Polar grid around the LED direction out to beyond the disc.
            let max_angle = 1.5 * (4.0f64 / 450.0).atan();
            let (rings, spokes) = (3000, 32);
            let mut irradiance = 0.0;
            for i in 0..rings {
                let theta = (i as f64 + 0.5) / rings as f64 * max_angle;
                let d_theta = max_angle / rings as f64;
                for k in 0..spokes {
                    let phi = (k as f64 + 0.5) / spokes as f64 * TAU;
                    let dir =
                        toward * theta.cos() + (side * phi.cos() + up * phi.sin()) * theta.sin();
                    let solid = theta.sin() * d_theta * TAU / spokes as f64;
                    irradiance +=
                        disc.radiance_along(&lights.object_centre, &dir) * theta.cos() * solid / PI;
                }
            }
            let expected = lights.leds[led].intensity;
            assert!(
                (irradiance / expected - 1.0).abs() < 2e-3,
                "{model:?}: irradiance {irradiance} vs intensity {expected}"
            );
        }
    }

    /// The mirror image of a point light on a sphere (camera at the origin): the surface point
    /// whose normal bisects the directions to the camera and to the light.
    fn mirror_point(centre: &Point3<f64>, radius: f64, light: &Point3<f64>) -> Point3<f64> {
        let mut point = centre + (light - centre).normalize() * radius;
        for _ in 0..100 {
            let normal = ((-point.coords).normalize() + (light - point).normalize()).normalize();
            point = centre + normal * radius;
        }
        point
    }

    #[test]
    fn a_highlight_smaller_than_a_pixel_lands_where_its_mirror_image_lies() {
        // A 2.5 mm LED 450 mm away mirrored by a 30 mm ball at 500 mm is a spot of ≈0.2 px.
        // Blurring after pixel integration put it at the centre of the pixel it fell in (errors
        // up to ~0.4 px); the PSF must act before the pixels integrate.
        let camera = CameraModel::pinhole(800, 600, 0.6);
        let lights = LightRig::dome(8, 500.0, 450.0, 40.0).with_model(LightModel::Near {
            profile_exponent: 1.0,
        });
        let centre = Point3::new(-61.3, 47.9, 523.0);
        let radius = 30.0;
        let surface = SphereSurface::CHROME;
        let SphereSurface::Chrome {
            reflectance,
            environment,
        } = surface
        else {
            unreachable!()
        };
        let w = camera.width as usize;
        for led in 0..lights.leds.len() {
            let expected = camera
                .project(&mirror_point(&centre, radius, &lights.leds[led].position))
                .unwrap();
            let (sharp, blurred) = (
                render_sphere(&camera, &centre, radius, &surface, &lights, led, 2.5, 8),
                render_sphere_through_lens(
                    &camera, &centre, radius, &surface, &lights, led, 2.5, 8, 0.8,
                ),
            );
            // Energy and centroid of the highlight over the surround, in a window around it.
            let moments = |image: &[f32]| {
                let (mut energy, mut x, mut y) = (0.0, 0.0, 0.0);
                for py in expected.y as usize - 8..=expected.y as usize + 8 {
                    for px in expected.x as usize - 8..=expected.x as usize + 8 {
                        let excess =
                            (image[py * w + px] as f64 - reflectance * environment).max(0.0);
                        energy += excess;
                        x += excess * px as f64;
                        y += excess * py as f64;
                    }
                }
                (energy, Point2::new(x / energy, y / energy))
            };
            let (sharp_energy, _) = moments(&sharp);
            let (energy, found) = moments(&blurred);
            assert!(
                (energy / sharp_energy - 1.0).abs() < 1e-3,
                "LED {led}: the PSF changed the highlight's energy {sharp_energy} to {energy}"
            );
            let offset = (found - expected).norm();
            assert!(
                offset < 0.01,
                "LED {led}: highlight at {found:?}, mirror image at {expected:?} ({offset:.4} px)"
            );
        }
    }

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
