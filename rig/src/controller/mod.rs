//! Async client for the rig controller protocol (`firmware-protocol`) over a serial port.
//!
//! Design:
//! - One request in flight at a time. Each gets a fresh sequence number; retries (after a
//!   time-out, a corrupt frame from the controller, or a `FrameError`) reuse it, so the
//!   controller executes every request once however often it is sent.
//! - A reader thread per open port decodes frames (serialport is blocking) and hands replies to
//!   the waiting request and events to a broadcast channel.
//! - When the port fails (unplugged, USB reset) the next request re-opens it — by path or by USB
//!   serial number — repeats `Hello` with the same session nonce (so the controller's reply
//!   cache still recognises the interrupted request), checks the controller is the same one,
//!   and carries on.
//! - A controller that restarted (reset, watchdog, power) is noticed — by `session_resumed`
//!   and the boot counter in its `Hello` answer after a reconnect, or by `NotGreeted` when the
//!   port stayed open — greeted again, counted in [`SerialController::restarts`], re-homed
//!   before the next move if it had been homed, and announced as [`LinkEvent::Restarted`]. A
//!   different board (another serial) after a reconnect is refused.
//! - `move_to` resolves on `MotionDone`; it also polls the status, since an event can be lost on
//!   a noisy line or during a reconnect, and gives up after the trapezoidal move time plus a
//!   margin.
//!
//! Writes are small (≤ 64 bytes) and done inline: a serial driver's buffer never fills with
//! one request in flight, so they do not block the runtime in practice.

mod error;

pub use error::ControllerError;

use crate::error::HardwareError;
use crate::port::PortSelector;
use crate::traits::{
    Disturbances, LightArray, Turntable, angle_to_steps, steps_to_angle, trapezoid_duration,
};
use async_trait::async_trait;
use firmware_protocol::{
    Capabilities, ControllerMessage, ErrorCode, Event, FaultCode, FrameDecoder, FrameError,
    HostMessage, Identity, MAX_FRAME_LEN, PROTOCOL_VERSION, Request, Response, Seq, Status,
    decode_payload, encode_frame,
};
use serialport::SerialPort;
use std::io::{self, Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU64, Ordering};
use std::sync::{Arc, Mutex as StdMutex, OnceLock};
use std::time::{Duration, Instant};
use tokio::sync::{Mutex, broadcast, oneshot};

/// How long the reader thread blocks in one read. It bounds how quickly the thread notices a
/// closed link, and a frame still open after a read this long without bytes is ended as if its
/// delimiter had come (the delimiter was lost on the line; the CRC decides if the rest is whole).
const READ_POLL: Duration = Duration::from_millis(5);
/// Write time-out: a healthy port takes a 64-byte frame at once.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);
/// Pause between attempts to re-open a vanished port (USB re-enumeration takes ~100 ms–1 s).
const REOPEN_INTERVAL: Duration = Duration::from_millis(50);

/// Tunables of the driver. The defaults suit a USB controller; a slow UART wants a longer
/// `reply_timeout`.
#[derive(Debug, Clone)]
pub struct ControllerOptions {
    /// Baud rate (ignored by USB CDC devices).
    pub baud_rate: u32,
    /// How long one attempt waits for its reply.
    pub reply_timeout: Duration,
    /// Attempts per request before giving up (the first send included).
    pub attempts: u32,
    /// How long to keep trying to re-open a port that disappeared.
    pub reconnect_timeout: Duration,
    /// How long the first connect keeps greeting a controller that does not answer yet: a
    /// board that resets when its port opens (Arduino-style auto-reset, a USB CDC device
    /// still enumerating, QEMU noticing its pty was opened) needs a second or two.
    pub connect_timeout: Duration,
    /// Status poll interval while waiting for a move.
    pub status_poll_interval: Duration,
    /// Slack added to the computed move time before a move counts as stuck.
    pub move_margin: Duration,
}

