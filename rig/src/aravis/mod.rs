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
//!   [`GainMap`]), black level (`BlackLevel`) and gamma (`Gamma`, with `GammaEnable` where the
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
mod ffi;

pub use error::{AravisError, PACKAGE};

use crate::camera::{Camera, CameraIdentity, Frame, GainMap, run_blocking};
use crate::error::HardwareError;
use crate::pixel::{BayerPattern, PixelFormat, to_linear_channels};
use crate::sync::lock_unpoisoned;
use async_trait::async_trait;
use ffi::{ArvCamera, ArvStream, c, library, text};
use std::collections::VecDeque;
use std::ffi::c_void;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The prefix that names an Aravis camera on the command line (`--camera aravis:GV01`).
pub const SPEC_PREFIX: &str = "aravis:";
/// Stream buffers.
const BUFFERS: usize = 4;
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

/// Settings of an Aravis camera.
#[derive(Debug, Clone, PartialEq)]
pub struct AravisOptions {
    /// GenICam pixel format name to force (e.g. `"Mono12"`); `None` negotiates.
    pub pixel_format: Option<String>,
    /// Exposure applied at open, microseconds.
    pub exposure_us: u32,
    /// Gain applied at open (1 = unity).
    pub gain: f32,
    /// How gain maps to an integer `GainRaw` feature; `None`: only unity gain (its minimum).
    pub gain_raw_map: Option<GainMap>,
    /// Black level to set (`BlackLevel`, the camera's units); `None` leaves the camera's.
    pub black_level: Option<f64>,
    /// Gamma to set (`Gamma`; 1 is linear, which photometric stereo wants); `None` leaves it.
    pub gamma: Option<f64>,
    /// Trigger frames from a line wired to the controller's strobe instead of by software.
    pub hardware_trigger: Option<HardwareTrigger>,
    /// How long a capture waits for its frame; `None`: 2 s plus the exposure.
    pub capture_timeout: Option<Duration>,
    /// How long to keep trying to re-open a camera that stopped answering.
    pub reopen_timeout: Duration,
}

impl Default for AravisOptions {
    fn default() -> Self {
        Self {
            pixel_format: None,
            exposure_us: 10_000,
            gain: 1.0,
            gain_raw_map: None,
            black_level: None,
            gamma: None,
            hardware_trigger: None,
            capture_timeout: None,
            reopen_timeout: Duration::from_secs(5),
        }
    }
}

/// The trigger input of a hardware-triggered camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HardwareTrigger {
    /// `TriggerSource`, e.g. `Line0`.
    pub source: String,
    /// `TriggerActivation`, e.g. `RisingEdge`.
    pub activation: String,
}

impl Default for HardwareTrigger {
    fn default() -> Self {
        Self {
            source: "Line0".into(),
            activation: "RisingEdge".into(),
        }
    }
}

fn lib() -> Result<&'static ffi::Aravis, AravisError> {
    library().map_err(AravisError::Library)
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

/// A GenICam pixel format (PFNC code) this backend converts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GenicamFormat {
    /// PFNC code.
    pub code: u32,
    /// SFNC name.
    pub name: &'static str,
    /// How the samples are laid out (GenICam's unpacked mono formats are V4L2's).
    pub layout: PixelFormat,
    /// The colour filter, for Bayer formats.
    pub bayer: Option<BayerPattern>,
}

