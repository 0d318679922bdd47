//! Cameras of the simulated rig, behind `rig::Camera` like the hardware backends:
//!
//! - [`VirtualCamera`] renders what the controller's state shows — the turntable angle and
//!   the lit LEDs are read from the firmware itself through a [`RigView`] (the simulated
//!   controller's state machine, or the emulated board's output probe), never passed in by the
//!   sequencer — on demand from a [`RadianceSource`] (an object scan, [`SyntheticScanSource`],
//!   or a calibration target, [`crate::targets::CalibrationScene`]), with a per-LED radiance
//!   cache.
//! - [`ReplayCamera`] returns recorded frames of an existing dataset (DiLiGenT-MV, or anything
//!   implementing [`FrameSource`], such as the scan store) for the current view and lit LED.
//!
//! Both behave like real cameras where it matters to a sequencer: a frame interval, the first
//! frames after a change of lighting still showing the previous lighting (as UVC cameras do,
//! since frames in the pipeline were exposed before the change) and dated accordingly (a frame's
//! `timestamp` is when its exposure began, on the stream's clock, which
//! [`rig::Camera::exposure_start`] puts on the host clock), and, when fault injection asks,
//! time-outs.

use crate::controller::SimController;
use crate::render::ViewTrace;
use crate::sensor::SensorModel;
use crate::synthetic::SyntheticScan;
use async_trait::async_trait;
use calibration::CameraModel;
use formats::diligent::{DiligentDataset, DiligentError};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rig::{Camera, Frame, HardwareError, steps_to_angle};
use std::collections::{HashMap, VecDeque};
use std::f64::consts::TAU;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often a camera waiting for its trigger looks at the trigger line: well under any strobe.
const TRIGGER_POLL: Duration = Duration::from_micros(500);

/// Traced views kept (≈40 MB each at 612×512).
const TRACE_CACHE: usize = 4;
/// Per-LED radiance images kept (1.25 MB each at 612×512): a whole view's worth of 96 LEDs.
const RADIANCE_CACHE: usize = 128;

/// Camera behaviour shared by the simulated cameras.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraBehaviour {
    /// Time between frames of the stream; `None` delivers a frame at once (zero latency, for
    /// throughput measurements).
    pub frame_interval: Option<Duration>,
    /// Frames after a change of lighting or position that still show the previous state.
    pub stale_frames: u32,
    /// Probability that a capture times out (fault injection).
    pub timeout_rate: f64,
    /// How long a timed-out capture waits before failing.
    pub timeout: Duration,
    /// Seed of the fault generator.
    pub seed: u64,
    /// LED warm-up and drift (fault injection): every LED's output scaled by a factor that
    /// moves with the number of lit frames taken; `None`: steady LEDs.
    pub led_drift: Option<LedDrift>,
}

/// LEDs whose output drifts as they are used: after `n` lit frames every LED gives
/// `1 + start·e^(−n/frames) + end·(1 − e^(−n/frames))` of its calibrated output, so the scan
/// begins `start` off (a warm-up overshoot, `+0.08`) and settles `end` off (a sag, `−0.04`),
/// with time constant `frames`. Common to the LEDs, as a driver's temperature is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LedDrift {
    /// Relative output error at the first lit frame.
    pub start: f64,
    /// Relative output error it settles to.
    pub end: f64,
    /// Lit frames over which it moves (time constant).
    pub frames: f64,
}

impl LedDrift {
    /// The output factor at the `n`-th lit frame (from 0).
    pub fn factor(&self, n: u64) -> f64 {
        let decay = (-(n as f64) / self.frames.max(1e-9)).exp();
        1.0 + self.start * decay + self.end * (1.0 - decay)
    }
}

impl Default for CameraBehaviour {
    /// A 30 fps UVC-like camera with two frames in its pipeline, no faults.
    fn default() -> Self {
        Self {
            frame_interval: Some(Duration::from_micros(33_333)),
            stale_frames: 2,
            timeout_rate: 0.0,
            timeout: Duration::from_millis(500),
            seed: 1,
            led_drift: None,
        }
    }
}

