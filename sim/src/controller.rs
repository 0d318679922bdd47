//! The simulated controller: `firmware_protocol::Controller` driven in real time on the master
//! side of a pseudo-terminal, as a firmware main loop would drive it on a microcontroller.
//!
//! The host opens [`SimController::path`], a symbolic link to the pty's slave side that stays
//! put when the simulated USB cable is unplugged and plugged back (the pty number changes, as a
//! real device's `/dev/ttyACM*` can; the link plays the part of `/dev/serial/by-id/…`).
//!
//! Fault injection: corrupted and dropped bytes in both directions, slow replies, hardware faults
//! (stall, end-stop, over-current), unplugging for a while, a restart of the firmware (reset or
//! watchdog: its state is lost, its boot counter goes up) and a swap for another board. Every executed request is logged
//! with its answer, so tests can check that each command ran exactly once.

use crate::pty::{Plug, PtyLink};
use firmware_protocol::{
    Controller, ControllerConfig, ExecutionHook, FaultCode, Request, Response, Seq,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One iteration of the firmware loop waits at most this long for input: the controller's time
/// resolution (motion, strobes) and the added latency of every reply.
const LOOP_PERIOD: Duration = Duration::from_millis(1);

/// Line faults to inject. All rates are per byte, in both directions.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultInjection {
    /// Probability that a byte is replaced by a different random byte.
    pub corrupt_rate: f64,
    /// Probability that a byte is lost.
    pub drop_rate: f64,
    /// Extra delay before the controller's output is sent.
    pub reply_delay: Duration,
    /// Seed of the fault generator, so a failing run can be repeated.
    pub seed: u64,
}

impl Default for FaultInjection {
    fn default() -> Self {
        Self {
            corrupt_rate: 0.0,
            drop_rate: 0.0,
            reply_delay: Duration::ZERO,
            seed: 1,
        }
    }
}

/// Everything the simulated controller is configured with.
#[derive(Debug, Clone, Default)]
pub struct SimControllerConfig {
    /// The firmware's settings (LED count, steps/rev, speed, acceleration, safety timeout).
    pub controller: ControllerConfig,
    /// Line faults.
    pub faults: FaultInjection,
    /// Where to put the stable port link; a fresh temporary folder when `None`.
    pub link_dir: Option<PathBuf>,
}

/// One request the controller executed (repeats answered from its cache are not listed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExecutedRequest {
    /// The host's sequence number.
    pub seq: Seq,
    /// What was asked.
    pub request: Request,
    /// What was answered.
    pub response: Response,
    /// When, since the controller started.
    pub at: Duration,
}

/// Failure to set the simulated controller up.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The pseudo-terminal could not be created.
    #[error("cannot create a pseudo-terminal for the simulated controller: {0}")]
    Pty(#[from] serialport::Error),
    /// The link folder or link could not be written.
    #[error("cannot create the simulated controller's port link {path}: {source}")]
    Link {
        /// The path at fault.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
}

struct SimState {
    controller: Controller,
    /// The configuration the firmware boots with (its boot counter advances per restart).
    boot_config: ControllerConfig,
    log: Vec<ExecutedRequest>,
    faults: FaultInjection,
    rng: StdRng,
    unplug_until: Option<Instant>,
    /// Output held back by `reply_delay`: (release time, bytes).
    delayed: VecDeque<(Instant, Vec<u8>)>,
}

impl SimState {
    /// Applies the configured drop and corruption rates to bytes crossing the line.
    fn garble(&mut self, bytes: &[u8]) -> Vec<u8> {
        let (corrupt, drop) = (self.faults.corrupt_rate, self.faults.drop_rate);
        if corrupt <= 0.0 && drop <= 0.0 {
            return bytes.to_vec();
        }
        let mut out = Vec::with_capacity(bytes.len());
        for &byte in bytes {
            if self.rng.random_bool(drop.clamp(0.0, 1.0)) {
                continue;
            }
            if self.rng.random_bool(corrupt.clamp(0.0, 1.0)) {
                out.push(byte ^ self.rng.random_range(1..=255u8));
            } else {
                out.push(byte);
            }
        }
        out
    }
}

struct Logger<'a> {
    log: &'a mut Vec<ExecutedRequest>,
    at: Duration,
}

impl ExecutionHook for Logger<'_> {
    fn executed(&mut self, seq: Seq, request: &Request, response: &Response) {
        self.log.push(ExecutedRequest {
            seq,
            request: *request,
            response: *response,
            at: self.at,
        });
    }
}

struct Shared {
    state: Mutex<SimState>,
    stop: AtomicBool,
}

impl Shared {
    fn state(&self) -> MutexGuard<'_, SimState> {
        rig::lock_unpoisoned(&self.state)
    }
}

/// A running simulated controller. Dropping it stops the firmware loop and removes the link.
pub struct SimController {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    link: Arc<PtyLink>,
}

