//! A small GRBL 1.1 on a pseudo-terminal, for testing G-code turntable drivers.
//!
//! It runs on the master side of a `TTYPort::pair()` in a thread and exposes a stable symbolic
//! link to the slave side ([`FakeGrbl::path`]), like [`SimController`](crate::SimController).
//! What it models, as GRBL 1.1 does it:
//! - Line protocol: one `ok` or `error:n` per line (an empty line gets `ok` too, so a host that
//!   ends lines with `\r\n` gets two); `$$` settings, `$#` offsets, `$G` parser state, `$X`
//!   unlock, `$H` homing (answered when the cycle is over), `$n=value`.
//! - A planner queue: `G0`/`G1` are answered `ok` as soon as they are queued, while the motion
//!   runs in real time (trapezoidal profile from rest to rest, limited by `$110`/`$120` per
//!   axis, or by `F`). `G4 P<s>` is answered only once the queue has drained, after its dwell.
//! - Real-time bytes, picked out of the stream anywhere: `?` status report (no `ok`), `!` feed
//!   hold (decelerates, `Hold:1` then `Hold:0`), `~` resume, 0x18 soft reset: flushes the
//!   planner and pending lines, drops the `G92` offset, prints the banner, and enters
//!   `ALARM:3` if an axis was moving (`ALARM:6` while homing).
//! - Work coordinates: G54 offset (configured), `G92`, `G90`/`G91`; reports show `MPos` or
//!   `WPos` per `$10`, with `WCO:` after a change and every tenth report.
//! - Alarms: [`FakeGrbl::inject_alarm`] halts at once (no deceleration), drops the queue and any
//!   waiting dwell unanswered, reports `ALARM:n`; G-code is then refused with `error:9` until
//!   `$X` or `$H`. Codes 1 and 2 (hard and soft limit) are critical: `[MSG:Reset to continue]`
//!   and every line is ignored until a soft reset.
//!
//! - Cable pulls and resets: [`FakeGrbl::pull_cable`] removes the pty for a while (the host's
//!   reads fail, the link reappears behind the same path); with `power_lost` the board also
//!   restarts as at power-up. [`FakeGrbl::power_cycle`] restarts it with the port open (a
//!   brown-out, a watchdog): the step counters start again at 0 wherever the table physically
//!   stands ([`FakeGrblStatus::table_position`] keeps the physical angle), `G92` is gone, a
//!   homing machine is locked, and the banner is printed.
//! - Personalities ([`Personality`]): GRBL 1.1h, or FluidNC speaking GRBL's protocol: its banner
//!   `Grbl 3.9 [FluidNC v3.9.1 (noradio) '$' for help]`, `$I` naming FluidNC, `$$` listing only
//!   the numbered settings FluidNC proxies from its YAML config (no `$24`–`$27`: homing rates
//!   live in the config), and the homing lock at power-up raised as `ALARM:14` (Unhomed).
//!
//! Simplifications: homing is a seek to machine zero at `$25`, without the locate and pull-off
//! phases; blocks do not blend (each starts and ends at rest); status reports are answered even
//! in the critical alarm state; units are millimetres (degrees) only (`G20` is `error:20`).

use crate::controller::SimError;
use crate::pty::{Plug, PtyLink};
use std::collections::{BTreeMap, VecDeque};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One iteration of the firmware loop waits at most this long for input.
const LOOP_PERIOD: Duration = Duration::from_millis(1);
/// What a reset prints.
pub const BANNER: &str = "Grbl 1.1h ['$' for help]";
/// What FluidNC's reset prints (its default `Start/Message`).
pub const FLUIDNC_BANNER: &str = "Grbl 3.9 [FluidNC v3.9.1 (noradio) '$' for help]";
/// FluidNC's alarm code for "axes with homing configured are not homed yet".
pub const FLUIDNC_UNHOMED_ALARM: u8 = 14;

/// Which firmware the fake answers as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Personality {
    /// GRBL 1.1h on an AVR.
    #[default]
    Grbl,
    /// FluidNC 3.9 on an ESP32, speaking GRBL's protocol.
    FluidNc,
}

impl Personality {
    fn banner(self) -> &'static str {
        match self {
            Personality::Grbl => BANNER,
            Personality::FluidNc => FLUIDNC_BANNER,
        }
    }
}
const AXES: usize = 3;
/// GRBL's line buffer; longer lines get `error:11`.
const MAX_LINE: usize = 80;

/// How the fake GRBL is set up. The turntable is its X axis, configured in degrees.
#[derive(Debug, Clone)]
pub struct FakeGrblConfig {
    /// `$100`: steps per degree.
    pub steps_per_degree: f64,
    /// `$110`: maximum rate, degrees per minute.
    pub max_rate: f64,
    /// `$120`: acceleration, degrees per second².
    pub acceleration: f64,
    /// `$22`: homing cycle enabled; GRBL then starts locked in the alarm state until `$H`/`$X`.
    pub homing_enabled: bool,
    /// `$25`: homing seek rate, degrees per minute.
    pub homing_seek_rate: f64,
    /// `$10=0`: status reports show `WPos` instead of `MPos`.
    pub report_work_position: bool,
    /// The G54 work offset of X, degrees.
    pub work_offset: f64,
    /// Machine position of X at power-up, degrees.
    pub start_position: f64,
    /// Where to put the port link; a fresh temporary folder when `None`.
    pub link_dir: Option<PathBuf>,
    /// Which firmware it answers as.
    pub personality: Personality,
}

