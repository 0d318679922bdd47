//! Scan profiles: what a scan captures (views, lights, exposure, dark frames, settle time,
//! discarded frames, retries), named in `rig.toml` so an operator types `--profile glossy`
//! instead of a dozen flags.
//!
//! ```toml
//! [profiles.glossy]
//! views = 24                 # evenly spaced; or angles_deg = [0, 15, 30]
//! lights = "all"             # or a list of LED indices, in capture order
//! level = 3000
//! exposure_us = 8000         # or per_light_exposure_us = [...], or auto_exposure = true
//! dark_frame = true
//! settle_ms = 300
//! discard_frames = 2
//! retries = 3
//! hardware_trigger = true   # strobe + camera trigger where both support it
//! hdr_brackets = [1.0, 0.25] # optional: exposures merged into one linear frame per light
//! reference_led = "first"    # LED lit again before and after each view's lights (its drift);
//!                            # an LED index, "first" (the default: the first light) or "off"
//! ```
//!
//! `rig.toml` is looked up in the working directory, then in `$XDG_CONFIG_HOME/rig/` (or
//! `~/.config/rig/`). Built-in profiles `default` and `quick` exist without any file.

use anyhow::{Context, Result, bail};
use rig::sequencer::{ExposurePlan, ScanPlan};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Which LEDs a profile lights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LightSelection {
    /// `"all"`: every LED the controller has, in index order.
    All(String),
    /// These LEDs, in this order.
    List(Vec<u16>),
}

/// One scan profile as written in `rig.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanProfile {
    /// Number of evenly spaced views.
    #[serde(default)]
    pub views: Option<u32>,
    /// Explicit view angles, degrees (instead of `views`).
    #[serde(default)]
    pub angles_deg: Option<Vec<f64>>,
    /// LEDs to light.
    #[serde(default = "all_lights")]
    pub lights: LightSelection,
    /// LED level while lit.
    #[serde(default = "default_level")]
    pub level: u16,
    /// Exposure for every frame, microseconds.
    #[serde(default = "default_exposure")]
    pub exposure_us: u32,
    /// Exposure per light, microseconds (in the order of `lights`).
    #[serde(default)]
    pub per_light_exposure_us: Option<Vec<u32>>,
    /// Lower the exposure per view until no object pixel clips.
    #[serde(default)]
    pub auto_exposure: bool,
    /// Capture a dark frame per view.
    #[serde(default = "yes")]
    pub dark_frame: bool,
    /// Wait after each move, milliseconds.
    #[serde(default = "default_settle")]
    pub settle_ms: u64,
    /// Frames discarded after each change of lighting.
    #[serde(default = "default_discard")]
    pub discard_frames: u32,
    /// Extra attempts for a frame whose capture fails.
    #[serde(default = "default_retries")]
    pub retries: u32,
    /// Use hardware-triggered strobes where the controller and camera support them.
    #[serde(default = "yes")]
    pub hardware_trigger: bool,
    /// HDR bracketing: exposure multipliers merged into each light frame, e.g. [1.0, 0.25].
    #[serde(default)]
    pub hdr_brackets: Option<Vec<f64>>,
    /// The LED lit again before and after every view's lights, whose frames measure the LEDs'
    /// drift through the scan: an index, `"first"` (the first of `lights`) or `"off"`.
    #[serde(default)]
    pub reference_led: ReferenceLed,
}

/// A profile's `reference_led`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ReferenceLed {
    /// This LED.
    Led(u16),
    /// `"first"` or `"off"`.
    Word(String),
}

impl Default for ReferenceLed {
    fn default() -> Self {
        ReferenceLed::Word("first".into())
    }
}

impl ReferenceLed {
    /// The LED it names for a plan lighting `lights` on a rig of `led_count` LEDs.
    pub fn resolve(&self, lights: &[u16], led_count: u16) -> Result<Option<u16>> {
        match self {
            ReferenceLed::Word(word) if word == "off" => Ok(None),
            ReferenceLed::Word(word) if word == "first" => Ok(lights.first().copied()),
            ReferenceLed::Word(word) => {
                bail!("`reference_led` is an LED index, \"first\" or \"off\", not {word:?}")
            }
            ReferenceLed::Led(led) if *led >= led_count => bail!(
                "`reference_led` = {led}, but the rig has LEDs 0–{}",
                led_count.saturating_sub(1)
            ),
            ReferenceLed::Led(led) => Ok(Some(*led)),
        }
    }
}

