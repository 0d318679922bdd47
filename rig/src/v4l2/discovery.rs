//! Finding V4L2 cameras without streaming from them: the device nodes of this machine and what
//! they are, resolving a selector among them, and the formats and exposure and gain controls a
//! node offers (for `rig doctor`).

use super::controls::{self, Controls, DeviceControls};
use super::error::V4l2Error;
use crate::pixel::{V4l2Format, fourcc_to_string};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use v4l::framesize::FrameSizeEnum;
use v4l::video::Capture;
use v4l::{Device, FourCC, Fraction};

/// A V4L2 device node, as [`list_devices`] finds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Device node.
    pub path: PathBuf,
    /// Card name (from `VIDIOC_QUERYCAP`, else from sysfs; empty if neither answered).
    pub name: String,
    /// Driver (`uvcvideo`, …), if the node could be opened.
    pub driver: Option<String>,
    /// Bus (`usb-0000:00:14.0-1`, …), if the node could be opened.
    pub bus: Option<String>,
    /// Whether it streams single-planar video capture; `None` if it could not be opened.
    pub capture: Option<bool>,
}

impl DeviceInfo {
    pub(super) fn label(&self) -> String {
        let kind = match self.capture {
            Some(true) => "",
            Some(false) => ", not a capture device",
            None => ", cannot be opened",
        };
        format!("{} ({}{kind})", self.path.display(), self.name)
    }
}

/// The V4L2 device nodes of this machine, in node order.
pub fn list_devices() -> Vec<DeviceInfo> {
    let mut devices: Vec<DeviceInfo> = v4l::context::enum_devices()
        .iter()
        .map(|node| describe_node(node.path()))
        .collect();
    devices.sort_by_key(|d| (node_number(&d.path), d.path.clone()));
    devices
}

pub(super) fn describe_node(path: &Path) -> DeviceInfo {
    let sysfs_name = path
        .file_name()
        .and_then(|name| {
            std::fs::read_to_string(Path::new("/sys/class/video4linux").join(name).join("name"))
                .ok()
        })
        .map(|name| name.trim().to_string());
    match Device::with_path(path).and_then(|dev| dev.query_caps()) {
        Ok(caps) => DeviceInfo {
            path: path.to_path_buf(),
            name: caps.card.clone(),
            driver: Some(caps.driver.clone()),
            bus: Some(caps.bus.clone()),
            capture: Some(is_capture(&caps)),
        },
        Err(_) => DeviceInfo {
            path: path.to_path_buf(),
            name: sysfs_name.unwrap_or_default(),
            driver: None,
            bus: None,
            capture: None,
        },
    }
}

pub(super) fn is_capture(caps: &v4l::Capabilities) -> bool {
    use v4l::capability::Flags;
    caps.capabilities
        .contains(Flags::VIDEO_CAPTURE | Flags::STREAMING)
}

/// The number of `/dev/videoN`, for sorting.
pub(super) fn node_number(path: &Path) -> u64 {
    path.file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_prefix("video"))
        .and_then(|n| n.parse().ok())
        .unwrap_or(u64::MAX)
}

/// Resolves a selector against the devices that exist: a path (anything with a `/`) must
/// exist; a node name (`video0`) matches exactly; anything else is a case-insensitive substring
/// of the card name of exactly one capture device (or one that could not be opened to ask).
pub(super) fn resolve_selector(
    selector: &str,
    devices: &[DeviceInfo],
    exists: impl Fn(&Path) -> bool,
) -> Result<PathBuf, V4l2Error> {
    let not_found = || V4l2Error::NotFound {
        device: selector.to_string(),
        available: devices.iter().map(DeviceInfo::label).collect(),
    };
    if selector.contains('/') {
        let path = PathBuf::from(selector);
        return if exists(&path) {
            Ok(path)
        } else {
            Err(not_found())
        };
    }
    if let Some(device) = devices
        .iter()
        .find(|d| d.path.file_name().and_then(|n| n.to_str()) == Some(selector))
    {
        return Ok(device.path.clone());
    }
    let wanted = selector.to_lowercase();
    let matches: Vec<&DeviceInfo> = devices
        .iter()
        .filter(|d| d.capture != Some(false) && d.name.to_lowercase().contains(&wanted))
        .collect();
    match matches.as_slice() {
        [] => Err(not_found()),
        [one] => Ok(one.path.clone()),
        several => Err(V4l2Error::Ambiguous {
            device: selector.to_string(),
            matches: several.iter().map(|d| d.label()).collect(),
        }),
    }
}

/// The frame sizes of one format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameSizeInfo {
    /// One size, with its frame intervals.
    Discrete {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Frame intervals at this size.
        intervals: Vec<FrameIntervalInfo>,
    },
    /// A range of sizes.
    Stepwise {
        /// Smallest width.
        min_width: u32,
        /// Largest width.
        max_width: u32,
        /// Width step.
        step_width: u32,
        /// Smallest height.
        min_height: u32,
        /// Largest height.
        max_height: u32,
        /// Height step.
        step_height: u32,
    },
}

