//! A V4L2 camera behind [`Camera`]: UVC webcams and Linux sensor drivers that stream
//! single-planar mono or raw Bayer formats, delivering linear 16-bit frames (mono, or RGB from
//! Bayer) with fully manual, verified settings.
//!
//! What it does:
//! - Opens a device by path (`/dev/video0`, or better a stable `/dev/v4l/by-id/…` link), by node
//!   name (`video0`) or by a substring of its card name; a selector that matches nothing names
//!   the devices that exist.
//! - Picks the deepest format it can convert ([`V4l2Format::PREFERENCE`]: `Y16 `, 16-bit Bayer,
//!   `Y12 `, `Y12P`, 12-bit Bayer, `Y10 `, `Y10P`, 10-bit Bayer, then 8-bit `GREY` and Bayer,
//!   then the luma of `YUYV`) and converts every frame to linear 16-bit samples at the depth
//!   the format says (right-justified 10- and 12-bit data reach full scale, so clipping shows);
//!   raw Bayer is demosaiced to RGB ([`V4l2Format::convert`]).
//! - Puts the camera in manual mode: auto-exposure, auto-gain, auto white balance and autofocus
//!   off; exposure (`exposure_time_absolute`, 100 µs units), gain, white balance temperature and
//!   focus set to known values — and reads each back (the focus read back is part of the
//!   camera's [`Camera::identity`], so a scan records it and refuses to resume at another), refusing the camera
//!   ([`V4l2Error::ControlMismatch`]) if it reports anything else (beyond the control's step).
//! - Streams memory-mapped buffers on a dedicated thread that keeps dequeuing, so buffers never
//!   pile up stale in the driver; [`Camera::capture`] returns the first frame dequeued after it
//!   was called. Frames already in the camera's pipeline when the lighting changed are the
//!   sequencer's to reject: where the driver stamps buffers with `CLOCK_MONOTONIC`, each frame's
//!   earliest possible exposure start ([`Camera::exposure_start`]: the stamp at start of
//!   exposure, or the end-of-frame stamp less the exposure and a frame interval) tells it which
//!   began before the LED switched; other drivers fall back to `discard_frames`.
//! - A capture that gets no frame in time fails with [`HardwareError::CameraTimeout`]; the
//!   stream is then torn down and the device re-opened (format and controls re-applied) before
//!   the next capture or setting, so a hung camera recovers between retries.
//!
//! Limits:
//! - 8-bit formats (`GREY`, `YUYV`) of UVC webcams are usually gamma-encoded: their values are
//!   not proportional to light, which photometric stereo needs. They are used only when nothing
//!   deeper is offered, with a warning; such a camera needs a radiometric calibration first.
//! - RGB and compressed formats (`MJPG`) are not converted (a UVC colour webcam gives the luma
//!   of `YUYV`), and multi-planar-only drivers (many ISPs) are not supported.
//! - Exposure goes through `exposure_time_absolute` (100 µs steps), or, for sensor drivers that
//!   have only `V4L2_CID_EXPOSURE` in lines, through that, given the line time
//!   ([`V4l2Options::line_time`]; the driver does not tell it on the video node).
//! - Gain units are device-specific: without a [`GainMap`] only unity gain (taken as the gain
//!   control's minimum) is known, and other gains are refused.
//! - `uvcvideo` answers most read-backs from its cache of the last value written, so the
//!   read-back catches values the driver clamps or refuses, not firmware that acknowledges a
//!   value and ignores it.
//! - A frame's `exposure_us` and `gain` are the settings read back when it was delivered; frames
//!   exposed before a change still carry the new values (discard them as after a change of
//!   lighting). Its `timestamp` is the driver's buffer timestamp (usually `CLOCK_MONOTONIC`);
//!   `sequence` is the driver's, continued across re-opens.
//! - If the driver fails to stop a stream, its buffers and file descriptor are leaked rather
//!   than unmapped under the driver (the `v4l` crate would panic).

mod controls;
mod error;

pub use error::V4l2Error;

pub use crate::camera::GainMap;
pub use crate::pixel::{
    ConvertError, PixelFormat, V4l2Format, choose_format, fourcc_to_string, to_linear16,
};

use crate::camera::{Camera, CameraIdentity, Frame};
use crate::error::HardwareError;
use async_trait::async_trait;
use controls::{ControlPlan, Controls, DeviceControls};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex as StdMutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::{Mutex, mpsc};
use v4l::buffer::{Flags as BufferFlags, Type as BufferType};
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::video::capture::Parameters;
use v4l::{Device, Format, FourCC, Fraction};

/// Shortest capture time-out when none is configured.
const MIN_CAPTURE_TIMEOUT: Duration = Duration::from_secs(2);
/// How long the streaming thread waits for a buffer before looking at its stop flag.
const POLL_SLICE_MS: i32 = 100;
/// `POLLIN` of poll(2).
const POLLIN: i16 = 0x001;
/// `ENODEV`: the device went away (unplugged).
const ENODEV: i32 = 19;
/// Pause between attempts to re-open a device.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);

/// Settings of a V4L2 camera.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Options {
    /// Frame size; `None` takes the largest the chosen format offers.
    pub size: Option<(u32, u32)>,
    /// Force a pixel format (four-character code, e.g. `"Y10P"`); `None` takes the most
    /// preferred one offered.
    pub fourcc: Option<String>,
    /// Frame rate to ask for; `None` keeps the driver's.
    pub frame_rate: Option<u32>,
    /// Exposure applied at open, microseconds.
    pub exposure_us: u32,
    /// Gain applied at open (1 = unity).
    pub gain: f32,
    /// Duration of one sensor line (line length in pixels ÷ pixel rate), for a sensor driver
    /// that has exposure only in lines (`V4L2_CID_EXPOSURE`); `None`: only
    /// `exposure_time_absolute` is driven.
    pub line_time: Option<Duration>,
    /// How gain maps to the raw control; `None`: only unity gain (the control's minimum).
    pub gain_map: Option<GainMap>,
    /// White balance temperature, kelvin; `None` takes the control's default (auto white
    /// balance is switched off either way).
    pub white_balance_kelvin: Option<i64>,
    /// Focus (raw `focus_absolute`); `None` takes the control's default (autofocus is switched
    /// off either way). The camera calibration holds for one focus only.
    pub focus: Option<i64>,
    /// Buffers of the mmap stream.
    pub buffers: u32,
    /// How long a capture waits for a frame; `None`: 2 s, or three frame intervals or three
    /// exposures if longer.
    pub capture_timeout: Option<Duration>,
    /// How long to keep trying to re-open the device after a time-out (a USB camera that hung
    /// may be re-enumerated meanwhile).
    pub reopen_timeout: Duration,
}