impl Default for ControllerOptions {
    fn default() -> Self {
        Self {
            baud_rate: 115_200,
            reply_timeout: Duration::from_millis(100),
            attempts: 10,
            reconnect_timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(5),
            status_poll_interval: Duration::from_millis(250),
            move_margin: Duration::from_secs(2),
        }
    }
}

/// Something that happened on the link, for observers (logs, progress displays).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkEvent {
    /// An event the controller sent.
    Controller(Event),
    /// The port failed; the next request will try to re-open it.
    Disconnected,
    /// The port was re-opened, the controller answered `Hello`, and its state was re-read.
    Reconnected {
        /// The controller's state right after reconnecting.
        status: Status,
    },
    /// The controller restarted since the host last greeted it: its home position and lights
    /// were lost. Frames captured across it must be retaken.
    Restarted {
        /// The controller's boot counter now.
        boot_count: u32,
    },
}

/// Counters of the link's health since connecting.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Requests completed.
    pub requests: u64,
    /// Extra sends of a request (after a time-out or a corrupt frame).
    pub retransmits: u64,
    /// Times the port was re-opened.
    pub reconnects: u64,
    /// Times the controller was found restarted.
    pub restarts: u64,
}

enum Incoming {
    Reply(Response),
    Retransmit,
    Disconnected,
}

/// Shared between the async side and the reader thread.
struct Dispatch {
    pending: StdMutex<Option<(Seq, oneshot::Sender<Incoming>)>>,
    events: broadcast::Sender<LinkEvent>,
    /// Faults, cut-offs, restarts and lost links so far (see [`LightArray::disturbances`]).
    /// Counted by the reader thread as the bytes arrive, so an event the controller sent
    /// before its reply to a request is counted before that request returns.
    disturbances: StdMutex<Disturbances>,
}

impl Dispatch {
    fn disturbed(&self, what: String) {
        let mut disturbances = lock(&self.disturbances);
        disturbances.count += 1;
        disturbances.last = Some(what);
    }

    fn await_reply(&self, seq: Seq) -> oneshot::Receiver<Incoming> {
        let (tx, rx) = oneshot::channel();
        *lock(&self.pending) = Some((seq, tx));
        rx
    }

    fn resolve(&self, incoming: Incoming, seq: Option<Seq>) {
        let mut pending = lock(&self.pending);
        let matches = match (&*pending, seq) {
            (Some((waiting, _)), Some(seq)) => *waiting == seq,
            (Some(_), None) => true,
            (None, _) => false,
        };
        if matches && let Some((_, tx)) = pending.take() {
            let _ = tx.send(incoming);
        }
    }

    fn deliver(&self, message: ControllerMessage) {
        match message {
            ControllerMessage::Reply { seq, response } => {
                self.resolve(Incoming::Reply(response), Some(seq))
            }
            ControllerMessage::Event(event) => {
                if let Event::Fault { code } = event {
                    self.disturbed(match code {
                        FaultCode::HostSilent => "the controller's safety cut-off switched the LEDs off (it heard nothing from the host for its safety timeout)".to_string(),
                        code => format!("the controller reported a fault ({code:?}) and switched the LEDs off"),
                    });
                }
                let _ = self.events.send(LinkEvent::Controller(event));
            }
            ControllerMessage::FrameError(_) => self.resolve(Incoming::Retransmit, None),
        }
    }
}

// A panic in the reader thread must not take the driver down with it.
use crate::sync::lock_unpoisoned as lock;

/// An open port with its reader thread.
struct Link {
    writer: Box<dyn SerialPort>,
    alive: Arc<AtomicBool>,
    path: PathBuf,
}

impl Drop for Link {
    fn drop(&mut self) {
        // The reader thread sees this within one READ_POLL and exits without reporting.
        self.alive.store(false, Ordering::SeqCst);
    }
}