/// Frame intervals of one format and size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameIntervalInfo {
    /// One interval.
    Discrete(Duration),
    /// A range of intervals.
    Stepwise {
        /// Shortest.
        min: Duration,
        /// Longest.
        max: Duration,
        /// Step.
        step: Duration,
    },
}

/// A format a device offers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatInfo {
    /// Four-character code.
    pub fourcc: String,
    /// The driver's description.
    pub description: String,
    /// The conversion this backend has for it, if any.
    pub pixel_format: Option<V4l2Format>,
    /// Frame sizes (empty if the driver does not enumerate them).
    pub sizes: Vec<FrameSizeInfo>,
}

/// The formats, sizes and frame intervals the device at `path` offers (for a `rig doctor`
/// report). Opens the node without changing its settings.
pub fn list_formats(path: &Path) -> Result<Vec<FormatInfo>, V4l2Error> {
    let device = path.display().to_string();
    let dev = open_node(path)?;
    let formats = dev
        .enum_formats()
        .map_err(io_error(&device, "VIDIOC_ENUM_FMT"))?;
    Ok(formats
        .into_iter()
        .map(|desc| {
            let sizes = dev
                .enum_framesizes(desc.fourcc)
                .unwrap_or_default()
                .into_iter()
                .map(|size| match size.size {
                    FrameSizeEnum::Discrete(d) => FrameSizeInfo::Discrete {
                        width: d.width,
                        height: d.height,
                        intervals: intervals(&dev, desc.fourcc, d.width, d.height),
                    },
                    FrameSizeEnum::Stepwise(s) => FrameSizeInfo::Stepwise {
                        min_width: s.min_width,
                        max_width: s.max_width,
                        step_width: s.step_width,
                        min_height: s.min_height,
                        max_height: s.max_height,
                        step_height: s.step_height,
                    },
                })
                .collect();
            FormatInfo {
                fourcc: fourcc_to_string(desc.fourcc.repr),
                description: desc.description,
                pixel_format: V4l2Format::from_fourcc(desc.fourcc.repr),
                sizes,
            }
        })
        .collect())
}

/// The range of one camera control, as `rig doctor` reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControlRange {
    /// The control's name as `v4l2-ctl -l` shows it.
    pub name: &'static str,
    /// Smallest value.
    pub min: i64,
    /// Largest value.
    pub max: i64,
    /// Step.
    pub step: u64,
    /// The driver's default.
    pub default: i64,
}

/// The exposure and gain controls this backend drives that the device at `path` has (auto
/// exposure, exposure time, auto gain, gain or analogue gain), with their ranges; a control
/// the device lacks is absent. Opens the node without changing any setting.
pub fn exposure_and_gain_controls(path: &Path) -> Result<Vec<ControlRange>, V4l2Error> {
    let device = path.display().to_string();
    let controls = DeviceControls::new(Arc::new(open_node(path)?), &device)?;
    Ok([
        controls::EXPOSURE_AUTO,
        controls::EXPOSURE_ABSOLUTE,
        controls::EXPOSURE_LINES,
        controls::AUTOGAIN,
        controls::GAIN,
        controls::ANALOGUE_GAIN,
    ]
    .into_iter()
    .filter_map(|ctrl| {
        controls.query(ctrl.id).map(|info| ControlRange {
            name: ctrl.name,
            min: info.min,
            max: info.max,
            step: info.step,
            default: info.default,
        })
    })
    .collect())
}

pub(super) fn intervals(
    dev: &Device,
    fourcc: FourCC,
    width: u32,
    height: u32,
) -> Vec<FrameIntervalInfo> {
    use v4l::frameinterval::FrameIntervalEnum;
    let zero = Duration::ZERO;
    dev.enum_frameintervals(fourcc, width, height)
        .unwrap_or_default()
        .into_iter()
        .map(|i| match i.interval {
            FrameIntervalEnum::Discrete(f) => {
                FrameIntervalInfo::Discrete(fraction_to_duration(f).unwrap_or(zero))
            }
            FrameIntervalEnum::Stepwise(s) => FrameIntervalInfo::Stepwise {
                min: fraction_to_duration(s.min).unwrap_or(zero),
                max: fraction_to_duration(s.max).unwrap_or(zero),
                step: fraction_to_duration(s.step).unwrap_or(zero),
            },
        })
        .collect()
}

pub(super) fn fraction_to_duration(f: Fraction) -> Option<Duration> {
    (f.denominator > 0).then(|| {
        Duration::from_nanos(
            (f.numerator as u128 * 1_000_000_000 / f.denominator as u128).min(u64::MAX as u128)
                as u64,
        )
    })
}

pub(super) fn open_node(path: &Path) -> Result<Device, V4l2Error> {
    let device = path.display().to_string();
    Device::with_path(path).map_err(|source| {
        if source.kind() == io::ErrorKind::NotFound {
            V4l2Error::NotFound {
                device,
                available: list_devices().iter().map(DeviceInfo::label).collect(),
            }
        } else {
            V4l2Error::Open { device, source }
        }
    })
}

pub(super) fn io_error<'a>(
    device: &'a str,
    operation: &'static str,
) -> impl Fn(io::Error) -> V4l2Error + 'a {
    move |source| V4l2Error::Io {
        device: device.to_string(),
        operation,
        source,
    }
}
