//! Driving exposure and gain through nokhwa, per nokhwa backend: leaving automatic mode, the
//! units of each control, and setting every value with a verified read-back.

use super::device::Device;
use super::error::NokhwaCameraError;
use crate::camera::GainMap;
use nokhwa::utils::{
    ApiBackend, CameraControl, ControlValueDescription, ControlValueSetter, KnownCameraControl,
    KnownCameraControlFlag,
};

/// V4L2 control ids (linux/v4l2-controls.h) that nokhwa reaches only as
/// [`KnownCameraControl::Other`]: its `Exposure` is `V4L2_CID_EXPOSURE`, which UVC webcams lack.
pub(super) const V4L2_CID_EXPOSURE_AUTO: u128 = 0x009a_0901;
pub(super) const V4L2_CID_EXPOSURE_ABSOLUTE: u128 = 0x009a_0902;
pub(super) const V4L2_CID_AUTOGAIN: u128 = 0x0098_0912;
/// `V4L2_EXPOSURE_MANUAL`, the `auto_exposure` menu entry for manual exposure.
pub(super) const V4L2_EXPOSURE_MANUAL: i64 = 1;
/// Units of `exposure_time_absolute`, microseconds.
pub(super) const V4L2_EXPOSURE_UNIT_US: f64 = 100.0;

/// How a setting leaves automatic mode on one backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum ModeSwitch {
    /// A separate control selects the mode (V4L2's `auto_exposure` menu, `gain_automatic`);
    /// `manual` is its value for manual mode. A camera without it has no automatic mode.
    Separate {
        control: KnownCameraControl,
        name: &'static str,
        manual: ControlValueSetter,
    },
    /// The mode is a flag of the control itself (Media Foundation's Automatic/Manual), which
    /// nokhwa keeps as it is when setting the value: only the read-back flag tells.
    Flag,
}

/// How one setting (exposure or gain) is driven on one backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Setting {
    pub control: KnownCameraControl,
    pub name: &'static str,
    pub unit: &'static str,
    pub mode: ModeSwitch,
}

/// Units of a backend's exposure control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ExposureUnits {
    /// V4L2 `exposure_time_absolute`: 100 µs.
    HundredMicroseconds,
    /// Media Foundation / DirectShow `CameraControl_Exposure`: log2 of seconds.
    Log2Seconds,
}

impl ExposureUnits {
    fn name(self) -> &'static str {
        match self {
            ExposureUnits::HundredMicroseconds => "×100 µs",
            ExposureUnits::Log2Seconds => "log2 s",
        }
    }

    /// The raw control value nearest to `exposure_us` (`None` for zero in log units).
    pub(crate) fn to_raw(self, exposure_us: u32) -> Option<i64> {
        match self {
            ExposureUnits::HundredMicroseconds => {
                Some((exposure_us as f64 / V4L2_EXPOSURE_UNIT_US).round() as i64)
            }
            ExposureUnits::Log2Seconds => {
                (exposure_us > 0).then(|| (exposure_us as f64 * 1e-6).log2().round() as i64)
            }
        }
    }

    /// The exposure, microseconds, of a raw control value.
    pub(crate) fn to_us(self, raw: i64) -> u32 {
        let us = match self {
            ExposureUnits::HundredMicroseconds => raw as f64 * V4L2_EXPOSURE_UNIT_US,
            ExposureUnits::Log2Seconds => 2f64.powf(raw as f64) * 1e6,
        };
        us.round().clamp(0.0, u32::MAX as f64) as u32
    }
}

/// How exposure and gain are driven on one nokhwa backend.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ControlProfile {
    /// `None`: nokhwa offers no manual exposure time on this backend.
    pub exposure: Option<(Setting, ExposureUnits)>,
    /// `None`: nokhwa offers no gain control on this backend.
    pub gain: Option<Setting>,
}

