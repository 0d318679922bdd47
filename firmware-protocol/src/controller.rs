//! The controller side of the protocol as a state machine: bytes in, bytes out, `tick(now)`.
//!
//! A firmware main loop (real or simulated) drives it like this:
//!
//! ```
//! use firmware_protocol::{Controller, ControllerConfig, NoHook};
//! let mut controller = Controller::new(ControllerConfig::default());
//! let mut out = [0u8; 256];
//! # let received: &[u8] = &[];
//! # let now_us = 0;
//! // every loop iteration:
//! controller.receive(received, now_us, &mut NoHook); // bytes from the UART
//! controller.tick(now_us);                           // advance motor, strobes, safety timeout
//! let n = controller.pop_output(&mut out);           // bytes for the UART
//! # assert_eq!(n, 0);
//! ```
//!
//! It owns the LED levels and drives an [`Axis`] — the simulator's motion model
//! ([`ModelAxis`], the default) or real firmware's step generator —, answers every request exactly once per
//! sequence number (a repeat is answered from a small reply cache), reports `MotionDone` only
//! when the motor has stopped, and switches every LED off when the host falls silent.
//! Time is passed in (`now_us`, microseconds from any fixed origin), so tests need no clock.

use crate::axis::{Axis, AxisEvent, ModelAxis, MotionLimits};
use crate::frame::{
    FrameDecoder, FrameError, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, decode_payload, encode_frame,
};
use crate::message::{
    Capabilities, ControllerMessage, ErrorCode, Event, FaultCode, Faults, HostMessage, Identity,
    PROTOCOL_VERSION, Request, Response, Seq, Status,
};

/// Most LEDs one controller drives (the rig uses 72–96).
pub const MAX_LEDS: usize = 128;

/// Replies remembered for answering repeats. The host has one request in flight and retries
/// only that one, so a handful covers any retry, with room for a host that pipelines a little.
const REPLY_CACHE_LEN: usize = 8;

/// Transmit buffer. One request yields at most one reply plus a few events, so this holds the
/// output of many requests even if the loop drains it rarely.
const OUTPUT_CAPACITY: usize = 1024;

/// A frame still open after this long without a byte is ended as if its delimiter had come: a
/// frame is written in one burst (64 bytes take 5.6 ms even at 115 200 baud), so a gap this
/// long means the closing delimiter was lost. Ending early at worst costs the host one retry.
const IDLE_FRAME_END_US: u64 = 8_000;

/// Fixed properties of one controller (its hardware and firmware settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    /// LEDs wired, at most [`MAX_LEDS`].
    pub led_count: u16,
    /// Highest LED level (PWM resolution).
    pub max_led_level: u16,
    /// Motor steps per turntable revolution.
    pub steps_per_rev: u32,
    /// Cruise speed, steps per second.
    pub max_speed_steps_per_s: u32,
    /// Acceleration and deceleration, steps per second squared.
    pub accel_steps_per_s2: u32,
    /// Whether a camera trigger line is wired (enables `Strobe`).
    pub has_trigger: bool,
    /// Longest strobe accepted, microseconds.
    pub max_strobe_us: u32,
    /// LEDs go off after this long without a valid frame from the host, milliseconds.
    pub safety_timeout_ms: u32,
    /// Largest |target| a move may have, steps (cable wind-up limit of the turntable).
    pub position_limit_steps: i32,
    /// Where the index mark sits relative to the power-on position, steps, for the
    /// [`ModelAxis`]. Real firmware reads an index sensor instead and ignores this.
    pub index_offset_steps: i32,
    /// Which board and firmware this is (reported by `Hello`).
    pub identity: Identity,
}

impl Default for ControllerConfig {
    /// A typical rig: 96 LEDs with 12-bit PWM, a 1.8° motor at 16 microsteps behind a 10:1
    /// worm gear, one revolution in about 8 s.
    fn default() -> Self {
        Self {
            led_count: 96,
            max_led_level: 4095,
            steps_per_rev: 32_000,
            max_speed_steps_per_s: 4_000,
            accel_steps_per_s2: 8_000,
            has_trigger: true,
            max_strobe_us: 2_000_000,
            safety_timeout_ms: 30_000,
            position_limit_steps: 32_000 * 4,
            index_offset_steps: 0,
            identity: Identity {
                firmware_version: [0, 1, 0],
                build_id: 0,
                board_serial: [0; 8],
                boot_count: 1,
            },
        }
    }
}

