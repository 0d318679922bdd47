//! The scan store: one self-contained folder per scan, written so that no committed frame is
//! ever lost or silently corrupted.
//!
//! ```text
//! <object>/<YYYYmmdd-HHMMSS>/
//!   scan.toml          object, views, lights, camera settings, software version, state
//!   calibration.toml   the calibration the scan was taken with (a copy, never a link)
//!   journal.jsonl      append-only, one line per committed frame
//!   views/v000/dark.png, views/v000/l000.png … (16-bit linear PNG)
//!   gt/                ground truth, for simulated scans only
//! ```
//!
//! A frame is committed by writing a temporary file, fsync, rename, fsync of the folder, then
//! appending its journal line (view, light, exposure, SHA-256, times) and fsync of the journal.
//! A frame on disk without a journal line is therefore not committed, and a journal line always
//! names a complete file whose checksum it holds. Nothing overwrites a committed frame.
//!
//! One process at a time works on a scan folder: capture, resume and reconstruction hold
//! [`ScanLock`] (`scan.lock`, an `flock` that dies with its holder, so a killed scan can be
//! resumed at once). Nothing read from a folder is trusted to stay inside it: a journal line
//! must name its own frame's file, frames must be regular files reached without symbolic links,
//! and a torn last journal line (power lost mid-append) is cut off before anything appends.

pub mod radiometry;

use anyhow::{Context, Result, bail};
use calibration::file::CalibrationFile;
use formats::png16::encode_png16;
use reconstruction::files::{sync_dir, write_atomically, write_error};
use reconstruction::scan::{self, CALIBRATION, Frame, MANIFEST, ScanLayout, refuse_symlink};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::fs::{File, OpenOptions};
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Name of the journal.
pub use reconstruction::scan::JOURNAL;
/// Name of the scan folder's lock file (see [`ScanLock`]).
pub const LOCK: &str = "scan.lock";
/// Folder of a scan where a resume keeps damaged and uncommitted frame files.
pub const QUARANTINE: &str = "quarantine";
/// The longest object or profile name: an object name becomes a folder name, and a name
/// longer than a line of `rig queue list` is a mistake rather than a description.
pub const MAX_NAME_CHARS: usize = 64;

/// Checks an object or profile name (`what` says which, for the message): it names a folder
/// of the store, so it must be one plain folder name — not empty, no path separators, no
/// `..`, not absolute, not hidden (`.queue` is the store's own) — of letters, digits, `-`, `_`
/// and `.`, at most [`MAX_NAME_CHARS`] characters.
pub fn check_name(what: &str, name: &str) -> Result<()> {
    let reason = if name.is_empty() {
        Some("it is empty".to_string())
    } else if name.starts_with('/') || name.starts_with('\\') || Path::new(name).is_absolute() {
        Some("it is an absolute path".to_string())
    } else if name.contains(['/', '\\']) {
        Some("it contains a path separator".to_string())
    } else if name.contains("..") {
        Some("it contains `..`".to_string())
    } else if name.starts_with('.') {
        Some("it starts with `.` (a hidden folder)".to_string())
    } else if name.chars().count() > MAX_NAME_CHARS {
        Some(format!("it is longer than {MAX_NAME_CHARS} characters"))
    } else {
        name.chars()
            .find(|c| !(c.is_alphanumeric() || matches!(c, '-' | '_' | '.')))
            .map(|c| format!("it contains {c:?}"))
    };
    match reason {
        Some(reason) => bail!(
            "{what} name {name:?} is not allowed: {reason}; use letters, digits, `-`, `_` and `.` (not first), at most {MAX_NAME_CHARS} characters"
        ),
        None => Ok(()),
    }
}

/// Exclusive use of a scan folder by this process, for as long as the value lives: capture,
/// resume and reconstruction take it, so a second one of the same scan fails at once instead
/// of capturing frames twice or reading half a scan. It is an `flock` on [`LOCK`], which the
/// kernel drops when its holder dies however it dies (a SIGKILLed scan can be resumed at
/// once; a stale lock file is no lock). The holder's pid and purpose are written into the
/// file only for the message of the one refused.
#[derive(Debug)]
pub struct ScanLock {
    dir: PathBuf,
    _file: File,
}

impl ScanLock {
    /// Locks the scan folder `dir` for `purpose` ("capture", "reconstruction"), or fails at
    /// once naming the process that holds it.
    pub fn acquire(dir: &Path, purpose: &str) -> Result<Self> {
        if !dir.is_dir() {
            bail!("scan folder {} does not exist", dir.display());
        }
        let path = dir.join(LOCK);
        refuse_symlink(&path)?;
        let mut file = Self::open(&path)
            .with_context(|| format!("cannot open the scan's lock file {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = match holder.split_whitespace().collect::<Vec<_>>().as_slice() {
                    [pid, purpose @ ..] if !purpose.is_empty() => {
                        format!("pid {pid} ({})", purpose.join(" "))
                    }
                    [pid] => format!("pid {pid}"),
                    // Locked a moment ago and not yet written.
                    _ => "another process".to_string(),
                };
                bail!(
                    "scan folder {} is in use by {holder}: {} is locked; one process at a time captures, resumes or reconstructs a scan, so wait for it to end or stop it",
                    dir.display(),
                    path.display()
                );
            }
            Err(std::fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| writeln!(file, "{} {purpose}", std::process::id()))
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            _file: file,
        })
    }

    /// Like [`ScanLock::acquire`], but a folder this process may not write to (read-only
    /// media, another user's archive) is read without a lock: `None`. For readers that write
    /// elsewhere; nothing can capture into such a folder either.
    pub fn acquire_if_writable(dir: &Path, purpose: &str) -> Result<Option<Self>> {
        if dir.is_dir()
            && let Err(e) = Self::open(&dir.join(LOCK))
            && matches!(
                e.kind(),
                std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
            )
        {
            tracing::warn!(folder = %dir.display(), "cannot write the scan's lock file ({e}); reading it unlocked");
            return Ok(None);
        }
        Self::acquire(dir, purpose).map(Some)
    }

    fn open(path: &Path) -> std::io::Result<File> {
        OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
    }

    /// The locked scan folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