impl Default for FakeGrblConfig {
    fn default() -> Self {
        Self {
            steps_per_degree: 100.0,
            max_rate: 18_000.0,
            acceleration: 600.0,
            homing_enabled: false,
            homing_seek_rate: 18_000.0,
            report_work_position: false,
            work_offset: 0.0,
            start_position: 0.0,
            link_dir: None,
            personality: Personality::Grbl,
        }
    }
}

/// What the fake's state is, for tests (never a side channel for the driver).
#[derive(Debug, Clone, PartialEq)]
pub struct FakeGrblStatus {
    /// The state as a status report shows it: `Idle`, `Run`, `Hold:0`, `Alarm`, …
    pub state: String,
    /// X machine position, degrees (whole steps).
    pub machine_position: f64,
    /// X work position, degrees.
    pub work_position: f64,
    /// Blocks in the planner (the one executing included).
    pub queued: usize,
    /// Whether an axis is moving.
    pub moving: bool,
    /// Where the table physically stands, degrees from the homing switch (machine zero at
    /// start): the machine position until a power cycle restarts the step counters at 0.
    pub table_position: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Run,
    Hold,
    Home,
    Alarm,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Block,
    Decelerate,
    Homing,
}

/// A velocity profile along a straight line: from `v0` up to `peak`, cruise, down to rest.
#[derive(Debug, Clone, Copy)]
struct Profile {
    length: f64,
    v0: f64,
    peak: f64,
    accel: f64,
    t_up: f64,
    t_cruise: f64,
    t_down: f64,
}

impl Profile {
    fn new(length: f64, v0: f64, vmax: f64, accel: f64) -> Self {
        let accel = accel.max(1e-9);
        let peak = vmax
            .min(((2.0 * accel * length + v0 * v0) / 2.0).sqrt())
            .max(v0);
        let d_up = (peak * peak - v0 * v0) / (2.0 * accel);
        let d_down = peak * peak / (2.0 * accel);
        let t_cruise = if peak > 0.0 {
            ((length - d_up - d_down) / peak).max(0.0)
        } else {
            0.0
        };
        Self {
            length,
            v0,
            peak,
            accel,
            t_up: (peak - v0) / accel,
            t_cruise,
            t_down: peak / accel,
        }
    }

    fn duration(&self) -> f64 {
        self.t_up + self.t_cruise + self.t_down
    }

    /// Distance travelled and speed, `t` seconds in.
    fn at(&self, t: f64) -> (f64, f64) {
        let (a, v0, peak) = (self.accel, self.v0, self.peak);
        if t < self.t_up {
            return (v0 * t + a * t * t / 2.0, v0 + a * t);
        }
        let d_up = (peak * peak - v0 * v0) / (2.0 * a);
        let t = t - self.t_up;
        if t < self.t_cruise {
            return (d_up + peak * t, peak);
        }
        let t = t - self.t_cruise;
        if t < self.t_down {
            let d = d_up + peak * self.t_cruise + peak * t - a * t * t / 2.0;
            return (d.min(self.length), peak - a * t);
        }
        (self.length, 0.0)
    }
}

struct Segment {
    kind: Kind,
    start: [f64; AXES],
    end: [f64; AXES],
    profile: Profile,
    started: Instant,
}

impl Segment {
    fn elapsed(&self, now: Instant) -> f64 {
        now.saturating_duration_since(self.started).as_secs_f64()
    }

    fn position(&self, distance: f64) -> [f64; AXES] {
        let f = if self.profile.length > 0.0 {
            distance / self.profile.length
        } else {
            1.0
        };
        std::array::from_fn(|i| self.start[i] + (self.end[i] - self.start[i]) * f)
    }
}

struct Block {
    target: [f64; AXES],
    /// Degrees per minute for `G1`; `None` for `G0` (the axes' maximum rates).
    feed: Option<f64>,
}

enum Wait {
    /// `G4`: for the planner to drain, then for `seconds` (from `since`).
    Dwell {
        seconds: f64,
        since: Option<Instant>,
    },
    /// `$H`: for the homing cycle.
    Homing,
}

struct Machine {
    personality: Personality,
    settings: BTreeMap<u16, f64>,
    /// Physical angle minus machine position of X: what power cycles made the counters forget.
    lost_offset: f64,
    pos: [f64; AXES],
    /// The parser's position: the end of the last queued block.
    planned: [f64; AXES],
    g54: [f64; AXES],
    g92: [f64; AXES],
    state: State,
    /// After a hard or soft limit: nothing but a reset (and `?`) is served.
    critical: bool,
    queue: VecDeque<Block>,
    segment: Option<Segment>,
    waiting: Option<Wait>,
    input: Vec<u8>,
    overflow: bool,
    /// Complete lines not yet executed (`None`: too long).
    lines: VecDeque<Option<String>>,
    motion_mode: u8,
    relative: bool,
    feed: Option<f64>,
    output: String,
    reports: u32,
    wco_changed: bool,
    inject_error: Option<u8>,
    received: Vec<String>,
}

