//! A V4L2 device taken into service and streamed from: opening it (format negotiation,
//! verified manual controls, mmap buffers) and the [`V4l2Stream`] the camera worker dequeues
//! and decodes buffers from, until it stops the stream.

use super::controls::{self, ControlPlan, DeviceControls};
use super::discovery::{fraction_to_duration, io_error, is_capture, open_node};
use super::error::V4l2Error;
use super::options::{V4l2Options, capture_timeout};
use crate::camera::worker::{Dequeued, StreamingDevice};
use crate::pixel::{V4l2Format, choose_format, fourcc_to_string};
use std::io;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};
use v4l::buffer::{Flags as BufferFlags, Type as BufferType};
use v4l::framesize::FrameSizeEnum;
use v4l::io::mmap::Stream as MmapStream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::video::capture::Parameters;
use v4l::{Device, Format, FourCC};

/// How long the streaming thread waits for a buffer before looking at its requests.
const POLL_SLICE_MS: i32 = 100;
/// `POLLIN` of poll(2).
const POLLIN: i16 = 0x001;
/// `ENODEV`: the device went away (unplugged).
const ENODEV: i32 = 19;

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
    pub(super) fn describe(&self) -> String {
        format!("{} {}×{}", self.pixel_format, self.width, self.height)
    }
}

/// A decoded frame from the streaming thread.
pub(super) struct Decoded {
    pub channels: u8,
    pub data: Vec<u16>,
    pub sequence: u32,
    pub timestamp: Duration,
    /// The buffer timestamp on the host clock, where the driver stamps with `CLOCK_MONOTONIC`
    /// (the clock of [`Instant`]), and whether it marks the start of exposure (`SOE`) rather than
    /// the end of the frame.
    pub stamped: Option<(Instant, bool)>,
}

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

/// What opening a device found, for the camera (its identity, the settings it reads back).
pub(super) struct Opened {
    pub card: String,
    pub driver: String,
    pub bus: String,
    pub applied: controls::Applied,
    pub format: StreamFormat,
}

/// An open device on the camera worker's thread: its controls and its stream.
pub(super) struct V4l2Stream {
    /// The device path, for messages.
    pub device: String,
    pub controls: DeviceControls,
    format: StreamFormat,
    stream: MmapStream<'static>,
    /// Whether the first buffer was dequeued (which starts the stream).
    started: bool,
}

/// How long the first frame after stream start may take (cameras take a while to start).
pub(super) fn first_frame_timeout(capture_timeout: Duration) -> Duration {
    capture_timeout * 2
}

/// Blocking: opens the device, negotiates the format (`expected` on a re-open), applies and
/// verifies the controls, and allocates the stream's buffers.
pub(super) fn open_blocking(
    path: &Path,
    options: &V4l2Options,
    plan: &ControlPlan,
    expected: Option<&StreamFormat>,
) -> Result<(V4l2Stream, Opened), V4l2Error> {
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
    let mut stream =
        MmapStream::with_buffers(&dev, BufferType::VideoCapture, options.buffers.max(2))
            .map_err(io_error(&device, "allocating mmap buffers"))?;
    let timeout = capture_timeout(
        options.capture_timeout,
        format.frame_interval,
        applied.exposure.to_us(applied.exposure_raw),
    );
    stream.set_timeout(first_frame_timeout(timeout).min(Duration::from_millis(i32::MAX as u64)));
    let opened = Opened {
        card: caps.card,
        driver: caps.driver,
        bus: caps.bus,
        applied,
        format: format.clone(),
    };
    let stream = V4l2Stream {
        device,
        controls: device_controls,
        format,
        stream,
        started: false,
    };
    Ok((stream, opened))
}

/// A four-character code as typed (`"Y16"` is `"Y16 "`).
pub(super) fn parse_fourcc(text: &str) -> Option<[u8; 4]> {
    let bytes = text.as_bytes();
    if bytes.is_empty() || bytes.len() > 4 || !text.is_ascii() {
        return None;
    }
    let mut code = *b"    ";
    code[..bytes.len()].copy_from_slice(bytes);
    Some(code)
}

/// The format to use among those offered: the one forced, else the most preferred.
pub(super) fn pick_format(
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

/// Sets the format: `expected` on a re-open, else the one forced or the most preferred, at the
/// size asked or the largest offered; refuses a format the driver changes.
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

impl StreamingDevice for V4l2Stream {
    type Frame = Decoded;
    type Error = V4l2Error;

    /// Dequeues one buffer (waiting at most a poll slice once streaming, the first-frame
    /// time-out before), decoding it only for a capture.
    fn next_frame(&mut self, wanted: bool) -> Result<Dequeued<Decoded>, String> {
        if self.started && !self.buffer_ready()? {
            return Ok(Dequeued::Nothing);
        }
        // The first call queues every buffer and starts the stream.
        let (buffer, meta) = self.stream.next().map_err(|e| match e.kind() {
            io::ErrorKind::TimedOut => "the stream delivered no first frame".to_string(),
            _ => format!("dequeuing a buffer: {e}"),
        })?;
        self.started = true;
        if meta.flags.contains(BufferFlags::ERROR) {
            tracing::debug!(
                device = %self.device,
                sequence = meta.sequence,
                "skipping a corrupt buffer"
            );
            return Ok(Dequeued::Nothing);
        }
        if !wanted {
            return Ok(Dequeued::Nothing);
        }
        let used = match meta.bytesused as usize {
            0 => buffer.len(),
            n => n.min(buffer.len()),
        };
        let format = &self.format;
        let converted = format.pixel_format.convert(
            format.width,
            format.height,
            format.stride as usize,
            &buffer[..used],
        );
        Ok(match converted {
            Ok((channels, data)) => Dequeued::Frame(decoded(channels, data, meta)),
            Err(error) => Dequeued::Malformed(format!(
                "{}, buffer {}: {error}",
                self.device, meta.sequence
            )),
        })
    }

    fn close(self) {
        shut_down(self.stream, &self.device);
    }
}

impl V4l2Stream {
    /// Waits up to a poll slice for a buffer, so the worker sees its requests meanwhile.
    fn buffer_ready(&mut self) -> Result<bool, String> {
        match self.stream.handle().poll(POLLIN, POLL_SLICE_MS) {
            Ok(0) => Ok(false),
            Ok(_) => Ok(true),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(false),
            Err(e) => Err(format!("waiting for a buffer: {e}")),
        }
    }
}

/// A converted buffer with its metadata: the driver's timestamp, on the host clock where the
/// driver stamps with `CLOCK_MONOTONIC`.
fn decoded(channels: u8, data: Vec<u16>, meta: &v4l::buffer::Metadata) -> Decoded {
    let timestamp: Duration = meta.timestamp.into();
    let monotonic = meta.flags & BufferFlags::TIMESTAMP_MASK == BufferFlags::TIMESTAMP_MONOTONIC;
    let start_of_exposure =
        meta.flags & BufferFlags::TSTAMP_SRC_MASK == BufferFlags::TSTAMP_SRC_SOE;
    Decoded {
        channels,
        data,
        sequence: meta.sequence,
        timestamp,
        stamped: monotonic
            .then(|| monotonic_instant(timestamp))
            .flatten()
            .map(|at| (at, start_of_exposure)),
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
