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
//! - Runs on the shared camera worker (`camera::worker`): the camera is opened on a thread of
//!   its own, which alone calls into it; settings, feature reads and captures are jobs sent to
//!   it, each with a time-out, and between them the thread gives back frames nobody triggered.
//! - A frame not delivered in time fails with [`HardwareError::CameraTimeout`]; the camera is
//!   then closed and re-opened (same device, settings re-applied and verified, identity, size
//!   and format checked: [`AravisError::Replaced`] otherwise) before its next use, for up to
//!   [`AravisOptions::reopen_timeout`]; a camera that stays away fails with
//!   [`AravisError::Gone`], which stops a scan (resumable) instead of hanging it.
//!
//! Limits: gain in dB is assumed for the float `Gain` feature (the SFNC's recommendation);
//! GigE frame ids are 16-bit on GigE Vision 1.x cameras and wrap, which the staleness check
//! allows for; multi-part and chunk data are not used.

mod device;
mod error;
mod features;
mod ffi;
pub mod format;
mod open;
mod options;

pub use error::{AravisError, PACKAGE};
pub use format::{FORMATS, GenicamFormat, choose_format, convert};
pub use options::{AravisOptions, HardwareTrigger};

use device::{AravisDevice, Source};
use features::{call_err, lib};
use ffi::{c, text};
use open::Found;

use crate::camera::worker::{ReopenPolicy, Worker, WorkerError};
use crate::camera::{Camera, CameraIdentity, Frame};
use crate::error::HardwareError;
use crate::sync::lock_unpoisoned;
use async_trait::async_trait;
use std::collections::VecDeque;
use std::sync::Mutex as StdMutex;
use std::time::{Duration, Instant};
use tokio::sync::Mutex;

/// The prefix that names an Aravis camera on the command line (`--camera aravis:GV01`).
pub const SPEC_PREFIX: &str = "aravis:";
/// Pause between attempts to re-open a camera.
const REOPEN_INTERVAL: Duration = Duration::from_millis(250);
/// Frames whose trigger instants are remembered for [`Camera::exposure_start`].
const REMEMBERED_FRAMES: usize = 16;
/// How long opening a camera may take (discovery, the GenICam description, the stream).
const OPEN_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a setting or a feature read may take.
const SETTING_TIMEOUT: Duration = Duration::from_secs(10);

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

/// What the async side keeps of an open camera: its worker and the settings to re-open it
/// with.
struct State {
    worker: Worker<AravisDevice>,
    /// The settings in use, re-applied when the camera is re-opened.
    exposure_us: u32,
    gain: f32,
    /// The last frame's sequence number: a re-opened camera numbers on from it.
    sequence: u64,
}

/// An open GenICam camera. See the [module documentation](self) for what it does.
pub struct AravisCamera {
    /// Aravis' device id.
    device: String,
    options: AravisOptions,
    /// What opening found: identity, format and size, which a re-opened camera must match.
    found: Found,
    state: Mutex<State>,
    /// Trigger instants of recent frames, by sequence, for [`Camera::exposure_start`].
    triggered_at: StdMutex<VecDeque<(u64, Instant)>>,
}

impl std::fmt::Debug for AravisCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AravisCamera")
            .field("device", &self.device)
            .field("identity", &self.found.identity)
            .finish_non_exhaustive()
    }
}

impl AravisCamera {
    /// Opens the camera `selector` names (see the module doc) with `options`, on a worker
    /// thread of its own.
    pub async fn open(selector: &str, options: AravisOptions) -> Result<Self, AravisError> {
        let selector = selector
            .strip_prefix(SPEC_PREFIX)
            .unwrap_or(selector)
            .to_string();
        let mut worker = Worker::new("aravis-camera");
        let open = {
            let options = options.clone();
            move || {
                let id = resolve(&selector, &list()?)?;
                let (device, found) = AravisDevice::open(&id, &options, 0)?;
                Ok((device, (id, found)))
            }
        };
        let (device, found) = worker
            .start(open, OPEN_TIMEOUT)
            .await
            .map_err(|e| opening_failed("(opening)", e))?;
        tracing::info!(camera = %device, identity = %found.describe(), "Aravis camera open");
        let state = State {
            worker,
            exposure_us: found.exposure_us,
            gain: found.gain,
            sequence: 0,
        };
        Ok(Self {
            device,
            options,
            found,
            state: Mutex::new(state),
            triggered_at: StdMutex::new(VecDeque::new()),
        })
    }

    /// The pixel format in use.
    pub fn pixel_format(&self) -> GenicamFormat {
        self.found.format
    }

