//! A camera behind [`Camera`] through the `nokhwa` crate: the backend for platforms the V4L2
//! one does not cover (Windows Media Foundation, macOS AVFoundation). It builds and runs on
//! Linux too, where nokhwa wraps the same `v4l` crate as the V4L2 backend (`crate::v4l2`, cargo
//! feature `v4l2`); there the V4L2 backend is the better choice (deep mono formats, more
//! controls). This module uses nothing of the V4L2 one: it builds with the `nokhwa` feature
//! alone, on any platform nokhwa supports.
//!
//! What it does:
//! - Opens a camera by index or by a substring of its name ([`NokhwaSelector`], on the command
//!   line `nokhwa:0` or `nokhwa:Logitech`); [`list`] tells which cameras and formats exist.
//! - Picks a format at the requested size ([`choose_format`]): every format nokhwa 0.10 knows is
//!   8-bit, so "deepest" means least processed — uncompressed mono, then YUYV and NV12 (full
//!   resolution luma), then packed RGB, and MJPEG last (lossy).
//! - Converts every frame to 16-bit samples with the shared converters of
//!   [`crate::pixel`] ([`to_linear16`]): the luma of `GRAY`, `YUYV`, `NV12` and (decoded) `MJPEG` as one
//!   channel, `RAWRGB`/`RAWBGR` as three.
//! - Puts exposure and gain in manual mode and sets them, then reads each back: a camera whose
//!   control stays automatic, or whose value does not stick, is refused with an error naming the
//!   camera, the control, and the requested and read-back value or mode
//!   ([`NokhwaCameraError::ControlStaysAutomatic`], [`NokhwaCameraError::ControlMismatch`]).
//!   nokhwa cannot switch every backend's control from automatic to manual (Media Foundation
//!   keeps a control's current mode when setting its value; AVFoundation exposes no exposure
//!   time through it): such a camera is refused at open rather than scanned with drifting
//!   exposure.
//! - nokhwa's camera is not `Send` and its calls block, so it lives on a thread of its own that
//!   keeps dequeuing frames (stale frames never pile up in the driver's queue) and answers
//!   commands between frames; [`Camera::capture`] returns the first frame dequeued after the
//!   thread saw the request.
//! - A capture (or setting) that gets no answer in time fails with
//!   [`HardwareError::CameraTimeout`]; the thread is abandoned and the camera re-opened, format
//!   and settings re-applied and verified, before its next use ([`NokhwaCamera::reopen`] does it
//!   at once).
//!
//! The decisions (format choice, control negotiation, conversion dispatch) run on a small
//! internal `Device` trait, which nokhwa's camera implements and tests fake.
//!
//! Limits:
//! - Gamma: the 8-bit formats come out of the camera's image pipeline and are usually
//!   gamma-encoded (sRGB/BT.709-like). Samples are taken as delivered — scaled to 16 bits, not
//!   linearised — so their values are not proportional to light until the camera's response is
//!   calibrated; opening warns about it. 10-, 12- and 16-bit and Bayer formats need the V4L2
//!   backend: nokhwa 0.10 has no such formats.
//! - On Linux nokhwa looks for `GRAY` where V4L2 says `GREY`, so mono 8-bit cameras show up with
//!   their other formats only.
//! - Exposure units per backend: V4L2 `exposure_time_absolute` in 100 µs; Media Foundation's
//!   `CameraControl_Exposure` in whole powers of two of a second, so the exposure actually used
//!   (what [`Camera::set_exposure_us`] returns) is the nearest power of two.
//! - Gain units are device-specific: without a [`GainMap`] only unity gain (taken as the gain
//!   control's minimum) is known, and other gains are refused.
//! - A frame's `timestamp` is the driver's capture time where nokhwa reports one (wall clock on
//!   V4L2), else the time since the camera was opened at which the frame was dequeued;
//!   `sequence` counts frames dequeued, continued across re-opens.
//! - Listing formats opens each camera, and nokhwa may leave it set to its first format.
//! - A re-open uses the same index: a USB camera that comes back under another index (another
//!   `/dev/videoN`) is not followed.

use crate::camera::panic_message;
use crate::camera::{Camera, Frame, GainMap};
use crate::error::HardwareError;
use crate::pixel::{PixelFormat, to_linear16};
use async_trait::async_trait;
use nokhwa::Buffer;
use nokhwa::NokhwaError;
use nokhwa::utils::{
    ApiBackend, CameraControl, CameraFormat, CameraIndex, ControlValueDescription,
    ControlValueSetter, FrameFormat, KnownCameraControl, KnownCameraControlFlag, RequestedFormat,
    RequestedFormatType,
};
use std::fmt;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::str::FromStr;
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex as StdMutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::{Mutex, oneshot};

/// The prefix that names a nokhwa camera on the command line (`--camera nokhwa:0`).
pub const SPEC_PREFIX: &str = "nokhwa:";

/// Shortest capture time-out when none is configured.
const MIN_CAPTURE_TIMEOUT: Duration = Duration::from_secs(2);
/// How long opening (format, controls, stream start) may take: USB cameras take seconds.
const OPEN_TIMEOUT: Duration = Duration::from_secs(15);
/// Pause between attempts to re-open a camera.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);

/// V4L2 control ids (linux/v4l2-controls.h) that nokhwa reaches only as
/// [`KnownCameraControl::Other`]: its `Exposure` is `V4L2_CID_EXPOSURE`, which UVC webcams lack.
const V4L2_CID_EXPOSURE_AUTO: u128 = 0x009a_0901;
const V4L2_CID_EXPOSURE_ABSOLUTE: u128 = 0x009a_0902;
const V4L2_CID_AUTOGAIN: u128 = 0x0098_0912;
/// `V4L2_EXPOSURE_MANUAL`, the `auto_exposure` menu entry for manual exposure.
const V4L2_EXPOSURE_MANUAL: i64 = 1;
/// Units of `exposure_time_absolute`, microseconds.
const V4L2_EXPOSURE_UNIT_US: f64 = 100.0;

/// Which camera to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NokhwaSelector {
    /// nokhwa's index (on Linux the N of `/dev/videoN`).
    Index(u32),
    /// A case-insensitive substring of the camera's name, matching exactly one usable camera.
    Name(String),
}

impl NokhwaSelector {
    /// The selector of a `--camera` value that starts with [`SPEC_PREFIX`] (`nokhwa:0`,
    /// `nokhwa:Logitech`, `nokhwa:"HD Pro Webcam"`); `None` for any other value (a V4L2 one).
    pub fn from_spec(spec: &str) -> Option<Self> {
        let rest = spec.strip_prefix(SPEC_PREFIX)?;
        Some(rest.parse().unwrap_or_else(|never| match never {}))
    }
}

impl FromStr for NokhwaSelector {
    type Err = std::convert::Infallible;

    /// A number is an index; anything else a name (surrounding quotes, as a profile file may
    /// keep them, are dropped).
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let text = text.trim();
        let unquoted = text
            .strip_prefix('"')
            .and_then(|t| t.strip_suffix('"'))
            .unwrap_or(text);
        Ok(match unquoted.parse::<u32>() {
            Ok(index) => NokhwaSelector::Index(index),
            Err(_) => NokhwaSelector::Name(unquoted.to_string()),
        })
    }
}

impl fmt::Display for NokhwaSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NokhwaSelector::Index(index) => write!(f, "{SPEC_PREFIX}{index}"),
            NokhwaSelector::Name(name) => write!(f, "{SPEC_PREFIX}{name:?}"),
        }
    }
}

/// Settings of a nokhwa camera.
#[derive(Debug, Clone, PartialEq)]
pub struct NokhwaOptions {
    /// Frame size; `None` takes the largest the chosen format offers.
    pub size: Option<(u32, u32)>,
    /// Frame rate to ask for; `None` takes the highest at the chosen size.
    pub frame_rate: Option<u32>,
    /// Exposure applied at open, microseconds.
    pub exposure_us: u32,
    /// Gain applied at open (1 = unity).
    pub gain: f32,
    /// How gain maps to the raw control; `None`: only unity gain (the control's minimum).
    pub gain_map: Option<GainMap>,
    /// How long a capture waits for a frame; `None`: 2 s, or three frame intervals or three
    /// exposures if longer.
    pub capture_timeout: Option<Duration>,
    /// How long to keep trying to re-open the camera after a time-out (a USB camera that hung
    /// may be re-enumerated meanwhile).
    pub reopen_timeout: Duration,
}

impl Default for NokhwaOptions {
    fn default() -> Self {
        Self {
            size: None,
            frame_rate: None,
            exposure_us: 10_000,
            gain: 1.0,
            gain_map: None,
            capture_timeout: None,
            reopen_timeout: Duration::from_secs(5),
        }
    }
}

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
    /// A gain other than unity was asked without a [`GainMap`].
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

/// One format a camera offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NokhwaFormat {
    /// nokhwa's frame format.
    pub frame_format: FrameFormat,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Frames per second.
    pub frame_rate: u32,
}

impl NokhwaFormat {
    fn of(format: &CameraFormat) -> Self {
        Self {
            frame_format: format.format(),
            width: format.width(),
            height: format.height(),
            frame_rate: format.frame_rate(),
        }
    }

    fn camera_format(&self) -> CameraFormat {
        CameraFormat::new_from(self.width, self.height, self.frame_format, self.frame_rate)
    }

    /// Samples per pixel of the frames this backend makes from the format.
    pub fn channels(&self) -> u8 {
        match self.frame_format {
            FrameFormat::RAWRGB | FrameFormat::RAWBGR => 3,
            _ => 1,
        }
    }
}

impl fmt::Display for NokhwaFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {}×{} @ {} fps",
            self.frame_format, self.width, self.height, self.frame_rate
        )
    }
}

/// A camera as [`list`] finds it.
#[derive(Debug, Clone, PartialEq)]
pub struct NokhwaCameraInfo {
    /// nokhwa's index.
    pub index: CameraIndex,
    /// Its name.
    pub name: String,
    /// nokhwa's description (on Linux, the device node).
    pub description: String,
    /// The formats it offers, or why they could not be read (on Linux, a metadata node).
    pub formats: Result<Vec<NokhwaFormat>, String>,
}

impl NokhwaCameraInfo {
    /// Whether it offers a format at all (a capture node, not a metadata one).
    fn usable(&self) -> bool {
        matches!(&self.formats, Ok(formats) if !formats.is_empty())
    }

    /// One line for listings and messages: `nokhwa:0 (HD Pro Webcam C920)`, marked when it
    /// offers no formats (the selector to pass to `--camera` comes first).
    pub fn label(&self) -> String {
        let kind = if self.usable() { "" } else { ", no formats" };
        format!("{SPEC_PREFIX}{} ({}{kind})", self.index, self.name)
    }
}