impl ControllerConfig {
    /// The speeds an axis runs this configuration with.
    pub fn motion_limits(&self) -> MotionLimits {
        MotionLimits {
            steps_per_rev: self.steps_per_rev,
            max_speed_steps_per_s: self.max_speed_steps_per_s,
            accel_steps_per_s2: self.accel_steps_per_s2,
        }
    }

    /// What the controller reports in answer to the first `Hello` of a session
    /// (`session_resumed` false).
    pub fn capabilities(&self) -> Capabilities {
        Capabilities {
            protocol_version: PROTOCOL_VERSION,
            led_count: self.led_count,
            steps_per_rev: self.steps_per_rev,
            max_led_level: self.max_led_level,
            has_trigger: self.has_trigger,
            max_frame: MAX_FRAME_LEN as u16,
            max_speed_steps_per_s: self.max_speed_steps_per_s,
            accel_steps_per_s2: self.accel_steps_per_s2,
            safety_timeout_ms: self.safety_timeout_ms,
            identity: self.identity,
            session_resumed: false,
        }
    }
}

/// Observes every request the controller executes (repeats answered from the cache are not
/// executed and not reported). The simulator uses it for its execution log; real firmware
/// passes [`NoHook`].
pub trait ExecutionHook {
    /// `request` with sequence number `seq` was executed and answered with `response`.
    fn executed(&mut self, seq: Seq, request: &Request, response: &Response);
}

/// An [`ExecutionHook`] that ignores everything.
pub struct NoHook;

impl ExecutionHook for NoHook {
    fn executed(&mut self, _: Seq, _: &Request, _: &Response) {}
}

#[derive(Clone, Copy)]
struct CachedReply {
    seq: Seq,
    len: usize,
    bytes: [u8; MAX_FRAME_LEN],
}

/// Bytes waiting to be sent; whole frames only, so an overflow drops a frame, never half of one.
struct ByteQueue {
    buf: [u8; OUTPUT_CAPACITY],
    start: usize,
    len: usize,
}

impl ByteQueue {
    const fn new() -> Self {
        Self {
            buf: [0; OUTPUT_CAPACITY],
            start: 0,
            len: 0,
        }
    }

    fn push_frame(&mut self, frame: &[u8]) -> bool {
        if OUTPUT_CAPACITY - self.len < frame.len() {
            return false;
        }
        for &byte in frame {
            self.buf[(self.start + self.len) % OUTPUT_CAPACITY] = byte;
            self.len += 1;
        }
        true
    }

    fn pop(&mut self, out: &mut [u8]) -> usize {
        let n = out.len().min(self.len);
        for slot in out.iter_mut().take(n) {
            *slot = self.buf[self.start];
            self.start = (self.start + 1) % OUTPUT_CAPACITY;
        }
        self.len -= n;
        n
    }
}

/// The controller state machine. See the [module documentation](self).
pub struct Controller<A: Axis = ModelAxis> {
    config: ControllerConfig,
    decoder: FrameDecoder,
    output: ByteQueue,
    dropped_frames: u32,
    leds: [u16; MAX_LEDS],
    strobe_off_at_us: Option<u64>,
    axis: A,
    homed: bool,
    faults: Faults,
    now_us: u64,
    last_byte_us: u64,
    last_host_frame_us: u64,
    session: Option<u32>,
    replies: [Option<CachedReply>; REPLY_CACHE_LEN],
    next_reply_slot: usize,
}

impl Controller<ModelAxis> {
    /// A controller at power-on with the modelled axis: not homed, all LEDs off.
    /// `config.led_count` is clamped to [`MAX_LEDS`].
    pub fn new(config: ControllerConfig) -> Self {
        let axis = ModelAxis::new(config.motion_limits(), config.index_offset_steps);
        Self::with_axis(config, axis)
    }
}

