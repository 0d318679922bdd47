//! `rig doctor`: is this machine ready to scan and reconstruct? One line per check, each OK,
//! WARN or FAIL: rig.toml, the camera backends in this build, GenICam cameras Aravis discovers,
//! serial ports (with USB serial numbers), V4L2 cameras and their exposure/gain controls, the GPU adapter burn can use, free disk in the store root against
//! the profile's scan size, and the calibration's age. Exits non-zero on any FAIL.
//!
//! A machine without a rig (CI, a workstation) gets WARNs, not failures: a missing controller
//! or camera is only a problem when scanning. The verdicts on disk space and calibration age
//! are pure functions ([`disk_check`], [`calibration_age_check`]) so they are tested without
//! a full disk or an old file.

use crate::config::{self, RigConfig, Severity};
use crate::profile::{LightSelection, ScanProfile};
use crate::store::parse_rfc3339;
use anyhow::{Result, bail};
use clap::Args;
/// Free space on the file system of a path (the store measures it too, for its disk-full
/// errors).
pub use reconstruction::files::free_bytes;
use reconstruction::files::human_bytes;
use std::fmt;
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

/// PNG compresses a 16-bit linear frame of an object on a dark background to about this share
/// of its raw size (measured on simulated scans; real noise compresses worse, so it is generous).
pub const PNG_SHARE: f64 = 0.6;
/// A calibration older than this is flagged: LEDs age and mounts drift.
pub const CALIBRATION_MAX_AGE_DAYS: f64 = 30.0;
/// Frame size assumed when no calibration says the camera's (the simulated camera's default).
const ASSUMED_FRAME: (u32, u32) = (612, 512);
/// LEDs assumed for `lights = "all"` when no calibration counts them (the rig's usual 96).
const ASSUMED_LEDS: u16 = 96;

/// Arguments of `rig doctor`.
#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// The scan profile whose scan size is compared with the free disk.
    #[arg(long, default_value = "default")]
    pub profile: String,
    /// Skip the GPU probe.
    #[arg(long)]
    pub no_gpu: bool,
    /// How long the GPU probe may take before it counts as hung, seconds.
    #[arg(long, default_value_t = 60)]
    pub gpu_timeout_s: u64,
}

/// A check's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Status {
    /// Ready.
    Ok,
    /// Works, or will not matter for every use, but worth a look.
    Warn,
    /// Broken: scanning or reconstructing will fail.
    Fail,
}

/// One line of the doctor's report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Check {
    /// What was checked ("serial ports", "camera /dev/video0", …).
    pub subject: String,
    /// The verdict.
    pub status: Status,
    /// What was found, and what to do about it.
    pub detail: String,
}

