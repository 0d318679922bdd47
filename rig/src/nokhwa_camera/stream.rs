//! A nokhwa camera taken into service: configuring a freshly opened one ([`configure`]: format,
//! verified manual exposure and gain, stream start), and the [`NokhwaStream`] the camera
//! worker streams from.

use super::controls::{apply_exposure, apply_gain};
use super::device::{Device, close_quietly};
use super::error::NokhwaCameraError;
use super::format::{NokhwaFormat, choose_format, convert};
use crate::camera::GainMap;
use crate::camera::worker::{Dequeued, StreamingDevice};
use nokhwa::utils::ApiBackend;
use std::time::{Duration, Instant};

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

/// A configured, streaming nokhwa camera, owned by the camera worker's thread (nokhwa's camera
/// is not `Send`, so it is opened there and never leaves).
pub(crate) struct NokhwaStream {
    pub device: Box<dyn Device>,
    /// The camera, for messages.
    pub camera: String,
    pub format: NokhwaFormat,
    pub gain_map: Option<GainMap>,
    /// When the camera was first opened: the clock of frames the driver does not stamp.
    epoch: Instant,
    /// Frames dequeued in this session: the frame counter the camera restarts at every open.
    dequeued: u64,
}

/// A frame from the camera's thread.
pub(crate) struct Captured {
    pub data: Vec<u16>,
    /// Frames dequeued before it in its session.
    pub sequence: u64,
    pub timestamp: Duration,
}

/// Opens a device; called on the camera worker's thread (nokhwa's camera is not `Send`).
pub(crate) type Opener =
    std::sync::Arc<dyn Fn() -> Result<Box<dyn Device>, NokhwaCameraError> + Send + Sync + 'static>;

/// Opens the device with `opener` and configures it by `plan`: on the worker thread, which
/// then streams from it. Returns the stream, with its backend and what configuring produced.
pub(crate) fn open_stream(
    opener: &Opener,
    camera: &str,
    plan: &Plan,
    epoch: Instant,
) -> Result<(NokhwaStream, (ApiBackend, Configured)), NokhwaCameraError> {
    let mut device = opener()?;
    match configure(&mut *device, camera, plan) {
        Ok(configured) => {
            let backend = device.backend();
            let stream = NokhwaStream {
                device,
                camera: camera.to_string(),
                format: configured.format,
                gain_map: plan.gain_map,
                epoch,
                dequeued: 0,
            };
            Ok((stream, (backend, configured)))
        }
        Err(error) => {
            close_quietly(device);
            Err(error)
        }
    }
}

impl NokhwaStream {
    /// Sets the exposure; returns the exposure read back, microseconds.
    pub fn set_exposure(&mut self, exposure_us: u32) -> Result<u32, NokhwaCameraError> {
        apply_exposure(&mut *self.device, &self.camera, exposure_us)
    }

    /// Sets the gain (1 = unity); returns the gain read back.
    pub fn set_gain(&mut self, gain: f32) -> Result<f32, NokhwaCameraError> {
        apply_gain(
            &mut *self.device,
            &self.camera,
            gain,
            self.gain_map.as_ref(),
        )
    }
}

impl StreamingDevice for NokhwaStream {
    type Frame = Captured;
    type Error = NokhwaCameraError;

    /// Blocks for the next frame (nokhwa has no bounded wait; frames come at the frame rate),
    /// converting it only for a capture.
    fn next_frame(&mut self, wanted: bool) -> Result<Dequeued<Captured>, String> {
        let buffer = self
            .device
            .frame()
            .map_err(|e| format!("reading a frame: {e}"))?;
        let dequeued_at = self.epoch.elapsed();
        let sequence = self.dequeued;
        self.dequeued += 1;
        if !wanted {
            return Ok(Dequeued::Nothing);
        }
        Ok(match convert(&self.format, buffer.buffer()) {
            Ok(data) => Dequeued::Frame(Captured {
                data,
                sequence,
                timestamp: buffer.capture_timestamp().unwrap_or(dequeued_at),
            }),
            Err(error) => {
                Dequeued::Malformed(format!("{}, frame {sequence}: {error}", self.camera))
            }
        })
    }

    fn close(self) {
        close_quietly(self.device);
    }
}
