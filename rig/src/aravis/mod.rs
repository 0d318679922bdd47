//! A GenICam machine-vision camera (GigE Vision, USB3 Vision) behind [`Camera`], through
//! Aravis 0.8 (`libaravis-0.8`, Debian `libaravis-0.8-0`), loaded at run time: building the rig
//! needs no Aravis, and a machine without it gets an error naming the package.
//!
//! What it does:
//! - Discovers cameras ([`list`]) and opens one by Aravis device id, serial number, address
//!   (`aravis:Aravis-Fake-GV01`, `aravis:GV01`, `aravis:127.0.0.1`) or the first one
//!   (`aravis:`); its vendor, model and serial are its [`Camera::identity`], which `rig scan`
//!   records and checks on resume.
//! - Negotiates the pixel format: the deepest mono one offered (`Mono16`, `Mono12`, `Mono10`,
//!   `Mono8`), else Bayer (16, 12, 10, 8 bits; demosaiced to linear RGB), or the one
//!   [`AravisOptions::pixel_format`] forces; frames become linear 16-bit
//!   ([`crate::pixel::to_linear16`], [`crate::pixel::demosaic_bilinear`]). Packed formats
//!   are refused.
//! - Locks the controls: exposure and gain auto off, black-level auto off; exposure
//!   (`ExposureTime`/`ExposureTimeAbs`), gain (`Gain` in dB, or `GainRaw` through a
//!   [`GainMap`](crate::camera::GainMap)), black level (`BlackLevel`) and gamma (`Gamma`, with `GammaEnable` where the
//!   camera has it) set, each read back through its GenICam feature; a value that does not stick
//!   refuses the camera ([`AravisError::ControlMismatch`]).
//! - Triggers every frame: `TriggerSelector=FrameStart`, `TriggerMode=On`. [`Camera::capture`]
//!   drains the stream, fires a software trigger and takes the frame that trigger made, so a
//!   frame exposed before the call (before the LED switched) is never returned — matched by
//!   frame id (a frame whose id is not newer than the last one taken is dropped as stale) and
//!   reported to the sequencer with the trigger instant as its earliest exposure start
//!   ([`Camera::exposure_start`]). With [`AravisOptions::hardware_trigger`] the trigger source is
//!   a line (`Line0`, rising edge by default) wired to the controller's strobe, and
//!   [`Camera::capture_triggered`] takes the first frame after it armed.
//! - A frame not delivered in time fails with [`HardwareError::CameraTimeout`]; the camera is
//!   then closed and re-opened (same device, settings re-applied and verified, identity checked)
//!   before its next use, for up to [`AravisOptions::reopen_timeout`]; a camera that stays away
//!   fails with [`AravisError::Gone`], which stops a scan (resumable) instead of hanging it.
//!
//! Limits: gain in dB is assumed for the float `Gain` feature (the SFNC's recommendation);
//! GigE frame ids are 16-bit on GigE Vision 1.x cameras and wrap, which the staleness check
//! allows for; multi-part and chunk data are not used.

mod error;
mod features;
mod ffi;
pub mod format;
mod open;
mod options;

pub use error::{AravisError, PACKAGE};
pub use format::{FORMATS, GenicamFormat, choose_format, convert};
pub use options::{AravisOptions, HardwareTrigger};

use features::{Handles, Session, call_err, lib};
use format::format_name;
use open::{Opened, open_device};

use crate::camera::{Camera, CameraIdentity, Frame, run_blocking};
use crate::error::HardwareError;
use crate::sync::lock_unpoisoned;
use async_trait::async_trait;
use ffi::{ArvStream, c, library, text};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The prefix that names an Aravis camera on the command line (`--camera aravis:GV01`).
pub const SPEC_PREFIX: &str = "aravis:";
/// Pause between attempts to re-open a camera.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);
/// Frames whose trigger instants are remembered for [`Camera::exposure_start`].
const REMEMBERED_FRAMES: usize = 16;

/// A camera Aravis can see.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Aravis' device id (vendor-model-serial), what [`AravisCamera::open`] takes.
    pub id: String,
    /// Vendor name.
    pub vendor: String,
    /// Model name.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// Transport address (IP address on GigE Vision).
    pub address: String,
    /// `GigEVision` or `USB3Vision`.
    pub protocol: String,
}