/// The cameras nokhwa's native backend finds, each with its formats. Blocking: each camera is
/// opened to enumerate them (call it from `spawn_blocking` in async code).
pub fn list() -> Result<Vec<NokhwaCameraInfo>, NokhwaCameraError> {
    let backend = native_backend()?;
    let cameras = nokhwa::query(backend).map_err(|e| NokhwaCameraError::Query {
        message: e.to_string(),
    })?;
    Ok(cameras
        .into_iter()
        .map(|info| NokhwaCameraInfo {
            formats: list_formats(info.index(), backend),
            index: info.index().clone(),
            name: info.human_name(),
            description: info.description().to_string(),
        })
        .collect())
}

/// This platform's native nokhwa backend, named (not `Auto`) so that a camera reports which one
/// it runs on: how exposure and gain are driven depends on it.
fn native_backend() -> Result<ApiBackend, NokhwaCameraError> {
    nokhwa::native_api_backend().ok_or_else(|| NokhwaCameraError::Query {
        message: format!("nokhwa has no native backend on {}", std::env::consts::OS),
    })
}

fn list_formats(index: &CameraIndex, backend: ApiBackend) -> Result<Vec<NokhwaFormat>, String> {
    let any = RequestedFormat::with_formats(RequestedFormatType::None, &FORMAT_PREFERENCE);
    let mut camera =
        nokhwa::Camera::with_backend(index.clone(), any, backend).map_err(|e| e.to_string())?;
    let formats = camera
        .compatible_camera_formats()
        .map_err(|e| e.to_string());
    close_quietly(camera);
    Ok(formats?.iter().map(NokhwaFormat::of).collect())
}

/// Which of the listed cameras `selector` names: an index must exist; a name must be a
/// case-insensitive substring of exactly one camera's name — among those that offer formats,
/// when several share it (a Linux webcam's capture and metadata nodes do).
pub(crate) fn resolve(
    selector: &NokhwaSelector,
    cameras: &[NokhwaCameraInfo],
) -> Result<NokhwaCameraInfo, NokhwaCameraError> {
    let not_found = || NokhwaCameraError::NotFound {
        selector: selector.to_string(),
        available: cameras.iter().map(NokhwaCameraInfo::label).collect(),
    };
    match selector {
        NokhwaSelector::Index(index) => cameras
            .iter()
            .find(|c| c.index == CameraIndex::Index(*index))
            .cloned()
            .ok_or_else(not_found),
        NokhwaSelector::Name(name) => {
            let wanted = name.to_lowercase();
            let named: Vec<&NokhwaCameraInfo> = cameras
                .iter()
                .filter(|c| c.name.to_lowercase().contains(&wanted))
                .collect();
            let usable: Vec<&NokhwaCameraInfo> =
                named.iter().copied().filter(|c| c.usable()).collect();
            let several = match (named.as_slice(), usable.as_slice()) {
                ([], _) => return Err(not_found()),
                ([only], _) | (_, [only]) => return Ok((*only).clone()),
                // None of them offers a format: which one was meant is anyone's guess.
                (named, []) => named,
                (_, usable) => usable,
            };
            Err(NokhwaCameraError::Ambiguous {
                selector: selector.to_string(),
                matches: several.iter().map(|c| c.label()).collect(),
            })
        }
    }
}

/// nokhwa's frame formats, most preferred first. All are 8-bit, so the order is by how little
/// the camera processed them: mono, then full-resolution luma (YUYV, NV12), then RGB, then
/// lossy MJPEG.
pub const FORMAT_PREFERENCE: [FrameFormat; 6] = [
    FrameFormat::GRAY,
    FrameFormat::YUYV,
    FrameFormat::NV12,
    FrameFormat::RAWRGB,
    FrameFormat::RAWBGR,
    FrameFormat::MJPEG,
];

/// The format to use: the most preferred frame format offered at `size` (or, without a size,
/// the most preferred one at its largest size), at `frame_rate` if given, else its highest.
pub fn choose_format(
    offered: &[NokhwaFormat],
    size: Option<(u32, u32)>,
    frame_rate: Option<u32>,
) -> Option<NokhwaFormat> {
    let area = |f: &NokhwaFormat| f.width as u64 * f.height as u64;
    FORMAT_PREFERENCE.into_iter().find_map(|frame_format| {
        let of_format = offered.iter().filter(|f| f.frame_format == frame_format);
        let at_size: Vec<&NokhwaFormat> = match size {
            Some(size) => of_format.filter(|f| (f.width, f.height) == size).collect(),
            None => {
                let formats: Vec<&NokhwaFormat> = of_format.collect();
                let largest = formats.iter().map(|f| area(f)).max()?;
                let widest = formats
                    .iter()
                    .filter(|f| area(f) == largest)
                    .map(|f| f.width)
                    .max()?;
                formats
                    .into_iter()
                    .filter(|f| area(f) == largest && f.width == widest)
                    .collect()
            }
        };
        match frame_rate {
            Some(fps) => at_size.into_iter().find(|f| f.frame_rate == fps),
            None => at_size.into_iter().max_by_key(|f| f.frame_rate),
        }
        .copied()
    })
}

/// What the backend logic needs of a nokhwa camera. nokhwa's [`nokhwa::Camera`] implements it;
/// tests fake it.
pub(crate) trait Device {
    /// nokhwa's backend (it decides how exposure and gain are driven).
    fn backend(&self) -> ApiBackend;
    /// The formats the camera offers.
    fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError>;
    /// Sets the format; returns the one in use afterwards.
    fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError>;
    /// A control's description, current value and flags.
    fn control(&self, control: KnownCameraControl) -> Result<CameraControl, NokhwaError>;
    /// Sets a control.
    fn set_control(
        &mut self,
        control: KnownCameraControl,
        value: ControlValueSetter,
    ) -> Result<(), NokhwaError>;
    /// Starts streaming.
    fn open_stream(&mut self) -> Result<(), NokhwaError>;
    /// The next frame (blocks until one arrives).
    fn frame(&mut self) -> Result<Buffer, NokhwaError>;
}

impl Device for nokhwa::Camera {
    fn backend(&self) -> ApiBackend {
        nokhwa::Camera::backend(self)
    }

    fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError> {
        Ok(self
            .compatible_camera_formats()?
            .iter()
            .map(NokhwaFormat::of)
            .collect())
    }

    fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError> {
        let wanted = [format.frame_format];
        let exact = RequestedFormatType::Exact(format.camera_format());
        self.set_camera_requset(RequestedFormat::with_formats(exact, &wanted))?;
        Ok(NokhwaFormat::of(&self.refresh_camera_format()?))
    }

    fn control(&self, control: KnownCameraControl) -> Result<CameraControl, NokhwaError> {
        self.camera_control(control)
    }

    fn set_control(
        &mut self,
        control: KnownCameraControl,
        value: ControlValueSetter,
    ) -> Result<(), NokhwaError> {
        self.set_camera_control(control, value)
    }

    fn open_stream(&mut self) -> Result<(), NokhwaError> {
        nokhwa::Camera::open_stream(self)
    }

    fn frame(&mut self) -> Result<Buffer, NokhwaError> {
        nokhwa::Camera::frame(self)
    }
}

/// How a setting leaves automatic mode on one backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum ModeSwitch {
    /// A separate control selects the mode (V4L2's `auto_exposure` menu, `gain_automatic`);
    /// `manual` is its value for manual mode. A camera without it has no automatic mode.
    Separate {
        control: KnownCameraControl,
        name: &'static str,
        manual: ControlValueSetter,
    },
    /// The mode is a flag of the control itself (Media Foundation's Automatic/Manual), which
    /// nokhwa keeps as it is when setting the value: only the read-back flag tells.
    Flag,
}

/// How one setting (exposure or gain) is driven on one backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Setting {
    pub control: KnownCameraControl,
    pub name: &'static str,
    pub unit: &'static str,
    pub mode: ModeSwitch,
}

/// Units of a backend's exposure control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ExposureUnits {
    /// V4L2 `exposure_time_absolute`: 100 µs.
    HundredMicroseconds,
    /// Media Foundation / DirectShow `CameraControl_Exposure`: log2 of seconds.
    Log2Seconds,
}

impl ExposureUnits {
    fn name(self) -> &'static str {
        match self {
            ExposureUnits::HundredMicroseconds => "×100 µs",
            ExposureUnits::Log2Seconds => "log2 s",
        }
    }

    /// The raw control value nearest to `exposure_us` (`None` for zero in log units).
    pub(crate) fn to_raw(self, exposure_us: u32) -> Option<i64> {
        match self {
            ExposureUnits::HundredMicroseconds => {
                Some((exposure_us as f64 / V4L2_EXPOSURE_UNIT_US).round() as i64)
            }
            ExposureUnits::Log2Seconds => {
                (exposure_us > 0).then(|| (exposure_us as f64 * 1e-6).log2().round() as i64)
            }
        }
    }

    /// The exposure, microseconds, of a raw control value.
    pub(crate) fn to_us(self, raw: i64) -> u32 {
        let us = match self {
            ExposureUnits::HundredMicroseconds => raw as f64 * V4L2_EXPOSURE_UNIT_US,
            ExposureUnits::Log2Seconds => 2f64.powf(raw as f64) * 1e6,
        };
        us.round().clamp(0.0, u32::MAX as f64) as u32
    }
}

/// How exposure and gain are driven on one nokhwa backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ControlProfile {
    /// `None`: nokhwa offers no manual exposure time on this backend.
    pub exposure: Option<(Setting, ExposureUnits)>,
    /// `None`: nokhwa offers no gain control on this backend.
    pub gain: Option<Setting>,
}

/// The profile of a backend.
pub(crate) fn control_profile(backend: ApiBackend) -> ControlProfile {
    match backend {
        ApiBackend::Video4Linux => ControlProfile {
            exposure: Some((
                Setting {
                    control: KnownCameraControl::Other(V4L2_CID_EXPOSURE_ABSOLUTE),
                    name: "exposure_time_absolute",
                    unit: ExposureUnits::HundredMicroseconds.name(),
                    mode: ModeSwitch::Separate {
                        control: KnownCameraControl::Other(V4L2_CID_EXPOSURE_AUTO),
                        name: "auto_exposure",
                        manual: ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL),
                    },
                },
                ExposureUnits::HundredMicroseconds,
            )),
            gain: Some(Setting {
                control: KnownCameraControl::Gain,
                name: "gain",
                unit: "raw",
                mode: ModeSwitch::Separate {
                    control: KnownCameraControl::Other(V4L2_CID_AUTOGAIN),
                    name: "gain_automatic",
                    manual: ControlValueSetter::Boolean(false),
                },
            }),
        },
        ApiBackend::MediaFoundation => ControlProfile {
            exposure: Some((
                Setting {
                    control: KnownCameraControl::Exposure,
                    name: "exposure",
                    unit: ExposureUnits::Log2Seconds.name(),
                    mode: ModeSwitch::Flag,
                },
                ExposureUnits::Log2Seconds,
            )),
            gain: Some(Setting {
                control: KnownCameraControl::Gain,
                name: "gain",
                unit: "raw",
                mode: ModeSwitch::Flag,
            }),
        },
        // AVFoundation's exposure through nokhwa is a mode menu and an ISO/duration pair it
        // sets only in "custom" mode, not a value to verify; other backends are not built.
        _ => ControlProfile {
            exposure: None,
            gain: None,
        },
    }
}

