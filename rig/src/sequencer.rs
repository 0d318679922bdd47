//! The capture sequencer: turns the turntable through the views and, at each, lights the LEDs
//! one at a time and captures a frame per light (plus a dark frame), on nothing but the
//! [`Rig`] traits — the same code drives hardware and the simulator.
//!
//! Frames go to a bounded channel: when the writer falls behind, `send` waits (backpressure),
//! so a frame is never dropped. Frames already committed (a resumed scan) are skipped. The
//! sequencer rejects the frames a camera still has in its pipeline after a change of lighting
//! or position by their metadata — a frame whose exposure began before the LED switched
//! ([`crate::Camera::exposure_start`]) is never filed under that LED — falling back to
//! discarding `discard_frames` frames only for a camera that cannot date its frames; it retries
//! a capture that times out, lowers the exposure when the object clips
//! (auto-exposure, recorded per frame), and on cancellation finishes the frame in flight,
//! switches the lights off and returns, leaving a resumable scan.

use crate::camera::Camera;
use crate::camera::Frame;
use crate::error::HardwareError;
use crate::traits::{LightArray, Turntable};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::mpsc;

/// A whole rig as the sequencer sees it: turntable, lights and camera, behind their traits.
/// One controller often plays both the turntable and the lights, hence the shared handles.
#[derive(Clone)]
pub struct Rig {
    /// The turntable.
    pub turntable: Arc<dyn Turntable>,
    /// The light array.
    pub lights: Arc<dyn LightArray>,
    /// The camera.
    pub camera: Arc<dyn Camera>,
}

/// Time a triggered frame may take beyond its exposure (trigger latency, readout, transfer).
const STROBE_TIMEOUT_MARGIN: Duration = Duration::from_secs(1);
/// Frames exposed before a change of lighting that a camera may still deliver before the first
/// one after it; more means the camera's clock or pipeline is not what it claims.
const MAX_STALE_FRAMES: u32 = 32;
/// Retakes of one frame whose lighting was disturbed (a fault, the safety cut-off, a restart,
/// a lost link during it) before the scan stops: a disturbance that comes back at every
/// attempt is no passing event.
pub const MAX_RETAKES: u32 = 3;
/// The keep-alive pings during an exposure come this many times per host-silence limit of the
/// controller (its safety cut-off), so one lost ping or a slow reply never lets it fire.
const KEEP_ALIVE_PER_LIMIT: u32 = 4;
/// The most often keep-alive pings come, whatever the controller's limit.
const MIN_KEEP_ALIVE_INTERVAL: Duration = Duration::from_millis(5);

/// Which frame of a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameKind {
    /// All LEDs off.
    Dark,
    /// One LED lit.
    Light(u16),
    /// The scan's reference LED ([`ScanPlan::reference_led`]) lit again, before or after the
    /// view's lights: repeated through the scan, these frames measure the LEDs' warm-up and
    /// drift. The two of one view see the object in the same pose, so their ratio is the drift
    /// across the view's lights, whatever the object looks like.
    Reference(ReferenceAt),
}

/// When in its view a [`FrameKind::Reference`] frame is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReferenceAt {
    /// After the dark frame, before the first light.
    BeforeLights,
    /// After the last light.
    AfterLights,
}

impl FrameKind {
    /// The LED a frame of this kind lights in a plan whose reference LED is `reference_led`
    /// (`None`: a dark frame, or a reference frame of a plan without a reference LED).
    pub fn lit_led(self, reference_led: Option<u16>) -> Option<u16> {
        match self {
            FrameKind::Dark => None,
            FrameKind::Light(led) => Some(led),
            FrameKind::Reference(_) => reference_led,
        }
    }
}

/// How exposure is chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ExposurePlan {
    /// The same exposure for every frame, microseconds.
    Fixed(u32),
    /// One exposure per light, in the order of `ScanPlan::lights`.
    PerLight(Vec<u32>),
    /// Start at `start_us` each view and halve (down to `min_us`) whenever a frame clips, so no
    /// pixel saturates; the exposure used is recorded with every frame.
    Auto {
        /// First exposure tried at each view, microseconds.
        start_us: u32,
        /// Shortest exposure allowed, microseconds.
        min_us: u32,
    },
}