/// Every camera Aravis finds now.
pub fn list() -> Result<Vec<DeviceInfo>, AravisError> {
    let a = lib()?;
    // SAFETY: the device list calls take no pointers; the strings they return are copied
    // before the next update.
    unsafe {
        (a.update_device_list)();
        let n = (a.get_n_devices)();
        Ok((0..n)
            .map(|i| DeviceInfo {
                id: text((a.get_device_id)(i)).unwrap_or_default(),
                vendor: text((a.get_device_vendor)(i)).unwrap_or_default(),
                model: text((a.get_device_model)(i)).unwrap_or_default(),
                serial: text((a.get_device_serial_nbr)(i)).unwrap_or_default(),
                address: text((a.get_device_address)(i)).unwrap_or_default(),
                protocol: text((a.get_device_protocol)(i)).unwrap_or_default(),
            })
            .collect())
    }
}

/// The device id of the camera `selector` names: an id, a serial number or an address
/// (exactly), or the first camera for an empty selector.
fn resolve(selector: &str, devices: &[DeviceInfo]) -> Result<String, AravisError> {
    let found = if selector.is_empty() {
        devices.first()
    } else {
        devices
            .iter()
            .find(|d| d.id == selector || d.serial == selector || d.address == selector)
    };
    found
        .map(|d| d.id.clone())
        .ok_or_else(|| AravisError::NotFound {
            selector: selector.to_string(),
            available: devices
                .iter()
                .map(|d| {
                    format!(
                        "{} ({} {}, serial {}, {})",
                        d.id, d.vendor, d.model, d.serial, d.address
                    )
                })
                .collect(),
        })
}

/// Which trigger source the camera is set to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Software,
    Line,
}

struct State {
    handles: Handles,
    /// Needs re-opening before its next use (a capture timed out).
    broken: bool,
    format: GenicamFormat,
    width: u32,
    height: u32,
    payload: usize,
    exposure_us: u32,
    gain: f32,
    source: Source,
    /// The last frame taken: id and camera timestamp.
    last_frame: Option<(u64, u64)>,
    /// Frames taken so far (continued across re-opens): the frames' `sequence`.
    sequence: u64,
    /// Trigger instants of recent frames, by sequence.
    triggered_at: VecDeque<(u64, Instant)>,
}

/// An open GenICam camera.
pub struct AravisCamera {
    device: String,
    identity: CameraIdentity,
    options: AravisOptions,
    state: Arc<Mutex<State>>,
}

impl std::fmt::Debug for AravisCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AravisCamera")
            .field("device", &self.device)
            .field("identity", &self.identity)
            .finish_non_exhaustive()
    }
}

impl Drop for State {
    fn drop(&mut self) {
        if let Ok(a) = library() {
            self.handles.release(a);
        }
    }
}

impl AravisCamera {
    /// Opens the camera `selector` names (see the module doc) with `options`.
    pub async fn open(selector: &str, options: AravisOptions) -> Result<Self, AravisError> {
        let selector = selector
            .strip_prefix(SPEC_PREFIX)
            .unwrap_or(selector)
            .to_string();
        let worker_options = options.clone();
        let (device, opened) = run_blocking(
            move || {
                let id = resolve(&selector, &list()?)?;
                let opened = open_device(&id, &worker_options)?;
                Ok((id, opened))
            },
            |what| AravisError::Call {
                device: "(opening)".into(),
                what: "the worker".into(),
                message: what,
            },
        )
        .await?;
        let Opened {
            mut handles,
            identity,
            format,
            width,
            height,
            payload,
            exposure_us,
            gain,
        } = opened;
        let state = State {
            handles: std::mem::replace(
                &mut handles,
                Handles {
                    camera: std::ptr::null_mut(),
                    stream: std::ptr::null_mut(),
                },
            ),
            broken: false,
            format,
            width,
            height,
            payload,
            exposure_us,
            gain,
            source: Source::Software,
            last_frame: None,
            sequence: 0,
            triggered_at: VecDeque::new(),
        };
        tracing::info!(camera = %device, vendor = %identity.vendor, model = %identity.model, serial = %identity.serial, format = format.name, width, height, "Aravis camera open");
        Ok(Self {
            device,
            identity,
            options,
            state: Arc::new(Mutex::new(state)),
        })
    }

    /// The pixel format in use.
    pub fn pixel_format(&self) -> GenicamFormat {
        lock_unpoisoned(&self.state).format
    }

    /// Reads a float feature (e.g. `BlackLevel`, `Gamma`, `ExposureTime`) as the camera has it.
    pub async fn read_float(&self, feature: &str) -> Result<f64, HardwareError> {
        let feature = feature.to_string();
        self.with_camera(move |s, _| {
            let name = c(&feature);
            // SAFETY: a live camera and a NUL-terminated name.
            s.a.call(|e| unsafe { (s.a.camera_get_float)(s.camera, name.as_ptr(), e) })
                .map_err(call_err(s.device, format!("reading {feature}")))
        })
        .await
    }