fn reader_loop(mut port: Box<dyn SerialPort>, dispatch: Arc<Dispatch>, alive: Arc<AtomicBool>) {
    let mut decoder = FrameDecoder::new();
    let mut buf = [0u8; 512];
    let failure = loop {
        if !alive.load(Ordering::SeqCst) {
            return;
        }
        match port.read(&mut buf) {
            Ok(0) => break io::Error::new(io::ErrorKind::UnexpectedEof, "port closed"),
            Ok(n) => {
                for &byte in &buf[..n] {
                    handle_frame(decoder.push(byte), &dispatch);
                }
            }
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                if decoder.in_frame() {
                    handle_frame(decoder.end_frame(), &dispatch);
                }
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => break e,
        }
    };
    if alive.swap(false, Ordering::SeqCst) {
        tracing::warn!(error = %failure, "controller port failed");
        dispatch.disturbed(format!("the link to the controller was lost ({failure})"));
        dispatch.resolve(Incoming::Disconnected, None);
        let _ = dispatch.events.send(LinkEvent::Disconnected);
    }
}

fn handle_frame(frame: Option<Result<&[u8], FrameError>>, dispatch: &Dispatch) {
    match frame {
        None => {}
        Some(Ok(payload)) => match decode_payload::<ControllerMessage>(payload) {
            Ok(message) => dispatch.deliver(message),
            Err(_) => dispatch.resolve(Incoming::Retransmit, None),
        },
        // A reply was probably in there: ask again now instead of waiting for the time-out.
        Some(Err(_)) => dispatch.resolve(Incoming::Retransmit, None),
    }
}

enum ExchangeError {
    LinkDown,
    NoAnswer(u32),
}

/// The native rig controller on a serial port. Cheap to clone; clones share the link.
#[derive(Clone)]
pub struct SerialController {
    inner: Arc<Inner>,
}

struct Inner {
    selector: PortSelector,
    options: ControllerOptions,
    session: u32,
    capabilities: OnceLock<Capabilities>,
    /// The identity of the last `Hello` answer.
    identity: StdMutex<Option<Identity>>,
    /// Whether the axis was homed through this driver (so a restart must re-home it).
    homed: AtomicBool,
    restarts: AtomicU64,
    next_seq: AtomicU16,
    /// Holding this lock is holding the right to have a request in flight.
    link: Mutex<Option<Link>>,
    last_path: StdMutex<PathBuf>,
    dispatch: Arc<Dispatch>,
    requests: AtomicU64,
    retransmits: AtomicU64,
    reconnects: AtomicU64,
}

impl SerialController {
    /// Opens the port, performs the handshake and checks the protocol version.
    pub async fn connect(
        selector: PortSelector,
        options: ControllerOptions,
    ) -> Result<Self, ControllerError> {
        let (events, _) = broadcast::channel(256);
        let inner = Arc::new(Inner {
            last_path: StdMutex::new(PathBuf::from(selector.to_string())),
            selector,
            options,
            session: rand::random(),
            capabilities: OnceLock::new(),
            identity: StdMutex::new(None),
            homed: AtomicBool::new(false),
            restarts: AtomicU64::new(0),
            next_seq: AtomicU16::new(1),
            link: Mutex::new(None),
            dispatch: Arc::new(Dispatch {
                pending: StdMutex::new(None),
                events,
                disturbances: StdMutex::new(Disturbances::default()),
            }),
            requests: AtomicU64::new(0),
            retransmits: AtomicU64::new(0),
            reconnects: AtomicU64::new(0),
        });
        let started = Instant::now();
        let link = loop {
            match inner.open_and_greet().await {
                Ok(link) => break link,
                // Silence or a vanishing port may be a board still starting; anything else
                // (no such port, another protocol, permissions) will not change by waiting.
                Err(
                    e @ (ControllerError::NoAnswer { .. } | ControllerError::Disconnected { .. }),
                ) => {
                    if started.elapsed() >= inner.options.connect_timeout {
                        return Err(e);
                    }
                    tracing::debug!(error = %e, "controller not answering yet");
                    tokio::time::sleep(REOPEN_INTERVAL).await;
                }
                Err(e) => return Err(e),
            }
        };
        *inner.link.lock().await = Some(link);
        Ok(Self { inner })
    }

