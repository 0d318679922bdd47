//! [`run_scan`]: one [`ScanRequest`] from start to end, in steps: check the request, fill a real
//! rig's devices from rig.toml, lock and inspect a folder to resume, start the rig, plan and
//! create the new scan (or reopen the interrupted one), capture, and say where it stands.
//!
//! A scan holds its folder's lock ([`ScanLock`]) from before a resume looks at it until the
//! process ends, so a second capture or resume of the same folder fails at once.

use super::capture::{cancel_on_stop_signal, capture, progress_bar};
use super::request::{DEFAULT_SIM_LEDS, HardwareRequest, RigRequest, ScanRequest};
use super::session::{Session, calibration_for_camera, check_resume_focus, start_session};
use crate::config::{RigConfig, load_found, resolve_store_root};
use crate::profile::{ReferenceLed, load_profile};
use crate::store::{
    FrameKind, HardwareSettings, ScanLock, ScanManifest, ScanWriter, SimulationSettings,
    prepare_resume, read_manifest, rfc3339, unused_scan_dir,
};
use anyhow::{Context, Result, bail};
use rig::Rig;
use rig::sequencer::{ExposurePlan, ScanPlan, SequenceOutcome};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

/// Where a scan stands after [`run_scan`].
#[derive(Debug)]
pub struct ScanSummary {
    /// The scan folder.
    pub dir: PathBuf,
    /// Frames committed in this run.
    pub committed: usize,
    /// Whether every planned frame is now committed.
    pub complete: bool,
    /// Wall time.
    pub elapsed: Duration,
}

impl ScanSummary {
    /// The line to tell the operator: complete with its rate, or interrupted with the command
    /// that continues it.
    pub fn outcome_line(&self) -> String {
        if self.complete {
            let rate = self.committed as f64 / self.elapsed.as_secs_f64().max(1e-9);
            format!(
                "scan complete: {} ({} frames committed in {:.1} s, {rate:.1} frames/s)",
                self.dir.display(),
                self.committed,
                self.elapsed.as_secs_f64()
            )
        } else {
            format!(
                "scan interrupted: {} ({} frames committed); continue with: rig scan --resume {}",
                self.dir.display(),
                self.committed,
                self.dir.display()
            )
        }
    }
}

/// An interrupted scan, locked and inspected before anything else happens to it.
struct Interrupted {
    dir: PathBuf,
    manifest: ScanManifest,
    committed: HashSet<(usize, FrameKind)>,
    lock: ScanLock,
}

/// A scan ready to capture: its folder, its plan, its writer and what is already committed.
struct Prepared {
    dir: PathBuf,
    plan: ScanPlan,
    writer: ScanWriter,
    committed: HashSet<(usize, FrameKind)>,
}

/// Captures (or resumes) the scan `request` asks for and returns where it stands. A stop
/// signal ends it early with the frame in flight committed and the scan resumable; an error
/// says whether a resume can help.
pub async fn run_scan(mut request: ScanRequest) -> Result<ScanSummary> {
    let started = Instant::now();
    request.validate()?;
    let config = load_found()?;
    fill_from_rig_toml(&mut request, config.as_ref());
    let interrupted = request
        .resume
        .as_deref()
        .map(lock_interrupted)
        .transpose()?;

    // A resume runs on the rig and at the frame size its scan.toml records.
    let (simulation, hardware, resolution) = match &interrupted {
        Some(scan) => (
            scan.manifest.simulation.clone(),
            scan.manifest.hardware.clone(),
            (scan.manifest.width, scan.manifest.height),
        ),
        None => match &request.rig {
            RigRequest::Simulated(simulated) => (
                Some(simulation_settings(&request)),
                None,
                simulated.resolution,
            ),
            // A real rig's frame size is its camera's, read once it is open.
            RigRequest::Hardware(devices) => (None, hardware_settings(devices)?, (0, 0)),
        },
    };
    let camera_config = config
        .as_ref()
        .map(|c| c.camera.clone())
        .unwrap_or_default();
    let grbl = rig::GrblOptions {
        resumed: interrupted.is_some(),
        assume_position_deg: request.grbl_assume_position_deg,
        ..rig::GrblOptions::default()
    };
    let session = start_session(
        simulation.as_ref(),
        hardware.as_ref(),
        resolution,
        &camera_config,
        grbl,
    )
    .await?;
    let rig = session.rig();

    let prepared = match interrupted {
        Some(scan) => reopen_interrupted(scan, &session, &rig)?,
        None => {
            let new = NewScan {
                request: &request,
                config: config.as_ref(),
                simulation: simulation.as_ref(),
                hardware: hardware.as_ref(),
                resolution,
            };
            new.create(&session, &rig)?
        }
    };
    capture_prepared(prepared, &rig, started).await
}

