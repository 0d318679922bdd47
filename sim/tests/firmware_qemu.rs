//! The real firmware, emulated (`sim::emulated_board`): cross-builds `firmware/lm3s6965` (the
//! same `firmware-core` the RP2040 board runs), boots it in QEMU's `lm3s6965evb` with UART0
//! on a pseudo-terminal, and runs the host's serial driver against it with the link tests the
//! simulated controller passes in `tests/controller_link.rs`: hello, home, moves with
//! MotionDone, lights and levels, strobe, host-silence auto-off, corrupted and dropped bytes,
//! and a reset mid-scan. `tests/firmware_scan.rs` captures a scan through it.
//!
//! Skips with a message when `qemu-system-arm` (Debian package `qemu-system-arm`) or the
//! `thumbv7m-none-eabi` Rust target (`rustup target add thumbv7m-none-eabi`) is missing.

use firmware_protocol::{Event, FaultCode, Request, Response};
use rig::{ControllerError, ControllerOptions, LinkEvent, SerialController};
use serialport::{SerialPort, TTYPort};
use sim::emulated_board::{
    EmulatedBoard, LEDS, STEPS_PER_REV, build_lm3s6965, cross_build, has_rust_target, memory_use,
    missing_tools,
};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

/// The LED safety timeout the test build is compiled with (30 s in a normal build).
const SAFETY_TIMEOUT_MS: u32 = 1500;

/// One QEMU at a time: each emulated Cortex-M takes a host core.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// One direction of the noisy line: (noise seed, from, to).
type Direction = (u64, Box<dyn SerialPort>, Box<dyn SerialPort>);

/// Builds the firmware once per test run and prints its flash and RAM use.
fn firmware_elf() -> &'static Result<PathBuf, String> {
    static ELF: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    ELF.get_or_init(|| build_lm3s6965(SAFETY_TIMEOUT_MS))
}

#[test]
fn the_rp2040_firmware_cross_builds_and_fits_the_pico() {
    // Not beside a running emulated board: the build would starve it of CPU.
    let _one = SERIAL.blocking_lock();
    if !has_rust_target("thumbv6m-none-eabi") {
        eprintln!(
            "skipping: Rust target thumbv6m-none-eabi missing (rustup target add thumbv6m-none-eabi)"
        );
        return;
    }
    let dir = sim::emulated_board::firmware_dir().join("rp2040");
    let elf = cross_build(&dir, "thumbv6m-none-eabi", "firmware-rp2040", &[]).unwrap();
    let (flash, ram) = memory_use(&std::fs::read(elf).unwrap()).unwrap();
    assert!(
        flash < 2 * 1024 * 1024 && ram < 256 * 1024,
        "{flash} B flash, {ram} B RAM"
    );
}

/// A running emulated board, by the names the tests below use.
struct Qemu {
    board: EmulatedBoard,
    pty: PathBuf,
}

impl Qemu {
    fn monitor(&self, command: &str) {
        self.board.monitor(command).unwrap();
    }
}

/// A noisy cable between the host and the emulated board: a pty pair for the host, and two
/// threads copying bytes to and from QEMU's pty, corrupting and dropping some.
struct NoisyLine {
    host_side: PathBuf,
    stop: Arc<AtomicBool>,
    _slave: TTYPort,
}

impl NoisyLine {
    fn new(board: &Path, corrupt_rate: f64, drop_rate: f64) -> NoisyLine {
        let (mut master, slave) = TTYPort::pair().expect("a pty pair");
        let host_side = PathBuf::from(slave.name().expect("pty name"));
        let board = serialport::new(board.to_string_lossy(), 115_200)
            .timeout(Duration::from_millis(5))
            .open_native()
            .expect("QEMU's pty opens");
        master.set_timeout(Duration::from_millis(5)).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let master_reader = master.try_clone_native().expect("pty clone");
        let board_reader = board.try_clone_native().expect("pty clone");
        let directions: [Direction; 2] = [
            (1, Box::new(master_reader), Box::new(board)),
            (2, Box::new(board_reader), Box::new(master)),
        ];
        for (seed, mut from, mut to) in directions {
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let mut random = move || {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 11) as f64 / (1u64 << 53) as f64
                };
                let mut buf = [0u8; 256];
                while !stop.load(Ordering::SeqCst) {
                    let n = from.read(&mut buf).unwrap_or(0);
                    let mut out = Vec::with_capacity(n);
                    for &byte in &buf[..n] {
                        if random() < drop_rate {
                            continue;
                        }
                        out.push(if random() < corrupt_rate {
                            byte ^ 0x5A
                        } else {
                            byte
                        });
                    }
                    let _ = to.write_all(&out);
                }
            });
        }
        NoisyLine {
            host_side,
            stop,
            _slave: slave,
        }
    }
}

