//! [`ScanRequest`]: what a scan is asked to do, as data. `rig scan` builds one from its
//! arguments, `rig calibrate` builds one per target capture, and the queue stores one per scan
//! job (as JSON), so a job queued tonight means tomorrow what it meant when it was added,
//! whatever the command line's spelling becomes.
//!
//! A request is checked by [`ScanRequest::validate`] before anything is opened or created:
//! whoever built it (clap, code, a queue row), its names become folders and its numbers reach
//! hardware, so the checks clap makes for the command line are made here again, once, for all.

use crate::store::check_name;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// LEDs on the simulated rig unless the request's plan names fewer (the rig's usual 96).
pub const DEFAULT_SIM_LEDS: u16 = 96;
/// The calibration targets the simulated rig can show ([`SimulatedRigRequest::target`]).
pub const SIM_TARGETS: [&str; 3] = ["board", "chrome-sphere", "matte-sphere"];
/// The built-in profile a request names unless it says otherwise.
pub const DEFAULT_PROFILE: &str = "default";

/// One scan to capture, or one interrupted scan to continue.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanRequest {
    /// What is on the turntable; names the scan folder (STORE/OBJECT/TIMESTAMP). Required for
    /// a new scan, absent for a resume.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
    /// The scan profile: one of rig.toml's, or a built-in one.
    #[serde(default = "default_profile")]
    pub profile: String,
    /// Which rig captures it.
    pub rig: RigRequest,
    /// Changes to the profile's plan.
    #[serde(default)]
    pub plan: PlanOverrides,
    /// Continue the interrupted scan in this folder; it follows its own recorded plan and rig.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resume: Option<PathBuf>,
    /// Capture into exactly this new folder instead of STORE/OBJECT/TIMESTAMP (the queue names
    /// each scan's folder before starting it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan_dir: Option<PathBuf>,
    /// The store root; `None`: rig.toml's `store`, else ./scans.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub store: Option<PathBuf>,
    /// On a resume of a GRBL table without homing switches: the operator's confirmation of the
    /// angle the table now stands at, degrees from its index mark.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grbl_assume_position_deg: Option<f64>,
    /// The rig is being calibrated: its calibration file may lack the sections being measured
    /// (or be absent), and the capture takes no reference frames.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub calibration_capture: bool,
}

fn default_profile() -> String {
    DEFAULT_PROFILE.to_string()
}

/// The rig a scan runs on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum RigRequest {
    /// The simulated rig: controller firmware on a pseudo-terminal and a rendering camera.
    Simulated(SimulatedRigRequest),
    /// A real rig; what it leaves out comes from rig.toml.
    Hardware(HardwareRequest),
}

/// The simulated rig and what it shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulatedRigRequest {
    /// The object: an OBJ/PLY file, or `demo`.
    pub mesh: String,
    /// Material preset (`sim::material::Material::PRESETS`).
    pub material: String,
    /// Frame size, pixels (width, height).
    pub resolution: (u32, u32),
    /// A calibration target shown instead of the object (one of [`SIM_TARGETS`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    /// A fast turntable and a zero-latency camera (tests, quick demos).
    #[serde(default)]
    pub fast: bool,
    /// The virtual camera's frame rate (default 30, or unlimited when fast).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_fps: Option<f64>,
    /// Room light on every pixel, photometric-stereo units (fault injection).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient: Option<f32>,
    /// LED warm-up and drift, `[start, end, frames]` (see `sim::LedDrift`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub led_drift: Option<[f64; 3]>,
}

impl Default for SimulatedRigRequest {
    /// The demo object, diffuse, at the simulated camera's full 612×512.
    fn default() -> Self {
        Self {
            mesh: "demo".into(),
            material: "diffuse".into(),
            resolution: (612, 512),
            target: None,
            fast: false,
            camera_fps: None,
            ambient: None,
            led_drift: None,
        }
    }
}

/// A real rig's devices; each one left out is taken from rig.toml.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardwareRequest {
    /// Controller serial port (path or `usb:SERIAL`): its LEDs, and its turntable unless
    /// `grbl_port` names a G-code one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<String>,
    /// The camera (`/dev/video0`, `nokhwa:0`, `aravis:ID`, …).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// A GRBL (G-code) turntable on this port instead of the controller's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grbl_port: Option<String>,
    /// The rig's calibration.toml (copied into the scan).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
}