/// What to capture.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanPlan {
    /// Turntable angles, radians.
    pub views: Vec<f64>,
    /// LEDs, in capture order.
    pub lights: Vec<u16>,
    /// LED level while lit.
    pub level: u16,
    /// Exposure.
    pub exposure: ExposurePlan,
    /// Capture a dark frame per view.
    pub dark_frames: bool,
    /// Wait after each move before capturing (vibration dies down).
    pub settle: Duration,
    /// Frames to discard after each change of lighting or position, for a camera that cannot
    /// date its frames ([`crate::Camera::exposure_start`] is `None`); frames that carry their
    /// exposure start are matched to the change by it instead.
    pub discard_frames: u32,
    /// Extra attempts at a capture that fails (camera time-out).
    pub retries: u32,
    /// Light frames by hardware-triggered strobes where the controller and the camera both
    /// support it (the LED is lit for exactly the exposure; no stale frames to discard).
    pub hardware_trigger: bool,
    /// HDR bracketing: exposure multipliers of the frames merged into each light frame (e.g.
    /// `[1.0, 0.25]`); empty or one entry for plain frames.
    pub hdr_brackets: Vec<f64>,
    /// The LED lit again before and after every view's lights ([`FrameKind::Reference`]), to
    /// measure the LEDs' drift through the scan; `None`: no reference frames.
    pub reference_led: Option<u16>,
}

impl ScanPlan {
    /// Every frame of the plan, in capture order: per view the dark frame, the reference LED
    /// before the lights, the lights, the reference LED after them.
    pub fn frames(&self) -> impl Iterator<Item = (usize, FrameKind)> + '_ {
        (0..self.views.len()).flat_map(move |view| {
            view_frames(self.dark_frames, self.reference_led, &self.lights, view)
        })
    }
}

/// The frames of one view in capture order (see [`ScanPlan::frames`]).
pub fn view_frames(
    dark_frames: bool,
    reference_led: Option<u16>,
    lights: &[u16],
    view: usize,
) -> impl Iterator<Item = (usize, FrameKind)> + '_ {
    let dark = dark_frames.then_some((view, FrameKind::Dark));
    let reference = |at| reference_led.map(|_| (view, FrameKind::Reference(at)));
    dark.into_iter()
        .chain(reference(ReferenceAt::BeforeLights))
        .chain(lights.iter().map(move |&led| (view, FrameKind::Light(led))))
        .chain(reference(ReferenceAt::AfterLights))
}

/// One captured frame on its way to the store.
#[derive(Debug, Clone)]
pub struct CapturedFrame {
    /// View index in the plan.
    pub view: usize,
    /// Which frame.
    pub kind: FrameKind,
    /// The image and its exposure.
    pub frame: Frame,
    /// When it was captured.
    pub captured_at: SystemTime,
    /// Times it was taken again because its lighting was disturbed during the exposure (the
    /// disturbed takes were discarded, never handed over).
    pub retakes: u32,
}

/// How a sequence ended without error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SequenceOutcome {
    /// Every frame of the plan was captured (or had been).
    Complete,
    /// Cancelled; the frames captured so far were handed over.
    Interrupted,
}

/// Why a sequence stopped.
#[derive(Debug, thiserror::Error)]
pub enum SequenceError {
    /// A device failed, and kept failing through the retries.
    #[error("view {view}, {kind:?}: {source}")]
    Hardware {
        /// View index.
        view: usize,
        /// Frame.
        kind: FrameKind,
        /// The device error.
        #[source]
        source: HardwareError,
    },
    /// The frame writer stopped accepting frames (it failed; its error says why).
    #[error("the frame writer stopped")]
    WriterGone,
}

impl SequenceError {
    /// Whether resuming the sequence can succeed without changing anything first (see
    /// [`HardwareError::retry_can_help`]). A writer that stopped is counted as passing: its
    /// own error (a full disk, say) tells the operator what to free.
    pub fn retry_can_help(&self) -> bool {
        match self {
            SequenceError::Hardware { source, .. } => source.retry_can_help(),
            SequenceError::WriterGone => true,
        }
    }
}

/// Progress after each frame: (frames done, frames in the plan).
pub type Progress = Box<dyn FnMut(usize, usize) + Send>;

