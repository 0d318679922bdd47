//! An open GenICam camera on the thread of its worker (`camera::worker`): its Aravis objects,
//! the settings in use, and taking one triggered frame. Everything here runs on that one
//! thread, which opened the camera and is the only one that calls into it.

use super::error::AravisError;
use super::features::{Handles, Session, call_err, lib};
use super::ffi::{self, ArvStream, library};
use super::format::{GenicamFormat, convert, format_name};
use super::open::{Found, Opened, open_device};
use super::options::AravisOptions;
use crate::camera::Frame;
use crate::camera::worker::{Dequeued, StreamingDevice};
use std::time::{Duration, Instant};

/// How long the worker waits for a stray frame between requests: short, because a request
/// that arrives meanwhile waits for it.
const IDLE_WAIT: Duration = Duration::from_millis(2);

/// Which trigger source the camera is set to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Source {
    Software,
    Line,
}

impl Found {
    /// Refuses ([`AravisError::Replaced`]) a re-opened camera that is not this one: another
    /// identity, size or pixel format. Exposure and gain may differ (they are set again).
    pub(super) fn is_met_by(&self, reopened: &Found, id: &str) -> Result<(), AravisError> {
        let same = reopened.identity == self.identity
            && (reopened.width, reopened.height, reopened.format)
                == (self.width, self.height, self.format);
        if same {
            return Ok(());
        }
        Err(AravisError::Replaced {
            device: id.into(),
            was: self.describe(),
            now: reopened.describe(),
        })
    }

    /// The identity, size and format, as a re-opened camera's are compared and reported.
    pub(super) fn describe(&self) -> String {
        format!(
            "{}, {}×{} {}",
            self.identity, self.width, self.height, self.format.name
        )
    }
}

/// A frame taken, with the instant its trigger fired (or the line was armed): the earliest its
/// exposure can have started.
pub(super) struct Taken {
    pub(super) frame: Frame,
    pub(super) triggered_at: Instant,
}

/// An open camera, owned by its worker thread.
pub(super) struct AravisDevice {
    handles: Handles,
    /// Aravis' device id, for messages.
    device: String,
    format: GenicamFormat,
    width: u32,
    height: u32,
    exposure_us: u32,
    gain: f32,
    source: Source,
    /// The last frame taken: id and camera timestamp.
    last_frame: Option<(u64, u64)>,
    /// Frames taken so far, continued across re-opens: the frames' `sequence`.
    sequence: u64,
}

impl Drop for AravisDevice {
    fn drop(&mut self) {
        if let Ok(a) = library() {
            self.handles.release(a);
        }
    }
}

impl AravisDevice {
    /// Opens camera `id` with `options`; its frames are numbered on from `sequence`.
    pub(super) fn open(
        id: &str,
        options: &AravisOptions,
        sequence: u64,
    ) -> Result<(Self, Found), AravisError> {
        let Opened { handles, found } = open_device(id, options)?;
        let device = Self {
            handles,
            device: id.to_string(),
            format: found.format,
            width: found.width,
            height: found.height,
            exposure_us: found.exposure_us,
            gain: found.gain,
            source: Source::Software,
            last_frame: None,
            sequence,
        };
        Ok((device, found))
    }

    /// Opens camera `id` again after it stopped answering, and refuses it
    /// ([`AravisError::Replaced`]) unless it is the camera `expected` describes, at the same
    /// size and format: frames of another camera must not join a scan.
    pub(super) fn reopen(
        id: &str,
        options: &AravisOptions,
        sequence: u64,
        expected: &Found,
    ) -> Result<(Self, Found), AravisError> {
        let (device, found) = Self::open(id, options, sequence)?;
        expected.is_met_by(&found, id)?;
        tracing::warn!(camera = %id, "Aravis camera re-opened");
        Ok((device, found))
    }

