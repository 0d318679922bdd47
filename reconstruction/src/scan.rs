//! A scan folder as the reconstruction reads it: read-only, and only what the reconstruction
//! needs — the frame layout of `scan.toml` (views, lights, dark frames, frame size), the
//! committed frames `views/vNNN/{dark,lNNN}.png` and the calibration copy. The capture side
//! (writing, the journal, locks, resume) is the application's scan store, which writes this
//! layout; it uses the names and checks here so the two cannot disagree.
//!
//! Nothing read is trusted: the layout is checked before anything is allocated from it, a
//! frame's header is checked against the layout's size before its pixels are decoded, and the
//! manifest is refused when it is a symbolic link.

use anyhow::{Context, Result, bail};
use calibration::file::CalibrationFile;
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Name of the manifest.
pub const MANIFEST: &str = "scan.toml";
/// Name of the calibration copy.
pub const CALIBRATION: &str = "calibration.toml";
/// The most views a manifest may list (a scan has 20–36; ten thousand is an edit gone wrong).
pub const MAX_VIEWS: usize = 10_000;
/// The most lights a manifest may list (rigs have 72–96; datasets a few hundred): the bound its
/// calibration file is held to as well.
pub const MAX_LIGHTS: usize = calibration::file::MAX_LIGHTS;
/// The most pixels a frame may have (16384 × 16384).
pub const MAX_FRAME_PIXELS: u64 = 1 << 28;

/// One frame of a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Frame {
    /// The dark frame (every LED off).
    Dark,
    /// The frame lit by one LED.
    Light(u16),
    /// The scan's reference LED lit again before the view's lights (its drift record).
    ReferenceBeforeLights,
    /// The scan's reference LED lit again after the view's lights.
    ReferenceAfterLights,
}

/// File name of a frame within its view folder.
pub fn frame_file_name(frame: Frame) -> String {
    match frame {
        Frame::Dark => "dark.png".into(),
        Frame::Light(led) => format!("l{led:03}.png"),
        Frame::ReferenceBeforeLights => "ref-before.png".into(),
        Frame::ReferenceAfterLights => "ref-after.png".into(),
    }
}

/// Relative path of a frame in a scan folder.
pub fn frame_path(view: usize, frame: Frame) -> PathBuf {
    PathBuf::from("views")
        .join(format!("v{view:03}"))
        .join(frame_file_name(frame))
}

/// The frame layout of `scan.toml`: the fields the reconstruction reads (the manifest has
/// more, which the capture side owns; they are ignored here).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ScanLayout {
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
    /// The scan's own radiometry record (its LEDs' drift curve from the repeated reference
    /// LED, its ambient light), written when the capture completed; absent before that and
    /// in scans from before reference frames.
    #[serde(default)]
    pub radiometry: Option<calibration::scan_radiometry::ScanRadiometry>,
}

