//! The nokhwa backend's error: every variant names the camera (or the selector) at fault.

use crate::error::DeviceError;

/// What went wrong with a nokhwa camera. Every variant names the camera (or the selector).
#[derive(Debug, thiserror::Error)]
pub enum NokhwaCameraError {
    /// Nothing matches the selector.
    #[error("no nokhwa camera matches {selector}; {}", describe_cameras(available))]
    NotFound {
        /// The selector as given.
        selector: String,
        /// Cameras that exist, for the message.
        available: Vec<String>,
    },
    /// The selector matches several usable cameras.
    #[error("{selector} matches several nokhwa cameras ({}); name one by index", matches.join(", "))]
    Ambiguous {
        /// The selector as given.
        selector: String,
        /// The cameras it matches.
        matches: Vec<String>,
    },
    /// nokhwa could not list the cameras.
    #[error("cannot list nokhwa cameras: {message}")]
    Query {
        /// What nokhwa said.
        message: String,
    },
    /// The camera could not be opened.
    #[error("cannot open nokhwa camera {camera}: {message}")]
    Open {
        /// The camera.
        camera: String,
        /// What nokhwa said.
        message: String,
    },
    /// No offered format fits the request.
    #[error(
        "nokhwa camera {camera} offers no format {wanted} (offered: {})",
        offered.join(", ")
    )]
    NoUsableFormat {
        /// The camera.
        camera: String,
        /// What was asked, as text.
        wanted: String,
        /// The formats it offers.
        offered: Vec<String>,
    },
    /// The camera set another format than asked.
    #[error("nokhwa camera {camera} was asked for {asked} and set {got}")]
    FormatRejected {
        /// The camera.
        camera: String,
        /// What was asked.
        asked: String,
        /// What it set.
        got: String,
    },
    /// The camera lacks a control that is needed.
    #[error("nokhwa camera {camera} ({backend}) has no {control} control: {reason}")]
    ControlMissing {
        /// The camera.
        camera: String,
        /// nokhwa's backend.
        backend: String,
        /// The control.
        control: &'static str,
        /// Why, as far as nokhwa tells.
        reason: String,
    },
    /// A control stays in (or returns to) automatic mode: frames would drift with the scene.
    #[error(
        "nokhwa camera {camera}: {control} was set to {requested} but reads back {read}; \
         refusing to scan with an automatic {control} (nokhwa cannot switch it to manual on this \
         camera: use the V4L2 backend, or the vendor's tool to lock it first)"
    )]
    ControlStaysAutomatic {
        /// The camera.
        camera: String,
        /// The control.
        control: &'static str,
        /// The mode or value asked for, as text.
        requested: String,
        /// The mode or value read back, as text.
        read: String,
    },
    /// A value outside the control's range was asked for.
    #[error("nokhwa camera {camera}: {control} {asked} {unit} is outside its range {min}..={max}")]
    ControlOutOfRange {
        /// The camera.
        camera: String,
        /// The control.
        control: &'static str,
        /// The value asked for, raw.
        asked: i64,
        /// The control's units.
        unit: &'static str,
        /// The control's minimum.
        min: i64,
        /// The control's maximum.
        max: i64,
    },
    /// A control reads back another value than was set (clamped, rounded, ignored).
    #[error(
        "nokhwa camera {camera}: {control} was set to {asked} {unit} but reads back {read} {unit}; \
         refusing a camera that does not use the settings asked"
    )]
    ControlMismatch {
        /// The camera.
        camera: String,
        /// The control.
        control: &'static str,
        /// The value set, raw.
        asked: i64,
        /// The value read back, raw.
        read: i64,
        /// The control's units.
        unit: &'static str,
    },
    /// Reading or setting a control failed, or it is of a kind this backend does not drive.
    #[error("nokhwa camera {camera}: cannot {operation} {control}: {message}")]
    Control {
        /// The camera.
        camera: String,
        /// The control.
        control: &'static str,
        /// What was tried.
        operation: &'static str,
        /// What failed.
        message: String,
    },
    /// A gain other than unity was asked without a [`GainMap`](crate::camera::GainMap).
    #[error(
        "nokhwa camera {camera}: gain {gain} needs a gain mapping (NokhwaOptions::gain_map); \
         without one only unity gain is known"
    )]
    GainUnmapped {
        /// The camera.
        camera: String,
        /// The gain asked for.
        gain: f32,
    },
    /// An exposure that the backend's units cannot express.
    #[error("nokhwa camera {camera}: exposure {exposure_us} µs cannot be expressed in {unit}")]
    ExposureUnrepresentable {
        /// The camera.
        camera: String,
        /// The exposure asked for.
        exposure_us: u32,
        /// The units.
        unit: &'static str,
    },
    /// The stream failed (the camera went away, a frame could not be read).
    #[error("nokhwa camera {camera}: streaming failed: {message}")]
    Stream {
        /// The camera.
        camera: String,
        /// What failed.
        message: String,
    },
}

fn describe_cameras(available: &[String]) -> String {
    if available.is_empty() {
        "nokhwa finds no cameras on this machine".to_string()
    } else {
        format!("cameras that exist: {}", available.join(", "))
    }
}

impl DeviceError for NokhwaCameraError {}