/// Every format converted, most preferred first: mono deepest first, then Bayer.
pub const FORMATS: [GenicamFormat; 20] = {
    use BayerPattern::*;
    use PixelFormat::{Grey, Y10, Y12, Y16};
    const fn f(
        code: u32,
        name: &'static str,
        layout: PixelFormat,
        bayer: Option<BayerPattern>,
    ) -> GenicamFormat {
        GenicamFormat {
            code,
            name,
            layout,
            bayer,
        }
    }
    [
        f(0x0110_0007, "Mono16", Y16, None),
        f(0x0110_0005, "Mono12", Y12, None),
        f(0x0110_0003, "Mono10", Y10, None),
        f(0x0108_0001, "Mono8", Grey, None),
        f(0x0110_002F, "BayerRG16", Y16, Some(Rggb)),
        f(0x0110_002E, "BayerGR16", Y16, Some(Grbg)),
        f(0x0110_0030, "BayerGB16", Y16, Some(Gbrg)),
        f(0x0110_0031, "BayerBG16", Y16, Some(Bggr)),
        f(0x0110_0011, "BayerRG12", Y12, Some(Rggb)),
        f(0x0110_0010, "BayerGR12", Y12, Some(Grbg)),
        f(0x0110_0012, "BayerGB12", Y12, Some(Gbrg)),
        f(0x0110_0013, "BayerBG12", Y12, Some(Bggr)),
        f(0x0110_000D, "BayerRG10", Y10, Some(Rggb)),
        f(0x0110_000C, "BayerGR10", Y10, Some(Grbg)),
        f(0x0110_000E, "BayerGB10", Y10, Some(Gbrg)),
        f(0x0110_000F, "BayerBG10", Y10, Some(Bggr)),
        f(0x0108_0009, "BayerRG8", Grey, Some(Rggb)),
        f(0x0108_0008, "BayerGR8", Grey, Some(Grbg)),
        f(0x0108_000A, "BayerGB8", Grey, Some(Gbrg)),
        f(0x0108_000B, "BayerBG8", Grey, Some(Bggr)),
    ]
};

/// The preferred convertible format among `offered` (PFNC codes), or the one named `forced`.
pub fn choose_format(offered: &[u32], forced: Option<&str>) -> Option<GenicamFormat> {
    FORMATS
        .into_iter()
        .filter(|f| forced.is_none_or(|name| f.name.eq_ignore_ascii_case(name)))
        .find(|f| offered.contains(&f.code))
}

/// A format's name, or its code in hex when this backend does not know it.
fn format_name(code: u32) -> String {
    FORMATS
        .iter()
        .find(|f| f.code == code)
        .map(|f| f.name.to_string())
        .unwrap_or_else(|| format!("0x{code:08x}"))
}

/// Converts one GenICam buffer to linear 16-bit samples: mono as one channel, Bayer
/// demosaiced to three.
pub fn convert(
    format: GenicamFormat,
    width: u32,
    height: u32,
    data: &[u8],
) -> Result<(u8, Vec<u16>), crate::pixel::ConvertError> {
    to_linear_channels(format.layout, format.bayer, width, height, 0, data)
}

/// Owned Aravis object pointers. Used only under the camera's mutex, one thread at a time.
struct Handles {
    camera: *mut ArvCamera,
    stream: *mut ArvStream,
}

// SAFETY: Aravis camera and stream objects are not tied to the thread that made them; every
// use goes through the `Mutex<State>` below, so no two threads call into one at a time.
unsafe impl Send for Handles {}

impl Handles {
    fn release(&mut self, a: &ffi::Aravis) {
        // SAFETY: both pointers are owned references from arv_camera_new /
        // arv_camera_create_stream (or null), released once and nulled.
        unsafe {
            if !self.camera.is_null() {
                let _ = a.call(|e| (a.camera_stop_acquisition)(self.camera, e));
            }
            if !self.stream.is_null() {
                (a.g_object_unref)(self.stream.cast::<c_void>());
            }
            if !self.camera.is_null() {
                (a.g_object_unref)(self.camera.cast::<c_void>());
            }
        }
        self.camera = std::ptr::null_mut();
        self.stream = std::ptr::null_mut();
    }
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

fn call_err(device: &str, what: impl Into<String>) -> impl FnOnce(String) -> AravisError {
    let (device, what) = (device.to_string(), what.into());
    move |message| AravisError::Call {
        device,
        what,
        message,
    }
}

/// A connected camera's calls, with errors naming it.
struct Session<'a> {
    a: &'static ffi::Aravis,
    camera: *mut ArvCamera,
    device: &'a str,
}