/// Runs `plan` on `rig`, sending every captured frame to `frames` and skipping those in
/// `already_committed`. `cancel` is polled between frames.
pub async fn run_sequence(
    rig: &Rig,
    plan: &ScanPlan,
    already_committed: &HashSet<(usize, FrameKind)>,
    frames: mpsc::Sender<CapturedFrame>,
    cancel: Arc<AtomicBool>,
    mut progress: Progress,
) -> Result<SequenceOutcome, SequenceError> {
    let total = plan.frames().count();
    let mut done = plan
        .frames()
        .filter(|f| already_committed.contains(f))
        .count();
    progress(done, total);
    let at = |view, kind| move |source| SequenceError::Hardware { view, kind, source };
    rig.lights.all_off().await.map_err(at(0, FrameKind::Dark))?;
    rig.turntable.home().await.map_err(at(0, FrameKind::Dark))?;
    for (view, &angle) in plan.views.iter().enumerate() {
        let wanted: Vec<FrameKind> = plan
            .frames()
            .filter(|(v, kind)| *v == view && !already_committed.contains(&(view, *kind)))
            .map(|(_, kind)| kind)
            .collect();
        if wanted.is_empty() {
            continue;
        }
        rig.turntable
            .move_to(angle)
            .await
            .map_err(at(view, wanted[0]))?;
        tokio::time::sleep(plan.settle).await;
        let mut exposure = ViewExposure::new(&plan.exposure);
        for kind in wanted {
            if cancel.load(Ordering::SeqCst) {
                rig.lights.all_off().await.map_err(at(view, kind))?;
                return Ok(SequenceOutcome::Interrupted);
            }
            let mut retakes = 0;
            let frame = loop {
                let restarts = rig.lights.restarts();
                let before = rig.lights.disturbances().count;
                let frame = capture_one(rig, plan, kind, &mut exposure)
                    .await
                    .map_err(at(view, kind))?;
                // Counted as the controller's bytes arrive, so an event it sent before
                // answering the LED's switch-off is counted by now.
                let after = rig.lights.disturbances();
                if after.count == before {
                    break frame;
                }
                // Something switched the LEDs off, or may have, while this frame was exposed:
                // its light cannot be trusted. Discard it and take it again.
                let what = after
                    .last
                    .unwrap_or_else(|| "the lighting was disturbed".to_string());
                if retakes == MAX_RETAKES {
                    return Err(at(view, kind)(HardwareError::Disturbed {
                        what,
                        attempts: retakes + 1,
                    }));
                }
                retakes += 1;
                tracing::warn!(
                    view,
                    ?kind,
                    retake = retakes,
                    reason = %what,
                    "the lighting was disturbed during the frame; discarded it, retaking it"
                );
                if rig.lights.restarts() != restarts {
                    // The controller restarted: the table may have lost its reference too.
                    // Re-home and return before the retake.
                    rig.turntable.home().await.map_err(at(view, kind))?;
                    rig.turntable.move_to(angle).await.map_err(at(view, kind))?;
                    tokio::time::sleep(plan.settle).await;
                }
            };
            let captured = CapturedFrame {
                view,
                kind,
                frame,
                captured_at: SystemTime::now(),
                retakes,
            };
            frames
                .send(captured)
                .await
                .map_err(|_| SequenceError::WriterGone)?;
            done += 1;
            progress(done, total);
        }
        rig.lights
            .all_off()
            .await
            .map_err(at(view, FrameKind::Dark))?;
        // One line per view: the progress record of unattended (--log json) runs.
        tracing::info!(
            view,
            angle_deg = angle.to_degrees(),
            frames_done = done,
            frames_total = total,
            "view captured"
        );
    }
    Ok(SequenceOutcome::Complete)
}

/// The exposure state within one view.
struct ViewExposure<'a> {
    plan: &'a ExposurePlan,
    auto_us: Option<u32>,
}

impl<'a> ViewExposure<'a> {
    fn new(plan: &'a ExposurePlan) -> Self {
        let auto_us = match plan {
            ExposurePlan::Auto { start_us, .. } => Some(*start_us),
            _ => None,
        };
        Self { plan, auto_us }
    }

    fn for_light(&self, index: Option<usize>) -> u32 {
        match (self.plan, index) {
            (ExposurePlan::Fixed(us), _) => *us,
            (ExposurePlan::PerLight(list), Some(i)) => list.get(i).copied().unwrap_or(10_000),
            (ExposurePlan::PerLight(list), None) => list.iter().copied().max().unwrap_or(10_000),
            (ExposurePlan::Auto { .. }, _) => self.auto_us.unwrap_or(10_000),
        }
    }

