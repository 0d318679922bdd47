//! The V4L2 backend's error: every variant names the device.

use crate::error::DeviceError;
use crate::pixel::V4l2Format;
use std::io;

/// What went wrong with a V4L2 camera. Every variant names the device.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    /// Nothing matches the selector.
    #[error("no V4L2 camera matches {device}; {}", describe_devices(available))]
    NotFound {
        /// The selector as given.
        device: String,
        /// Devices that exist, for the message.
        available: Vec<String>,
    },
    /// The selector matches several cameras.
    #[error("{device} matches several V4L2 cameras ({}); name one by path", matches.join(", "))]
    Ambiguous {
        /// The selector as given.
        device: String,
        /// The cameras it matches.
        matches: Vec<String>,
    },
    /// The device exists but could not be opened (permissions, gone).
    #[error("cannot open V4L2 device {device}: {source}")]
    Open {
        /// The device path.
        device: String,
        /// What the OS said.
        #[source]
        source: io::Error,
    },
    /// The device is not a streaming single-planar capture device (e.g. a UVC metadata node).
    #[error("V4L2 device {device} ({card}) is not a single-planar streaming capture device")]
    NotCapture {
        /// The device path.
        device: String,
        /// Its card name.
        card: String,
    },
    /// No offered format can be converted to linear 16-bit.
    #[error(
        "V4L2 device {device} offers no format this backend converts (offered: {}; supported: {})",
        offered.join(", "),
        supported_formats()
    )]
    NoUsableFormat {
        /// The device path.
        device: String,
        /// The formats it offers.
        offered: Vec<String>,
    },
    /// The format asked for is not offered, or cannot be converted.
    #[error(
        "V4L2 device {device}: format {fourcc} is not one it offers that this backend converts (offered: {})",
        offered.join(", ")
    )]
    FormatUnavailable {
        /// The device path.
        device: String,
        /// The format asked for.
        fourcc: String,
        /// The formats it offers.
        offered: Vec<String>,
    },
    /// The driver set a different format than asked (or a re-opened device came back with
    /// another one).
    #[error("V4L2 device {device} was asked for {asked} and set {got}")]
    FormatRejected {
        /// The device path.
        device: String,
        /// What was asked, as text.
        asked: String,
        /// What the driver set, as text.
        got: String,
    },
    /// An ioctl failed.
    #[error("V4L2 device {device}: {operation} failed: {source}")]
    Io {
        /// The device path.
        device: String,
        /// The operation.
        operation: &'static str,
        /// What the driver said.
        #[source]
        source: io::Error,
    },
    /// The device lacks a control that is needed.
    #[error("V4L2 device {device} has no {control} control")]
    ControlMissing {
        /// The device path.
        device: String,
        /// The control, as `v4l2-ctl -l` names it.
        control: &'static str,
    },
    /// A value outside the control's range was asked for.
    #[error("V4L2 device {device}: {control} {asked} is outside its range {min}..={max}")]
    ControlOutOfRange {
        /// The device path.
        device: String,
        /// The control.
        control: &'static str,
        /// The value asked for.
        asked: i64,
        /// The control's minimum.
        min: i64,
        /// The control's maximum.
        max: i64,
    },
    /// A control reads back another value than was set: the camera does not do what it is
    /// told, and frames taken with it would be wrong.
    #[error(
        "V4L2 device {device}: {control} was set to {asked} but reads back {read}; refusing a camera that does not use the settings asked"
    )]
    ControlMismatch {
        /// The device path.
        device: String,
        /// The control.
        control: &'static str,
        /// The value set.
        asked: i64,
        /// The value read back.
        read: i64,
    },
    /// Setting or reading a control failed.
    #[error("V4L2 device {device}: cannot {operation} {control}: {source}")]
    Control {
        /// The device path.
        device: String,
        /// The control.
        control: &'static str,
        /// "set" or "read back".
        operation: &'static str,
        /// What the driver said.
        #[source]
        source: io::Error,
    },
    /// A gain other than unity was asked without a [`GainMap`](crate::camera::GainMap).
    #[error(
        "V4L2 device {device}: gain {gain} needs a gain mapping (V4l2Options::gain_map); without one only unity gain is known"
    )]
    GainUnmapped {
        /// The device path.
        device: String,
        /// The gain asked for.
        gain: f32,
    },
    /// The streaming thread stopped (the device failed or went away).
    #[error("V4L2 device {device}: streaming failed: {message}")]
    Stream {
        /// The device path.
        device: String,
        /// What failed.
        message: String,
    },
    /// A blocking task failed unexpectedly.
    #[error("V4L2 device {device}: {message}")]
    Worker {
        /// The device path.
        device: String,
        /// What failed.
        message: String,
    },
}

fn describe_devices(available: &[String]) -> String {
    if available.is_empty() {
        "no V4L2 devices exist on this machine".to_string()
    } else {
        format!("devices that exist: {}", available.join(", "))
    }
}

impl DeviceError for V4l2Error {}

/// The formats this backend converts, most preferred first, for messages.
fn supported_formats() -> String {
    V4l2Format::PREFERENCE
        .iter()
        .map(|f| f.to_string().trim_end().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}
