//! Camera controls and the read-back policy: every value set is read back, and a camera that
//! reports anything else than what was asked (beyond the control's step) is refused, since a
//! camera that silently keeps auto-exposure would ruin a scan.
//!
//! The policy runs on the small [`Controls`] trait, so it is tested with fakes; the real device
//! implements it in [`DeviceControls`].

use super::error::V4l2Error;
use crate::camera::GainMap;
use std::collections::HashMap;
use std::io;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use v4l::control::{Control, Flags, Value};
use v4l::v4l_sys;

/// A V4L2 control this backend drives, with the name `v4l2-ctl -l` shows for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Ctrl {
    pub id: u32,
    pub name: &'static str,
}

pub(crate) const EXPOSURE_AUTO: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_EXPOSURE_AUTO,
    name: "auto_exposure",
};
pub(crate) const EXPOSURE_AUTO_PRIORITY: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_EXPOSURE_AUTO_PRIORITY,
    name: "exposure_dynamic_framerate",
};
pub(crate) const EXPOSURE_ABSOLUTE: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_EXPOSURE_ABSOLUTE,
    name: "exposure_time_absolute",
};
/// `V4L2_CID_EXPOSURE`: exposure in lines of the sensor (CSI sensor drivers).
pub(crate) const EXPOSURE_LINES: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_EXPOSURE,
    name: "exposure",
};
pub(crate) const AUTOGAIN: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_AUTOGAIN,
    name: "gain_automatic",
};
pub(crate) const GAIN: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_GAIN,
    name: "gain",
};
pub(crate) const ANALOGUE_GAIN: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_ANALOGUE_GAIN,
    name: "analogue_gain",
};
pub(crate) const AUTO_WHITE_BALANCE: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_AUTO_WHITE_BALANCE,
    name: "white_balance_automatic",
};
pub(crate) const WHITE_BALANCE_TEMPERATURE: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_WHITE_BALANCE_TEMPERATURE,
    name: "white_balance_temperature",
};
pub(crate) const FOCUS_AUTO: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_FOCUS_AUTO,
    name: "focus_automatic_continuous",
};
pub(crate) const FOCUS_ABSOLUTE: Ctrl = Ctrl {
    id: v4l_sys::V4L2_CID_FOCUS_ABSOLUTE,
    name: "focus_absolute",
};

/// `V4L2_EXPOSURE_MANUAL`, the value of [`EXPOSURE_AUTO`] for manual exposure.
const EXPOSURE_MANUAL: i64 = v4l_sys::v4l2_exposure_auto_type_V4L2_EXPOSURE_MANUAL as i64;

/// Units of [`EXPOSURE_ABSOLUTE`], microseconds.
pub(crate) const EXPOSURE_UNIT_US: u32 = 100;

/// Range of a control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ControlInfo {
    pub min: i64,
    pub max: i64,
    pub step: u64,
    pub default: i64,
}

/// What the policy needs of a device's controls.
pub(crate) trait Controls {
    /// Sets a control.
    fn set(&mut self, id: u32, value: i64) -> io::Result<()>;
    /// Reads a control's current value.
    fn get(&self, id: u32) -> io::Result<i64>;
    /// The control's range, or `None` if the device lacks it (or has it disabled).
    fn query(&self, id: u32) -> Option<ControlInfo>;
}