/// Where a scan stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScanState {
    /// Frames are being captured (or the capture was interrupted: resume it).
    Capturing,
    /// Every frame was committed.
    Complete,
}

/// `scan.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScanManifest {
    /// What was scanned.
    pub object: String,
    /// The scan profile used.
    pub profile: String,
    /// Which rig (or "simulated").
    pub rig: String,
    /// Program and version that captured it.
    pub software: String,
    /// When the scan started (RFC 3339, UTC).
    pub started: String,
    /// Capture state.
    pub state: ScanState,
    /// Turntable angles of the views, degrees.
    pub view_angles_deg: Vec<f64>,
    /// LED indices lit, in capture order (frame `lNNN` is LED NNN).
    pub lights: Vec<u16>,
    /// Whether each view has a dark frame.
    pub dark_frames: bool,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Exposure, microseconds (the base exposure; each journal line records the one used).
    pub exposure_us: u32,
    /// Analogue gain.
    pub gain: f32,
    /// The rest of the capture plan, so a resumed scan captures exactly what was planned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan: Option<PlanSettings>,
    /// For simulated scans: the scene, so a resumed scan renders the same object.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulation: Option<SimulationSettings>,
    /// For scans on a real rig: the devices, so a resumed scan reconnects to them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hardware: Option<HardwareSettings>,
    /// The LED lit again before and after every view's lights (frames `ref-before.png` and
    /// `ref-after.png`), which measure the LEDs' drift; absent: no reference frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_led: Option<u16>,
    /// What the scan's own frames measured of its light (LED drift, ambient light), written
    /// when the scan completes; see [`calibration::scan_radiometry`] for why it lives here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radiometry: Option<calibration::scan_radiometry::ScanRadiometry>,
}

/// The devices of a scan on a real rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HardwareSettings {
    /// Controller port (path or usb:SERIAL).
    pub port: String,
    /// Camera (V4L2 path or name).
    pub camera: String,
    /// GRBL turntable port, if the turntable is a G-code one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grbl_port: Option<String>,
    /// The camera the scan was started with (vendor, model, serial), where its backend tells;
    /// a resume with another camera is refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_identity: Option<rig::camera::CameraIdentity>,
    /// LEDs of the controller the scan was started on; a resume on a controller with another
    /// count is refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub led_count: Option<u16>,
    /// The controller board the scan was started on, where it reports one (`board SERIAL`); a
    /// resume on another board is refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller_identity: Option<String>,
}

impl HardwareSettings {
    /// Whether `lights` is the controller this scan was started with (its LED count and board,
    /// where recorded) and has every LED of `planned`; the error names both values.
    pub fn check_same_controller(
        &self,
        lights: &dyn rig::LightArray,
        planned: &[u16],
    ) -> Result<()> {
        let now = lights.led_count();
        if let Some(recorded) = self.led_count
            && recorded != now
        {
            bail!(
                "this scan was started on a controller with {recorded} LEDs, but the controller on {} has {now}; resume it on the same rig",
                self.port
            );
        }
        if let (Some(recorded), Some(now)) = (&self.controller_identity, lights.identity())
            && *recorded != now
        {
            bail!(
                "this scan was started on controller {recorded}, but {} is now {now}; resume it on the same rig",
                self.port
            );
        }
        if let Some(&led) = planned.iter().find(|&&led| led >= now) {
            bail!(
                "this scan lights LED {led}, but the controller on {} has {now} LEDs (0–{}); resume it on the same rig",
                self.port,
                now.saturating_sub(1)
            );
        }
        Ok(())
    }

    /// Whether `camera` (its identity and frame size) is the one this scan was started with,
    /// `(width, height)` being the scan's frame size; the error names both cameras.
    pub fn check_same_camera(
        &self,
        (width, height): (u32, u32),
        identity: Option<&rig::camera::CameraIdentity>,
        resolution: (u32, u32),
    ) -> Result<()> {
        if let (Some(recorded), Some(now)) = (&self.camera_identity, identity)
            && recorded != now
        {
            anyhow::bail!(
                "this scan was started with camera {recorded} ({}), but {} is now {now}; resume it with the same camera",
                self.camera,
                self.camera
            );
        }
        if resolution != (width, height) {
            anyhow::bail!(
                "this scan's frames are {width}×{height}, but camera {} now delivers {}×{}; resume it with the same camera and format",
                self.camera,
                resolution.0,
                resolution.1
            );
        }
        Ok(())
    }
}

/// The capture plan beyond views and lights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanSettings {
    /// LED level.
    pub level: u16,
    /// How exposure is chosen.
    pub exposure: rig::sequencer::ExposurePlan,
    /// Settle time after each move, ms.
    pub settle_ms: u64,
    /// Frames discarded after each change of lighting.
    pub discard_frames: u32,
    /// Extra attempts per frame.
    pub retries: u32,
    /// Strobe + camera trigger where supported.
    #[serde(default)]
    pub hardware_trigger: bool,
    /// HDR exposure multipliers (empty: plain frames).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hdr_brackets: Vec<f64>,
}

/// The simulated scene of a simulated scan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulationSettings {
    /// Mesh file, or "demo".
    pub mesh: String,
    /// Material preset.
    pub material: String,
    /// Fast turntable and zero-latency camera.
    pub fast: bool,
    /// Virtual camera frame rate, if set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_fps: Option<f64>,
    /// LEDs on the simulated rig (their layout depends on the count).
    pub leds: u16,
    /// A calibration target shown instead of the object (`board`, `chrome-sphere`,
    /// `matte-sphere`), for calibration captures.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    /// Room light injected (radiance on every pixel, photometric-stereo units).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ambient: Option<f32>,
    /// LED drift injected: `[start, end, frames]`, see `sim::LedDrift`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub led_drift: Option<[f64; 3]>,
}

/// A manifest check's failure: `field = value: why`.
fn fail<T: std::fmt::Debug>(field: &str, value: T, why: &str) -> std::result::Result<(), String> {
    Err(format!("{field} = {value:?}: {why}"))
}