/// The profile of a backend.
pub(crate) fn control_profile(backend: ApiBackend) -> ControlProfile {
    match backend {
        ApiBackend::Video4Linux => ControlProfile {
            exposure: Some((
                Setting {
                    control: KnownCameraControl::Other(V4L2_CID_EXPOSURE_ABSOLUTE),
                    name: "exposure_time_absolute",
                    unit: ExposureUnits::HundredMicroseconds.name(),
                    mode: ModeSwitch::Separate {
                        control: KnownCameraControl::Other(V4L2_CID_EXPOSURE_AUTO),
                        name: "auto_exposure",
                        manual: ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL),
                    },
                },
                ExposureUnits::HundredMicroseconds,
            )),
            gain: Some(Setting {
                control: KnownCameraControl::Gain,
                name: "gain",
                unit: "raw",
                mode: ModeSwitch::Separate {
                    control: KnownCameraControl::Other(V4L2_CID_AUTOGAIN),
                    name: "gain_automatic",
                    manual: ControlValueSetter::Boolean(false),
                },
            }),
        },
        ApiBackend::MediaFoundation => ControlProfile {
            exposure: Some((
                Setting {
                    control: KnownCameraControl::Exposure,
                    name: "exposure",
                    unit: ExposureUnits::Log2Seconds.name(),
                    mode: ModeSwitch::Flag,
                },
                ExposureUnits::Log2Seconds,
            )),
            gain: Some(Setting {
                control: KnownCameraControl::Gain,
                name: "gain",
                unit: "raw",
                mode: ModeSwitch::Flag,
            }),
        },
        // AVFoundation's exposure through nokhwa is a mode menu and an ISO/duration pair it
        // sets only in "custom" mode, not a value to verify; other backends are not built.
        _ => ControlProfile {
            exposure: None,
            gain: None,
        },
    }
}

pub(super) fn backend_name(backend: ApiBackend) -> String {
    format!("{backend:?}")
}

fn describe_value(value: &ControlValueSetter) -> String {
    match value {
        ControlValueSetter::Integer(v) | ControlValueSetter::EnumValue(v) => v.to_string(),
        ControlValueSetter::Boolean(b) => b.to_string(),
        other => other.to_string(),
    }
}

/// The integer a control reads, if it is an integer control.
fn integer_value(control: &CameraControl) -> Option<i64> {
    match control.value() {
        ControlValueSetter::Integer(v) | ControlValueSetter::EnumValue(v) => Some(v),
        ControlValueSetter::Boolean(b) => Some(b as i64),
        _ => None,
    }
}

/// Whether an automatic mode owns the control: the Automatic flag (Media Foundation), or the
/// control inactive (V4L2 marks the manual value inactive while an auto mode is on).
fn automatic_mode(control: &CameraControl) -> Option<&'static str> {
    if control.flag().contains(&KnownCameraControlFlag::Automatic) {
        Some("automatic mode")
    } else if !control.active() {
        Some("inactive (an automatic mode owns it)")
    } else {
        None
    }
}

/// Leaves automatic mode through a separate mode control, verified by reading it back.
fn switch_to_manual(
    device: &mut dyn Device,
    camera: &str,
    setting: &Setting,
) -> Result<(), NokhwaCameraError> {
    let ModeSwitch::Separate {
        control,
        name,
        manual,
    } = &setting.mode
    else {
        return Ok(());
    };
    let Ok(current) = device.control(*control) else {
        // No mode control: the camera has no automatic mode for this setting.
        return Ok(());
    };
    if current.value() == *manual {
        return Ok(());
    }
    let set = device.set_control(*control, manual.clone());
    let read = device
        .control(*control)
        .map_err(|e| NokhwaCameraError::Control {
            camera: camera.to_string(),
            control: name,
            operation: "read back",
            message: e.to_string(),
        })?;
    if read.value() != *manual {
        return Err(NokhwaCameraError::ControlStaysAutomatic {
            camera: camera.to_string(),
            control: name,
            requested: format!("{} (manual)", describe_value(manual)),
            read: match set {
                Ok(()) => describe_value(&read.value()),
                Err(e) => format!("{} (setting it failed: {e})", describe_value(&read.value())),
            },
        });
    }
    Ok(())
}

