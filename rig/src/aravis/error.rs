//! The Aravis backend's error: every variant names the camera (or what was asked).

use crate::error::DeviceError;
use std::time::Duration;

/// The Debian package that provides the library, for messages.
pub const PACKAGE: &str = "libaravis-0.8-0";

/// What went wrong with an Aravis camera. Every variant names the camera (or what was asked).
#[derive(Debug, thiserror::Error)]
pub enum AravisError {
    /// libaravis-0.8 (or GLib) is not installed.
    #[error(
        "the Aravis backend needs libaravis-0.8 (Debian/Ubuntu: apt-get install {PACKAGE}): {0}"
    )]
    Library(String),
    /// No camera matches the selector.
    #[error("no Aravis camera matches {selector:?}; {}", describe(available))]
    NotFound {
        /// What was asked for.
        selector: String,
        /// The cameras that exist.
        available: Vec<String>,
    },
    /// An Aravis call failed.
    #[error("Aravis camera {device}: {what}: {message}")]
    Call {
        /// The camera.
        device: String,
        /// What was being done.
        what: String,
        /// Aravis' message.
        message: String,
    },
    /// A control did not take the value written.
    #[error("Aravis camera {device}: {feature} was set to {requested} but reads back {read_back}")]
    ControlMismatch {
        /// The camera.
        device: String,
        /// The GenICam feature.
        feature: String,
        /// The value written.
        requested: String,
        /// The value read back.
        read_back: String,
    },
    /// No offered pixel format can be converted (or the forced one is not offered).
    #[error("Aravis camera {device} offers no pixel format this backend converts{} (offered: {})", forced.as_ref().map(|f| format!(" as {f}")).unwrap_or_default(), offered.join(", "))]
    NoUsableFormat {
        /// The camera.
        device: String,
        /// The format asked for, if one was.
        forced: Option<String>,
        /// What it offers.
        offered: Vec<String>,
    },
    /// A setting the camera cannot take.
    #[error("Aravis camera {device}: {message}")]
    Unsupported {
        /// The camera.
        device: String,
        /// What it lacks.
        message: String,
    },
    /// No frame came within this time of the trigger (the camera is re-opened before its
    /// next use; the sequencer retries the capture).
    #[error("Aravis camera {device}: no frame within {waited:?} of the trigger")]
    NoFrame {
        /// The camera.
        device: String,
        /// How long the capture waited.
        waited: Duration,
    },
    /// The camera stopped answering and did not come back.
    #[error("Aravis camera {device} is gone (no answer for {waited:?}): {message}")]
    Gone {
        /// The camera.
        device: String,
        /// How long re-opening was tried.
        waited: Duration,
        /// The last error.
        message: String,
    },
    /// A re-opened camera is another one.
    #[error("Aravis camera {device} came back as another camera: was {was}, now {now}")]
    Replaced {
        /// The camera.
        device: String,
        /// Its identity before.
        was: String,
        /// Its identity now.
        now: String,
    },
}

fn describe(available: &[String]) -> String {
    if available.is_empty() {
        "Aravis finds no cameras (GigE Vision cameras must be on a reachable subnet)".into()
    } else {
        format!("cameras that exist: {}", available.join(", "))
    }
}

impl DeviceError for AravisError {}