impl<A: Axis> Controller<A> {
    /// A controller at power-on driving `axis`: not homed, all LEDs off. `config.led_count` is
    /// clamped to [`MAX_LEDS`].
    pub fn with_axis(mut config: ControllerConfig, axis: A) -> Self {
        config.led_count = config.led_count.min(MAX_LEDS as u16);
        Self {
            config,
            decoder: FrameDecoder::new(),
            output: ByteQueue::new(),
            dropped_frames: 0,
            leds: [0; MAX_LEDS],
            strobe_off_at_us: None,
            axis,
            homed: false,
            faults: Faults::default(),
            now_us: 0,
            last_byte_us: 0,
            last_host_frame_us: 0,
            session: None,
            replies: [None; REPLY_CACHE_LEN],
            next_reply_slot: 0,
        }
    }

    /// Feeds bytes received from the host at time `now_us`. Call it on every loop iteration,
    /// with an empty slice when nothing arrived, so an idle line can end a frame whose
    /// delimiter was lost.
    pub fn receive(&mut self, bytes: &[u8], now_us: u64, hook: &mut impl ExecutionHook) {
        self.tick(now_us);
        if self.decoder.in_frame()
            && self.now_us.saturating_sub(self.last_byte_us) >= IDLE_FRAME_END_US
        {
            self.take_frame(None, hook);
        }
        for &byte in bytes {
            self.take_frame(Some(byte), hook);
        }
        if !bytes.is_empty() {
            self.last_byte_us = self.now_us;
        }
    }

    /// Feeds one byte (or, with `None`, ends the open frame) and handles a completed frame.
    fn take_frame(&mut self, byte: Option<u8>, hook: &mut impl ExecutionHook) {
        let mut payload = [0u8; MAX_PAYLOAD_LEN];
        let completed = match byte {
            Some(byte) => self.decoder.push(byte),
            None => self.decoder.end_frame(),
        };
        let outcome = match completed {
            None => return,
            Some(Err(error)) => Err(error),
            // A payload longer than any message cannot be one: treat as unknown.
            Some(Ok(bytes)) if bytes.len() > MAX_PAYLOAD_LEN => Err(FrameError::Malformed),
            Some(Ok(bytes)) => {
                payload[..bytes.len()].copy_from_slice(bytes);
                Ok(bytes.len())
            }
        };
        match outcome {
            Ok(len) => self.handle_payload(&payload[..len], hook),
            Err(error) => self.send(&ControllerMessage::FrameError(error.code())),
        }
    }

    /// Advances time: motor motion, strobe ends, the LED safety timeout.
    pub fn tick(&mut self, now_us: u64) {
        self.now_us = self.now_us.max(now_us);
        self.poll_axis();
        if let Some(off_at) = self.strobe_off_at_us
            && self.now_us >= off_at
        {
            self.leds = [0; MAX_LEDS];
            self.strobe_off_at_us = None;
        }
        let silent_us = self.now_us.saturating_sub(self.last_host_frame_us);
        if self.lit_count() > 0 && silent_us >= self.config.safety_timeout_ms as u64 * 1000 {
            self.leds = [0; MAX_LEDS];
            self.strobe_off_at_us = None;
            self.send(&ControllerMessage::Event(Event::Fault {
                code: FaultCode::HostSilent,
            }));
        }
    }

    /// Moves pending output into `out`, returning how many bytes were written.
    pub fn pop_output(&mut self, out: &mut [u8]) -> usize {
        self.output.pop(out)
    }

    /// Whether output is waiting.
    pub fn has_output(&self) -> bool {
        self.output.len > 0
    }

    /// Reports a hardware fault (stall detection, end-stop switch, driver over-current). The
    /// motor halts, every LED goes off, the fault latches, and an [`Event::Fault`] is sent.
    pub fn inject_fault(&mut self, code: FaultCode) {
        if matches!(code, FaultCode::HostSilent | FaultCode::IndexNotFound) {
            return;
        }
        // Every latched fault darkens the rig: a scan must not go on lighting an object whose
        // table stalled, and over-current may be the LEDs' own.
        self.leds = [0; MAX_LEDS];
        self.strobe_off_at_us = None;
        self.axis.halt();
        // Lost steps: the position is no longer referenced to the index mark.
        self.homed = false;
        if let Some(flag) = code.flag() {
            self.faults.0 |= flag;
        }
        self.send(&ControllerMessage::Event(Event::Fault { code }));
    }

    /// The configuration this controller runs with.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Current motor position, steps.
    pub fn position_steps(&self) -> i32 {
        self.axis.position()
    }

    /// Whether the motor is turning.
    pub fn is_moving(&self) -> bool {
        self.axis.is_moving()
    }