fn default_settings() -> BTreeMap<u16, f64> {
    [
        (0, 10.0),
        (1, 25.0),
        (2, 0.0),
        (3, 0.0),
        (4, 0.0),
        (5, 0.0),
        (6, 0.0),
        (10, 1.0),
        (11, 0.010),
        (12, 0.002),
        (13, 0.0),
        (20, 0.0),
        (21, 0.0),
        (22, 0.0),
        (23, 0.0),
        (24, 25.0),
        (25, 500.0),
        (26, 250.0),
        (27, 1.0),
        (30, 1000.0),
        (31, 0.0),
        (32, 0.0),
        (100, 250.0),
        (101, 250.0),
        (102, 250.0),
        (110, 500.0),
        (111, 500.0),
        (112, 500.0),
        (120, 10.0),
        (121, 10.0),
        (122, 10.0),
        (130, 200.0),
        (131, 200.0),
        (132, 200.0),
    ]
    .into_iter()
    .collect()
}

fn is_decimal_setting(n: u16) -> bool {
    matches!(n, 11 | 12 | 24 | 25 | 27 | 100..=132)
}

fn axes_text(values: [f64; AXES]) -> String {
    // `+ 0.0` turns -0.0 into 0.0.
    let v: Vec<String> = values.iter().map(|x| format!("{:.3}", x + 0.0)).collect();
    v.join(",")
}

/// GRBL's line cleaning: no whitespace, upper case, no `(…)` or `;` comments.
fn clean(line: &str) -> String {
    let mut out = String::new();
    let mut in_comment = false;
    for c in line.chars() {
        match c {
            '(' => in_comment = true,
            ')' => in_comment = false,
            ';' if !in_comment => break,
            _ if in_comment || c.is_whitespace() => {}
            _ => out.push(c.to_ascii_uppercase()),
        }
    }
    out
}

fn parse_words(block: &str) -> Result<Vec<(char, f64)>, u8> {
    let bytes = block.as_bytes();
    let mut words = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let letter = bytes[i] as char;
        if !letter.is_ascii_uppercase() {
            return Err(1);
        }
        i += 1;
        let start = i;
        while i < bytes.len() && matches!(bytes[i], b'0'..=b'9' | b'.' | b'-' | b'+') {
            i += 1;
        }
        let value = block[start..i].parse().map_err(|_| 2)?;
        words.push((letter, value));
    }
    Ok(words)
}

impl Machine {
    fn new(config: &FakeGrblConfig) -> Self {
        let mut settings = default_settings();
        settings.insert(100, config.steps_per_degree);
        settings.insert(110, config.max_rate);
        settings.insert(120, config.acceleration);
        settings.insert(22, if config.homing_enabled { 1.0 } else { 0.0 });
        settings.insert(25, config.homing_seek_rate);
        settings.insert(
            10,
            if config.report_work_position {
                0.0
            } else {
                1.0
            },
        );
        let pos = [config.start_position, 0.0, 0.0];
        let mut machine = Self {
            personality: config.personality,
            settings,
            lost_offset: 0.0,
            pos,
            planned: pos,
            g54: [config.work_offset, 0.0, 0.0],
            g92: [0.0; AXES],
            // With homing enabled GRBL powers up locked until homed or unlocked.
            state: if config.homing_enabled {
                State::Alarm
            } else {
                State::Idle
            },
            critical: false,
            queue: VecDeque::new(),
            segment: None,
            waiting: None,
            input: Vec::new(),
            overflow: false,
            lines: VecDeque::new(),
            motion_mode: 0,
            relative: false,
            feed: None,
            output: String::new(),
            reports: 0,
            wco_changed: true,
            inject_error: None,
            received: Vec::new(),
        };
        if machine.state == State::Alarm && machine.personality == Personality::FluidNc {
            machine.say(&format!("ALARM:{FLUIDNC_UNHOMED_ALARM}"));
        }
        machine
    }

    /// A restart as at power-up: motion stops, the step counters start at 0 where the table
    /// stands, offsets and modal state are lost, a homing machine is locked.
    fn power_cycle(&mut self, now: Instant) {
        self.advance(now);
        self.lost_offset += self.quantise(self.pos)[0];
        self.pos = [0.0; AXES];
        self.planned = self.pos;
        self.segment = None;
        self.queue.clear();
        self.waiting = None;
        self.lines.clear();
        self.input.clear();
        self.overflow = false;
        self.critical = false;
        self.g92 = [0.0; AXES];
        self.motion_mode = 0;
        self.relative = false;
        self.feed = None;
        self.wco_changed = true;
        self.reports = 0;
        self.output.clear();
        let homing = self.setting(22) != 0.0;
        self.state = if homing { State::Alarm } else { State::Idle };
        if self.personality == Personality::FluidNc {
            self.say("[MSG:INFO: FluidNC v3.9.1 https://github.com/bdring/FluidNC]");
        }
        self.say("");
        self.say(self.personality.banner());
        if homing {
            match self.personality {
                Personality::Grbl => self.say("[MSG:'$H'|'$X' to unlock]"),
                Personality::FluidNc => self.say(&format!("ALARM:{FLUIDNC_UNHOMED_ALARM}")),
            }
        }
    }