/// Sets `ctrl` to `value` and reads it back; refuses a value outside the control's range
/// (before writing) and a read-back that differs from `value` by a step or more. Returns the
/// value read back.
pub(crate) fn set_verified(
    controls: &mut dyn Controls,
    device: &str,
    ctrl: Ctrl,
    value: i64,
) -> Result<i64, V4l2Error> {
    let info = controls.query(ctrl.id).ok_or(V4l2Error::ControlMissing {
        device: device.to_string(),
        control: ctrl.name,
    })?;
    if value < info.min || value > info.max {
        return Err(V4l2Error::ControlOutOfRange {
            device: device.to_string(),
            control: ctrl.name,
            asked: value,
            min: info.min,
            max: info.max,
        });
    }
    let failed = |operation: &'static str| {
        move |source| V4l2Error::Control {
            device: device.to_string(),
            control: ctrl.name,
            operation,
            source,
        }
    };
    controls.set(ctrl.id, value).map_err(failed("set"))?;
    let read = controls.get(ctrl.id).map_err(failed("read back"))?;
    // A driver may round to its step; anything further off is not what was asked.
    if read.abs_diff(value) >= info.step.max(1) {
        return Err(V4l2Error::ControlMismatch {
            device: device.to_string(),
            control: ctrl.name,
            asked: value,
            read,
        });
    }
    tracing::debug!(device, control = ctrl.name, value, read, "control set");
    Ok(read)
}

/// The exposure control a device is driven through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ExposureControl {
    /// `exposure_time_absolute`, in units of 100 µs (UVC cameras).
    Absolute,
    /// `exposure`, in lines of the sensor, each `line_us` long (CSI sensor drivers).
    Lines {
        /// Duration of one line, microseconds (line length ÷ pixel rate).
        line_us: f64,
    },
}

impl ExposureControl {
    /// The control written.
    pub(crate) fn ctrl(self) -> Ctrl {
        match self {
            ExposureControl::Absolute => EXPOSURE_ABSOLUTE,
            ExposureControl::Lines { .. } => EXPOSURE_LINES,
        }
    }

    /// The raw control value of an exposure in microseconds (the nearest unit or line, at
    /// least one line).
    pub(crate) fn to_raw(self, exposure_us: u32) -> i64 {
        match self {
            ExposureControl::Absolute => exposure_to_raw(exposure_us),
            ExposureControl::Lines { line_us } => {
                ((exposure_us as f64 / line_us).round() as i64).max(1)
            }
        }
    }

    /// The exposure in microseconds of a raw control value.
    pub(crate) fn to_us(self, raw: i64) -> u32 {
        match self {
            ExposureControl::Absolute => raw_to_exposure(raw),
            ExposureControl::Lines { line_us } => {
                (raw.max(0) as f64 * line_us).round().min(u32::MAX as f64) as u32
            }
        }
    }
}

/// The exposure control of a device: `exposure_time_absolute` where it has one, else
/// `exposure` in lines where the line time is known; `None` when neither applies.
pub(crate) fn exposure_control(
    controls: &dyn Controls,
    line_time: Option<std::time::Duration>,
) -> Option<ExposureControl> {
    if controls.query(EXPOSURE_ABSOLUTE.id).is_some() {
        return Some(ExposureControl::Absolute);
    }
    let line_us = line_time?.as_secs_f64() * 1e6;
    (controls.query(EXPOSURE_LINES.id).is_some() && line_us > 0.0)
        .then_some(ExposureControl::Lines { line_us })
}

/// The raw exposure control value of an exposure in microseconds (rounded to the nearest unit).
pub(crate) fn exposure_to_raw(exposure_us: u32) -> i64 {
    ((exposure_us as i64) + (EXPOSURE_UNIT_US as i64) / 2) / EXPOSURE_UNIT_US as i64
}

/// The exposure in microseconds of a raw exposure control value.
pub(crate) fn raw_to_exposure(raw: i64) -> u32 {
    (raw.max(0) as u64)
        .saturating_mul(EXPOSURE_UNIT_US as u64)
        .min(u32::MAX as u64) as u32
}

/// The gain control a device has: the user-class gain, else the sensor's analogue gain.
pub(crate) fn gain_control(controls: &dyn Controls) -> Option<(Ctrl, ControlInfo)> {
    [GAIN, ANALOGUE_GAIN]
        .into_iter()
        .find_map(|ctrl| controls.query(ctrl.id).map(|info| (ctrl, info)))
}