    /// The camera's feature calls.
    pub(super) fn session(&self) -> Result<Session<'_>, AravisError> {
        Ok(Session {
            a: lib()?,
            camera: self.handles.camera,
            device: &self.device,
        })
    }

    /// Sets the exposure (unless it is already in use) and returns what the camera uses.
    pub(super) fn set_exposure(&mut self, exposure_us: u32) -> Result<u32, AravisError> {
        if self.exposure_us != exposure_us {
            self.exposure_us = self.session()?.set_exposure(exposure_us)?;
        }
        Ok(self.exposure_us)
    }

    /// Sets the gain and returns it as read back.
    pub(super) fn set_gain(
        &mut self,
        gain: f32,
        map: Option<&crate::camera::GainMap>,
    ) -> Result<f32, AravisError> {
        self.gain = self.session()?.set_gain(gain, map)?;
        Ok(self.gain)
    }

    /// Sets the trigger source, if it is not already.
    fn set_source(&mut self, options: &AravisOptions, source: Source) -> Result<(), AravisError> {
        if self.source == source {
            return Ok(());
        }
        let s = self.session()?;
        match (source, &options.hardware_trigger) {
            (Source::Line, Some(line)) => {
                s.set_string("TriggerSource", &line.source)?;
                if s.available("TriggerActivation") {
                    s.set_string("TriggerActivation", &line.activation)?;
                }
            }
            _ => s.set_string("TriggerSource", "Software")?,
        }
        self.source = source;
        Ok(())
    }

    fn software_trigger(&self) -> Result<(), AravisError> {
        let s = self.session()?;
        // SAFETY: a live camera.
        s.a.call(|e| unsafe { (s.a.camera_software_trigger)(s.camera, e) })
            .map_err(call_err(&self.device, "firing the software trigger"))
    }

    /// Drains the stream, triggers (by software, or arms for the line) and takes the frame the
    /// trigger made, waiting up to `timeout` for it ([`AravisError::NoFrame`] after that).
    pub(super) fn take_frame(
        &mut self,
        options: &AravisOptions,
        source: Source,
        timeout: Duration,
    ) -> Result<Taken, AravisError> {
        let a = lib()?;
        self.set_source(options, source)?;
        drain_stream(a, self.handles.stream);
        let triggered_at = Instant::now();
        if source == Source::Software {
            self.software_trigger()?;
        }
        let deadline = triggered_at + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(AravisError::NoFrame {
                    device: self.device.clone(),
                    waited: timeout,
                });
            }
            let Some(frame) = self.pop_frame(a, left) else {
                continue;
            };
            let Some(frame) = frame? else {
                if source == Source::Software {
                    // The trigger's frame was incomplete or not ours: trigger again.
                    self.software_trigger()?;
                }
                continue;
            };
            if source == Source::Software && options.hardware_trigger.is_some() {
                // Armed on the line again at once, so the next strobe (which the sequencer may
                // send while a triggered capture is still switching) is not missed.
                self.set_source(options, Source::Line)?;
            }
            return Ok(Taken {
                frame,
                triggered_at,
            });
        }
    }

    /// Waits up to `wait` for a buffer: `None` when none came, `Some(Ok(None))` for one that is
    /// incomplete or stale (logged and given back), else its frame.
    fn pop_frame(
        &mut self,
        a: &ffi::Aravis,
        wait: Duration,
    ) -> Option<Result<Option<Frame>, AravisError>> {
        let stream = self.handles.stream;
        // SAFETY: a live stream; the buffer is read, then pushed back.
        let buffer = unsafe { (a.stream_timeout_pop_buffer)(stream, wait.as_micros() as u64) };
        if buffer.is_null() {
            return None;
        }
        let frame = unsafe {
            let status = (a.buffer_get_status)(buffer);
            let id = (a.buffer_get_frame_id)(buffer);
            let timestamp = (a.buffer_get_timestamp)(buffer);
            let stale = self
                .last_frame
                .is_some_and(|(last_id, last_ts)| !newer(id, last_id) || timestamp < last_ts);
            if status != ffi::BUFFER_STATUS_SUCCESS {
                tracing::warn!(
                    camera = %self.device,
                    frame_id = id,
                    status,
                    "incomplete frame; waiting for another"
                );
                Ok(None)
            } else if stale {
                tracing::warn!(
                    camera = %self.device,
                    frame_id = id,
                    "stale frame (id or timestamp not newer than the last); dropped"
                );
                Ok(None)
            } else {
                let width = (a.buffer_get_image_width)(buffer).max(0) as u32;
                let height = (a.buffer_get_image_height)(buffer).max(0) as u32;
                let code = (a.buffer_get_image_pixel_format)(buffer);
                let mut size = 0usize;
                let data = (a.buffer_get_data)(buffer, &mut size);
                let bytes = if data.is_null() {
                    &[][..]
                } else {
                    std::slice::from_raw_parts(data.cast::<u8>(), size)
                };
                let metadata = BufferMetadata {
                    id,
                    timestamp,
                    width,
                    height,
                    code,
                };
                self.decode(metadata, bytes).map(Some)
            }
        };
        // SAFETY: the buffer popped above, handed back to the stream.
        unsafe { (a.stream_push_buffer)(stream, buffer) };
        Some(frame)
    }

    /// A frame from a complete, newer buffer, refused unless it has the size and format the
    /// camera was set to.
    fn decode(&mut self, buffer: BufferMetadata, bytes: &[u8]) -> Result<Frame, AravisError> {
        let BufferMetadata {
            id,
            timestamp,
            width,
            height,
            code,
        } = buffer;
        if code != self.format.code || (width, height) != (self.width, self.height) {
            return Err(AravisError::Call {
                device: self.device.clone(),
                what: format!("frame {id}"),
                message: format!(
                    "it is {width}×{height} {}, the camera was set to {}×{} {}",
                    format_name(code),
                    self.width,
                    self.height,
                    self.format.name
                ),
            });
        }
        let (channels, data) =
            convert(self.format, width, height, bytes).map_err(|e| AravisError::Call {
                device: self.device.clone(),
                what: format!("frame {id}"),
                message: e.to_string(),
            })?;
        self.last_frame = Some((id, timestamp));
        self.sequence += 1;
        Ok(Frame {
            width,
            height,
            channels,
            data,
            exposure_us: self.exposure_us,
            gain: self.gain,
            sequence: self.sequence,
            timestamp: Duration::from_nanos(timestamp),
        })
    }
}