    fn say(&mut self, line: &str) {
        self.output.push_str(line);
        self.output.push_str("\r\n");
    }

    fn setting(&self, n: u16) -> f64 {
        self.settings.get(&n).copied().unwrap_or(0.0)
    }

    fn wco(&self) -> [f64; AXES] {
        std::array::from_fn(|i| self.g54[i] + self.g92[i])
    }

    /// A position as the step counters hold it.
    fn quantise(&self, p: [f64; AXES]) -> [f64; AXES] {
        std::array::from_fn(|i| {
            let steps = self.setting(100 + i as u16).max(1e-9);
            (p[i] * steps).round() / steps
        })
    }

    fn state_text(&self) -> String {
        match self.state {
            State::Idle => "Idle",
            State::Run => "Run",
            State::Hold if self.segment.is_some() => "Hold:1",
            State::Hold => "Hold:0",
            State::Home => "Home",
            State::Alarm => "Alarm",
        }
        .to_string()
    }

    /// Rate (per second) and acceleration limits along `unit`, GRBL-style per axis.
    fn limits(&self, unit: [f64; AXES], feed: Option<f64>) -> (f64, f64) {
        let (mut rate, mut accel) = (f64::INFINITY, f64::INFINITY);
        for (i, &u) in unit.iter().enumerate() {
            if u.abs() > 1e-12 {
                rate = rate.min(self.setting(110 + i as u16) / 60.0 / u.abs());
                accel = accel.min(self.setting(120 + i as u16) / u.abs());
            }
        }
        if let Some(feed) = feed {
            rate = rate.min(feed / 60.0);
        }
        (rate, accel)
    }

    fn segment_to(
        &self,
        kind: Kind,
        target: [f64; AXES],
        feed: Option<f64>,
        now: Instant,
    ) -> Segment {
        let delta: [f64; AXES] = std::array::from_fn(|i| target[i] - self.pos[i]);
        let length = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        let unit = delta.map(|d| if length > 0.0 { d / length } else { 0.0 });
        let (rate, accel) = self.limits(unit, feed);
        let (rate, accel) = if length > 0.0 {
            (rate, accel)
        } else {
            (0.0, 1.0)
        };
        Segment {
            kind,
            start: self.pos,
            end: target,
            profile: Profile::new(length, 0.0, rate, accel),
            started: now,
        }
    }

    /// Moves time forward: positions, finished segments, the next block, a finished dwell.
    fn advance(&mut self, now: Instant) {
        if let Some(segment) = &self.segment {
            let t = segment.elapsed(now);
            if t < segment.profile.duration() {
                self.pos = segment.position(segment.profile.at(t).0);
            } else {
                self.pos = segment.end;
                let kind = segment.kind;
                self.segment = None;
                match kind {
                    Kind::Block => {
                        self.queue.pop_front();
                    }
                    // Hold:0; the rest of the block stays in the planner for `~`.
                    Kind::Decelerate => {}
                    Kind::Homing => {
                        // The switch is found: the counters are right again.
                        self.pos[0] += self.lost_offset;
                        self.lost_offset = 0.0;
                        self.planned = self.pos;
                        self.state = State::Idle;
                        self.waiting = None;
                        self.say("ok");
                    }
                }
            }
        }
        if self.segment.is_none() && matches!(self.state, State::Idle | State::Run) {
            match self.queue.front() {
                Some(block) => {
                    let segment = self.segment_to(Kind::Block, block.target, block.feed, now);
                    self.segment = Some(segment);
                    self.state = State::Run;
                }
                None => {
                    if self.state == State::Run {
                        self.state = State::Idle;
                    }
                }
            }
        }
        if let Some(Wait::Dwell { seconds, since }) = &mut self.waiting
            && self.state == State::Idle
            && self.queue.is_empty()
        {
            let since = *since.get_or_insert(now);
            if now.saturating_duration_since(since).as_secs_f64() >= *seconds {
                self.waiting = None;
                self.say("ok");
            }
        }
    }

    fn speed(&self, now: Instant) -> f64 {
        self.segment
            .as_ref()
            .map_or(0.0, |s| s.profile.at(s.elapsed(now)).1)
    }