    /// The axis this controller drives.
    pub fn axis(&self) -> &A {
        &self.axis
    }

    /// The axis, mutably (a firmware main loop's access to its step generator).
    pub fn axis_mut(&mut self) -> &mut A {
        &mut self.axis
    }

    /// Whether the LEDs must be dark now: a fault is latched (hardware drivers blank their
    /// outputs then, whatever the levels say).
    pub fn must_blank(&self) -> bool {
        !self.faults.is_clear()
    }

    /// Whether the position is referenced to the index mark.
    pub fn is_homed(&self) -> bool {
        self.homed
    }

    /// Latched faults.
    pub fn faults(&self) -> Faults {
        self.faults
    }

    /// Level of every LED, indexed by LED number.
    pub fn led_levels(&self) -> &[u16] {
        &self.leds[..self.config.led_count as usize]
    }

    /// Whether a strobe (and so the camera trigger line) is active.
    pub fn trigger_active(&self) -> bool {
        self.strobe_off_at_us.is_some()
    }

    /// Frames dropped because the transmit buffer was full (the loop did not drain it).
    pub fn dropped_frames(&self) -> u32 {
        self.dropped_frames
    }

    /// The status as `QueryStatus` reports it.
    pub fn status(&self) -> Status {
        Status {
            position: self.axis.position(),
            target: self.axis.target(),
            moving: self.axis.is_moving(),
            homed: self.homed,
            lit: self
                .led_levels()
                .iter()
                .position(|&l| l > 0)
                .map(|i| i as u16),
            lit_count: self.lit_count(),
            faults: self.faults,
        }
    }

    fn lit_count(&self) -> u16 {
        self.led_levels().iter().filter(|&&l| l > 0).count() as u16
    }

    fn handle_payload(&mut self, payload: &[u8], hook: &mut impl ExecutionHook) {
        let message: HostMessage = match decode_payload(payload) {
            Ok(message) => message,
            Err(_) => {
                // The CRC held, so the sender meant this; answer by sequence number if one can
                // be read, so the host fails that request instead of retrying it.
                match postcard::take_from_bytes::<Seq>(payload) {
                    Ok((seq, _)) => self.send(&ControllerMessage::Reply {
                        seq,
                        response: Response::Error(ErrorCode::UnknownMessage),
                    }),
                    Err(_) => self.send(&ControllerMessage::FrameError(ErrorCode::UnknownMessage)),
                }
                return;
            }
        };
        self.last_host_frame_us = self.now_us;
        let mut session_resumed = true;
        if let Request::Hello { session, .. } = message.request
            && self.session != Some(session)
        {
            // A new host process: its sequence numbers say nothing about the old replies.
            self.replies = [None; REPLY_CACHE_LEN];
            self.session = Some(session);
            session_resumed = false;
        }
        if let Some(cached) = self.replies.iter().flatten().find(|r| r.seq == message.seq) {
            let (bytes, len) = (cached.bytes, cached.len);
            if !self.output.push_frame(&bytes[..len]) {
                self.dropped_frames += 1;
            }
            return;
        }
        let response = if self.session.is_none() && !message.request.is_query() {
            // A command from a host that greeted an earlier run of this controller.
            Response::Error(ErrorCode::NotGreeted)
        } else {
            self.execute(&message.request)
        };
        let response = match response {
            Response::Capabilities(caps) => Response::Capabilities(Capabilities {
                session_resumed,
                ..caps
            }),
            other => other,
        };
        hook.executed(message.seq, &message.request, &response);
        let reply = ControllerMessage::Reply {
            seq: message.seq,
            response,
        };
        let mut bytes = [0u8; MAX_FRAME_LEN];
        if let Ok(len) = encode_frame(&reply, &mut bytes) {
            self.replies[self.next_reply_slot] = Some(CachedReply {
                seq: message.seq,
                len,
                bytes,
            });
            self.next_reply_slot = (self.next_reply_slot + 1) % REPLY_CACHE_LEN;
            if !self.output.push_frame(&bytes[..len]) {
                self.dropped_frames += 1;
            }
        }
        // A run that ended at once (a zero-length move) is announced after its reply.
        self.poll_axis();
    }