impl Session<'_> {
    fn available(&self, feature: &str) -> bool {
        let name = c(feature);
        // SAFETY: a live camera and a NUL-terminated name.
        self.a
            .call(|e| unsafe {
                (self.a.camera_is_feature_available)(self.camera, name.as_ptr(), e)
            })
            .is_ok_and(|v| v != 0)
    }

    fn set_string(&self, feature: &str, value: &str) -> Result<(), AravisError> {
        let (name, v) = (c(feature), c(value));
        // SAFETY: as above.
        self.a
            .call(|e| unsafe {
                (self.a.camera_set_string)(self.camera, name.as_ptr(), v.as_ptr(), e)
            })
            .map_err(call_err(
                self.device,
                format!("setting {feature} to {value}"),
            ))?;
        let read = self.get_string(feature)?;
        if read != value {
            return Err(AravisError::ControlMismatch {
                device: self.device.into(),
                feature: feature.into(),
                requested: value.into(),
                read_back: read,
            });
        }
        Ok(())
    }

    fn get_string(&self, feature: &str) -> Result<String, AravisError> {
        let name = c(feature);
        // SAFETY: as above; the string is copied at once.
        self.a
            .call(|e| unsafe { text((self.a.camera_get_string)(self.camera, name.as_ptr(), e)) })
            .map(Option::unwrap_or_default)
            .map_err(call_err(self.device, format!("reading {feature}")))
    }

    fn set_float(&self, feature: &str, value: f64, tolerance: f64) -> Result<f64, AravisError> {
        let name = c(feature);
        // SAFETY: as above.
        self.a
            .call(|e| unsafe { (self.a.camera_set_float)(self.camera, name.as_ptr(), value, e) })
            .map_err(call_err(
                self.device,
                format!("setting {feature} to {value}"),
            ))?;
        // SAFETY: as above.
        let read = self
            .a
            .call(|e| unsafe { (self.a.camera_get_float)(self.camera, name.as_ptr(), e) })
            .map_err(call_err(self.device, format!("reading {feature}")))?;
        if (read - value).abs() > tolerance {
            return Err(AravisError::ControlMismatch {
                device: self.device.into(),
                feature: feature.into(),
                requested: value.to_string(),
                read_back: read.to_string(),
            });
        }
        Ok(read)
    }

    fn set_integer(&self, feature: &str, value: i64) -> Result<i64, AravisError> {
        let name = c(feature);
        // SAFETY: as above.
        self.a
            .call(|e| unsafe { (self.a.camera_set_integer)(self.camera, name.as_ptr(), value, e) })
            .map_err(call_err(
                self.device,
                format!("setting {feature} to {value}"),
            ))?;
        // SAFETY: as above.
        let read = self
            .a
            .call(|e| unsafe { (self.a.camera_get_integer)(self.camera, name.as_ptr(), e) })
            .map_err(call_err(self.device, format!("reading {feature}")))?;
        if read != value {
            return Err(AravisError::ControlMismatch {
                device: self.device.into(),
                feature: feature.into(),
                requested: value.to_string(),
                read_back: read.to_string(),
            });
        }
        Ok(read)
    }

    /// Sets the exposure and returns what the camera uses (its own rounding accepted within 2 %
    /// or 20 µs, whichever is more).
    fn set_exposure(&self, exposure_us: u32) -> Result<u32, AravisError> {
        let a = self.a;
        let wanted = exposure_us as f64;
        // SAFETY: a live camera.
        a.call(|e| unsafe { (a.camera_set_exposure_time)(self.camera, wanted, e) })
            .map_err(call_err(
                self.device,
                format!("setting the exposure to {exposure_us} µs"),
            ))?;
        // SAFETY: as above.
        let read = a
            .call(|e| unsafe { (a.camera_get_exposure_time)(self.camera, e) })
            .map_err(call_err(self.device, "reading the exposure"))?;
        if (read - wanted).abs() > (0.02 * wanted).max(20.0) {
            return Err(AravisError::ControlMismatch {
                device: self.device.into(),
                feature: "ExposureTime".into(),
                requested: format!("{exposure_us} µs"),
                read_back: format!("{read} µs"),
            });
        }
        Ok(read.round().max(1.0) as u32)
    }

    /// Sets the gain (1 = unity) and returns it as read back.
    fn set_gain(&self, gain: f32, map: Option<&GainMap>) -> Result<f32, AravisError> {
        if self.available("Gain") {
            let db = 20.0 * (gain.max(1e-6) as f64).log10();
            let read = self.set_float("Gain", db, 0.05)?;
            return Ok(10f64.powf(read / 20.0) as f32);
        }
        if !self.available("GainRaw") {
            return if (gain - 1.0).abs() < 1e-6 {
                Ok(1.0)
            } else {
                Err(AravisError::Unsupported {
                    device: self.device.into(),
                    message: format!(
                        "it has no Gain or GainRaw feature, so gain {gain} cannot be set"
                    ),
                })
            };
        }
        let name = c("GainRaw");
        let (mut min, mut max) = (0i64, 0i64);
        // SAFETY: a live camera, a NUL-terminated name and two out-pointers.
        self.a
            .call(|e| unsafe {
                (self.a.camera_get_integer_bounds)(
                    self.camera,
                    name.as_ptr(),
                    &mut min,
                    &mut max,
                    e,
                )
            })
            .map_err(call_err(self.device, "reading the bounds of GainRaw"))?;
        let raw = match map {
            Some(map) => map.raw_at_unity + ((gain as f64 - 1.0) * map.raw_per_unit).round() as i64,
            None if (gain - 1.0).abs() < 1e-6 => min,
            None => {
                return Err(AravisError::Unsupported {
                    device: self.device.into(),
                    message: format!(
                        "gain {gain} needs a raw gain map: GainRaw's units are the camera's own"
                    ),
                });
            }
        };
        // Not every camera (nor Aravis) refuses a value beyond a feature's bounds.
        if !(min..=max).contains(&raw) {
            return Err(AravisError::Unsupported {
                device: self.device.into(),
                message: format!("gain {gain} is GainRaw {raw}, outside its range {min}..={max}"),
            });
        }
        let read = self.set_integer("GainRaw", raw)?;
        Ok(match map {
            Some(map) => (1.0 + (read - map.raw_at_unity) as f64 / map.raw_per_unit) as f32,
            None => 1.0,
        })
    }
}