/// What the camera sees: turntable position and LED levels.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct Illumination {
    position_steps: i32,
    leds: Vec<u16>,
}

/// Stream state common to both cameras.
struct Stream {
    behaviour: CameraBehaviour,
    exposure_us: u32,
    gain: f32,
    shown: Option<Illumination>,
    change_pending: bool,
    stale_left: u32,
    sequence: u64,
    next_frame_at: Option<Instant>,
    started: Instant,
    /// When the state `shown` shows was last read as the current one: the latest a stale frame
    /// (one showing it after a change) can have begun its exposure.
    shown_seen: Instant,
    rng: StdRng,
}

impl Stream {
    fn new(behaviour: CameraBehaviour, exposure_us: u32) -> Self {
        Self {
            rng: StdRng::seed_from_u64(behaviour.seed),
            behaviour,
            exposure_us,
            gain: 1.0,
            shown: None,
            change_pending: false,
            stale_left: 0,
            sequence: 0,
            next_frame_at: None,
            started: Instant::now(),
            shown_seen: Instant::now(),
        }
    }

    /// Decides what the next frame shows given the state now, when it is delivered, and whether
    /// it times out.
    fn next(&mut self, now_state: Illumination) -> Shot {
        let timed_out = self.behaviour.timeout_rate > 0.0
            && self
                .rng
                .random_bool(self.behaviour.timeout_rate.clamp(0.0, 1.0));
        let read_at = Instant::now();
        let mut stale = false;
        let shown = match self.shown.take() {
            Some(shown) if shown != now_state => {
                if !self.change_pending {
                    // Frames already in the pipeline were exposed before the change.
                    self.change_pending = true;
                    self.stale_left = self.behaviour.stale_frames;
                }
                if self.stale_left > 0 {
                    self.stale_left -= 1;
                    stale = true;
                    shown
                } else {
                    self.change_pending = false;
                    now_state
                }
            }
            _ => {
                self.change_pending = false;
                now_state
            }
        };
        // A frame showing the state read now began exposing now; a stale one began before the
        // change, when its state was last the current one.
        let exposure_start = if stale { self.shown_seen } else { read_at };
        if !stale {
            self.shown_seen = read_at;
        }
        self.shown = Some(shown.clone());
        let exposure = Duration::from_micros(self.exposure_us as u64);
        let deliver_at = self.behaviour.frame_interval.map(|interval| {
            let period = interval.max(exposure);
            let now = Instant::now();
            // The sensor streams continuously: the next frame is the next boundary of the
            // running clock, whenever the frame is asked for.
            let at = match self.next_frame_at {
                Some(at) if at > now => at,
                Some(at) => {
                    let behind = now.duration_since(at).as_secs_f64();
                    let periods = (behind / period.as_secs_f64()).floor() as u32 + 1;
                    at + period * periods
                }
                None => now + period,
            };
            self.next_frame_at = Some(at + period);
            // A frame whose exposure begins now cannot be read out before it has lasted.
            if stale {
                at
            } else {
                at.max(read_at + exposure)
            }
        });
        self.sequence += 1;
        Shot {
            shown,
            stale,
            deliver_at,
            timed_out,
            exposure_us: self.exposure_us,
            gain: self.gain,
            sequence: self.sequence,
            timestamp: exposure_start.saturating_duration_since(self.started),
            timeout: self.behaviour.timeout,
        }
    }
}

/// One frame of the stream, decided but not yet delivered.
struct Shot {
    shown: Illumination,
    /// Exposed before the last change (it shows an older state, and its exposure is over).
    stale: bool,
    deliver_at: Option<Instant>,
    timed_out: bool,
    exposure_us: u32,
    gain: f32,
    sequence: u64,
    timestamp: Duration,
    timeout: Duration,
}

