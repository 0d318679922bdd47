//! The serial link to GRBL: opening the port, the reader thread that splits GRBL's output into
//! lines and dispatches them (the `ok`/`error:n` of the line in flight, status reports, alarms,
//! banners), and the state it has seen.

use super::error::GrblError;
use super::protocol::{StatusReport, banner_version};
use crate::port::PortSelector;
use crate::sync::lock_unpoisoned as lock;
use serialport::SerialPort;
use std::io::{self, Read};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex as StdMutex};
use std::time::Duration;
use tokio::sync::{oneshot, watch};

/// How long the reader thread blocks in one read: how quickly it notices the driver is gone.
const READ_POLL: Duration = Duration::from_millis(5);
/// Write time-out: a healthy port takes a G-code line at once.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);
/// Longest line the reader keeps; GRBL's own lines are far shorter.
const MAX_LINE: usize = 256;

/// The answer to one line.
pub(super) enum Reply {
    Ok(Vec<String>),
    Error(u8),
    /// A banner came first: the reset flushed the line.
    Reset,
}

pub(super) struct Pending {
    pub(super) reply: oneshot::Sender<Reply>,
    /// Lines that came between sending and the `ok` (`$$` settings, `$#` offsets, messages).
    pub(super) lines: Vec<String>,
}

/// What the reader thread has seen; observed through a `watch` channel.
#[derive(Debug, Clone, Default)]
pub(super) struct LinkState {
    pub(super) status: Option<StatusReport>,
    pub(super) statuses: u64,
    /// The latched alarm code, until `clear_alarm`.
    pub(super) alarm: Option<u8>,
    pub(super) alarms: u64,
    /// `[MSG:Reset to continue]`: GRBL ignores everything but a reset (after a hard limit).
    pub(super) needs_reset: bool,
    pub(super) resets: u64,
    pub(super) banner: Option<String>,
    /// Work coordinate offset per axis, as far as known.
    pub(super) wco: [f64; 4],
    /// The G54 offset: what the work offset falls back to when a reset drops `G92`.
    pub(super) g54: [f64; 4],
    pub(super) disconnected: bool,
}

pub(super) struct Shared {
    pub(super) pending: StdMutex<Option<Pending>>,
    pub(super) state: watch::Sender<LinkState>,
}

impl Shared {
    pub(super) fn resolve(&self, make: impl FnOnce(Vec<String>) -> Reply) {
        if let Some(pending) = lock(&self.pending).take() {
            let _ = pending.reply.send(make(pending.lines));
        }
    }

    pub(super) fn handle_line(&self, line: &str) {
        if line.is_empty() {
            return;
        }
        if line == "ok" {
            self.resolve(Reply::Ok);
        } else if let Some(code) = line.strip_prefix("error:") {
            let code = code.trim().parse().unwrap_or(0);
            self.resolve(|_| Reply::Error(code));
        } else if let Some(code) = line.strip_prefix("ALARM:") {
            let code = code.trim().parse().ok();
            tracing::warn!(alarm = ?code, "GRBL alarm");
            self.state.send_modify(|s| {
                s.alarm = code.or(Some(0));
                s.alarms += 1;
            });
        } else if line.starts_with('<') {
            match StatusReport::parse(line) {
                Some(report) => self.state.send_modify(|s| {
                    if let Some(wco) = &report.wco {
                        for (slot, value) in s.wco.iter_mut().zip(wco) {
                            *slot = *value;
                        }
                    }
                    s.status = Some(report);
                    s.statuses += 1;
                }),
                None => tracing::debug!(line, "unparsable GRBL status report"),
            }
        } else if banner_version(line).is_some() {
            // The line in flight first: announcing the reset wakes the driver, whose next line
            // must not be taken for the flushed one.
            self.resolve(|_| Reply::Reset);
            self.state.send_modify(|s| {
                s.resets += 1;
                s.banner = Some(line.to_string());
                s.needs_reset = false;
                // A reset drops the G92 offset; G54 stays.
                s.wco = s.g54;
            });
        } else {
            if line == "[MSG:Reset to continue]" {
                self.state.send_modify(|s| s.needs_reset = true);
            }
            match lock(&self.pending).as_mut() {
                Some(pending) => pending.lines.push(line.to_string()),
                None => tracing::debug!(line, "GRBL says"),
            }
        }
    }
}