/// What [`open_device`] returns.
struct Opened {
    handles: Handles,
    identity: CameraIdentity,
    format: GenicamFormat,
    width: u32,
    height: u32,
    payload: usize,
    exposure_us: u32,
    gain: f32,
}

/// Opens the camera `id`, negotiates its format, locks its controls, arms its software trigger
/// and starts streaming.
fn open_device(id: &str, options: &AravisOptions) -> Result<Opened, AravisError> {
    let a = lib()?;
    let name = c(id);
    // SAFETY: a NUL-terminated device id; the result is an owned reference or null with an error.
    let camera = a
        .call(|e| unsafe { (a.camera_new)(name.as_ptr(), e) })
        .map_err(call_err(id, "opening"))?;
    if camera.is_null() {
        return Err(AravisError::Call {
            device: id.into(),
            what: "opening".into(),
            message: "arv_camera_new returned no camera".into(),
        });
    }
    let mut handles = Handles {
        camera,
        stream: std::ptr::null_mut(),
    };
    match configure(a, &mut handles, id, options) {
        Ok(opened) => Ok(opened),
        Err(e) => {
            handles.release(a);
            Err(e)
        }
    }
}

/// Takes a connected camera into service: reads its identity, negotiates the pixel format,
/// locks the controls, arms the software trigger and starts streaming. Each step names the
/// camera in its errors.
fn configure(
    a: &'static ffi::Aravis,
    handles: &mut Handles,
    id: &str,
    options: &AravisOptions,
) -> Result<Opened, AravisError> {
    let s = Session {
        a,
        camera: handles.camera,
        device: id,
    };
    let identity = read_identity(&s);
    let (format, width, height) = negotiate_format(&s, options)?;
    let (exposure_us, gain) = lock_controls(&s, options)?;
    arm_software_trigger(&s)?;
    let payload = start_stream(&s, handles)?;
    Ok(Opened {
        handles: Handles {
            camera: handles.camera,
            stream: handles.stream,
        },
        identity,
        format,
        width,
        height,
        payload,
        exposure_us,
        gain,
    })
}

