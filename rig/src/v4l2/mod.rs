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
//! - Streams memory-mapped buffers on the thread of the shared camera worker
//!   (`camera::worker`), which keeps dequeuing, so buffers never pile up stale in the
//!   driver, and applies settings between frames; [`Camera::capture`] returns the first frame dequeued after it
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
//!
//! Parts: [`discovery`] (device nodes, selectors, what a node offers), `stream` (opening a device
//! and streaming from it), `controls` (the manual controls), and the camera itself here.

mod controls;
pub mod discovery;
mod error;
mod options;
mod stream;

pub use discovery::{
    ControlRange, DeviceInfo, FormatInfo, FrameIntervalInfo, FrameSizeInfo,
    exposure_and_gain_controls, list_devices, list_formats,
};
pub use error::V4l2Error;
pub use options::V4l2Options;
pub use stream::StreamFormat;

pub use crate::camera::GainMap;
pub use crate::pixel::{
    ConvertError, PixelFormat, V4l2Format, choose_format, fourcc_to_string, to_linear16,
};

use crate::camera::worker::{ReopenPolicy, Worker, WorkerError};
use crate::camera::{Camera, CameraIdentity, Frame};
use crate::error::HardwareError;
use crate::sync::lock_unpoisoned as lock;
use async_trait::async_trait;
use controls::ControlPlan;
use discovery::resolve_selector;
use options::capture_timeout;
use std::path::{Path, PathBuf};
use std::sync::Mutex as StdMutex;
use std::time::{Duration, Instant};
use stream::{Opened, V4l2Stream, first_frame_timeout, open_blocking};
use tokio::sync::Mutex;

/// Pause between attempts to re-open a device.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);
/// How long opening a device (controls, buffers; the stream starts with the first frame) may
/// take before the worker gives up on it: a USB camera that hangs in an ioctl.
const OPEN_TIMEOUT: Duration = Duration::from_secs(15);

/// Frames whose exposure starts are remembered for [`Camera::exposure_start`].
const REMEMBERED_STARTS: usize = 16;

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

struct State {
    worker: Worker<V4l2Stream>,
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
            worker: Worker::new("v4l2-capture"),
            exposure_control: controls::ExposureControl::Absolute,
            exposure_raw: controls::exposure_to_raw(options.exposure_us),
            gain: options.gain,
            exposure_us: options.exposure_us,
            gain_read: options.gain,
            sequence_offset: 0,
            last_sequence: None,
        };
        let open = {
            let (path, options, plan) = (path.clone(), options.clone(), plan(&options, &state));
            move || open_blocking(&path, &options, &plan, None)
        };
        let opened = state
            .worker
            .start(open, OPEN_TIMEOUT)
            .await
            .map_err(|e| opening_failed(&device, e))?;
        // The focus is part of the camera as calibrated: recorded with the scan, and a resume
        // at another focus is refused.
        let identity = CameraIdentity {
            backend: "v4l2".into(),
            vendor: opened.driver.clone(),
            model: opened.card.clone(),
            serial: opened.bus.clone(),
            focus: opened.applied.focus,
        };
        record(&mut state, &opened);
        tracing::info!(
            device = %device,
            card = %opened.card,
            format = %opened.format.describe(),
            exposure_us = state.exposure_us,
            gain = state.gain_read,
            "V4L2 camera streaming"
        );
        Ok(Self {
            device,
            path,
            card: opened.card,
            identity,
            options,
            format: opened.format,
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
        if state.worker.is_open() {
            return Ok(());
        }
        tracing::info!(device = %self.device, "re-opening the V4L2 device");
        let policy = ReopenPolicy {
            // The old stream must be off the device before it is configured again.
            join_wait: retire_wait(&self.options, &self.format, state.exposure_us),
            // A camera that hung is often reset and re-enumerated by USB: its node goes away
            // for a moment, so opening is retried for a while.
            retry_for: self.options.reopen_timeout,
            interval: REOPEN_INTERVAL,
            open_timeout: OPEN_TIMEOUT,
        };
        let plan = plan(&self.options, state);
        let open = || {
            let (path, options) = (self.path.clone(), self.options.clone());
            let (plan, expected) = (plan.clone(), self.format.clone());
            move || open_blocking(&path, &options, &plan, Some(&expected))
        };
        let passing = |error: &WorkerError<V4l2Error>| {
            matches!(
                error,
                WorkerError::Device(
                    V4l2Error::NotFound { .. } | V4l2Error::Open { .. } | V4l2Error::Io { .. }
                )
            )
        };
        let opened = state
            .worker
            .reopen(&policy, open, passing)
            .await
            .map_err(|e| opening_failed(&self.device, e))?;
        record(state, &opened);
        Ok(())
    }

    fn capture_timeout(&self, state: &State) -> Duration {
        capture_timeout(
            self.options.capture_timeout,
            self.format.frame_interval,
            state.exposure_us,
        )
    }

    /// Runs `job` on the device between two frames (re-opening it first if needed). It waits
    /// as long as a first frame may take: a job sent as the stream starts runs after it.
    async fn run<T: Send + 'static>(
        &self,
        state: &mut State,
        job: impl FnOnce(&mut V4l2Stream) -> Result<T, V4l2Error> + Send + 'static,
    ) -> Result<T, HardwareError> {
        self.ensure_open(state).await?;
        let timeout = first_frame_timeout(self.capture_timeout(state));
        let result = state.worker.run(job, timeout).await;
        result.map_err(|e| self.request_failed(e))
    }

    /// A failed request as the sequencer sees it: a time-out it can retry, or the device's error.
    fn request_failed(&self, error: WorkerError<V4l2Error>) -> HardwareError {
        match error {
            WorkerError::Device(error) => error.into(),
            WorkerError::TimedOut(waited) => {
                tracing::warn!(
                    device = %self.device,
                    ?waited,
                    "no frame in time; the device is re-opened before its next use"
                );
                HardwareError::CameraTimeout {
                    device: self.device.clone(),
                    waited,
                }
            }
            WorkerError::Stopped(message) => V4l2Error::Stream {
                device: self.device.clone(),
                message,
            }
            .into(),
        }
    }

    /// Notes the exposure start of a frame, for [`Camera::exposure_start`].
    fn remember_start(&self, sequence: u64, start: Instant) {
        let mut starts = lock(&self.starts);
        starts.push_back((sequence, start));
        while starts.len() > REMEMBERED_STARTS {
            starts.pop_front();
        }
    }
}