/// Splits the byte stream into lines at `\n`, dropping `\r`; pieces are joined across reads.
#[derive(Default)]
struct LineSplitter {
    line: Vec<u8>,
}

impl LineSplitter {
    fn push(&mut self, bytes: &[u8], mut each: impl FnMut(&str)) {
        for &byte in bytes {
            match byte {
                b'\n' => {
                    each(String::from_utf8_lossy(&self.line).trim());
                    self.line.clear();
                }
                b'\r' => {}
                _ if self.line.len() < MAX_LINE => self.line.push(byte),
                _ => {}
            }
        }
    }
}

fn reader_loop(mut port: Box<dyn SerialPort>, shared: Arc<Shared>, alive: Arc<AtomicBool>) {
    let mut buf = [0u8; 256];
    let mut lines = LineSplitter::default();
    while alive.load(Ordering::SeqCst) {
        match port.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => lines.push(&buf[..n], |line| shared.handle_line(line)),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                if alive.load(Ordering::SeqCst) {
                    tracing::warn!(error = %e, "GRBL port failed");
                }
                break;
            }
        }
    }
    // A reader told to stop (the driver dropped, or a new port replaced this one) says nothing.
    if alive.swap(false, Ordering::SeqCst) {
        shared.state.send_modify(|s| s.disconnected = true);
        // Dropping the sender wakes a waiting line with "disconnected".
        lock(&shared.pending).take();
    }
}

/// The open port: its writing half and the flag that keeps its reader thread going.
pub(super) struct Link {
    pub(super) writer: Box<dyn SerialPort>,
    pub(super) alive: Arc<AtomicBool>,
}

/// Resolves the selector (again: a `usb:SERIAL` device may come back under another path).
pub(super) fn resolve_port(selector: &PortSelector) -> Result<String, GrblError> {
    let path = selector.resolve()?;
    Ok(path.display().to_string())
}

/// Opens `port` and starts its reader thread.
pub(super) fn open_link(
    port: &str,
    baud_rate: u32,
    shared: &Arc<Shared>,
) -> Result<Link, GrblError> {
    let open_error = |source| {
        GrblError::Port(crate::port::PortError::Open {
            port: port.to_string(),
            source,
        })
    };
    let (writer, reader) = crate::port::open_split(port, baud_rate, READ_POLL, WRITE_TIMEOUT)?;
    let alive = Arc::new(AtomicBool::new(true));
    shared.state.send_modify(|s| s.disconnected = false);
    let (thread_shared, thread_alive) = (Arc::clone(shared), Arc::clone(&alive));
    std::thread::Builder::new()
        .name(format!("rig-grbl-{port}"))
        .spawn(move || reader_loop(reader, thread_shared, thread_alive))
        .map_err(|e| open_error(serialport::Error::from(e)))?;
    Ok(Link { writer, alive })
}

/// A failure of the port itself (as opposed to GRBL's answer): worth reopening it.
pub(super) fn is_link_error(error: &GrblError) -> bool {
    matches!(
        error,
        GrblError::Disconnected { .. } | GrblError::Write { .. }
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_arriving_in_pieces_are_joined() {
        let (state, _) = watch::channel(LinkState::default());
        let shared = Shared {
            pending: StdMutex::new(None),
            state,
        };
        let (tx, mut rx) = oneshot::channel();
        *lock(&shared.pending) = Some(Pending {
            reply: tx,
            lines: Vec::new(),
        });
        // "$100=100.000\r\n", a status report and "ok" arriving in three arbitrary pieces.
        let mut splitter = LineSplitter::default();
        for chunk in [
            &b"$100=1"[..],
            b"00.000\r\n<Idle|MPos:1.000,0,0|FS:0,0>\r",
            b"\nok\r\n",
        ] {
            splitter.push(chunk, |line| shared.handle_line(line));
        }
        match rx.try_recv() {
            Ok(Reply::Ok(lines)) => assert_eq!(lines, vec!["$100=100.000".to_string()]),
            _ => panic!("expected ok with the setting line"),
        }
        assert_eq!(shared.state.borrow().statuses, 1);
    }
}