/// Vendor, model and serial (the device id where the camera reports no serial).
fn read_identity(s: &Session<'_>) -> CameraIdentity {
    let (a, camera) = (s.a, s.camera);
    // SAFETY (every call): `camera` is a live camera; returned strings are copied at once.
    CameraIdentity {
        backend: "aravis".into(),
        vendor: a
            .call(|e| unsafe { text((a.camera_get_vendor_name)(camera, e)) })
            .ok()
            .flatten()
            .unwrap_or_default(),
        model: a
            .call(|e| unsafe { text((a.camera_get_model_name)(camera, e)) })
            .ok()
            .flatten()
            .unwrap_or_default(),
        serial: a
            .call(|e| unsafe { text((a.camera_get_device_serial_number)(camera, e)) })
            .ok()
            .flatten()
            .filter(|s| !s.is_empty())
            .or_else(|| {
                a.call(|e| unsafe { text((a.camera_get_device_id)(camera, e)) })
                    .ok()
                    .flatten()
            })
            .unwrap_or_default(),
        focus: None,
    }
}

/// Chooses and sets the pixel format (read back), and reads the region: the format with the
/// frame size.
fn negotiate_format(
    s: &Session<'_>,
    options: &AravisOptions,
) -> Result<(GenicamFormat, u32, u32), AravisError> {
    let (a, camera, id) = (s.a, s.camera, s.device);
    // SAFETY (every block below): `camera` is a live camera; out-pointers point at locals; the
    // format array is freed with g_free.
    let mut n = 0u32;
    let codes = a
        .call(|e| unsafe { (a.camera_dup_available_pixel_formats)(camera, &mut n, e) })
        .map_err(call_err(id, "listing the pixel formats"))?;
    let offered: Vec<u32> = if codes.is_null() {
        Vec::new()
    } else {
        let list = unsafe { std::slice::from_raw_parts(codes, n as usize) }
            .iter()
            .map(|&v| v as u32)
            .collect();
        unsafe { (a.g_free)(codes.cast::<c_void>()) };
        list
    };
    let format = choose_format(&offered, options.pixel_format.as_deref()).ok_or_else(|| {
        AravisError::NoUsableFormat {
            device: id.into(),
            forced: options.pixel_format.clone(),
            offered: offered.iter().map(|&c| format_name(c)).collect(),
        }
    })?;
    a.call(|e| unsafe { (a.camera_set_pixel_format)(camera, format.code, e) })
        .map_err(call_err(
            id,
            format!("setting the pixel format to {}", format.name),
        ))?;
    let read = a
        .call(|e| unsafe { (a.camera_get_pixel_format)(camera, e) })
        .map_err(call_err(id, "reading the pixel format"))?;
    if read != format.code {
        return Err(AravisError::ControlMismatch {
            device: id.into(),
            feature: "PixelFormat".into(),
            requested: format.name.into(),
            read_back: format_name(read),
        });
    }
    let (mut x, mut y, mut w, mut h) = (0, 0, 0, 0);
    a.call(|e| unsafe { (a.camera_get_region)(camera, &mut x, &mut y, &mut w, &mut h, e) })
        .map_err(call_err(id, "reading the region"))?;
    if w <= 0 || h <= 0 {
        return Err(AravisError::Unsupported {
            device: id.into(),
            message: format!("it reports a {w}×{h} region"),
        });
    }
    Ok((format, w as u32, h as u32))
}