impl Default for V4l2Options {
    fn default() -> Self {
        Self {
            size: None,
            fourcc: None,
            frame_rate: None,
            exposure_us: 10_000,
            gain: 1.0,
            line_time: None,
            gain_map: None,
            white_balance_kelvin: None,
            focus: None,
            buffers: 4,
            capture_timeout: None,
            reopen_timeout: Duration::from_secs(5),
        }
    }
}

/// A V4L2 device node, as [`list_devices`] finds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Device node.
    pub path: PathBuf,
    /// Card name (from `VIDIOC_QUERYCAP`, else from sysfs; empty if neither answered).
    pub name: String,
    /// Driver (`uvcvideo`, …), if the node could be opened.
    pub driver: Option<String>,
    /// Bus (`usb-0000:00:14.0-1`, …), if the node could be opened.
    pub bus: Option<String>,
    /// Whether it streams single-planar video capture; `None` if it could not be opened.
    pub capture: Option<bool>,
}

impl DeviceInfo {
    fn label(&self) -> String {
        let kind = match self.capture {
            Some(true) => "",
            Some(false) => ", not a capture device",
            None => ", cannot be opened",
        };
        format!("{} ({}{kind})", self.path.display(), self.name)
    }
}

/// The V4L2 device nodes of this machine, in node order.
pub fn list_devices() -> Vec<DeviceInfo> {
    let mut devices: Vec<DeviceInfo> = v4l::context::enum_devices()
        .iter()
        .map(|node| describe_node(node.path()))
        .collect();
    devices.sort_by_key(|d| (node_number(&d.path), d.path.clone()));
    devices
}

fn describe_node(path: &Path) -> DeviceInfo {
    let sysfs_name = path
        .file_name()
        .and_then(|name| {
            std::fs::read_to_string(Path::new("/sys/class/video4linux").join(name).join("name"))
                .ok()
        })
        .map(|name| name.trim().to_string());
    match Device::with_path(path).and_then(|dev| dev.query_caps()) {
        Ok(caps) => DeviceInfo {
            path: path.to_path_buf(),
            name: caps.card.clone(),
            driver: Some(caps.driver.clone()),
            bus: Some(caps.bus.clone()),
            capture: Some(is_capture(&caps)),
        },
        Err(_) => DeviceInfo {
            path: path.to_path_buf(),
            name: sysfs_name.unwrap_or_default(),
            driver: None,
            bus: None,
            capture: None,
        },
    }
}

fn is_capture(caps: &v4l::Capabilities) -> bool {
    use v4l::capability::Flags;
    caps.capabilities
        .contains(Flags::VIDEO_CAPTURE | Flags::STREAMING)
}

/// The number of `/dev/videoN`, for sorting.
fn node_number(path: &Path) -> u64 {
    path.file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_prefix("video"))
        .and_then(|n| n.parse().ok())
        .unwrap_or(u64::MAX)
}

/// Resolves a selector against the devices that exist: a path (anything with a `/`) must
/// exist; a node name (`video0`) matches exactly; anything else is a case-insensitive substring
/// of the card name of exactly one capture device (or one that could not be opened to ask).
fn resolve_selector(
    selector: &str,
    devices: &[DeviceInfo],
    exists: impl Fn(&Path) -> bool,
) -> Result<PathBuf, V4l2Error> {
    let not_found = || V4l2Error::NotFound {
        device: selector.to_string(),
        available: devices.iter().map(DeviceInfo::label).collect(),
    };
    if selector.contains('/') {
        let path = PathBuf::from(selector);
        return if exists(&path) {
            Ok(path)
        } else {
            Err(not_found())
        };
    }
    if let Some(device) = devices
        .iter()
        .find(|d| d.path.file_name().and_then(|n| n.to_str()) == Some(selector))
    {
        return Ok(device.path.clone());
    }
    let wanted = selector.to_lowercase();
    let matches: Vec<&DeviceInfo> = devices
        .iter()
        .filter(|d| d.capture != Some(false) && d.name.to_lowercase().contains(&wanted))
        .collect();
    match matches.as_slice() {
        [] => Err(not_found()),
        [one] => Ok(one.path.clone()),
        several => Err(V4l2Error::Ambiguous {
            device: selector.to_string(),
            matches: several.iter().map(|d| d.label()).collect(),
        }),
    }
}

/// The frame sizes of one format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameSizeInfo {
    /// One size, with its frame intervals.
    Discrete {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Frame intervals at this size.
        intervals: Vec<FrameIntervalInfo>,
    },
    /// A range of sizes.
    Stepwise {
        /// Smallest width.
        min_width: u32,
        /// Largest width.
        max_width: u32,
        /// Width step.
        step_width: u32,
        /// Smallest height.
        min_height: u32,
        /// Largest height.
        max_height: u32,
        /// Height step.
        step_height: u32,
    },
}

/// Frame intervals of one format and size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameIntervalInfo {
    /// One interval.
    Discrete(Duration),
    /// A range of intervals.
    Stepwise {
        /// Shortest.
        min: Duration,
        /// Longest.
        max: Duration,
        /// Step.
        step: Duration,
    },
}

/// A format a device offers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatInfo {
    /// Four-character code.
    pub fourcc: String,
    /// The driver's description.
    pub description: String,
    /// The conversion this backend has for it, if any.
    pub pixel_format: Option<V4l2Format>,
    /// Frame sizes (empty if the driver does not enumerate them).
    pub sizes: Vec<FrameSizeInfo>,
}