impl Shot {
    /// Waits for the frame's delivery time (or fails as a timed-out camera does) and wraps the
    /// samples as a frame.
    async fn deliver(
        self,
        device: &str,
        (width, height): (u32, u32),
        data: Vec<u16>,
    ) -> Result<Frame, HardwareError> {
        if self.timed_out {
            tokio::time::sleep(self.timeout).await;
            return Err(HardwareError::CameraTimeout {
                device: device.to_string(),
                waited: self.timeout,
            });
        }
        if let Some(at) = self.deliver_at {
            tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await;
        }
        Ok(Frame {
            width,
            height,
            channels: 1,
            data,
            exposure_us: self.exposure_us,
            gain: self.gain,
            sequence: self.sequence,
            timestamp: self.timestamp,
        })
    }
}

/// Runs CPU-heavy work (rendering, PNG decoding) without stalling other tasks where the runtime
/// allows it.
fn blocking<R>(work: impl FnOnce() -> R) -> R {
    match tokio::runtime::Handle::try_current() {
        Ok(handle) if handle.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => {
            tokio::task::block_in_place(work)
        }
        _ => work(),
    }
}

use rig::lock_unpoisoned as lock;

/// What a simulated camera sees of the rig it stands on: where the turntable is and which LEDs
/// are lit, right now. The simulated controller is one ([`SimController`] reads its firmware
/// state machine); the emulated board's output probe is another
/// ([`crate::emulated_board::BoardProbe`]), so the cameras image whatever really drives the
/// rig, never what the sequencer believes it asked for.
pub trait RigView: Send + Sync {
    /// The controller, for messages (its port).
    fn describe(&self) -> String;
    /// Steps per turntable revolution (position 0 is the index).
    fn steps_per_rev(&self) -> u32;
    /// The LED level that means full brightness.
    fn max_led_level(&self) -> u16;
    /// Whether the controller drives a camera trigger line.
    fn has_trigger(&self) -> bool;
    /// The rig now.
    fn now(&self) -> RigState;
}

/// The rig at one moment, as a [`RigView`] sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RigState {
    /// Turntable position, steps from the index.
    pub position_steps: i32,
    /// Level of each LED as it shines (all 0 while the chain is blanked).
    pub leds: Vec<u16>,
    /// Whether the camera trigger line is high.
    pub trigger_active: bool,
}

impl RigView for SimController {
    fn describe(&self) -> String {
        self.path().display().to_string()
    }

    fn steps_per_rev(&self) -> u32 {
        self.inspect(|c| c.config().steps_per_rev)
    }

    fn max_led_level(&self) -> u16 {
        self.inspect(|c| c.config().max_led_level)
    }

    fn has_trigger(&self) -> bool {
        self.inspect(|c| c.config().has_trigger)
    }

    fn now(&self) -> RigState {
        self.inspect(|c| RigState {
            position_steps: c.position_steps(),
            leds: c.led_levels().to_vec(),
            trigger_active: c.trigger_active(),
        })
    }
}

fn illumination(rig: &dyn RigView) -> Illumination {
    let state = rig.now();
    Illumination {
        position_steps: state.position_steps,
        leds: state.leds,
    }
}

/// What a [`VirtualCamera`] shows: the noise-free radiance of the scene on the rig for any
/// turntable angle and LED, with the camera and sensor that image it.
///
/// A frame under several LEDs is the [`ambient`](RadianceSource::ambient) image plus each lit
/// LED's [`radiance`](RadianceSource::radiance) scaled by its level, so a source must split its
/// light that way: what is there whatever the LEDs do, and what each LED adds.
pub trait RadianceSource: Send + Sync {
    /// The camera (its size is the frame size).
    fn camera(&self) -> &CameraModel;
    /// The sensor that turns radiance into samples.
    fn sensor(&self) -> &SensorModel;
    /// LEDs the scene is lit by (the simulated controller gets as many).
    fn led_count(&self) -> usize;
    /// Radiance (row-major, photometric-stereo units) that LED `led` at full level adds at
    /// turntable angle `angle_rad`.
    fn radiance(&self, angle_rad: f64, led: usize) -> Vec<f32>;
    /// Radiance present whatever the LEDs do (room light, a backdrop, the surround a mirror
    /// reflects) at `angle_rad` — all a frame shows when no LED is lit — or `None` for a rig in
    /// the dark.
    fn ambient(&self, angle_rad: f64) -> Option<Vec<f32>>;
    /// What the scene is, for messages.
    fn describe(&self) -> String;
}