impl Check {
    fn new(subject: impl Into<String>, status: Status, detail: impl Into<String>) -> Self {
        Self {
            subject: subject.into(),
            status,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for Check {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let word = match self.status {
            Status::Ok => "OK",
            Status::Warn => "WARN",
            Status::Fail => "FAIL",
        };
        write!(f, "{word:<4}  {}: {}", self.subject, self.detail)
    }
}

/// Runs `rig doctor`: prints every check; an error when any failed.
pub fn run(args: DoctorArgs, store_flag: Option<&Path>) -> Result<()> {
    let checks = diagnose(&args, store_flag);
    for check in &checks {
        println!("{check}");
    }
    let failed = checks.iter().filter(|c| c.status == Status::Fail).count();
    if failed > 0 {
        bail!("{failed} check(s) failed");
    }
    Ok(())
}

/// Every check, in report order.
pub fn diagnose(args: &DoctorArgs, store_flag: Option<&Path>) -> Vec<Check> {
    let mut checks = Vec::new();
    let config = config_check(&mut checks);
    checks.push(ports_check(config.as_ref()));
    checks.extend(camera_checks(config.as_ref()));
    if !args.no_gpu {
        checks.push(gpu_check(Duration::from_secs(args.gpu_timeout_s.max(1))));
    }
    let calibration = config.as_ref().and_then(|c| c.calibration.clone());
    let loaded = calibration
        .as_ref()
        .and_then(|p| calibration::file::CalibrationFile::load(p).ok());
    checks.push(store_disk_check(
        args,
        store_flag,
        config.as_ref(),
        loaded.as_ref(),
    ));
    checks.push(match &calibration {
        None => Check::new(
            "calibration",
            Status::Warn,
            "rig.toml names no calibration (`calibration = \"…/calibration.toml\"`); a real-rig scan needs one",
        ),
        Some(path) => calibration_file_check(path, SystemTime::now()),
    });
    checks
}

/// The rig.toml check; returns the parsed configuration when it parses.
fn config_check(checks: &mut Vec<Check>) -> Option<RigConfig> {
    let Some(path) = config::find_rig_toml() else {
        checks.push(Check::new(
            "rig.toml",
            Status::Warn,
            "none in the working directory or ~/.config/rig/: built-in profiles, ./scans, devices from flags",
        ));
        return None;
    };
    let findings = config::check_file(&path);
    let errors: Vec<_> = findings
        .iter()
        .filter(|d| d.severity == Severity::Error)
        .collect();
    checks.push(match (errors.first(), findings.first()) {
        (Some(first), _) => Check::new(
            "rig.toml",
            Status::Fail,
            format!(
                "{} error(s), first: {first} (run `rig config check`)",
                errors.len()
            ),
        ),
        (None, Some(first)) => Check::new(
            "rig.toml",
            Status::Warn,
            format!("{} warning(s), first: {first}", findings.len()),
        ),
        (None, None) => Check::new(
            "rig.toml",
            Status::Ok,
            format!("{} is valid", path.display()),
        ),
    });
    config::load(&path).ok()
}

fn ports_check(config: Option<&RigConfig>) -> Check {
    let ports = rig::available_ports();
    let wanted = config.and_then(|c| c.controller.selector());
    let listing = ports.join(", ");
    match (&wanted, ports.is_empty()) {
        (None, true) => Check::new(
            "serial ports",
            Status::Warn,
            "none found (is the controller plugged in and powered?)",
        ),
        (None, false) => Check::new("serial ports", Status::Ok, listing),
        (Some(wanted), _) => {
            let present = match wanted.strip_prefix("usb:") {
                Some(_) => ports.iter().any(|p| p.contains(wanted.as_str())),
                None => ports
                    .iter()
                    .any(|p| p.split(' ').next() == Some(wanted.as_str())),
            };
            match present {
                true => Check::new(
                    "serial ports",
                    Status::Ok,
                    format!("the controller's {wanted} is here; all: {listing}"),
                ),
                false => Check::new(
                    "serial ports",
                    Status::Warn,
                    format!(
                        "rig.toml's controller {wanted} is not plugged in; ports here: {}",
                        if listing.is_empty() { "none" } else { &listing }
                    ),
                ),
            }
        }
    }
}

fn camera_checks(config: Option<&RigConfig>) -> Vec<Check> {
    // Each backend of the build adds its checks; a build without them (the cluster build) has
    // nothing to add.
    #[cfg_attr(
        not(any(feature = "aravis", all(target_os = "linux", feature = "v4l2"))),
        allow(unused_mut)
    )]
    let mut checks = vec![Check::new(
        "camera backends",
        Status::Ok,
        format!("in this build: {}", rig::camera::BACKENDS.join(", ")),
    )];
    #[cfg(feature = "aravis")]
    checks.push(aravis_check());
    #[cfg(all(target_os = "linux", feature = "v4l2"))]
    checks.extend(v4l2_checks(config));
    #[cfg(not(all(target_os = "linux", feature = "v4l2")))]
    let _ = config;
    checks
}