fn all_lights() -> LightSelection {
    LightSelection::All("all".into())
}
fn default_level() -> u16 {
    3000
}
fn default_exposure() -> u32 {
    10_000
}
fn yes() -> bool {
    true
}
fn default_settle() -> u64 {
    200
}
fn default_discard() -> u32 {
    2
}
fn default_retries() -> u32 {
    3
}

impl ScanProfile {
    /// The built-in profiles: `default` (20 views, every LED) and `quick` (4 views, 8 LEDs).
    pub fn builtin(name: &str) -> Option<Self> {
        let base = ScanProfile {
            views: Some(20),
            angles_deg: None,
            lights: all_lights(),
            level: default_level(),
            exposure_us: default_exposure(),
            per_light_exposure_us: None,
            auto_exposure: false,
            dark_frame: true,
            settle_ms: default_settle(),
            discard_frames: default_discard(),
            retries: default_retries(),
            hardware_trigger: true,
            hdr_brackets: None,
            reference_led: ReferenceLed::default(),
        };
        match name {
            "default" => Some(base),
            "quick" => Some(ScanProfile {
                views: Some(4),
                lights: LightSelection::List((0..8).collect()),
                ..base
            }),
            _ => None,
        }
    }

    /// The capture plan for a rig with `led_count` LEDs.
    pub fn plan(&self, led_count: u16) -> Result<ScanPlan> {
        let max_views = reconstruction::scan::MAX_VIEWS;
        let angles_deg: Vec<f64> = match (&self.angles_deg, self.views) {
            (Some(angles), _) => angles.clone(),
            // Checked before anything is allocated: `views = 4000000000` is an edit gone wrong.
            (None, Some(n)) if n as usize > max_views => {
                bail!("the profile's `views` = {n}: a scan has 1 to {max_views} views")
            }
            (None, Some(n)) if n > 0 => (0..n).map(|i| 360.0 * i as f64 / n as f64).collect(),
            _ => bail!("the profile needs `views` (at least 1) or `angles_deg`"),
        };
        if angles_deg.is_empty() || angles_deg.len() > max_views {
            bail!(
                "the profile's `angles_deg` has {} angles: a scan has 1 to {max_views} views",
                angles_deg.len()
            );
        }
        if let Some(angle) = angles_deg
            .iter()
            .find(|a| !(a.is_finite() && a.abs() <= 3600.0))
        {
            bail!(
                "the profile's `angles_deg` holds {angle}: not a turntable angle (finite, within ±3600°)"
            );
        }
        let lights: Vec<u16> = match &self.lights {
            LightSelection::All(word) if word == "all" => (0..led_count).collect(),
            LightSelection::All(word) => {
                bail!("`lights` must be \"all\" or a list of LED indices, not {word:?}")
            }
            LightSelection::List(list) => list.clone(),
        };
        if let Some(bad) = lights.iter().find(|&&l| l >= led_count) {
            bail!(
                "the profile lights LED {bad}, but the rig has LEDs 0–{}",
                led_count.saturating_sub(1)
            );
        }
        if let Some(brackets) = &self.hdr_brackets
            && brackets.iter().any(|m| !(*m > 0.0 && *m <= 64.0))
        {
            bail!("`hdr_brackets` are exposure multipliers between 0 and 64, not {brackets:?}");
        }
        let exposure = match (&self.per_light_exposure_us, self.auto_exposure) {
            (Some(_), true) => {
                bail!("choose either `per_light_exposure_us` or `auto_exposure`, not both")
            }
            (Some(list), false) if list.len() != lights.len() => {
                bail!(
                    "`per_light_exposure_us` has {} entries for {} lights",
                    list.len(),
                    lights.len()
                )
            }
            (Some(list), false) => ExposurePlan::PerLight(list.clone()),
            (None, true) => ExposurePlan::Auto {
                start_us: self.exposure_us,
                min_us: (self.exposure_us / 64).max(10),
            },
            (None, false) => ExposurePlan::Fixed(self.exposure_us),
        };
        let reference_led = self.reference_led.resolve(&lights, led_count)?;
        Ok(ScanPlan {
            views: angles_deg.iter().map(|d| d.to_radians()).collect(),
            lights,
            level: self.level,
            exposure,
            dark_frames: self.dark_frame,
            settle: Duration::from_millis(self.settle_ms),
            discard_frames: self.discard_frames,
            retries: self.retries,
            hardware_trigger: self.hardware_trigger,
            hdr_brackets: self.hdr_brackets.clone().unwrap_or_default(),
            reference_led,
        })
    }
}