    /// Which board and firmware answered the last `Hello`.
    pub fn identity(&self) -> Option<Identity> {
        *lock(&self.inner.identity)
    }

    /// Times the controller was found restarted since connecting. A frame captured while this
    /// changed was lit (or not) by a controller that lost its state: retake it.
    pub fn restarts(&self) -> u64 {
        self.inner.restarts.load(Ordering::Relaxed)
    }

    /// What the controller reported at the handshake.
    pub fn capabilities(&self) -> Capabilities {
        *self
            .inner
            .capabilities
            .get()
            .expect("set by connect before Self exists")
    }

    /// The device path in use (resolved from the selector).
    pub fn port_name(&self) -> String {
        self.inner.port_name()
    }

    /// Link health counters.
    pub fn stats(&self) -> LinkStats {
        LinkStats {
            requests: self.inner.requests.load(Ordering::Relaxed),
            retransmits: self.inner.retransmits.load(Ordering::Relaxed),
            reconnects: self.inner.reconnects.load(Ordering::Relaxed),
            restarts: self.inner.restarts.load(Ordering::Relaxed),
        }
    }

    /// Events from the controller and the link, from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<LinkEvent> {
        self.inner.dispatch.events.subscribe()
    }

    /// Sends one request and returns the controller's answer (which may be
    /// `Response::Error`); reconnects and retries as needed.
    pub async fn request(&self, request: Request) -> Result<Response, ControllerError> {
        self.inner.transact(request).await
    }

    /// The controller's state.
    pub async fn status(&self) -> Result<Status, ControllerError> {
        match self.request(Request::QueryStatus).await? {
            Response::Status(status) => Ok(status),
            other => Err(self.inner.unexpected(Request::QueryStatus, other)),
        }
    }

    /// Round-trip time of one `Ping`.
    pub async fn ping(&self) -> Result<Duration, ControllerError> {
        let started = Instant::now();
        match self.request(Request::Ping).await? {
            Response::Pong => Ok(started.elapsed()),
            other => Err(self.inner.unexpected(Request::Ping, other)),
        }
    }

    /// Homes the axis and waits until the motor has stopped on the index mark.
    pub async fn home(&self) -> Result<(), ControllerError> {
        let events = self.subscribe();
        self.acknowledged(Request::Home).await?;
        // The index mark is at most one revolution ahead.
        let homing_distance = self.capabilities().steps_per_rev as f64;
        self.wait_for_motion(0, homing_distance, events).await?;
        self.inner.homed.store(true, Ordering::SeqCst);
        Ok(())
    }

    /// Moves to an absolute position and waits until the motor has stopped there.
    pub async fn move_to_steps(&self, target: i32) -> Result<i32, ControllerError> {
        match self.move_once(target).await {
            // Homed before, unhomed now: the controller restarted under us. Its reference is
            // gone, and a move without one would offset every view: re-home first.
            Err(ControllerError::Refused {
                code: ErrorCode::NotHomed,
                ..
            }) if self.inner.homed.load(Ordering::SeqCst) => {
                tracing::warn!(port = %self.port_name(), "controller lost its home; re-homing");
                self.home().await?;
                self.move_once(target).await
            }
            other => other,
        }
    }

    async fn move_once(&self, target: i32) -> Result<i32, ControllerError> {
        let start = self.status().await?.position;
        let events = self.subscribe();
        self.acknowledged(Request::MoveTo {
            position_steps: target,
        })
        .await?;
        self.wait_for_motion(target, (target as f64 - start as f64).abs(), events)
            .await
    }

    /// Decelerates to a stop (does not wait for it).
    pub async fn stop_motion(&self) -> Result<(), ControllerError> {
        self.acknowledged(Request::Stop).await
    }

    /// Halts the motor at once and switches every LED off; the axis must be homed again and
    /// the fault cleared.
    pub async fn emergency_stop_now(&self) -> Result<(), ControllerError> {
        self.acknowledged(Request::EmergencyStop).await
    }

    /// Clears latched faults.
    pub async fn clear_faults(&self) -> Result<(), ControllerError> {
        self.acknowledged(Request::ClearFaults).await
    }

    /// Sets one LED's level.
    pub async fn set_led(&self, led: u16, level: u16) -> Result<(), ControllerError> {
        self.acknowledged(Request::SetLight { led, level }).await
    }

    /// Switches every LED off.
    pub async fn all_leds_off(&self) -> Result<(), ControllerError> {
        self.acknowledged(Request::AllLightsOff).await
    }

    /// Lights one LED alone for `duration_us` with the trigger line.
    pub async fn strobe_led(
        &self,
        led: u16,
        level: u16,
        duration_us: u32,
    ) -> Result<(), ControllerError> {
        self.acknowledged(Request::Strobe {
            led,
            level,
            duration_us,
        })
        .await
    }

    async fn acknowledged(&self, request: Request) -> Result<(), ControllerError> {
        match self.request(request).await? {
            Response::Ack => Ok(()),
            Response::Error(code) => Err(self.inner.refused(request, code)),
            other => Err(self.inner.unexpected(request, other)),
        }
    }

    async fn wait_for_motion(
        &self,
        target: i32,
        distance: f64,
        mut events: broadcast::Receiver<LinkEvent>,
    ) -> Result<i32, ControllerError> {
        let caps = self.capabilities();
        let expected = trapezoid_duration(
            distance,
            caps.max_speed_steps_per_s.max(1) as f64,
            caps.accel_steps_per_s2.max(1) as f64,
        );
        let allowed = expected.mul_f64(1.5) + self.inner.options.move_margin;
        let deadline = tokio::time::Instant::now() + allowed;
        loop {
            let poll = tokio::time::sleep(self.inner.options.status_poll_interval);
            tokio::select! {
                event = events.recv() => match event {
                    Ok(LinkEvent::Controller(Event::MotionDone { position })) => {
                        return self.arrived(target, position);
                    }
                    Ok(LinkEvent::Controller(Event::Fault { code })) if code != FaultCode::HostSilent => {
                        return Err(ControllerError::Fault { port: self.port_name(), code });
                    }
                    // Link changes and lagging are covered by the next status poll.
                    _ => {}
                },
                _ = poll => {
                    let status = self.status().await?;
                    if !status.moving {
                        if !status.faults.is_clear() {
                            return Err(ControllerError::MoveInterrupted {
                                port: self.port_name(),
                                target,
                                position: status.position,
                                reason: format!("fault flags {:#04x} latched", status.faults.0),
                            });
                        }
                        return self.arrived(target, status.position);
                    }
                }
            }
            if tokio::time::Instant::now() >= deadline {
                let position = self.status().await?.position;
                return Err(ControllerError::MoveTimeout {
                    port: self.port_name(),
                    target,
                    position,
                    waited: allowed,
                });
            }
        }
    }

    fn arrived(&self, target: i32, position: i32) -> Result<i32, ControllerError> {
        if position == target {
            return Ok(position);
        }
        Err(ControllerError::MoveInterrupted {
            port: self.port_name(),
            target,
            position,
            reason: "stopped before the target (stop request, or the controller restarted)".into(),
        })
    }
}