/// What a request changes of its profile's plan.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanOverrides {
    /// This many views, evenly spaced over a turn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views: Option<u32>,
    /// Views at these turntable angles, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angles_deg: Option<Vec<f64>>,
    /// The first N LEDs (on the simulated rig, also how many it has).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lights: Option<u16>,
    /// The reference LED, lit before and after every view's lights to measure drift.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_led: Option<u16>,
    /// No reference frames.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub no_reference_led: bool,
}

impl PlanOverrides {
    /// Whether any override is set (a resume follows its recorded plan, so it takes none).
    fn any(&self) -> bool {
        *self != Self::default()
    }
}

impl ScanRequest {
    /// A new scan of `object` on `rig` with the default profile and nothing overridden.
    pub fn new(object: &str, rig: RigRequest) -> Self {
        Self {
            object: Some(object.to_string()),
            profile: default_profile(),
            rig,
            plan: PlanOverrides::default(),
            resume: None,
            scan_dir: None,
            store: None,
            grbl_assume_position_deg: None,
            calibration_capture: false,
        }
    }

    /// Continues the interrupted scan in `dir` (its rig and plan come from its scan.toml).
    pub fn resume(dir: &Path) -> Self {
        Self {
            object: None,
            resume: Some(dir.to_path_buf()),
            ..Self::new("", RigRequest::Hardware(HardwareRequest::default()))
        }
    }

    /// The simulated rig's settings, when this request runs on it.
    pub fn simulated(&self) -> Option<&SimulatedRigRequest> {
        match &self.rig {
            RigRequest::Simulated(simulated) => Some(simulated),
            RigRequest::Hardware(_) => None,
        }
    }

    /// Checks everything that can be checked before a device is opened or a folder created,
    /// naming the field and value at fault.
    pub fn validate(&self) -> Result<()> {
        match &self.resume {
            Some(dir) => {
                if self.object.is_some() || self.plan.any() || self.scan_dir.is_some() {
                    bail!(
                        "a resume of {} follows the scan's recorded object and plan: it takes no object, views, angles, lights, reference LED or scan folder",
                        dir.display()
                    );
                }
            }
            None => {
                match &self.object {
                    Some(object) => check_name("object", object)?,
                    None => bail!("a new scan needs an object name (--object NAME)"),
                }
                check_name("profile", &self.profile)?;
            }
        }
        if let Some(angle) = self.grbl_assume_position_deg
            && !angle.is_finite()
        {
            bail!("--grbl-assume-position-deg {angle} is not an angle");
        }
        self.plan.validate()?;
        match &self.rig {
            RigRequest::Simulated(simulated) => simulated.validate(),
            RigRequest::Hardware(_) => Ok(()),
        }
    }
}

impl PlanOverrides {
    fn validate(&self) -> Result<()> {
        if self.views.is_some() && self.angles_deg.is_some() {
            bail!("give the views as a count (--views) or as angles (--angles), not both");
        }
        if self.views == Some(0) {
            bail!("--views must be at least 1");
        }
        if let Some(angles) = &self.angles_deg
            && (angles.is_empty() || angles.iter().any(|a| !a.is_finite()))
        {
            bail!("--angles needs one or more angles in degrees, e.g. --angles 0,90,180");
        }
        if self.lights == Some(0) {
            bail!("--lights must be at least 1");
        }
        if self.reference_led.is_some() && self.no_reference_led {
            bail!("--reference-led and --no-reference-led contradict each other");
        }
        Ok(())
    }
}

impl SimulatedRigRequest {
    fn validate(&self) -> Result<()> {
        let (width, height) = self.resolution;
        if width < 8 || height < 8 {
            bail!("{width}x{height}: frames must be at least 8×8");
        }
        if let Some(target) = &self.target
            && !SIM_TARGETS.contains(&target.as_str())
        {
            bail!(
                "unknown calibration target {target:?}; choose one of {}",
                SIM_TARGETS.join(", ")
            );
        }
        if let Some(fps) = self.camera_fps
            && !(fps > 0.0 && fps <= 10_000.0)
        {
            bail!("--camera-fps {fps} is not a frame rate between 0 and 10000");
        }
        if let Some(ambient) = self.ambient
            && !(ambient.is_finite() && ambient >= 0.0)
        {
            bail!("--sim-ambient {ambient} is not a radiance (finite, not negative)");
        }
        if let Some(drift @ [start, end, frames]) = self.led_drift
            && !([start, end].iter().all(|v| v.is_finite() && v.abs() < 1.0)
                && frames.is_finite()
                && frames > 0.0)
        {
            bail!(
                "--sim-led-drift {drift:?}: give START,END,FRAMES, START and END relative \
                 output errors between -1 and 1, FRAMES a positive count"
            );
        }
        Ok(())
    }
}