fn backend_name(backend: ApiBackend) -> String {
    format!("{backend:?}")
}

fn describe_value(value: &ControlValueSetter) -> String {
    match value {
        ControlValueSetter::Integer(v) | ControlValueSetter::EnumValue(v) => v.to_string(),
        ControlValueSetter::Boolean(b) => b.to_string(),
        other => other.to_string(),
    }
}

/// The integer a control reads, if it is an integer control.
fn integer_value(control: &CameraControl) -> Option<i64> {
    match control.value() {
        ControlValueSetter::Integer(v) | ControlValueSetter::EnumValue(v) => Some(v),
        ControlValueSetter::Boolean(b) => Some(b as i64),
        _ => None,
    }
}

/// Whether an automatic mode owns the control: the Automatic flag (Media Foundation), or the
/// control inactive (V4L2 marks the manual value inactive while an auto mode is on).
fn automatic_mode(control: &CameraControl) -> Option<&'static str> {
    if control.flag().contains(&KnownCameraControlFlag::Automatic) {
        Some("automatic mode")
    } else if !control.active() {
        Some("inactive (an automatic mode owns it)")
    } else {
        None
    }
}

/// Leaves automatic mode through a separate mode control, verified by reading it back.
fn switch_to_manual(
    device: &mut dyn Device,
    camera: &str,
    setting: &Setting,
) -> Result<(), NokhwaCameraError> {
    let ModeSwitch::Separate {
        control,
        name,
        manual,
    } = &setting.mode
    else {
        return Ok(());
    };
    let Ok(current) = device.control(*control) else {
        // No mode control: the camera has no automatic mode for this setting.
        return Ok(());
    };
    if current.value() == *manual {
        return Ok(());
    }
    let set = device.set_control(*control, manual.clone());
    let read = device
        .control(*control)
        .map_err(|e| NokhwaCameraError::Control {
            camera: camera.to_string(),
            control: name,
            operation: "read back",
            message: e.to_string(),
        })?;
    if read.value() != *manual {
        return Err(NokhwaCameraError::ControlStaysAutomatic {
            camera: camera.to_string(),
            control: name,
            requested: format!("{} (manual)", describe_value(manual)),
            read: match set {
                Ok(()) => describe_value(&read.value()),
                Err(e) => format!("{} (setting it failed: {e})", describe_value(&read.value())),
            },
        });
    }
    Ok(())
}

/// Puts `setting` in manual mode, sets it to `raw`, and reads it back; refuses a value outside
/// the control's range (before writing), a control still owned by an automatic mode, and a
/// read-back off by a step or more. Returns the value read back.
pub(crate) fn set_verified(
    device: &mut dyn Device,
    camera: &str,
    setting: &Setting,
    raw: i64,
) -> Result<i64, NokhwaCameraError> {
    switch_to_manual(device, camera, setting)?;
    let info = device
        .control(setting.control)
        .map_err(|e| NokhwaCameraError::ControlMissing {
            camera: camera.to_string(),
            backend: backend_name(device.backend()),
            control: setting.name,
            reason: e.to_string(),
        })?;
    let control_error = |operation: &'static str, message: String| NokhwaCameraError::Control {
        camera: camera.to_string(),
        control: setting.name,
        operation,
        message,
    };
    let step = match info.description() {
        ControlValueDescription::IntegerRange { min, max, step, .. } => {
            if raw < *min || raw > *max {
                return Err(NokhwaCameraError::ControlOutOfRange {
                    camera: camera.to_string(),
                    control: setting.name,
                    asked: raw,
                    unit: setting.unit,
                    min: *min,
                    max: *max,
                });
            }
            *step
        }
        ControlValueDescription::Integer { step, .. } => *step,
        other => {
            return Err(control_error(
                "set",
                format!("it is not an integer control ({other:?})"),
            ));
        }
    };
    let set = device.set_control(setting.control, ControlValueSetter::Integer(raw));
    let read_control = device
        .control(setting.control)
        .map_err(|e| control_error("read back", e.to_string()))?;
    if let Some(mode) = automatic_mode(&read_control) {
        return Err(NokhwaCameraError::ControlStaysAutomatic {
            camera: camera.to_string(),
            control: setting.name,
            requested: format!("{raw} {} (manual)", setting.unit),
            read: mode.to_string(),
        });
    }
    let read = integer_value(&read_control)
        .ok_or_else(|| control_error("read back", format!("{:?}", read_control.value())))?;
    // A camera may round to its step; anything further off is not what was asked.
    if read.abs_diff(raw) >= step.unsigned_abs().max(1) {
        return Err(NokhwaCameraError::ControlMismatch {
            camera: camera.to_string(),
            control: setting.name,
            asked: raw,
            read,
            unit: setting.unit,
        });
    }
    if let Err(error) = set {
        // The value is in place all the same (nokhwa reports some read-back quirks as errors).
        tracing::debug!(camera, control = setting.name, %error, "set reported an error, but the value reads back");
    }
    tracing::debug!(camera, control = setting.name, raw, read, "control set");
    Ok(read)
}

/// Sets the exposure; returns the exposure read back, microseconds.
pub(crate) fn apply_exposure(
    device: &mut dyn Device,
    camera: &str,
    exposure_us: u32,
) -> Result<u32, NokhwaCameraError> {
    let backend = device.backend();
    let Some((setting, units)) = control_profile(backend).exposure else {
        return Err(NokhwaCameraError::ControlMissing {
            camera: camera.to_string(),
            backend: backend_name(backend),
            control: "exposure",
            reason: "nokhwa offers no manual exposure time on this backend".to_string(),
        });
    };
    let raw = units
        .to_raw(exposure_us)
        .ok_or(NokhwaCameraError::ExposureUnrepresentable {
            camera: camera.to_string(),
            exposure_us,
            unit: units.name(),
        })?;
    let read = set_verified(device, camera, &setting, raw)?;
    Ok(units.to_us(read))
}

/// Sets the gain (1 = unity); returns the gain read back.
pub(crate) fn apply_gain(
    device: &mut dyn Device,
    camera: &str,
    gain: f32,
    map: Option<&GainMap>,
) -> Result<f32, NokhwaCameraError> {
    let unmapped = || NokhwaCameraError::GainUnmapped {
        camera: camera.to_string(),
        gain,
    };
    let Some(setting) = control_profile(device.backend()).gain else {
        return if gain == 1.0 {
            Ok(1.0)
        } else {
            Err(unmapped())
        };
    };
    let info = match device.control(setting.control) {
        Ok(info) => info,
        // No gain control: the camera has unity gain only.
        Err(_) if gain == 1.0 => return Ok(1.0),
        Err(e) => {
            return Err(NokhwaCameraError::ControlMissing {
                camera: camera.to_string(),
                backend: backend_name(device.backend()),
                control: setting.name,
                reason: e.to_string(),
            });
        }
    };
    let raw = match map {
        Some(map) if gain.is_finite() => {
            map.raw_at_unity + ((gain as f64 - 1.0) * map.raw_per_unit).round() as i64
        }
        // Without a mapping, unity is taken as the control's minimum.
        None if gain == 1.0 => match info.description() {
            ControlValueDescription::IntegerRange { min, .. } => *min,
            _ => return Err(unmapped()),
        },
        _ => return Err(unmapped()),
    };
    let read = set_verified(device, camera, &setting, raw)?;
    Ok(match map {
        Some(map) if map.raw_per_unit != 0.0 => {
            (1.0 + (read - map.raw_at_unity) as f64 / map.raw_per_unit) as f32
        }
        // Verified against the unity value within a step.
        _ => 1.0,
    })
}

/// What configuring an opened device produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Configured {
    pub format: NokhwaFormat,
    pub exposure_us: u32,
    pub gain: f32,
}

/// The settings to apply when a device is (re-)opened.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Plan {
    pub size: Option<(u32, u32)>,
    pub frame_rate: Option<u32>,
    /// On a re-open: the format the camera had, which it must get again.
    pub format: Option<NokhwaFormat>,
    pub exposure_us: u32,
    pub gain: f32,
    pub gain_map: Option<GainMap>,
}

/// Chooses and sets the format, applies and verifies manual exposure and gain, and starts the
/// stream.
pub(crate) fn configure(
    device: &mut dyn Device,
    camera: &str,
    plan: &Plan,
) -> Result<Configured, NokhwaCameraError> {
    let offered = device.formats().map_err(|e| NokhwaCameraError::Open {
        camera: camera.to_string(),
        message: format!("cannot list its formats: {e}"),
    })?;
    let wanted = match plan.format {
        Some(format) => Some(format).filter(|f| offered.contains(f)),
        None => choose_format(&offered, plan.size, plan.frame_rate),
    };
    let format = wanted.ok_or_else(|| NokhwaCameraError::NoUsableFormat {
        camera: camera.to_string(),
        wanted: match (plan.format, plan.size, plan.frame_rate) {
            (Some(format), _, _) => format!("{format} (as before re-opening)"),
            (None, Some((w, h)), Some(fps)) => format!("at {w}×{h} @ {fps} fps"),
            (None, Some((w, h)), None) => format!("at {w}×{h}"),
            (None, None, Some(fps)) => format!("at {fps} fps"),
            (None, None, None) => "at all".to_string(),
        },
        offered: offered.iter().map(NokhwaFormat::to_string).collect(),
    })?;
    let set = device
        .set_format(format)
        .map_err(|e| NokhwaCameraError::FormatRejected {
            camera: camera.to_string(),
            asked: format.to_string(),
            got: format!("an error: {e}"),
        })?;
    if set != format {
        return Err(NokhwaCameraError::FormatRejected {
            camera: camera.to_string(),
            asked: format.to_string(),
            got: set.to_string(),
        });
    }
    if plan.format.is_none() {
        tracing::warn!(
            camera,
            format = %format,
            "nokhwa delivers 8-bit frames, which cameras usually gamma-encode; photometric \
             stereo needs linear values (calibrate the camera's response first)"
        );
    }
    let exposure_us = apply_exposure(device, camera, plan.exposure_us)?;
    let gain = apply_gain(device, camera, plan.gain, plan.gain_map.as_ref())?;
    device
        .open_stream()
        .map_err(|e| NokhwaCameraError::Stream {
            camera: camera.to_string(),
            message: format!("cannot start the stream: {e}"),
        })?;
    Ok(Configured {
        format,
        exposure_us,
        gain,
    })
}