impl ScanManifest {
    /// The manifest of a new scan of `object` that will capture `plan` at `frame_size`; the
    /// profile, rig and simulation fields are left for the caller to name.
    pub fn for_plan(
        object: &str,
        plan: &rig::sequencer::ScanPlan,
        (width, height): (u32, u32),
        now: SystemTime,
    ) -> Self {
        let base_exposure = match &plan.exposure {
            rig::sequencer::ExposurePlan::Fixed(us) => *us,
            rig::sequencer::ExposurePlan::PerLight(list) => list.iter().copied().max().unwrap_or(0),
            rig::sequencer::ExposurePlan::Auto { start_us, .. } => *start_us,
        };
        Self {
            object: object.to_string(),
            profile: String::new(),
            rig: String::new(),
            software: format!("mvps-rig {}", env!("CARGO_PKG_VERSION")),
            started: rfc3339(now),
            state: ScanState::Capturing,
            view_angles_deg: plan.views.iter().map(|a| a.to_degrees()).collect(),
            lights: plan.lights.clone(),
            dark_frames: plan.dark_frames,
            width,
            height,
            exposure_us: base_exposure,
            gain: 1.0,
            plan: Some(PlanSettings {
                level: plan.level,
                exposure: plan.exposure.clone(),
                settle_ms: plan.settle.as_millis() as u64,
                discard_frames: plan.discard_frames,
                retries: plan.retries,
                hardware_trigger: plan.hardware_trigger,
                hdr_brackets: plan.hdr_brackets.clone(),
            }),
            simulation: None,
            hardware: None,
            reference_led: plan.reference_led,
            radiometry: None,
        }
    }

    /// The frame layout the reconstruction reads (the fields of [`ScanLayout`]).
    pub fn layout(&self) -> ScanLayout {
        ScanLayout {
            view_angles_deg: self.view_angles_deg.clone(),
            lights: self.lights.clone(),
            dark_frames: self.dark_frames,
            width: self.width,
            height: self.height,
            radiometry: self.radiometry.clone(),
        }
    }

    /// Checks what serde cannot: the layout's checks ([`ScanLayout::validate`]), then the
    /// capture settings: numbers finite and in range, counts consistent with each
    /// other. The error is `field = value: why`, for the caller to prefix with the file.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.layout().validate()?;
        if !(self.gain.is_finite() && self.gain > 0.0) {
            return fail("gain", self.gain, "not a positive finite gain");
        }
        if let Some(plan) = &self.plan {
            self.validate_plan(plan)?;
        }
        self.validate_leds()
    }

    /// The capture plan's numbers: a lit level, exposures of at least 1 µs (one per light),
    /// bounded waits, retries and brackets.
    fn validate_plan(&self, plan: &PlanSettings) -> std::result::Result<(), String> {
        if plan.level == 0 {
            return fail("plan.level", plan.level, "an LED at level 0 is off");
        }
        match &plan.exposure {
            rig::sequencer::ExposurePlan::Fixed(0) => {
                return fail("plan.exposure.Fixed", 0, "an exposure is at least 1 µs");
            }
            rig::sequencer::ExposurePlan::PerLight(list) if list.len() != self.lights.len() => {
                return fail(
                    "plan.exposure.PerLight",
                    list.len(),
                    &format!(
                        "one exposure per light, and there are {}",
                        self.lights.len()
                    ),
                );
            }
            rig::sequencer::ExposurePlan::PerLight(list) if list.contains(&0) => {
                return fail("plan.exposure.PerLight", 0, "an exposure is at least 1 µs");
            }
            rig::sequencer::ExposurePlan::Auto { start_us, min_us }
                if *min_us == 0 || min_us > start_us =>
            {
                return fail(
                    "plan.exposure.Auto",
                    (start_us, min_us),
                    "needs 1 ≤ min_us ≤ start_us",
                );
            }
            _ => {}
        }
        if plan.settle_ms > 3_600_000 {
            return fail("plan.settle_ms", plan.settle_ms, "more than an hour");
        }
        if plan.discard_frames > 1_000 {
            return fail("plan.discard_frames", plan.discard_frames, "more than 1000");
        }
        if plan.retries > 1_000 {
            return fail("plan.retries", plan.retries, "more than 1000");
        }
        if plan.hdr_brackets.len() > 16 {
            return fail(
                "plan.hdr_brackets",
                plan.hdr_brackets.len(),
                "more than 16 brackets",
            );
        }
        if let Some(m) = plan
            .hdr_brackets
            .iter()
            .find(|m| !(m.is_finite() && **m > 0.0 && **m <= 1e6))
        {
            return fail(
                "plan.hdr_brackets",
                m,
                "an exposure multiplier is finite, above 0 and at most 1e6",
            );
        }
        Ok(())
    }

    /// The LEDs the scan names against the LEDs its rig has (simulated or recorded hardware).
    fn validate_leds(&self) -> std::result::Result<(), String> {
        let max_led = self.lights.iter().copied().max();
        let leds = self
            .simulation
            .as_ref()
            .map(|s| (s.leds, "simulation.leds"))
            .or_else(|| {
                let hardware = self.hardware.as_ref()?;
                Some((hardware.led_count?, "hardware.led_count"))
            });
        if let (Some(led), Some((leds, field))) = (self.reference_led, leds)
            && led >= leds
        {
            return fail(
                "reference_led",
                led,
                &format!("the rig has {leds} LEDs ({field})"),
            );
        }
        if let Some(simulation) = &self.simulation {
            let leds = simulation.leds;
            if leds == 0 || leds as usize > firmware_protocol::MAX_LEDS {
                return fail(
                    "simulation.leds",
                    leds,
                    &format!(
                        "the simulated controller drives 1 to {} LEDs",
                        firmware_protocol::MAX_LEDS
                    ),
                );
            }
            if let Some(led) = max_led.filter(|&led| led >= leds) {
                return fail(
                    "lights",
                    led,
                    &format!("the simulated rig has {leds} LEDs (simulation.leds)"),
                );
            }
            if let Some(fps) = simulation.camera_fps
                && !(fps.is_finite() && fps > 0.0 && fps <= 10_000.0)
            {
                return fail(
                    "simulation.camera_fps",
                    fps,
                    "not a frame rate in (0, 10000]",
                );
            }
        }
        if let Some(leds) = self.hardware.as_ref().and_then(|h| h.led_count)
            && let Some(led) = max_led.filter(|&led| led >= leds)
        {
            return fail(
                "lights",
                led,
                &format!("the rig's controller has {leds} LEDs (hardware.led_count)"),
            );
        }
        Ok(())
    }

    /// Every frame the scan is meant to hold, in capture order.
    pub fn planned_frames(&self) -> Vec<(usize, FrameKind)> {
        (0..self.view_angles_deg.len())
            .flat_map(|view| {
                rig::sequencer::view_frames(
                    self.dark_frames,
                    self.reference_led,
                    &self.lights,
                    view,
                )
            })
            .collect()
    }
}

