//! The real controller firmware on an emulated chip: cross-builds `firmware/lm3s6965` (the
//! same `firmware-core` the RP2040 board runs), boots it in QEMU's `lm3s6965evb` with UART0
//! (the host link) and UART1 (the output probe) on pseudo-terminals, and reads the probe so a
//! [`VirtualCamera`](crate::VirtualCamera) can image what the firmware drives.
//!
//! Emulated, not real: the turntable (a step counter fed by the firmware's STEP pulses, with
//! an index flag [`INDEX_AT_STEPS`] from power-on) and the LED chain's far end (QEMU's SSI bus
//! takes the bits). Everything else — step generation on the timer tick, index homing, the
//! protocol, the watchdog, the boot counter — is the firmware's own code on an emulated
//! Cortex-M3.
//!
//! Needs `qemu-system-arm` (Debian package `qemu-system-arm`) and the `thumbv7m-none-eabi`
//! Rust target; [`missing_tools`] says which is absent, so tests can skip naming it.

use crate::camera::{RigState, RigView};
use firmware_core::probe;
use serialport::SerialPort;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The emulated board's settings (`firmware/lm3s6965/src/main.rs`).
pub const STEPS_PER_REV: u32 = 3200;
/// LEDs on the emulated board's chain (four TLC5947s).
pub const LEDS: u16 = 96;
/// Full level of the chain (12-bit).
pub const MAX_LED_LEVEL: u16 = 4095;
/// Where the emulated table's index flag sits, in steps from power-on.
pub const INDEX_AT_STEPS: u32 = 700;
/// The Rust target of the emulated board.
pub const TARGET: &str = "thumbv7m-none-eabi";

/// Why the emulated board cannot run here, if it cannot: the missing tool and how to get it.
pub fn missing_tools() -> Option<String> {
    if Command::new("qemu-system-arm")
        .arg("--version")
        .output()
        .is_err()
    {
        return Some("qemu-system-arm not found (Debian: apt-get install qemu-system-arm)".into());
    }
    if !has_rust_target(TARGET) {
        return Some(format!(
            "Rust target {TARGET} missing (rustup target add {TARGET})"
        ));
    }
    None
}

/// Whether rustup has installed the standard library for `target`.
pub fn has_rust_target(target: &str) -> bool {
    let Ok(sysroot) = Command::new("rustc").args(["--print", "sysroot"]).output() else {
        return false;
    };
    let sysroot = String::from_utf8_lossy(&sysroot.stdout).trim().to_string();
    Path::new(&sysroot)
        .join("lib/rustlib")
        .join(target)
        .exists()
}

/// The workspace's `firmware/` folder.
pub fn firmware_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware")
}

/// Cross-builds the emulated board's firmware with its LED safety timeout set to
/// `safety_timeout_ms` (tests shorten it) and returns the ELF image.
pub fn build_lm3s6965(safety_timeout_ms: u32) -> Result<PathBuf, String> {
    cross_build(
        &firmware_dir().join("lm3s6965"),
        TARGET,
        "firmware-lm3s6965",
        &[("RIG_SAFETY_TIMEOUT_MS", safety_timeout_ms.to_string())],
    )
}

