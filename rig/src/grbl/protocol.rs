//! GRBL's side of the wire, as text: its banner and firmware, its `$$` settings, its status
//! reports, and the meaning of its alarm and error codes. Parsing only; no port.

use std::collections::BTreeMap;

/// Which GRBL axis drives the turntable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GrblAxis {
    /// X: settings `$100`, `$110`, `$120`.
    #[default]
    X,
    /// Y: settings `$101`, `$111`, `$121`.
    Y,
    /// Z: settings `$102`, `$112`, `$122`.
    Z,
    /// A, on four-axis builds: settings `$103`, `$113`, `$123`.
    A,
}

impl GrblAxis {
    /// Position of the axis in status reports and in the settings' numbering.
    pub fn index(self) -> usize {
        match self {
            GrblAxis::X => 0,
            GrblAxis::Y => 1,
            GrblAxis::Z => 2,
            GrblAxis::A => 3,
        }
    }

    /// The G-code word letter.
    pub fn letter(self) -> char {
        match self {
            GrblAxis::X => 'X',
            GrblAxis::Y => 'Y',
            GrblAxis::Z => 'Z',
            GrblAxis::A => 'A',
        }
    }

    fn setting(self, base: u16) -> u16 {
        base + self.index() as u16
    }
}

/// Which GRBL-speaking firmware answered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GrblFirmware {
    /// GRBL 1.1 (AVR, or a port of it).
    Grbl {
        /// As the banner says, e.g. `1.1h`.
        version: String,
    },
    /// grblHAL.
    GrblHal {
        /// As the banner says.
        version: String,
    },
    /// FluidNC (ESP32), speaking GRBL 1.1's protocol.
    FluidNc {
        /// As the banner says, e.g. `v3.9.1`.
        version: String,
    },
}

impl GrblFirmware {
    /// Recognises the banner; `None` if it is not one this driver speaks to (GRBL 0.9, …).
    pub fn from_banner(line: &str) -> Option<Self> {
        let version = banner_version(line)?;
        if let Some(rest) = line.split_once("[FluidNC ").map(|(_, rest)| rest) {
            let version = rest.split_whitespace().next().unwrap_or("").to_string();
            return Some(GrblFirmware::FluidNc { version });
        }
        if !version.starts_with("1.") {
            return None;
        }
        let version = version.to_string();
        Some(if line.starts_with("GrblHAL") {
            GrblFirmware::GrblHal { version }
        } else {
            GrblFirmware::Grbl { version }
        })
    }
}

/// The settings the driver uses, read with `$$` at connect.
#[derive(Debug, Clone, PartialEq)]
pub struct GrblSettings {
    /// `$100+axis`: steps per degree.
    pub steps_per_degree: f64,
    /// `$110+axis`: maximum rate, degrees per minute.
    pub max_rate: f64,
    /// `$120+axis`: acceleration, degrees per second².
    pub acceleration: f64,
    /// `$22`: whether GRBL has a homing cycle (`$H`).
    pub homing_enabled: bool,
    /// `$25`: homing seek rate, degrees per minute (the maximum rate if absent).
    pub homing_seek_rate: f64,
    /// Every `$n=value` line, by number.
    pub all: BTreeMap<u16, f64>,
}

impl GrblSettings {
    /// Parses the lines `$$` prints (`$100=250.000`, possibly followed by a comment).
    pub fn parse(lines: &[String], axis: GrblAxis) -> Result<Self, String> {
        let all: BTreeMap<u16, f64> = lines.iter().filter_map(|l| parse_setting(l)).collect();
        let require = |number: u16, what: &str| match all.get(&number) {
            Some(&value) if value.is_finite() && value > 0.0 => Ok(value),
            Some(value) => Err(format!(
                "${number} ({what}) is {value}, not a positive number"
            )),
            None => Err(format!("`$$` did not list ${number} ({what})")),
        };
        let steps_per_degree = require(axis.setting(100), "steps per degree")?;
        let max_rate = require(axis.setting(110), "maximum rate")?;
        let acceleration = require(axis.setting(120), "acceleration")?;
        let homing_seek_rate = require(25, "homing seek rate").unwrap_or(max_rate);
        Ok(Self {
            steps_per_degree,
            max_rate,
            acceleration,
            homing_enabled: all.get(&22).is_some_and(|&v| v != 0.0),
            homing_seek_rate,
            all,
        })
    }