/// The formats, sizes and frame intervals the device at `path` offers (for a `rig doctor`
/// report). Opens the node without changing its settings.
pub fn list_formats(path: &Path) -> Result<Vec<FormatInfo>, V4l2Error> {
    let device = path.display().to_string();
    let dev = open_node(path)?;
    let formats = dev
        .enum_formats()
        .map_err(io_error(&device, "VIDIOC_ENUM_FMT"))?;
    Ok(formats
        .into_iter()
        .map(|desc| {
            let sizes = dev
                .enum_framesizes(desc.fourcc)
                .unwrap_or_default()
                .into_iter()
                .map(|size| match size.size {
                    FrameSizeEnum::Discrete(d) => FrameSizeInfo::Discrete {
                        width: d.width,
                        height: d.height,
                        intervals: intervals(&dev, desc.fourcc, d.width, d.height),
                    },
                    FrameSizeEnum::Stepwise(s) => FrameSizeInfo::Stepwise {
                        min_width: s.min_width,
                        max_width: s.max_width,
                        step_width: s.step_width,
                        min_height: s.min_height,
                        max_height: s.max_height,
                        step_height: s.step_height,
                    },
                })
                .collect();
            FormatInfo {
                fourcc: fourcc_to_string(desc.fourcc.repr),
                description: desc.description,
                pixel_format: V4l2Format::from_fourcc(desc.fourcc.repr),
                sizes,
            }
        })
        .collect())
}

/// The range of one camera control, as `rig doctor` reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControlRange {
    /// The control's name as `v4l2-ctl -l` shows it.
    pub name: &'static str,
    /// Smallest value.
    pub min: i64,
    /// Largest value.
    pub max: i64,
    /// Step.
    pub step: u64,
    /// The driver's default.
    pub default: i64,
}

/// The exposure and gain controls this backend drives that the device at `path` has (auto
/// exposure, exposure time, auto gain, gain or analogue gain), with their ranges; a control
/// the device lacks is absent. Opens the node without changing any setting.
pub fn exposure_and_gain_controls(path: &Path) -> Result<Vec<ControlRange>, V4l2Error> {
    let device = path.display().to_string();
    let controls = DeviceControls::new(Arc::new(open_node(path)?), &device)?;
    Ok([
        controls::EXPOSURE_AUTO,
        controls::EXPOSURE_ABSOLUTE,
        controls::EXPOSURE_LINES,
        controls::AUTOGAIN,
        controls::GAIN,
        controls::ANALOGUE_GAIN,
    ]
    .into_iter()
    .filter_map(|ctrl| {
        controls.query(ctrl.id).map(|info| ControlRange {
            name: ctrl.name,
            min: info.min,
            max: info.max,
            step: info.step,
            default: info.default,
        })
    })
    .collect())
}

fn intervals(dev: &Device, fourcc: FourCC, width: u32, height: u32) -> Vec<FrameIntervalInfo> {
    use v4l::frameinterval::FrameIntervalEnum;
    let zero = Duration::ZERO;
    dev.enum_frameintervals(fourcc, width, height)
        .unwrap_or_default()
        .into_iter()
        .map(|i| match i.interval {
            FrameIntervalEnum::Discrete(f) => {
                FrameIntervalInfo::Discrete(fraction_to_duration(f).unwrap_or(zero))
            }
            FrameIntervalEnum::Stepwise(s) => FrameIntervalInfo::Stepwise {
                min: fraction_to_duration(s.min).unwrap_or(zero),
                max: fraction_to_duration(s.max).unwrap_or(zero),
                step: fraction_to_duration(s.step).unwrap_or(zero),
            },
        })
        .collect()
}

fn fraction_to_duration(f: Fraction) -> Option<Duration> {
    (f.denominator > 0).then(|| {
        Duration::from_nanos(
            (f.numerator as u128 * 1_000_000_000 / f.denominator as u128).min(u64::MAX as u128)
                as u64,
        )
    })
}

/// The stream format a camera negotiated.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamFormat {
    /// The format and its conversion.
    pub pixel_format: V4l2Format,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Bytes per line as the driver set them.
    pub stride: u32,
    /// Frame interval, if the driver reports one.
    pub frame_interval: Option<Duration>,
}

impl StreamFormat {
    fn describe(&self) -> String {
        format!("{} {}×{}", self.pixel_format, self.width, self.height)
    }
}

/// The capture time-out: the configured one, else the longest of 2 s, three frame intervals
/// and three exposures.
fn capture_timeout(
    configured: Option<Duration>,
    frame_interval: Option<Duration>,
    exposure_us: u32,
) -> Duration {
    configured.unwrap_or_else(|| {
        let exposure = Duration::from_micros(exposure_us as u64);
        MIN_CAPTURE_TIMEOUT
            .max(frame_interval.unwrap_or_default() * 3)
            .max(exposure * 3)
    })
}

/// A decoded frame from the streaming thread.
struct Decoded {
    channels: u8,
    data: Vec<u16>,
    sequence: u32,
    timestamp: Duration,
    /// The buffer timestamp on the host clock, where the driver stamps with `CLOCK_MONOTONIC`
    /// (the clock of [`Instant`]), and whether it marks the start of exposure (`SOE`) rather than
    /// the end of the frame.
    stamped: Option<(Instant, bool)>,
}

/// Frames whose exposure starts are remembered for [`Camera::exposure_start`].
const REMEMBERED_STARTS: usize = 16;

/// A `CLOCK_MONOTONIC` time as an [`Instant`] (std's `Instant` is that clock on Linux, but has
/// no constructor from it): now, less how long ago `at` was.
fn monotonic_instant(at: Duration) -> Option<Instant> {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    let instant_now = Instant::now();
    // SAFETY: a valid out-pointer to a timespec.
    if unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) } != 0 {
        return None;
    }
    let now = Duration::new(now.tv_sec as u64, now.tv_nsec as u32);
    instant_now.checked_sub(now.checked_sub(at)?)
}

/// The earliest the exposure of a frame stamped `stamped` can have begun: the stamp itself at
/// start of exposure; at end of frame, the stamp less the exposure and one frame interval (the
/// longest readout), so a frame is never dated later than it began.
fn earliest_start(
    stamped: Option<(Instant, bool)>,
    exposure_us: u32,
    frame_interval: Option<Duration>,
) -> Option<Instant> {
    let (at, start_of_exposure) = stamped?;
    if start_of_exposure {
        return Some(at);
    }
    at.checked_sub(
        Duration::from_micros(exposure_us as u64)
            + frame_interval.unwrap_or(Duration::from_millis(100)),
    )
}

/// An open device with its streaming thread.
struct Session {
    controls: Arc<StdMutex<DeviceControls>>,
    frames: mpsc::Receiver<Decoded>,
    /// Set by a capture waiting for a frame; the thread decodes only then.
    wanted: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    failure: Arc<StdMutex<Option<String>>>,
    thread: Option<JoinHandle<()>>,
}