    /// Reads a float feature (e.g. `BlackLevel`, `Gamma`, `ExposureTime`) as the camera has it.
    pub async fn read_float(&self, feature: &str) -> Result<f64, HardwareError> {
        let feature = feature.to_string();
        let mut state = self.state.lock().await;
        self.run(&mut state, SETTING_TIMEOUT, move |device| {
            let s = device.session()?;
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
        let mut state = self.state.lock().await;
        self.run(&mut state, SETTING_TIMEOUT, move |device| {
            device.session()?.get_string(&feature)
        })
        .await
    }

    /// Re-opens the camera if its session was torn down (a frame did not come, a call failed):
    /// the same device with the settings in use, refused if it came back as another camera;
    /// tried for up to [`AravisOptions::reopen_timeout`], then [`AravisError::Gone`].
    async fn ensure_open(&self, state: &mut State) -> Result<(), AravisError> {
        if state.worker.is_open() {
            return Ok(());
        }
        let policy = ReopenPolicy {
            // The old thread must let go of the camera first; it may be in a frame wait.
            join_wait: self.capture_timeout(state.exposure_us) + Duration::from_secs(1),
            retry_for: self.options.reopen_timeout,
            interval: REOPEN_INTERVAL,
            open_timeout: OPEN_TIMEOUT,
        };
        let mut options = self.options.clone();
        options.exposure_us = state.exposure_us;
        options.gain = state.gain;
        let sequence = state.sequence;
        let open = || {
            let (id, options, expected) =
                (self.device.clone(), options.clone(), self.found.clone());
            move || AravisDevice::reopen(&id, &options, sequence, &expected)
        };
        // A camera that lost power or its link is not found, or fails its calls, until it is
        // back; one that came back as another camera will stay so.
        let passing = |error: &WorkerError<AravisError>| {
            !matches!(error, WorkerError::Device(AravisError::Replaced { .. }))
        };
        let started = Instant::now();
        match state.worker.reopen(&policy, open, passing).await {
            Ok(_) => Ok(()),
            Err(WorkerError::Device(error @ AravisError::Replaced { .. })) => Err(error),
            Err(error) => Err(AravisError::Gone {
                device: self.device.clone(),
                waited: started.elapsed(),
                message: opening_failed(&self.device, error).to_string(),
            }),
        }
    }

    /// Runs `job` on the camera's thread (re-opening it first if needed), waiting up to
    /// `timeout`. A failed call or a frame that did not come tears the session down, so the
    /// camera is re-opened before its next use.
    async fn run<T: Send + 'static>(
        &self,
        state: &mut State,
        timeout: Duration,
        job: impl FnOnce(&mut AravisDevice) -> Result<T, AravisError> + Send + 'static,
    ) -> Result<T, HardwareError> {
        self.ensure_open(state).await?;
        match state.worker.run(job, timeout).await {
            Ok(value) => Ok(value),
            Err(WorkerError::Device(error)) => {
                if matches!(
                    error,
                    AravisError::Call { .. } | AravisError::NoFrame { .. }
                ) {
                    // The camera may have gone away: re-open it before its next use.
                    state.worker.retire();
                }
                Err(match error {
                    AravisError::NoFrame { waited, .. } => HardwareError::CameraTimeout {
                        device: self.describe(),
                        waited,
                    },
                    other => other.into(),
                })
            }
            Err(WorkerError::TimedOut(waited)) => {
                tracing::warn!(camera = %self.device, ?waited, "no answer from the camera's thread; re-opened before its next use");
                Err(HardwareError::CameraTimeout {
                    device: self.describe(),
                    waited,
                })
            }
            Err(error @ WorkerError::Stopped(_)) => Err(opening_failed(&self.device, error).into()),
        }
    }

    fn capture_timeout(&self, exposure_us: u32) -> Duration {
        self.options
            .capture_timeout
            .unwrap_or(Duration::from_secs(2) + Duration::from_micros(exposure_us as u64))
    }

    /// Takes one frame triggered from `source`, waiting up to `timeout` for it, and notes its
    /// trigger instant.
    async fn take(&self, source: Source, timeout: Duration) -> Result<Frame, HardwareError> {
        let options = self.options.clone();
        let mut state = self.state.lock().await;
        // The worker waits a little longer than the frame wait: its own time-out is for a call
        // stuck in the driver.
        let job_timeout = timeout + Duration::from_secs(2);
        let taken = self
            .run(&mut state, job_timeout, move |device| {
                device.take_frame(&options, source, timeout)
            })
            .await?;
        state.sequence = taken.frame.sequence;
        let mut triggered_at = lock_unpoisoned(&self.triggered_at);
        triggered_at.push_back((taken.frame.sequence, taken.triggered_at));
        while triggered_at.len() > REMEMBERED_FRAMES {
            triggered_at.pop_front();
        }
        Ok(taken.frame)
    }
}

/// A worker error outside a job (opening, or a thread that ended) as the camera's error.
fn opening_failed(device: &str, error: WorkerError<AravisError>) -> AravisError {
    match error {
        WorkerError::Device(error) => error,
        WorkerError::TimedOut(waited) => AravisError::Call {
            device: device.into(),
            what: "opening".into(),
            message: format!("no answer within {waited:?}"),
        },
        WorkerError::Stopped(message) => AravisError::Call {
            device: device.into(),
            what: "the camera's thread".into(),
            message,
        },
    }
}

#[async_trait]
impl Camera for AravisCamera {
    fn describe(&self) -> String {
        format!("{SPEC_PREFIX}{} ({})", self.device, self.found.identity)
    }

    fn resolution(&self) -> (u32, u32) {
        (self.found.width, self.found.height)
    }

    fn identity(&self) -> Option<CameraIdentity> {
        Some(self.found.identity.clone())
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        let mut state = self.state.lock().await;
        let used = self
            .run(&mut state, SETTING_TIMEOUT, move |device| {
                device.set_exposure(exposure_us)
            })
            .await?;
        state.exposure_us = used;
        Ok(used)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let map = self.options.gain_raw_map;
        let mut state = self.state.lock().await;
        let used = self
            .run(&mut state, SETTING_TIMEOUT, move |device| {
                device.set_gain(gain, map.as_ref())
            })
            .await?;
        state.gain = used;
        Ok(used)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let exposure_us = self.state.lock().await.exposure_us;
        self.take(Source::Software, self.capture_timeout(exposure_us))
            .await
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
        self.take(Source::Line, timeout).await
    }

    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        lock_unpoisoned(&self.triggered_at)
            .iter()
            .find(|(sequence, _)| *sequence == frame.sequence)
            .map(|&(_, at)| at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pixel::BayerPattern;
    use format::format_name;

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