    /// After a clipped frame: a shorter exposure to try, if auto-exposure has one left.
    fn shorten(&mut self) -> Option<u32> {
        let ExposurePlan::Auto { min_us, .. } = self.plan else {
            return None;
        };
        let current = self.auto_us?;
        if current <= *min_us {
            return None;
        }
        let shorter = (current / 2).max(*min_us);
        self.auto_us = Some(shorter);
        Some(shorter)
    }
}

async fn capture_one(
    rig: &Rig,
    plan: &ScanPlan,
    kind: FrameKind,
    exposure: &mut ViewExposure<'_>,
) -> Result<Frame, HardwareError> {
    // A reference frame has the exposure of its LED's light frames (the longest where it
    // is not one of them).
    let light_index = kind
        .lit_led(plan.reference_led)
        .and_then(|led| plan.lights.iter().position(|&l| l == led));
    // A dark frame needs the exposure of the frames it corrects.
    let mut exposure_us = exposure.for_light(light_index);
    loop {
        let frame = match kind {
            FrameKind::Light(_) | FrameKind::Reference(_) if plan.hdr_brackets.len() > 1 => {
                capture_hdr(rig, plan, kind, exposure_us).await?
            }
            _ => {
                exposure_us = rig.camera.set_exposure_us(exposure_us).await?;
                expose_once(rig, plan, kind, exposure_us).await?
            }
        };
        if kind != FrameKind::Dark
            && frame.has_clipped()
            && let Some(shorter) = exposure.shorten()
        {
            exposure_us = shorter;
            continue;
        }
        return Ok(frame);
    }
}

/// One frame of `kind` at the exposure already set: strobed where both ends support it,
/// otherwise light on, discard the stale frames, capture, light off.
async fn expose_once(
    rig: &Rig,
    plan: &ScanPlan,
    kind: FrameKind,
    exposure_us: u32,
) -> Result<Frame, HardwareError> {
    let triggered =
        plan.hardware_trigger && rig.lights.supports_strobe() && rig.camera.supports_trigger();
    match kind.lit_led(plan.reference_led) {
        Some(led) if triggered => capture_strobed(rig, plan, led, exposure_us).await,
        Some(led) => {
            rig.lights.set_light(led, plan.level).await?;
            // The controller acknowledged the LED: it is on by now.
            let switched_at = Instant::now();
            let frame = keeping_alive(rig, capture_fresh(rig, plan, switched_at)).await;
            rig.lights.set_light(led, 0).await?;
            frame
        }
        None => {
            rig.lights.all_off().await?;
            capture_fresh(rig, plan, Instant::now()).await
        }
    }
}

/// Runs `work` (a capture, during which nothing else talks to the controller) while pinging the
/// controller often enough that its safety cut-off never takes the LED off mid-exposure,
/// however long the exposure (or the camera's retries) last. The pings run beside the work,
/// not instead of it. Outside an exposure nothing pings, so a host that hangs elsewhere still
/// has its LEDs cut off.
async fn keeping_alive<T>(
    rig: &Rig,
    work: impl std::future::Future<Output = Result<T, HardwareError>>,
) -> Result<T, HardwareError> {
    let Some(limit) = rig.lights.host_silence_limit() else {
        return work.await;
    };
    let interval = (limit / KEEP_ALIVE_PER_LIMIT).max(MIN_KEEP_ALIVE_INTERVAL);
    let mut work = std::pin::pin!(work);
    loop {
        tokio::select! {
            result = &mut work => return result,
            () = tokio::time::sleep(interval) => {}
        }
        let mut ping = std::pin::pin!(rig.lights.keep_alive());
        tokio::select! {
            result = &mut work => return result,
            pinged = &mut ping => {
                if let Err(error) = pinged {
                    tracing::warn!(%error, "keep-alive ping to the controller failed");
                }
            }
        }
    }
}

/// HDR bracketing: one frame per exposure multiplier, merged into one linear frame at the
/// shortest exposure (so it cannot clip), with the longer exposures adding their better
/// signal-to-noise wherever they did not clip.
async fn capture_hdr(
    rig: &Rig,
    plan: &ScanPlan,
    kind: FrameKind,
    base_us: u32,
) -> Result<Frame, HardwareError> {
    let mut brackets = Vec::with_capacity(plan.hdr_brackets.len());
    for &multiplier in &plan.hdr_brackets {
        let wanted = ((base_us as f64 * multiplier).round() as u32).max(1);
        let exposure_us = rig.camera.set_exposure_us(wanted).await?;
        brackets.push(expose_once(rig, plan, kind, exposure_us).await?);
    }
    Ok(merge_hdr(&brackets))
}