/// Fills what a real-rig request leaves out from rig.toml: the controller port, the camera and
/// the calibration. A simulated scan or a resume takes nothing from it (a resume reconnects to
/// the devices its scan.toml records).
fn fill_from_rig_toml(request: &mut ScanRequest, config: Option<&RigConfig>) {
    let Some(config) = config else { return };
    if request.resume.is_some() {
        return;
    }
    let calibration_capture = request.calibration_capture;
    let RigRequest::Hardware(devices) = &mut request.rig else {
        return;
    };
    if devices.port.is_none() {
        devices.port = config.controller.selector();
    }
    if devices.camera.is_none() {
        devices.camera = config.camera.device.clone();
    }
    // A calibration capture may be making that very file.
    if devices.calibration.is_none() && !calibration_capture {
        devices.calibration = config.calibration.clone();
    }
}

/// Locks the interrupted scan in `dir` (held to the end of the run) and inspects what it has.
fn lock_interrupted(dir: &Path) -> Result<Interrupted> {
    let cannot_resume = || format!("cannot resume {}", dir.display());
    // Locked before anything is inspected or moved.
    let lock = ScanLock::acquire(dir, "capture").with_context(cannot_resume)?;
    let inspection = prepare_resume(&lock).with_context(cannot_resume)?;
    Ok(Interrupted {
        dir: dir.to_path_buf(),
        manifest: read_manifest(dir)?,
        committed: inspection.committed,
        lock,
    })
}

/// The simulation a new simulated scan records: the request's, with as many LEDs as its plan
/// lights (the rig's usual 96 otherwise).
fn simulation_settings(request: &ScanRequest) -> SimulationSettings {
    let simulated = request.simulated().cloned().unwrap_or_default();
    SimulationSettings {
        mesh: simulated.mesh,
        material: simulated.material,
        fast: simulated.fast,
        camera_fps: simulated.camera_fps,
        leds: request.plan.lights.unwrap_or(DEFAULT_SIM_LEDS),
        target: simulated.target,
        ambient: simulated.ambient,
        led_drift: simulated.led_drift,
    }
}

/// The devices of a new real-rig scan: both the controller and the camera, or an error that
/// says which is missing. `None` when neither is named (no rig was chosen at all).
fn hardware_settings(devices: &HardwareRequest) -> Result<Option<HardwareSettings>> {
    match (&devices.port, &devices.camera) {
        (Some(port), Some(camera)) => Ok(Some(HardwareSettings {
            port: port.clone(),
            camera: camera.clone(),
            grbl_port: devices.grbl_port.clone(),
            camera_identity: None,
            led_count: None,
            controller_identity: None,
        })),
        (Some(_), None) => bail!(
            "a real rig needs a camera too: --camera DEVICE, or `[camera] device` in rig.toml"
        ),
        (None, Some(_)) => bail!(
            "a real rig needs its controller too: --port PORT, or `[controller] port` in rig.toml"
        ),
        (None, None) => Ok(None),
    }
}

/// Reopens an interrupted scan on `rig`: a real rig must be the camera (focus included) and
/// controller the scan was started with; the plan is the recorded one.
fn reopen_interrupted(scan: Interrupted, session: &Session, rig: &Rig) -> Result<Prepared> {
    let Interrupted {
        dir,
        manifest,
        committed,
        lock,
    } = scan;
    if let (Session::Hardware(_), Some(hardware)) = (session, &manifest.hardware) {
        let cannot_resume = || format!("cannot resume {}", dir.display());
        check_resume_focus(&dir, rig.camera.as_ref()).with_context(cannot_resume)?;
        hardware
            .check_same_camera(
                (manifest.width, manifest.height),
                rig.camera.identity().as_ref(),
                rig.camera.resolution(),
            )
            .with_context(cannot_resume)?;
        hardware
            .check_same_controller(rig.lights.as_ref(), &manifest.lights)
            .with_context(cannot_resume)?;
    }
    let plan = plan_from_manifest(&manifest)?;
    let writer = ScanWriter::reopen_locked(lock)?;
    println!(
        "resuming {} ({} frames already committed)",
        dir.display(),
        committed.len()
    );
    Ok(Prepared {
        dir,
        plan,
        writer,
        committed,
    })
}