/// Puts `setting` in manual mode, sets it to `raw`, and reads it back; refuses a value outside
/// the control's range (before writing), a control still owned by an automatic mode, and a
/// read-back off by a step or more. Returns the value read back.
pub(crate) fn set_verified(
    device: &mut dyn Device,
    camera: &str,
    setting: &Setting,
    raw: i64,
) -> Result<i64, NokhwaCameraError> {
    switch_to_manual(device, camera, setting)?;
    let info = device
        .control(setting.control)
        .map_err(|e| NokhwaCameraError::ControlMissing {
            camera: camera.to_string(),
            backend: backend_name(device.backend()),
            control: setting.name,
            reason: e.to_string(),
        })?;
    let control_error = |operation: &'static str, message: String| NokhwaCameraError::Control {
        camera: camera.to_string(),
        control: setting.name,
        operation,
        message,
    };
    let step = match info.description() {
        ControlValueDescription::IntegerRange { min, max, step, .. } => {
            if raw < *min || raw > *max {
                return Err(NokhwaCameraError::ControlOutOfRange {
                    camera: camera.to_string(),
                    control: setting.name,
                    asked: raw,
                    unit: setting.unit,
                    min: *min,
                    max: *max,
                });
            }
            *step
        }
        ControlValueDescription::Integer { step, .. } => *step,
        other => {
            return Err(control_error(
                "set",
                format!("it is not an integer control ({other:?})"),
            ));
        }
    };
    let set = device.set_control(setting.control, ControlValueSetter::Integer(raw));
    let read_control = device
        .control(setting.control)
        .map_err(|e| control_error("read back", e.to_string()))?;
    if let Some(mode) = automatic_mode(&read_control) {
        return Err(NokhwaCameraError::ControlStaysAutomatic {
            camera: camera.to_string(),
            control: setting.name,
            requested: format!("{raw} {} (manual)", setting.unit),
            read: mode.to_string(),
        });
    }
    let read = integer_value(&read_control)
        .ok_or_else(|| control_error("read back", format!("{:?}", read_control.value())))?;
    // A camera may round to its step; anything further off is not what was asked.
    if read.abs_diff(raw) >= step.unsigned_abs().max(1) {
        return Err(NokhwaCameraError::ControlMismatch {
            camera: camera.to_string(),
            control: setting.name,
            asked: raw,
            read,
            unit: setting.unit,
        });
    }
    if let Err(error) = set {
        // The value is in place all the same (nokhwa reports some read-back quirks as errors).
        tracing::debug!(camera, control = setting.name, %error, "set reported an error, but the value reads back");
    }
    tracing::debug!(camera, control = setting.name, raw, read, "control set");
    Ok(read)
}

/// Sets the exposure; returns the exposure read back, microseconds.
pub(crate) fn apply_exposure(
    device: &mut dyn Device,
    camera: &str,
    exposure_us: u32,
) -> Result<u32, NokhwaCameraError> {
    let backend = device.backend();
    let Some((setting, units)) = control_profile(backend).exposure else {
        return Err(NokhwaCameraError::ControlMissing {
            camera: camera.to_string(),
            backend: backend_name(backend),
            control: "exposure",
            reason: "nokhwa offers no manual exposure time on this backend".to_string(),
        });
    };
    let raw = units
        .to_raw(exposure_us)
        .ok_or(NokhwaCameraError::ExposureUnrepresentable {
            camera: camera.to_string(),
            exposure_us,
            unit: units.name(),
        })?;
    let read = set_verified(device, camera, &setting, raw)?;
    Ok(units.to_us(read))
}

/// Sets the gain (1 = unity); returns the gain read back.
pub(crate) fn apply_gain(
    device: &mut dyn Device,
    camera: &str,
    gain: f32,
    map: Option<&GainMap>,
) -> Result<f32, NokhwaCameraError> {
    let unmapped = || NokhwaCameraError::GainUnmapped {
        camera: camera.to_string(),
        gain,
    };
    let Some(setting) = control_profile(device.backend()).gain else {
        return if gain == 1.0 {
            Ok(1.0)
        } else {
            Err(unmapped())
        };
    };
    let info = match device.control(setting.control) {
        Ok(info) => info,
        // No gain control: the camera has unity gain only.
        Err(_) if gain == 1.0 => return Ok(1.0),
        Err(e) => {
            return Err(NokhwaCameraError::ControlMissing {
                camera: camera.to_string(),
                backend: backend_name(device.backend()),
                control: setting.name,
                reason: e.to_string(),
            });
        }
    };
    let raw = match map {
        Some(map) if gain.is_finite() => {
            map.raw_at_unity + ((gain as f64 - 1.0) * map.raw_per_unit).round() as i64
        }
        // Without a mapping, unity is taken as the control's minimum.
        None if gain == 1.0 => match info.description() {
            ControlValueDescription::IntegerRange { min, .. } => *min,
            _ => return Err(unmapped()),
        },
        _ => return Err(unmapped()),
    };
    let read = set_verified(device, camera, &setting, raw)?;
    Ok(match map {
        Some(map) if map.raw_per_unit != 0.0 => {
            (1.0 + (read - map.raw_at_unity) as f64 / map.raw_per_unit) as f32
        }
        // Verified against the unity value within a step.
        _ => 1.0,
    })
}