/// GenICam cameras Aravis discovers (GigE Vision, USB3 Vision), or why it cannot look.
#[cfg(feature = "aravis")]
fn aravis_check() -> Check {
    match rig::aravis::list() {
        Err(e) => Check::new("GenICam cameras", Status::Warn, e.to_string()),
        Ok(devices) if devices.is_empty() => Check::new(
            "GenICam cameras",
            Status::Warn,
            "Aravis finds no GigE Vision or USB3 Vision camera",
        ),
        Ok(devices) => Check::new(
            "GenICam cameras",
            Status::Ok,
            devices
                .iter()
                .map(|d| {
                    format!(
                        "aravis:{} ({} {}, serial {}, {} {})",
                        d.id, d.vendor, d.model, d.serial, d.protocol, d.address
                    )
                })
                .collect::<Vec<_>>()
                .join("; "),
        ),
    }
}

#[cfg(all(target_os = "linux", feature = "v4l2"))]
fn v4l2_checks(config: Option<&RigConfig>) -> Vec<Check> {
    let devices = rig::v4l2::list_devices();
    let wanted = config.and_then(|c| c.camera.device.clone());
    let capture: Vec<_> = devices
        .iter()
        .filter(|d| d.capture != Some(false))
        .collect();
    if capture.is_empty() {
        let detail = match &wanted {
            Some(device) => format!(
                "no V4L2 capture device (rig.toml's camera {device} is not here; a nokhwa: camera is not probed)"
            ),
            None => "no V4L2 capture device (/dev/video*); plug in the camera or use --sim".into(),
        };
        return vec![Check::new("cameras", Status::Warn, detail)];
    }
    capture
        .iter()
        .map(|device| {
            let subject = format!("camera {}", device.path.display());
            let name = match device.driver.as_deref() {
                Some(driver) => format!("{} ({driver})", device.name),
                None => device.name.clone(),
            };
            match rig::v4l2::exposure_and_gain_controls(&device.path) {
                Err(e) => Check::new(subject, Status::Warn, format!("{name}: {e}")),
                Ok(controls) => {
                    let listed: Vec<String> = controls
                        .iter()
                        .map(|c| format!("{} {}..{} (default {})", c.name, c.min, c.max, c.default))
                        .collect();
                    let manual_exposure =
                        controls.iter().any(|c| c.name == "exposure_time_absolute");
                    let status = match manual_exposure {
                        true => Status::Ok,
                        false => Status::Warn,
                    };
                    let note = match manual_exposure {
                        true => "",
                        false => "; no manual exposure control: scans need a fixed exposure",
                    };
                    Check::new(
                        subject,
                        status,
                        format!(
                            "{name}: {}{note}",
                            match listed.is_empty() {
                                true => "no exposure or gain controls".to_string(),
                                false => listed.join(", "),
                            }
                        ),
                    )
                }
            }
        })
        .collect()
}

/// What the wgpu probe found.
#[derive(Debug, Clone, PartialEq)]
pub enum GpuProbe {
    /// A tiny tensor op ran and gave the right answer, in this long (device creation included).
    Works(Duration),
    /// Device creation or the op failed (panicked, or computed garbage).
    Failed(String),
    /// No answer within the time-out (a hung driver).
    TimedOut(Duration),
}

/// Creates burn's wgpu device on the default adapter and computes 1² + 2² + 3² on it, in a
/// thread so a hung driver cannot hang the doctor.
pub fn probe_wgpu(timeout: Duration) -> GpuProbe {
    use burn::tensor::{Device, DeviceKind, Tensor};
    let (tx, rx) = mpsc::channel();
    let spawned = std::thread::Builder::new()
        .name("gpu-probe".into())
        .spawn(move || {
            let started = Instant::now();
            let outcome = std::panic::catch_unwind(|| {
                let device = Device::wgpu(DeviceKind::DefaultDevice);
                let values = Tensor::<1>::from_floats([1.0, 2.0, 3.0], &device);
                (values.clone() * values).sum().into_scalar::<f32>()
            });
            let _ = tx.send(outcome.map(|v| (v, started.elapsed())));
        });
    if let Err(e) = spawned {
        return GpuProbe::Failed(format!("cannot start the probe thread: {e}"));
    }
    match rx.recv_timeout(timeout) {
        Ok(Ok((sum, elapsed))) if (sum - 14.0).abs() < 1e-3 => GpuProbe::Works(elapsed),
        Ok(Ok((sum, _))) => GpuProbe::Failed(format!("1²+2²+3² came out as {sum}, not 14")),
        Ok(Err(panic)) => GpuProbe::Failed(
            panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "the wgpu backend panicked".into()),
        ),
        Err(_) => GpuProbe::TimedOut(timeout),
    }
}