impl Drop for NoisyLine {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

async fn connect(port: &Path) -> SerialController {
    let selector = port.to_str().unwrap().parse().unwrap();
    let options = ControllerOptions {
        // QEMU notices that its pty was opened within a second; a real board that resets on
        // open takes as long. The first connect waits for it.
        connect_timeout: Duration::from_secs(10),
        ..ControllerOptions::default()
    };
    let started = Instant::now();
    let rig = SerialController::connect(selector, options)
        .await
        .expect("the emulated firmware answers Hello");
    eprintln!(
        "first Hello answered after {:.2} s",
        started.elapsed().as_secs_f64()
    );
    rig
}

/// Boots the emulated board, or explains why not (the test then passes, skipped).
async fn board() -> Option<(tokio::sync::MutexGuard<'static, ()>, Qemu)> {
    if let Some(why) = missing_tools() {
        eprintln!("skipping the emulated-firmware test: {why}");
        return None;
    }
    let guard = SERIAL.lock().await;
    let elf = match firmware_elf() {
        Ok(elf) => elf,
        Err(e) => panic!("{e}"),
    };
    let board = EmulatedBoard::boot(elf).unwrap();
    let pty = board.host_port().to_path_buf();
    Some((guard, Qemu { board, pty }))
}

fn motion_done(events: &mut tokio::sync::broadcast::Receiver<LinkEvent>) -> Vec<i32> {
    let mut done = Vec::new();
    while let Ok(event) = events.try_recv() {
        if let LinkEvent::Controller(Event::MotionDone { position }) = event {
            done.push(position);
        }
    }
    done
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hello_home_and_moves_end_with_motion_done() {
    let Some((_guard, qemu)) = board().await else {
        return;
    };
    let started = Instant::now();
    let rig = connect(&qemu.pty).await;
    let caps = rig.capabilities();
    assert_eq!(caps.led_count, LEDS);
    assert_eq!(caps.steps_per_rev, STEPS_PER_REV);
    let identity = rig.identity().unwrap();
    assert_eq!(&identity.board_serial[..2], b"LM", "{identity:?}");
    assert_eq!(identity.boot_count, 1);
    assert_eq!(identity.firmware_version, [0, 2, 0]);

    let mut events = rig.subscribe();
    rig.home()
        .await
        .expect("homing on the emulated index sensor");
    assert_eq!(motion_done(&mut events), vec![0]);
    assert!(rig.status().await.unwrap().homed);
    for view in 0..8 {
        let target = view * STEPS_PER_REV as i32 / 8;
        assert_eq!(rig.move_to_steps(target).await.unwrap(), target);
    }
    let seen = motion_done(&mut events);
    assert!(seen.len() >= 7, "MotionDone for each move: {seen:?}");
    assert_eq!(rig.status().await.unwrap().position, 7 * 400);
    // Retries are not asserted: a clean line needs none, but an emulated chip starved of CPU
    // (CI builds beside it) answers late and is asked again, which is the driver working.
    eprintln!(
        "emulated: hello, home, 8 moves in {:.2} s ({} retransmits)",
        started.elapsed().as_secs_f64(),
        rig.stats().retransmits
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lights_levels_and_a_strobe() {
    let Some((_guard, qemu)) = board().await else {
        return;
    };
    let rig = connect(&qemu.pty).await;
    for led in [0u16, 23, 24, 95] {
        rig.set_led(led, 100 + led).await.unwrap();
    }
    let status = rig.status().await.unwrap();
    assert_eq!((status.lit, status.lit_count), (Some(0), 4));
    let refused = rig.set_led(96, 1).await.unwrap_err();
    assert!(
        matches!(refused, ControllerError::Refused { .. }),
        "{refused}"
    );
    rig.all_leds_off().await.unwrap();
    assert_eq!(rig.status().await.unwrap().lit_count, 0);
    rig.strobe_led(42, 4095, 300_000).await.unwrap();
    assert_eq!(rig.status().await.unwrap().lit, Some(42));
    // The firmware ends the strobe on its own clock; QEMU's emulated timer may run slower
    // than the host's, so allow it time, and report what it took.
    let started = Instant::now();
    while rig.status().await.unwrap().lit.is_some() {
        assert!(
            started.elapsed() < Duration::from_secs(3),
            "the strobe never ended"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    eprintln!(
        "300 ms strobe ended {:.0} ms after its Ack (host clock)",
        started.elapsed().as_secs_f64() * 1000.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_host_that_falls_silent_gets_its_leds_switched_off() {
    let Some((_guard, qemu)) = board().await else {
        return;
    };
    let rig = connect(&qemu.pty).await;
    let mut events = rig.subscribe();
    rig.set_led(7, 2000).await.unwrap();
    let event = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            if let Ok(LinkEvent::Controller(event)) = events.recv().await {
                return event;
            }
        }
    })
    .await
    .expect("HostSilent within the safety timeout");
    assert_eq!(
        event,
        Event::Fault {
            code: FaultCode::HostSilent
        }
    );
    assert_eq!(rig.status().await.unwrap().lit_count, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_sequence_survives_corrupted_and_dropped_bytes() {
    let Some((_guard, qemu)) = board().await else {
        return;
    };
    let line = NoisyLine::new(&qemu.pty, 0.01, 0.01);
    let rig = connect(&line.host_side).await;
    rig.home().await.unwrap();
    for view in 0..6 {
        let target = view * STEPS_PER_REV as i32 / 6;
        assert_eq!(rig.move_to_steps(target).await.unwrap(), target);
        for led in 0..12 {
            rig.set_led(led, 1000).await.unwrap();
            rig.set_led(led, 0).await.unwrap();
        }
    }
    let status = rig.status().await.unwrap();
    assert_eq!(status.position, 5 * STEPS_PER_REV as i32 / 6);
    assert_eq!(status.lit_count, 0);
    assert!(
        rig.stats().retransmits > 0,
        "1 % noise must have cost retries"
    );
    eprintln!("noisy line: {:?}", rig.stats());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_board_reset_mid_scan_is_noticed_rehomed_and_counted() {
    let Some((_guard, qemu)) = board().await else {
        return;
    };
    let rig = connect(&qemu.pty).await;
    rig.home().await.unwrap();
    rig.move_to_steps(800).await.unwrap();
    rig.set_led(5, 3000).await.unwrap();
    let mut events = rig.subscribe();
    qemu.monitor("system_reset");
    tokio::time::sleep(Duration::from_millis(300)).await;
    // The next command reaches a controller that has not been greeted since it restarted.
    rig.set_led(6, 3000)
        .await
        .expect("greeted again and executed");
    assert_eq!(rig.restarts(), 1);
    let identity = rig.identity().unwrap();
    assert_eq!(
        identity.boot_count, 2,
        "the boot counter survived the reset"
    );
    let mut restarted = false;
    while let Ok(event) = events.try_recv() {
        restarted |= matches!(event, LinkEvent::Restarted { boot_count: 2 });
    }
    assert!(restarted, "LinkEvent::Restarted announced");
    let status = rig.status().await.unwrap();
    assert!(!status.homed, "the reset lost the home position");
    assert_eq!(status.lit, Some(6), "LED 5 went dark with the reset");
    // The next move re-homes first, so the view lands where it was meant to.
    assert_eq!(rig.move_to_steps(1600).await.unwrap(), 1600);
    assert!(rig.status().await.unwrap().homed);
    match rig.request(Request::QueryStatus).await.unwrap() {
        Response::Status(s) => assert_eq!(s.position, 1600),
        other => panic!("{other:?}"),
    }
}
