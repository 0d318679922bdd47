//! Opening a GenICam camera and taking it into service: identity, pixel format, locked
//! controls, the software trigger, and the stream with its buffers.

use super::error::AravisError;
use super::features::{Handles, Session, call_err, lib};
use super::ffi::{self, c, text};
use super::format::{GenicamFormat, choose_format, format_name};
use super::options::AravisOptions;
use crate::camera::CameraIdentity;
use std::ffi::c_void;

/// Stream buffers.
const BUFFERS: usize = 4;

/// What [`open_device`] returns: the camera's objects and what was found.
pub(super) struct Opened {
    pub(super) handles: Handles,
    pub(super) found: Found,
}

/// What opening found, for the async side: the camera as it must stay across re-opens.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Found {
    pub(super) identity: CameraIdentity,
    pub(super) format: GenicamFormat,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) exposure_us: u32,
    pub(super) gain: f32,
}

/// Opens the camera `id`, negotiates its format, locks its controls, arms its software trigger
/// and starts streaming.
pub(super) fn open_device(id: &str, options: &AravisOptions) -> Result<Opened, AravisError> {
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
    start_stream(&s, handles)?;
    Ok(Opened {
        handles: Handles {
            camera: handles.camera,
            stream: handles.stream,
        },
        found: Found {
            identity,
            format,
            width,
            height,
            exposure_us,
            gain,
        },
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
/// starts the acquisition.
fn start_stream(s: &Session<'_>, handles: &mut Handles) -> Result<(), AravisError> {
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
    Ok(())
}