pub use rig::sequencer::{FrameKind, ReferenceAt};

/// The reconstruction's name for a captured frame.
pub fn frame_of(kind: FrameKind) -> Frame {
    match kind {
        FrameKind::Dark => Frame::Dark,
        FrameKind::Light(led) => Frame::Light(led),
        FrameKind::Reference(ReferenceAt::BeforeLights) => Frame::ReferenceBeforeLights,
        FrameKind::Reference(ReferenceAt::AfterLights) => Frame::ReferenceAfterLights,
    }
}

/// File name of a frame within its view folder.
pub fn frame_file_name(kind: FrameKind) -> String {
    scan::frame_file_name(frame_of(kind))
}

/// One line of `journal.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalEntry {
    /// View index.
    pub view: usize,
    /// Which frame.
    pub frame: FrameKind,
    /// Path relative to the scan folder.
    pub file: String,
    /// Exposure, microseconds.
    pub exposure_us: u32,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    /// When the camera captured it (RFC 3339).
    pub captured: String,
    /// When it was committed (RFC 3339).
    pub committed: String,
    /// Times the frame was taken again because its lighting was disturbed during the exposure
    /// (the disturbed takes were discarded); absent when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub retakes: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// Relative path of a frame in a scan folder.
pub fn frame_path(view: usize, kind: FrameKind) -> PathBuf {
    scan::frame_path(view, frame_of(kind))
}

/// A scan folder open for writing.
pub struct ScanWriter {
    dir: PathBuf,
    journal: File,
    manifest: ScanManifest,
    /// Held for as long as frames may be committed.
    _lock: ScanLock,
}

impl ScanWriter {
    /// Creates a new scan folder `dir` (which must not exist yet) with its manifest and
    /// calibration copy.
    pub fn create(
        dir: &Path,
        manifest: ScanManifest,
        calibration: &CalibrationFile,
    ) -> Result<Self> {
        if dir.exists() {
            bail!(
                "scan folder {} already exists; nothing overwrites a scan",
                dir.display()
            );
        }
        // Build the folder under a temporary name and rename it into place, so a scan folder
        // either does not exist or has its manifest, calibration and journal.
        let staging = staging_dir(dir);
        let _ = std::fs::remove_dir_all(&staging);
        let staged = (|| {
            std::fs::create_dir_all(staging.join("views"))
                .map_err(|e| write_error(e, "create scan folder", &staging))?;
            write_atomically(&staging.join(CALIBRATION), calibration.to_toml().as_bytes())?;
            write_manifest(&staging, &manifest)?;
            File::create(staging.join(JOURNAL))
                .map_err(|e| write_error(e, "create the journal", &staging.join(JOURNAL)))?;
            // Locked before the folder appears under its name, so no resume can slip in
            // between; the flock is on the file, which the rename does not change.
            let staged_lock = ScanLock::acquire(&staging, "capture")?;
            sync_dir(&staging)?;
            Ok::<_, anyhow::Error>(staged_lock)
        })();
        let staged_lock = match staged {
            Ok(lock) => lock,
            Err(e) => {
                // A half-made folder (a full disk, say) is not a scan: leave nothing of it.
                let _ = std::fs::remove_dir_all(&staging);
                return Err(e);
            }
        };
        std::fs::rename(&staging, dir)
            .with_context(|| format!("cannot create scan folder {}", dir.display()))?;
        if let Some(parent) = dir.parent() {
            sync_dir(parent)?;
        }
        let lock = ScanLock {
            dir: dir.to_path_buf(),
            ..staged_lock
        };
        Self::reopen_locked(lock)
    }

    /// The scan folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Encodes and commits one 16-bit mono frame; returns its journal line once it is durable.
    pub fn commit_frame(
        &mut self,
        view: usize,
        kind: FrameKind,
        width: u32,
        height: u32,
        samples: &[u16],
        captured: SystemTime,
    ) -> Result<JournalEntry> {
        let relative = frame_path(view, kind);
        let png = encode_png16(width, height, samples)
            .with_context(|| format!("encoding {}", relative.display()))?;
        let exposure_us = self.manifest.exposure_us;
        self.commit_encoded(view, kind, &png, exposure_us, captured)
    }

    /// Commits an already encoded PNG (encoding can run on other threads than committing).
    pub fn commit_encoded(
        &mut self,
        view: usize,
        kind: FrameKind,
        png: &[u8],
        exposure_us: u32,
        captured: SystemTime,
    ) -> Result<JournalEntry> {
        self.commit_retaken(view, kind, png, exposure_us, captured, 0)
    }