impl Inner {
    fn port_name(&self) -> String {
        lock(&self.last_path).display().to_string()
    }

    fn next_seq(&self) -> Seq {
        self.next_seq.fetch_add(1, Ordering::Relaxed)
    }

    fn refused(&self, request: Request, code: ErrorCode) -> ControllerError {
        ControllerError::Refused {
            port: self.port_name(),
            request: format!("{request:?}"),
            code,
        }
    }

    fn unexpected(&self, request: Request, response: Response) -> ControllerError {
        ControllerError::Unexpected {
            port: self.port_name(),
            request: format!("{request:?}"),
            response: format!("{response:?}"),
        }
    }

    fn open(&self) -> Result<Link, ControllerError> {
        let path = self.selector.resolve()?;
        *lock(&self.last_path) = path.clone();
        let path_text = path.display().to_string();
        let (writer, reader) =
            crate::port::open_split(&path_text, self.options.baud_rate, READ_POLL, WRITE_TIMEOUT)?;
        let alive = Arc::new(AtomicBool::new(true));
        let dispatch = Arc::clone(&self.dispatch);
        let thread_alive = Arc::clone(&alive);
        std::thread::Builder::new()
            .name(format!("rig-serial-{}", path.display()))
            .spawn(move || reader_loop(reader, dispatch, thread_alive))
            .map_err(|e| {
                ControllerError::Port(crate::port::PortError::Open {
                    port: path_text.clone(),
                    source: serialport::Error::from(e),
                })
            })?;
        Ok(Link {
            writer,
            alive,
            path,
        })
    }