impl SimController {
    /// Starts the firmware loop on a fresh pseudo-terminal.
    pub fn start(config: SimControllerConfig) -> Result<Self, SimError> {
        let link = Arc::new(PtyLink::new(config.link_dir, "rig-sim", "ttyRIG")?);
        let plug = link.plug_in(LOOP_PERIOD)?;
        let shared = Arc::new(Shared {
            state: Mutex::new(SimState {
                controller: Controller::new(config.controller),
                boot_config: config.controller,
                log: Vec::new(),
                rng: StdRng::seed_from_u64(config.faults.seed),
                faults: config.faults,
                unplug_until: None,
                delayed: VecDeque::new(),
            }),
            stop: AtomicBool::new(false),
        });
        let thread_shared = Arc::clone(&shared);
        let thread_link = Arc::clone(&link);
        let thread = std::thread::Builder::new()
            .name("sim-controller".into())
            .spawn(move || firmware_loop(thread_shared, plug, thread_link))
            .map_err(|source| SimError::Link {
                path: link.path().to_path_buf(),
                source,
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
            link,
        })
    }

    /// The port to open: a link that survives unplugging.
    pub fn path(&self) -> &Path {
        self.link.path()
    }

    /// Requests executed so far, in order.
    pub fn execution_log(&self) -> Vec<ExecutedRequest> {
        self.shared.state().log.clone()
    }

    /// Reads the firmware state (position, LED levels, faults) — what the virtual camera and
    /// tests look at, never a side channel from the host.
    pub fn inspect<R>(&self, read: impl FnOnce(&Controller) -> R) -> R {
        read(&self.shared.state().controller)
    }

    /// Changes the line faults from now on.
    pub fn set_faults(&self, faults: FaultInjection) {
        let mut state = self.shared.state();
        state.rng = StdRng::seed_from_u64(faults.seed);
        state.faults = faults;
    }

    /// Raises a hardware fault as the motor driver or a sensor would.
    pub fn inject_fault(&self, code: FaultCode) {
        self.shared.state().controller.inject_fault(code);
    }

    /// Restarts the firmware as a reset or the watchdog would: motion, home, lights, session
    /// and reply cache are lost, the boot counter goes up; the port stays open.
    pub fn restart(&self) {
        let mut state = self.shared.state();
        state.boot_config.identity.boot_count += 1;
        state.controller = Controller::new(state.boot_config);
    }

    /// Replaces the board by another one with serial `board_serial` (as if a different
    /// controller were plugged into the same port), freshly booted.
    pub fn swap_board(&self, board_serial: [u8; 8]) {
        let mut state = self.shared.state();
        state.boot_config.identity.board_serial = board_serial;
        state.boot_config.identity.boot_count = 1;
        state.controller = Controller::new(state.boot_config);
    }

    /// Pulls the cable for `duration`: the pty disappears (the host's reads fail), the firmware
    /// keeps running (a move in progress finishes), then a new pty appears behind the same link.
    pub fn unplug_for(&self, duration: Duration) {
        self.shared.state().unplug_until = Some(Instant::now() + duration);
    }
}

impl Drop for SimController {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        // The link itself goes when the last handle to it (this one) drops.
    }
}

fn firmware_loop(shared: Arc<Shared>, plug: Plug, link: Arc<PtyLink>) {
    let started = Instant::now();
    let mut plug = Some(plug);
    let mut input = [0u8; 512];
    let mut output = [0u8; 1024];
    while !shared.stop.load(Ordering::SeqCst) {
        let unplugged = shared
            .state()
            .unplug_until
            .is_some_and(|until| Instant::now() < until);
        if unplugged && plug.is_some() {
            plug = None;
            link.unplug();
        } else if !unplugged && plug.is_none() {
            match link.plug_in(LOOP_PERIOD) {
                Ok(fresh) => plug = Some(fresh),
                Err(e) => tracing::warn!(error = %e, "simulated controller cannot re-plug"),
            }
            shared.state().unplug_until = None;
        }

        let received = match plug.as_mut() {
            // An error is a time-out (no input) or a closed host side: nothing received.
            Some(p) => p.master.read(&mut input).unwrap_or_default(),
            None => {
                std::thread::sleep(LOOP_PERIOD);
                0
            }
        };

        let now = Instant::now();
        let elapsed = now.duration_since(started);
        let now_us = elapsed.as_micros() as u64;
        let to_send = {
            let mut state = shared.state();
            let incoming = state.garble(&input[..received]);
            let SimState {
                controller, log, ..
            } = &mut *state;
            controller.receive(&incoming, now_us, &mut Logger { log, at: elapsed });
            controller.tick(now_us);
            let n = controller.pop_output(&mut output);
            if n > 0 {
                let outgoing = state.garble(&output[..n]);
                let release = now + state.faults.reply_delay;
                state.delayed.push_back((release, outgoing));
            }
            let mut due = Vec::new();
            while state.delayed.front().is_some_and(|(at, _)| *at <= now) {
                if let Some((_, bytes)) = state.delayed.pop_front() {
                    due.extend(bytes);
                }
            }
            due
        };
        if let (Some(p), false) = (plug.as_mut(), to_send.is_empty()) {
            // With no host reading, the pty buffer fills and the write times out: the bytes are
            // lost, as on a real line with nobody listening.
            let _ = p.master.write_all(&to_send);
        }
    }
}