/// The profiles section of `rig.toml`.
#[derive(Debug, Default, Deserialize)]
struct RigToml {
    #[serde(default)]
    profiles: BTreeMap<String, ScanProfile>,
}

/// Where `rig.toml` is: the working directory, then the user's configuration directory.
pub fn find_rig_toml() -> Option<PathBuf> {
    let local = PathBuf::from("rig.toml");
    if local.exists() {
        return Some(local);
    }
    let config_home = std::env::var_os("XDG_CONFIG_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| Path::new(&home).join(".config")))?;
    let user = config_home.join("rig").join("rig.toml");
    user.exists().then_some(user)
}

/// The named profile: from `rig.toml` if it defines it, else a built-in one.
pub fn load_profile(name: &str, rig_toml: Option<&Path>) -> Result<ScanProfile> {
    if let Some(path) = rig_toml {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let parsed: RigToml = toml::from_str(&text)
            .with_context(|| format!("{} is not a valid rig.toml", path.display()))?;
        if let Some(profile) = parsed.profiles.get(name) {
            return Ok(profile.clone());
        }
    }
    ScanProfile::builtin(name).with_context(|| {
        let place = rig_toml.map_or("no rig.toml was found".to_string(), |p| format!("{} does not define it", p.display()));
        format!("no scan profile named {name:?}: {place}, and the built-in ones are \"default\" and \"quick\"")
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_profile_in_rig_toml_becomes_a_plan() {
        let dir = std::env::temp_dir().join(format!("profile-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rig.toml");
        std::fs::write(
            &path,
            "[profiles.glossy]\nangles_deg = [0, 90, 180]\nlights = [5, 1, 7]\nper_light_exposure_us = [100, 200, 300]\nsettle_ms = 50\n",
        )
        .unwrap();
        let plan = load_profile("glossy", Some(&path))
            .unwrap()
            .plan(96)
            .unwrap();
        assert_eq!(plan.views.len(), 3);
        assert!((plan.views[1] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(plan.lights, vec![5, 1, 7]);
        assert_eq!(plan.exposure, ExposurePlan::PerLight(vec![100, 200, 300]));
        // Per view: the dark frame, the reference LED (the first light) before and after the
        // three lights.
        assert_eq!(plan.reference_led, Some(5));
        assert_eq!(plan.frames().count(), 3 * (1 + 2 + 3));
        std::fs::write(
            &path,
            "[profiles.off]\nviews = 2\nreference_led = \"off\"\n[profiles.led]\nviews = 2\nreference_led = 9\n[profiles.bad]\nviews = 2\nreference_led = 99\n",
        )
        .unwrap();
        let plan = |name| load_profile(name, Some(&path)).unwrap().plan(12);
        assert_eq!(plan("off").unwrap().reference_led, None);
        assert_eq!(plan("off").unwrap().frames().count(), 2 * 13);
        assert_eq!(plan("led").unwrap().reference_led, Some(9));
        let error = plan("bad").unwrap_err().to_string();
        assert!(
            error.contains("reference_led") && error.contains("99"),
            "{error}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn mistakes_are_named() {
        let quick = ScanProfile::builtin("quick").unwrap();
        let error = quick.plan(4).unwrap_err().to_string();
        assert!(error.contains("LED 4") && error.contains("0–3"), "{error}");
        let error = load_profile("nope", None).unwrap_err().to_string();
        assert!(
            error.contains("\"nope\"") && error.contains("quick"),
            "{error}"
        );
        let dir = std::env::temp_dir().join(format!("profile-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rig.toml");
        std::fs::write(&path, "[profiles.x]\nveiws = 3\n").unwrap();
        let error = format!("{:#}", load_profile("x", Some(&path)).unwrap_err());
        assert!(
            error.contains("rig.toml") && error.contains("veiws"),
            "{error}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
