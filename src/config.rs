//! `rig.toml`: the rig's configuration — who the rig is, where its controller, camera, lights
//! file and calibration are, where scans are stored, and its scan profiles — and the checks
//! `rig config check` runs on it, each finding placed at `file:line:col`.
//!
//! ```toml
//! [rig]
//! name = "bench-1"
//!
//! [controller]
//! port = "/dev/ttyACM0"        # or: usb_serial = "A1B2C3" (survives re-plugging)
//!
//! [camera]
//! device = "/dev/video0"       # V4L2 path or name, nokhwa:INDEX|NAME, or aravis:ID|SERIAL
//! exposure_us = 10000          # applied when the camera opens
//! gain = 1.0
//! trigger_line = "Line0"       # GenICam (aravis:) cameras: the input wired to the strobe
//!
//! lights = "lights.txt"        # the LED layout file
//! calibration = "calibration.toml"
//! store = "/data/scans"        # default ./scans; --store DIR wins
//!
//! [profiles.glossy]            # see crate::profile
//! views = 24
//! ```
//!
//! Relative paths are relative to the folder holding `rig.toml`, so a configuration means the
//! same wherever `rig` is started. Values from `rig.toml` are the defaults of `rig scan`; its
//! flags win. Lookup order: `./rig.toml`, then `$XDG_CONFIG_HOME/rig/rig.toml` (or
//! `~/.config/rig/rig.toml`).

use crate::profile::ScanProfile;
use anyhow::{Context, Result, bail};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};
use toml::Spanned;

pub use crate::profile::find_rig_toml;

/// The store root when neither `--store` nor `rig.toml` names one.
pub const DEFAULT_STORE: &str = "scans";

/// A parsed `rig.toml`, paths resolved against its folder.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RigConfig {
    /// The file it was read from.
    pub path: PathBuf,
    /// `[rig] name`: the rig's identity, recorded in every scan.
    pub rig_name: Option<String>,
    /// `[controller]`.
    pub controller: ControllerConfig,
    /// `[camera]`.
    pub camera: CameraConfig,
    /// `lights`: the LED layout file.
    pub lights: Option<PathBuf>,
    /// `calibration`: the rig's calibration.toml.
    pub calibration: Option<PathBuf>,
    /// `store`: the scan store root.
    pub store: Option<PathBuf>,
    /// `[profiles.NAME]`.
    pub profiles: BTreeMap<String, ScanProfile>,
}

/// Where the turntable/LED controller is.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ControllerConfig {
    /// A serial device path.
    pub port: Option<String>,
    /// A USB serial number (found wherever it is plugged in).
    pub usb_serial: Option<String>,
}

impl ControllerConfig {
    /// The port selector `rig scan --port` takes: the path, or `usb:SERIAL`.
    pub fn selector(&self) -> Option<String> {
        self.port
            .clone()
            .or_else(|| self.usb_serial.as_ref().map(|s| format!("usb:{s}")))
    }
}

/// The camera and the settings it opens with.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraConfig {
    /// `rig scan --camera`: V4L2 path or name, `nokhwa:INDEX|NAME` or `aravis:ID|SERIAL`.
    pub device: Option<String>,
    /// Exposure applied when the camera opens, microseconds.
    pub exposure_us: Option<u32>,
    /// Gain applied when the camera opens (1 = unity).
    pub gain: Option<f32>,
    /// GenICam cameras: the trigger input (`TriggerSource`, e.g. `Line0`) wired to the
    /// controller's strobe output, for hardware-triggered scans; `None`: software triggers.
    pub trigger_line: Option<String>,
}

impl RigConfig {
    /// The named profile: from this file if it defines it, else a built-in one.
    pub fn profile(&self, name: &str) -> Result<ScanProfile> {
        if let Some(profile) = self.profiles.get(name) {
            return Ok(profile.clone());
        }
        crate::profile::load_profile(name, None).with_context(|| {
            format!(
                "{} defines the profiles {:?}",
                self.path.display(),
                self.profiles.keys().collect::<Vec<_>>()
            )
        })
    }
}

