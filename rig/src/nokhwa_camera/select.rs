//! Finding a nokhwa camera: the `nokhwa:` selector of the command line, listing the cameras
//! nokhwa's native backend sees with their formats, and resolving a selector among them.

use super::device::close_quietly;
use super::error::NokhwaCameraError;
use super::format::{FORMAT_PREFERENCE, NokhwaFormat};
use nokhwa::utils::{ApiBackend, CameraIndex, RequestedFormat, RequestedFormatType};
use std::fmt;
use std::str::FromStr;

/// The prefix that names a nokhwa camera on the command line (`--camera nokhwa:0`).
pub const SPEC_PREFIX: &str = "nokhwa:";

/// Which camera to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NokhwaSelector {
    /// nokhwa's index (on Linux the N of `/dev/videoN`).
    Index(u32),
    /// A case-insensitive substring of the camera's name, matching exactly one usable camera.
    Name(String),
}

impl NokhwaSelector {
    /// The selector of a `--camera` value that starts with [`SPEC_PREFIX`] (`nokhwa:0`,
    /// `nokhwa:Logitech`, `nokhwa:"HD Pro Webcam"`); `None` for any other value (a V4L2 one).
    pub fn from_spec(spec: &str) -> Option<Self> {
        let rest = spec.strip_prefix(SPEC_PREFIX)?;
        Some(rest.parse().unwrap_or_else(|never| match never {}))
    }
}

impl FromStr for NokhwaSelector {
    type Err = std::convert::Infallible;

    /// A number is an index; anything else a name (surrounding quotes, as a profile file may
    /// keep them, are dropped).
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let text = text.trim();
        let unquoted = text
            .strip_prefix('"')
            .and_then(|t| t.strip_suffix('"'))
            .unwrap_or(text);
        Ok(match unquoted.parse::<u32>() {
            Ok(index) => NokhwaSelector::Index(index),
            Err(_) => NokhwaSelector::Name(unquoted.to_string()),
        })
    }
}

impl fmt::Display for NokhwaSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NokhwaSelector::Index(index) => write!(f, "{SPEC_PREFIX}{index}"),
            NokhwaSelector::Name(name) => write!(f, "{SPEC_PREFIX}{name:?}"),
        }
    }
}

/// A camera as [`list`] finds it.
#[derive(Debug, Clone, PartialEq)]
pub struct NokhwaCameraInfo {
    /// nokhwa's index.
    pub index: CameraIndex,
    /// Its name.
    pub name: String,
    /// nokhwa's description (on Linux, the device node).
    pub description: String,
    /// The formats it offers, or why they could not be read (on Linux, a metadata node).
    pub formats: Result<Vec<NokhwaFormat>, String>,
}

impl NokhwaCameraInfo {
    /// Whether it offers a format at all (a capture node, not a metadata one).
    fn usable(&self) -> bool {
        matches!(&self.formats, Ok(formats) if !formats.is_empty())
    }

    /// One line for listings and messages: `nokhwa:0 (HD Pro Webcam C920)`, marked when it
    /// offers no formats (the selector to pass to `--camera` comes first).
    pub fn label(&self) -> String {
        let kind = if self.usable() { "" } else { ", no formats" };
        format!("{SPEC_PREFIX}{} ({}{kind})", self.index, self.name)
    }
}

/// The cameras nokhwa's native backend finds, each with its formats. Blocking: each camera is
/// opened to enumerate them (call it from `spawn_blocking` in async code).
pub fn list() -> Result<Vec<NokhwaCameraInfo>, NokhwaCameraError> {
    let backend = native_backend()?;
    let cameras = nokhwa::query(backend).map_err(|e| NokhwaCameraError::Query {
        message: e.to_string(),
    })?;
    Ok(cameras
        .into_iter()
        .map(|info| NokhwaCameraInfo {
            formats: list_formats(info.index(), backend),
            index: info.index().clone(),
            name: info.human_name(),
            description: info.description().to_string(),
        })
        .collect())
}

/// This platform's native nokhwa backend, named (not `Auto`) so that a camera reports which one
/// it runs on: how exposure and gain are driven depends on it.
pub(super) fn native_backend() -> Result<ApiBackend, NokhwaCameraError> {
    nokhwa::native_api_backend().ok_or_else(|| NokhwaCameraError::Query {
        message: format!("nokhwa has no native backend on {}", std::env::consts::OS),
    })
}

fn list_formats(index: &CameraIndex, backend: ApiBackend) -> Result<Vec<NokhwaFormat>, String> {
    let any = RequestedFormat::with_formats(RequestedFormatType::None, &FORMAT_PREFERENCE);
    let mut camera =
        nokhwa::Camera::with_backend(index.clone(), any, backend).map_err(|e| e.to_string())?;
    let formats = camera
        .compatible_camera_formats()
        .map_err(|e| e.to_string());
    close_quietly(camera);
    Ok(formats?.iter().map(NokhwaFormat::of).collect())
}

/// Which of the listed cameras `selector` names: an index must exist; a name must be a
/// case-insensitive substring of exactly one camera's name — among those that offer formats,
/// when several share it (a Linux webcam's capture and metadata nodes do).
pub(crate) fn resolve(
    selector: &NokhwaSelector,
    cameras: &[NokhwaCameraInfo],
) -> Result<NokhwaCameraInfo, NokhwaCameraError> {
    let not_found = || NokhwaCameraError::NotFound {
        selector: selector.to_string(),
        available: cameras.iter().map(NokhwaCameraInfo::label).collect(),
    };
    match selector {
        NokhwaSelector::Index(index) => cameras
            .iter()
            .find(|c| c.index == CameraIndex::Index(*index))
            .cloned()
            .ok_or_else(not_found),
        NokhwaSelector::Name(name) => {
            let wanted = name.to_lowercase();
            let named: Vec<&NokhwaCameraInfo> = cameras
                .iter()
                .filter(|c| c.name.to_lowercase().contains(&wanted))
                .collect();
            let usable: Vec<&NokhwaCameraInfo> =
                named.iter().copied().filter(|c| c.usable()).collect();
            let several = match (named.as_slice(), usable.as_slice()) {
                ([], _) => return Err(not_found()),
                ([only], _) | (_, [only]) => return Ok((*only).clone()),
                // None of them offers a format: which one was meant is anyone's guess.
                (named, []) => named,
                (_, usable) => usable,
            };
            Err(NokhwaCameraError::Ambiguous {
                selector: selector.to_string(),
                matches: several.iter().map(|c| c.label()).collect(),
            })
        }
    }
}
