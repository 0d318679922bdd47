//! Output files written whole or not at all: a reconstruction's meshes, maps, metrics and
//! checkpoints (and the scan store's frames, which use the same primitive) go through a
//! temporary file, fsync and rename, so a crash leaves either the old file or the new one.
//! A failed write names the file and, for a full disk, the free space left.

use anyhow::{Context, Result};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` through a temporary file, fsync and rename, so `path` is either
/// absent or complete. A write that fails (a full disk, a file-size limit) removes its
/// temporary file and names the file and, for a full disk, the free space left.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let temporary = path.with_file_name(format!(".{name}.tmp"));
    let mut file = File::create(&temporary).map_err(|e| write_error(e, "create", &temporary))?;
    let written = file.write_all(bytes).and_then(|()| file.sync_all());
    drop(file);
    if let Err(e) = written {
        // Nothing half-written stays behind; a failed removal is left for a resume's clean-up
        // (it removes temporary files) rather than hiding the write error.
        let _ = std::fs::remove_file(&temporary);
        return Err(write_error(e, "write", &temporary));
    }
    if let Err(e) = std::fs::rename(&temporary, path) {
        let _ = std::fs::remove_file(&temporary);
        return Err(e).with_context(|| {
            format!(
                "cannot rename {} to {}",
                temporary.display(),
                path.display()
            )
        });
    }
    if let Some(parent) = path.parent() {
        sync_dir(parent)?;
    }
    Ok(())
}

/// The error of a failed write to `path` (`action`: "write", "create", "append to"): a full
/// disk says how much is free on the file system holding `path` (measured now), a file-size
/// limit says which limits apply, so the operator knows what to change before resuming.
pub fn write_error(error: std::io::Error, action: &str, path: &Path) -> anyhow::Error {
    let hint = match error.kind() {
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => {
            let free = free_bytes(path).map_or_else(|| "an unknown amount".into(), human_bytes);
            format!(
                "; the disk is full ({free} free on the file system holding it): free space there, then resume"
            )
        }
        std::io::ErrorKind::FileTooLarge => "; the file is larger than the file system or this process's file-size limit (ulimit -f) allows".to_string(),
        _ => String::new(),
    };
    anyhow::Error::new(error).context(format!("cannot {action} {}{hint}", path.display()))
}

/// Free bytes for an unprivileged writer on the file system that holds `path` (or the nearest
/// folder above it that exists: the store root may not exist yet).
pub fn free_bytes(path: &Path) -> Option<u64> {
    let mut probe: PathBuf = if path.as_os_str().is_empty() {
        PathBuf::from(".")
    } else {
        path.to_path_buf()
    };
    while !probe.exists() {
        probe = match probe.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => parent.to_path_buf(),
            _ => PathBuf::from("."),
        };
    }
    statvfs_free(&probe)
}

#[cfg(unix)]
fn statvfs_free(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c_path = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut stats = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `c_path` is a valid NUL-terminated string and `stats` is writable memory of the
    // right type; statvfs initialises it fully when it returns 0.
    let stats = unsafe {
        if libc::statvfs(c_path.as_ptr(), stats.as_mut_ptr()) != 0 {
            return None;
        }
        stats.assume_init()
    };
    Some((stats.f_bavail as u64).saturating_mul(stats.f_frsize as u64))
}

#[cfg(not(unix))]
fn statvfs_free(_: &Path) -> Option<u64> {
    None
}

/// A byte count for people: `12.3 KB`, `512 B` (decimal units, as disks are sold).
pub fn human_bytes(bytes: u64) -> String {
    if bytes < 1000 {
        return format!("{bytes} B");
    }
    const UNITS: [&str; 5] = ["B", "KB", "MB", "GB", "TB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1000.0 && unit + 1 < UNITS.len() {
        value /= 1000.0;
        unit += 1;
    }
    format!("{value:.1} {}", UNITS[unit])
}

/// Fsyncs a folder, so a rename or a new file in it survives a power loss. The empty path (the
/// parent `Path::parent` gives a bare file name such as `rig normals`' default `normals.png`)
/// is the current folder.
pub fn sync_dir(dir: &Path) -> Result<()> {
    let dir = match dir.as_os_str().is_empty() {
        true => Path::new("."),
        false => dir,
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("cannot sync folder {}", dir.display()))
}