impl ScanLayout {
    /// Reads `dir`'s `scan.toml`, validated ([`ScanLayout::validate`]): an edited or damaged
    /// manifest fails here, naming the file, the field and its value, rather than as a huge
    /// allocation or a panic later on.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        refuse_symlink(&path)?;
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let layout: ScanLayout = toml::from_str(&text)
            .with_context(|| format!("{} is not a valid scan manifest", path.display()))?;
        layout
            .validate()
            .map_err(|problem| anyhow::anyhow!("{}: {problem}", path.display()))?;
        Ok(layout)
    }

    /// Checks what serde cannot: numbers finite and in range, no light listed twice. The error
    /// is `field = value: why`, for the caller to prefix with the file.
    pub fn validate(&self) -> std::result::Result<(), String> {
        fn fail<T: std::fmt::Debug>(field: &str, value: T, why: &str) -> Result<(), String> {
            Err(format!("{field} = {value:?}: {why}"))
        }
        let views = &self.view_angles_deg;
        if views.is_empty() || views.len() > MAX_VIEWS {
            return fail(
                "view_angles_deg",
                views.len(),
                &format!("a scan has 1 to {MAX_VIEWS} views"),
            );
        }
        if let Some((i, angle)) = views
            .iter()
            .enumerate()
            .find(|(_, a)| !(a.is_finite() && a.abs() <= 3600.0))
        {
            return fail(
                &format!("view_angles_deg[{i}]"),
                angle,
                "not a turntable angle (finite, within ±3600°)",
            );
        }
        if self.lights.len() > MAX_LIGHTS {
            return fail(
                "lights",
                self.lights.len(),
                &format!("more than {MAX_LIGHTS} lights"),
            );
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(led) = self.lights.iter().find(|led| !seen.insert(**led)) {
            return fail(
                "lights",
                led,
                "listed twice; each light is one frame per view",
            );
        }
        for (field, value) in [("width", self.width), ("height", self.height)] {
            if value == 0 || value > 65_535 {
                return fail(field, value, "a frame is 1 to 65535 pixels across");
            }
        }
        if self.width as u64 * self.height as u64 > MAX_FRAME_PIXELS {
            return fail(
                "width × height",
                self.width as u64 * self.height as u64,
                &format!("more than {MAX_FRAME_PIXELS} pixels a frame"),
            );
        }
        Ok(())
    }
}

/// A scan folder opened for reading its committed frames.
#[derive(Debug, Clone)]
pub struct ScanFolder {
    dir: PathBuf,
    layout: ScanLayout,
}

impl ScanFolder {
    /// Opens a scan folder by its manifest.
    pub fn open(dir: &Path) -> Result<Self> {
        Ok(Self {
            dir: dir.to_path_buf(),
            layout: ScanLayout::read(dir)?,
        })
    }