/// The raw gain control value of a gain (1 = unity). Without a mapping, only unity is known: it
/// is taken as the control's minimum.
pub(crate) fn gain_to_raw(
    device: &str,
    gain: f32,
    map: Option<&GainMap>,
    info: &ControlInfo,
) -> Result<i64, V4l2Error> {
    match map {
        Some(map) if gain.is_finite() => {
            Ok(map.raw_at_unity + ((gain as f64 - 1.0) * map.raw_per_unit).round() as i64)
        }
        None if gain == 1.0 => Ok(info.min),
        _ => Err(V4l2Error::GainUnmapped {
            device: device.to_string(),
            gain,
        }),
    }
}

/// The gain of a raw gain control value (the inverse of [`gain_to_raw`]).
pub(crate) fn raw_to_gain(raw: i64, map: Option<&GainMap>) -> f32 {
    match map {
        Some(map) if map.raw_per_unit != 0.0 => {
            (1.0 + (raw - map.raw_at_unity) as f64 / map.raw_per_unit) as f32
        }
        // Verified against the unity value within a step.
        _ => 1.0,
    }
}

/// What to apply when a device is opened.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ControlPlan {
    /// Exposure, microseconds.
    pub exposure_us: u32,
    /// Duration of one sensor line, for a device that has exposure only in lines.
    pub line_time: Option<std::time::Duration>,
    /// Gain, 1 = unity.
    pub gain: f32,
    /// How gain maps to the raw control.
    pub gain_map: Option<GainMap>,
    /// White balance temperature, kelvin; `None` takes the control's default.
    pub white_balance_kelvin: Option<i64>,
    /// Focus (raw `focus_absolute`); `None` takes the control's default.
    pub focus: Option<i64>,
}

/// What the device uses after [`apply_manual`], read back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Applied {
    /// The control the exposure is driven through.
    pub exposure: ExposureControl,
    pub exposure_raw: i64,
    /// `None`: the device has no gain control (fixed gain, taken as unity).
    pub gain_raw: Option<i64>,
    pub gain: f32,
    /// Focus (raw `focus_absolute`) as read back; `None`: the device has no focus control.
    pub focus: Option<i64>,
}

/// Puts a device in fully manual mode: exposure, gain, white balance and focus fixed, every
/// value read back. Automatic modes are switched off before their manual values are set
/// (drivers refuse manual values of a control that is under automatic control).
pub(crate) fn apply_manual(
    controls: &mut dyn Controls,
    device: &str,
    plan: &ControlPlan,
) -> Result<Applied, V4l2Error> {
    if controls.query(EXPOSURE_AUTO.id).is_some() {
        set_verified(controls, device, EXPOSURE_AUTO, EXPOSURE_MANUAL)?;
    }
    if controls.query(EXPOSURE_AUTO_PRIORITY.id).is_some() {
        // Otherwise UVC cameras may stretch the frame interval on their own.
        set_verified(controls, device, EXPOSURE_AUTO_PRIORITY, 0)?;
    }
    let exposure = match exposure_control(controls, plan.line_time) {
        Some(exposure) => exposure,
        // Name the control a line time would make usable, where the device has it.
        None if controls.query(EXPOSURE_LINES.id).is_some() => {
            return Err(V4l2Error::ControlMissing {
                device: device.to_string(),
                control: "exposure_time_absolute (it has exposure in lines: give the line time)",
            });
        }
        None => {
            return Err(V4l2Error::ControlMissing {
                device: device.to_string(),
                control: EXPOSURE_ABSOLUTE.name,
            });
        }
    };
    let exposure_raw = set_verified(
        controls,
        device,
        exposure.ctrl(),
        exposure.to_raw(plan.exposure_us),
    )?;

    if controls.query(AUTOGAIN.id).is_some() {
        set_verified(controls, device, AUTOGAIN, 0)?;
    }
    let (gain_raw, gain) = match gain_control(controls) {
        Some((ctrl, info)) => {
            let raw = gain_to_raw(device, plan.gain, plan.gain_map.as_ref(), &info)?;
            let read = set_verified(controls, device, ctrl, raw)?;
            (Some(read), raw_to_gain(read, plan.gain_map.as_ref()))
        }
        None if plan.gain == 1.0 => (None, 1.0),
        None => {
            return Err(V4l2Error::ControlMissing {
                device: device.to_string(),
                control: GAIN.name,
            });
        }
    };

    fix(
        controls,
        device,
        AUTO_WHITE_BALANCE,
        WHITE_BALANCE_TEMPERATURE,
        plan.white_balance_kelvin,
    )?;
    let focus = fix(controls, device, FOCUS_AUTO, FOCUS_ABSOLUTE, plan.focus)?;
    Ok(Applied {
        exposure,
        exposure_raw,
        gain_raw,
        gain,
        focus,
    })
}