    /// [`ScanWriter::commit_encoded`] of a frame taken `retakes` more times than once (its
    /// lighting was disturbed during those takes): the journal line records it.
    pub fn commit_retaken(
        &mut self,
        view: usize,
        kind: FrameKind,
        png: &[u8],
        exposure_us: u32,
        captured: SystemTime,
        retakes: u32,
    ) -> Result<JournalEntry> {
        let relative = frame_path(view, kind);
        let path = self.dir.join(&relative);
        if path.exists() {
            bail!(
                "{} is already committed; nothing overwrites a committed frame",
                path.display()
            );
        }
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| write_error(e, "create", parent))?;
        }
        write_atomically(&path, png)?;
        let entry = JournalEntry {
            view,
            frame: kind,
            file: relative.to_string_lossy().into_owned(),
            exposure_us,
            sha256: hex(&Sha256::digest(png)),
            captured: rfc3339(captured),
            committed: rfc3339(SystemTime::now()),
            retakes,
        };
        let mut line = serde_json::to_string(&entry).context("serialising a journal line")?;
        line.push('\n');
        let journal_path = self.dir.join(JOURNAL);
        let length_before = self
            .journal
            .metadata()
            .map(|m| m.len())
            .with_context(|| format!("cannot read journal {}", journal_path.display()))?;
        if let Err(e) = self
            .journal
            .write_all(line.as_bytes())
            .and_then(|()| self.journal.sync_data())
        {
            // Not committed: take back the part of the line that reached the journal (a resume
            // would cut it off as torn anyway) and the frame file no line commits, so the
            // folder holds exactly the committed frames.
            let _ = self
                .journal
                .set_len(length_before)
                .and_then(|()| self.journal.sync_data());
            let _ = std::fs::remove_file(&path);
            return Err(write_error(e, "append to journal", &journal_path));
        }
        Ok(entry)
    }

    /// Re-opens an interrupted scan for appending, locking it first (fails at once if another
    /// process holds it). A resume that has already locked the folder for [`prepare_resume`]
    /// uses [`ScanWriter::reopen_locked`].
    pub fn reopen(dir: &Path) -> Result<Self> {
        Self::reopen_locked(ScanLock::acquire(dir, "capture")?)
    }

    /// Re-opens the locked scan folder for appending. A torn last journal line is cut off
    /// first, so the next line starts a line of its own.
    pub fn reopen_locked(lock: ScanLock) -> Result<Self> {
        let dir = lock.dir().to_path_buf();
        let manifest = read_manifest(&dir)?;
        cut_torn_journal_tail(&lock)?;
        let journal_path = dir.join(JOURNAL);
        let journal = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&journal_path)
            .with_context(|| format!("cannot open journal {}", journal_path.display()))?;
        Ok(Self {
            dir,
            journal,
            manifest,
            _lock: lock,
        })
    }

    /// The manifest being written.
    pub fn manifest(&self) -> &ScanManifest {
        &self.manifest
    }

    /// Marks the scan complete, with what its frames measured of its light
    /// ([`radiometry::measure`]); a scan whose radiometry cannot be measured still
    /// completes, its warning logged.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.manifest.state = ScanState::Complete;
        match radiometry::measure(&self.dir) {
            Ok(radiometry) => {
                for warning in &radiometry.warnings {
                    tracing::warn!("{warning}");
                }
                self.manifest.radiometry = Some(radiometry).filter(|r| *r != Default::default());
            }
            Err(error) => tracing::warn!(
                "{}: could not measure the scan's LED drift and ambient light: {error:#}",
                self.dir.display()
            ),
        }
        write_manifest(&self.dir, &self.manifest)?;
        Ok(self.dir)
    }
}

fn write_manifest(dir: &Path, manifest: &ScanManifest) -> Result<()> {
    let text = toml::to_string_pretty(manifest).context("serialising scan.toml")?;
    write_atomically(&dir.join(MANIFEST), text.as_bytes())
}

/// Reads a scan's manifest, validated ([`ScanManifest::validate`]): an edited or damaged
/// `scan.toml` fails here, naming the file, the field and its value, rather than as a huge
/// allocation, a panic or a plan that lights the wrong LEDs later on.
pub fn read_manifest(dir: &Path) -> Result<ScanManifest> {
    let path = dir.join(MANIFEST);
    refuse_symlink(&path)?;
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let manifest: ScanManifest = toml::from_str(&text)
        .with_context(|| format!("{} is not a valid scan manifest", path.display()))?;
    manifest
        .validate()
        .map_err(|problem| anyhow::anyhow!("{}: {problem}", path.display()))?;
    Ok(manifest)
}

/// Reads a scan's journal. A last line without its newline is torn (power lost mid-append)
/// and ignored whether or not it parses: its append never completed, so its frame was never
/// committed. Every line must name its own frame's file (`views/vNNN/…png`), so no journal can
/// point a reader, or a resume's quarantine, outside the scan folder.
pub fn read_journal(dir: &Path) -> Result<Vec<JournalEntry>> {
    let path = journal_path(dir)?;
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let complete = match text.rfind('\n') {
        Some(end) => &text[..end],
        None => "",
    };
    let mut entries = Vec::new();
    if complete.is_empty() {
        return Ok(entries);
    }
    for (n, line) in complete.split('\n').enumerate() {
        let entry: JournalEntry = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not a journal line", path.display(), n + 1))?;
        let expected = frame_path(entry.view, entry.frame);
        if !Path::new(&entry.file)
            .components()
            .eq(expected.components())
        {
            bail!(
                "{} line {}: file {:?} is not view {}'s {} ({}); a journal line names only its own frame's file inside the scan folder",
                path.display(),
                n + 1,
                entry.file,
                entry.view,
                frame_file_name(entry.frame),
                expected.display()
            );
        }
        entries.push(entry);
    }
    Ok(entries)
}

/// The journal of the scan folder `dir`, refused if it is a symbolic link (appends would land
/// outside the folder).
fn journal_path(dir: &Path) -> Result<PathBuf> {
    let path = dir.join(JOURNAL);
    refuse_symlink(&path)?;
    Ok(path)
}