    /// Whole steps per revolution, `round(steps_per_degree × 360)`.
    pub fn steps_per_rev(&self) -> u32 {
        (self.steps_per_degree * 360.0).round() as u32
    }
}

fn parse_setting(line: &str) -> Option<(u16, f64)> {
    let (number, rest) = line.strip_prefix('$')?.split_once('=')?;
    let value = rest.split(|c: char| c.is_whitespace() || c == '(').next()?;
    Some((number.parse().ok()?, value.parse().ok()?))
}

/// GRBL's machine state, the first field of a status report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MachineState {
    /// Nothing to do.
    Idle,
    /// Executing motion.
    Run,
    /// Feed hold: `Hold:1` while decelerating, `Hold:0` once stopped.
    Hold(u8),
    /// Jogging.
    Jog,
    /// Locked by an alarm (or the homing lock at power-up).
    Alarm,
    /// Safety door, with its sub-state.
    Door(u8),
    /// G-code check mode.
    Check,
    /// Running the homing cycle.
    Home,
    /// Sleeping.
    Sleep,
    /// Something this driver does not know.
    Other(String),
}

impl MachineState {
    fn parse(field: &str) -> Self {
        let (name, sub) = match field.split_once(':') {
            Some((name, sub)) => (name, sub.parse().unwrap_or(0)),
            None => (field, 0),
        };
        match name {
            "Idle" => MachineState::Idle,
            "Run" => MachineState::Run,
            "Hold" => MachineState::Hold(sub),
            "Jog" => MachineState::Jog,
            "Alarm" => MachineState::Alarm,
            "Door" => MachineState::Door(sub),
            "Check" => MachineState::Check,
            "Home" => MachineState::Home,
            "Sleep" => MachineState::Sleep,
            _ => MachineState::Other(field.to_string()),
        }
    }
}

/// One status report, `<State|MPos:…|FS:…|WCO:…>`; fields the driver does not use are skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusReport {
    /// The machine state.
    pub state: MachineState,
    /// Machine position per axis, if reported (`$10=1`).
    pub mpos: Option<Vec<f64>>,
    /// Work position per axis, if reported (`$10=0`).
    pub wpos: Option<Vec<f64>>,
    /// Work coordinate offset, sent now and then and whenever it changed.
    pub wco: Option<Vec<f64>>,
    /// Current feed rate, if reported.
    pub feed: Option<f64>,
}

impl StatusReport {
    /// Parses a GRBL 1.1 status report line; `None` if it is not one.
    pub fn parse(line: &str) -> Option<Self> {
        let body = line.strip_prefix('<')?.strip_suffix('>')?;
        let mut fields = body.split('|');
        let mut report = StatusReport {
            state: MachineState::parse(fields.next()?),
            mpos: None,
            wpos: None,
            wco: None,
            feed: None,
        };
        let axes = |text: &str| -> Option<Vec<f64>> {
            text.split(',').map(|v| v.trim().parse().ok()).collect()
        };
        for field in fields {
            let Some((key, value)) = field.split_once(':') else {
                continue;
            };
            match key {
                "MPos" => report.mpos = Some(axes(value)?),
                "WPos" => report.wpos = Some(axes(value)?),
                "WCO" => report.wco = Some(axes(value)?),
                "FS" | "F" => report.feed = value.split(',').next()?.parse().ok(),
                _ => {}
            }
        }
        Some(report)
    }
}