/// Switches `auto` off (if the device has it) and sets `manual` to `value`, or to its default
/// when no value is asked (a known value rather than whatever the automatic mode left). A value
/// asked of a control the device lacks is refused. Returns the manual value read back (`None`
/// where the device lacks the control).
fn fix(
    controls: &mut dyn Controls,
    device: &str,
    auto: Ctrl,
    manual: Ctrl,
    value: Option<i64>,
) -> Result<Option<i64>, V4l2Error> {
    if controls.query(auto.id).is_some() {
        set_verified(controls, device, auto, 0)?;
    }
    match (controls.query(manual.id), value) {
        (Some(info), value) => Ok(Some(set_verified(
            controls,
            device,
            manual,
            value.unwrap_or(info.default),
        )?)),
        (None, Some(_)) => Err(V4l2Error::ControlMissing {
            device: device.to_string(),
            control: manual.name,
        }),
        (None, None) => Ok(None),
    }
}

/// The controls of an open V4L2 device, with their ranges enumerated once at open.
pub(crate) struct DeviceControls {
    device: Arc<v4l::Device>,
    infos: HashMap<u32, ControlInfo>,
}

impl DeviceControls {
    /// Enumerates the device's controls.
    pub(crate) fn new(device: Arc<v4l::Device>, name: &str) -> Result<Self, V4l2Error> {
        // The v4l crate panics on control types it does not know (exotic compound controls);
        // that must not take the application down.
        let described = catch_unwind(AssertUnwindSafe(|| device.query_controls()));
        let described = match described {
            Ok(Ok(list)) => list,
            // A device without any controls answers the first query with EINVAL.
            Ok(Err(e)) if e.kind() == io::ErrorKind::InvalidInput => Vec::new(),
            Ok(Err(source)) => {
                return Err(V4l2Error::Io {
                    device: name.to_string(),
                    operation: "VIDIOC_QUERY_EXT_CTRL",
                    source,
                });
            }
            Err(panic) => {
                return Err(V4l2Error::Worker {
                    device: name.to_string(),
                    message: format!(
                        "enumerating controls failed: {}",
                        crate::camera::panic_message(&panic)
                    ),
                });
            }
        };
        let infos = described
            .into_iter()
            .filter(|d| !d.flags.contains(Flags::DISABLED))
            .map(|d| {
                let info = ControlInfo {
                    min: d.minimum,
                    max: d.maximum,
                    step: d.step,
                    default: d.default,
                };
                (d.id, info)
            })
            .collect();
        Ok(Self { device, infos })
    }
}

impl Controls for DeviceControls {
    fn set(&mut self, id: u32, value: i64) -> io::Result<()> {
        self.device.set_control(Control {
            id,
            value: Value::Integer(value),
        })
    }

    fn get(&self, id: u32) -> io::Result<i64> {
        match self.device.control(id)?.value {
            Value::Integer(value) => Ok(value),
            Value::Boolean(value) => Ok(value as i64),
            other => Err(io::Error::other(format!(
                "control {id:#x} has a non-integer value {other:?}"
            ))),
        }
    }