/// Cuts a torn last journal line (no newline: power lost mid-append) back to the last complete
/// line, so the next append does not merge into it; returns whether it cut. The torn line's
/// frame is then uncommitted, and a resume recaptures it.
fn cut_torn_journal_tail(lock: &ScanLock) -> Result<bool> {
    let path = journal_path(lock.dir())?;
    let bytes = match std::fs::read(&path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(false);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    OpenOptions::new()
        .write(true)
        .open(&path)
        .and_then(|file| {
            file.set_len(keep as u64)?;
            file.sync_all()
        })
        .with_context(|| format!("cannot cut the torn last line off {}", path.display()))?;
    tracing::warn!(
        journal = %path.display(),
        torn_bytes = bytes.len() - keep,
        "cut off a torn last journal line (its append never finished); its frame will be recaptured"
    );
    Ok(true)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// RFC 3339 UTC timestamp with milliseconds (`2026-12-13T10:42:00.250Z`), the form every
/// file of the store records.
pub fn rfc3339(time: SystemTime) -> String {
    let t = time::OffsetDateTime::from(time.max(UNIX_EPOCH));
    format!(
        "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second(),
        t.millisecond()
    )
}

/// Parses an RFC 3339 timestamp (`YYYY-MM-DDTHH:MM:SS[.fraction](Z|±HH:MM)`), as a calibration
/// or a scan records it, or as a person wrote it; `None` when it is not one.
pub fn parse_rfc3339(text: &str) -> Option<SystemTime> {
    let parsed =
        time::OffsetDateTime::parse(text.trim(), &time::format_description::well_known::Rfc3339)
            .ok()?;
    let since_epoch = parsed - time::OffsetDateTime::UNIX_EPOCH;
    let nanos = u64::try_from(since_epoch.whole_nanoseconds()).ok()?;
    Some(UNIX_EPOCH + std::time::Duration::from_nanos(nanos))
}

/// Where [`ScanWriter::create`] builds the scan folder `dir` before renaming it into place.
fn staging_dir(dir: &Path) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    dir.with_file_name(format!(".{name}.creating"))
}

/// A new scan's folder, `<root>/<object>/<timestamp>`, with `-2`, `-3`… appended while that
/// name is in use: on disk, as a folder being created, or by `taken` (the queue's own jobs).
pub fn unused_scan_dir(
    root: &Path,
    object: &str,
    now: SystemTime,
    mut taken: impl FnMut(&Path) -> Result<bool>,
) -> Result<PathBuf> {
    let base = root.join(object).join(folder_timestamp(now));
    let mut candidate = base.clone();
    let mut n = 2;
    while candidate.exists() || staging_dir(&candidate).exists() || taken(&candidate)? {
        candidate = PathBuf::from(format!("{}-{n}", base.display()));
        n += 1;
    }
    Ok(candidate)
}

/// `YYYYmmdd-HHMMSS` (UTC), the name of a scan folder.
pub fn folder_timestamp(time: SystemTime) -> String {
    let stamp = rfc3339(time);
    format!(
        "{}{}{}-{}{}{}",
        &stamp[0..4],
        &stamp[5..7],
        &stamp[8..10],
        &stamp[11..13],
        &stamp[14..16],
        &stamp[17..19]
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_times_parse_to_the_right_instant() {
        let t = parse_rfc3339("2026-12-13T10:42:00.250Z").unwrap();
        assert_eq!(
            t.duration_since(UNIX_EPOCH).unwrap(),
            Duration::from_millis(1_797_158_520_250)
        );
        // The same instant written in another zone.
        assert_eq!(parse_rfc3339("2026-12-13T12:42:00.25+02:00"), Some(t));
        // It round-trips through the store's writer.
        let now = SystemTime::now();
        let back = parse_rfc3339(&rfc3339(now)).unwrap();
        assert!(back <= now && now.duration_since(back).unwrap() < Duration::from_millis(1));
        assert_eq!(parse_rfc3339("2026-13-01T00:00:00Z"), None);
        assert_eq!(parse_rfc3339("yesterday"), None);
    }

    /// The reconstruction reads each frame's capture order from the journal with a reader of
    /// its own (it has no access to the store): it must read what this store writes, for every
    /// frame kind, in line order.
    #[test]
    fn the_reconstruction_reads_the_capture_order_of_every_frame_kind_the_store_writes() {
        let dir = std::env::temp_dir().join(format!("rig-journal-orders-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let kinds = [
            FrameKind::Dark,
            FrameKind::Reference(ReferenceAt::BeforeLights),
            FrameKind::Light(0),
            FrameKind::Light(17),
            FrameKind::Reference(ReferenceAt::AfterLights),
        ];
        let lines: Vec<String> = kinds
            .iter()
            .map(|&frame| {
                serde_json::to_string(&JournalEntry {
                    view: 2,
                    frame,
                    file: frame_file_name(frame),
                    exposure_us: 1000,
                    sha256: String::new(),
                    captured: String::new(),
                    committed: String::new(),
                    retakes: 0,
                })
                .unwrap()
            })
            .collect();
        // A torn last line, as a power cut mid-append leaves it, is not a frame.
        let text = format!("{}\n{{\"view\": 2, \"fra", lines.join("\n"));
        std::fs::write(dir.join(JOURNAL), text).unwrap();
        let orders = reconstruction::scan::frame_capture_orders(&dir).unwrap();
        assert_eq!(orders.len(), kinds.len());
        for (order, &kind) in kinds.iter().enumerate() {
            assert_eq!(orders.get(&(2, frame_of(kind))), Some(&order), "{kind:?}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    use formats::png16::encode_png16_channels;
    use std::time::Duration;

    #[test]
    fn a_colour_frame_is_stored_as_16_bit_rgb_and_read_per_channel_or_as_their_mean() {
        let dir = std::env::temp_dir().join(format!("rig-store-rgb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let plan = rig::sequencer::ScanPlan {
            views: vec![0.0],
            lights: vec![0],
            level: 1,
            exposure: rig::sequencer::ExposurePlan::Fixed(1000),
            dark_frames: false,
            settle: Duration::ZERO,
            discard_frames: 0,
            retries: 0,
            hardware_trigger: false,
            hdr_brackets: Vec::new(),
            reference_led: None,
        };
        let manifest = ScanManifest::for_plan("rgb", &plan, (2, 1), SystemTime::now());
        let calibration = CalibrationFile {
            format_version: calibration::file::FORMAT_VERSION,
            software: "test".into(),
            created: rfc3339(SystemTime::now()),
            source: "test".into(),
            units: "mm".into(),
            camera: calibration::file::CameraCalibration {
                model: calibration::CameraModel::pinhole(2, 1, 1.0),
                rms_px: None,
                focus: None,
            },
            turntable: None,
            lights: None,
            radiometry: None,
            history: Vec::new(),
        };
        let mut writer = ScanWriter::create(&dir, manifest, &calibration).unwrap();
        let rgb = [300u16, 600, 900, 65_535, 0, 3];
        let png = encode_png16_channels(2, 1, 3, &rgb).unwrap();
        writer
            .commit_encoded(0, FrameKind::Light(0), &png, 1000, SystemTime::now())
            .unwrap();
        let folder = ScanFolder::open(&dir).unwrap();
        assert_eq!(folder.read_frame_rgb(0, FrameKind::Light(0)).unwrap(), rgb);
        assert_eq!(
            folder.read_frame(0, FrameKind::Light(0)).unwrap(),
            vec![600, 21_846]
        );
        assert!(inspect(&dir).unwrap().problems.is_empty());
        assert!(encode_png16_channels(2, 1, 3, &rgb[..3]).is_err());
        assert!(encode_png16_channels(2, 1, 2, &rgb[..4]).is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_resume_with_another_camera_or_frame_size_is_refused_naming_both() {
        let identity = |serial: &str| rig::camera::CameraIdentity {
            backend: "aravis".into(),
            vendor: "Basler".into(),
            model: "a2A1920".into(),
            serial: serial.into(),
            focus: None,
        };
        let settings = HardwareSettings {
            port: "/dev/ttyACM0".into(),
            camera: "aravis:".into(),
            grbl_port: None,
            camera_identity: Some(identity("4001")),
            led_count: None,
            controller_identity: None,
        };
        settings
            .check_same_camera((640, 480), Some(&identity("4001")), (640, 480))
            .unwrap();
        let err = settings
            .check_same_camera((640, 480), Some(&identity("4002")), (640, 480))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("Basler a2A1920 serial 4001")
                && err.contains("Basler a2A1920 serial 4002"),
            "{err}"
        );
        let err = settings
            .check_same_camera((640, 480), Some(&identity("4001")), (320, 240))
            .unwrap_err()
            .to_string();
        assert!(err.contains("640×480") && err.contains("320×240"), "{err}");
        // The same camera refocused is another camera for the intrinsics.
        let focused = |focus| rig::camera::CameraIdentity {
            focus: Some(focus),
            ..identity("4001")
        };
        let settings = HardwareSettings {
            camera_identity: Some(focused(120)),
            ..settings
        };
        let err = settings
            .check_same_camera((640, 480), Some(&focused(80)), (640, 480))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("at focus 120") && err.contains("at focus 80"),
            "{err}"
        );
    }

    #[test]
    fn timestamps_are_utc_calendar_dates() {
        let t = UNIX_EPOCH + Duration::from_millis(1_781_308_800_123); // 2026-06-13T00:00:00.123Z
        assert_eq!(rfc3339(t), "2026-06-13T00:00:00.123Z");
        assert_eq!(
            rfc3339(UNIX_EPOCH + Duration::from_secs(951_782_400)),
            "2000-02-29T00:00:00.000Z"
        );
        assert_eq!(
            folder_timestamp(UNIX_EPOCH + Duration::from_secs(1_781_357_045)),
            "20260613-132405"
        );
    }
}

/// A scan folder opened for reading its committed frames (e.g. to replay it through a
/// simulated camera), with its whole manifest.
#[derive(Debug, Clone)]
pub struct ScanFolder {
    manifest: ScanManifest,
    frames: scan::ScanFolder,
}

impl ScanFolder {
    /// Opens a scan folder by its manifest.
    pub fn open(dir: &Path) -> Result<Self> {
        let manifest = read_manifest(dir)?;
        let frames = scan::ScanFolder::with_layout(dir, manifest.layout());
        Ok(Self { manifest, frames })
    }

    /// The manifest.
    pub fn manifest(&self) -> &ScanManifest {
        &self.manifest
    }

    /// Reads one committed frame as 16-bit mono samples.
    pub fn read_frame(&self, view: usize, kind: FrameKind) -> Result<Vec<u16>> {
        self.frames.read_frame(view, frame_of(kind))
    }

    /// Reads one committed frame as it was stored, with its channel count: 1 (mono) or 3
    /// (interleaved RGB of a colour camera).
    pub fn read_frame_channels(&self, view: usize, kind: FrameKind) -> Result<(u8, Vec<u16>)> {
        self.frames.read_frame_channels(view, frame_of(kind))
    }

    /// Reads one committed frame as interleaved 16-bit RGB.
    pub fn read_frame_rgb(&self, view: usize, kind: FrameKind) -> Result<Vec<u16>> {
        self.frames.read_frame_rgb(view, frame_of(kind))
    }
}

impl sim::FrameSource for ScanFolder {
    fn describe(&self) -> String {
        format!("scan {}", self.frames.dir().display())
    }

    fn views(&self) -> usize {
        self.manifest.view_angles_deg.len()
    }

    fn resolution(&self) -> (u32, u32) {
        (self.manifest.width, self.manifest.height)
    }

    fn frame(&self, view: usize, led: Option<usize>) -> std::result::Result<Vec<u16>, String> {
        let kind = match led {
            Some(led) => FrameKind::Light(led as u16),
            None => FrameKind::Dark,
        };
        self.read_frame(view, kind).map_err(|e| format!("{e:#}"))
    }
}

/// Something wrong with a scan folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Problem {
    /// A planned frame has no valid committed file.
    Missing {
        /// View.
        view: usize,
        /// Frame.
        kind: FrameKind,
    },
    /// A journal line names a file that is not there.
    FileGone {
        /// Relative path.
        file: String,
    },
    /// A committed file's SHA-256 differs from its journal line (truncated or corrupted).
    ChecksumMismatch {
        /// Relative path.
        file: String,
    },
    /// A frame file no journal line commits (written, but the capture died before committing).
    Uncommitted {
        /// Relative path.
        file: String,
    },
    /// A temporary file left by an interrupted write.
    Temporary {
        /// Relative path.
        file: String,
    },
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Problem::Missing { view, kind } => {
                write!(f, "missing: view {view} {}", frame_file_name(*kind))
            }
            Problem::FileGone { file } => {
                write!(f, "file gone: {file} is in the journal but not on disk")
            }
            Problem::ChecksumMismatch { file } => {
                write!(f, "corrupt: {file} does not match its journal checksum")
            }
            Problem::Uncommitted { file } => write!(f, "uncommitted: {file} has no journal line"),
            Problem::Temporary { file } => write!(f, "temporary file left behind: {file}"),
        }
    }
}

/// The state of a scan folder: which planned frames are validly committed, and what is wrong.
#[derive(Debug, Clone, Default)]
pub struct Inspection {
    /// Planned frames with a valid committed file.
    pub committed: std::collections::HashSet<(usize, FrameKind)>,
    /// Everything wrong, missing frames included.
    pub problems: Vec<Problem>,
}

/// Checks completeness and every checksum of a scan folder.
pub fn inspect(dir: &Path) -> Result<Inspection> {
    let manifest = read_manifest(dir)?;
    let mut latest: std::collections::HashMap<(usize, FrameKind), JournalEntry> =
        std::collections::HashMap::new();
    for entry in read_journal(dir)? {
        latest.insert((entry.view, entry.frame), entry);
    }
    let mut inspection = Inspection::default();
    let mut valid_files = std::collections::HashSet::new();
    // Frames whose file is gone or corrupt are reported as that, not again as missing.
    let mut damaged = std::collections::HashSet::new();
    let mut keys: Vec<_> = latest.keys().copied().collect();
    keys.sort();
    for key in keys {
        let Some(entry) = latest.get(&key) else {
            continue;
        };
        let read = match frame_file_inside(dir, Path::new(&entry.file))? {
            Some(path) => std::fs::read(path),
            None => Err(std::io::ErrorKind::NotFound.into()),
        };
        match read {
            Err(_) => {
                damaged.insert(key);
                inspection.problems.push(Problem::FileGone {
                    file: entry.file.clone(),
                })
            }
            Ok(bytes) if hex(&Sha256::digest(&bytes)) != entry.sha256 => {
                damaged.insert(key);
                inspection.problems.push(Problem::ChecksumMismatch {
                    file: entry.file.clone(),
                })
            }
            Ok(_) => {
                inspection.committed.insert(key);
                valid_files.insert(entry.file.clone());
            }
        }
    }
    let views_dir = dir.join("views");
    refuse_symlink(&views_dir)?;
    // Listed without following symbolic links: a link in views/ would make a resume read, and
    // quarantine, files outside the scan folder.
    let mut view_dirs = Vec::new();
    if let Ok(entries) = std::fs::read_dir(&views_dir) {
        for entry in entries.filter_map(|e| e.ok()) {
            let path = entry.path();
            refuse_symlink(&path)?;
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                view_dirs.push(path);
            }
        }
    }
    view_dirs.sort();
    for view_dir in view_dirs {
        let mut files: Vec<_> = std::fs::read_dir(&view_dir)
            .with_context(|| format!("cannot list {}", view_dir.display()))?
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .collect();
        files.sort();
        for path in files {
            refuse_symlink(&path)?;
            let relative = path
                .strip_prefix(dir)
                .unwrap_or(&path)
                .to_string_lossy()
                .into_owned();
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if name.ends_with(".tmp") {
                inspection
                    .problems
                    .push(Problem::Temporary { file: relative });
            } else if !valid_files.contains(&relative)
                && !inspection
                    .problems
                    .iter()
                    .any(|p| matches!(p, Problem::ChecksumMismatch { file } if *file == relative))
            {
                inspection
                    .problems
                    .push(Problem::Uncommitted { file: relative });
            }
        }
    }
    for (view, kind) in manifest.planned_frames() {
        if !inspection.committed.contains(&(view, kind)) && !damaged.contains(&(view, kind)) {
            inspection.problems.push(Problem::Missing { view, kind });
        }
    }
    Ok(inspection)
}

/// Readies an interrupted or damaged scan for `--resume`: temporary files are removed, and
/// corrupt or uncommitted frame files are moved to `quarantine/` (never deleted, never
/// overwritten), so the frames they should have been are captured again.
///
/// A torn last journal line is cut off first (before anything appends), so the frame it
/// described is missing and captured again. Only files inside the folder are ever moved; the
/// lock proves no other process is capturing into it meanwhile.
pub fn prepare_resume(lock: &ScanLock) -> Result<Inspection> {
    let dir = lock.dir();
    cut_torn_journal_tail(lock)?;
    let inspection = inspect(dir)?;
    let quarantine = dir.join(QUARANTINE);
    refuse_symlink(&quarantine)?;
    let stamp = folder_timestamp(SystemTime::now());
    for problem in &inspection.problems {
        match problem {
            Problem::Temporary { file } => {
                let path = inside(dir, Path::new(file))?;
                std::fs::remove_file(&path)
                    .with_context(|| format!("cannot remove {}", path.display()))?;
            }
            Problem::ChecksumMismatch { file } | Problem::Uncommitted { file } => {
                std::fs::create_dir_all(&quarantine)
                    .with_context(|| format!("cannot create {}", quarantine.display()))?;
                let from = inside(dir, Path::new(file))?;
                let to = quarantine.join(format!("{}.{stamp}", file.replace('/', "_")));
                std::fs::rename(&from, &to).with_context(|| {
                    format!("cannot move {} to {}", from.display(), to.display())
                })?;
                tracing::warn!(file = %file, "moved a damaged or uncommitted frame to quarantine; it will be recaptured");
            }
            Problem::Missing { .. } | Problem::FileGone { .. } => {}
        }
    }
    sync_dir(dir)?;
    Ok(inspection)
}

/// `dir/relative`, if `relative` is a plain relative path (no root, no `..`): the one way a
/// file name read from a scan folder becomes a path to act on.
fn inside(dir: &Path, relative: &Path) -> Result<PathBuf> {
    let plain = relative.components().count() > 0
        && relative
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)));
    if !plain {
        bail!(
            "{}: {:?} is not a path inside the scan folder",
            dir.display(),
            relative.display()
        );
    }
    Ok(dir.join(relative))
}

/// `dir/relative` if it is a regular file reached without symbolic links (so it is inside the
/// scan folder), `None` if it does not exist; an error naming it if it is anything else.
fn frame_file_inside(dir: &Path, relative: &Path) -> Result<Option<PathBuf>> {
    let full = inside(dir, relative)?;
    let mut path = dir.to_path_buf();
    for component in relative.components() {
        path.push(component);
        match std::fs::symlink_metadata(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
            Ok(meta) if meta.file_type().is_symlink() => refuse_symlink(&path)?,
            Ok(_) => {}
        }
    }
    if !full.is_file() {
        bail!(
            "{} is not a regular file; a scan's frames are regular files inside its folder",
            full.display()
        );
    }
    Ok(Some(full))
}