/// `cargo build --release` of a board crate for `target` (its own target folder beside the
/// outer one: the outer cargo holds the lock on its own); prints the image's flash and RAM.
pub fn cross_build(
    crate_dir: &Path,
    target: &str,
    binary: &str,
    env: &[(&str, String)],
) -> Result<PathBuf, String> {
    let outer = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"));
    // One folder per build settings, so tests that build other settings do not rebuild these.
    let flavour: String = env.iter().map(|(k, v)| format!("-{k}={v}")).collect();
    let target_dir = outer.join(format!("{binary}-cross{}", flavour.to_lowercase()));
    let started = Instant::now();
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let status = Command::new(cargo)
        // From the crate's folder, so its .cargo/config.toml (linker scripts) applies.
        .current_dir(crate_dir)
        .args(["build", "--release", "--locked", "--target", target])
        .env("CARGO_TARGET_DIR", &target_dir)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .env_remove("RUSTFLAGS")
        .status()
        .map_err(|e| format!("cannot run cargo: {e}"))?;
    if !status.success() {
        return Err(format!("cross-building {} failed", crate_dir.display()));
    }
    let elf = target_dir.join(target).join("release").join(binary);
    let bytes = std::fs::read(&elf).map_err(|e| format!("{}: {e}", elf.display()))?;
    let (flash, ram) = memory_use(&bytes).ok_or("not a 32-bit ELF")?;
    eprintln!(
        "{binary} ({target}, release): flash {flash} bytes, RAM {ram} bytes (static; the \
         stack comes on top); built in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Ok(elf)
}

/// Flash and RAM bytes of an ELF32 image: allocated sections in flash (below 0x2000_0000),
/// in RAM (from it), with `.data` counted in both (its initial values live in flash).
pub fn memory_use(elf: &[u8]) -> Option<(u64, u64)> {
    let u16_at = |at: usize| Some(u16::from_le_bytes(elf.get(at..at + 2)?.try_into().ok()?));
    let u32_at = |at: usize| Some(u32::from_le_bytes(elf.get(at..at + 4)?.try_into().ok()?));
    if elf.get(..5)? != b"\x7fELF\x01" {
        return None;
    }
    let (shoff, shentsize, shnum) = (
        u32_at(0x20)? as usize,
        u16_at(0x2E)? as usize,
        u16_at(0x30)?,
    );
    const SHF_ALLOC: u32 = 2;
    const SHT_NOBITS: u32 = 8;
    let (mut flash, mut ram) = (0u64, 0u64);
    for i in 0..shnum as usize {
        let header = shoff + i * shentsize;
        let (kind, flags, addr, size) = (
            u32_at(header + 4)?,
            u32_at(header + 8)?,
            u32_at(header + 12)?,
            u32_at(header + 20)? as u64,
        );
        if flags & SHF_ALLOC == 0 {
            continue;
        }
        if addr >= 0x2000_0000 {
            ram += size;
            if kind != SHT_NOBITS {
                flash += size;
            }
        } else {
            flash += size;
        }
    }
    Some((flash, ram))
}

/// A running emulated board; QEMU is killed on drop.
pub struct EmulatedBoard {
    child: Child,
    host_port: PathBuf,
    probe_port: PathBuf,
    monitor: PathBuf,
    dir: PathBuf,
}

impl EmulatedBoard {
    /// Boots `elf` in QEMU's `lm3s6965evb` and waits (up to 10 s) for it to name its ports.
    pub fn boot(elf: &Path) -> Result<Self, String> {
        let dir = std::env::temp_dir().join(format!(
            "rig-qemu-{}-{}",
            std::process::id(),
            unique_suffix()
        ));
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let monitor = dir.join("monitor.sock");
        let mut child = Command::new("qemu-system-arm")
            .args(["-M", "lm3s6965evb", "-nographic"])
            // serial0 is UART0 (the host link), serial1 is UART1 (the probe).
            .args(["-serial", "pty", "-serial", "pty", "-monitor"])
            .arg(format!("unix:{},server,nowait", monitor.display()))
            .arg("-kernel")
            .arg(elf)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("qemu-system-arm does not start: {e}"))?;
        // QEMU names each pty ("char device redirected to /dev/pts/N (label serial0)") on
        // stdout or stderr depending on its version: read both.
        let (tx, rx) = std::sync::mpsc::channel();
        let streams: [Box<dyn Read + Send>; 2] = [
            Box::new(child.stdout.take().ok_or("no QEMU stdout")?),
            Box::new(child.stderr.take().ok_or("no QEMU stderr")?),
        ];
        for stream in streams {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    let Some(at) = line.find("/dev/pts/") else {
                        continue;
                    };
                    let path = line[at..].split_whitespace().next().unwrap_or("");
                    let label = if line.contains("serial1") { 1 } else { 0 };
                    let _ = tx.send((label, PathBuf::from(path)));
                }
            });
        }
        let mut ports: [Option<PathBuf>; 2] = [None, None];
        let deadline = Instant::now() + Duration::from_secs(10);
        while ports.iter().any(Option::is_none) {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok((label, path)) => ports[label] = Some(path),
                Err(_) => {
                    let _ = child.kill();
                    return Err("QEMU did not name its two serial ptys within 10 s".into());
                }
            }
        }
        let [Some(host_port), Some(probe_port)] = ports else {
            unreachable!("the loop above ends only with both ports named");
        };
        Ok(Self {
            child,
            host_port,
            probe_port,
            monitor,
            dir,
        })
    }

    /// The host link (UART0): what `SerialController::connect` opens.
    pub fn host_port(&self) -> &Path {
        &self.host_port
    }

    /// The output probe (UART1): what [`BoardProbe::open`] opens.
    pub fn probe_port(&self) -> &Path {
        &self.probe_port
    }

    /// A QEMU monitor command (`system_reset` resets the chip as its reset pin would).
    pub fn monitor(&self, command: &str) -> Result<(), String> {
        let mut socket = std::os::unix::net::UnixStream::connect(&self.monitor)
            .map_err(|e| format!("QEMU monitor {}: {e}", self.monitor.display()))?;
        socket
            .write_all(format!("{command}\n").as_bytes())
            .map_err(|e| format!("QEMU monitor: {e}"))?;
        std::thread::sleep(Duration::from_millis(200));
        Ok(())
    }
}