/// Converts one frame of `format` to 16-bit samples, [`NokhwaFormat::channels`] per pixel,
/// with the shared converters of `crate::pixel` (8-bit `v` becomes `v << 8`, 255 becomes `u16::MAX`).
pub(crate) fn convert(format: &NokhwaFormat, data: &[u8]) -> Result<Vec<u16>, String> {
    let (width, height) = (format.width, format.height);
    let converted = match format.frame_format {
        FrameFormat::GRAY => to_linear16(PixelFormat::Grey, width, height, 0, data),
        FrameFormat::YUYV => to_linear16(PixelFormat::Yuyv, width, height, 0, data),
        // NV12 starts with its full-resolution luma plane.
        FrameFormat::NV12 => to_linear16(PixelFormat::Grey, width, height, 0, data),
        // Interleaved 8-bit RGB is 8-bit mono three times as wide.
        FrameFormat::RAWRGB => to_linear16(PixelFormat::Grey, width * 3, height, 0, data),
        FrameFormat::RAWBGR => {
            to_linear16(PixelFormat::Grey, width * 3, height, 0, data).map(|mut samples| {
                samples.chunks_exact_mut(3).for_each(|bgr| bgr.swap(0, 2));
                samples
            })
        }
        FrameFormat::MJPEG => {
            let luma = decode_jpeg_luma(data, width, height)?;
            to_linear16(PixelFormat::Grey, width, height, 0, &luma)
        }
    };
    converted.map_err(|e| e.to_string())
}

/// An `APP0` segment tagged `AVI1`: the mark of a motion-JPEG frame, for which the decoder
/// supplies the standard Huffman tables (ITU T.81 K.3) that such frames omit.
const AVI1_APP0: [u8; 9] = [0xff, 0xe0, 0x00, 0x07, b'A', b'V', b'I', b'1', 0x00];

/// Whether a JPEG defines Huffman tables (a `DHT` segment) before its first scan.
fn has_huffman_tables(jpeg: &[u8]) -> bool {
    const DHT: u8 = 0xc4;
    const SOS: u8 = 0xda;
    let mut at = 2;
    while let [0xff, marker, high, low, ..] = jpeg[at.min(jpeg.len())..] {
        match marker {
            DHT => return true,
            SOS => return false,
            _ => at += 2 + u16::from_be_bytes([high, low]) as usize,
        }
    }
    false
}

/// The luma plane of a JPEG frame. UVC MJPEG frames often omit their Huffman tables and the
/// `AVI1` mark that would tell the decoder to use the standard ones: such a frame gets the mark.
fn decode_jpeg_luma(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, String> {
    use zune_jpeg::JpegDecoder;
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let marked;
    let data = if data.len() > 2 && !has_huffman_tables(data) {
        marked = [&data[..2], &AVI1_APP0[..], &data[2..]].concat();
        &marked[..]
    } else {
        data
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(data), options);
    let luma = decoder
        .decode()
        .map_err(|e| format!("cannot decode an MJPEG frame: {e}"))?;
    let info = decoder.info().ok_or("an MJPEG frame without a header")?;
    if (info.width as u32, info.height as u32) != (width, height) {
        return Err(format!(
            "an MJPEG frame of {}×{} in a {width}×{height} stream",
            info.width, info.height
        ));
    }
    Ok(luma)
}

/// The capture time-out: the configured one, else the longest of 2 s, three frame intervals
/// and three exposures.
fn capture_timeout(configured: Option<Duration>, frame_rate: u32, exposure_us: u32) -> Duration {
    configured.unwrap_or_else(|| {
        let frame_interval = match frame_rate {
            0 => Duration::ZERO,
            fps => Duration::from_secs(1) / fps,
        };
        MIN_CAPTURE_TIMEOUT
            .max(frame_interval * 3)
            .max(Duration::from_micros(exposure_us as u64) * 3)
    })
}

/// Opens a device; called on the camera's own thread (nokhwa's camera is not `Send`).
pub(crate) type Opener =
    Arc<dyn Fn() -> Result<Box<dyn Device>, NokhwaCameraError> + Send + Sync + 'static>;

/// A frame from the camera's thread.
struct Captured {
    data: Vec<u16>,
    sequence: u64,
    timestamp: Duration,
}

/// What the camera's thread is asked to do.
enum Command {
    SetExposure(u32, oneshot::Sender<Result<u32, NokhwaCameraError>>),
    SetGain(f32, oneshot::Sender<Result<f32, NokhwaCameraError>>),
    Capture(oneshot::Sender<Result<Captured, NokhwaCameraError>>),
}

/// An open camera: its thread and the way to talk to it.
struct Session {
    commands: std_mpsc::Sender<Command>,
    /// Why the thread stopped, if it failed.
    failure: Arc<StdMutex<Option<String>>>,
    thread: Option<JoinHandle<()>>,
}

struct State {
    session: Option<Session>,
    /// The thread of a torn-down session, to be joined before the camera is opened again.
    retired: Option<JoinHandle<()>>,
    /// Settings asked for, re-applied on a re-open.
    exposure_us: u32,
    gain: f32,
    /// Settings read back, for frames.
    exposure_read_us: u32,
    gain_read: f32,
    /// Frames dequeued by earlier sessions.
    sequence_offset: u64,
    last_sequence: Option<u64>,
}

/// A camera through nokhwa. See the [module documentation](self) for what it does and its
/// limits.
pub struct NokhwaCamera {
    camera: String,
    backend: ApiBackend,
    format: NokhwaFormat,
    options: NokhwaOptions,
    opener: Opener,
    epoch: Instant,
    state: Mutex<State>,
}

impl NokhwaCamera {
    /// Opens the camera `selector` names, chooses its format, applies and verifies manual
    /// exposure and gain, and starts streaming.
    pub async fn open(
        selector: &NokhwaSelector,
        options: NokhwaOptions,
    ) -> Result<Self, NokhwaCameraError> {
        let selector_owned = selector.clone();
        let info = blocking(&selector.to_string(), move || {
            if !nokhwa::nokhwa_check() {
                return Err(NokhwaCameraError::Query {
                    message: "camera access is not authorised (grant it in the system settings)"
                        .to_string(),
                });
            }
            resolve(&selector_owned, &list()?)
        })
        .await?;
        let camera = format!("{SPEC_PREFIX}{} ({})", info.index, info.name);
        let index = info.index.clone();
        let backend = native_backend()?;
        let opener: Opener = Arc::new(move || {
            let any = RequestedFormat::with_formats(RequestedFormatType::None, &FORMAT_PREFERENCE);
            nokhwa::Camera::with_backend(index.clone(), any, backend)
                .map(|camera| Box::new(camera) as Box<dyn Device>)
                .map_err(|e| NokhwaCameraError::Open {
                    camera: format!("{SPEC_PREFIX}{index}"),
                    message: e.to_string(),
                })
        });
        Self::open_with(camera, opener, options).await
    }

    /// Opens a camera through `opener` (nokhwa's, or a fake in tests).
    pub(crate) async fn open_with(
        camera: String,
        opener: Opener,
        options: NokhwaOptions,
    ) -> Result<Self, NokhwaCameraError> {
        let epoch = Instant::now();
        let plan = Plan {
            size: options.size,
            frame_rate: options.frame_rate,
            format: None,
            exposure_us: options.exposure_us,
            gain: options.gain,
            gain_map: options.gain_map,
        };
        let (session, backend, configured) =
            start_session(&camera, Arc::clone(&opener), plan, epoch).await?;
        tracing::info!(
            camera = %camera,
            backend = ?backend,
            format = %configured.format,
            exposure_us = configured.exposure_us,
            gain = configured.gain,
            "nokhwa camera streaming"
        );
        let state = State {
            session: Some(session),
            retired: None,
            exposure_us: options.exposure_us,
            gain: options.gain,
            exposure_read_us: configured.exposure_us,
            gain_read: configured.gain,
            sequence_offset: 0,
            last_sequence: None,
        };
        Ok(Self {
            camera,
            backend,
            format: configured.format,
            options,
            opener,
            epoch,
            state: Mutex::new(state),
        })
    }

    /// The format in use.
    pub fn format(&self) -> NokhwaFormat {
        self.format
    }

    /// Closes the camera and opens it again with its format and current settings, verified
    /// (what a time-out does before the next use).
    pub async fn reopen(&self) -> Result<(), NokhwaCameraError> {
        let mut state = self.state.lock().await;
        retire(&mut state);
        self.ensure_open(&mut state).await
    }

    /// Re-opens the camera if its session was torn down (after a time-out or a stream failure),
    /// with its format and the current settings; retries for a while, as a USB camera that hung
    /// may be re-enumerated meanwhile.
    async fn ensure_open(&self, state: &mut State) -> Result<(), NokhwaCameraError> {
        if state.session.is_some() {
            return Ok(());
        }
        if let Some(thread) = state.retired.take() {
            // The old stream must be off the device before it is opened again.
            let wait = self.timeout(state) * 2 + Duration::from_secs(1);
            let joined =
                tokio::time::timeout(wait, tokio::task::spawn_blocking(move || thread.join()));
            if joined.await.is_err() {
                tracing::warn!(camera = %self.camera, ?wait, "camera thread did not stop; re-opening anyway");
            }
        }
        tracing::info!(camera = %self.camera, "re-opening the nokhwa camera");
        let deadline = Instant::now() + self.options.reopen_timeout;
        let plan = Plan {
            size: Some((self.format.width, self.format.height)),
            frame_rate: Some(self.format.frame_rate),
            format: Some(self.format),
            exposure_us: state.exposure_us,
            gain: state.gain,
            gain_map: self.options.gain_map,
        };
        let (session, configured) = loop {
            let attempt = start_session(
                &self.camera,
                Arc::clone(&self.opener),
                plan.clone(),
                self.epoch,
            )
            .await;
            match attempt {
                Ok((session, _, configured)) => break (session, configured),
                Err(
                    error @ (NokhwaCameraError::Open { .. } | NokhwaCameraError::Stream { .. }),
                ) if Instant::now() < deadline => {
                    tracing::debug!(camera = %self.camera, %error, "re-opening failed; retrying");
                    tokio::time::sleep(REOPEN_INTERVAL).await;
                }
                Err(error) => return Err(error),
            }
        };
        state.exposure_read_us = configured.exposure_us;
        state.gain_read = configured.gain;
        state.sequence_offset = state.last_sequence.map_or(0, |s| s + 1);
        state.session = Some(session);
        Ok(())
    }

    fn timeout(&self, state: &State) -> Duration {
        capture_timeout(
            self.options.capture_timeout,
            self.format.frame_rate,
            state.exposure_read_us.max(state.exposure_us),
        )
    }

    /// Sends a command to the camera's thread and waits for its answer; a time-out or a dead
    /// thread tears the session down (the camera is re-opened before its next use).
    async fn request<T>(
        &self,
        state: &mut State,
        command: impl FnOnce(oneshot::Sender<Result<T, NokhwaCameraError>>) -> Command,
    ) -> Result<T, HardwareError> {
        self.ensure_open(state).await?;
        let timeout = self.timeout(state);
        let session = state
            .session
            .as_ref()
            .expect("ensure_open leaves a session");
        let (reply, answer) = oneshot::channel();
        let timed_out = match session.commands.send(command(reply)) {
            Ok(()) => match tokio::time::timeout(timeout, answer).await {
                Ok(Ok(result)) => return result.map_err(HardwareError::from),
                Ok(Err(_)) => false,
                Err(_) => true,
            },
            // The thread is gone already.
            Err(_) => false,
        };
        if timed_out {
            tracing::warn!(
                camera = %self.camera,
                ?timeout,
                "no answer in time; the camera is re-opened before its next use"
            );
            retire(state);
            return Err(HardwareError::CameraTimeout {
                device: self.camera.clone(),
                waited: timeout,
            });
        }
        let message = lock(&session.failure)
            .take()
            .unwrap_or_else(|| "the camera thread ended".to_string());
        retire(state);
        Err(NokhwaCameraError::Stream {
            camera: self.camera.clone(),
            message,
        }
        .into())
    }
}

/// Tears the session down: its thread stops once its current call returns.
fn retire(state: &mut State) {
    if let Some(mut session) = state.session.take() {
        // Dropping the sender ends the thread's loop.
        state.retired = session.thread.take();
    }
}

#[async_trait]
impl Camera for NokhwaCamera {
    fn describe(&self) -> String {
        format!("{} [{:?}, {}]", self.camera, self.backend, self.format)
    }

    fn resolution(&self) -> (u32, u32) {
        (self.format.width, self.format.height)
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        let mut state = self.state.lock().await;
        let read = self
            .request(&mut state, |reply| Command::SetExposure(exposure_us, reply))
            .await?;
        state.exposure_us = exposure_us;
        state.exposure_read_us = read;
        Ok(read)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let mut state = self.state.lock().await;
        let read = self
            .request(&mut state, |reply| Command::SetGain(gain, reply))
            .await?;
        state.gain = gain;
        state.gain_read = read;
        Ok(read)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let mut state = self.state.lock().await;
        let captured = self.request(&mut state, Command::Capture).await?;
        let sequence = state.sequence_offset + captured.sequence;
        state.last_sequence = Some(sequence);
        Ok(Frame {
            width: self.format.width,
            height: self.format.height,
            channels: self.format.channels(),
            data: captured.data,
            exposure_us: state.exposure_read_us,
            gain: state.gain_read,
            sequence,
            timestamp: captured.timestamp,
        })
    }
}

/// Starts a camera thread: it opens the device, configures it and answers with the result,
/// then streams until its command channel closes or the stream fails.
async fn start_session(
    camera: &str,
    opener: Opener,
    plan: Plan,
    epoch: Instant,
) -> Result<(Session, ApiBackend, Configured), NokhwaCameraError> {
    let (commands, receiver) = std_mpsc::channel();
    let (ready_tx, ready) = oneshot::channel();
    let failure = Arc::new(StdMutex::new(None));
    let context = ThreadContext {
        camera: camera.to_string(),
        plan,
        epoch,
        failure: Arc::clone(&failure),
    };
    let thread = std::thread::Builder::new()
        .name("nokhwa-camera".to_string())
        .spawn(move || camera_thread(opener, context, receiver, ready_tx))
        .map_err(|e| NokhwaCameraError::Open {
            camera: camera.to_string(),
            message: format!("cannot start its thread: {e}"),
        })?;
    let session = Session {
        commands,
        failure,
        thread: Some(thread),
    };
    match tokio::time::timeout(OPEN_TIMEOUT, ready).await {
        Ok(Ok(Ok((backend, configured)))) => Ok((session, backend, configured)),
        Ok(Ok(Err(error))) => Err(error),
        Ok(Err(_)) => Err(NokhwaCameraError::Open {
            camera: camera.to_string(),
            message: lock(&session.failure)
                .take()
                .unwrap_or_else(|| "its thread ended while opening".to_string()),
        }),
        Err(_) => Err(NokhwaCameraError::Open {
            camera: camera.to_string(),
            message: format!("it did not open within {OPEN_TIMEOUT:?}"),
        }),
    }
}

/// What a camera thread knows.
struct ThreadContext {
    camera: String,
    plan: Plan,
    epoch: Instant,
    failure: Arc<StdMutex<Option<String>>>,
}

type Ready = oneshot::Sender<Result<(ApiBackend, Configured), NokhwaCameraError>>;

fn camera_thread(
    opener: Opener,
    context: ThreadContext,
    commands: std_mpsc::Receiver<Command>,
    ready: Ready,
) {
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        let mut device = match opener() {
            Ok(device) => device,
            Err(error) => {
                let _ = ready.send(Err(error));
                return;
            }
        };
        match configure(&mut *device, &context.camera, &context.plan) {
            Ok(configured) => {
                let _ = ready.send(Ok((device.backend(), configured)));
                if let Err(message) = stream(&mut *device, &context, configured, &commands) {
                    tracing::warn!(camera = %context.camera, %message, "nokhwa streaming stopped");
                    *lock(&context.failure) = Some(message);
                }
            }
            Err(error) => {
                let _ = ready.send(Err(error));
            }
        }
        close_quietly(device);
    }));
    if let Err(panic) = outcome {
        *lock(&context.failure) = Some(format!(
            "the camera thread panicked: {}",
            panic_message(&*panic)
        ));
    }
}