/// The GRBL version in a banner such as `Grbl 1.1h ['$' for help]`.
pub(super) fn banner_version(line: &str) -> Option<&str> {
    let mut words = line.split_whitespace();
    let name = words.next()?;
    if !(name == "Grbl" || name == "GrblHAL") || !line.contains("for help") {
        return None;
    }
    words.next()
}

/// What GRBL 1.1 alarm code `code` means.
pub fn alarm_meaning(code: u8) -> &'static str {
    match code {
        1 => "hard limit triggered; the position is likely lost, home again",
        2 => "soft limit: the target exceeds the machine travel; position retained",
        3 => "reset while in motion; the position may be lost, home again",
        4 => "probe fail: the probe is not in the expected initial state",
        5 => "probe fail: the probe did not contact within the programmed travel",
        6 => "homing fail: reset during the homing cycle",
        7 => "homing fail: the safety door was opened during homing",
        8 => "homing fail: pulling off did not clear the limit switch",
        9 => "homing fail: no limit switch within the search distance",
        10 => {
            "homing fail: the second switch of a dual axis was not found (FluidNC: spindle control)"
        }
        // Codes past 10 are FluidNC's.
        11 => "an input pin was active at startup (FluidNC)",
        12 => "homing fail: ambiguous switch (FluidNC)",
        13 => "hard stop (FluidNC)",
        14 => "unhomed: axes with homing configured must be homed first (FluidNC)",
        15 => "initialisation alarm (FluidNC)",
        16 => "I/O expander reset (FluidNC)",
        17 => "G-code error in a macro or file (FluidNC)",
        18 => "probe hit a hard limit (FluidNC)",
        _ => "an alarm code neither GRBL 1.1 nor FluidNC defines",
    }
}

/// What GRBL 1.1 error code `code` means.
pub fn error_meaning(code: u8) -> &'static str {
    match code {
        1 => "expected a command letter",
        2 => "bad number format",
        3 => "invalid '$' statement",
        4 => "negative value",
        5 => "homing is not enabled ($22)",
        6 => "step pulse shorter than 3 µs",
        7 => "EEPROM read failed, defaults restored",
        8 => "'$' command only valid when idle",
        9 => "G-code locked out during alarm or jog",
        10 => "soft limits need homing enabled",
        11 => "line too long",
        12 => "step rate above 30 kHz",
        13 => "safety door open",
        14 => "build info or startup line too long",
        15 => "jog target exceeds the machine travel",
        16 => "invalid jog command",
        17 => "laser mode needs PWM output",
        20 => "unsupported or invalid G-code command",
        21 => "more than one command of a modal group in the block",
        22 => "feed rate not set",
        23 => "command needs an integer value",
        24 => "more than one command needing axis words",
        25 => "repeated word in the block",
        26 => "no axis words where the command needs them",
        27 => "line number out of range",
        28 => "missing P or L value",
        29 => "unsupported work coordinate system",
        30 => "G53 needs G0 or G1",
        31 => "axis words without a motion command",
        32 => "arc without axis words in the plane",
        33 => "invalid motion target",
        34 => "invalid arc radius",
        35 => "arc without offset in the plane",
        36 => "unused value words in the block",
        37 => "tool length offset not on the tool axis",
        38 => "tool number too large",
        _ => "an error code GRBL 1.1 does not define",
    }
}