/// Samples at or above this are treated as clipped when merging brackets.
const HDR_CLIP: u16 = 65_000;

/// Merges frames of one scene at different exposures into one linear frame expressed at the
/// shortest exposure. The sensor offset (black level) does not scale with exposure, so it is
/// estimated from the darkest pixels of the shortest frame and kept out of the scaling.
pub fn merge_hdr(brackets: &[Frame]) -> Frame {
    let Some(shortest) = brackets.iter().min_by_key(|f| f.exposure_us) else {
        return Frame {
            width: 0,
            height: 0,
            channels: 1,
            data: Vec::new(),
            exposure_us: 0,
            gain: 1.0,
            sequence: 0,
            timestamp: Duration::ZERO,
        };
    };
    let mut sorted = shortest.data.clone();
    sorted.sort_unstable();
    let offset = sorted.get(sorted.len() / 100).copied().unwrap_or(0) as f64;
    let reference = shortest.exposure_us.max(1) as f64;
    let data = (0..shortest.data.len())
        .map(|i| {
            let (mut sum, mut weight) = (0.0, 0.0);
            for frame in brackets {
                let value = frame.data[i];
                if value >= HDR_CLIP {
                    continue;
                }
                // Weight by exposure: longer exposures collect more light, so less relative noise.
                let w = frame.exposure_us as f64;
                sum += w * (value as f64 - offset) * reference / frame.exposure_us.max(1) as f64;
                weight += w;
            }
            if weight == 0.0 {
                return shortest.data[i];
            }
            (offset + sum / weight).round().clamp(0.0, 65_535.0) as u16
        })
        .collect();
    Frame {
        data,
        ..shortest.clone()
    }
}

/// One frame exposed by a strobe: the camera arms on its trigger input, the controller lights
/// the LED for the exposure and pulses the trigger. Time-outs are retried.
async fn capture_strobed(
    rig: &Rig,
    plan: &ScanPlan,
    led: u16,
    exposure_us: u32,
) -> Result<Frame, HardwareError> {
    let timeout = Duration::from_micros(exposure_us as u64) + STROBE_TIMEOUT_MARGIN;
    let mut attempts_left = plan.retries + 1;
    loop {
        let (frame, strobe) = tokio::join!(
            rig.camera.capture_triggered(timeout),
            rig.lights.strobe(led, plan.level, exposure_us)
        );
        strobe?;
        match frame {
            Ok(frame) => return Ok(frame),
            Err(error @ HardwareError::CameraTimeout { .. }) => {
                attempts_left -= 1;
                if attempts_left == 0 {
                    return Err(error);
                }
                tracing::warn!(%error, attempts_left, "triggered frame timed out; strobing again");
            }
            Err(error) => return Err(error),
        }
    }
}