/// A new scan being set up: the request and what was resolved from it.
struct NewScan<'a> {
    request: &'a ScanRequest,
    config: Option<&'a RigConfig>,
    simulation: Option<&'a SimulationSettings>,
    hardware: Option<&'a HardwareSettings>,
    resolution: (u32, u32),
}

impl NewScan<'_> {
    /// Plans the scan, then creates its folder with its manifest and calibration.
    fn create(&self, session: &Session, rig: &Rig) -> Result<Prepared> {
        let plan = self.plan(rig.lights.led_count())?;
        let object = self
            .request
            .object
            .as_deref()
            .context("a new scan needs an object name (--object NAME)")?;
        let now = SystemTime::now();
        let dir = match &self.request.scan_dir {
            Some(dir) => dir.clone(),
            None => {
                let store = resolve_store_root(self.request.store.as_deref(), self.config);
                unused_scan_dir(&store, object, now, |_| Ok(false))?
            }
        };
        let manifest = self.manifest(object, &plan, session, rig, now);
        let calibration = self.calibration(session, rig, now)?;
        let writer = ScanWriter::create(&dir, manifest, &calibration)?;
        println!("scanning into {}", dir.display());
        Ok(Prepared {
            dir,
            plan,
            writer,
            committed: HashSet::new(),
        })
    }

    /// The profile's plan for a rig of `led_count` LEDs, with the request's overrides.
    fn plan(&self, led_count: u16) -> Result<ScanPlan> {
        let request = self.request;
        let profile = match self.config {
            Some(config) => config.profile(&request.profile)?,
            None => load_profile(&request.profile, None)?,
        };
        let mut plan = profile.plan(led_count).with_context(|| {
            match self
                .config
                .filter(|c| c.profiles.contains_key(&request.profile))
            {
                Some(config) => format!("{}: profile {:?}", config.path.display(), request.profile),
                None => format!("profile {:?}", request.profile),
            }
        })?;
        let overrides = &request.plan;
        if let Some(views) = overrides.views {
            plan.views = (0..views)
                .map(|i| std::f64::consts::TAU * f64::from(i) / f64::from(views))
                .collect();
        }
        if let Some(angles) = &overrides.angles_deg {
            plan.views = angles.iter().map(|a| a.to_radians()).collect();
        }
        if let Some(n) = overrides.lights {
            plan.lights = (0..n).collect();
            // "The first light" follows the lights; an explicit LED stays.
            if profile.reference_led == ReferenceLed::default() {
                plan.reference_led = plan.lights.first().copied();
            }
            if let ExposurePlan::PerLight(list) = &plan.exposure
                && list.len() != plan.lights.len()
            {
                bail!(
                    "--lights {n} does not fit the profile's per-light exposures ({} entries)",
                    list.len()
                );
            }
        }
        if let Some(led) = overrides.reference_led {
            if led >= led_count {
                bail!(
                    "--reference-led {led}: the rig has LEDs 0–{}",
                    led_count.saturating_sub(1)
                );
            }
            plan.reference_led = Some(led);
        }
        // Calibration captures solve from their light frames alone.
        if overrides.no_reference_led || request.calibration_capture {
            plan.reference_led = None;
        }
        Ok(plan)
    }

    /// The new scan's scan.toml: the plan, the frame size, and the rig it runs on (a real
    /// rig's identities, name and gain recorded so a resume can check them).
    fn manifest(
        &self,
        object: &str,
        plan: &ScanPlan,
        session: &Session,
        rig: &Rig,
        now: SystemTime,
    ) -> ScanManifest {
        let frame_size = match session {
            Session::Simulated(_) => self.resolution,
            Session::Hardware(_) => rig.camera.resolution(),
        };
        let mut manifest = ScanManifest::for_plan(object, plan, frame_size, now);
        manifest.profile = self.request.profile.clone();
        manifest.rig = match self.simulation {
            Some(simulation) => format!("simulated ({} material)", simulation.material),
            None => "hardware".into(),
        };
        manifest.simulation = self.simulation.cloned();
        manifest.hardware = self.hardware.cloned().map(|mut hardware| {
            hardware.camera_identity = rig.camera.identity();
            hardware.led_count = Some(rig.lights.led_count());
            hardware.controller_identity = rig.lights.identity();
            hardware
        });
        if let Some(config) = self.config.filter(|_| self.hardware.is_some()) {
            if let Some(name) = &config.rig_name {
                manifest.rig = name.clone();
            }
            if let Some(gain) = config.camera.gain {
                manifest.gain = gain;
            }
        }
        manifest
    }

    /// The calibration the scan carries: the simulator's exact one, or the real rig's file
    /// (complete unless this capture is calibrating the rig), checked against the camera.
    fn calibration(
        &self,
        session: &Session,
        rig: &Rig,
        now: SystemTime,
    ) -> Result<calibration::file::CalibrationFile> {
        match session {
            Session::Simulated(sim) => Ok(sim.scene.calibration(&rfc3339(now))),
            Session::Hardware(_) => {
                let path = match &self.request.rig {
                    RigRequest::Hardware(devices) => devices.calibration.as_ref(),
                    RigRequest::Simulated(_) => None,
                }
                .context(
                    "a real rig needs --calibration FILE (its calibration.toml, at least its camera section); every scan keeps a copy",
                )?;
                let calibration = calibration::file::CalibrationFile::load(path)?;
                if !self.request.calibration_capture {
                    calibration.require_complete(path)?;
                }
                calibration_for_camera(calibration, path, rig.camera.as_ref())
            }
        }
    }
}