    /// Opens the port and performs the handshake; on a reconnect also checks that the same
    /// kind of controller answered.
    async fn open_and_greet(&self) -> Result<Link, ControllerError> {
        let mut link = self.open()?;
        let hello = Request::Hello {
            protocol_version: PROTOCOL_VERSION,
            session: self.session,
        };
        let port = link.path.display().to_string();
        let caps = match self.exchange(&mut link, self.next_seq(), hello).await {
            Ok(Response::Capabilities(caps)) => caps,
            Ok(Response::ProtocolMismatch { protocol_version }) => {
                return Err(self.mismatch(&port, protocol_version.to_string()));
            }
            // Version 1 controllers refused without saying which version they speak.
            Ok(Response::Error(ErrorCode::VersionMismatch)) => {
                return Err(self.mismatch(&port, "1 (or another without mismatch answers)".into()));
            }
            Ok(Response::Error(code)) => return Err(self.refused(hello, code)),
            Ok(other) => return Err(self.unexpected(hello, other)),
            Err(ExchangeError::NoAnswer(attempts)) => {
                return Err(ControllerError::NoAnswer {
                    port,
                    request: "Hello".into(),
                    attempts,
                });
            }
            Err(ExchangeError::LinkDown) => {
                return Err(ControllerError::Disconnected {
                    port,
                    waited: Duration::ZERO,
                });
            }
        };
        if caps.protocol_version != PROTOCOL_VERSION {
            return Err(self.mismatch(&port, caps.protocol_version.to_string()));
        }
        self.check_identity(&port, &caps)?;
        let known = *self.capabilities.get_or_init(|| caps);
        if known.led_count != caps.led_count || known.steps_per_rev != caps.steps_per_rev {
            return Err(ControllerError::Changed {
                port,
                what: format!(
                    "{} LEDs and {} steps/rev before, {} and {} now",
                    known.led_count, known.steps_per_rev, caps.led_count, caps.steps_per_rev
                ),
            });
        }
        Ok(link)
    }

    fn mismatch(&self, port: &str, controller_version: String) -> ControllerError {
        ControllerError::ProtocolMismatch {
            port: port.to_string(),
            host_version: PROTOCOL_VERSION,
            controller_version,
        }
    }

    /// Compares the identity in a `Hello` answer with the last one: another board is refused,
    /// a restart of the same board is counted and announced.
    fn check_identity(&self, port: &str, caps: &Capabilities) -> Result<(), ControllerError> {
        let now = caps.identity;
        let before = lock(&self.identity).replace(now);
        let Some(before) = before else {
            return Ok(());
        };
        if before.board_serial != now.board_serial {
            *lock(&self.identity) = Some(before);
            return Err(ControllerError::Changed {
                port: port.to_string(),
                what: format!(
                    "board {} before, {} now (its LEDs and calibration are not this scan's)",
                    String::from_utf8_lossy(&before.serial_hex()),
                    String::from_utf8_lossy(&now.serial_hex())
                ),
            });
        }
        if !caps.session_resumed || before.boot_count != now.boot_count {
            self.note_restart(port, now.boot_count);
        }
        Ok(())
    }