/// An object scan as a [`RadianceSource`]: the object traced once per turntable position
/// (the last few traces kept, as they are the expensive part) and shaded per LED; dark when no
/// LED is lit.
pub struct SyntheticScanSource {
    scan: Arc<SyntheticScan>,
    traces: Mutex<VecDeque<(u64, Arc<ViewTrace>)>>,
}

impl SyntheticScanSource {
    /// Renders `scan`.
    pub fn new(scan: Arc<SyntheticScan>) -> Self {
        Self {
            scan,
            traces: Mutex::new(VecDeque::new()),
        }
    }

    /// The scan rendered.
    pub fn scan(&self) -> &Arc<SyntheticScan> {
        &self.scan
    }

    fn trace(&self, angle_rad: f64) -> Arc<ViewTrace> {
        // The same controller position always gives bit-identical angles.
        let key = angle_rad.to_bits();
        if let Some((_, trace)) = lock(&self.traces).iter().find(|(k, _)| *k == key) {
            return Arc::clone(trace);
        }
        let trace = Arc::new(crate::render::trace_view(
            &self.scan.scene,
            &self.scan.rig,
            angle_rad,
        ));
        let mut traces = lock(&self.traces);
        traces.push_back((key, Arc::clone(&trace)));
        if traces.len() > TRACE_CACHE {
            traces.pop_front();
        }
        trace
    }
}

impl RadianceSource for SyntheticScanSource {
    fn camera(&self) -> &CameraModel {
        &self.scan.rig.camera
    }

    fn sensor(&self) -> &SensorModel {
        &self.scan.sensor
    }

    fn led_count(&self) -> usize {
        self.scan.lights.leds.len()
    }

    fn radiance(&self, angle_rad: f64, led: usize) -> Vec<f32> {
        self.scan.radiance(&self.trace(angle_rad), led)
    }

    fn ambient(&self, _angle_rad: f64) -> Option<Vec<f32>> {
        let camera = &self.scan.rig.camera;
        (self.scan.ambient > 0.0)
            .then(|| vec![self.scan.ambient; (camera.width * camera.height) as usize])
    }

    fn describe(&self) -> String {
        "synthetic object scan".into()
    }
}

/// Something a test makes happen during an exposure (fault injection): called with the LED
/// levels a frame's exposure began under, after it began and before it ends.
pub type ExposureHook = Box<dyn FnMut(&[u16]) + Send>;

/// A camera that renders the simulated rig as the simulated controller has it right now.
///
/// A frame integrates its whole exposure: the rig is looked at when the exposure begins and
/// when it ends, and a frame whose LEDs changed meanwhile (a fault, the safety cut-off, a
/// restart switched them off) shows the mean of both, as a real sensor would show a light
/// that went out halfway.
pub struct VirtualCamera {
    source: Arc<dyn RadianceSource>,
    controller: Arc<dyn RigView>,
    stream: Mutex<Stream>,
    radiance: Mutex<RadianceCache>,
    exposure_hook: Mutex<Option<ExposureHook>>,
    /// The LED drift injected and the lit frames taken so far.
    led_drift: Option<LedDrift>,
    lit_frames: Mutex<u64>,
}

/// Per-(position, LED) radiance images, oldest evicted first; LED `None` is the ambient image
/// (absent where the source has none).
#[derive(Default)]
struct RadianceCache {
    images: HashMap<RadianceKey, Option<Arc<Vec<f32>>>>,
    order: VecDeque<RadianceKey>,
}

/// Controller position and LED (`None`: the ambient image).
type RadianceKey = (i32, Option<usize>);

impl VirtualCamera {
    /// A camera on `controller`'s rig showing `scan`'s object; the LED count of the scan and
    /// the controller must agree.
    pub fn new(
        scan: Arc<SyntheticScan>,
        controller: Arc<dyn RigView>,
        behaviour: CameraBehaviour,
    ) -> Self {
        Self::with_source(
            Arc::new(SyntheticScanSource::new(scan)),
            controller,
            behaviour,
        )
    }