/// How bad a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Severity {
    /// Worth knowing (a device that is not plugged in now); `config check` still passes.
    Warning,
    /// The file is wrong; `config check` fails.
    Error,
}

/// One finding about `rig.toml`, placed in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Diagnostic {
    /// The file.
    pub file: PathBuf,
    /// 1-based line.
    pub line: usize,
    /// 1-based column (characters).
    pub column: usize,
    /// How bad.
    pub severity: Severity,
    /// What is wrong, and what would be right.
    pub message: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kind = match self.severity {
            Severity::Warning => "warning",
            Severity::Error => "error",
        };
        write!(
            f,
            "{}:{}:{}: {kind}: {}",
            self.file.display(),
            self.line,
            self.column,
            self.message
        )
    }
}

/// The 1-based line and column of byte `offset` in `text`.
pub fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..text.floor_char_boundary(offset)];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, before[line_start..].chars().count() + 1)
}

// The file as written: every value keeps its place so a later check can point at it.

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSchema {
    #[serde(default)]
    rig: Option<RigSection>,
    #[serde(default)]
    controller: Option<ControllerSection>,
    #[serde(default)]
    camera: Option<CameraSection>,
    #[serde(default)]
    lights: Option<Spanned<String>>,
    #[serde(default)]
    calibration: Option<Spanned<String>>,
    #[serde(default)]
    store: Option<Spanned<String>>,
    #[serde(default)]
    profiles: BTreeMap<String, Spanned<ScanProfile>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigSection {
    name: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ControllerSection {
    port: Option<Spanned<String>>,
    usb_serial: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraSection {
    device: Option<Spanned<String>>,
    exposure_us: Option<Spanned<u32>>,
    gain: Option<Spanned<f64>>,
    trigger_line: Option<Spanned<String>>,
}

/// A parsed file with its text, so findings can be placed.
struct Parsed {
    path: PathBuf,
    text: String,
    schema: FileSchema,
}

impl Parsed {
    fn diagnostic(&self, span: Range<usize>, severity: Severity, message: String) -> Diagnostic {
        let (line, column) = line_column(&self.text, span.start);
        Diagnostic {
            file: self.path.clone(),
            line,
            column,
            severity,
            message,
        }
    }

    /// A path value of the file, resolved against the file's folder.
    fn resolve(&self, value: &str) -> PathBuf {
        resolve_against(&self.path, value)
    }
}

fn resolve_against(config_file: &Path, value: &str) -> PathBuf {
    let value = Path::new(value);
    match config_file.parent() {
        Some(folder) if value.is_relative() => folder.join(value),
        _ => value.to_path_buf(),
    }
}

/// Reads and parses; a syntax or schema error (unknown key, wrong type) is one diagnostic.
fn parse(path: &Path) -> std::result::Result<Parsed, Diagnostic> {
    let text = std::fs::read_to_string(path).map_err(|e| Diagnostic {
        file: path.to_path_buf(),
        line: 1,
        column: 1,
        severity: Severity::Error,
        message: format!("cannot read the file: {e}"),
    })?;
    match toml::from_str::<FileSchema>(&text) {
        Ok(schema) => Ok(Parsed {
            path: path.to_path_buf(),
            text,
            schema,
        }),
        Err(e) => {
            let (line, column) = line_column(&text, e.span().map_or(0, |s| s.start));
            Err(Diagnostic {
                file: path.to_path_buf(),
                line,
                column,
                severity: Severity::Error,
                message: e.message().trim().to_string(),
            })
        }
    }
}

/// Reads `rig.toml` at `path`. A syntax or schema error names `file:line:col`; files it names
/// are not opened (that is [`check_file`]'s job).
pub fn load(path: &Path) -> Result<RigConfig> {
    let parsed = parse(path).map_err(|d| anyhow::anyhow!("{d}"))?;
    let schema = &parsed.schema;
    // The values `load` hands on are checked as `rig config check` checks them, so a NaN gain
    // or a zero exposure fails here, naming file:line:col, not at the camera. (Files it names
    // and profiles are checked where they are used.)
    let mut found = Vec::new();
    if let Some(controller) = &schema.controller {
        check_controller(&parsed, controller, &mut found);
    }
    if let Some(camera) = &schema.camera {
        check_camera(&parsed, camera, &mut found);
    }
    if let Some(first) = found
        .into_iter()
        .filter(|d| d.severity == Severity::Error)
        .min_by_key(|d| (d.line, d.column))
    {
        bail!("{first}");
    }
    let text = |s: &Option<Spanned<String>>| s.as_ref().map(|v| v.get_ref().clone());
    let path_of = |s: &Option<Spanned<String>>| s.as_ref().map(|v| parsed.resolve(v.get_ref()));
    Ok(RigConfig {
        path: path.to_path_buf(),
        rig_name: schema.rig.as_ref().and_then(|r| text(&r.name)),
        controller: schema
            .controller
            .as_ref()
            .map(|c| ControllerConfig {
                port: text(&c.port),
                usb_serial: text(&c.usb_serial),
            })
            .unwrap_or_default(),
        camera: schema
            .camera
            .as_ref()
            .map(|c| CameraConfig {
                device: text(&c.device),
                exposure_us: c.exposure_us.as_ref().map(|v| *v.get_ref()),
                gain: c.gain.as_ref().map(|v| *v.get_ref() as f32),
                trigger_line: text(&c.trigger_line),
            })
            .unwrap_or_default(),
        lights: path_of(&schema.lights),
        calibration: path_of(&schema.calibration),
        store: path_of(&schema.store),
        profiles: schema
            .profiles
            .iter()
            .map(|(name, profile)| (name.clone(), profile.get_ref().clone()))
            .collect(),
    })
}

/// The `rig.toml` that applies here ([`find_rig_toml`]), parsed; `None` when there is none.
pub fn load_found() -> Result<Option<RigConfig>> {
    find_rig_toml().map(|path| load(&path)).transpose()
}

/// The store root: `--store` if given, else `rig.toml`'s `store`, else `./scans`.
pub fn resolve_store_root(cli_flag: Option<&Path>, config: Option<&RigConfig>) -> PathBuf {
    cli_flag
        .map(Path::to_path_buf)
        .or_else(|| config.and_then(|c| c.store.clone()))
        .unwrap_or_else(|| PathBuf::from(DEFAULT_STORE))
}

/// The store root every command uses (`rig scan`, the queue, …): `--store` if given, else
/// the `store` of the `rig.toml` that applies here, else `./scans`. Fails only on a `rig.toml`
/// that cannot be parsed, rather than silently storing elsewhere.
pub fn store_root(cli_flag: Option<&Path>) -> Result<PathBuf> {
    if let Some(flag) = cli_flag {
        return Ok(flag.to_path_buf());
    }
    Ok(resolve_store_root(None, load_found()?.as_ref()))
}

/// Every finding about the `rig.toml` at `path`: syntax, unknown keys and wrong types (the
/// first such, as parsing stops there), then missing or unreadable files, bad ports and
/// camera settings, and profiles that cannot be planned. Sorted by place in the file.
pub fn check_file(path: &Path) -> Vec<Diagnostic> {
    let parsed = match parse(path) {
        Ok(parsed) => parsed,
        Err(diagnostic) => return vec![diagnostic],
    };
    let mut found = Vec::new();
    let schema = &parsed.schema;
    let error = Severity::Error;

    if let Some(name) = schema.rig.as_ref().and_then(|r| r.name.as_ref())
        && name.get_ref().trim().is_empty()
    {
        found.push(parsed.diagnostic(name.span(), error, "`[rig] name` is empty".into()));
    }
    if let Some(controller) = &schema.controller {
        check_controller(&parsed, controller, &mut found);
    }
    if let Some(camera) = &schema.camera {
        check_camera(&parsed, camera, &mut found);
    }
    if let Some(lights) = &schema.lights {
        let file = parsed.resolve(lights.get_ref());
        if let Err(e) = std::fs::read_to_string(&file) {
            found.push(parsed.diagnostic(
                lights.span(),
                error,
                format!("the lights file {} cannot be read: {e}", file.display()),
            ));
        }
    }
    // The calibration's light count bounds the LED indices profiles may name.
    let mut led_count = None;
    if let Some(calibration) = &schema.calibration {
        let file = parsed.resolve(calibration.get_ref());
        match calibration::file::CalibrationFile::load(&file) {
            Ok(loaded) => {
                led_count = loaded
                    .lights
                    .as_ref()
                    .map(|l| l.lights.len().min(u16::MAX as usize) as u16)
            }
            Err(e) => found.push(parsed.diagnostic(
                calibration.span(),
                error,
                format!("the calibration {} is not usable: {e}", file.display()),
            )),
        }
    }
    if let Some(store) = &schema.store {
        let root = parsed.resolve(store.get_ref());
        if root.exists() && !root.is_dir() {
            found.push(parsed.diagnostic(
                store.span(),
                error,
                format!(
                    "the store {} is a file; it must be a folder (or not exist yet)",
                    root.display()
                ),
            ));
        }
    }
    for (name, profile) in &schema.profiles {
        // `--profile` refuses such a name, so the profile could never be used.
        if let Err(e) = crate::store::check_name("profile", name) {
            found.push(parsed.diagnostic(profile.span(), error, format!("{e}")));
        }
        // Without a calibration the LED count is unknown: check everything else.
        if let Err(e) = profile.get_ref().plan(led_count.unwrap_or(u16::MAX)) {
            found.push(parsed.diagnostic(profile.span(), error, format!("profile {name:?}: {e}")));
        }
    }
    found.sort_by_key(|d| (d.line, d.column));
    found
}

fn check_controller(parsed: &Parsed, section: &ControllerSection, found: &mut Vec<Diagnostic>) {
    let (error, warning) = (Severity::Error, Severity::Warning);
    if let (Some(_), Some(serial)) = (&section.port, &section.usb_serial) {
        found.push(parsed.diagnostic(
            serial.span(),
            error,
            "`[controller]` takes `port` or `usb_serial`, not both".into(),
        ));
    }
    if let Some(port) = &section.port {
        let value = port.get_ref().trim();
        if value.is_empty() {
            found.push(parsed.diagnostic(port.span(), error, "`port` is empty".into()));
        } else if let Some(serial) = value.strip_prefix("usb:") {
            if serial.is_empty() {
                found.push(parsed.diagnostic(
                    port.span(),
                    error,
                    "`port = \"usb:\"` lacks the serial number (usb:SERIAL)".into(),
                ));
            }
        } else if !looks_like_serial_port(value) {
            found.push(parsed.diagnostic(
                port.span(),
                error,
                format!(
                    "`port = {value:?}` is not a serial device path (/dev/ttyACM0, COM3) or usb:SERIAL"
                ),
            ));
        } else if cfg!(unix) && !Path::new(value).exists() {
            found.push(parsed.diagnostic(
                port.span(),
                warning,
                format!(
                    "the port {value} does not exist now (controller unplugged?); ports here: {}",
                    describe_ports()
                ),
            ));
        }
    }
    if let Some(serial) = &section.usb_serial {
        let value = serial.get_ref().trim();
        if value.is_empty() {
            found.push(parsed.diagnostic(serial.span(), error, "`usb_serial` is empty".into()));
        } else if !rig::available_ports()
            .iter()
            .any(|p| p.contains(&format!("usb:{value}")))
        {
            found.push(parsed.diagnostic(
                serial.span(),
                warning,
                format!(
                    "no USB serial port with serial number {value:?} is plugged in now; ports here: {}",
                    describe_ports()
                ),
            ));
        }
    }
}

fn looks_like_serial_port(value: &str) -> bool {
    value.starts_with('/')
        || value
            .strip_prefix("COM")
            .is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()))
}

fn describe_ports() -> String {
    let ports = rig::available_ports();
    match ports.is_empty() {
        true => "none".into(),
        false => ports.join(", "),
    }
}

fn check_camera(parsed: &Parsed, section: &CameraSection, found: &mut Vec<Diagnostic>) {
    let (error, warning) = (Severity::Error, Severity::Warning);
    if let Some(device) = &section.device {
        let value = device.get_ref().trim();
        if value.is_empty() {
            found.push(parsed.diagnostic(device.span(), error, "`device` is empty".into()));
        } else if value.contains('/')
            && !value.starts_with("nokhwa:")
            && !value.starts_with("aravis:")
            && !Path::new(value).exists()
        {
            found.push(parsed.diagnostic(
                device.span(),
                warning,
                format!("the camera {value} does not exist now (unplugged?)"),
            ));
        }
    }
    if let Some(exposure) = &section.exposure_us
        && *exposure.get_ref() == 0
    {
        found.push(parsed.diagnostic(
            exposure.span(),
            error,
            "`exposure_us` must be at least 1 microsecond".into(),
        ));
    }
    if let Some(gain) = &section.gain {
        let value = *gain.get_ref();
        if !(value.is_finite() && value > 0.0) {
            found.push(parsed.diagnostic(
                gain.span(),
                error,
                format!("`gain = {value}` must be a positive number (1 = unity)"),
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_become_lines_and_columns() {
        let text = "a = 1\nbé = 2\n";
        assert_eq!(line_column(text, 0), (1, 1));
        assert_eq!(line_column(text, 6), (2, 1));
        // Columns count characters, not bytes: `=` follows "bé ".
        assert_eq!(line_column(text, text.find('=').unwrap()), (1, 3));
        assert_eq!(line_column(text, 10), (2, 4));
    }

    #[test]
    fn the_store_flag_wins_over_rig_toml_which_wins_over_the_default() {
        let config = RigConfig {
            store: Some(PathBuf::from("/data/scans")),
            ..RigConfig::default()
        };
        assert_eq!(
            resolve_store_root(Some(Path::new("x")), Some(&config)),
            PathBuf::from("x")
        );
        assert_eq!(
            resolve_store_root(None, Some(&config)),
            PathBuf::from("/data/scans")
        );
        assert_eq!(
            resolve_store_root(None, Some(&RigConfig::default())),
            PathBuf::from(DEFAULT_STORE)
        );
        assert_eq!(resolve_store_root(None, None), PathBuf::from("scans"));
    }

    #[test]
    fn loading_refuses_a_bad_camera_or_controller_value_naming_file_line_and_value() {
        let dir = std::env::temp_dir().join(format!("config-load-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rig.toml");
        for (text, expected) in [
            ("[camera]\ngain = nan\n", ":2:8: error: `gain = NaN`"),
            ("[camera]\nexposure_us = 0\n", ":2:15: error: `exposure_us`"),
            (
                "[controller]\nport = \"\"\n",
                ":2:8: error: `port` is empty",
            ),
        ] {
            std::fs::write(&path, text).unwrap();
            let message = load(&path).unwrap_err().to_string();
            assert!(
                message.contains("rig.toml") && message.contains(expected),
                "{text:?}: {message}"
            );
        }
        std::fs::write(&path, "[camera]\ngain = 2.0\nexposure_us = 500\n").unwrap();
        assert_eq!(load(&path).unwrap().camera.gain, Some(2.0));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_usb_serial_becomes_a_port_selector() {
        let controller = ControllerConfig {
            port: None,
            usb_serial: Some("A1B2".into()),
        };
        assert_eq!(controller.selector().as_deref(), Some("usb:A1B2"));
    }
}