/// Captures the first frame exposed after `switched_at` (when the lighting took its state),
/// retrying time-outs. A frame the camera dates ([`crate::Camera::exposure_start`]) is
/// rejected when its exposure began before `switched_at`; an undated one is taken after
/// `plan.discard_frames` others.
async fn capture_fresh(
    rig: &Rig,
    plan: &ScanPlan,
    switched_at: Instant,
) -> Result<Frame, HardwareError> {
    let mut attempts_left = plan.retries + 1;
    loop {
        let result = async {
            let (mut stale, mut discarded) = (0u32, 0u32);
            loop {
                let frame = rig.camera.capture().await?;
                match rig.camera.exposure_start(&frame) {
                    Some(start) if start < switched_at => {
                        stale += 1;
                        tracing::debug!(
                            sequence = frame.sequence,
                            early_us = (switched_at - start).as_micros() as u64,
                            "frame exposed before the lighting changed; rejected"
                        );
                        if stale > MAX_STALE_FRAMES {
                            return Err(HardwareError::Camera {
                                device: rig.camera.describe(),
                                message: format!(
                                    "{stale} frames in a row were exposed before the lighting changed"
                                ),
                            });
                        }
                    }
                    Some(_) => return Ok(frame),
                    None if discarded < plan.discard_frames => discarded += 1,
                    None => return Ok(frame),
                }
            }
        }
        .await;
        match result {
            Ok(frame) => return Ok(frame),
            Err(error @ HardwareError::CameraTimeout { .. }) => {
                attempts_left -= 1;
                if attempts_left == 0 {
                    return Err(error);
                }
                tracing::warn!(%error, attempts_left, "camera timed out; retrying the frame");
            }
            Err(error) => return Err(error),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::traits::{LightArray, Turntable};
    use async_trait::async_trait;
    use std::sync::Mutex;

    /// What the fake rig's LEDs show, and when it last changed.
    struct Lighting {
        lit: Option<u16>,
        changed_at: Instant,
    }

    struct FakeTable;

    #[async_trait]
    impl Turntable for FakeTable {
        async fn home(&self) -> Result<(), HardwareError> {
            Ok(())
        }
        async fn move_to(&self, angle_rad: f64) -> Result<f64, HardwareError> {
            Ok(angle_rad)
        }
        async fn angle(&self) -> Result<f64, HardwareError> {
            Ok(0.0)
        }
        async fn stop(&self) -> Result<(), HardwareError> {
            Ok(())
        }
        async fn emergency_stop(&self) -> Result<(), HardwareError> {
            Ok(())
        }
        fn steps_per_rev(&self) -> u32 {
            3600
        }
    }

    struct FakeLights(Arc<Mutex<Lighting>>);

    #[async_trait]
    impl LightArray for FakeLights {
        fn led_count(&self) -> u16 {
            8
        }
        fn max_level(&self) -> u16 {
            255
        }
        async fn set_light(&self, led: u16, level: u16) -> Result<(), HardwareError> {
            let mut lighting = self.0.lock().unwrap();
            lighting.lit = (level > 0).then_some(led);
            lighting.changed_at = Instant::now();
            Ok(())
        }
        async fn all_off(&self) -> Result<(), HardwareError> {
            let mut lighting = self.0.lock().unwrap();
            lighting.lit = None;
            lighting.changed_at = Instant::now();
            Ok(())
        }
    }

    /// A streaming camera with `pipeline` frames in flight: after a change of lighting, that
    /// many frames still show the old lighting, exposed before the change. Every frame's one
    /// sample is the lit LED + 1 (0 when dark). `dated` says whether it reports exposure starts.
    struct PipelineCamera {
        lighting: Arc<Mutex<Lighting>>,
        pipeline: u32,
        dated: bool,
        state: Mutex<CameraState>,
    }

    struct CameraState {
        shown: Option<u16>,
        shown_since: Instant,
        stale_left: u32,
        seen_change: Instant,
        sequence: u64,
        starts: Vec<(u64, Instant)>,
    }

    #[async_trait]
    impl Camera for PipelineCamera {
        fn describe(&self) -> String {
            "pipeline camera".into()
        }
        fn resolution(&self) -> (u32, u32) {
            (1, 1)
        }
        async fn set_exposure_us(&self, exposure_us: u32) -> Result<u32, HardwareError> {
            Ok(exposure_us)
        }
        async fn set_gain(&self, gain: f32) -> Result<f32, HardwareError> {
            Ok(gain)
        }
        async fn capture(&self) -> Result<Frame, HardwareError> {
            tokio::time::sleep(Duration::from_millis(1)).await;
            let (lit, changed_at) = {
                let l = self.lighting.lock().unwrap();
                (l.lit, l.changed_at)
            };
            let mut s = self.state.lock().unwrap();
            if changed_at != s.seen_change {
                s.seen_change = changed_at;
                s.stale_left = self.pipeline;
            }
            let (shown, start) = if s.stale_left > 0 {
                s.stale_left -= 1;
                // Exposed before the change, under the old lighting.
                (
                    s.shown,
                    s.shown_since.min(changed_at - Duration::from_micros(10)),
                )
            } else {
                if s.shown != lit {
                    s.shown = lit;
                    s.shown_since = Instant::now();
                }
                (lit, Instant::now())
            };
            s.sequence += 1;
            let sequence = s.sequence;
            s.starts.push((sequence, start));
            Ok(Frame {
                width: 1,
                height: 1,
                channels: 1,
                data: vec![shown.map_or(0, |led| led + 1)],
                exposure_us: 1000,
                gain: 1.0,
                sequence,
                timestamp: Duration::ZERO,
            })
        }
        fn exposure_start(&self, frame: &Frame) -> Option<Instant> {
            let s = self.state.lock().unwrap();
            self.dated
                .then(|| {
                    s.starts
                        .iter()
                        .find(|(q, _)| *q == frame.sequence)
                        .map(|&(_, t)| t)
                })
                .flatten()
        }
    }

    async fn scan_with(
        dated: bool,
        discard_frames: u32,
        reference_led: Option<u16>,
    ) -> Vec<(FrameKind, u16)> {
        let now = Instant::now();
        let lighting = Arc::new(Mutex::new(Lighting {
            lit: None,
            changed_at: now,
        }));
        let camera = PipelineCamera {
            lighting: Arc::clone(&lighting),
            pipeline: 2,
            dated,
            state: Mutex::new(CameraState {
                shown: None,
                shown_since: now,
                stale_left: 0,
                seen_change: now,
                sequence: 0,
                starts: Vec::new(),
            }),
        };
        let rig = Rig {
            turntable: Arc::new(FakeTable),
            lights: Arc::new(FakeLights(lighting)),
            camera: Arc::new(camera),
        };
        let plan = ScanPlan {
            views: vec![0.0, 1.0],
            lights: vec![0, 3, 5],
            level: 255,
            exposure: ExposurePlan::Fixed(1000),
            dark_frames: true,
            settle: Duration::ZERO,
            discard_frames,
            retries: 0,
            hardware_trigger: false,
            hdr_brackets: Vec::new(),
            reference_led,
        };
        let (tx, mut rx) = mpsc::channel(64);
        let outcome = run_sequence(
            &rig,
            &plan,
            &HashSet::new(),
            tx,
            Arc::new(AtomicBool::new(false)),
            Box::new(|_, _| {}),
        )
        .await
        .unwrap();
        assert_eq!(outcome, SequenceOutcome::Complete);
        let mut frames = Vec::new();
        while let Ok(f) = rx.try_recv() {
            frames.push((f.kind, f.frame.data[0]));
        }
        frames
    }

    #[tokio::test]
    async fn a_frame_exposed_before_the_led_switched_is_not_stored_under_that_led() {
        // No fixed discard count: the camera's exposure starts alone reject the two frames
        // still in its pipeline after each switch.
        let frames = scan_with(true, 0, None).await;
        assert_eq!(frames.len(), 8);
        for (kind, shown) in frames {
            let expected = match kind {
                FrameKind::Dark => 0,
                FrameKind::Light(led) => led + 1,
                FrameKind::Reference(_) => unreachable!("the plan has no reference LED"),
            };
            assert_eq!(
                shown, expected,
                "{kind:?} stored a frame lit by another LED"
            );
        }
    }

    #[tokio::test]
    async fn an_undated_camera_needs_the_discard_count_and_without_it_files_stale_frames() {
        // The same camera without metadata: discarding nothing files the previous lighting
        // under the LED (what the metadata check prevents), discarding its pipeline does not.
        let frames = scan_with(false, 0, None).await;
        assert!(
            frames
                .iter()
                .any(|&(kind, shown)| kind == FrameKind::Light(3) && shown != 4),
            "{frames:?}"
        );
        let frames = scan_with(false, 2, None).await;
        for (kind, shown) in frames {
            if let FrameKind::Light(led) = kind {
                assert_eq!(shown, led + 1);
            }
        }
    }

    #[tokio::test]
    async fn a_reference_led_is_lit_before_and_after_every_views_lights() {
        let frames = scan_with(true, 0, Some(3)).await;
        let kinds: Vec<FrameKind> = frames.iter().map(|&(kind, _)| kind).collect();
        let view = [
            FrameKind::Dark,
            FrameKind::Reference(ReferenceAt::BeforeLights),
            FrameKind::Light(0),
            FrameKind::Light(3),
            FrameKind::Light(5),
            FrameKind::Reference(ReferenceAt::AfterLights),
        ];
        assert_eq!(kinds, [view, view].concat());
        for (kind, shown) in frames {
            let expected = kind.lit_led(Some(3)).map_or(0, |led| led + 1);
            assert_eq!(
                shown, expected,
                "{kind:?} stored a frame lit by another LED"
            );
        }
    }
}