    fn query(&self, id: u32) -> Option<ControlInfo> {
        self.infos.get(&id).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    const DEVICE: &str = "/dev/video7";

    /// How a fake device treats writes.
    #[derive(Clone, Copy, PartialEq)]
    enum Behaviour {
        /// Stores what is written.
        Honest,
        /// Stores what is written, rounded down to the control's step (as drivers do).
        RoundsToStep,
        /// Stores what is written minus this much (a driver clamping to a narrower range).
        Offsets(i64),
    }

    struct Fake {
        infos: HashMap<u32, ControlInfo>,
        values: HashMap<u32, i64>,
        behaviour: Behaviour,
        /// Controls whose writes are acknowledged but ignored.
        ignored: HashSet<u32>,
        /// Controls whose writes fail.
        failing: HashSet<u32>,
        writes: Vec<(u32, i64)>,
    }

    fn info(min: i64, max: i64, step: u64, default: i64) -> ControlInfo {
        ControlInfo {
            min,
            max,
            step,
            default,
        }
    }

    impl Fake {
        /// A UVC-like webcam in aperture-priority auto-exposure, auto white balance and
        /// continuous autofocus.
        fn webcam(behaviour: Behaviour) -> Self {
            let controls = [
                (EXPOSURE_AUTO, info(0, 3, 1, 3), 3),
                (EXPOSURE_AUTO_PRIORITY, info(0, 1, 1, 0), 1),
                (EXPOSURE_ABSOLUTE, info(3, 2047, 1, 250), 250),
                (GAIN, info(0, 255, 1, 0), 37),
                (AUTO_WHITE_BALANCE, info(0, 1, 1, 1), 1),
                (WHITE_BALANCE_TEMPERATURE, info(2000, 6500, 1, 4000), 4712),
                (FOCUS_AUTO, info(0, 1, 1, 1), 1),
                (FOCUS_ABSOLUTE, info(0, 250, 5, 0), 35),
            ];
            Self {
                infos: controls.iter().map(|(c, i, _)| (c.id, *i)).collect(),
                values: controls.iter().map(|(c, _, v)| (c.id, *v)).collect(),
                behaviour,
                ignored: HashSet::new(),
                failing: HashSet::new(),
                writes: Vec::new(),
            }
        }

        /// A MIPI sensor: exposure and analogue gain only, no automatic modes.
        fn sensor() -> Self {
            let controls = [
                (EXPOSURE_ABSOLUTE, info(1, 10_000, 1, 100), 100),
                (ANALOGUE_GAIN, info(16, 248, 1, 16), 64),
            ];
            Self {
                infos: controls.iter().map(|(c, i, _)| (c.id, *i)).collect(),
                values: controls.iter().map(|(c, _, v)| (c.id, *v)).collect(),
                behaviour: Behaviour::Honest,
                ignored: HashSet::new(),
                failing: HashSet::new(),
                writes: Vec::new(),
            }
        }

        fn value(&self, ctrl: Ctrl) -> i64 {
            self.values[&ctrl.id]
        }

        fn written(&self, ctrl: Ctrl) -> Option<usize> {
            self.writes.iter().position(|(id, _)| *id == ctrl.id)
        }
    }

    impl Controls for Fake {
        fn set(&mut self, id: u32, value: i64) -> io::Result<()> {
            if self.failing.contains(&id) {
                return Err(io::Error::from_raw_os_error(13));
            }
            self.writes.push((id, value));
            if self.ignored.contains(&id) {
                return Ok(());
            }
            let step = self.infos[&id].step.max(1) as i64;
            let stored = match self.behaviour {
                Behaviour::Honest => value,
                Behaviour::RoundsToStep => value - (value - self.infos[&id].min) % step,
                Behaviour::Offsets(by) => value - by,
            };
            self.values.insert(id, stored);
            Ok(())
        }

        fn get(&self, id: u32) -> io::Result<i64> {
            self.values
                .get(&id)
                .copied()
                .ok_or_else(|| io::Error::from_raw_os_error(22))
        }

        fn query(&self, id: u32) -> Option<ControlInfo> {
            self.infos.get(&id).copied()
        }
    }

    fn plan() -> ControlPlan {
        ControlPlan {
            exposure_us: 33_300,
            line_time: None,
            gain: 1.0,
            gain_map: None,
            white_balance_kelvin: None,
            focus: None,
        }
    }

    #[test]
    fn an_honest_webcam_ends_up_fully_manual() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        let plan = ControlPlan {
            white_balance_kelvin: Some(5000),
            focus: Some(120),
            ..plan()
        };
        let applied = apply_manual(&mut fake, DEVICE, &plan).unwrap();
        assert_eq!(
            applied,
            Applied {
                exposure: ExposureControl::Absolute,
                exposure_raw: 333,
                gain_raw: Some(0),
                gain: 1.0,
                focus: Some(120),
            }
        );
        assert_eq!(fake.value(EXPOSURE_AUTO), EXPOSURE_MANUAL);
        assert_eq!(fake.value(EXPOSURE_AUTO_PRIORITY), 0);
        assert_eq!(fake.value(EXPOSURE_ABSOLUTE), 333);
        assert_eq!(fake.value(GAIN), 0);
        assert_eq!(fake.value(AUTO_WHITE_BALANCE), 0);
        assert_eq!(fake.value(WHITE_BALANCE_TEMPERATURE), 5000);
        assert_eq!(fake.value(FOCUS_AUTO), 0);
        assert_eq!(fake.value(FOCUS_ABSOLUTE), 120);
        // Automatic modes go off before their manual values are written.
        for (auto, manual) in [
            (EXPOSURE_AUTO, EXPOSURE_ABSOLUTE),
            (AUTO_WHITE_BALANCE, WHITE_BALANCE_TEMPERATURE),
            (FOCUS_AUTO, FOCUS_ABSOLUTE),
        ] {
            assert!(fake.written(auto) < fake.written(manual), "{}", manual.name);
        }
    }