    fn status_report(&mut self, now: Instant) -> String {
        let machine = self.quantise(self.pos);
        let wco = self.wco();
        let (key, shown) = if self.setting(10) as u32 & 1 == 0 {
            ("WPos", std::array::from_fn(|i| machine[i] - wco[i]))
        } else {
            ("MPos", machine)
        };
        let mut report = format!(
            "<{}|{key}:{}|FS:{:.0},0",
            self.state_text(),
            axes_text(shown),
            self.speed(now) * 60.0
        );
        if self.wco_changed || self.reports.is_multiple_of(10) {
            report.push_str(&format!("|WCO:{}", axes_text(wco)));
            self.wco_changed = false;
        } else if self.reports % 10 == 5 {
            report.push_str("|Ov:100,100,100");
        }
        self.reports = self.reports.wrapping_add(1);
        report.push('>');
        report
    }

    fn receive(&mut self, bytes: &[u8], now: Instant) {
        for &byte in bytes {
            match byte {
                b'?' => {
                    self.advance(now);
                    let report = self.status_report(now);
                    self.say(&report);
                }
                b'!' => self.feed_hold(now),
                b'~' => {
                    if self.state == State::Hold && self.segment.is_none() {
                        self.state = State::Run;
                    }
                }
                0x18 => self.soft_reset(now),
                b'\n' | b'\r' => {
                    let line = String::from_utf8_lossy(&self.input).into_owned();
                    self.lines.push_back((!self.overflow).then_some(line));
                    self.input.clear();
                    self.overflow = false;
                }
                // Extended real-time commands (overrides, jog cancel): not modelled.
                0x80.. => {}
                _ if self.input.len() < MAX_LINE => self.input.push(byte),
                _ => self.overflow = true,
            }
        }
    }

    fn feed_hold(&mut self, now: Instant) {
        self.advance(now);
        if self.state != State::Run {
            return;
        }
        let Some(segment) = &self.segment else {
            return;
        };
        let (travelled, speed) = segment.profile.at(segment.elapsed(now));
        let accel = segment.profile.accel;
        let remaining = segment.profile.length - travelled;
        let length = (speed * speed / (2.0 * accel)).min(remaining);
        let unit: [f64; AXES] = std::array::from_fn(|i| {
            (segment.end[i] - segment.start[i]) / segment.profile.length.max(1e-12)
        });
        let start = self.pos;
        self.segment = Some(Segment {
            kind: Kind::Decelerate,
            start,
            end: std::array::from_fn(|i| start[i] + unit[i] * length),
            profile: Profile::new(length, speed, speed, accel),
            started: now,
        });
        self.state = State::Hold;
    }

    fn soft_reset(&mut self, now: Instant) {
        self.advance(now);
        let alarm = if self.state == State::Home {
            Some(6)
        } else if self.segment.is_some() {
            Some(3)
        } else {
            None
        };
        self.pos = self.quantise(self.pos);
        self.planned = self.pos;
        self.segment = None;
        self.queue.clear();
        self.waiting = None;
        self.lines.clear();
        self.input.clear();
        self.overflow = false;
        self.critical = false;
        self.g92 = [0.0; AXES];
        self.motion_mode = 0;
        self.relative = false;
        self.feed = None;
        self.wco_changed = true;
        self.reports = 0;
        if let Some(code) = alarm {
            self.say(&format!("ALARM:{code}"));
            self.state = State::Alarm;
        } else if self.state != State::Alarm {
            self.state = State::Idle;
        }
        self.say("");
        self.say(self.personality.banner());
        if self.state == State::Alarm {
            self.say("[MSG:'$H'|'$X' to unlock]");
        }
    }

    fn inject_alarm(&mut self, code: u8, now: Instant) {
        self.advance(now);
        self.pos = self.quantise(self.pos);
        self.planned = self.pos;
        self.segment = None;
        self.queue.clear();
        self.waiting = None;
        self.state = State::Alarm;
        self.say(&format!("ALARM:{code}"));
        if matches!(code, 1 | 2) {
            self.critical = true;
            self.lines.clear();
            self.say("[MSG:Reset to continue]");
        }
    }

    fn run_lines(&mut self, now: Instant) {
        while self.waiting.is_none() && !self.critical {
            let Some(line) = self.lines.pop_front() else {
                break;
            };
            self.execute(line, now);
        }
        if self.critical {
            self.lines.clear();
        }
    }

    fn execute(&mut self, line: Option<String>, now: Instant) {
        let Some(line) = line else {
            self.say("error:11");
            return;
        };
        self.received.push(line.clone());
        let block = clean(&line);
        let result = if block.is_empty() {
            Ok(true)
        } else if let Some(command) = block.strip_prefix('$') {
            self.system(command, now)
        } else if self.state == State::Alarm {
            Err(9)
        } else if let Some(code) = self.inject_error.take() {
            Err(code)
        } else {
            self.gcode(&block)
        };
        match result {
            Ok(true) => self.say("ok"),
            // Answered later (dwell, homing).
            Ok(false) => {}
            Err(code) => self.say(&format!("error:{code}")),
        }
    }

