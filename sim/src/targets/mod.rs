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
//!
//! One module per job: `board` (the chessboard and its render), `poses` (board poses for a
//! camera calibration), `sphere` (chrome and matte spheres under one LED), `scene` (a target on
//! the simulated turntable, as a radiance source), `pixels` (the supersampling pixel loop they
//! share) and `lens` (blur and PSF). Every public item is re-exported here, at the paths it has
//! always had.
//!
//! [`CameraModel::ray`]: calibration::camera::CameraModel::ray

mod board;
mod lens;
mod pixels;
mod poses;
mod scene;
mod sphere;

pub use board::{BoardRenderOptions, ChessboardTarget, render_chessboard};
pub use lens::gaussian_blur;
pub use poses::random_board_poses;
pub use scene::{CalibrationScene, CalibrationTarget, SceneRendering, turntable_board_pose};
pub use sphere::{
    HIGHLIGHT_SAMPLES_ACROSS, SphereSurface, render_sphere, render_sphere_through_lens,
};