/// What a buffer says of its frame.
struct BufferMetadata {
    id: u64,
    timestamp: u64,
    width: u32,
    height: u32,
    code: u32,
}

/// Between requests the worker gives back frames that no capture triggered (a strobe on the
/// trigger line while nothing waited), so the stream's few buffers stay free. Frames are taken
/// only by jobs ([`AravisDevice::take_frame`]): a triggered camera makes its frame after the
/// request, so the worker never has one waiting for a capture.
impl StreamingDevice for AravisDevice {
    type Frame = Frame;
    type Error = AravisError;

    fn next_frame(&mut self, _wanted: bool) -> Result<Dequeued<Frame>, String> {
        let a = lib().map_err(|e| e.to_string())?;
        // SAFETY: a live stream; a popped buffer is pushed back at once.
        unsafe {
            let buffer =
                (a.stream_timeout_pop_buffer)(self.handles.stream, IDLE_WAIT.as_micros() as u64);
            if !buffer.is_null() {
                let id = (a.buffer_get_frame_id)(buffer);
                tracing::debug!(camera = %self.device, frame_id = id, "giving back a frame no capture triggered");
                (a.stream_push_buffer)(self.handles.stream, buffer);
            }
        }
        Ok(Dequeued::Nothing)
    }
}

/// Gives the frames already in the stream back to it: they were exposed before this capture.
fn drain_stream(a: &ffi::Aravis, stream: *mut ArvStream) {
    loop {
        // SAFETY: a live stream; a popped buffer is pushed back at once.
        let buffer = unsafe { (a.stream_try_pop_buffer)(stream) };
        if buffer.is_null() {
            return;
        }
        unsafe {
            let id = (a.buffer_get_frame_id)(buffer);
            tracing::debug!(frame_id = id, "dropping a frame exposed before the capture");
            (a.stream_push_buffer)(stream, buffer);
        }
    }
}

/// Whether frame id `id` comes after `last` (allowing for 16-bit GigE Vision 1.x ids that wrap
/// from 65535 to 1).
fn newer(id: u64, last: u64) -> bool {
    if last <= u16::MAX as u64 && id <= u16::MAX as u64 && last > 0xC000 && id < 0x4000 {
        return true;
    }
    id > last
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraIdentity;

    #[test]
    fn a_reopened_camera_must_have_the_identity_size_and_format_it_had() {
        let found = Found {
            identity: CameraIdentity {
                backend: "aravis".into(),
                vendor: "Aravis".into(),
                model: "Fake".into(),
                serial: "GV01".into(),
                focus: None,
            },
            format: super::super::FORMATS[0],
            width: 512,
            height: 512,
            exposure_us: 10_000,
            gain: 1.0,
        };
        let settings_differ = Found {
            exposure_us: 9_990,
            gain: 1.01,
            ..found.clone()
        };
        assert!(
            found
                .is_met_by(&settings_differ, "Aravis-Fake-GV01")
                .is_ok()
        );
        let mut other_serial = found.clone();
        other_serial.identity.serial = "GV02".into();
        let smaller = Found {
            width: 256,
            ..found.clone()
        };
        let other_format = Found {
            format: super::super::FORMATS[3],
            ..found.clone()
        };
        for reopened in [other_serial, smaller, other_format] {
            let error = found.is_met_by(&reopened, "Aravis-Fake-GV01").unwrap_err();
            let message = error.to_string();
            assert!(
                matches!(error, AravisError::Replaced { .. })
                    && message.contains("Aravis-Fake-GV01")
                    && message.contains(&reopened.describe()),
                "{message}"
            );
        }
    }

    #[test]
    fn frame_ids_are_newer_across_the_16_bit_wrap_and_not_when_repeated() {
        assert!(newer(5, 4));
        assert!(!newer(4, 4));
        assert!(!newer(3, 4));
        assert!(newer(1, 65_535));
        assert!(newer(70_000, 65_535), "64-bit ids do not wrap");
    }
}
