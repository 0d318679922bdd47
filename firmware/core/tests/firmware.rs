//! The whole firmware loop on the host: frames from a host, a timer that ticks the step
//! generator, an emulated turntable with its index sensor, a TLC5947 chain model decoding the
//! SPI bits at each XLAT, and the trigger, enable, stall and fault lines.

use core::cell::RefCell;
use critical_section::Mutex;
use firmware_core::{
    BootRecord, EmulatedTurntable, Firmware, Lines, StepGenerator, Tlc5947Chain, Watchdog,
};
use firmware_protocol::{
    ControllerConfig, ControllerMessage, Event, FaultCode, FrameDecoder, HostMessage, Identity,
    MAX_FRAME_LEN, PROTOCOL_VERSION, Request, Response, decode_payload, encode_frame,
};
use std::cell::Cell;
use std::convert::Infallible;
use std::rc::Rc;

const TICK_HZ: u32 = 20_000;
const TICKS_PER_MS: u32 = TICK_HZ / 1000;
const CHIPS: usize = 4;
const LEDS: usize = CHIPS * 24;
const INDEX_AT: u32 = 1234;

/// A digital line both ends can see.
#[derive(Clone, Default)]
struct Line(Rc<Cell<bool>>);

impl embedded_hal::digital::ErrorType for Line {
    type Error = Infallible;
}
impl embedded_hal::digital::OutputPin for Line {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.0.set(false);
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        self.0.set(true);
        Ok(())
    }
}
impl embedded_hal::digital::InputPin for Line {
    fn is_high(&mut self) -> Result<bool, Infallible> {
        Ok(self.0.get())
    }
    fn is_low(&mut self) -> Result<bool, Infallible> {
        Ok(!self.0.get())
    }
}

/// What the LED outputs of the chain show.
#[derive(Default)]
struct ChainModel {
    shifted: Vec<u8>,
    latched: Vec<u16>,
    blank: bool,
}

impl ChainModel {
    fn lit(&self, led: usize) -> u16 {
        if self.blank {
            0
        } else {
            self.latched.get(led).copied().unwrap_or(0)
        }
    }
}

#[derive(Clone)]
struct Sin(Rc<RefCell<ChainModel>>);
impl embedded_hal::spi::ErrorType for Sin {
    type Error = Infallible;
}
impl embedded_hal::spi::SpiBus for Sin {
    fn read(&mut self, _: &mut [u8]) -> Result<(), Infallible> {
        Ok(())
    }
    fn write(&mut self, words: &[u8]) -> Result<(), Infallible> {
        self.0.borrow_mut().shifted.extend_from_slice(words);
        Ok(())
    }
    fn transfer(&mut self, _: &mut [u8], words: &[u8]) -> Result<(), Infallible> {
        self.write(words)
    }
    fn transfer_in_place(&mut self, _: &mut [u8]) -> Result<(), Infallible> {
        Ok(())
    }
    fn flush(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
}

/// XLAT: latches the last 288 bits per chip, decoded as the chip would.
#[derive(Clone)]
struct Xlat(Rc<RefCell<ChainModel>>);
impl embedded_hal::digital::ErrorType for Xlat {
    type Error = Infallible;
}
impl embedded_hal::digital::OutputPin for Xlat {
    fn set_low(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        let mut model = self.0.borrow_mut();
        let bits: Vec<bool> = model
            .shifted
            .iter()
            .flat_map(|byte| (0..8).rev().map(move |bit| byte >> bit & 1 == 1))
            .collect();
        let bits = &bits[bits.len() - LEDS * 12..];
        // The first 12 bits shifted in are the last channel of the chain.
        let mut latched = vec![0u16; LEDS];
        for (i, chunk) in bits.chunks(12).enumerate() {
            latched[LEDS - 1 - i] = chunk.iter().fold(0, |acc, &b| acc << 1 | b as u16);
        }
        model.latched = latched;
        model.shifted.clear();
        Ok(())
    }
}

#[derive(Clone)]
struct Blank(Rc<RefCell<ChainModel>>);
impl embedded_hal::digital::ErrorType for Blank {
    type Error = Infallible;
}
impl embedded_hal::digital::OutputPin for Blank {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.0.borrow_mut().blank = false;
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        self.0.borrow_mut().blank = true;
        Ok(())
    }
}

#[derive(Clone, Default)]
struct CountingWatchdog(Rc<Cell<u64>>);
impl Watchdog for CountingWatchdog {
    fn feed(&mut self) {
        self.0.set(self.0.get() + 1);
    }
}

type Fw = Firmware<'static, Sin, Xlat, Blank, Line, Line, Line, Line, CountingWatchdog, CHIPS>;

struct Rig {
    firmware: Fw,
    generator: &'static Mutex<RefCell<StepGenerator>>,
    table: EmulatedTurntable,
    chain: Rc<RefCell<ChainModel>>,
    trigger: Line,
    enable_n: Line,
    stall: Line,
    fault: Line,
    watchdog: CountingWatchdog,
    now_us: u64,
    seq: u16,
    inbox: Vec<ControllerMessage>,
    decoder: FrameDecoder,
    /// (time, trigger level, LED levels shown) at every trigger edge.
    trigger_edges: Vec<(u64, bool, u16)>,
}