/// Dequeues frames until the command channel closes or a frame cannot be read, answering
/// commands between frames and converting the first frame dequeued after a capture request.
fn stream(
    device: &mut dyn Device,
    context: &ThreadContext,
    configured: Configured,
    commands: &std_mpsc::Receiver<Command>,
) -> Result<(), String> {
    let camera = context.camera.as_str();
    let mut waiting: Option<oneshot::Sender<Result<Captured, NokhwaCameraError>>> = None;
    let mut sequence = 0u64;
    loop {
        loop {
            match commands.try_recv() {
                Ok(Command::Capture(reply)) => waiting = Some(reply),
                Ok(Command::SetExposure(exposure_us, reply)) => {
                    let _ = reply.send(apply_exposure(device, camera, exposure_us));
                }
                Ok(Command::SetGain(gain, reply)) => {
                    let map = context.plan.gain_map;
                    let _ = reply.send(apply_gain(device, camera, gain, map.as_ref()));
                }
                Err(std_mpsc::TryRecvError::Empty) => break,
                Err(std_mpsc::TryRecvError::Disconnected) => return Ok(()),
            }
        }
        let buffer = device
            .frame()
            .map_err(|e| format!("reading a frame: {e}"))?;
        let dequeued = context.epoch.elapsed();
        let this = sequence;
        sequence += 1;
        let Some(reply) = waiting.take() else {
            continue;
        };
        if reply.is_closed() {
            continue;
        }
        match convert(&configured.format, buffer.buffer()) {
            Ok(data) => {
                let _ = reply.send(Ok(Captured {
                    data,
                    sequence: this,
                    timestamp: buffer.capture_timestamp().unwrap_or(dequeued),
                }));
            }
            Err(error) => {
                tracing::warn!(camera, sequence = this, %error, "dropping a malformed frame");
                waiting = Some(reply);
            }
        }
    }
}

/// Drops a nokhwa camera, which stops its stream and panics if that fails: a camera that went
/// away must not take the thread down with it.
fn close_quietly<T>(camera: T) {
    if let Err(panic) = catch_unwind(AssertUnwindSafe(move || drop(camera))) {
        tracing::warn!(
            error = panic_message(&*panic),
            "closing the nokhwa camera failed"
        );
    }
}

use crate::lock_unpoisoned as lock;