impl Session {
    /// Stops the thread; returns it, to be joined before the device is opened again.
    fn retire(mut self) -> Option<JoinHandle<()>> {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.take()
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        // The thread sees this within one poll slice, stops the stream and closes the device.
        self.stop.store(true, Ordering::SeqCst);
    }
}

struct State {
    session: Option<Session>,
    /// The thread of a torn-down session, still to be joined.
    retired: Option<JoinHandle<()>>,
    /// Raw settings, re-applied when the device is re-opened.
    /// The control the exposure goes through (as the last open found it).
    exposure_control: controls::ExposureControl,
    exposure_raw: i64,
    gain: f32,
    /// Read-back values, for frames.
    exposure_us: u32,
    gain_read: f32,
    /// Added to the driver's sequence numbers, which restart at every stream start.
    sequence_offset: u64,
    last_sequence: Option<u64>,
}

/// A V4L2 camera. See the [module documentation](self) for what it does and its limits.
pub struct V4l2Camera {
    device: String,
    path: PathBuf,
    card: String,
    identity: CameraIdentity,
    options: V4l2Options,
    format: StreamFormat,
    state: Mutex<State>,
    /// Exposure starts of recent frames, by sequence (see [`earliest_start`]).
    starts: StdMutex<std::collections::VecDeque<(u64, Instant)>>,
}

/// What opening a device produced.
struct Opened {
    card: String,
    driver: String,
    bus: String,
    controls: DeviceControls,
    applied: controls::Applied,
    format: StreamFormat,
    stream: MmapStream<'static>,
}

impl V4l2Camera {
    /// Opens the camera `selector` names (see the module documentation), negotiates the format,
    /// applies and verifies the manual settings of `options`, and starts streaming.
    pub async fn open(selector: &str, options: V4l2Options) -> Result<Self, V4l2Error> {
        let owned = selector.to_string();
        let path = blocking(selector, move || {
            resolve_selector(&owned, &list_devices(), Path::exists)
        })
        .await?;
        let device = path.display().to_string();
        let mut state = State {
            session: None,
            retired: None,
            exposure_control: controls::ExposureControl::Absolute,
            exposure_raw: controls::exposure_to_raw(options.exposure_us),
            gain: options.gain,
            exposure_us: options.exposure_us,
            gain_read: options.gain,
            sequence_offset: 0,
            last_sequence: None,
        };
        let opened = {
            let (path, options, plan) = (path.clone(), options.clone(), plan(&options, &state));
            blocking(&device, move || open_blocking(&path, &options, &plan, None)).await?
        };
        let (card, format) = (opened.card.clone(), opened.format.clone());
        // The focus is part of the camera as calibrated: recorded with the scan, and a resume
        // at another focus is refused.
        let identity = CameraIdentity {
            backend: "v4l2".into(),
            vendor: opened.driver.clone(),
            model: card.clone(),
            serial: opened.bus.clone(),
            focus: opened.applied.focus,
        };
        install(&device, &options, &mut state, opened)?;
        tracing::info!(
            device = %device,
            card = %card,
            format = %format.describe(),
            exposure_us = state.exposure_us,
            gain = state.gain_read,
            "V4L2 camera streaming"
        );
        Ok(Self {
            device,
            path,
            card,
            identity,
            options,
            format,
            state: Mutex::new(state),
            starts: StdMutex::new(std::collections::VecDeque::new()),
        })
    }

    /// The negotiated stream format.
    pub fn format(&self) -> &StreamFormat {
        &self.format
    }

    /// The device path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The formats, sizes and frame intervals the device offers.
    pub async fn list_formats(&self) -> Result<Vec<FormatInfo>, V4l2Error> {
        let path = self.path.clone();
        blocking(&self.device, move || list_formats(&path)).await
    }

    /// Re-opens the device if its session was torn down (after a time-out or a stream failure),
    /// with the format and the current settings.
    async fn ensure_open(&self, state: &mut State) -> Result<(), V4l2Error> {
        if state.session.is_some() {
            return Ok(());
        }
        if let Some(thread) = state.retired.take() {
            // The old stream must be off the device before it is configured again.
            let wait = retire_wait(&self.options, &self.format, state.exposure_us);
            let joined =
                tokio::time::timeout(wait, tokio::task::spawn_blocking(move || thread.join()));
            if joined.await.is_err() {
                tracing::warn!(
                    device = %self.device,
                    ?wait,
                    "streaming thread did not stop; re-opening anyway"
                );
            }
        }
        tracing::info!(device = %self.device, "re-opening the V4L2 device");
        // A camera that hung is often reset and re-enumerated by USB: its node goes away for a
        // moment, so opening is retried for a while.
        let deadline = Instant::now() + self.options.reopen_timeout;
        let opened = loop {
            let (path, options) = (self.path.clone(), self.options.clone());
            let (plan, expected) = (plan(&self.options, state), self.format.clone());
            let attempt = blocking(&self.device, move || {
                open_blocking(&path, &options, &plan, Some(&expected))
            })
            .await;
            match attempt {
                Ok(opened) => break opened,
                Err(
                    error @ (V4l2Error::NotFound { .. }
                    | V4l2Error::Open { .. }
                    | V4l2Error::Io { .. }),
                ) if Instant::now() < deadline => {
                    tracing::debug!(device = %self.device, %error, "re-opening failed; retrying");
                    tokio::time::sleep(REOPEN_INTERVAL).await;
                }
                Err(error) => return Err(error),
            }
        };
        install(&self.device, &self.options, state, opened)
    }

    /// Runs `work` on the session's controls, off the runtime.
    async fn with_controls<T: Send + 'static>(
        &self,
        state: &State,
        work: impl FnOnce(&mut dyn Controls, &str) -> Result<T, V4l2Error> + Send + 'static,
    ) -> Result<T, V4l2Error> {
        let session = state.session.as_ref().expect("session is open");
        let controls = Arc::clone(&session.controls);
        let device = self.device.clone();
        blocking(&self.device, move || work(&mut *lock(&controls), &device)).await
    }

    /// Tears the session down; the device is re-opened before its next use.
    fn retire(&self, state: &mut State) {
        if let Some(session) = state.session.take() {
            state.retired = session.retire();
        }
    }
}

/// The control plan for opening a device with the current settings.
fn plan(options: &V4l2Options, state: &State) -> ControlPlan {
    ControlPlan {
        exposure_us: state.exposure_us,
        line_time: options.line_time,
        gain: state.gain,
        gain_map: options.gain_map,
        white_balance_kelvin: options.white_balance_kelvin,
        focus: options.focus,
    }
}