/// Parses `WIDTHxHEIGHT` (at least 8×8): the frame size of a simulated capture.
pub fn parse_resolution(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|_| format!("{text:?} is not WIDTHxHEIGHT"))
    };
    let (w, h) = (parse(w)?, parse(h)?);
    if w < 8 || h < 8 {
        return Err(format!("{text}: frames must be at least 8×8"));
    }
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn simulated() -> ScanRequest {
        ScanRequest::new("cup", RigRequest::Simulated(SimulatedRigRequest::default()))
    }

    #[test]
    fn a_request_survives_a_json_round_trip_and_unknown_fields_are_refused() {
        let mut request = simulated();
        request.plan.angles_deg = Some(vec![0.0, 90.0]);
        request.plan.lights = Some(24);
        if let RigRequest::Simulated(sim) = &mut request.rig {
            sim.led_drift = Some([0.08, -0.04, 100.0]);
        }
        let text = serde_json::to_string(&request).unwrap();
        let back: ScanRequest = serde_json::from_str(&text).unwrap();
        assert_eq!(back, request);
        let typo = text.replace("\"lights\"", "\"light\"");
        let error = serde_json::from_str::<ScanRequest>(&typo).unwrap_err();
        assert!(error.to_string().contains("light"), "{error}");
    }

    #[test]
    fn a_new_scan_needs_a_plain_object_name() {
        assert!(simulated().validate().is_ok());
        let mut request = simulated();
        request.object = Some("../etc".into());
        assert!(request.validate().is_err());
        request.object = None;
        let error = request.validate().unwrap_err().to_string();
        assert!(error.contains("object"), "{error}");
        let mut request = simulated();
        request.profile = "a/b".into();
        assert!(request.validate().is_err());
    }

    #[test]
    fn a_resume_takes_no_object_or_plan() {
        assert!(
            ScanRequest::resume(Path::new("/s/cup/1"))
                .validate()
                .is_ok()
        );
        let mut request = ScanRequest::resume(Path::new("/s/cup/1"));
        request.plan.views = Some(4);
        let error = request.validate().unwrap_err().to_string();
        assert!(error.contains("/s/cup/1"), "{error}");
        let mut request = ScanRequest::resume(Path::new("/s/cup/1"));
        request.object = Some("cup".into());
        assert!(request.validate().is_err());
    }

    #[test]
    fn bad_plan_and_simulation_values_are_refused_naming_the_option() {
        type Spoil = fn(&mut ScanRequest);
        let cases: [(Spoil, &str); 8] = [
            (|r| r.plan.views = Some(0), "--views"),
            (|r| r.plan.angles_deg = Some(vec![]), "--angles"),
            (|r| r.plan.angles_deg = Some(vec![f64::NAN]), "--angles"),
            (
                |r| {
                    r.plan.views = Some(2);
                    r.plan.angles_deg = Some(vec![0.0]);
                },
                "--angles",
            ),
            (
                |r| {
                    r.plan.reference_led = Some(1);
                    r.plan.no_reference_led = true;
                },
                "--no-reference-led",
            ),
            (
                |r| {
                    if let RigRequest::Simulated(s) = &mut r.rig {
                        s.led_drift = Some([2.0, 0.0, 10.0]);
                    }
                },
                "--sim-led-drift",
            ),
            (
                |r| {
                    if let RigRequest::Simulated(s) = &mut r.rig {
                        s.camera_fps = Some(0.0);
                    }
                },
                "--camera-fps",
            ),
            (
                |r| {
                    if let RigRequest::Simulated(s) = &mut r.rig {
                        s.target = Some("teapot".into());
                    }
                },
                "teapot",
            ),
        ];
        for (spoil, named) in cases {
            let mut request = simulated();
            spoil(&mut request);
            let error = request.validate().unwrap_err().to_string();
            assert!(error.contains(named), "{named}: {error}");
        }
    }

    #[test]
    fn resolutions_are_width_by_height_and_at_least_eight() {
        assert_eq!(parse_resolution("200x160"), Ok((200, 160)));
        assert_eq!(parse_resolution("64X48"), Ok((64, 48)));
        assert!(parse_resolution("200").is_err());
        assert!(parse_resolution("4x4").is_err());
    }
}