    /// Reads a string or enumeration feature (e.g. `TriggerMode`).
    pub async fn read_string(&self, feature: &str) -> Result<String, HardwareError> {
        let feature = feature.to_string();
        self.with_camera(move |s, _| s.get_string(&feature)).await
    }

    /// Runs `work` on the (re-opened if needed) camera off the async runtime.
    async fn with_camera<T: Send + 'static>(
        &self,
        work: impl FnOnce(&Session<'_>, &mut State) -> Result<T, AravisError> + Send + 'static,
    ) -> Result<T, HardwareError> {
        let state = Arc::clone(&self.state);
        let device = self.device.clone();
        let identity = self.identity.clone();
        let options = self.options.clone();
        run_blocking(
            move || {
                let mut state = lock_unpoisoned(&state);
                if state.broken {
                    reopen(&device, &identity, &options, &mut state)?;
                }
                let a = lib()?;
                let session = Session {
                    a,
                    camera: state.handles.camera,
                    device: &device,
                };
                let result = work(&session, &mut state);
                if matches!(result, Err(AravisError::Call { .. })) {
                    // A failed call may mean the camera went away: re-open before the next use.
                    state.broken = true;
                }
                result.map_err(HardwareError::from)
            },
            |what| HardwareError::Camera {
                device: self.device.clone(),
                message: format!("Aravis worker {what}"),
            },
        )
        .await
    }

    fn capture_timeout(&self, exposure_us: u32) -> Duration {
        self.options
            .capture_timeout
            .unwrap_or(Duration::from_secs(2) + Duration::from_micros(exposure_us as u64))
    }

    async fn take(&self, source: Source, timeout: Duration) -> Result<Frame, HardwareError> {
        let options = self.options.clone();
        let describe = self.describe();
        self.with_camera(move |s, state| take_frame(s, state, &options, source, timeout, &describe))
            .await
    }
}