/// How long the first frame after stream start may take (cameras take a while to start).
fn first_frame_timeout(capture_timeout: Duration) -> Duration {
    capture_timeout * 2
}

/// How long to wait for a retired streaming thread to finish.
fn retire_wait(options: &V4l2Options, format: &StreamFormat, exposure_us: u32) -> Duration {
    let timeout = capture_timeout(options.capture_timeout, format.frame_interval, exposure_us);
    first_frame_timeout(timeout) + Duration::from_secs(1)
}

/// Blocking: opens the device, negotiates the format (`expected` on a re-open), applies and
/// verifies the controls, and allocates the stream's buffers.
fn open_blocking(
    path: &Path,
    options: &V4l2Options,
    plan: &ControlPlan,
    expected: Option<&StreamFormat>,
) -> Result<Opened, V4l2Error> {
    let device = path.display().to_string();
    let dev = open_node(path)?;
    let caps = dev
        .query_caps()
        .map_err(io_error(&device, "VIDIOC_QUERYCAP"))?;
    if !is_capture(&caps) {
        return Err(V4l2Error::NotCapture {
            device,
            card: caps.card,
        });
    }
    let format = negotiate(&dev, &device, options, expected)?;
    let dev = Arc::new(dev);
    let mut device_controls = DeviceControls::new(Arc::clone(&dev), &device)?;
    let applied = controls::apply_manual(&mut device_controls, &device, plan)?;
    let stream = MmapStream::with_buffers(&dev, BufferType::VideoCapture, options.buffers.max(2))
        .map_err(io_error(&device, "allocating mmap buffers"))?;
    Ok(Opened {
        card: caps.card,
        driver: caps.driver,
        bus: caps.bus,
        controls: device_controls,
        applied,
        format,
        stream,
    })
}