/// Runs blocking nokhwa work off the async runtime.
async fn blocking<T: Send + 'static>(
    camera: &str,
    work: impl FnOnce() -> Result<T, NokhwaCameraError> + Send + 'static,
) -> Result<T, NokhwaCameraError> {
    let camera = camera.to_string();
    crate::camera::run_blocking(work, |what| NokhwaCameraError::Open {
        camera,
        message: format!("the nokhwa task {what}"),
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use nokhwa::utils::Resolution;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    const AUTO_EXPOSURE: KnownCameraControl = KnownCameraControl::Other(V4L2_CID_EXPOSURE_AUTO);
    const EXPOSURE_ABSOLUTE: KnownCameraControl =
        KnownCameraControl::Other(V4L2_CID_EXPOSURE_ABSOLUTE);
    const AUTOGAIN: KnownCameraControl = KnownCameraControl::Other(V4L2_CID_AUTOGAIN);
    /// `V4L2_EXPOSURE_APERTURE_PRIORITY`: what UVC webcams start in.
    const V4L2_EXPOSURE_APERTURE_PRIORITY: i64 = 3;

    fn format(frame_format: FrameFormat, width: u32, height: u32, fps: u32) -> NokhwaFormat {
        NokhwaFormat {
            frame_format,
            width,
            height,
            frame_rate: fps,
        }
    }

    fn range(min: i64, max: i64, value: i64) -> ControlValueDescription {
        ControlValueDescription::IntegerRange {
            min,
            max,
            value,
            step: 1,
            default: value,
        }
    }

    /// How a fake camera treats what it is told.
    #[derive(Debug, Clone, Default)]
    struct Quirks {
        /// Its automatic exposure ignores being switched off (V4L2: `auto_exposure` reads back
        /// aperture priority; Media Foundation: the Automatic flag stays).
        refuses_manual: bool,
        /// It clamps exposure to this raw value, below the range it advertises.
        clamps_exposure_to: Option<i64>,
    }

    /// The state of a fake camera, shared with the test.
    #[derive(Default)]
    struct Shared {
        /// `frame()` blocks while this is set (a hung camera).
        hang: AtomicBool,
        opens: AtomicUsize,
        /// Frames `frame()` returned, across opens.
        dequeued: AtomicUsize,
        /// Every control set, as (control, value), across opens.
        sets: StdMutex<Vec<(KnownCameraControl, ControlValueSetter)>>,
    }

    /// A camera that behaves like one of nokhwa's backends: V4L2's separate mode controls and
    /// `INACTIVE` flag, or Media Foundation's Automatic/Manual flag, which setting a value
    /// keeps.
    struct FakeDevice {
        backend: ApiBackend,
        formats: Vec<NokhwaFormat>,
        format: Option<NokhwaFormat>,
        controls: Vec<CameraControl>,
        quirks: Quirks,
        shared: Arc<Shared>,
        streaming: bool,
        frame_interval: Duration,
    }

    impl FakeDevice {
        fn v4l2(quirks: Quirks, shared: Arc<Shared>) -> Self {
            let control = |id, name: &str, description, active| {
                CameraControl::new(id, name.to_string(), description, vec![], active)
            };
            Self {
                backend: ApiBackend::Video4Linux,
                formats: vec![
                    format(FrameFormat::MJPEG, 1920, 1080, 30),
                    format(FrameFormat::YUYV, 640, 480, 30),
                    format(FrameFormat::YUYV, 16, 8, 30),
                    format(FrameFormat::YUYV, 16, 8, 60),
                ],
                format: None,
                controls: vec![
                    control(
                        AUTO_EXPOSURE,
                        "Auto Exposure",
                        range(0, 3, V4L2_EXPOSURE_APERTURE_PRIORITY),
                        true,
                    ),
                    control(
                        EXPOSURE_ABSOLUTE,
                        "Exposure Time, Absolute",
                        range(3, 2047, 156),
                        false,
                    ),
                    control(
                        AUTOGAIN,
                        "Gain, Automatic",
                        ControlValueDescription::Boolean {
                            value: true,
                            default: true,
                        },
                        true,
                    ),
                    control(KnownCameraControl::Gain, "Gain", range(0, 255, 64), true),
                ],
                quirks,
                shared,
                streaming: false,
                frame_interval: Duration::from_millis(5),
            }
        }

        fn media_foundation(quirks: Quirks, shared: Arc<Shared>) -> Self {
            let control = |id, value, min, max| {
                CameraControl::new(
                    id,
                    format!("{id}"),
                    ControlValueDescription::IntegerRange {
                        min,
                        max,
                        value,
                        step: 1,
                        default: value,
                    },
                    vec![KnownCameraControlFlag::Automatic],
                    true,
                )
            };
            Self {
                backend: ApiBackend::MediaFoundation,
                formats: vec![format(FrameFormat::YUYV, 16, 8, 30)],
                controls: vec![
                    control(KnownCameraControl::Exposure, -5, -13, -1),
                    control(KnownCameraControl::Gain, 0, 0, 100),
                ],
                ..Self::v4l2(quirks, shared)
            }
        }

        fn find(&mut self, id: KnownCameraControl) -> Option<&mut CameraControl> {
            self.controls.iter_mut().find(|c| c.control() == id)
        }
    }

    fn with_value(control: &CameraControl, value: &ControlValueSetter) -> ControlValueDescription {
        match (control.description().clone(), value) {
            (
                ControlValueDescription::IntegerRange {
                    min,
                    max,
                    step,
                    default,
                    ..
                },
                ControlValueSetter::Integer(v),
            ) => ControlValueDescription::IntegerRange {
                min,
                max,
                value: *v,
                step,
                default,
            },
            (ControlValueDescription::Boolean { default, .. }, ControlValueSetter::Boolean(b)) => {
                ControlValueDescription::Boolean { value: *b, default }
            }
            (description, value) => panic!("the fake cannot set {description:?} to {value:?}"),
        }
    }

    impl Device for FakeDevice {
        fn backend(&self) -> ApiBackend {
            self.backend
        }

        fn formats(&mut self) -> Result<Vec<NokhwaFormat>, NokhwaError> {
            Ok(self.formats.clone())
        }

        fn set_format(&mut self, format: NokhwaFormat) -> Result<NokhwaFormat, NokhwaError> {
            self.format = Some(format);
            Ok(format)
        }

        fn control(&self, id: KnownCameraControl) -> Result<CameraControl, NokhwaError> {
            let mut control = self
                .controls
                .iter()
                .find(|c| c.control() == id)
                .cloned()
                .ok_or_else(|| NokhwaError::GetPropertyError {
                    property: id.to_string(),
                    error: "not found/not supported".to_string(),
                })?;
            if self.backend == ApiBackend::Video4Linux && id == EXPOSURE_ABSOLUTE {
                // V4L2 marks the manual exposure inactive while an automatic mode is on.
                let auto = self.controls.iter().find(|c| c.control() == AUTO_EXPOSURE);
                let manual = auto.map(|c| c.value())
                    == Some(ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL));
                control.set_active(manual);
            }
            Ok(control)
        }

        fn set_control(
            &mut self,
            id: KnownCameraControl,
            value: ControlValueSetter,
        ) -> Result<(), NokhwaError> {
            lock(&self.shared.sets).push((id, value.clone()));
            let quirks = self.quirks.clone();
            let backend = self.backend;
            let control = self.find(id).ok_or_else(|| NokhwaError::SetPropertyError {
                property: id.to_string(),
                value: value.to_string(),
                error: "not found".to_string(),
            })?;
            let stored = match (&value, id) {
                (ControlValueSetter::Integer(_), AUTO_EXPOSURE) if quirks.refuses_manual => {
                    ControlValueSetter::Integer(V4L2_EXPOSURE_APERTURE_PRIORITY)
                }
                (ControlValueSetter::Integer(v), EXPOSURE_ABSOLUTE) => ControlValueSetter::Integer(
                    quirks.clamps_exposure_to.map_or(*v, |max| (*v).min(max)),
                ),
                _ => value.clone(),
            };
            let description = with_value(control, &stored);
            // Media Foundation through nokhwa keeps the control's current mode flag; a camera
            // that does not refuse manual mode is taken as one left in manual already.
            let flags = match backend {
                ApiBackend::MediaFoundation if quirks.refuses_manual => {
                    vec![KnownCameraControlFlag::Automatic]
                }
                ApiBackend::MediaFoundation => vec![KnownCameraControlFlag::Manual],
                _ => vec![],
            };
            let active = control.active();
            *control =
                CameraControl::new(id, control.name().to_string(), description, flags, active);
            Ok(())
        }

        fn open_stream(&mut self) -> Result<(), NokhwaError> {
            self.streaming = true;
            Ok(())
        }

        fn frame(&mut self) -> Result<Buffer, NokhwaError> {
            assert!(self.streaming, "frame() before open_stream()");
            while self.shared.hang.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(5));
            }
            std::thread::sleep(self.frame_interval);
            self.shared.dequeued.fetch_add(1, Ordering::SeqCst);
            let format = self.format.expect("a format was set");
            let (width, height) = (format.width, format.height);
            // YUYV with luma x + 16 y, chroma 0x80.
            let data: Vec<u8> = (0..height)
                .flat_map(|y| (0..width).flat_map(move |x| [(x + 16 * y) as u8, 0x80]))
                .collect();
            Ok(Buffer::new(
                Resolution::new(width, height),
                &data,
                format.frame_format,
            ))
        }
    }

    fn plan() -> Plan {
        Plan {
            size: None,
            frame_rate: None,
            format: None,
            exposure_us: 10_000,
            gain: 1.0,
            gain_map: None,
        }
    }

    fn set_values(shared: &Shared, id: KnownCameraControl) -> Vec<ControlValueSetter> {
        lock(&shared.sets)
            .iter()
            .filter(|(c, _)| *c == id)
            .map(|(_, v)| v.clone())
            .collect()
    }

    #[test]
    fn a_working_v4l2_camera_is_switched_to_manual_and_verified() {
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::v4l2(Quirks::default(), Arc::clone(&shared));
        let plan = Plan {
            size: Some((16, 8)),
            ..plan()
        };
        let configured = configure(&mut device, "cam", &plan).unwrap();
        assert_eq!(configured.format, format(FrameFormat::YUYV, 16, 8, 60));
        assert_eq!(configured.exposure_us, 10_000);
        assert_eq!(configured.gain, 1.0);
        assert!(device.streaming);
        assert_eq!(
            set_values(&shared, AUTO_EXPOSURE),
            [ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL)]
        );
        assert_eq!(
            set_values(&shared, EXPOSURE_ABSOLUTE),
            [ControlValueSetter::Integer(100)]
        );
        assert_eq!(
            set_values(&shared, AUTOGAIN),
            [ControlValueSetter::Boolean(false)]
        );
        // Unity gain without a mapping is the control's minimum.
        assert_eq!(
            set_values(&shared, KnownCameraControl::Gain),
            [ControlValueSetter::Integer(0)]
        );
        // A later exposure change rounds to the control's 100 µs units and reads back.
        assert_eq!(apply_exposure(&mut device, "cam", 2_449).unwrap(), 2_400);
    }

    #[test]
    fn a_v4l2_camera_that_keeps_auto_exposure_is_refused_naming_the_control_and_values() {
        let shared = Arc::new(Shared::default());
        let quirks = Quirks {
            refuses_manual: true,
            ..Quirks::default()
        };
        let mut device = FakeDevice::v4l2(quirks, Arc::clone(&shared));
        let err = configure(&mut device, "nokhwa:0 (C920)", &plan()).unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::ControlStaysAutomatic { camera, control, requested, read }
                if camera == "nokhwa:0 (C920)" && *control == "auto_exposure"
                    && requested == "1 (manual)" && read == "3"),
            "{err:?}"
        );
        assert!(
            err.to_string().starts_with(
                "nokhwa camera nokhwa:0 (C920): auto_exposure was set to 1 (manual) but reads back 3"
            ),
            "{err}"
        );
        // Never streamed, never set an exposure it could not verify.
        assert!(!device.streaming);
        assert!(set_values(&shared, EXPOSURE_ABSOLUTE).is_empty());
    }

    #[test]
    fn an_exposure_left_inactive_by_an_automatic_mode_is_refused() {
        // A camera without a mode control nokhwa can reach, whose exposure stays inactive.
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::v4l2(Quirks::default(), shared);
        device.controls.retain(|c| c.control() != AUTO_EXPOSURE);
        let err = apply_exposure(&mut device, "cam", 10_000).unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::ControlStaysAutomatic { control, read, .. }
                if *control == "exposure_time_absolute" && read.starts_with("inactive")),
            "{err:?}"
        );
        assert!(err.to_string().contains("100 ×100 µs (manual)"), "{err}");
    }

    #[test]
    fn a_media_foundation_camera_that_stays_automatic_is_refused() {
        let shared = Arc::new(Shared::default());
        let quirks = Quirks {
            refuses_manual: true,
            ..Quirks::default()
        };
        let mut device = FakeDevice::media_foundation(quirks, Arc::clone(&shared));
        let err = configure(&mut device, "nokhwa:1 (Brio)", &plan()).unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::ControlStaysAutomatic { control, requested, read, .. }
                if *control == "exposure" && requested == "-7 log2 s (manual)"
                    && read == "automatic mode"),
            "{err:?}"
        );
        // It was tried (nokhwa can only set the value there), and the stream never started.
        assert_eq!(
            set_values(&shared, KnownCameraControl::Exposure),
            [ControlValueSetter::Integer(-7)]
        );
        assert!(!device.streaming);
    }

    #[test]
    fn a_media_foundation_camera_in_manual_mode_uses_powers_of_two_of_a_second() {
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::media_foundation(Quirks::default(), shared);
        let configured = configure(&mut device, "cam", &plan()).unwrap();
        // 10 ms is nearest to 2^-7 s.
        assert_eq!(configured.exposure_us, 7_813);
        assert_eq!(
            apply_exposure(&mut device, "cam", 500_000).unwrap(),
            500_000
        );
        // Below its range (2^-13 s ≈ 122 µs) before anything is written.
        let err = apply_exposure(&mut device, "cam", 30).unwrap_err();
        assert!(
            matches!(
                &err,
                NokhwaCameraError::ControlOutOfRange {
                    asked: -15,
                    min: -13,
                    max: -1,
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(matches!(
            apply_exposure(&mut device, "cam", 0).unwrap_err(),
            NokhwaCameraError::ExposureUnrepresentable { exposure_us: 0, .. }
        ));
    }

    #[test]
    fn a_camera_that_clamps_the_exposure_is_refused_with_both_values() {
        let shared = Arc::new(Shared::default());
        let quirks = Quirks {
            clamps_exposure_to: Some(333),
            ..Quirks::default()
        };
        let mut device = FakeDevice::v4l2(quirks, shared);
        configure(&mut device, "cam", &plan()).unwrap();
        assert_eq!(apply_exposure(&mut device, "cam", 33_300).unwrap(), 33_300);
        let err = apply_exposure(&mut device, "cam", 100_000).unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::ControlMismatch { camera, control, asked: 1000, read: 333, .. }
                if camera == "cam" && *control == "exposure_time_absolute"),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            "nokhwa camera cam: exposure_time_absolute was set to 1000 ×100 µs but reads back \
             333 ×100 µs; refusing a camera that does not use the settings asked"
        );
    }

    #[test]
    fn gains_need_a_mapping_and_are_read_back_through_it() {
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::v4l2(Quirks::default(), Arc::clone(&shared));
        configure(&mut device, "cam", &plan()).unwrap();
        let err = apply_gain(&mut device, "cam", 2.0, None).unwrap_err();
        assert!(matches!(err, NokhwaCameraError::GainUnmapped { gain, .. } if gain == 2.0));
        let map = GainMap {
            raw_at_unity: 16,
            raw_per_unit: 16.0,
        };
        assert_eq!(
            apply_gain(&mut device, "cam", 2.5, Some(&map)).unwrap(),
            2.5
        );
        assert_eq!(
            set_values(&shared, KnownCameraControl::Gain).last(),
            Some(&ControlValueSetter::Integer(40))
        );
        let err = apply_gain(&mut device, "cam", 20.0, Some(&map)).unwrap_err();
        assert!(
            matches!(
                &err,
                NokhwaCameraError::ControlOutOfRange {
                    control: "gain",
                    asked: 320,
                    max: 255,
                    ..
                }
            ),
            "{err:?}"
        );
        // A camera without a gain control has unity gain only.
        device
            .controls
            .retain(|c| c.control() != KnownCameraControl::Gain);
        assert_eq!(apply_gain(&mut device, "cam", 1.0, None).unwrap(), 1.0);
        assert!(matches!(
            apply_gain(&mut device, "cam", 1.5, Some(&map)).unwrap_err(),
            NokhwaCameraError::ControlMissing {
                control: "gain",
                ..
            }
        ));
    }

    #[test]
    fn a_backend_without_manual_exposure_is_refused_at_open() {
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::v4l2(Quirks::default(), shared);
        device.backend = ApiBackend::AVFoundation;
        let err = configure(&mut device, "nokhwa:0 (FaceTime HD Camera)", &plan()).unwrap_err();
        assert_eq!(
            err.to_string(),
            "nokhwa camera nokhwa:0 (FaceTime HD Camera) (AVFoundation) has no exposure control: \
             nokhwa offers no manual exposure time on this backend"
        );
        assert!(!device.streaming);
    }

    #[test]
    fn the_format_is_the_least_processed_one_at_the_requested_size() {
        let offered = [
            format(FrameFormat::MJPEG, 1920, 1080, 30),
            format(FrameFormat::MJPEG, 1280, 720, 60),
            format(FrameFormat::YUYV, 1280, 720, 10),
            format(FrameFormat::YUYV, 640, 480, 30),
            format(FrameFormat::YUYV, 640, 480, 15),
            format(FrameFormat::NV12, 1920, 1080, 30),
            format(FrameFormat::RAWRGB, 640, 480, 30),
        ];
        assert_eq!(
            choose_format(&offered, Some((1280, 720)), None),
            Some(format(FrameFormat::YUYV, 1280, 720, 10))
        );
        assert_eq!(
            choose_format(&offered, Some((1920, 1080)), None),
            Some(format(FrameFormat::NV12, 1920, 1080, 30))
        );
        // Without a size: the most preferred format, at its largest size and fastest rate.
        assert_eq!(
            choose_format(&offered, None, None),
            Some(format(FrameFormat::YUYV, 1280, 720, 10))
        );
        assert_eq!(
            choose_format(&offered, Some((640, 480)), Some(15)),
            Some(format(FrameFormat::YUYV, 640, 480, 15))
        );
        assert_eq!(
            choose_format(&offered, Some((1280, 720)), Some(60)),
            Some(format(FrameFormat::MJPEG, 1280, 720, 60))
        );
        assert_eq!(choose_format(&offered, Some((800, 600)), None), None);
        assert_eq!(choose_format(&[], None, None), None);
    }

    #[test]
    fn no_format_at_the_size_names_what_is_offered() {
        let shared = Arc::new(Shared::default());
        let mut device = FakeDevice::v4l2(Quirks::default(), shared);
        let plan = Plan {
            size: Some((800, 600)),
            ..plan()
        };
        let err = configure(&mut device, "cam", &plan).unwrap_err();
        let message = err.to_string();
        assert!(
            message.starts_with(
                "nokhwa camera cam offers no format at 800×600 (offered: MJPEG 1920×1080 @ 30 fps, "
            ),
            "{message}"
        );
    }

    #[test]
    fn every_format_converts_to_16_bit_samples_with_the_ceiling_at_full_scale() {
        let gray = format(FrameFormat::GRAY, 3, 2, 30);
        assert_eq!(
            convert(&gray, &[0, 1, 128, 254, 255, 7]).unwrap(),
            [0, 256, 0x8000, 254 << 8, 0xffff, 7 << 8]
        );
        let yuyv = format(FrameFormat::YUYV, 2, 1, 30);
        assert_eq!(
            convert(&yuyv, &[10, 99, 255, 98]).unwrap(),
            [10 << 8, 0xffff]
        );
        // NV12: the 2×2 luma plane, then one interleaved chroma pair.
        let nv12 = format(FrameFormat::NV12, 2, 2, 30);
        assert_eq!(
            convert(&nv12, &[1, 2, 3, 4, 0x80, 0x80]).unwrap(),
            [1 << 8, 2 << 8, 3 << 8, 4 << 8]
        );
        let rgb = format(FrameFormat::RAWRGB, 2, 1, 30);
        assert_eq!(
            convert(&rgb, &[1, 2, 3, 4, 5, 255]).unwrap(),
            [1 << 8, 2 << 8, 3 << 8, 4 << 8, 5 << 8, 0xffff]
        );
        assert_eq!(rgb.channels(), 3);
        let bgr = format(FrameFormat::RAWBGR, 2, 1, 30);
        assert_eq!(
            convert(&bgr, &[1, 2, 3, 4, 5, 255]).unwrap(),
            [3 << 8, 2 << 8, 1 << 8, 0xffff, 5 << 8, 4 << 8]
        );
        let err = convert(&yuyv, &[1, 2, 3]).unwrap_err();
        assert_eq!(err, "the buffer holds 3 bytes, the image needs 4");
    }

    /// A 16×8 4:2:2 JPEG (quality 100) whose luma is `16 + 12 x + 2 y`.
    const TEST_JPEG: &[u8] = include_bytes!("nokhwa_camera/gradient_16x8.jpg");

    fn jpeg_without_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        // Segments up to the scan: marker, then a big-endian length that counts itself.
        let mut out = jpeg[..2].to_vec();
        let mut at = 2;
        loop {
            let marker = jpeg[at + 1];
            let length = u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]) as usize;
            if marker == 0xda {
                out.extend_from_slice(&jpeg[at..]);
                return out;
            }
            if marker != 0xc4 {
                out.extend_from_slice(&jpeg[at..at + 2 + length]);
            }
            at += 2 + length;
        }
    }

    #[test]
    fn mjpeg_frames_convert_to_their_luma_even_without_huffman_tables() {
        let mjpeg = format(FrameFormat::MJPEG, 16, 8, 30);
        let stripped = jpeg_without_huffman_tables(TEST_JPEG);
        assert!(has_huffman_tables(TEST_JPEG));
        assert!(!has_huffman_tables(&stripped));
        assert!(!has_huffman_tables(&TEST_JPEG[..40]));
        for data in [TEST_JPEG, &stripped[..]] {
            let samples = convert(&mjpeg, data).unwrap();
            assert_eq!(samples.len(), 16 * 8);
            for (i, &sample) in samples.iter().enumerate() {
                let (x, y) = (i as i32 % 16, i as i32 / 16);
                let expected = (16 + 12 * x + 2 * y) << 8;
                // Quality 100 JPEG: within two 8-bit levels.
                assert!(
                    (sample as i32 - expected).abs() <= 2 << 8,
                    "({x}, {y}): {sample} vs {expected}"
                );
            }
        }
        let err = convert(&format(FrameFormat::MJPEG, 32, 8, 30), TEST_JPEG).unwrap_err();
        assert_eq!(err, "an MJPEG frame of 16×8 in a 32×8 stream");
        assert!(convert(&mjpeg, &TEST_JPEG[..100]).is_err());
    }

    fn info(index: u32, name: &str, usable: bool) -> NokhwaCameraInfo {
        NokhwaCameraInfo {
            index: CameraIndex::Index(index),
            name: name.to_string(),
            description: format!("Video4Linux Device @ /dev/video{index}"),
            formats: if usable {
                Ok(vec![format(FrameFormat::YUYV, 640, 480, 30)])
            } else {
                Err("Failed to Fufill".to_string())
            },
        }
    }

    fn cameras() -> Vec<NokhwaCameraInfo> {
        vec![
            info(0, "HD Pro Webcam C920", true),
            info(1, "HD Pro Webcam C920", false),
            info(2, "Logitech BRIO", true),
            info(3, "Logitech BRIO", false),
        ]
    }

    #[test]
    fn selectors_parse_from_the_command_line() {
        assert_eq!(
            NokhwaSelector::from_spec("nokhwa:0"),
            Some(NokhwaSelector::Index(0))
        );
        assert_eq!(
            NokhwaSelector::from_spec("nokhwa:\"Logitech BRIO\""),
            Some(NokhwaSelector::Name("Logitech BRIO".to_string()))
        );
        assert_eq!(
            NokhwaSelector::from_spec("nokhwa:C920"),
            Some(NokhwaSelector::Name("C920".to_string()))
        );
        assert_eq!(NokhwaSelector::from_spec("/dev/video0"), None);
        assert_eq!(NokhwaSelector::from_spec("C920"), None);
        assert_eq!(NokhwaSelector::Index(3).to_string(), "nokhwa:3");
        assert_eq!(
            NokhwaSelector::Name("BRIO".to_string()).to_string(),
            "nokhwa:\"BRIO\""
        );
    }

    #[test]
    fn a_name_selects_the_one_usable_camera_of_that_name() {
        let cameras = cameras();
        let name = |n: &str| NokhwaSelector::Name(n.to_string());
        assert_eq!(
            resolve(&name("c920"), &cameras).unwrap().index,
            CameraIndex::Index(0)
        );
        assert_eq!(
            resolve(&name("BRIO"), &cameras).unwrap().index,
            CameraIndex::Index(2)
        );
        assert_eq!(
            resolve(&NokhwaSelector::Index(3), &cameras).unwrap().index,
            CameraIndex::Index(3)
        );
        // The only camera of that name is taken even without formats (opening it says why).
        let only = resolve(&name("webcam c9"), &cameras[1..2]).unwrap();
        assert_eq!(only.index, CameraIndex::Index(1));
        let err = resolve(
            &name("brio"),
            &[cameras[3].clone(), info(5, "Logitech BRIO", false)],
        )
        .unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::Ambiguous { .. }),
            "{err:?}"
        );
        let err = resolve(
            &name("logitech"),
            &[cameras[2].clone(), info(4, "Logitech C270", true)],
        )
        .unwrap_err();
        assert!(
            matches!(&err, NokhwaCameraError::Ambiguous { matches, .. } if matches.len() == 2),
            "{err:?}"
        );
    }

    #[test]
    fn a_selector_matching_nothing_lists_the_cameras_that_exist() {
        let err = resolve(&NokhwaSelector::Index(7), &cameras()).unwrap_err();
        let message = err.to_string();
        assert!(
            message.starts_with("no nokhwa camera matches nokhwa:7; cameras that exist: "),
            "{message}"
        );
        assert!(
            message.contains("nokhwa:0 (HD Pro Webcam C920)"),
            "{message}"
        );
        assert!(
            message.contains("nokhwa:3 (Logitech BRIO, no formats)"),
            "{message}"
        );
        let err = resolve(&NokhwaSelector::Name("Basler".to_string()), &[]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "no nokhwa camera matches nokhwa:\"Basler\"; nokhwa finds no cameras on this machine"
        );
    }

    #[cfg(all(target_os = "linux", feature = "v4l2"))]
    #[test]
    fn the_v4l2_control_ids_are_those_of_the_kernel_headers() {
        use v4l::v4l_sys;
        assert_eq!(
            V4L2_CID_EXPOSURE_AUTO,
            v4l_sys::V4L2_CID_EXPOSURE_AUTO as u128
        );
        assert_eq!(
            V4L2_CID_EXPOSURE_ABSOLUTE,
            v4l_sys::V4L2_CID_EXPOSURE_ABSOLUTE as u128
        );
        assert_eq!(V4L2_CID_AUTOGAIN, v4l_sys::V4L2_CID_AUTOGAIN as u128);
        assert_eq!(
            V4L2_EXPOSURE_MANUAL,
            v4l_sys::v4l2_exposure_auto_type_V4L2_EXPOSURE_MANUAL as i64
        );
    }

    #[test]
    fn the_capture_timeout_covers_slow_frame_rates_and_long_exposures() {
        assert_eq!(capture_timeout(None, 30, 10_000), Duration::from_secs(2));
        assert_eq!(capture_timeout(None, 1, 10_000), Duration::from_secs(3));
        assert_eq!(capture_timeout(None, 0, 10_000), Duration::from_secs(2));
        assert_eq!(
            capture_timeout(None, 30, 1_500_000),
            Duration::from_millis(4_500)
        );
        let configured = Some(Duration::from_millis(700));
        assert_eq!(
            capture_timeout(configured, 1, 1_500_000),
            Duration::from_millis(700)
        );
    }

    #[tokio::test]
    async fn opening_a_camera_that_does_not_exist_lists_those_that_do() {
        let listed = tokio::task::spawn_blocking(list).await.unwrap().unwrap();
        let missing = NokhwaSelector::Index(9_999);
        let err = NokhwaCamera::open(&missing, NokhwaOptions::default())
            .await
            .err()
            .expect("no camera 9999");
        let message = HardwareError::from(err).to_string();
        assert!(
            message.starts_with("no nokhwa camera matches nokhwa:9999; "),
            "{message}"
        );
        if listed.is_empty() {
            assert!(
                message.ends_with("nokhwa finds no cameras on this machine"),
                "{message}"
            );
        } else {
            assert!(message.contains(&listed[0].label()), "{message}");
        }
    }

    fn fake_opener(shared: &Arc<Shared>, quirks: Quirks) -> Opener {
        let shared = Arc::clone(shared);
        Arc::new(move || {
            shared.opens.fetch_add(1, Ordering::SeqCst);
            Ok(Box::new(FakeDevice::v4l2(quirks.clone(), Arc::clone(&shared))) as Box<dyn Device>)
        })
    }

    fn fast_options() -> NokhwaOptions {
        NokhwaOptions {
            size: Some((16, 8)),
            capture_timeout: Some(Duration::from_millis(300)),
            reopen_timeout: Duration::from_secs(2),
            ..NokhwaOptions::default()
        }
    }

    #[tokio::test]
    async fn frames_come_converted_with_the_settings_read_back() {
        let shared = Arc::new(Shared::default());
        let camera = NokhwaCamera::open_with(
            "nokhwa:0 (fake)".to_string(),
            fake_opener(&shared, Quirks::default()),
            fast_options(),
        )
        .await
        .unwrap();
        assert_eq!(camera.resolution(), (16, 8));
        assert!(
            camera.describe().contains("YUYV 16×8 @ 60 fps"),
            "{}",
            camera.describe()
        );
        assert_eq!(camera.set_exposure_us(20_040).await.unwrap(), 20_000);
        let first = camera.capture().await.unwrap();
        let second = camera.capture().await.unwrap();
        assert_eq!(
            (first.channels, first.exposure_us, first.gain),
            (1, 20_000, 1.0)
        );
        assert_eq!(first.sample(3, 2, 0), (3 + 16 * 2) << 8);
        assert!(second.sequence > first.sequence);
    }

    #[tokio::test]
    async fn frames_are_dequeued_between_captures_so_a_capture_never_gets_a_stale_one() {
        let shared = Arc::new(Shared::default());
        let camera = NokhwaCamera::open_with(
            "nokhwa:0 (fake)".to_string(),
            fake_opener(&shared, Quirks::default()),
            fast_options(),
        )
        .await
        .unwrap();
        let first = camera.capture().await.unwrap();
        // Nobody captures meanwhile, yet the camera's thread keeps taking frames off the device.
        while shared.dequeued.load(Ordering::SeqCst) < first.sequence as usize + 10 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let dequeued_before = shared.dequeued.load(Ordering::SeqCst) as u64;
        let second = camera.capture().await.unwrap();
        // Frame k is the (k+1)-th dequeued: this one was dequeued after the request.
        assert!(
            second.sequence >= dequeued_before,
            "frame {} is older than the request (after frame {})",
            second.sequence,
            dequeued_before - 1
        );
    }

    #[tokio::test]
    async fn a_camera_refusing_manual_exposure_is_not_opened() {
        let shared = Arc::new(Shared::default());
        let quirks = Quirks {
            refuses_manual: true,
            ..Quirks::default()
        };
        let err = NokhwaCamera::open_with(
            "nokhwa:0 (fake)".to_string(),
            fake_opener(&shared, quirks),
            fast_options(),
        )
        .await
        .err()
        .expect("refused");
        assert!(
            matches!(err, NokhwaCameraError::ControlStaysAutomatic { .. }),
            "{err:?}"
        );
        let hardware = HardwareError::from(err);
        assert!(hardware.to_string().contains("auto_exposure"), "{hardware}");
    }

    #[tokio::test]
    async fn a_hung_camera_times_out_and_is_reopened_with_its_settings() {
        let shared = Arc::new(Shared::default());
        let camera = NokhwaCamera::open_with(
            "nokhwa:0 (fake)".to_string(),
            fake_opener(&shared, Quirks::default()),
            fast_options(),
        )
        .await
        .unwrap();
        camera.set_exposure_us(5_000).await.unwrap();
        let before = camera.capture().await.unwrap();
        shared.hang.store(true, Ordering::SeqCst);
        let err = camera.capture().await.unwrap_err();
        assert!(
            matches!(&err, HardwareError::CameraTimeout { device, waited }
                if device == "nokhwa:0 (fake)" && *waited == Duration::from_millis(300)),
            "{err:?}"
        );
        assert_eq!(shared.opens.load(Ordering::SeqCst), 1);
        shared.hang.store(false, Ordering::SeqCst);
        let after = camera.capture().await.unwrap();
        assert_eq!(shared.opens.load(Ordering::SeqCst), 2);
        assert!(
            after.sequence > before.sequence,
            "{} vs {}",
            after.sequence,
            before.sequence
        );
        assert_eq!(after.exposure_us, 5_000);
        // The re-opened camera was put back in manual mode with the exposure last set.
        let exposures = set_values(&shared, EXPOSURE_ABSOLUTE);
        assert_eq!(exposures.last(), Some(&ControlValueSetter::Integer(50)));
        assert_eq!(set_values(&shared, AUTO_EXPOSURE).len(), 2);
        camera.reopen().await.unwrap();
        assert_eq!(shared.opens.load(Ordering::SeqCst), 3);
        assert_eq!(camera.capture().await.unwrap().exposure_us, 5_000);
    }
}