    fn note_restart(&self, port: &str, boot_count: u32) {
        self.restarts.fetch_add(1, Ordering::Relaxed);
        self.dispatch.disturbed(format!(
            "the controller restarted (boot {boot_count}) and lost its lights and home"
        ));
        tracing::warn!(
            port,
            boot_count,
            "controller restarted: home and lights lost"
        );
        let _ = self
            .dispatch
            .events
            .send(LinkEvent::Restarted { boot_count });
    }

    /// Greets a controller that answered `NotGreeted` (it restarted with the port open).
    async fn greet_again(&self, link: &mut Link) -> Result<(), ControllerError> {
        let hello = Request::Hello {
            protocol_version: PROTOCOL_VERSION,
            session: self.session,
        };
        let port = link.path.display().to_string();
        match self.exchange(link, self.next_seq(), hello).await {
            Ok(Response::Capabilities(caps)) => {
                self.check_identity(&port, &caps)?;
                // A Hello answer that claims the session resumed cannot follow NotGreeted;
                // count the restart either way.
                if caps.session_resumed {
                    self.note_restart(&port, caps.identity.boot_count);
                }
                Ok(())
            }
            Ok(other) => Err(self.unexpected(hello, other)),
            Err(_) => Err(ControllerError::NoAnswer {
                port,
                request: "Hello".into(),
                attempts: self.options.attempts,
            }),
        }
    }

    async fn reconnect(&self) -> Result<Link, ControllerError> {
        let started = Instant::now();
        loop {
            match self.open_and_greet().await {
                Ok(link) => match self.reread_state(link).await {
                    Some(link) => return Ok(link),
                    None => tracing::debug!("controller answered Hello but not QueryStatus"),
                },
                // A different controller is not going to turn into the right one.
                Err(e @ ControllerError::Changed { .. }) => return Err(e),
                Err(e) => tracing::debug!(error = %e, "controller not back yet"),
            }
            if started.elapsed() >= self.options.reconnect_timeout {
                return Err(ControllerError::Disconnected {
                    port: self.selector.to_string(),
                    waited: started.elapsed(),
                });
            }
            tokio::time::sleep(REOPEN_INTERVAL).await;
        }
    }

    /// Re-reads the controller's state after a reconnect (it may have restarted and lost its
    /// home, or finished a move while the cable was out) and announces the reconnection.
    async fn reread_state(&self, mut link: Link) -> Option<Link> {
        let query = self
            .exchange(&mut link, self.next_seq(), Request::QueryStatus)
            .await;
        let Ok(Response::Status(status)) = query else {
            return None;
        };
        self.reconnects.fetch_add(1, Ordering::Relaxed);
        let _ = self.dispatch.events.send(LinkEvent::Reconnected { status });
        tracing::info!(
            port = %link.path.display(),
            position = status.position,
            homed = status.homed,
            faults = status.faults.0,
            "controller reconnected"
        );
        Some(link)
    }

    async fn transact(&self, request: Request) -> Result<Response, ControllerError> {
        let mut link = self.link.lock().await;
        let mut seq = self.next_seq();
        let mut greetings = 0;
        loop {
            let usable = link
                .as_ref()
                .is_some_and(|l| l.alive.load(Ordering::SeqCst));
            if !usable {
                *link = None;
                *link = Some(self.reconnect().await?);
            }
            let Some(open) = link.as_mut() else { continue };
            match self.exchange(open, seq, request).await {
                Ok(Response::Error(ErrorCode::NotGreeted)) if !request.is_query() => {
                    greetings += 1;
                    if greetings > 2 {
                        return Err(self.refused(request, ErrorCode::NotGreeted));
                    }
                    self.greet_again(open).await?;
                    // The restarted controller executed nothing: send the request again under
                    // a fresh number (this one is answered from its cache).
                    seq = self.next_seq();
                }
                Ok(response) => {
                    self.requests.fetch_add(1, Ordering::Relaxed);
                    return Ok(response);
                }
                // Same sequence number after the reconnect: executed at most once.
                Err(ExchangeError::LinkDown) => *link = None,
                Err(ExchangeError::NoAnswer(attempts)) => {
                    return Err(ControllerError::NoAnswer {
                        port: self.port_name(),
                        request: format!("{request:?}"),
                        attempts,
                    });
                }
            }
        }
    }