/// The formats this backend converts, most preferred first, for messages.
pub(super) fn supported_formats() -> String {
    V4l2Format::PREFERENCE
        .iter()
        .map(|f| f.to_string().trim_end().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// A four-character code as typed (`"Y16"` is `"Y16 "`).
fn parse_fourcc(text: &str) -> Option<[u8; 4]> {
    let bytes = text.as_bytes();
    if bytes.is_empty() || bytes.len() > 4 || !text.is_ascii() {
        return None;
    }
    let mut code = *b"    ";
    code[..bytes.len()].copy_from_slice(bytes);
    Some(code)
}

/// The format to use among those offered: the one forced, else the most preferred.
fn pick_format(
    device: &str,
    forced: Option<&str>,
    offered: &[[u8; 4]],
) -> Result<V4l2Format, V4l2Error> {
    let offered_text = || offered.iter().map(|f| fourcc_to_string(*f)).collect();
    match forced {
        Some(text) => parse_fourcc(text)
            .filter(|code| offered.contains(code))
            .and_then(V4l2Format::from_fourcc)
            .ok_or_else(|| V4l2Error::FormatUnavailable {
                device: device.to_string(),
                fourcc: text.to_string(),
                offered: offered_text(),
            }),
        None => choose_format(offered).ok_or_else(|| V4l2Error::NoUsableFormat {
            device: device.to_string(),
            offered: offered_text(),
        }),
    }
}

fn negotiate(
    dev: &Device,
    device: &str,
    options: &V4l2Options,
    expected: Option<&StreamFormat>,
) -> Result<StreamFormat, V4l2Error> {
    let offered: Vec<[u8; 4]> = dev
        .enum_formats()
        .map_err(io_error(device, "VIDIOC_ENUM_FMT"))?
        .iter()
        .map(|d| d.fourcc.repr)
        .collect();
    let pixel_format = match expected {
        Some(expected) => expected.pixel_format,
        None => pick_format(device, options.fourcc.as_deref(), &offered)?,
    };
    if expected.is_none() && pixel_format.may_be_gamma_encoded() {
        tracing::warn!(
            device,
            format = %pixel_format,
            "only an 8-bit format is available; UVC webcams usually gamma-encode these, and \
             photometric stereo needs linear values (calibrate the camera's response first)"
        );
    }
    let fourcc = FourCC::new(&pixel_format.fourcc);
    let (width, height) = match (expected, options.size) {
        (Some(expected), _) => (expected.width, expected.height),
        (None, Some(size)) => size,
        (None, None) => match largest_size(dev, fourcc) {
            Some(size) => size,
            None => {
                let current = dev.format().map_err(io_error(device, "VIDIOC_G_FMT"))?;
                (current.width, current.height)
            }
        },
    };
    let set = dev
        .set_format(&Format::new(width, height, fourcc))
        .map_err(io_error(device, "VIDIOC_S_FMT"))?;
    if set.fourcc != fourcc || (set.width, set.height) != (width, height) {
        return Err(V4l2Error::FormatRejected {
            device: device.to_string(),
            asked: format!("{pixel_format} {width}×{height}"),
            got: format!(
                "{} {}×{}",
                fourcc_to_string(set.fourcc.repr),
                set.width,
                set.height
            ),
        });
    }
    if let Some(fps) = options.frame_rate.filter(|&fps| fps > 0) {
        dev.set_params(&Parameters::with_fps(fps))
            .map_err(io_error(device, "VIDIOC_S_PARM"))?;
    }
    let frame_interval = dev
        .params()
        .ok()
        .and_then(|p| fraction_to_duration(p.interval))
        .filter(|d| !d.is_zero());
    Ok(StreamFormat {
        pixel_format,
        width,
        height,
        stride: set.stride,
        frame_interval,
    })
}

fn largest_size(dev: &Device, fourcc: FourCC) -> Option<(u32, u32)> {
    dev.enum_framesizes(fourcc)
        .ok()?
        .into_iter()
        .map(|s| match s.size {
            FrameSizeEnum::Discrete(d) => (d.width, d.height),
            FrameSizeEnum::Stepwise(s) => (s.max_width, s.max_height),
        })
        .max_by_key(|&(w, h)| w as u64 * h as u64)
}

/// Takes an opened device into service: records its read-back settings and starts its
/// streaming thread.
fn install(
    device: &str,
    options: &V4l2Options,
    state: &mut State,
    opened: Opened,
) -> Result<(), V4l2Error> {
    let Opened {
        card: _,
        driver: _,
        bus: _,
        controls: device_controls,
        applied,
        format,
        mut stream,
    } = opened;
    state.exposure_control = applied.exposure;
    state.exposure_raw = applied.exposure_raw;
    state.exposure_us = applied.exposure.to_us(applied.exposure_raw);
    state.gain_read = applied.gain;
    state.sequence_offset = state.last_sequence.map_or(0, |s| s + 1);
    let timeout = capture_timeout(
        options.capture_timeout,
        format.frame_interval,
        state.exposure_us,
    );
    stream.set_timeout(first_frame_timeout(timeout).min(Duration::from_millis(i32::MAX as u64)));
    let (frames_tx, frames) = mpsc::channel(2);
    let wanted = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let failure = Arc::new(StdMutex::new(None));
    let context = StreamContext {
        device: device.to_string(),
        format,
        frames: frames_tx,
        wanted: Arc::clone(&wanted),
        stop: Arc::clone(&stop),
        failure: Arc::clone(&failure),
    };
    let thread = std::thread::Builder::new()
        .name("v4l2-capture".to_string())
        .spawn(move || stream_thread(stream, context))
        .map_err(io_error(device, "starting the streaming thread"))?;
    state.session = Some(Session {
        controls: Arc::new(StdMutex::new(device_controls)),
        frames,
        wanted,
        stop,
        failure,
        thread: Some(thread),
    });
    Ok(())
}

/// What the streaming thread shares with the camera.
struct StreamContext {
    device: String,
    format: StreamFormat,
    frames: mpsc::Sender<Decoded>,
    wanted: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    failure: Arc<StdMutex<Option<String>>>,
}

fn stream_thread(mut stream: MmapStream<'static>, context: StreamContext) {
    if let Err(message) = stream_frames(&mut stream, &context) {
        tracing::warn!(device = %context.device, %message, "V4L2 streaming stopped");
        *lock(&context.failure) = Some(message);
    }
    shut_down(stream, &context.device);
    // Dropping the context closes the frame channel: a waiting capture sees the failure.
}

/// Dequeues buffers until stopped or failed, decoding those a capture waits for.
fn stream_frames(stream: &mut MmapStream<'static>, context: &StreamContext) -> Result<(), String> {
    let handle = stream.handle();
    let mut started = false;
    loop {
        if context.stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        if started {
            // Wait in slices, so a stop request is seen; `next` then dequeues at once.
            match handle.poll(POLLIN, POLL_SLICE_MS) {
                Ok(0) => continue,
                Ok(_) => {}
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(format!("waiting for a buffer: {e}")),
            }
        }
        // The first call queues every buffer and starts the stream.
        let (buffer, meta) = stream.next().map_err(|e| match e.kind() {
            io::ErrorKind::TimedOut => "the stream delivered no first frame".to_string(),
            _ => format!("dequeuing a buffer: {e}"),
        })?;
        started = true;
        if meta.flags.contains(BufferFlags::ERROR) {
            tracing::debug!(
                device = %context.device,
                sequence = meta.sequence,
                "skipping a corrupt buffer"
            );
            continue;
        }
        if !context.wanted.load(Ordering::SeqCst) {
            continue;
        }
        let used = match meta.bytesused as usize {
            0 => buffer.len(),
            n => n.min(buffer.len()),
        };
        let format = &context.format;
        match format.pixel_format.convert(
            format.width,
            format.height,
            format.stride as usize,
            &buffer[..used],
        ) {
            Ok((channels, data)) => {
                context.wanted.store(false, Ordering::SeqCst);
                let timestamp: Duration = meta.timestamp.into();
                let monotonic =
                    meta.flags & BufferFlags::TIMESTAMP_MASK == BufferFlags::TIMESTAMP_MONOTONIC;
                let start_of_exposure =
                    meta.flags & BufferFlags::TSTAMP_SRC_MASK == BufferFlags::TSTAMP_SRC_SOE;
                let decoded = Decoded {
                    channels,
                    data,
                    sequence: meta.sequence,
                    timestamp,
                    stamped: monotonic
                        .then(|| monotonic_instant(timestamp))
                        .flatten()
                        .map(|at| (at, start_of_exposure)),
                };
                if let Err(mpsc::error::TrySendError::Closed(_)) = context.frames.try_send(decoded)
                {
                    return Ok(());
                }
            }
            Err(error) => tracing::warn!(
                device = %context.device,
                sequence = meta.sequence,
                %error,
                "dropping a malformed frame"
            ),
        }
    }
}

/// Stops the stream and frees its buffers. If the driver refuses to stop, the buffers (and the
/// file descriptor) are leaked: unmapping them under a streaming driver is what the `v4l`
/// crate would panic over.
fn shut_down(mut stream: MmapStream<'static>, device: &str) {
    match stream.stop() {
        Ok(()) => drop(stream),
        // The device is gone; the crate tolerates that on drop.
        Err(e) if e.raw_os_error() == Some(ENODEV) => drop(stream),
        Err(error) => {
            tracing::error!(device, %error, "cannot stop the V4L2 stream; leaking its buffers");
            std::mem::forget(stream);
        }
    }
}

#[async_trait]
impl Camera for V4l2Camera {
    fn describe(&self) -> String {
        format!(
            "V4L2 {} ({}, {})",
            self.card,
            self.device,
            self.format.describe()
        )
    }

    fn resolution(&self) -> (u32, u32) {
        (self.format.width, self.format.height)
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        let mut state = self.state.lock().await;
        self.ensure_open(&mut state).await?;
        let exposure = state.exposure_control;
        let raw = exposure.to_raw(exposure_us);
        let read = self
            .with_controls(&state, move |c, device| {
                controls::set_verified(c, device, exposure.ctrl(), raw)
            })
            .await?;
        state.exposure_raw = read;
        state.exposure_us = exposure.to_us(read);
        Ok(state.exposure_us)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let mut state = self.state.lock().await;
        self.ensure_open(&mut state).await?;
        let map = self.options.gain_map;
        let read = self
            .with_controls(&state, move |c, device| match controls::gain_control(c) {
                Some((ctrl, info)) => {
                    let raw = controls::gain_to_raw(device, gain, map.as_ref(), &info)?;
                    let read = controls::set_verified(c, device, ctrl, raw)?;
                    Ok(controls::raw_to_gain(read, map.as_ref()))
                }
                None if gain == 1.0 => Ok(1.0),
                None => Err(V4l2Error::ControlMissing {
                    device: device.to_string(),
                    control: controls::GAIN.name,
                }),
            })
            .await?;
        state.gain = gain;
        state.gain_read = read;
        Ok(read)
    }

    fn identity(&self) -> Option<CameraIdentity> {
        Some(self.identity.clone())
    }

    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        lock(&self.starts)
            .iter()
            .find(|(sequence, _)| *sequence == frame.sequence)
            .map(|&(_, at)| at)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let mut state = self.state.lock().await;
        self.ensure_open(&mut state).await?;
        let timeout = capture_timeout(
            self.options.capture_timeout,
            self.format.frame_interval,
            state.exposure_us,
        );
        let session = state.session.as_mut().expect("session is open");
        // A frame left over from a capture that gave up is older than this call.
        while session.frames.try_recv().is_ok() {}
        session.wanted.store(true, Ordering::SeqCst);
        match tokio::time::timeout(timeout, session.frames.recv()).await {
            Ok(Some(decoded)) => {
                let sequence = state.sequence_offset + decoded.sequence as u64;
                state.last_sequence = Some(sequence);
                if let Some(start) = earliest_start(
                    decoded.stamped,
                    state.exposure_us,
                    self.format.frame_interval,
                ) {
                    let mut starts = lock(&self.starts);
                    starts.push_back((sequence, start));
                    while starts.len() > REMEMBERED_STARTS {
                        starts.pop_front();
                    }
                }
                Ok(Frame {
                    width: self.format.width,
                    height: self.format.height,
                    channels: decoded.channels,
                    data: decoded.data,
                    exposure_us: state.exposure_us,
                    gain: state.gain_read,
                    sequence,
                    timestamp: decoded.timestamp,
                })
            }
            Ok(None) => {
                let message = lock(&session.failure)
                    .take()
                    .unwrap_or_else(|| "the streaming thread ended".to_string());
                self.retire(&mut state);
                Err(V4l2Error::Stream {
                    device: self.device.clone(),
                    message,
                }
                .into())
            }
            Err(_) => {
                tracing::warn!(
                    device = %self.device,
                    ?timeout,
                    "no frame in time; the device is re-opened before its next use"
                );
                self.retire(&mut state);
                Err(HardwareError::CameraTimeout {
                    device: self.device.clone(),
                    waited: timeout,
                })
            }
        }
    }
}

fn open_node(path: &Path) -> Result<Device, V4l2Error> {
    let device = path.display().to_string();
    Device::with_path(path).map_err(|source| {
        if source.kind() == io::ErrorKind::NotFound {
            V4l2Error::NotFound {
                device,
                available: list_devices().iter().map(DeviceInfo::label).collect(),
            }
        } else {
            V4l2Error::Open { device, source }
        }
    })
}

fn io_error<'a>(device: &'a str, operation: &'static str) -> impl Fn(io::Error) -> V4l2Error + 'a {
    move |source| V4l2Error::Io {
        device: device.to_string(),
        operation,
        source,
    }
}

use crate::sync::lock_unpoisoned as lock;

/// Runs blocking device work off the async runtime.
async fn blocking<T: Send + 'static>(
    device: &str,
    work: impl FnOnce() -> Result<T, V4l2Error> + Send + 'static,
) -> Result<T, V4l2Error> {
    let device = device.to_string();
    crate::camera::run_blocking(work, |what| V4l2Error::Worker {
        device,
        message: format!("device task {what}"),
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(path: &str, name: &str, capture: Option<bool>) -> DeviceInfo {
        DeviceInfo {
            path: PathBuf::from(path),
            name: name.to_string(),
            driver: capture.map(|_| "uvcvideo".to_string()),
            bus: None,
            capture,
        }
    }

    fn rig_devices() -> Vec<DeviceInfo> {
        vec![
            node("/dev/video0", "HD Pro Webcam C920", Some(true)),
            node("/dev/video1", "HD Pro Webcam C920", Some(false)),
            node("/dev/video2", "Arducam OV9281 USB Camera", Some(true)),
            node("/dev/video3", "Arducam OV9281 USB Camera", Some(false)),
        ]
    }

    #[test]
    fn a_path_selects_itself_when_it_exists() {
        let path = resolve_selector("/dev/v4l/by-id/usb-cam", &[], |_| true).unwrap();
        assert_eq!(path, PathBuf::from("/dev/v4l/by-id/usb-cam"));
    }

    #[test]
    fn a_missing_path_with_no_devices_says_none_exist() {
        let err = resolve_selector("/dev/video0", &[], |_| false).unwrap_err();
        assert!(matches!(&err, V4l2Error::NotFound { device, available }
            if device == "/dev/video0" && available.is_empty()));
        assert_eq!(
            err.to_string(),
            "no V4L2 camera matches /dev/video0; no V4L2 devices exist on this machine"
        );
    }

    #[test]
    fn a_selector_matching_nothing_lists_the_devices_that_exist() {
        let err = resolve_selector("Basler", &rig_devices(), |_| false).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("Basler"), "{message}");
        assert!(
            message.contains("/dev/video0 (HD Pro Webcam C920)"),
            "{message}"
        );
        assert!(
            message.contains("/dev/video3 (Arducam OV9281 USB Camera, not a capture device)"),
            "{message}"
        );
    }

    #[test]
    fn a_name_substring_selects_the_capture_node() {
        let devices = rig_devices();
        let path = resolve_selector("ov9281", &devices, |_| false).unwrap();
        assert_eq!(path, PathBuf::from("/dev/video2"));
        let path = resolve_selector("C920", &devices, |_| false).unwrap();
        assert_eq!(path, PathBuf::from("/dev/video0"));
        // A node name selects that node, capture or not (opening it then says what it is).
        let path = resolve_selector("video3", &devices, |_| false).unwrap();
        assert_eq!(path, PathBuf::from("/dev/video3"));
    }

    #[test]
    fn a_name_matching_several_cameras_is_ambiguous() {
        let mut devices = rig_devices();
        devices.push(node("/dev/video4", "Arducam OV9281 USB Camera", Some(true)));
        let err = resolve_selector("arducam", &devices, |_| false).unwrap_err();
        match &err {
            V4l2Error::Ambiguous { device, matches } => {
                assert_eq!(device, "arducam");
                assert_eq!(matches.len(), 2, "{matches:?}");
            }
            other => panic!("unexpected {other:?}"),
        }
        let message = err.to_string();
        assert!(
            message.contains("/dev/video2") && message.contains("/dev/video4"),
            "{message}"
        );
    }

    #[test]
    fn a_node_that_cannot_be_opened_still_matches_by_its_sysfs_name() {
        let devices = [node("/dev/video5", "Lab Camera", None)];
        assert_eq!(
            resolve_selector("lab", &devices, |_| false).unwrap(),
            PathBuf::from("/dev/video5")
        );
    }

    #[tokio::test]
    async fn opening_a_device_that_does_not_exist_names_it() {
        let path = "/dev/video-rig-test-does-not-exist";
        let err = V4l2Camera::open(path, V4l2Options::default())
            .await
            .err()
            .expect("no such device");
        assert!(
            matches!(&err, V4l2Error::NotFound { device, .. } if device == path),
            "{err:?}"
        );
        assert!(err.to_string().contains(path), "{err}");
        let hardware: HardwareError = err.into();
        assert!(hardware.to_string().contains(path), "{hardware}");
    }

    #[tokio::test]
    async fn opening_video0_without_cameras_gives_a_clear_error() {
        if Path::new("/dev/video0").exists() {
            // A machine with a camera: this test must not touch it.
            return;
        }
        let err = V4l2Camera::open("/dev/video0", V4l2Options::default())
            .await
            .err()
            .expect("no camera here");
        let message = err.to_string();
        assert!(
            message.starts_with("no V4L2 camera matches /dev/video0"),
            "{message}"
        );
        if list_devices().is_empty() {
            assert!(
                message.ends_with("no V4L2 devices exist on this machine"),
                "{message}"
            );
        }
    }

    #[tokio::test]
    async fn a_name_with_no_devices_present_is_not_found() {
        if !list_devices().is_empty() {
            return;
        }
        let err = V4l2Camera::open("C920", V4l2Options::default())
            .await
            .err()
            .expect("no camera here");
        assert_eq!(
            err.to_string(),
            "no V4L2 camera matches C920; no V4L2 devices exist on this machine"
        );
    }

    #[test]
    fn listing_formats_of_a_missing_device_names_it() {
        let err = list_formats(Path::new("/dev/video-rig-test-missing")).unwrap_err();
        assert!(
            err.to_string().contains("/dev/video-rig-test-missing"),
            "{err}"
        );
    }

    #[test]
    fn node_numbers_sort_numerically() {
        assert_eq!(node_number(Path::new("/dev/video10")), 10);
        assert_eq!(node_number(Path::new("/dev/video2")), 2);
        assert_eq!(node_number(Path::new("/dev/video-codec")), u64::MAX);
    }

    #[test]
    fn a_forced_format_must_be_offered_and_convertible() {
        let offered = [*b"YUYV", *b"MJPG", *b"Y10 ", *b"Y16 ", *b"BA10"];
        let format = |code: &[u8; 4]| V4l2Format::from_fourcc(*code).unwrap();
        assert_eq!(
            pick_format("/dev/video0", None, &offered).unwrap(),
            format(b"Y16 ")
        );
        assert_eq!(
            pick_format("/dev/video0", Some("Y10"), &offered).unwrap(),
            format(b"Y10 ")
        );
        assert_eq!(
            pick_format("/dev/video0", Some("YUYV"), &offered).unwrap(),
            format(b"YUYV")
        );
        let bayer = pick_format("/dev/video0", Some("BA10"), &offered).unwrap();
        assert_eq!((bayer.bits(), bayer.channels()), (10, 3));
        for forced in ["MJPG", "GREY", "", "Y10PX"] {
            let err = pick_format("/dev/video0", Some(forced), &offered).unwrap_err();
            assert!(
                matches!(&err, V4l2Error::FormatUnavailable { fourcc, .. } if fourcc == forced),
                "{forced}: {err:?}"
            );
            assert!(err.to_string().contains("/dev/video0"));
        }
        let err = pick_format("/dev/video0", None, &[*b"MJPG", *b"H264"]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "V4L2 device /dev/video0 offers no format this backend converts (offered: MJPG, H264; \
             supported: Y16, BYR2, GB16, GR16, RG16, Y12, Y12P, BG12, GB12, BA12, RG12, pBCC, \
             pGCC, pgCC, pRCC, Y10, Y10P, BG10, GB10, BA10, RG10, pBAA, pGAA, pgAA, pRAA, GREY, \
             BA81, GBRG, GRBG, RGGB, YUYV)"
        );
    }

    #[test]
    fn fourccs_are_padded_with_spaces() {
        assert_eq!(parse_fourcc("Y16"), Some(*b"Y16 "));
        assert_eq!(parse_fourcc("Y10P"), Some(*b"Y10P"));
        assert_eq!(parse_fourcc("Y10PX"), None);
        assert_eq!(parse_fourcc(""), None);
        assert_eq!(parse_fourcc("Y1é"), None);
    }

    #[test]
    fn the_capture_timeout_covers_slow_frame_rates_and_long_exposures() {
        let fast = Some(Duration::from_millis(33));
        assert_eq!(capture_timeout(None, fast, 10_000), Duration::from_secs(2));
        assert_eq!(capture_timeout(None, None, 10_000), Duration::from_secs(2));
        assert_eq!(
            capture_timeout(None, Some(Duration::from_secs(1)), 10_000),
            Duration::from_secs(3)
        );
        assert_eq!(
            capture_timeout(None, fast, 1_500_000),
            Duration::from_millis(4_500)
        );
        let configured = Some(Duration::from_millis(700));
        assert_eq!(
            capture_timeout(configured, fast, 1_500_000),
            Duration::from_millis(700)
        );
    }

    #[test]
    fn fractions_become_durations() {
        assert_eq!(
            fraction_to_duration(Fraction::new(1, 30)),
            Some(Duration::from_nanos(33_333_333))
        );
        assert_eq!(
            fraction_to_duration(Fraction::new(1001, 30000)),
            Some(Duration::from_nanos(33_366_666))
        );
        assert_eq!(fraction_to_duration(Fraction::new(1, 0)), None);
    }

    #[test]
    fn control_errors_name_device_control_and_values() {
        let err = V4l2Error::ControlMismatch {
            device: "/dev/video2".to_string(),
            control: "auto_exposure",
            asked: 1,
            read: 3,
        };
        let message = HardwareError::from(err).to_string();
        assert_eq!(
            message,
            "V4L2 device /dev/video2: auto_exposure was set to 1 but reads back 3; refusing a \
             camera that does not use the settings asked"
        );
    }
}
