//! Light calibration from spheres: where each LED of the array is and how bright it is, in the
//! camera frame (OpenCV: x right, y down, z forward), millimetres.
//!
//! - A chrome (mirror) sphere gives the geometry. Its silhouette fixes its centre exactly under
//!   perspective and lens distortion: the rays through the silhouette form a circular cone
//!   around the direction of the centre, whose half-angle α gives the distance, R / sin α. The
//!   specular highlight of each LED, located to sub-pixel accuracy, gives a surface point and
//!   normal; the mirror reflection of the viewing ray there points at the light. Distant lights
//!   take that direction (averaged over sphere positions); near lights start from the point
//!   closest to the reflected rays of two or more sphere positions and are refined to minimise
//!   the highlights' reprojection error in pixels.
//! - Highlights saturate (a LED mirrored by chrome is far brighter than full scale) and are a
//!   pixel or less before the lens spreads them, so neither the brightest pixel nor a centroid
//!   (biased by a few hundredths to a tenth of a pixel by the clipped, steep flanks) locates
//!   them well enough for millimetre positions: the highlight is the centre of the radially
//!   symmetric profile that best explains its unsaturated pixels, whatever the PSF's shape.
//! - A matte (Lambertian) sphere, or any target with known normals, gives relative intensities:
//!   each image divided by the shading the light geometry predicts, combined robustly.
//!
//! Every procedure works on one channel ([`GrayImage`]). RGB captures are processed per channel
//! by the caller (the CLI), which gives per-channel intensities, i.e. each LED's colour; the
//! geometry needs one channel only (green or luminance).
//!
//! Not measured here: the emission axis of a near LED (a sphere sees only where the light is,
//! not where it points; [`calibrate_lights`] records the direction from the LED to the nominal
//! object centre, how a dome is built) and the emission profile exponent (given by the caller).
//!
//! The jobs, one module each: `sphere` locates a sphere from its silhouette (the edge points
//! come from `silhouette`), `highlight` centres a specular highlight, `geometry` turns
//! highlights into light directions and positions, `intensities` measures relative intensities
//! on a matte target, and `calibrate` runs the whole procedure over a capture set. Every item
//! is re-exported here, so `calibration::lights::X` names them all.

mod calibrate;
mod error;
mod geometry;
mod highlight;
mod intensities;
mod silhouette;
mod sphere;

#[cfg(test)]
mod tests;

pub use calibrate::{
    ChromePosition, LightCalibrationReport, LightCaptureSet, LightResidual, MatteCapture,
    calibrate_lights,
};
pub use error::{CaptureImage, LightCalibrationError};
pub use geometry::{mirror_point, refine_near_light, reflected_ray, triangulate};
pub use highlight::locate_highlight;
pub use intensities::{LightGeometry, LitSurface, relative_intensities};
pub use sphere::{SphereFit, locate_sphere};

use crate::camera::CameraModel;
use crate::image::GrayImage;
use nalgebra::{Point3, Unit, Vector3};

/// A ray: origin (camera frame, mm) and unit direction.
pub type Ray = (Point3<f64>, Unit<Vector3<f64>>);

/// Pixels this close to the silhouette (px) are left out of highlight search and shading
/// samples: they mix sphere and background.
const RIM_MARGIN_PX: f64 = 1.5;
/// Values at or above this fraction of the saturation level are clipped and left out.
const SATURATION_FRACTION: f32 = 0.98;

/// Refuses an image whose size is not the camera model's.
fn check_image_size(image: &GrayImage, model: &CameraModel) -> Result<(), LightCalibrationError> {
    if image.width != model.width || image.height != model.height {
        return Err(LightCalibrationError::InvalidInput(format!(
            "image is {}×{}, the camera model is for {}×{}",
            image.width, image.height, model.width, model.height
        )));
    }
    Ok(())
}