    /// A camera on `controller`'s rig showing whatever `source` renders; the LED count of the
    /// source and the controller must agree.
    pub fn with_source(
        source: Arc<dyn RadianceSource>,
        controller: Arc<dyn RigView>,
        behaviour: CameraBehaviour,
    ) -> Self {
        let exposure_us = source.sensor().exposure_us;
        Self {
            source,
            controller,
            led_drift: behaviour.led_drift,
            stream: Mutex::new(Stream::new(behaviour, exposure_us)),
            radiance: Mutex::new(RadianceCache::default()),
            exposure_hook: Mutex::new(None),
            lit_frames: Mutex::new(0),
        }
    }

    /// Runs `hook` during every exposure from now on (`None`: no more), after the rig was
    /// looked at for the exposure's start: what it changes on the rig lands mid-exposure.
    pub fn set_exposure_hook(&self, hook: Option<ExposureHook>) {
        *lock(&self.exposure_hook) = hook;
    }

    /// What the camera shows.
    pub fn source(&self) -> &Arc<dyn RadianceSource> {
        &self.source
    }

    /// Radiance of LED `led` (or, for `None`, the ambient image) at a controller position,
    /// cached.
    fn cached_radiance(&self, position_steps: i32, led: Option<usize>) -> Option<Arc<Vec<f32>>> {
        let key = (position_steps, led);
        if let Some(r) = lock(&self.radiance).images.get(&key) {
            return r.clone();
        }
        let angle = steps_to_angle(position_steps, self.controller.steps_per_rev());
        let radiance = match led {
            Some(led) => Some(self.source.radiance(angle, led)),
            None => self.source.ambient(angle),
        }
        .map(Arc::new);
        let mut cache = lock(&self.radiance);
        cache.images.insert(key, radiance.clone());
        cache.order.push_back(key);
        while cache.order.len() > RADIANCE_CACHE {
            if let Some(old) = cache.order.pop_front() {
                cache.images.remove(&old);
            }
        }
        radiance
    }

    /// The LEDs' output factor for a frame under `leds` (the injected drift), counting the
    /// frame as a lit one where `counts` (a fresh frame, not a stale one).
    fn led_output(&self, leds: &[u16], counts: bool) -> f32 {
        let Some(drift) = self.led_drift else {
            return 1.0;
        };
        let mut lit = lock(&self.lit_frames);
        let factor = drift.factor(*lit) as f32;
        if counts && leds.iter().any(|&level| level > 0) {
            *lit += 1;
        }
        factor
    }

    fn render(&self, state: &Illumination, output: f32) -> Vec<f32> {
        let (w, h) = self.resolution();
        let mut total = match self.cached_radiance(state.position_steps, None) {
            Some(ambient) => ambient.as_ref().clone(),
            None => vec![0.0f32; (w * h) as usize],
        };
        let max_level = self.controller.max_led_level().max(1) as f32;
        let led_count = self.source.led_count();
        for (led, &level) in state.leds.iter().enumerate() {
            if level == 0 || led >= led_count {
                continue;
            }
            let scale = output * level as f32 / max_level;
            if let Some(radiance) = self.cached_radiance(state.position_steps, Some(led)) {
                for (t, r) in total.iter_mut().zip(radiance.iter()) {
                    *t += scale * r;
                }
            }
        }
        total
    }

    /// The sensor for a frame of this exposure and gain.
    fn sensor(&self, exposure_us: u32, gain: f32) -> SensorModel {
        let base = self.source.sensor();
        SensorModel {
            exposure_us,
            gain: base.gain * gain as f64,
            ..*base
        }
    }
}

#[async_trait]
impl Camera for VirtualCamera {
    fn describe(&self) -> String {
        format!(
            "simulated camera on {} showing {}",
            self.controller.describe(),
            self.source.describe()
        )
    }

