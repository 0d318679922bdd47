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
//!   [`crate::pixel`] ([`crate::pixel::to_linear16`]): the luma of `GRAY`, `YUYV`, `NV12` and (decoded) `MJPEG` as one
//!   channel, `RAWRGB`/`RAWBGR` as three.
//! - Puts exposure and gain in manual mode and sets them, then reads each back: a camera whose
//!   control stays automatic, or whose value does not stick, is refused with an error naming the
//!   camera, the control, and the requested and read-back value or mode
//!   ([`NokhwaCameraError::ControlStaysAutomatic`], [`NokhwaCameraError::ControlMismatch`]).
//!   nokhwa cannot switch every backend's control from automatic to manual (Media Foundation
//!   keeps a control's current mode when setting its value; AVFoundation exposes no exposure
//!   time through it): such a camera is refused at open rather than scanned with drifting
//!   exposure.
//! - nokhwa's camera is not `Send` and its calls block, so it lives on the thread of the shared
//!   camera worker (`camera::worker`), which keeps dequeuing frames (stale frames
//!   never pile up in the driver's queue) and answers requests between frames;
//!   [`Camera::capture`] returns the first frame dequeued after the thread saw the request.
//! - A capture (or setting) that gets no answer in time fails with
//!   [`HardwareError::CameraTimeout`]; the thread is abandoned and the camera re-opened, format
//!   and settings re-applied and verified, before its next use ([`NokhwaCamera::reopen`] does it
//!   at once).
//!
//! The decisions (format choice, control negotiation, conversion dispatch) run on a small
//! internal `Device` trait, which nokhwa's camera implements and tests fake. The module's
//! parts: [`select`] (selectors, listing), [`format`](mod@format) (formats and their conversion),
//! `controls` (exposure and gain per nokhwa backend), `device` (the blocking device seam),
//! `stream` (configuring and streaming), and
//! the camera itself here.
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

mod controls;
mod device;
mod error;
pub mod format;
pub mod select;
mod stream;
#[cfg(test)]
mod tests;

pub use error::NokhwaCameraError;
pub use format::{FORMAT_PREFERENCE, NokhwaFormat, choose_format};
pub use select::{NokhwaCameraInfo, NokhwaSelector, SPEC_PREFIX, list};

use crate::camera::worker::{ReopenPolicy, Worker, WorkerError};
use crate::camera::{Camera, Frame, GainMap};
use crate::error::HardwareError;
use async_trait::async_trait;
use nokhwa::utils::{ApiBackend, RequestedFormat, RequestedFormatType};
use select::{native_backend, resolve};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stream::{Captured, NokhwaStream, Opener, Plan, open_stream};
use tokio::sync::Mutex;

/// Shortest capture time-out when none is configured.
const MIN_CAPTURE_TIMEOUT: Duration = Duration::from_secs(2);
/// How long opening (format, controls, stream start) may take: USB cameras take seconds.
const OPEN_TIMEOUT: Duration = Duration::from_secs(15);
/// Pause between attempts to re-open a camera.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);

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

struct State {
    worker: Worker<NokhwaStream>,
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
                .map(|camera| Box::new(camera) as Box<dyn device::Device>)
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
        let mut worker = Worker::new("nokhwa-camera");
        let (thread_opener, thread_camera) = (Arc::clone(&opener), camera.clone());
        let (backend, configured) = worker
            .start(
                move || open_stream(&thread_opener, &thread_camera, &plan, epoch),
                OPEN_TIMEOUT,
            )
            .await
            .map_err(|e| opening_failed(&camera, e))?;
        tracing::info!(
            camera = %camera,
            backend = ?backend,
            format = %configured.format,
            exposure_us = configured.exposure_us,
            gain = configured.gain,
            "nokhwa camera streaming"
        );
        let state = State {
            worker,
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
        state.worker.retire();
        self.ensure_open(&mut state).await
    }