    async fn exchange(
        &self,
        link: &mut Link,
        seq: Seq,
        request: Request,
    ) -> Result<Response, ExchangeError> {
        let mut frame = [0u8; MAX_FRAME_LEN];
        let len = encode_frame(&HostMessage { seq, request }, &mut frame)
            .expect("every request fits a frame (checked by the protocol's tests)");
        let attempts = self.options.attempts.max(1);
        for attempt in 1..=attempts {
            if attempt > 1 {
                self.retransmits.fetch_add(1, Ordering::Relaxed);
            }
            let reply = self.dispatch.await_reply(seq);
            if link
                .writer
                .write_all(&frame[..len])
                .and_then(|()| link.writer.flush())
                .is_err()
            {
                link.alive.store(false, Ordering::SeqCst);
                return Err(ExchangeError::LinkDown);
            }
            match tokio::time::timeout(self.options.reply_timeout, reply).await {
                Ok(Ok(Incoming::Reply(response))) => return Ok(response),
                Ok(Ok(Incoming::Retransmit)) | Err(_) => continue,
                Ok(Ok(Incoming::Disconnected)) | Ok(Err(_)) => return Err(ExchangeError::LinkDown),
            }
        }
        Err(ExchangeError::NoAnswer(attempts))
    }
}

#[async_trait]
impl Turntable for SerialController {
    async fn home(&self) -> Result<(), HardwareError> {
        Ok(SerialController::home(self).await?)
    }

    async fn move_to(&self, angle_rad: f64) -> Result<f64, HardwareError> {
        let steps_per_rev = self.capabilities().steps_per_rev;
        let reached = self
            .move_to_steps(angle_to_steps(angle_rad, steps_per_rev))
            .await?;
        Ok(steps_to_angle(reached, steps_per_rev))
    }

    async fn angle(&self) -> Result<f64, HardwareError> {
        let position = self.status().await?.position;
        Ok(steps_to_angle(position, self.capabilities().steps_per_rev))
    }

    async fn stop(&self) -> Result<(), HardwareError> {
        Ok(self.stop_motion().await?)
    }

    async fn emergency_stop(&self) -> Result<(), HardwareError> {
        Ok(self.emergency_stop_now().await?)
    }

    fn steps_per_rev(&self) -> u32 {
        self.capabilities().steps_per_rev
    }
}

#[async_trait]
impl LightArray for SerialController {
    fn led_count(&self) -> u16 {
        self.capabilities().led_count
    }

    fn max_level(&self) -> u16 {
        self.capabilities().max_led_level
    }

    async fn set_light(&self, led: u16, level: u16) -> Result<(), HardwareError> {
        Ok(self.set_led(led, level).await?)
    }

    async fn all_off(&self) -> Result<(), HardwareError> {
        Ok(self.all_leds_off().await?)
    }

    fn supports_strobe(&self) -> bool {
        self.capabilities().has_trigger
    }

    async fn strobe(&self, led: u16, level: u16, duration_us: u32) -> Result<(), HardwareError> {
        Ok(self.strobe_led(led, level, duration_us).await?)
    }
    fn restarts(&self) -> u64 {
        SerialController::restarts(self)
    }

    fn disturbances(&self) -> Disturbances {
        lock(&self.inner.dispatch.disturbances).clone()
    }

    fn host_silence_limit(&self) -> Option<Duration> {
        match self.capabilities().safety_timeout_ms {
            0 => None,
            ms => Some(Duration::from_millis(ms.into())),
        }
    }

    fn identity(&self) -> Option<String> {
        SerialController::identity(self)
            .map(|identity| format!("board {}", String::from_utf8_lossy(&identity.serial_hex())))
    }

    async fn keep_alive(&self) -> Result<(), HardwareError> {
        self.ping().await?;
        Ok(())
    }
}