impl Drop for EmulatedBoard {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn unique_suffix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The emulated board's output probe ([`firmware_core::probe`]) as a [`RigView`]: a thread
/// keeps reading the probe's pty (QEMU stalls the emulated chip when a pty's buffer fills),
/// and [`RigView::now`] first reads whatever has arrived, so a state the board reported before
/// answering the host is seen by a camera that captures after the answer.
pub struct BoardProbe {
    shared: Arc<ProbeShared>,
    path: PathBuf,
}

struct ProbeShared {
    reader: Mutex<ProbeReader>,
    stop: AtomicBool,
}

struct ProbeReader {
    port: Box<dyn SerialPort>,
    partial: Vec<u8>,
    state: RigState,
    lines: u64,
}

impl ProbeReader {
    /// Reads what the pty holds now and applies every complete line.
    fn drain(&mut self) {
        let mut buf = [0u8; 4096];
        loop {
            match self.port.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    self.partial.extend_from_slice(&buf[..n]);
                    self.apply_lines();
                    if n < buf.len() {
                        break;
                    }
                }
                Err(_) => break,
            }
        }
    }

    fn apply_lines(&mut self) {
        let mut levels = [0u16; LEDS as usize];
        while let Some(end) = self.partial.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.partial.drain(..=end).collect();
            // A line torn when the probe was opened mid-line is skipped; the next one is whole.
            let Some(decoded) = probe::decode(&line, &mut levels) else {
                continue;
            };
            self.state = RigState {
                position_steps: decoded.table_steps.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
                leds: if decoded.blanked {
                    vec![0; decoded.leds]
                } else {
                    levels[..decoded.leds].to_vec()
                },
                trigger_active: decoded.trigger,
            };
            self.lines += 1;
        }
        // Nothing the probe writes is this long: garbage, not a line.
        if self.partial.len() > 4 * probe::max_line_len(LEDS as usize) {
            self.partial.clear();
        }
    }
}

impl BoardProbe {
    /// Opens the probe's pty and waits (up to 5 s) for the first complete report.
    pub fn open(path: &Path) -> Result<Self, String> {
        let port = serialport::new(path.to_string_lossy(), 115_200)
            .timeout(Duration::ZERO)
            .open()
            .map_err(|e| format!("the probe pty {}: {e}", path.display()))?;
        let shared = Arc::new(ProbeShared {
            reader: Mutex::new(ProbeReader {
                port,
                partial: Vec::new(),
                state: RigState {
                    position_steps: 0,
                    leds: vec![0; LEDS as usize],
                    trigger_active: false,
                },
                lines: 0,
            }),
            stop: AtomicBool::new(false),
        });
        let background = Arc::clone(&shared);
        std::thread::Builder::new()
            .name("board-probe".into())
            .spawn(move || {
                while !background.stop.load(Ordering::SeqCst) {
                    lock(&background.reader).drain();
                    std::thread::sleep(Duration::from_millis(2));
                }
            })
            .map_err(|e| format!("cannot start the probe reader: {e}"))?;
        let probe = Self {
            shared,
            path: path.to_path_buf(),
        };
        // The board reports at least every 100 ms.
        let deadline = Instant::now() + Duration::from_secs(5);
        while probe.lines() == 0 {
            if Instant::now() >= deadline {
                return Err(format!(
                    "no probe report on {} within 5 s (is it the board's second serial port?)",
                    path.display()
                ));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(probe)
    }

    /// Complete reports read so far.
    pub fn lines(&self) -> u64 {
        lock(&self.shared.reader).lines
    }
}

impl Drop for BoardProbe {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
    }
}

impl RigView for BoardProbe {
    fn describe(&self) -> String {
        format!("the emulated board (probe {})", self.path.display())
    }

    fn steps_per_rev(&self) -> u32 {
        STEPS_PER_REV
    }

    fn max_led_level(&self) -> u16 {
        MAX_LED_LEVEL
    }

    fn has_trigger(&self) -> bool {
        true
    }

    fn now(&self) -> RigState {
        let mut reader = lock(&self.shared.reader);
        reader.drain();
        reader.state.clone()
    }
}

use rig::lock_unpoisoned as lock;