    /// Re-opens the camera if its session was torn down (after a time-out or a stream failure),
    /// with its format and the current settings; retries for a while, as a USB camera that hung
    /// may be re-enumerated meanwhile.
    async fn ensure_open(&self, state: &mut State) -> Result<(), NokhwaCameraError> {
        if state.worker.is_open() {
            return Ok(());
        }
        tracing::info!(camera = %self.camera, "re-opening the nokhwa camera");
        let plan = Plan {
            size: Some((self.format.width, self.format.height)),
            frame_rate: Some(self.format.frame_rate),
            format: Some(self.format),
            exposure_us: state.exposure_us,
            gain: state.gain,
            gain_map: self.options.gain_map,
        };
        let policy = ReopenPolicy {
            // The old stream must be off the device before it is opened again.
            join_wait: self.timeout(state) * 2 + Duration::from_secs(1),
            retry_for: self.options.reopen_timeout,
            interval: REOPEN_INTERVAL,
            open_timeout: OPEN_TIMEOUT,
        };
        let (opener, camera, epoch) = (&self.opener, &self.camera, self.epoch);
        let open = || {
            let (opener, camera, plan) = (Arc::clone(opener), camera.clone(), plan.clone());
            move || open_stream(&opener, &camera, &plan, epoch)
        };
        // Opening and streaming failures may pass (the camera is coming back); a refused
        // setting or format will not.
        let passing = |error: &WorkerError<NokhwaCameraError>| {
            !matches!(
                error,
                WorkerError::Device(error)
                    if !matches!(error, NokhwaCameraError::Open { .. } | NokhwaCameraError::Stream { .. })
            )
        };
        let (_, configured) = state
            .worker
            .reopen(&policy, open, passing)
            .await
            .map_err(|e| opening_failed(&self.camera, e))?;
        state.exposure_read_us = configured.exposure_us;
        state.gain_read = configured.gain;
        state.sequence_offset = state.last_sequence.map_or(0, |s| s + 1);
        Ok(())
    }

    fn timeout(&self, state: &State) -> Duration {
        capture_timeout(
            self.options.capture_timeout,
            self.format.frame_rate,
            state.exposure_read_us.max(state.exposure_us),
        )
    }

    /// Runs `job` on the camera's thread (re-opening it first if needed) and waits for its
    /// answer; a time-out or a dead thread tears the session down.
    async fn run<T: Send + 'static>(
        &self,
        state: &mut State,
        job: impl FnOnce(&mut NokhwaStream) -> Result<T, NokhwaCameraError> + Send + 'static,
    ) -> Result<T, HardwareError> {
        self.ensure_open(state).await?;
        let timeout = self.timeout(state);
        let result = state.worker.run(job, timeout).await;
        result.map_err(|e| self.request_failed(e))
    }

    /// A failed request as the sequencer sees it: a time-out it can retry, or the camera's error.
    fn request_failed(&self, error: WorkerError<NokhwaCameraError>) -> HardwareError {
        match error {
            WorkerError::Device(error) => error.into(),
            WorkerError::TimedOut(waited) => {
                tracing::warn!(
                    camera = %self.camera,
                    ?waited,
                    "no answer in time; the camera is re-opened before its next use"
                );
                HardwareError::CameraTimeout {
                    device: self.camera.clone(),
                    waited,
                }
            }
            WorkerError::Stopped(message) => NokhwaCameraError::Stream {
                camera: self.camera.clone(),
                message,
            }
            .into(),
        }
    }
}

/// A worker that failed to open the camera, as the camera's error.
fn opening_failed(camera: &str, error: WorkerError<NokhwaCameraError>) -> NokhwaCameraError {
    match error {
        WorkerError::Device(error) => error,
        WorkerError::TimedOut(waited) => NokhwaCameraError::Open {
            camera: camera.to_string(),
            message: format!("it did not open within {waited:?}"),
        },
        WorkerError::Stopped(message) => NokhwaCameraError::Open {
            camera: camera.to_string(),
            message,
        },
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
            .run(&mut state, move |stream| stream.set_exposure(exposure_us))
            .await?;
        state.exposure_us = exposure_us;
        state.exposure_read_us = read;
        Ok(read)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let mut state = self.state.lock().await;
        let read = self
            .run(&mut state, move |stream| stream.set_gain(gain))
            .await?;
        state.gain = gain;
        state.gain_read = read;
        Ok(read)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let mut state = self.state.lock().await;
        self.ensure_open(&mut state).await?;
        let timeout = self.timeout(&state);
        let captured: Captured = state
            .worker
            .capture(timeout)
            .await
            .map_err(|e| self.request_failed(e))?;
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