/// Switches the automatic modes off, then sets exposure, gain, black level and gamma, each
/// read back; returns the exposure and gain in use.
fn lock_controls(s: &Session<'_>, options: &AravisOptions) -> Result<(u32, f32), AravisError> {
    let (a, camera, id) = (s.a, s.camera, s.device);
    // SAFETY (every block below): `camera` is a live camera and names are NUL-terminated.
    if s.available("ExposureAuto") {
        a.call(|e| unsafe { (a.camera_set_exposure_time_auto)(camera, ffi::AUTO_OFF, e) })
            .map_err(call_err(id, "switching ExposureAuto off"))?;
        s.set_string("ExposureAuto", "Off")?;
    }
    if s.available("GainAuto") {
        a.call(|e| unsafe { (a.camera_set_gain_auto)(camera, ffi::AUTO_OFF, e) })
            .map_err(call_err(id, "switching GainAuto off"))?;
        s.set_string("GainAuto", "Off")?;
    }
    if s.available("BlackLevelAuto") {
        s.set_string("BlackLevelAuto", "Off")?;
    }
    if s.available("BalanceWhiteAuto") {
        s.set_string("BalanceWhiteAuto", "Off")?;
    }
    let exposure_us = s.set_exposure(options.exposure_us)?;
    let gain = s.set_gain(options.gain, options.gain_raw_map.as_ref())?;
    if let Some(level) = options.black_level {
        if !s.available("BlackLevel") {
            return Err(AravisError::Unsupported {
                device: id.into(),
                message: "it has no BlackLevel feature".into(),
            });
        }
        s.set_float("BlackLevel", level, 0.5)?;
    }
    if let Some(gamma) = options.gamma {
        if s.available("GammaEnable") {
            let enable = c("GammaEnable");
            a.call(|e| unsafe { (a.camera_set_boolean)(camera, enable.as_ptr(), 1, e) })
                .map_err(call_err(id, "enabling Gamma"))?;
        }
        if !s.available("Gamma") {
            return Err(AravisError::Unsupported {
                device: id.into(),
                message: "it has no Gamma feature".into(),
            });
        }
        s.set_float("Gamma", gamma, 1e-3)?;
    }
    Ok((exposure_us, gain))
}

/// Triggers every frame: continuous acquisition, each frame started by a trigger (software
/// until a capture arms the line).
fn arm_software_trigger(s: &Session<'_>) -> Result<(), AravisError> {
    let (a, camera, id) = (s.a, s.camera, s.device);
    // SAFETY: `camera` is a live camera.
    a.call(|e| unsafe {
        (a.camera_set_acquisition_mode)(camera, ffi::ACQUISITION_MODE_CONTINUOUS, e)
    })
    .map_err(call_err(id, "setting AcquisitionMode to Continuous"))?;
    if !s.available("TriggerMode") {
        return Err(AravisError::Unsupported {
            device: id.into(),
            message: "it has no TriggerMode: this backend triggers every frame".into(),
        });
    }
    s.set_string("TriggerSelector", "FrameStart")?;
    s.set_string("TriggerMode", "On")?;
    s.set_string("TriggerSource", "Software")?;
    Ok(())
}

/// Creates the stream with its buffers (kept in `handles`, which release it on failure) and
/// starts the acquisition; returns the payload size of a frame.
fn start_stream(s: &Session<'_>, handles: &mut Handles) -> Result<usize, AravisError> {
    let (a, camera, id) = (s.a, s.camera, s.device);
    // SAFETY (every block below): `camera` is a live camera; the stream is owned by `handles`.
    let payload = a
        .call(|e| unsafe { (a.camera_get_payload)(camera, e) })
        .map_err(call_err(id, "reading the payload size"))? as usize;
    let stream = a
        .call(|e| unsafe {
            (a.camera_create_stream)(camera, std::ptr::null_mut(), std::ptr::null_mut(), e)
        })
        .map_err(call_err(id, "creating the stream"))?;
    if stream.is_null() {
        return Err(AravisError::Call {
            device: id.into(),
            what: "creating the stream".into(),
            message: "no stream".into(),
        });
    }
    handles.stream = stream;
    for _ in 0..BUFFERS {
        // SAFETY: a new buffer of the payload size, handed to the stream, which owns it.
        unsafe { (a.stream_push_buffer)(stream, (a.buffer_new)(payload, std::ptr::null_mut())) };
    }
    a.call(|e| unsafe { (a.camera_start_acquisition)(camera, e) })
        .map_err(call_err(id, "starting the acquisition"))?;
    Ok(payload)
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
