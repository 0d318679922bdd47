//! A connected camera's Aravis objects ([`Handles`]) and its GenICam feature calls
//! ([`Session`]: set and read back strings, floats, integers, exposure and gain), each error
//! naming the camera.

use super::error::AravisError;
use super::ffi::{self, ArvCamera, ArvStream, c, library, text};
use crate::camera::GainMap;
use std::ffi::c_void;

pub(super) fn lib() -> Result<&'static ffi::Aravis, AravisError> {
    library().map_err(AravisError::Library)
}

/// Owned Aravis object pointers. Not `Send`: they live on the camera's worker thread, the
/// one that opened them, and no other thread calls into them.
pub(super) struct Handles {
    pub(super) camera: *mut ArvCamera,
    pub(super) stream: *mut ArvStream,
}

impl Handles {
    pub(super) fn release(&mut self, a: &ffi::Aravis) {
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

pub(super) fn call_err(
    device: &str,
    what: impl Into<String>,
) -> impl FnOnce(String) -> AravisError {
    let (device, what) = (device.to_string(), what.into());
    move |message| AravisError::Call {
        device,
        what,
        message,
    }
}

/// A connected camera's calls, with errors naming it.
pub(super) struct Session<'a> {
    pub(super) a: &'static ffi::Aravis,
    pub(super) camera: *mut ArvCamera,
    pub(super) device: &'a str,
}

impl Session<'_> {
    pub(super) fn available(&self, feature: &str) -> bool {
        let name = c(feature);
        // SAFETY: a live camera and a NUL-terminated name.
        self.a
            .call(|e| unsafe {
                (self.a.camera_is_feature_available)(self.camera, name.as_ptr(), e)
            })
            .is_ok_and(|v| v != 0)
    }

    pub(super) fn set_string(&self, feature: &str, value: &str) -> Result<(), AravisError> {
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

    pub(super) fn get_string(&self, feature: &str) -> Result<String, AravisError> {
        let name = c(feature);
        // SAFETY: as above; the string is copied at once.
        self.a
            .call(|e| unsafe { text((self.a.camera_get_string)(self.camera, name.as_ptr(), e)) })
            .map(Option::unwrap_or_default)
            .map_err(call_err(self.device, format!("reading {feature}")))
    }

    pub(super) fn set_float(
        &self,
        feature: &str,
        value: f64,
        tolerance: f64,
    ) -> Result<f64, AravisError> {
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

    pub(super) fn set_integer(&self, feature: &str, value: i64) -> Result<i64, AravisError> {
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
    pub(super) fn set_exposure(&self, exposure_us: u32) -> Result<u32, AravisError> {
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
    pub(super) fn set_gain(&self, gain: f32, map: Option<&GainMap>) -> Result<f32, AravisError> {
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