fn config() -> ControllerConfig {
    ControllerConfig {
        led_count: LEDS as u16,
        steps_per_rev: 3200,
        max_speed_steps_per_s: 4000,
        accel_steps_per_s2: 16_000,
        safety_timeout_ms: 300,
        identity: Identity {
            firmware_version: [0, 2, 0],
            build_id: 0xDEAD_BEEF,
            board_serial: *b"TESTRIG1",
            boot_count: 1,
        },
        ..ControllerConfig::default()
    }
}

impl Rig {
    fn new() -> Self {
        let config = config();
        let generator: &'static _ = Box::leak(Box::new(Mutex::new(RefCell::new(
            StepGenerator::new(config.motion_limits(), TICK_HZ),
        ))));
        let chain = Rc::new(RefCell::new(ChainModel::default()));
        let leds = Tlc5947Chain::new(
            Sin(chain.clone()),
            Xlat(chain.clone()),
            Blank(chain.clone()),
        )
        .unwrap();
        let (trigger, enable_n, stall, fault) = Default::default();
        let watchdog = CountingWatchdog::default();
        let firmware = Firmware::new(
            config,
            generator,
            leds,
            Lines {
                trigger: Line::clone(&trigger),
                enable_n: Line::clone(&enable_n),
                stall: Line::clone(&stall),
                driver_fault: Line::clone(&fault),
            },
            watchdog.clone(),
        );
        Self {
            firmware,
            generator,
            table: EmulatedTurntable::new(3200, INDEX_AT, 16),
            chain,
            trigger,
            enable_n,
            stall,
            fault,
            watchdog,
            now_us: 0,
            seq: 0,
            inbox: Vec::new(),
            decoder: FrameDecoder::new(),
            trigger_edges: Vec::new(),
        }
    }

    /// One millisecond: the timer interrupt's ticks, then one main-loop iteration.
    fn step_ms(&mut self, received: &[u8]) {
        for _ in 0..TICKS_PER_MS {
            let index = self.table.index_active();
            let levels = critical_section::with(|cs| self.generator.borrow_ref_mut(cs).tick(index));
            self.table.apply(levels);
        }
        self.now_us += 1000;
        let trigger_before = self.trigger.0.get();
        self.firmware.service(self.now_us, received);
        let trigger = self.trigger.0.get();
        if trigger != trigger_before {
            let shown = (0..LEDS).map(|l| self.chain.borrow().lit(l)).max().unwrap();
            self.trigger_edges.push((self.now_us, trigger, shown));
        }
        let mut out = [0u8; 1024];
        let n = self.firmware.pop_output(&mut out);
        for &byte in &out[..n] {
            if let Some(Ok(payload)) = self.decoder.push(byte) {
                self.inbox.push(decode_payload(payload).unwrap());
            }
        }
    }

    fn run_ms(&mut self, ms: u32) {
        for _ in 0..ms {
            self.step_ms(&[]);
        }
    }

    fn request(&mut self, request: Request) -> Response {
        self.seq += 1;
        let seq = self.seq;
        let mut frame = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&HostMessage { seq, request }, &mut frame).unwrap();
        self.step_ms(&frame[..n]);
        let at = self
            .inbox
            .iter()
            .position(|m| matches!(m, ControllerMessage::Reply { seq: s, .. } if *s == seq))
            .unwrap_or_else(|| panic!("no reply to {request:?}"));
        match self.inbox.remove(at) {
            ControllerMessage::Reply { response, .. } => response,
            _ => unreachable!(),
        }
    }

    /// Runs until an event arrives (at most `ms`).
    fn event_within(&mut self, ms: u32) -> Option<Event> {
        for _ in 0..ms {
            if let Some(at) = self
                .inbox
                .iter()
                .position(|m| matches!(m, ControllerMessage::Event(_)))
                && let ControllerMessage::Event(event) = self.inbox.remove(at)
            {
                return Some(event);
            }
            self.step_ms(&[]);
        }
        None
    }

    fn hello(&mut self) {
        match self.request(Request::Hello {
            protocol_version: PROTOCOL_VERSION,
            session: 9,
        }) {
            Response::Capabilities(caps) => {
                assert_eq!(caps.identity.board_serial, *b"TESTRIG1");
                assert_eq!(caps.led_count as usize, LEDS);
            }
            other => panic!("{other:?}"),
        }
    }

    fn lit(&self, led: usize) -> u16 {
        self.chain.borrow().lit(led)
    }
}