pub(super) fn describe_alarm(code: &Option<u8>) -> String {
    match code {
        Some(code) => format!("ALARM:{code} ({})", alarm_meaning(*code)),
        None => "the alarm state (no code reported, e.g. the homing lock)".to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::super::error::GrblError;
    use super::*;

    #[test]
    fn status_reports_parse_with_or_without_optional_fields() {
        let report = StatusReport::parse("<Run|MPos:12.500,0.000,-1.250|FS:500,0>").unwrap();
        assert_eq!(report.state, MachineState::Run);
        assert_eq!(report.mpos, Some(vec![12.5, 0.0, -1.25]));
        assert_eq!(report.wpos, None);
        assert_eq!(report.feed, Some(500.0));

        let report = StatusReport::parse(
            "<Hold:0|WPos:1.000,2.000,3.000|Bf:15,128|FS:0,0|WCO:5.000,0.000,0.000|Ov:100,100,100>",
        )
        .unwrap();
        assert_eq!(report.state, MachineState::Hold(0));
        assert_eq!(report.wpos, Some(vec![1.0, 2.0, 3.0]));
        assert_eq!(report.wco, Some(vec![5.0, 0.0, 0.0]));

        assert_eq!(
            StatusReport::parse("<Alarm|MPos:0.000,0.000,0.000|FS:0,0|Pn:X>")
                .unwrap()
                .state,
            MachineState::Alarm
        );
        assert!(StatusReport::parse("ok").is_none());
        assert!(StatusReport::parse("<Idle|MPos:1.0,x,2.0>").is_none());
    }

    #[test]
    fn settings_give_steps_per_revolution_for_the_chosen_axis() {
        let lines: Vec<String> = [
            "$22=1",
            "$25=600.000",
            "$100=88.889",
            "$101=100.000 (y, step/mm)",
            "$110=3600.000",
            "$111=7200.000",
            "$120=50.000",
            "$121=100.000",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let x = GrblSettings::parse(&lines, GrblAxis::X).unwrap();
        assert_eq!(x.steps_per_rev(), 32_000);
        assert!(x.homing_enabled);
        assert_eq!(x.homing_seek_rate, 600.0);
        let y = GrblSettings::parse(&lines, GrblAxis::Y).unwrap();
        assert_eq!(y.steps_per_rev(), 36_000);
        assert_eq!((y.max_rate, y.acceleration), (7200.0, 100.0));
        let z = GrblSettings::parse(&lines, GrblAxis::Z).unwrap_err();
        assert!(z.contains("$102"), "{z}");
    }

    #[test]
    fn banners_are_recognised_and_versioned() {
        assert_eq!(banner_version("Grbl 1.1h ['$' for help]"), Some("1.1h"));
        assert_eq!(
            banner_version("GrblHAL 1.1f ['$' or '$HELP' for help]"),
            Some("1.1f")
        );
        assert_eq!(banner_version("Grbl 0.9j ['$' for help]"), Some("0.9j"));
        assert_eq!(banner_version("[MSG:'$H'|'$X' to unlock]"), None);
    }

    #[test]
    fn firmware_is_told_from_the_banner() {
        assert_eq!(
            GrblFirmware::from_banner("Grbl 3.9 [FluidNC v3.9.1 (wifi) '$' for help]"),
            Some(GrblFirmware::FluidNc {
                version: "v3.9.1".into()
            })
        );
        assert_eq!(
            GrblFirmware::from_banner("Grbl 1.1h ['$' for help]"),
            Some(GrblFirmware::Grbl {
                version: "1.1h".into()
            })
        );
        assert!(matches!(
            GrblFirmware::from_banner("GrblHAL 1.1f ['$' or '$HELP' for help]"),
            Some(GrblFirmware::GrblHal { .. })
        ));
        assert_eq!(GrblFirmware::from_banner("Grbl 0.9j ['$' for help]"), None);
        assert_eq!(GrblFirmware::from_banner("Grbl 3.9 ['$' for help]"), None);
        assert!(alarm_meaning(14).contains("unhomed"));
    }

    #[test]
    fn codes_have_meanings() {
        for code in 1..=9 {
            assert!(!alarm_meaning(code).contains("does not define"), "{code}");
        }
        assert!(alarm_meaning(1).contains("hard limit"));
        assert!(error_meaning(20).contains("unsupported"));
        let e = GrblError::Command {
            port: "/dev/ttyUSB0".into(),
            line: "G5 X1".into(),
            code: 20,
        };
        let text = e.to_string();
        assert!(
            text.contains("/dev/ttyUSB0") && text.contains("G5 X1") && text.contains("error:20")
        );
    }
}
