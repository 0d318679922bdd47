//! The settings of a V4L2 camera, and the capture time-out they imply.

use crate::camera::GainMap;
use std::time::Duration;

/// Shortest capture time-out when none is configured.
const MIN_CAPTURE_TIMEOUT: Duration = Duration::from_secs(2);

/// Settings of a V4L2 camera.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Options {
    /// Frame size; `None` takes the largest the chosen format offers.
    pub size: Option<(u32, u32)>,
    /// Force a pixel format (four-character code, e.g. `"Y10P"`); `None` takes the most
    /// preferred one offered.
    pub fourcc: Option<String>,
    /// Frame rate to ask for; `None` keeps the driver's.
    pub frame_rate: Option<u32>,
    /// Exposure applied at open, microseconds.
    pub exposure_us: u32,
    /// Gain applied at open (1 = unity).
    pub gain: f32,
    /// Duration of one sensor line (line length in pixels ÷ pixel rate), for a sensor driver
    /// that has exposure only in lines (`V4L2_CID_EXPOSURE`); `None`: only
    /// `exposure_time_absolute` is driven.
    pub line_time: Option<Duration>,
    /// How gain maps to the raw control; `None`: only unity gain (the control's minimum).
    pub gain_map: Option<GainMap>,
    /// White balance temperature, kelvin; `None` takes the control's default (auto white
    /// balance is switched off either way).
    pub white_balance_kelvin: Option<i64>,
    /// Focus (raw `focus_absolute`); `None` takes the control's default (autofocus is switched
    /// off either way). The camera calibration holds for one focus only.
    pub focus: Option<i64>,
    /// Buffers of the mmap stream.
    pub buffers: u32,
    /// How long a capture waits for a frame; `None`: 2 s, or three frame intervals or three
    /// exposures if longer.
    pub capture_timeout: Option<Duration>,
    /// How long to keep trying to re-open the device after a time-out (a USB camera that hung
    /// may be re-enumerated meanwhile).
    pub reopen_timeout: Duration,
}

impl Default for V4l2Options {
    fn default() -> Self {
        Self {
            size: None,
            fourcc: None,
            frame_rate: None,
            exposure_us: 10_000,
            gain: 1.0,
            line_time: None,
            gain_map: None,
            white_balance_kelvin: None,
            focus: None,
            buffers: 4,
            capture_timeout: None,
            reopen_timeout: Duration::from_secs(5),
        }
    }
}

/// The capture time-out: the configured one, else the longest of 2 s, three frame intervals
/// and three exposures.
pub(super) fn capture_timeout(
    configured: Option<Duration>,
    frame_interval: Option<Duration>,
    exposure_us: u32,
) -> Duration {
    configured.unwrap_or_else(|| {
        let exposure = Duration::from_micros(exposure_us as u64);
        MIN_CAPTURE_TIMEOUT
            .max(frame_interval.unwrap_or_default() * 3)
            .max(exposure * 3)
    })
}
