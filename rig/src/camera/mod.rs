//! The camera seam: what the capture sequencer needs from any camera (V4L2, nokhwa, Aravis, the
//! simulator's virtual camera, dataset replay), and what the device backends share: the
//! streaming worker (`worker`: thread, request and reply, time-out, re-open) and running
//! blocking device work off the async runtime.
//!
//! Frames are linear sensor values in 16 bits per sample, never gamma-encoded: an 8-, 10- or
//! 12-bit sensor's values are scaled to the 16-bit range by the backend, so downstream code sees
//! one format.

#[cfg(any(all(target_os = "linux", feature = "v4l2"), feature = "nokhwa"))]
pub(crate) mod worker;

use crate::error::HardwareError;
use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// The camera backends in this build, by the name of their cargo feature: `v4l2` (Linux),
/// `nokhwa`, `aravis`.
pub const BACKENDS: &[&str] = &[
    #[cfg(all(target_os = "linux", feature = "v4l2"))]
    "v4l2",
    #[cfg(feature = "nokhwa")]
    "nokhwa",
    #[cfg(feature = "aravis")]
    "aravis",
];

/// One captured image.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Samples per pixel: 1 (mono) or 3 (RGB, interleaved).
    pub channels: u8,
    /// Linear samples, row-major, `width × height × channels` of them.
    pub data: Vec<u16>,
    /// Exposure the frame was taken with, microseconds.
    pub exposure_us: u32,
    /// Analogue gain the frame was taken with (1 = unity).
    pub gain: f32,
    /// The camera's frame counter (gaps mean dropped frames).
    pub sequence: u64,
    /// When the exposure started, on the camera's clock.
    pub timestamp: Duration,
}

impl Frame {
    /// Sample at pixel (x, y), channel c.
    pub fn sample(&self, x: u32, y: u32, c: u8) -> u16 {
        self.data[((y * self.width + x) * self.channels as u32 + c as u32) as usize]
    }

    /// Whether any sample is at the 16-bit ceiling (clipped).
    pub fn has_clipped(&self) -> bool {
        self.data.contains(&u16::MAX)
    }
}

/// How a gain (1 = unity) maps to the device's raw gain control:
/// `raw = raw_at_unity + (gain − 1) × raw_per_unit`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainMap {
    /// Raw control value at unity gain.
    pub raw_at_unity: i64,
    /// Raw control steps per unit of gain.
    pub raw_per_unit: f64,
}

/// Which physical camera a backend opened: recorded in a scan and checked when it resumes, so a
/// scan is never continued with another camera.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraIdentity {
    /// The backend (`aravis`, `v4l2`, `nokhwa`, `sim`).
    pub backend: String,
    /// Vendor.
    pub vendor: String,
    /// Model.
    pub model: String,
    /// Serial number (the device id where the camera reports none; the bus address for V4L2).
    pub serial: String,
    /// The lens focus as set and read back, where the backend drives it: the intrinsics hold
    /// for one focus only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus: Option<i64>,
}

impl std::fmt::Display for CameraIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {} serial {}", self.vendor, self.model, self.serial)?;
        match self.focus {
            Some(focus) => write!(f, " at focus {focus}"),
            None => Ok(()),
        }
    }
}

/// A camera that delivers linear frames with manual exposure and gain.
#[async_trait]
pub trait Camera: Send + Sync {
    /// Human-readable identity for messages (device path, model, serial).
    fn describe(&self) -> String;
    /// Frame size, pixels.
    fn resolution(&self) -> (u32, u32);
    /// Sets the exposure; returns the value the camera actually uses (read back).
    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError>;
    /// Sets the analogue gain; returns the value the camera actually uses (read back).
    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError>;
    /// The next frame of the stream. Frames started before a change of lighting may still show
    /// the old lighting (as UVC cameras do): the sequencer discards those.
    async fn capture(&self) -> Result<Frame, HardwareError>;
    /// Which camera this is (vendor, model, serial), where the backend can tell.
    fn identity(&self) -> Option<CameraIdentity> {
        None
    }
    /// The host-clock instant `frame`'s exposure began, or the earliest it can have begun,
    /// where the backend can relate its frames to the host clock (frame metadata: a V4L2
    /// buffer timestamp, the trigger a GenICam frame answered, the simulator's clock). The
    /// sequencer rejects a frame that began before the LED it is wanted for switched on; for a
    /// frame without it (`None`) it falls back to discarding a fixed number of frames.
    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        let _ = frame;
        None
    }
    /// Whether [`Camera::capture_triggered`] works (a hardware trigger input is wired).
    fn supports_trigger(&self) -> bool {
        false
    }
    /// Waits for a frame exposed on the hardware trigger, up to `timeout`.
    async fn capture_triggered(&self, timeout: Duration) -> Result<Frame, HardwareError> {
        let _ = timeout;
        Err(HardwareError::Unsupported {
            device: self.describe(),
            capability: "hardware-triggered capture",
        })
    }
}

/// What a panic carried, for messages.
// Used by the device backends only.
#[cfg_attr(
    not(any(feature = "v4l2", feature = "nokhwa", feature = "aravis")),
    allow(dead_code)
)]
pub(crate) fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".to_string())
}

/// Runs a backend's blocking device work off the async runtime; a panic or failure of the
/// worker becomes the backend's error through `worker_failed` (given "panicked: …" or
/// "failed: …").
// Used by the device backends only.
#[cfg_attr(
    not(any(feature = "v4l2", feature = "nokhwa", feature = "aravis")),
    allow(dead_code)
)]
pub(crate) async fn run_blocking<T: Send + 'static, E: Send + 'static>(
    work: impl FnOnce() -> Result<T, E> + Send + 'static,
    worker_failed: impl FnOnce(String) -> E,
) -> Result<T, E> {
    tokio::task::spawn_blocking(work).await.map_err(|e| {
        worker_failed(if e.is_panic() {
            format!("panicked: {}", panic_message(&*e.into_panic()))
        } else {
            format!("failed: {e}")
        })
    })?
}