/// Whether the machine has a GPU device node a hardware Vulkan driver could use (DRM render
/// node or NVIDIA device): without one, wgpu can only have found a software driver.
fn hardware_gpu_nodes() -> Vec<String> {
    let mut nodes = Vec::new();
    for (dir, prefix) in [("/dev/dri", "renderD"), ("/dev", "nvidia")] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().to_string();
                if name.starts_with(prefix)
                    && (prefix != "nvidia" || name[6..].parse::<u32>().is_ok())
                {
                    nodes.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    nodes.sort();
    nodes
}

fn gpu_check(timeout: Duration) -> Check {
    let nodes = hardware_gpu_nodes();
    gpu_verdict(&probe_wgpu(timeout), &nodes)
}

/// The verdict on a wgpu probe, given the hardware GPU device nodes the machine has.
pub fn gpu_verdict(probe: &GpuProbe, hardware_nodes: &[String]) -> Check {
    let subject = "GPU (burn wgpu)";
    match probe {
        GpuProbe::Works(t) if !hardware_nodes.is_empty() => Check::new(
            subject,
            Status::Ok,
            format!(
                "wgpu device works ({:.1} s to first result); GPU nodes {}",
                t.as_secs_f64(),
                hardware_nodes.join(", ")
            ),
        ),
        GpuProbe::Works(t) => Check::new(
            subject,
            Status::Warn,
            format!(
                "wgpu works ({:.1} s to first result) but no GPU device node exists, so it runs on a software Vulkan driver (lavapipe): reconstruct with --device cpu (flex is faster there)",
                t.as_secs_f64()
            ),
        ),
        GpuProbe::Failed(why) => Check::new(
            subject,
            Status::Warn,
            format!("no usable wgpu adapter ({why}); reconstruction runs on the CPU (flex)"),
        ),
        GpuProbe::TimedOut(after) => Check::new(
            subject,
            Status::Warn,
            format!(
                "the wgpu probe gave no answer within {} s (hung driver?); reconstruct with --device cpu",
                after.as_secs()
            ),
        ),
    }
}

/// Bytes a scan takes: `views × (lights + dark) × width × height × 2` at [`PNG_SHARE`].
pub fn expected_scan_bytes(views: u64, frames_per_view: u64, width: u32, height: u32) -> u64 {
    let raw = views * frames_per_view * width as u64 * height as u64 * 2;
    (raw as f64 * PNG_SHARE).ceil() as u64
}

/// The verdict on `free_bytes` in the store `root` for scans of `needed_bytes` each
/// (`None`: the free space could not be measured).
pub fn disk_check(root: &Path, free_bytes: Option<u64>, needed_bytes: u64) -> Check {
    let subject = format!("disk {}", root.display());
    match free_bytes {
        None => Check::new(
            subject,
            Status::Warn,
            "cannot measure the free space here".to_string(),
        ),
        Some(free) if free < needed_bytes => Check::new(
            subject,
            Status::Warn,
            format!(
                "{} free, but one scan of this profile needs about {}: free space or choose --store",
                human_bytes(free),
                human_bytes(needed_bytes)
            ),
        ),
        Some(free) => Check::new(
            subject,
            Status::Ok,
            format!(
                "{} free: room for {} scan(s) of about {}",
                human_bytes(free),
                free / needed_bytes.max(1),
                human_bytes(needed_bytes)
            ),
        ),
    }
}

fn store_disk_check(
    args: &DoctorArgs,
    store_flag: Option<&Path>,
    config: Option<&RigConfig>,
    calibration: Option<&calibration::file::CalibrationFile>,
) -> Check {
    let root = config::resolve_store_root(store_flag, config);
    let profile = match config {
        Some(config) => config.profile(&args.profile),
        None => crate::profile::load_profile(&args.profile, None),
    };
    let profile = match profile {
        Ok(profile) => profile,
        Err(e) => {
            return Check::new(
                format!("disk {}", root.display()),
                Status::Fail,
                format!("{e:#}"),
            );
        }
    };
    let leds = calibration
        .and_then(|c| c.lights.as_ref())
        .map_or(ASSUMED_LEDS, |l| {
            l.lights.len().min(u16::MAX as usize) as u16
        });
    let (width, height) = calibration.map_or(ASSUMED_FRAME, |c| {
        (c.camera.model.width, c.camera.model.height)
    });
    let needed = profile_scan_bytes(&profile, leds, width, height);
    disk_check(&root, free_bytes(&root), needed)
}

/// The scan size of `profile` on a rig with `leds` LEDs and frames of `width`×`height`.
pub fn profile_scan_bytes(profile: &ScanProfile, leds: u16, width: u32, height: u32) -> u64 {
    let views = match (&profile.angles_deg, profile.views) {
        (Some(angles), _) => angles.len() as u64,
        (None, Some(n)) => n as u64,
        (None, None) => 0,
    };
    let lights = match &profile.lights {
        LightSelection::All(_) => leds as u64,
        LightSelection::List(list) => list.len() as u64,
    };
    let frames = lights + profile.dark_frame as u64;
    expected_scan_bytes(views, frames, width, height)
}

/// The verdict on the calibration file at `path` as of `now`: unreadable or incomplete files,
/// and the age of its oldest section.
pub fn calibration_file_check(path: &Path, now: SystemTime) -> Check {
    let subject = format!("calibration {}", path.display());
    let file = match calibration::file::CalibrationFile::load(path) {
        Ok(file) => file,
        Err(e) => return Check::new(subject, Status::Fail, e.to_string()),
    };
    let mut check = calibration_age_check(&calibration_date(&file), now);
    check.subject = subject;
    if check.status == Status::Ok
        && let Err(e) = file.require_complete(path)
    {
        check.status = Status::Warn;
        check.detail = format!("{}; {e}", check.detail);
    }
    check
}

/// When the calibration was last made, section by section: the oldest of each section's
/// latest record (a fresh light calibration does not refresh old intrinsics); the file's
/// `created` when it has no history.
pub fn calibration_date(file: &calibration::file::CalibrationFile) -> String {
    let mut latest: std::collections::BTreeMap<&str, (SystemTime, &str)> = Default::default();
    for record in &file.history {
        if let Some(time) = parse_rfc3339(&record.created) {
            let entry = latest
                .entry(record.section.as_str())
                .or_insert((time, &record.created));
            if time > entry.0 {
                *entry = (time, &record.created);
            }
        }
    }
    latest
        .values()
        .min_by_key(|(time, _)| *time)
        .map_or_else(|| file.created.clone(), |(_, text)| text.to_string())
}

/// The verdict on a calibration made at `created` (RFC 3339) as of `now`.
pub fn calibration_age_check(created: &str, now: SystemTime) -> Check {
    let subject = "calibration";
    let Some(made) = parse_rfc3339(created) else {
        return Check::new(
            subject,
            Status::Warn,
            format!("its date {created:?} is not an RFC 3339 time; its age is unknown"),
        );
    };
    match now.duration_since(made) {
        Err(_) => Check::new(
            subject,
            Status::Warn,
            format!("made {created}, in the future: is this machine's clock right?"),
        ),
        Ok(age) => {
            let days = age.as_secs_f64() / 86_400.0;
            match days > CALIBRATION_MAX_AGE_DAYS {
                true => Check::new(
                    subject,
                    Status::Warn,
                    format!(
                        "made {created}, {days:.0} days ago (over {CALIBRATION_MAX_AGE_DAYS:.0}): recalibrate (rig calibrate …)"
                    ),
                ),
                false => Check::new(
                    subject,
                    Status::Ok,
                    format!("made {created}, {days:.1} days ago"),
                ),
            }
        }
    }
}