#[test]
fn homing_uses_the_index_sensor_and_moves_land_on_step_pulses_counted_by_the_table() {
    let mut rig = Rig::new();
    rig.hello();
    assert!(
        !rig.enable_n.0.get(),
        "driver enabled (EN low) with no fault"
    );
    assert_eq!(
        rig.request(Request::MoveTo { position_steps: 10 }),
        Response::Error(firmware_protocol::ErrorCode::NotHomed)
    );
    assert_eq!(rig.request(Request::Home), Response::Ack);
    assert_eq!(
        rig.event_within(3000),
        Some(Event::MotionDone { position: 0 })
    );
    assert_eq!(
        rig.table.mechanical_steps(),
        INDEX_AT as i64,
        "zero is the index edge"
    );
    assert_eq!(
        rig.request(Request::MoveTo {
            position_steps: 800
        }),
        Response::Ack
    );
    assert_eq!(
        rig.event_within(1000),
        Some(Event::MotionDone { position: 800 })
    );
    assert_eq!(rig.table.mechanical_steps(), (INDEX_AT + 800) as i64);
    assert!(
        rig.watchdog.0.get() > 1000,
        "the loop feeds the watchdog every iteration"
    );
}

#[test]
fn lights_reach_the_chain_and_a_strobe_triggers_the_camera_only_while_its_led_is_lit() {
    let mut rig = Rig::new();
    rig.hello();
    assert_eq!(
        rig.request(Request::SetLight {
            led: 70,
            level: 3000
        }),
        Response::Ack
    );
    assert_eq!(rig.lit(70), 3000);
    assert_eq!(
        rig.request(Request::SetLight { led: 70, level: 0 }),
        Response::Ack
    );
    assert_eq!(rig.lit(70), 0);
    assert_eq!(
        rig.request(Request::Strobe {
            led: 95,
            level: 4095,
            duration_us: 20_000
        }),
        Response::Ack
    );
    assert!(rig.trigger.0.get());
    assert_eq!(rig.lit(95), 4095);
    rig.run_ms(30);
    assert!(!rig.trigger.0.get());
    assert_eq!(rig.lit(95), 0);
    let edges = &rig.trigger_edges;
    assert_eq!(edges.len(), 2, "{edges:?}");
    assert!(
        edges[0].1 && edges[0].2 == 4095,
        "the LED is latched before the trigger rises"
    );
    assert!(!edges[1].1 && edges[1].2 == 0);
    let width_us = edges[1].0 - edges[0].0;
    assert!(
        (20_000..=21_000).contains(&width_us),
        "trigger high for {width_us} µs"
    );
}

#[test]
fn a_stall_input_halts_the_table_disables_the_driver_and_darkens_every_led() {
    let mut rig = Rig::new();
    rig.hello();
    rig.request(Request::Home);
    rig.event_within(3000);
    rig.request(Request::SetLight {
        led: 3,
        level: 1000,
    });
    rig.request(Request::MoveTo {
        position_steps: 3000,
    });
    rig.run_ms(200);
    rig.stall.0.set(true);
    assert_eq!(
        rig.event_within(5),
        Some(Event::Fault {
            code: FaultCode::Stall
        })
    );
    let stopped_at = rig.table.mechanical_steps();
    rig.run_ms(200);
    assert_eq!(
        rig.table.mechanical_steps(),
        stopped_at,
        "no step after the stall"
    );
    assert!(rig.enable_n.0.get(), "driver disabled (EN high)");
    assert_eq!(rig.lit(3), 0);
    assert!(
        rig.chain.borrow().blank,
        "BLANK held while the fault latches"
    );
    rig.stall.0.set(false);
    assert_eq!(rig.request(Request::ClearFaults), Response::Ack);
    rig.run_ms(2);
    assert!(!rig.enable_n.0.get() && !rig.chain.borrow().blank);
    // An over-current on the driver fault line latches too.
    rig.fault.0.set(true);
    assert_eq!(
        rig.event_within(5),
        Some(Event::Fault {
            code: FaultCode::OverCurrent
        })
    );
}

#[test]
fn a_silent_host_gets_its_leds_switched_off_at_the_chain() {
    let mut rig = Rig::new();
    rig.hello();
    rig.request(Request::SetLight {
        led: 0,
        level: 4095,
    });
    rig.request(Request::SetLight {
        led: 50,
        level: 100,
    });
    rig.run_ms(250);
    assert_eq!(rig.lit(0), 4095);
    assert_eq!(
        rig.event_within(100),
        Some(Event::Fault {
            code: FaultCode::HostSilent
        })
    );
    assert!((0..LEDS).all(|led| rig.lit(led) == 0));
}

#[test]
fn the_boot_counter_counts_restarts_and_starts_at_one_after_power_up() {
    let mut record = BootRecord::garbage(0x5A5A_5A5A);
    assert_eq!(record.count_boot(), 1);
    assert_eq!(record.count_boot(), 2);
    assert_eq!(record.count_boot(), 3);
    let mut words = record.words();
    let mut kept = BootRecord::from_words(words);
    assert_eq!(kept.count_boot(), 4, "kept in registers across a reset");
    // A bit flipped by a power dip: not trusted.
    words[1] ^= 4;
    assert_eq!(BootRecord::from_words(words).count_boot(), 1);
}