    fn resolution(&self) -> (u32, u32) {
        let camera = self.source.camera();
        (camera.width, camera.height)
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        let exposure_us = exposure_us.clamp(10, 10_000_000);
        lock(&self.stream).exposure_us = exposure_us;
        Ok(exposure_us)
    }

    async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
        let gain = gain.clamp(1.0, 16.0);
        lock(&self.stream).gain = gain;
        Ok(gain)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let shot = lock(&self.stream).next(illumination(self.controller.as_ref()));
        let (start, stale, sequence) = (shot.shown.clone(), shot.stale, shot.sequence);
        if !stale && let Some(hook) = lock(&self.exposure_hook).as_mut() {
            hook(&start.leds);
        }
        let output = self.led_output(&start.leds, !stale);
        let radiance = blocking(|| self.render(&start, output));
        let sensor = self.sensor(shot.exposure_us, shot.gain);
        let width = self.resolution().0;
        let data = blocking(|| sensor.expose_image(&radiance, width, sequence));
        let mut frame = shot
            .deliver(&self.describe(), self.resolution(), data)
            .await?;
        // The exposure is over: did the LEDs stay as they were when it began?
        let end = illumination(self.controller.as_ref());
        if !stale && end.leds != start.leds {
            let end = Illumination {
                position_steps: start.position_steps,
                ..end
            };
            let later = blocking(|| self.render(&end, output));
            let mixed: Vec<f32> = radiance
                .iter()
                .zip(&later)
                .map(|(a, b)| 0.5 * (a + b))
                .collect();
            frame.data = blocking(|| sensor.expose_image(&mixed, width, sequence));
        }
        Ok(frame)
    }

    fn supports_trigger(&self) -> bool {
        self.controller.has_trigger()
    }

    /// The frame's timestamp is its exposure start since the stream began.
    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        Some(lock(&self.stream).started + frame.timestamp)
    }

    async fn capture_triggered(&self, timeout: Duration) -> Result<Frame, HardwareError> {
        // The exposure starts on the trigger edge, so the frame shows exactly what the strobe
        // lights: no stale frames, no frame clock to wait for.
        let deadline = Instant::now() + timeout;
        // Triggers are edges: a pulse already under way when the camera arms is missed.
        let mut seen_low = false;
        let shown = loop {
            let now = self.controller.now();
            let (active, state) = (
                now.trigger_active,
                Illumination {
                    position_steps: now.position_steps,
                    leds: now.leds,
                },
            );
            if active && seen_low {
                break state;
            }
            seen_low |= !active;
            if Instant::now() >= deadline {
                return Err(HardwareError::CameraTimeout {
                    device: self.describe(),
                    waited: timeout,
                });
            }
            tokio::time::sleep(TRIGGER_POLL).await;
        };
        // The frame is read out when the exposure (the strobe) ends.
        while self.controller.now().trigger_active && Instant::now() < deadline {
            tokio::time::sleep(TRIGGER_POLL).await;
        }
        let (exposure_us, gain, sequence, timestamp) = {
            let mut stream = lock(&self.stream);
            stream.sequence += 1;
            stream.shown = Some(shown.clone());
            (
                stream.exposure_us,
                stream.gain,
                stream.sequence,
                stream.started.elapsed(),
            )
        };
        let output = self.led_output(&shown.leds, true);
        let radiance = blocking(|| self.render(&shown, output));
        let sensor = self.sensor(exposure_us, gain);
        let data = blocking(|| sensor.expose_image(&radiance, self.resolution().0, sequence));
        let (width, height) = self.resolution();
        Ok(Frame {
            width,
            height,
            channels: 1,
            data,
            exposure_us,
            gain,
            sequence,
            timestamp,
        })
    }
}

/// Recorded frames a [`ReplayCamera`] plays back.
pub trait FrameSource: Send + Sync {
    /// Human-readable identity (the folder).
    fn describe(&self) -> String;
    /// Number of views, evenly spaced over a revolution.
    fn views(&self) -> usize;
    /// Frame size.
    fn resolution(&self) -> (u32, u32);
    /// The frame of `view` under `led`, or the dark frame (`None`), as linear mono samples.
    fn frame(&self, view: usize, led: Option<usize>) -> Result<Vec<u16>, String>;
}

