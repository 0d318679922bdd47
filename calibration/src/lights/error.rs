//! What can go wrong in a light calibration, and which image or light of a capture set it is
//! about.

use super::geometry::MIN_RAY_SPREAD_DEG;
use super::highlight::MAX_HIGHLIGHT_DISC_FRACTION;
use super::intensities::{MIN_LIT_COS, MIN_LIT_PIXELS};
use std::fmt;

/// Which image of a capture set an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureImage {
    /// The silhouette (or mean) image of chrome sphere position `position`.
    ChromeSilhouette {
        /// Index into [`LightCaptureSet::chrome`](super::LightCaptureSet::chrome).
        position: usize,
    },
    /// The image of light `light` at chrome sphere position `position`.
    ChromeLight {
        /// Index into [`LightCaptureSet::chrome`](super::LightCaptureSet::chrome).
        position: usize,
        /// LED index.
        light: usize,
    },
    /// The silhouette (or mean) image of the matte sphere.
    MatteSilhouette,
    /// The matte sphere's images as a whole.
    MatteImages,
}

impl fmt::Display for CaptureImage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ChromeSilhouette { position } => {
                write!(f, "chrome sphere position {position}, silhouette image")
            }
            Self::ChromeLight { position, light } => {
                write!(
                    f,
                    "chrome sphere position {position}, image of light {light}"
                )
            }
            Self::MatteSilhouette => write!(f, "matte sphere silhouette image"),
            Self::MatteImages => write!(f, "matte sphere images"),
        }
    }
}

/// Why a light calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum LightCalibrationError {
    /// Nothing in the image looks like a sphere.
    #[error("no sphere found: {reason}")]
    NoSphere {
        /// What was missing.
        reason: String,
    },
    /// The sphere's blob reaches the image border, so its silhouette is cut.
    #[error(
        "the sphere touches the image border (blob spans x {min_x}..={max_x}, y {min_y}..={max_y} in a {width}×{height} image); move it fully into view"
    )]
    SphereTouchesBorder {
        /// Blob extent, pixels.
        min_x: u32,
        /// Blob extent, pixels.
        max_x: u32,
        /// Blob extent, pixels.
        min_y: u32,
        /// Blob extent, pixels.
        max_y: u32,
        /// Image size.
        width: u32,
        /// Image size.
        height: u32,
    },
    /// No compact bright spot inside the sphere's disc.
    #[error(
        "no specular highlight on the sphere: the brightest disc pixel is {peak:.4} over a median of {median:.4} (noise {noise:.4}); is the light on and the exposure right?"
    )]
    NoHighlight {
        /// Brightest value inside the disc.
        peak: f32,
        /// Median value inside the disc.
        median: f32,
        /// Robust noise deviation inside the disc.
        noise: f32,
    },
    /// The brightest spot is too large to be a highlight.
    #[error(
        "the highlight is not compact: {pixels} pixels, {percent:.1} % of the disc (at most {max:.1} % expected)",
        percent = 100.0 * *pixels as f64 / *disc_pixels as f64,
        max = 100.0 * MAX_HIGHLIGHT_DISC_FRACTION
    )]
    DiffuseHighlight {
        /// Pixels in the highlight region.
        pixels: usize,
        /// Pixels in the disc.
        disc_pixels: usize,
    },
    /// A light lacks highlights in too many chrome images.
    #[error(
        "light {light} has no specular highlight at chrome sphere positions {missing:?}; {needed} or more positions with a highlight are needed"
    )]
    HighlightMissing {
        /// LED index.
        light: usize,
        /// Sphere positions whose image of this light shows no highlight.
        missing: Vec<usize>,
        /// How many positions with a highlight the light kind needs.
        needed: usize,
    },
    /// Fewer than two rays to triangulate.
    #[error("triangulation needs 2 or more rays, got {count}")]
    TooFewRays {
        /// Rays given.
        count: usize,
    },
    /// The rays are too close to parallel for their crossing to be determined.
    #[error(
        "rays span only {spread_deg:.3}° (at least {MIN_RAY_SPREAD_DEG}° needed): spread the sphere positions further apart"
    )]
    RaysNearlyParallel {
        /// Effective angular spread of the rays.
        spread_deg: f64,
    },
    /// Too few usable pixels for a light's intensity.
    #[error(
        "light {light}: only {lit} lit, unsaturated pixels (n·l ≥ {MIN_LIT_COS}, {MIN_LIT_PIXELS} needed)"
    )]
    TooFewLitPixels {
        /// LED index.
        light: usize,
        /// Usable pixels.
        lit: usize,
    },
    /// The inputs disagree with each other.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// An error about one image of a capture set.
    #[error("{image}: {source}")]
    Capture {
        /// The image.
        image: CaptureImage,
        /// What went wrong.
        source: Box<LightCalibrationError>,
    },
    /// An error about one light of a capture set.
    #[error("light {light}: {source}")]
    Light {
        /// LED index.
        light: usize,
        /// What went wrong.
        source: Box<LightCalibrationError>,
    },
}

impl LightCalibrationError {
    pub(super) fn in_image(self, image: CaptureImage) -> Self {
        Self::Capture {
            image,
            source: Box::new(self),
        }
    }

    pub(super) fn for_light(self, light: usize) -> Self {
        Self::Light {
            light,
            source: Box::new(self),
        }
    }
}
