//! The settings of an Aravis camera and of its hardware trigger.

use crate::camera::GainMap;
use std::time::Duration;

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