/// Records what opening found: the settings read back, and where the frame numbers go on.
fn record(state: &mut State, opened: &Opened) {
    let applied = &opened.applied;
    state.exposure_control = applied.exposure;
    state.exposure_raw = applied.exposure_raw;
    state.exposure_us = applied.exposure.to_us(applied.exposure_raw);
    state.gain_read = applied.gain;
    state.sequence_offset = state.last_sequence.map_or(0, |s| s + 1);
}

/// A worker that failed to open the device, as the device's error.
fn opening_failed(device: &str, error: WorkerError<V4l2Error>) -> V4l2Error {
    match error {
        WorkerError::Device(error) => error,
        WorkerError::TimedOut(waited) => V4l2Error::Worker {
            device: device.to_string(),
            message: format!("opening did not finish within {waited:?}"),
        },
        WorkerError::Stopped(message) => V4l2Error::Worker {
            device: device.to_string(),
            message,
        },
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

/// How long to wait for a retired streaming thread to finish.
fn retire_wait(options: &V4l2Options, format: &StreamFormat, exposure_us: u32) -> Duration {
    let timeout = capture_timeout(options.capture_timeout, format.frame_interval, exposure_us);
    first_frame_timeout(timeout) + Duration::from_secs(1)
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
            .run(&mut state, move |s| {
                controls::set_verified(&mut s.controls, &s.device, exposure.ctrl(), raw)
            })
            .await?;
        state.exposure_raw = read;
        state.exposure_us = exposure.to_us(read);
        Ok(state.exposure_us)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let mut state = self.state.lock().await;
        let map = self.options.gain_map;
        let read = self
            .run(&mut state, move |s| {
                let (c, device) = (&mut s.controls, s.device.as_str());
                match controls::gain_control(c) {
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
                }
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
        let timeout = self.capture_timeout(&state);
        let decoded = state
            .worker
            .capture(timeout)
            .await
            .map_err(|e| self.request_failed(e))?;
        let sequence = state.sequence_offset + decoded.sequence as u64;
        state.last_sequence = Some(sequence);
        let start = earliest_start(
            decoded.stamped,
            state.exposure_us,
            self.format.frame_interval,
        );
        if let Some(start) = start {
            self.remember_start(sequence, start);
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
}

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
    use super::discovery::*;
    use super::stream::*;
    use super::*;
    use v4l::Fraction;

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
