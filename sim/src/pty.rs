//! A pseudo-terminal standing in for a USB serial device, reached through a stable symbolic
//! link (the part `/dev/serial/by-id/…` plays for real devices): unplugging and re-plugging
//! creates a new pty, and the link is re-pointed at it, so a host re-opens the same path.
//! Shared by the simulated controller and the fake GRBL.

use crate::controller::SimError;
use serialport::{SerialPort, TTYPort};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

static INSTANCE: AtomicU32 = AtomicU32::new(0);

/// The stable link (and the temporary folder holding it, when this created one). Dropping it
/// removes both.
pub(crate) struct PtyLink {
    link: PathBuf,
    owned_dir: Option<PathBuf>,
}

/// The pty pair while "plugged in". The slave handle stays open so the master never reads
/// EIO while no host has the port open.
pub(crate) struct Plug {
    pub(crate) master: TTYPort,
    _slave: TTYPort,
}

impl PtyLink {
    /// A link named `name` in `dir`, or in a fresh `<prefix>-<pid>-<n>` temporary folder.
    pub(crate) fn new(dir: Option<PathBuf>, prefix: &str, name: &str) -> Result<Self, SimError> {
        let (dir, owned_dir) = match dir {
            Some(dir) => (dir, None),
            None => {
                let n = INSTANCE.fetch_add(1, Ordering::Relaxed);
                let dir = std::env::temp_dir().join(format!("{prefix}-{}-{n}", std::process::id()));
                (dir.clone(), Some(dir))
            }
        };
        std::fs::create_dir_all(&dir).map_err(|source| SimError::Link {
            path: dir.clone(),
            source,
        })?;
        Ok(Self {
            link: dir.join(name),
            owned_dir,
        })
    }

    /// The path hosts open.
    pub(crate) fn path(&self) -> &Path {
        &self.link
    }

    /// Creates a pty pair whose master reads with `read_timeout`, and points the link at its
    /// slave side (atomically, by rename).
    pub(crate) fn plug_in(&self, read_timeout: Duration) -> Result<Plug, SimError> {
        let (mut master, slave) = TTYPort::pair()?;
        master.set_timeout(read_timeout)?;
        let target = slave.name().ok_or_else(|| {
            serialport::Error::new(serialport::ErrorKind::Unknown, "pty slave has no name")
        })?;
        let staging = self.link.with_extension("new");
        let _ = std::fs::remove_file(&staging);
        let link_error = |source| SimError::Link {
            path: self.link.clone(),
            source,
        };
        std::os::unix::fs::symlink(&target, &staging).map_err(link_error)?;
        std::fs::rename(&staging, &self.link).map_err(link_error)?;
        Ok(Plug {
            master,
            _slave: slave,
        })
    }

    /// Removes the link, as the device node vanishes when a cable is pulled.
    pub(crate) fn unplug(&self) {
        let _ = std::fs::remove_file(&self.link);
    }
}

impl Drop for PtyLink {
    fn drop(&mut self) {
        self.unplug();
        if let Some(dir) = &self.owned_dir {
            let _ = std::fs::remove_dir(dir);
        }
    }
}