    /// A folder whose layout the caller has already read and validated (the scan store's
    /// full manifest holds it).
    pub fn with_layout(dir: &Path, layout: ScanLayout) -> Self {
        Self {
            dir: dir.to_path_buf(),
            layout,
        }
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The frame layout.
    pub fn layout(&self) -> &ScanLayout {
        &self.layout
    }

    /// Reads one committed frame as 16-bit mono samples.
    pub fn read_frame(&self, view: usize, frame: Frame) -> Result<Vec<u16>> {
        Ok(formats::png16::to_mono16(&self.decode_frame(view, frame)?))
    }

    /// Decodes one frame file after checking the size its header claims against the scan's,
    /// so a damaged or foreign file is refused before its pixels are allocated.
    fn decode_frame(&self, view: usize, frame: Frame) -> Result<image::DynamicImage> {
        let path = self.dir.join(frame_path(view, frame));
        let file = std::fs::File::open(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Ok(formats::png16::decode_sized(
            std::io::BufReader::new(file),
            &path,
            self.layout.width,
            self.layout.height,
        )?)
    }

    /// Reads one committed frame as it was stored, with its channel count: 1 (mono) or 3
    /// (interleaved RGB of a colour camera). Decodes the file once.
    pub fn read_frame_channels(&self, view: usize, frame: Frame) -> Result<(u8, Vec<u16>)> {
        let image = self.decode_frame(view, frame)?;
        Ok(match image.color().has_color() {
            true => (3, image.into_rgb16().into_raw()),
            false => (1, image.into_luma16().into_raw()),
        })
    }

    /// Reads one committed frame as interleaved 16-bit RGB (a mono frame's value in all three
    /// channels): per-channel photometric stereo of a colour camera's scan.
    pub fn read_frame_rgb(&self, view: usize, frame: Frame) -> Result<Vec<u16>> {
        Ok(self.decode_frame(view, frame)?.to_rgb16().into_raw())
    }
}

/// A scan folder's calibrated camera and turntable axis (from its `calibration.toml`), checked
/// against the size of the scan's images (`width`×`height`): everything that turns a view's
/// angle into a pose. Fails, naming the file, when the turntable section is missing or the
/// camera was calibrated at another size.
pub fn scan_camera_and_turntable(
    dir: &Path,
    width: u32,
    height: u32,
) -> Result<(calibration::CameraModel, calibration::file::TurntableAxis)> {
    let calibration_path = dir.join(CALIBRATION);
    let calibration = CalibrationFile::load(&calibration_path)?;
    let turntable = *calibration.require_turntable(&calibration_path)?;
    let camera = calibration.camera.model;
    if (camera.width, camera.height) != (width, height) {
        bail!(
            "{}: the camera is calibrated at {}×{} but the scan's images are {}×{}",
            calibration_path.display(),
            camera.width,
            camera.height,
            width,
            height
        );
    }
    Ok((camera, turntable))
}

/// Fails, naming `path`, if it is a symbolic link: a scan folder's files must be its own, not
/// links to files elsewhere that a resume would read or move.
pub fn refuse_symlink(path: &Path) -> Result<()> {
    if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
        bail!(
            "{} is a symbolic link; a scan folder's files must be regular files inside it (replace the link with the file, or move it out)",
            path.display()
        );
    }
    Ok(())
}

/// The journal's file name in a scan folder.
pub const JOURNAL: &str = "journal.jsonl";

/// Each committed frame's capture order: the index of its line in `dir`'s journal (the
/// latest line where a frame was taken again). Exact and monotonic where wall clocks are
/// neither, so it is what a scan's drift curve is indexed by. Reads only each line's `view`
/// and `frame`; the capture side's store is the journal's full reader and writer. A line that
/// does not parse (a torn tail after a power cut) ends the read, as it ends the store's.
pub fn frame_capture_orders(dir: &Path) -> Result<HashMap<(usize, Frame), usize>> {
    let path = dir.join(JOURNAL);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut orders = HashMap::new();
    for (order, line) in text.lines().enumerate() {
        let Ok(entry) = serde_json::from_str::<serde_json::Value>(line) else {
            break;
        };
        let view = entry.get("view").and_then(serde_json::Value::as_u64);
        let frame = entry.get("frame").and_then(frame_from_journal);
        if let (Some(view), Some(frame)) = (view, frame) {
            orders.insert((view as usize, frame), order);
        }
    }
    Ok(orders)
}

/// A journal line's `frame`, as the store writes it: `"dark"`, `{"light": N}` or
/// `{"reference": "before-lights" | "after-lights"}`.
fn frame_from_journal(value: &serde_json::Value) -> Option<Frame> {
    if value.as_str() == Some("dark") {
        return Some(Frame::Dark);
    }
    if let Some(led) = value.get("light").and_then(serde_json::Value::as_u64) {
        return u16::try_from(led).ok().map(Frame::Light);
    }
    match value.get("reference").and_then(serde_json::Value::as_str) {
        Some("before-lights") => Some(Frame::ReferenceBeforeLights),
        Some("after-lights") => Some(Frame::ReferenceAfterLights),
        _ => None,
    }
}

/// A scan's recorded LED drift curve with each committed frame's capture order: what the
/// photometric-stereo stack divides a frame by.
pub struct FrameDrift {
    curve: calibration::scan_radiometry::LedDriftCurve,
    orders: HashMap<(usize, Frame), usize>,
}

impl FrameDrift {
    /// The drift of the scan in `dir` (layout `layout`); `None` where the scan recorded no
    /// drift curve (no reference LED, or captured before reference frames existed).
    pub fn of_scan(dir: &Path, layout: &ScanLayout) -> Result<Option<Self>> {
        let Some(curve) = layout.radiometry.as_ref().and_then(|r| r.led_drift.clone()) else {
            return Ok(None);
        };
        Ok(Some(Self {
            curve,
            orders: frame_capture_orders(dir)?,
        }))
    }

    /// The LEDs' output when `frame` of `view` was captured, relative to the scan's start.
    pub fn factor(&self, view: usize, frame: Frame) -> Option<f64> {
        let order = *self.orders.get(&(view, frame))?;
        Some(self.curve.factor_at(order as f64))
    }
}