    #[test]
    fn white_balance_and_focus_default_to_the_controls_defaults() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        apply_manual(&mut fake, DEVICE, &plan()).unwrap();
        assert_eq!(fake.value(WHITE_BALANCE_TEMPERATURE), 4000);
        assert_eq!(fake.value(FOCUS_ABSOLUTE), 0);
    }

    #[test]
    fn a_camera_that_keeps_auto_exposure_is_refused() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        fake.ignored.insert(EXPOSURE_AUTO.id);
        let err = apply_manual(&mut fake, DEVICE, &plan()).unwrap_err();
        match &err {
            V4l2Error::ControlMismatch {
                device,
                control,
                asked,
                read,
            } => {
                assert_eq!(device, DEVICE);
                assert_eq!(*control, "auto_exposure");
                assert_eq!((*asked, *read), (EXPOSURE_MANUAL, 3));
            }
            other => panic!("unexpected {other:?}"),
        }
        let message = err.to_string();
        assert!(
            message.contains(DEVICE) && message.contains("auto_exposure"),
            "{message}"
        );
        // Nothing after the refusal was written.
        assert_eq!(fake.written(EXPOSURE_ABSOLUTE), None);
    }

    #[test]
    fn a_camera_that_ignores_the_exposure_is_refused() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        fake.ignored.insert(EXPOSURE_ABSOLUTE.id);
        let err = set_verified(&mut fake, DEVICE, EXPOSURE_ABSOLUTE, 400).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlMismatch {
                    control: "exposure_time_absolute",
                    asked: 400,
                    read: 250,
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn every_ignored_control_is_refused() {
        for ctrl in [
            EXPOSURE_AUTO_PRIORITY,
            GAIN,
            AUTO_WHITE_BALANCE,
            WHITE_BALANCE_TEMPERATURE,
            FOCUS_AUTO,
            FOCUS_ABSOLUTE,
        ] {
            let mut fake = Fake::webcam(Behaviour::Honest);
            fake.ignored.insert(ctrl.id);
            match apply_manual(&mut fake, DEVICE, &plan()) {
                Err(V4l2Error::ControlMismatch { control, .. }) => assert_eq!(control, ctrl.name),
                other => panic!("{}: unexpected {other:?}", ctrl.name),
            }
        }
    }

    #[test]
    fn rounding_to_the_step_is_accepted() {
        let mut fake = Fake::webcam(Behaviour::RoundsToStep);
        // focus_absolute has a step of 5: 123 becomes 120.
        let read = set_verified(&mut fake, DEVICE, FOCUS_ABSOLUTE, 123).unwrap();
        assert_eq!(read, 120);
        let applied = apply_manual(
            &mut fake,
            DEVICE,
            &ControlPlan {
                focus: Some(249),
                ..plan()
            },
        )
        .unwrap();
        assert_eq!(applied.exposure_raw, 333);
        assert_eq!(fake.value(FOCUS_ABSOLUTE), 245);
    }

    #[test]
    fn a_difference_of_a_step_or_more_is_refused() {
        // Off by exactly one step of 5.
        let mut fake = Fake::webcam(Behaviour::Offsets(5));
        let err = set_verified(&mut fake, DEVICE, FOCUS_ABSOLUTE, 100).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlMismatch {
                    asked: 100,
                    read: 95,
                    ..
                }
            ),
            "{err:?}"
        );
        // Less than a step off passes.
        let mut fake = Fake::webcam(Behaviour::Offsets(4));
        assert_eq!(
            set_verified(&mut fake, DEVICE, FOCUS_ABSOLUTE, 100).unwrap(),
            96
        );
        // With a step of 1 only the exact value passes.
        let mut fake = Fake::webcam(Behaviour::Offsets(1));
        assert!(set_verified(&mut fake, DEVICE, EXPOSURE_ABSOLUTE, 100).is_err());
    }

    #[test]
    fn a_value_out_of_range_is_refused_before_writing() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        let err = set_verified(&mut fake, DEVICE, EXPOSURE_ABSOLUTE, 2).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlOutOfRange {
                    control: "exposure_time_absolute",
                    asked: 2,
                    min: 3,
                    max: 2047,
                    ..
                }
            ),
            "{err:?}"
        );
        assert!(err.to_string().contains(DEVICE));
        assert!(fake.writes.is_empty());
    }

    #[test]
    fn a_failing_write_names_the_control() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        fake.failing.insert(EXPOSURE_ABSOLUTE.id);
        let err = apply_manual(&mut fake, DEVICE, &plan()).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::Control {
                    control: "exposure_time_absolute",
                    operation: "set",
                    ..
                }
            ),
            "{err:?}"
        );
        let message = err.to_string();
        assert!(message.contains(DEVICE), "{message}");
    }

    #[test]
    fn a_camera_without_manual_exposure_is_refused() {
        let mut fake = Fake::webcam(Behaviour::Honest);
        fake.infos.remove(&EXPOSURE_ABSOLUTE.id);
        let err = apply_manual(&mut fake, DEVICE, &plan()).unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlMissing {
                    control: "exposure_time_absolute",
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn a_sensor_with_exposure_in_lines_is_driven_in_lines_given_its_line_time() {
        let mut fake = Fake::sensor();
        fake.infos.remove(&EXPOSURE_ABSOLUTE.id);
        fake.infos.insert(
            EXPOSURE_LINES.id,
            ControlInfo {
                min: 1,
                max: 4000,
                step: 1,
                default: 1000,
            },
        );
        // Without a line time the lines cannot be chosen: refused, naming what is missing.
        let err = apply_manual(&mut fake, DEVICE, &plan())
            .unwrap_err()
            .to_string();
        assert!(err.contains("exposure in lines"), "{err}");
        // 29.6 µs lines (e.g. 3448 pixels per line at 116.5 MHz): 33.3 ms is 1125 lines.
        let plan = ControlPlan {
            line_time: Some(std::time::Duration::from_nanos(29_600)),
            ..plan()
        };
        let applied = apply_manual(&mut fake, DEVICE, &plan).unwrap();
        assert_eq!(fake.value(EXPOSURE_LINES), 1125);
        assert_eq!(applied.exposure_raw, 1125);
        assert_eq!(applied.exposure.to_us(applied.exposure_raw), 33_300);
        assert_eq!(applied.exposure.to_raw(10), 1, "at least one line");
        // A camera with both drives the absolute control.
        let mut both = Fake::webcam(Behaviour::Honest);
        both.infos.insert(
            EXPOSURE_LINES.id,
            ControlInfo {
                min: 1,
                max: 4000,
                step: 1,
                default: 1000,
            },
        );
        let applied = apply_manual(&mut both, DEVICE, &plan).unwrap();
        assert_eq!(applied.exposure, ExposureControl::Absolute);
        assert_eq!(both.value(EXPOSURE_ABSOLUTE), 333);
    }

    #[test]
    fn a_sensor_without_automatic_modes_uses_its_analogue_gain() {
        let mut fake = Fake::sensor();
        let applied = apply_manual(&mut fake, DEVICE, &plan()).unwrap();
        assert_eq!(applied.gain_raw, Some(16));
        assert_eq!(fake.value(ANALOGUE_GAIN), 16);
        assert_eq!(fake.value(EXPOSURE_ABSOLUTE), 333);
        // No white balance or focus asked: nothing to do without those controls.
        assert_eq!(fake.writes.len(), 2);
    }

    #[test]
    fn asking_for_a_control_the_camera_lacks_is_refused() {
        let mut fake = Fake::sensor();
        let err = apply_manual(
            &mut fake,
            DEVICE,
            &ControlPlan {
                white_balance_kelvin: Some(5000),
                ..plan()
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlMissing {
                    control: "white_balance_temperature",
                    ..
                }
            ),
            "{err:?}"
        );
        let mut fake = Fake::sensor();
        fake.infos.remove(&ANALOGUE_GAIN.id);
        assert!(apply_manual(&mut fake, DEVICE, &plan()).is_ok());
        let err = apply_manual(
            &mut fake,
            DEVICE,
            &ControlPlan {
                gain: 2.0,
                ..plan()
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                V4l2Error::ControlMissing {
                    control: "gain",
                    ..
                }
            ),
            "{err:?}"
        );
    }

    #[test]
    fn gain_needs_a_mapping_beyond_unity() {
        let range = info(16, 248, 1, 16);
        assert_eq!(gain_to_raw(DEVICE, 1.0, None, &range).unwrap(), 16);
        let err = gain_to_raw(DEVICE, 2.0, None, &range).unwrap_err();
        assert!(
            matches!(err, V4l2Error::GainUnmapped { gain: 2.0, .. }),
            "{err:?}"
        );
        assert!(err.to_string().contains(DEVICE));
        assert_eq!(raw_to_gain(16, None), 1.0);

        let map = GainMap {
            raw_at_unity: 16,
            raw_per_unit: 16.0,
        };
        assert_eq!(gain_to_raw(DEVICE, 1.0, Some(&map), &range).unwrap(), 16);
        assert_eq!(gain_to_raw(DEVICE, 4.5, Some(&map), &range).unwrap(), 72);
        assert_eq!(raw_to_gain(72, Some(&map)), 4.5);
        assert!(gain_to_raw(DEVICE, f32::NAN, Some(&map), &range).is_err());

        let mut fake = Fake::sensor();
        let applied = apply_manual(
            &mut fake,
            DEVICE,
            &ControlPlan {
                gain: 2.0,
                gain_map: Some(map),
                ..plan()
            },
        )
        .unwrap();
        assert_eq!((applied.gain_raw, applied.gain), (Some(32), 2.0));
    }

    #[test]
    fn exposure_is_in_units_of_100_us() {
        assert_eq!(exposure_to_raw(10_000), 100);
        assert_eq!(exposure_to_raw(149), 1);
        assert_eq!(exposure_to_raw(150), 2);
        assert_eq!(exposure_to_raw(0), 0);
        assert_eq!(exposure_to_raw(u32::MAX), 42_949_673);
        assert_eq!(raw_to_exposure(2), 200);
        assert_eq!(raw_to_exposure(-1), 0);
        assert_eq!(raw_to_exposure(i64::MAX), u32::MAX);
    }
}