/// Closes and re-opens a camera that stopped answering, for up to the re-open time-out.
fn reopen(
    device: &str,
    identity: &CameraIdentity,
    options: &AravisOptions,
    state: &mut State,
) -> Result<(), AravisError> {
    let a = lib()?;
    state.handles.release(a);
    let started = Instant::now();
    let mut options = options.clone();
    options.exposure_us = state.exposure_us;
    options.gain = state.gain;
    loop {
        match open_device(device, &options) {
            Ok(opened) => {
                if opened.identity != *identity
                    || (opened.width, opened.height) != (state.width, state.height)
                {
                    let mut handles = opened.handles;
                    handles.release(a);
                    return Err(AravisError::Replaced {
                        device: device.into(),
                        was: format!("{identity}, {}×{}", state.width, state.height),
                        now: format!("{}, {}×{}", opened.identity, opened.width, opened.height),
                    });
                }
                tracing::warn!(camera = %device, "Aravis camera re-opened");
                state.handles = opened.handles;
                state.format = opened.format;
                state.payload = opened.payload;
                state.source = Source::Software;
                state.last_frame = None;
                state.broken = false;
                return Ok(());
            }
            Err(error) if started.elapsed() < options.reopen_timeout => {
                tracing::debug!(%error, "re-opening the Aravis camera");
                std::thread::sleep(REOPEN_INTERVAL);
            }
            Err(error) => {
                return Err(AravisError::Gone {
                    device: device.into(),
                    waited: started.elapsed(),
                    message: error.to_string(),
                });
            }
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

/// Sets the trigger source, if it is not already.
fn set_source(
    s: &Session<'_>,
    state: &mut State,
    options: &AravisOptions,
    source: Source,
) -> Result<(), AravisError> {
    if state.source == source {
        return Ok(());
    }
    match (source, &options.hardware_trigger) {
        (Source::Line, Some(line)) => {
            s.set_string("TriggerSource", &line.source)?;
            if s.available("TriggerActivation") {
                s.set_string("TriggerActivation", &line.activation)?;
            }
        }
        _ => s.set_string("TriggerSource", "Software")?,
    }
    state.source = source;
    Ok(())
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

/// Drains the stream, triggers (by software, or arms for the line) and takes the frame the
/// trigger made.
fn take_frame(
    s: &Session<'_>,
    state: &mut State,
    options: &AravisOptions,
    source: Source,
    timeout: Duration,
    describe: &str,
) -> Result<Frame, AravisError> {
    let a = s.a;
    let stream = state.handles.stream;
    set_source(s, state, options, source)?;
    drain_stream(a, stream);
    let triggered_at = Instant::now();
    if source == Source::Software {
        // SAFETY: a live camera.
        a.call(|e| unsafe { (a.camera_software_trigger)(s.camera, e) })
            .map_err(call_err(s.device, "firing the software trigger"))?;
    }
    let deadline = triggered_at + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            state.broken = true;
            return Err(timeout_marker(describe, timeout));
        }
        // SAFETY: a live stream; the buffer is read, then pushed back.
        let buffer = unsafe { (a.stream_timeout_pop_buffer)(stream, left.as_micros() as u64) };
        if buffer.is_null() {
            continue;
        }
        let frame = unsafe {
            let status = (a.buffer_get_status)(buffer);
            let id = (a.buffer_get_frame_id)(buffer);
            let timestamp = (a.buffer_get_timestamp)(buffer);
            let _system = (a.buffer_get_system_timestamp)(buffer);
            let stale = state
                .last_frame
                .is_some_and(|(last_id, last_ts)| !newer(id, last_id) || timestamp < last_ts);
            let frame = if status != ffi::BUFFER_STATUS_SUCCESS {
                tracing::warn!(
                    camera = s.device,
                    frame_id = id,
                    status,
                    "incomplete frame; waiting for another"
                );
                None
            } else if stale {
                tracing::warn!(
                    camera = s.device,
                    frame_id = id,
                    "stale frame (id or timestamp not newer than the last); dropped"
                );
                None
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
                Some(decode(
                    state, s.device, id, timestamp, width, height, code, bytes,
                ))
            };
            (a.stream_push_buffer)(stream, buffer);
            frame
        };
        let Some(frame) = frame else {
            if source == Source::Software {
                // The trigger's frame was incomplete or not ours: trigger again.
                a.call(|e| unsafe { (a.camera_software_trigger)(s.camera, e) })
                    .map_err(call_err(s.device, "firing the software trigger"))?;
            }
            continue;
        };
        let frame = frame?;
        if source == Source::Software && options.hardware_trigger.is_some() {
            // Armed on the line again at once, so the next strobe (which the sequencer may send
            // while a triggered capture is still switching) is not missed.
            set_source(s, state, options, Source::Line)?;
        }
        state.triggered_at.push_back((frame.sequence, triggered_at));
        while state.triggered_at.len() > REMEMBERED_FRAMES {
            state.triggered_at.pop_front();
        }
        return Ok(frame);
    }
}

/// A time-out is reported as [`HardwareError::CameraTimeout`] (retried by the sequencer); this
/// carries it through the backend's error type.
fn timeout_marker(describe: &str, waited: Duration) -> AravisError {
    AravisError::Call {
        device: describe.into(),
        what: TIMEOUT_WHAT.into(),
        message: format!("{waited:?}"),
    }
}

const TIMEOUT_WHAT: &str = "waiting for the triggered frame";

#[allow(clippy::too_many_arguments)]
fn decode(
    state: &mut State,
    device: &str,
    id: u64,
    timestamp: u64,
    width: u32,
    height: u32,
    code: u32,
    bytes: &[u8],
) -> Result<Frame, AravisError> {
    if code != state.format.code || (width, height) != (state.width, state.height) {
        return Err(AravisError::Call {
            device: device.into(),
            what: format!("frame {id}"),
            message: format!(
                "it is {width}×{height} {}, the camera was set to {}×{} {}",
                format_name(code),
                state.width,
                state.height,
                state.format.name
            ),
        });
    }
    let (channels, data) =
        convert(state.format, width, height, bytes).map_err(|e| AravisError::Call {
            device: device.into(),
            what: format!("frame {id}"),
            message: e.to_string(),
        })?;
    state.last_frame = Some((id, timestamp));
    state.sequence += 1;
    Ok(Frame {
        width,
        height,
        channels,
        data,
        exposure_us: state.exposure_us,
        gain: state.gain,
        sequence: state.sequence,
        timestamp: Duration::from_nanos(timestamp),
    })
}

#[async_trait]
impl Camera for AravisCamera {
    fn describe(&self) -> String {
        format!("{SPEC_PREFIX}{} ({})", self.device, self.identity)
    }

    fn resolution(&self) -> (u32, u32) {
        let state = lock_unpoisoned(&self.state);
        (state.width, state.height)
    }

    fn identity(&self) -> Option<CameraIdentity> {
        Some(self.identity.clone())
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        self.with_camera(move |s, state| {
            if state.exposure_us == exposure_us {
                return Ok(exposure_us);
            }
            let used = s.set_exposure(exposure_us)?;
            state.exposure_us = used;
            Ok(used)
        })
        .await
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let map = self.options.gain_raw_map;
        self.with_camera(move |s, state| {
            let used = s.set_gain(gain, map.as_ref())?;
            state.gain = used;
            Ok(used)
        })
        .await
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let exposure_us = lock_unpoisoned(&self.state).exposure_us;
        let timeout = self.capture_timeout(exposure_us);
        self.take(Source::Software, timeout)
            .await
            .map_err(|e| as_timeout(e, &self.describe(), timeout))
    }

    fn supports_trigger(&self) -> bool {
        self.options.hardware_trigger.is_some()
    }

    async fn capture_triggered(&self, timeout: Duration) -> Result<Frame, HardwareError> {
        if self.options.hardware_trigger.is_none() {
            return Err(HardwareError::Unsupported {
                device: self.describe(),
                capability: "hardware-triggered capture (no trigger line configured)",
            });
        }
        self.take(Source::Line, timeout)
            .await
            .map_err(|e| as_timeout(e, &self.describe(), timeout))
    }

    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        let state = lock_unpoisoned(&self.state);
        state
            .triggered_at
            .iter()
            .find(|(sequence, _)| *sequence == frame.sequence)
            .map(|&(_, at)| at)
    }
}

/// The time-out of [`take_frame`] as the [`HardwareError::CameraTimeout`] the sequencer retries.
fn as_timeout(error: HardwareError, describe: &str, waited: Duration) -> HardwareError {
    match error {
        error
            if error.downcast_ref::<AravisError>().is_some_and(
                |e| matches!(e, AravisError::Call { what, .. } if what == TIMEOUT_WHAT),
            ) =>
        {
            HardwareError::CameraTimeout {
                device: describe.into(),
                waited,
            }
        }
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pixel::BayerPattern;

    #[test]
    fn the_deepest_mono_format_wins_and_a_forced_one_must_be_offered() {
        let offered = [0x0108_0001, 0x0110_0005, 0x0108_0009];
        assert_eq!(
            choose_format(&offered, None).map(|f| f.name),
            Some("Mono12")
        );
        assert_eq!(
            choose_format(&offered, Some("bayerrg8")).map(|f| f.name),
            Some("BayerRG8")
        );
        assert_eq!(choose_format(&offered, Some("Mono16")), None);
        assert_eq!(
            choose_format(&[0x0108_000B], None).map(|f| f.bayer),
            Some(Some(BayerPattern::Bggr))
        );
        assert_eq!(
            choose_format(&[0x0218_0014], None),
            None,
            "RGB8 is not converted"
        );
        assert_eq!(format_name(0x0218_0014), "0x02180014");
    }

    #[test]
    fn mono12_reaches_full_scale_and_bayer_becomes_rgb() {
        let mono12 = FORMATS[1];
        let data: Vec<u8> = [0x0fffu16, 0x0800, 0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let (channels, samples) = convert(mono12, 3, 1, &data).unwrap();
        assert_eq!((channels, samples), (1, vec![u16::MAX, 0x8000, 0]));
        let rg8 = choose_format(&[0x0108_0009], None).unwrap();
        let (channels, samples) = convert(rg8, 2, 2, &[10, 20, 20, 30]).unwrap();
        assert_eq!(channels, 3);
        assert_eq!(&samples[0..3], &[10 << 8, 20 << 8, 30 << 8]);
    }

    #[test]
    fn frame_ids_are_newer_across_the_16_bit_wrap_and_not_when_repeated() {
        assert!(newer(5, 4));
        assert!(!newer(4, 4));
        assert!(!newer(3, 4));
        assert!(newer(1, 65_535));
        assert!(newer(70_000, 65_535), "64-bit ids do not wrap");
    }

    #[test]
    fn a_selector_names_an_id_serial_or_address_and_a_miss_lists_the_cameras() {
        let devices = vec![DeviceInfo {
            id: "Aravis-Fake-GV01".into(),
            vendor: "Aravis".into(),
            model: "Fake".into(),
            serial: "GV01".into(),
            address: "127.0.0.1".into(),
            protocol: "GigEVision".into(),
        }];
        for selector in ["", "Aravis-Fake-GV01", "GV01", "127.0.0.1"] {
            assert_eq!(resolve(selector, &devices).unwrap(), "Aravis-Fake-GV01");
        }
        let message = resolve("GV02", &devices).unwrap_err().to_string();
        assert!(
            message.contains("\"GV02\"")
                && message.contains("Aravis-Fake-GV01 (Aravis Fake, serial GV01, 127.0.0.1)"),
            "{message}"
        );
        assert!(
            resolve("", &[])
                .unwrap_err()
                .to_string()
                .contains("finds no cameras")
        );
    }
}