    fn execute(&mut self, request: &Request) -> Response {
        match *request {
            Request::Hello {
                protocol_version, ..
            } => {
                if protocol_version != PROTOCOL_VERSION {
                    return Response::ProtocolMismatch {
                        protocol_version: PROTOCOL_VERSION,
                    };
                }
                Response::Capabilities(self.config.capabilities())
            }
            Request::Home => self.start_homing(),
            Request::MoveTo { position_steps } => self.start_move(position_steps),
            Request::Stop => {
                // A homing run cut short has not found the index: the axis stays unhomed.
                self.axis.stop();
                Response::Ack
            }
            Request::EmergencyStop => {
                self.axis.halt();
                self.leds = [0; MAX_LEDS];
                self.strobe_off_at_us = None;
                self.homed = false;
                self.faults.0 |= Faults::EMERGENCY_STOP;
                self.send(&ControllerMessage::Event(Event::Fault {
                    code: FaultCode::EmergencyStop,
                }));
                Response::Ack
            }
            Request::QueryStatus => Response::Status(self.status()),
            Request::SetLight { led, level } => {
                if led >= self.config.led_count || level > self.config.max_led_level {
                    return Response::Error(ErrorCode::OutOfRange);
                }
                // Switching off is always allowed; switching on is not while a fault latches.
                if level > 0 && !self.faults.is_clear() {
                    return Response::Error(ErrorCode::Fault);
                }
                self.leds[led as usize] = level;
                Response::Ack
            }
            Request::AllLightsOff => {
                self.leds = [0; MAX_LEDS];
                self.strobe_off_at_us = None;
                Response::Ack
            }
            Request::Strobe {
                led,
                level,
                duration_us,
            } => {
                if !self.config.has_trigger {
                    return Response::Error(ErrorCode::Unsupported);
                }
                if led >= self.config.led_count
                    || level > self.config.max_led_level
                    || duration_us == 0
                    || duration_us > self.config.max_strobe_us
                {
                    return Response::Error(ErrorCode::OutOfRange);
                }
                if !self.faults.is_clear() {
                    return Response::Error(ErrorCode::Fault);
                }
                self.leds = [0; MAX_LEDS];
                self.leds[led as usize] = level;
                self.strobe_off_at_us = Some(self.now_us + duration_us as u64);
                Response::Ack
            }
            Request::Ping => Response::Pong,
            Request::ClearFaults => {
                self.faults = Faults::default();
                Response::Ack
            }
        }
    }

    fn start_homing(&mut self) -> Response {
        if !self.faults.is_clear() {
            return Response::Error(ErrorCode::Fault);
        }
        if self.axis.is_moving() {
            return Response::Error(ErrorCode::Busy);
        }
        // Homing redefines the position: until it ends on the index, the old one is void.
        self.homed = false;
        self.axis.home();
        Response::Ack
    }

    fn start_move(&mut self, target: i32) -> Response {
        if !self.faults.is_clear() {
            return Response::Error(ErrorCode::Fault);
        }
        if !self.homed {
            return Response::Error(ErrorCode::NotHomed);
        }
        if target.unsigned_abs() > self.config.position_limit_steps.unsigned_abs() {
            return Response::Error(ErrorCode::OutOfRange);
        }
        if self.axis.is_moving() {
            // The same target again is a harmless repeat; a different one must wait.
            return if self.axis.target() == target {
                Response::Ack
            } else {
                Response::Error(ErrorCode::Busy)
            };
        }
        self.axis.move_to(target);
        Response::Ack
    }

    /// Hands the axis the time and announces motion that ended.
    fn poll_axis(&mut self) {
        let event = match self.axis.poll(self.now_us) {
            None => return,
            Some(AxisEvent::Stopped) => Event::MotionDone {
                position: self.axis.position(),
            },
            Some(AxisEvent::Homed) => {
                self.homed = true;
                Event::MotionDone {
                    position: self.axis.position(),
                }
            }
            Some(AxisEvent::IndexNotFound) => Event::Fault {
                code: FaultCode::IndexNotFound,
            },
        };
        self.send(&ControllerMessage::Event(event));
    }

    fn send(&mut self, message: &ControllerMessage) {
        let mut bytes = [0u8; MAX_FRAME_LEN];
        match encode_frame(message, &mut bytes) {
            Ok(len) if self.output.push_frame(&bytes[..len]) => {}
            _ => self.dropped_frames += 1,
        }
    }
}