/// Captures what `prepared` still lacks and finishes the scan when every frame is in. An error
/// says whether a resume can help: only one that can pass says "it can be resumed" (the queue
/// retries on those words); a refusal says what to do first, so nothing retries it all night.
async fn capture_prepared(prepared: Prepared, rig: &Rig, started: Instant) -> Result<ScanSummary> {
    let Prepared {
        dir,
        plan,
        writer,
        committed: committed_before,
    } = prepared;
    let cancel = cancel_on_stop_signal()?;
    let progress = progress_bar(plan.frames().count() as u64);
    let resume_hint = || {
        format!(
            "scan stopped; it can be resumed: rig scan --resume {}",
            dir.display()
        )
    };
    let (outcome, committed, writer) = capture(
        rig,
        &plan,
        &committed_before,
        writer,
        cancel,
        progress.clone(),
    )
    .await
    .with_context(resume_hint)?;
    progress.finish_and_clear();
    let outcome = outcome.map_err(|error| {
        let hint = if error.retry_can_help() {
            resume_hint()
        } else {
            format!(
                "scan stopped by a refusal that retrying cannot fix; fix its cause, then continue with: rig scan --resume {}",
                dir.display()
            )
        };
        anyhow::Error::new(error).context(hint)
    })?;
    let complete = outcome == SequenceOutcome::Complete;
    if complete {
        writer.finish()?;
    }
    Ok(ScanSummary {
        dir,
        committed,
        complete,
        elapsed: started.elapsed(),
    })
}

/// The plan an interrupted scan recorded in its scan.toml.
fn plan_from_manifest(manifest: &ScanManifest) -> Result<ScanPlan> {
    let settings = manifest
        .plan
        .clone()
        .context("scan.toml has no [plan]; it was not written by rig scan")?;
    Ok(ScanPlan {
        views: manifest
            .view_angles_deg
            .iter()
            .map(|d| d.to_radians())
            .collect(),
        lights: manifest.lights.clone(),
        level: settings.level,
        exposure: settings.exposure,
        dark_frames: manifest.dark_frames,
        settle: Duration::from_millis(settings.settle_ms),
        discard_frames: settings.discard_frames,
        retries: settings.retries,
        hardware_trigger: settings.hardware_trigger,
        hdr_brackets: settings.hdr_brackets,
        reference_led: manifest.reference_led,
    })
}