impl FrameSource for DiligentDataset {
    fn describe(&self) -> String {
        format!("DiLiGenT-MV dataset {}", self.root.display())
    }

    fn views(&self) -> usize {
        DiligentDataset::views(self)
    }

    fn resolution(&self) -> (u32, u32) {
        self.image(0, 0).map(|(w, h, _)| (w, h)).unwrap_or((0, 0))
    }

    fn frame(&self, view: usize, led: Option<usize>) -> Result<Vec<u16>, String> {
        match led {
            Some(led) => self
                .image(view, led)
                .map(|(_, _, data)| data)
                .map_err(|e: DiligentError| e.to_string()),
            // DiLiGenT images are dark-subtracted already: the dark frame is zero.
            None => {
                let (w, h) = FrameSource::resolution(self);
                Ok(vec![0; (w * h) as usize])
            }
        }
    }
}

/// A camera that plays back a recorded dataset for the simulated controller's current view and
/// lit LED: the view whose angle is nearest the turntable's, the frame of the one lit LED (the
/// sum of frames when several are lit, the dark frame when none is).
pub struct ReplayCamera<S: FrameSource> {
    source: S,
    controller: Arc<dyn RigView>,
    stream: Mutex<Stream>,
}

impl<S: FrameSource> ReplayCamera<S> {
    /// Plays `source` back on `controller`'s rig.
    pub fn new(source: S, controller: Arc<dyn RigView>, behaviour: CameraBehaviour) -> Self {
        Self {
            source,
            controller,
            stream: Mutex::new(Stream::new(behaviour, 10_000)),
        }
    }

    fn view_of(&self, position_steps: i32) -> usize {
        let steps_per_rev = self.controller.steps_per_rev();
        let views = self.source.views().max(1);
        let turns = steps_to_angle(position_steps, steps_per_rev) / TAU;
        ((turns * views as f64).round() as i64).rem_euclid(views as i64) as usize
    }

    fn compose(&self, state: &Illumination) -> Result<Vec<u16>, HardwareError> {
        let failed = |message: String| HardwareError::Camera {
            device: self.source.describe(),
            message,
        };
        let view = self.view_of(state.position_steps);
        let lit: Vec<usize> = state
            .leds
            .iter()
            .enumerate()
            .filter(|(_, l)| **l > 0)
            .map(|(i, _)| i)
            .collect();
        if lit.is_empty() {
            return self.source.frame(view, None).map_err(failed);
        }
        let mut sum: Vec<u32> = Vec::new();
        for led in lit {
            let frame = self.source.frame(view, Some(led)).map_err(failed)?;
            if sum.is_empty() {
                sum = vec![0; frame.len()];
            }
            for (s, &f) in sum.iter_mut().zip(&frame) {
                *s += f as u32;
            }
        }
        Ok(sum
            .into_iter()
            .map(|s| s.min(u16::MAX as u32) as u16)
            .collect())
    }
}

#[async_trait]
impl<S: FrameSource> Camera for ReplayCamera<S> {
    fn describe(&self) -> String {
        format!("replay of {}", self.source.describe())
    }

    fn resolution(&self) -> (u32, u32) {
        self.source.resolution()
    }

    async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
        // Recorded frames have the exposure they were recorded with.
        let _ = exposure_us;
        Ok(lock(&self.stream).exposure_us)
    }

    async fn set_gain(&self, _gain: f32) -> Result<f32, HardwareError> {
        Ok(1.0)
    }

    async fn capture(&self) -> Result<Frame, HardwareError> {
        let shot = lock(&self.stream).next(illumination(self.controller.as_ref()));
        let data = blocking(|| self.compose(&shot.shown))?;
        shot.deliver(&self.describe(), self.resolution(), data)
            .await
    }

    /// The frame's timestamp is its exposure start since the stream began.
    fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
        Some(lock(&self.stream).started + frame.timestamp)
    }
}