    /// A `$` command (without the `$`); `Ok(false)` when the `ok` comes later.
    fn system(&mut self, command: &str, now: Instant) -> Result<bool, u8> {
        let idle_or_alarm = matches!(self.state, State::Idle | State::Alarm);
        match command {
            "" => {
                self.say("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            }
            "$" => {
                if !idle_or_alarm {
                    return Err(8);
                }
                let fluidnc = self.personality == Personality::FluidNc;
                let lines: Vec<String> = self
                    .settings
                    .iter()
                    // FluidNC proxies only these from its YAML config.
                    .filter(|(n, _)| {
                        !fluidnc || matches!(n, 10 | 13 | 20..=23 | 30 | 32 | 100..=132)
                    })
                    .map(|(&n, &v)| match is_decimal_setting(n) {
                        true => format!("${n}={v:.3}"),
                        false => format!("${n}={}", v as i64),
                    })
                    .collect();
                for line in lines {
                    self.say(&line);
                }
            }
            "#" => {
                let g54 = axes_text(self.g54);
                self.say(&format!("[G54:{g54}]"));
                for n in 55..=59 {
                    self.say(&format!("[G{n}:{}]", axes_text([0.0; AXES])));
                }
                self.say(&format!("[G28:{}]", axes_text([0.0; AXES])));
                self.say(&format!("[G30:{}]", axes_text([0.0; AXES])));
                let g92 = axes_text(self.g92);
                self.say(&format!("[G92:{g92}]"));
                self.say("[TLO:0.000]");
                self.say("[PRB:0.000,0.000,0.000:0]");
            }
            "I" => match self.personality {
                Personality::Grbl => {
                    self.say("[VER:1.1h.20190830:]");
                    self.say("[OPT:V,15,128]");
                }
                Personality::FluidNc => {
                    self.say("[VER:3.9 FluidNC v3.9.1 (esp32-noradio) :]");
                    self.say("[OPT:PHSEW]");
                    self.say("[MSG: Machine: rig turntable]");
                }
            },
            "G" => {
                let distance = if self.relative { 91 } else { 90 };
                let feed = self.feed.unwrap_or(0.0);
                let line = format!(
                    "[GC:G{} G54 G17 G21 G{distance} G94 M5 M9 T0 F{feed} S0]",
                    self.motion_mode
                );
                self.say(&line);
            }
            "X" => {
                if !idle_or_alarm {
                    return Err(8);
                }
                if self.state == State::Alarm {
                    self.state = State::Idle;
                    self.say("[MSG:Caution: Unlocked]");
                }
            }
            "H" => {
                if self.setting(22) == 0.0 {
                    return Err(5);
                }
                if !idle_or_alarm {
                    return Err(8);
                }
                let seek = self.setting(25);
                // The switch sits at physical zero, wherever the counters think that is.
                let target = [-self.lost_offset, 0.0, 0.0];
                let segment = self.segment_to(Kind::Homing, target, Some(seek), now);
                self.segment = Some(segment);
                self.state = State::Home;
                self.waiting = Some(Wait::Homing);
                return Ok(false);
            }
            _ => {
                let (n, v) = command.split_once('=').ok_or(3u8)?;
                let n: u16 = n.parse().map_err(|_| 3)?;
                let v: f64 = v.parse().map_err(|_| 2)?;
                if !idle_or_alarm {
                    return Err(8);
                }
                if !self.settings.contains_key(&n) {
                    return Err(3);
                }
                if v < 0.0 {
                    return Err(4);
                }
                self.settings.insert(n, v);
            }
        }
        Ok(true)
    }

    /// One G-code block (cleaned); `Ok(false)` when the `ok` comes later (dwell).
    fn gcode(&mut self, block: &str) -> Result<bool, u8> {
        let mut motion = None;
        let mut non_modal = None;
        let mut relative = self.relative;
        let mut axes = [None; AXES];
        let (mut p, mut f) = (None, None);
        for (letter, value) in parse_words(block)? {
            match letter {
                'G' => match (value * 10.0).round() as i32 {
                    code @ (0 | 10) => {
                        if motion.replace(code as u8 / 10).is_some() {
                            return Err(21);
                        }
                    }
                    code @ (40 | 920) => {
                        if non_modal.replace(code).is_some() {
                            return Err(21);
                        }
                    }
                    900 => relative = false,
                    910 => relative = true,
                    170 | 210 | 540 | 940 => {}
                    _ => return Err(20),
                },
                // Program end, spindle and coolant off: nothing to do on a turntable.
                'M' if [2.0, 5.0, 9.0, 30.0].contains(&value) => {}
                'X' | 'Y' | 'Z' => {
                    let i = (letter as u8 - b'X') as usize;
                    if axes[i].replace(value).is_some() {
                        return Err(25);
                    }
                }
                'F' if value < 0.0 => return Err(4),
                'F' => f = Some(value),
                'P' if value < 0.0 => return Err(4),
                'P' => p = Some(value),
                'N' => {}
                _ => return Err(20),
            }
        }
        let has_axes = axes.iter().any(Option::is_some);
        let mode = motion.unwrap_or(self.motion_mode);
        let feed = f.or(self.feed);
        match non_modal {
            Some(40) if p.is_none() => return Err(28),
            Some(920) if !has_axes => return Err(26),
            None if has_axes && mode == 1 && feed.is_none() => return Err(22),
            _ => {}
        }
        // Valid: commit the modal state, then act.
        self.motion_mode = mode;
        self.relative = relative;
        self.feed = feed;
        match non_modal {
            Some(40) => {
                self.waiting = Some(Wait::Dwell {
                    seconds: p.unwrap_or(0.0),
                    since: None,
                });
                return Ok(false);
            }
            Some(_) => {
                for (i, value) in axes.iter().enumerate() {
                    if let Some(v) = value {
                        self.g92[i] = self.planned[i] - self.g54[i] - v;
                    }
                }
                self.wco_changed = true;
            }
            None if has_axes => {
                let wco = self.wco();
                let target: [f64; AXES] = std::array::from_fn(|i| match axes[i] {
                    Some(v) if relative => self.planned[i] + v,
                    Some(v) => v + wco[i],
                    None => self.planned[i],
                });
                self.queue.push_back(Block {
                    target: self.quantise(target),
                    feed: (mode == 1).then_some(feed).flatten(),
                });
                self.planned = target;
            }
            None => {}
        }
        Ok(true)
    }
}

struct Shared {
    machine: Mutex<Machine>,
    stop: AtomicBool,
    /// The cable is out until then; restart as at power-up on re-plugging if the flag is set.
    unplug_until: Mutex<Option<(Instant, bool)>>,
}

impl Shared {
    fn machine(&self) -> MutexGuard<'_, Machine> {
        rig::lock_unpoisoned(&self.machine)
    }
}

/// A running fake GRBL. Dropping it stops the thread and removes the link.
pub struct FakeGrbl {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    link: Arc<PtyLink>,
}

impl FakeGrbl {
    /// Starts the fake on a fresh pseudo-terminal.
    pub fn start(config: FakeGrblConfig) -> Result<Self, SimError> {
        let link = Arc::new(PtyLink::new(
            config.link_dir.clone(),
            "rig-grbl",
            "ttyGRBL",
        )?);
        let plug = link.plug_in(LOOP_PERIOD)?;
        let shared = Arc::new(Shared {
            machine: Mutex::new(Machine::new(&config)),
            stop: AtomicBool::new(false),
            unplug_until: Mutex::new(None),
        });
        let thread_shared = Arc::clone(&shared);
        let thread_link = Arc::clone(&link);
        let thread = std::thread::Builder::new()
            .name("fake-grbl".into())
            // The slave handle stays open so the master never reads EIO between hosts.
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

    /// The port to open.
    pub fn path(&self) -> &Path {
        self.link.path()
    }

    /// The fake's state now.
    pub fn status(&self) -> FakeGrblStatus {
        let mut machine = self.shared.machine();
        machine.advance(Instant::now());
        let position = machine.quantise(machine.pos)[0];
        FakeGrblStatus {
            state: machine.state_text(),
            machine_position: position,
            work_position: position - machine.wco()[0],
            queued: machine.queue.len(),
            moving: machine.segment.is_some(),
            table_position: position + machine.lost_offset,
        }
    }

    /// Pulls the USB cable for `duration`: the pty disappears (the host's reads fail) and a new
    /// one appears behind the same path. Without `power_lost` the board runs on (a move in
    /// progress finishes); with it, the board restarts as at power-up when plugged back, and
    /// its banner goes to nobody.
    pub fn pull_cable(&self, duration: Duration, power_lost: bool) {
        *rig::lock_unpoisoned(&self.shared.unplug_until) =
            Some((Instant::now() + duration, power_lost));
    }

    /// Restarts the board as at power-up with the port open (a brown-out, a watchdog): the
    /// host sees the banner; the table stays where it physically is while the counters restart
    /// at 0, and a homing machine is locked.
    pub fn power_cycle(&self) {
        self.shared.machine().power_cycle(Instant::now());
    }

    /// Every line received and executed so far, as sent.
    pub fn received_lines(&self) -> Vec<String> {
        self.shared.machine().received.clone()
    }

    /// Raises an alarm as GRBL would (1: hard limit, 2: soft limit, 9: homing fail, …): motion
    /// halts at once, the planner is dropped, and `ALARM:<code>` is reported.
    pub fn inject_alarm(&self, code: u8) {
        self.shared.machine().inject_alarm(code, Instant::now());
    }

    /// The next G-code line is answered `error:<code>` instead of executed.
    pub fn inject_error_once(&self, code: u8) {
        self.shared.machine().inject_error = Some(code);
    }
}

impl Drop for FakeGrbl {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn firmware_loop(shared: Arc<Shared>, plug: Plug, link: Arc<PtyLink>) {
    let mut plug = Some(plug);
    let mut input = [0u8; 256];
    while !shared.stop.load(Ordering::SeqCst) {
        let unplug = *rig::lock_unpoisoned(&shared.unplug_until);
        match unplug {
            Some((until, _)) if Instant::now() < until && plug.take().is_some() => link.unplug(),
            // Still out.
            Some((until, _)) if Instant::now() < until => {}
            Some((_, power_lost)) => {
                if power_lost {
                    shared.machine().power_cycle(Instant::now());
                }
                match link.plug_in(LOOP_PERIOD) {
                    Ok(fresh) => plug = Some(fresh),
                    Err(e) => tracing::warn!(error = %e, "fake GRBL cannot re-plug"),
                }
                *rig::lock_unpoisoned(&shared.unplug_until) = None;
            }
            None => {}
        }
        let received = match plug.as_mut() {
            // An error is a time-out (no input) or a closed host side: nothing received.
            Some(p) => p.master.read(&mut input).unwrap_or_default(),
            None => {
                std::thread::sleep(LOOP_PERIOD);
                0
            }
        };
        let output = {
            let mut machine = shared.machine();
            let now = Instant::now();
            machine.receive(&input[..received], now);
            machine.run_lines(now);
            machine.advance(now);
            machine.run_lines(now);
            std::mem::take(&mut machine.output)
        };
        if let Some(p) = plug.as_mut().filter(|_| !output.is_empty()) {
            // With no host reading, the pty buffer fills and the write times out: the bytes are
            // lost, as on a real line with nobody listening. Unplugged, they go nowhere.
            let _ = p.master.write_all(output.as_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn machine() -> Machine {
        Machine::new(&FakeGrblConfig::default())
    }

    fn send(m: &mut Machine, text: &str, now: Instant) -> String {
        m.receive(text.as_bytes(), now);
        m.run_lines(now);
        m.advance(now);
        m.run_lines(now);
        std::mem::take(&mut m.output)
    }

    #[test]
    fn profiles_reach_their_length_in_their_duration() {
        let p = Profile::new(90.0, 0.0, 30.0, 60.0);
        assert!((p.duration() - 3.5).abs() < 1e-9);
        assert!((p.at(p.duration()).0 - 90.0).abs() < 1e-9);
        let hold = Profile::new(7.5, 30.0, 30.0, 60.0);
        assert!((hold.duration() - 0.5).abs() < 1e-9);
        assert!((hold.at(0.5).0 - 7.5).abs() < 1e-9);
    }

    #[test]
    fn a_move_is_acknowledged_when_queued_and_a_dwell_when_done() {
        let mut m = machine();
        let t0 = Instant::now();
        assert_eq!(send(&mut m, "G0 X90\nG4 P0\n", t0), "ok\r\n");
        assert_eq!(m.state, State::Run);
        // 90° at 300°/s, 600°/s²: a triangle of 2·sqrt(90/600) ≈ 0.775 s.
        assert_eq!(send(&mut m, "", t0 + Duration::from_millis(700)), "");
        assert_eq!(send(&mut m, "", t0 + Duration::from_millis(800)), "ok\r\n");
        assert_eq!(m.quantise(m.pos)[0], 90.0);
        assert!(
            send(&mut m, "?", t0 + Duration::from_millis(800)).starts_with("<Idle|MPos:90.000,")
        );
    }

    #[test]
    fn errors_alarms_and_resets_follow_grbl() {
        let mut m = machine();
        let now = Instant::now();
        assert_eq!(send(&mut m, "G5 X1\n", now), "error:20\r\n");
        assert_eq!(send(&mut m, "G1 X1\n", now), "error:22\r\n");
        assert_eq!(send(&mut m, "$Q\n", now), "error:3\r\n");
        assert_eq!(send(&mut m, "$H\n", now), "error:5\r\n");
        assert_eq!(
            send(&mut m, "G0 X10\r\n", now),
            "ok\r\nok\r\n",
            "\\r\\n is two lines"
        );
        m.inject_alarm(1, now);
        assert_eq!(
            std::mem::take(&mut m.output),
            "ALARM:1\r\n[MSG:Reset to continue]\r\n"
        );
        assert_eq!(send(&mut m, "$X\n", now), "", "ignored until reset");
        let out = send(&mut m, "\x18", now);
        assert!(out.contains(BANNER) && out.contains("to unlock"), "{out}");
        assert_eq!(send(&mut m, "G0 X0\n", now), "error:9\r\n");
        assert_eq!(
            send(&mut m, "$X\n", now),
            "[MSG:Caution: Unlocked]\r\nok\r\n"
        );
    }

    #[test]
    fn g92_sets_the_work_position_and_a_reset_drops_it() {
        let mut m = machine();
        m.pos = [30.0, 0.0, 0.0];
        m.planned = m.pos;
        let now = Instant::now();
        assert_eq!(send(&mut m, "G92 X0\n", now), "ok\r\n");
        m.settings.insert(10, 0.0);
        assert!(
            send(&mut m, "?", now).starts_with("<Idle|WPos:0.000,0.000,0.000|FS:0,0|WCO:30.000,")
        );
        send(&mut m, "\x18", now);
        assert!(send(&mut m, "?", now).starts_with("<Idle|WPos:30.000,"));
    }
}
