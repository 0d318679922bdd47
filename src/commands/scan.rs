//! `rig scan --object NAME`: the operator's main command. Captures every view × light (plus
//! dark frames) into a new scan folder of the store, or continues an interrupted one with
//! `--resume DIR`, recapturing only what is missing or damaged.
//!
//! Capture and persistence overlap: the sequencer hands frames to a bounded channel, and a
//! writer thread encodes them in parallel and commits them in order. A full channel makes the
//! sequencer wait; a frame is never dropped. Ctrl-C finishes the frame in flight, commits what
//! was captured and leaves a resumable scan; so do SIGTERM (a service manager or `kill`) and
//! SIGHUP (the terminal closed), so no stop short of SIGKILL leaves an LED lit.
//!
//! A scan holds its folder's lock ([`ScanLock`]) from before a resume looks at it until the
//! process ends, so a second capture or resume of the same folder fails at once.

use crate::config::{RigConfig, load_found, resolve_store_root};
use crate::profile::load_profile;
use crate::store::{
    FrameKind, HardwareSettings, ScanLock, ScanManifest, ScanWriter, SimulationSettings,
    check_name, folder_timestamp, prepare_resume, read_manifest, rfc3339,
};
use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use rig::Rig;
use rig::sequencer::{CapturedFrame, ScanPlan, SequenceOutcome, run_sequence};
use sim::material::Material;
use sim::synthetic::{ObjectSource, SyntheticScanConfig};
use sim::targets::{CalibrationScene, CalibrationTarget};
use sim::{CameraBehaviour, SimulateRig, SimulatedRig, SimulatedRigConfig};
use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::mpsc;

/// Frames in flight between capture and the writer: enough to ride out a slow fsync, few
/// enough that a crash loses little work (uncommitted frames are recaptured on resume).
const FRAME_QUEUE: usize = 8;
/// Frames the writer encodes in parallel before committing them in order.
const ENCODE_BATCH: usize = 4;
/// LEDs on the simulated rig unless --lights says otherwise (the rig's usual 96).
pub const DEFAULT_SIM_LEDS: u16 = 96;

/// Arguments of `rig scan`.
#[derive(Debug, Args)]
pub struct ScanArgs {
    /// What is on the turntable; names the scan folder (STORE/OBJECT/TIMESTAMP): letters,
    /// digits, `-`, `_` and `.` (not first).
    #[arg(long, required_unless_present = "resume", value_parser = parse_object_name)]
    pub object: Option<String>,
    /// Scan profile from rig.toml, or a built-in one (default, quick).
    #[arg(long, default_value = "default", value_parser = parse_profile_name)]
    pub profile: String,
    /// Use the simulated rig (controller firmware on a pty, rendering camera).
    #[arg(long)]
    pub sim: bool,
    /// With --sim: the object, an OBJ/PLY file or `demo`.
    #[arg(long, default_value = "demo", requires = "sim")]
    pub mesh: String,
    /// With --sim: material preset (diffuse, textured, glossy, anisotropic, mixed).
    #[arg(long, default_value = "diffuse", requires = "sim")]
    pub material: String,
    /// With --sim: frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "612x512", requires = "sim", value_parser = parse_resolution)]
    pub resolution: (u32, u32),
    /// With --sim: show a calibration target instead of the object: `board` (a chessboard
    /// standing on the turntable), `chrome-sphere` (a mirror ball off the axis, so turning the
    /// table moves it) or `matte-sphere` (a white ball on the axis). `rig calibrate` uses these.
    #[arg(long, requires = "sim", value_parser = SIM_TARGETS)]
    pub target: Option<String>,
    /// With --sim: a fast turntable and a zero-latency camera (tests, quick demos).
    #[arg(long, requires = "sim")]
    pub fast_sim: bool,
    /// With --sim: the virtual camera's frame rate (default 30, or unlimited with --fast-sim).
    #[arg(long, requires = "sim")]
    pub camera_fps: Option<f64>,
    /// Controller serial port (path or usb:SERIAL) of a real rig: its LEDs, and its turntable
    /// unless --grbl-port names a G-code turntable. Default: rig.toml's `[controller]`.
    // No `requires` between --port, --camera and --calibration: rig.toml may supply the rest.
    #[arg(long, conflicts_with = "sim")]
    pub port: Option<String>,
    /// Camera of a real rig. V4L2 (Linux): a device path (/dev/video0, /dev/v4l/by-id/…) or a
    /// part of its name. nokhwa (Windows, macOS; Linux too): nokhwa:INDEX or nokhwa:NAME, a part
    /// of the name nokhwa lists. GenICam (GigE Vision, USB3 Vision, through Aravis):
    /// aravis:ID, aravis:SERIAL or aravis:ADDRESS, or aravis: for the first one. Either way
    /// exposure and gain are set manually and verified.
    /// Default: rig.toml's `[camera] device`.
    #[arg(long, conflicts_with = "sim")]
    pub camera: Option<String>,
    /// A GRBL (G-code) turntable on this port instead of the controller's own.
    #[arg(long, conflicts_with = "sim")]
    pub grbl_port: Option<String>,
    /// With --resume on a GRBL table without homing switches: the operator's confirmation that
    /// the table now stands at this angle (degrees from its index mark; 0 = on the mark). Such a
    /// table cannot know where it stands after the interruption, so without this the resume is
    /// refused rather than offsetting every remaining view.
    #[arg(long, allow_hyphen_values = true)]
    pub grbl_assume_position_deg: Option<f64>,
    /// The rig's calibration.toml (copied into the scan); required with a real rig. Default:
    /// rig.toml's `calibration`.
    #[arg(long, conflicts_with = "sim")]
    pub calibration: Option<PathBuf>,
    /// The store root; the older spelling of the global --store (which `rig` puts here when
    /// this is absent). `None`: rig.toml's `store`, else ./scans.
    #[arg(long, hide = true)]
    pub out: Option<PathBuf>,
    /// Override the profile's number of views.
    #[arg(long, conflicts_with = "angles")]
    pub views: Option<u32>,
    /// Override the profile's views with these turntable angles, degrees (comma-separated).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub angles: Option<Vec<f64>>,
    /// Override the profile's lights: the first N LEDs.
    #[arg(long)]
    pub lights: Option<u16>,
    /// Override the profile's reference LED: this LED is lit again before and after every
    /// view's lights (frames ref-before.png, ref-after.png), which measures the LEDs' warm-up
    /// and drift through the scan for the priors to correct. Default: the profile's
    /// `reference_led` (the first light).
    #[arg(long, conflicts_with_all = ["resume", "no_reference_led"])]
    pub reference_led: Option<u16>,
    /// No reference frames (the LEDs' drift is then not measured by the scan).
    #[arg(long, conflicts_with = "resume")]
    pub no_reference_led: bool,
    /// With --sim: room light, radiance on every pixel whatever the LEDs do (fault injection;
    /// the dark frames show it). In photometric-stereo units: 0.7 is a lit white surface.
    #[arg(long, requires = "sim")]
    pub sim_ambient: Option<f32>,
    /// With --sim: LED warm-up and drift, START,END,FRAMES: every LED's output starts START
    /// off (0.08 = 8 % bright) and settles to END off (-0.04) over FRAMES lit frames.
    #[arg(
        long,
        requires = "sim",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub sim_led_drift: Option<Vec<f64>>,
    /// Continue the interrupted scan in this folder.
    #[arg(long, conflicts_with_all = ["object", "views", "angles", "lights"])]
    pub resume: Option<PathBuf>,
    /// Capture into exactly this new folder instead of ROOT/OBJECT/TIMESTAMP. `rig queue`
    /// names each scan's folder before starting it, so a crash at any moment leaves no scan
    /// folder the queue does not know of.
    #[arg(long, conflicts_with = "resume", hide = true)]
    pub scan_dir: Option<PathBuf>,
    /// Set by `rig calibrate` for its captures: the rig is being calibrated, so its
    /// calibration file may lack the sections being measured (or be absent).
    #[arg(skip)]
    pub calibration_capture: bool,
}

/// The calibration targets the simulated rig can show (`--target`).
pub const SIM_TARGETS: [&str; 3] = ["board", "chrome-sphere", "matte-sphere"];

/// The simulated calibration target called `name`, placed for `rig`.
pub fn sim_target(name: &str, rig: &sim::scene::RigGeometry) -> Result<CalibrationTarget> {
    Ok(match name {
        "board" => CalibrationTarget::board_on_turntable(rig),
        "chrome-sphere" => CalibrationTarget::chrome_sphere_on_turntable(rig),
        "matte-sphere" => CalibrationTarget::matte_sphere(rig),
        _ => bail!(
            "unknown calibration target {name:?}; choose one of {}",
            SIM_TARGETS.join(", ")
        ),
    })
}

/// `--object`: a name that is one plain folder name of the store ([`check_name`]), so
/// `--object ../x` is refused before anything is created.
fn parse_object_name(text: &str) -> Result<String, String> {
    check_name("object", text)
        .map(|()| text.to_string())
        .map_err(|e| e.to_string())
}

/// `--profile`: the same rule as object names (a profile name is recorded in scan.toml).
fn parse_profile_name(text: &str) -> Result<String, String> {
    check_name("profile", text)
        .map(|()| text.to_string())
        .map_err(|e| e.to_string())
}

pub fn parse_resolution(text: &str) -> Result<(u32, u32), String> {
    let (w, h) = text
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u32>()
            .map_err(|_| format!("{text:?} is not WIDTHxHEIGHT"))
    };
    let (w, h) = (parse(w)?, parse(h)?);
    if w < 8 || h < 8 {
        return Err(format!("{text}: frames must be at least 8×8"));
    }
    Ok((w, h))
}

/// What `rig scan` did.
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

/// Runs `rig scan`.
pub async fn run(args: ScanArgs) -> Result<()> {
    let summary = scan(args).await?;
    let rate = summary.committed as f64 / summary.elapsed.as_secs_f64().max(1e-9);
    // Written, not println!: after SIGHUP the terminal may be gone, and the scan is already
    // safe on disk, so a lost summary line is no reason to panic.
    let mut out = std::io::stdout();
    let _ = if summary.complete {
        writeln!(
            out,
            "scan complete: {} ({} frames committed in {:.1} s, {rate:.1} frames/s)",
            summary.dir.display(),
            summary.committed,
            summary.elapsed.as_secs_f64()
        )
    } else {
        writeln!(
            out,
            "scan interrupted: {} ({} frames committed); continue with: rig scan --resume {}",
            summary.dir.display(),
            summary.committed,
            summary.dir.display()
        )
    };
    Ok(())
}

/// Captures (or resumes) a scan and returns where it stands.
pub async fn scan(mut args: ScanArgs) -> Result<ScanSummary> {
    let started = Instant::now();
    let config = load_found()?;
    apply_rig_toml(&mut args, config.as_ref());
    // Callers that build ScanArgs themselves skip clap's checks; the names become folders.
    if args.resume.is_none() {
        if let Some(object) = &args.object {
            check_name("object", object)?;
        }
        check_name("profile", &args.profile)?;
    }
    let resumed = match &args.resume {
        Some(dir) => {
            let cannot_resume = || format!("cannot resume {}", dir.display());
            // Locked before anything is inspected or moved, and held to the end of the scan.
            let lock = ScanLock::acquire(dir, "capture").with_context(cannot_resume)?;
            let inspection = prepare_resume(&lock).with_context(cannot_resume)?;
            Some((dir.clone(), read_manifest(dir)?, inspection.committed, lock))
        }
        None => None,
    };
    let simulation = match &resumed {
        Some((_, manifest, _, _)) => manifest.simulation.clone(),
        None if args.sim => Some(SimulationSettings {
            mesh: args.mesh.clone(),
            material: args.material.clone(),
            fast: args.fast_sim,
            camera_fps: args.camera_fps,
            leds: args.lights.unwrap_or(DEFAULT_SIM_LEDS),
            target: args.target.clone(),
            ambient: args.sim_ambient,
            led_drift: match args.sim_led_drift.as_deref() {
                None => None,
                Some(&[start, end, frames])
                    if [start, end].iter().all(|v| v.is_finite() && v.abs() < 1.0)
                        && frames.is_finite()
                        && frames > 0.0 =>
                {
                    Some([start, end, frames])
                }
                Some(other) => bail!(
                    "--sim-led-drift {other:?}: give START,END,FRAMES, START and END relative \
                     output errors between -1 and 1, FRAMES a positive count"
                ),
            },
        }),
        None => None,
    };
    let hardware = match &resumed {
        Some((_, manifest, _, _)) => manifest.hardware.clone(),
        None => match (&args.port, &args.camera) {
            (Some(port), Some(camera)) => Some(HardwareSettings {
                port: port.clone(),
                camera: camera.clone(),
                grbl_port: args.grbl_port.clone(),
                camera_identity: None,
                led_count: None,
                controller_identity: None,
            }),
            _ => None,
        },
    };
    let resolution = resumed
        .as_ref()
        .map_or(args.resolution, |(_, m, _, _)| (m.width, m.height));
    let session = match (&simulation, &hardware) {
        (Some(simulation), _) => {
            let config = simulated_rig_config(simulation, resolution)?;
            let rig = match &simulation.target {
                Some(name) => {
                    let target = sim_target(name, &config.scene.rig_geometry())?;
                    let scene = CalibrationScene::from_config(&config.scene, target);
                    SimulatedRig::with_source(config, Arc::new(scene)).await
                }
                None => Rig::simulated(config).await,
            };
            Session::Simulated(rig.context("starting the simulated rig")?)
        }
        (None, Some(hardware)) => {
            let camera = config
                .as_ref()
                .map(|c| c.camera.clone())
                .unwrap_or_default();
            let grbl = rig::GrblOptions {
                resumed: resumed.is_some(),
                assume_position_deg: args.grbl_assume_position_deg,
                ..rig::GrblOptions::default()
            };
            Session::Hardware(connect_hardware(hardware, &camera, grbl).await?)
        }
        (None, None) => match (&args.port, &args.camera) {
            (Some(_), None) => bail!(
                "a real rig needs a camera too: --camera DEVICE, or `[camera] device` in rig.toml"
            ),
            (None, Some(_)) => bail!(
                "a real rig needs its controller too: --port PORT, or `[controller] port` in rig.toml"
            ),
            _ => bail!(
                "say which rig: --sim, or --port and --camera for a real one (or set them in rig.toml)"
            ),
        },
    };
    let rig = session.rig();

    let (dir, plan, writer, committed_before) = match resumed {
        Some((dir, manifest, committed, lock)) => {
            if let (Session::Hardware(_), Some(hardware)) = (&session, &manifest.hardware) {
                check_resume_focus(&dir, rig.camera.as_ref())
                    .with_context(|| format!("cannot resume {}", dir.display()))?;
                hardware
                    .check_same_camera(
                        (manifest.width, manifest.height),
                        rig.camera.identity().as_ref(),
                        rig.camera.resolution(),
                    )
                    .with_context(|| format!("cannot resume {}", dir.display()))?;
                hardware
                    .check_same_controller(rig.lights.as_ref(), &manifest.lights)
                    .with_context(|| format!("cannot resume {}", dir.display()))?;
            }
            let plan = plan_from_manifest(&manifest)?;
            let writer = ScanWriter::reopen_locked(lock)?;
            println!(
                "resuming {} ({} frames already committed)",
                dir.display(),
                committed.len()
            );
            (dir, plan, writer, committed)
        }
        None => {
            // A resumed scan follows its own recorded plan; only a new one reads the profile.
            let profile = match &config {
                Some(config) => config.profile(&args.profile)?,
                None => load_profile(&args.profile, None)?,
            };
            let mut plan = profile.plan(rig.lights.led_count()).with_context(|| {
                match config
                    .as_ref()
                    .filter(|c| c.profiles.contains_key(&args.profile))
                {
                    Some(config) => {
                        format!("{}: profile {:?}", config.path.display(), args.profile)
                    }
                    None => format!("profile {:?}", args.profile),
                }
            })?;
            if let Some(views) = args.views {
                if views == 0 {
                    bail!("--views must be at least 1");
                }
                plan.views = (0..views)
                    .map(|i| std::f64::consts::TAU * i as f64 / views as f64)
                    .collect();
            }
            if let Some(angles) = &args.angles {
                if angles.is_empty() || angles.iter().any(|a| !a.is_finite()) {
                    bail!("--angles needs one or more angles in degrees, e.g. --angles 0,90,180");
                }
                plan.views = angles.iter().map(|a| a.to_radians()).collect();
            }
            if let Some(n) = args.lights {
                plan.lights = (0..n).collect();
                // "The first light" follows the lights; an explicit LED stays.
                if profile.reference_led == crate::profile::ReferenceLed::default() {
                    plan.reference_led = plan.lights.first().copied();
                }
                if let rig::sequencer::ExposurePlan::PerLight(list) = &plan.exposure
                    && list.len() != plan.lights.len()
                {
                    bail!(
                        "--lights {n} does not fit the profile's per-light exposures ({} entries)",
                        list.len()
                    );
                }
            }
            if let Some(led) = args.reference_led {
                if led >= rig.lights.led_count() {
                    bail!(
                        "--reference-led {led}: the rig has LEDs 0–{}",
                        rig.lights.led_count().saturating_sub(1)
                    );
                }
                plan.reference_led = Some(led);
            }
            // Calibration captures solve from their light frames alone.
            if args.no_reference_led || args.calibration_capture {
                plan.reference_led = None;
            }
            let object = args.object.clone().context("--object names the scan")?;
            let now = SystemTime::now();
            let dir = match &args.scan_dir {
                Some(dir) => dir.clone(),
                None => {
                    let store = resolve_store_root(args.out.as_deref(), config.as_ref());
                    unique_scan_dir(&store, &object, now)
                }
            };
            let frame_size = match &session {
                Session::Simulated(_) => resolution,
                Session::Hardware(_) => rig.camera.resolution(),
            };
            let mut manifest = manifest_for(
                &object,
                &args.profile,
                &plan,
                frame_size,
                simulation.as_ref(),
                now,
            );
            manifest.hardware = hardware.clone().map(|mut hardware| {
                hardware.camera_identity = rig.camera.identity();
                hardware.led_count = Some(rig.lights.led_count());
                hardware.controller_identity = rig.lights.identity();
                hardware
            });
            if let Some(config) = config.as_ref().filter(|_| hardware.is_some()) {
                if let Some(name) = &config.rig_name {
                    manifest.rig = name.clone();
                }
                if let Some(gain) = config.camera.gain {
                    manifest.gain = gain;
                }
            }
            let calibration = match &session {
                Session::Simulated(sim) => sim.scene.calibration(&rfc3339(now)),
                Session::Hardware(_) => {
                    let path = args.calibration.as_ref().context(
                        "a real rig needs --calibration FILE (its calibration.toml, at least its camera section); every scan keeps a copy",
                    )?;
                    let calibration = calibration::file::CalibrationFile::load(path)?;
                    if !args.calibration_capture {
                        calibration.require_complete(path)?;
                    }
                    calibration_for_camera(calibration, path, rig.camera.as_ref())?
                }
            };
            let writer = ScanWriter::create(&dir, manifest, &calibration)?;
            println!("scanning into {}", dir.display());
            (dir, plan, writer, HashSet::new())
        }
    };

    let cancel = Arc::new(AtomicBool::new(false));
    let on_signal = Arc::clone(&cancel);
    // Registered here, before the first frame, rather than inside the task: a signal between
    // spawning and the task's first poll would otherwise take the default action (exit).
    let stop = stop_signals()?;
    tokio::spawn(async move {
        let signal = stop.await;
        on_signal.store(true, Ordering::SeqCst);
        // After SIGHUP the terminal may be gone: a failed write must not stop anything.
        let _ = writeln!(
            std::io::stderr(),
            "interrupted ({signal}): finishing the frame in flight"
        );
    });

    let progress = progress_bar(plan.frames().count() as u64);
    let resume_hint = || {
        format!(
            "scan stopped; it can be resumed: rig scan --resume {}",
            dir.display()
        )
    };
    let (outcome, committed, writer) = capture(
        &rig,
        &plan,
        &committed_before,
        writer,
        cancel,
        progress.clone(),
    )
    .await
    .with_context(resume_hint)?;
    progress.finish_and_clear();
    // Only an error that can pass says "it can be resumed" (the queue retries on those words);
    // a refusal says what to do first, so nothing retries it all night.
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

/// A future that resolves, with the signal's name, at the first SIGINT (Ctrl-C), SIGTERM or
/// SIGHUP: every polite stop ends a scan the same way, its frame in flight committed, its LEDs
/// off and the scan resumable. Elsewhere only Ctrl-C.
#[cfg(unix)]
fn stop_signals() -> Result<impl std::future::Future<Output = &'static str>> {
    use tokio::signal::unix::{SignalKind, signal};
    let listen = |kind: SignalKind, name: &str| {
        signal(kind).with_context(|| format!("cannot listen for {name}"))
    };
    let mut interrupt = listen(SignalKind::interrupt(), "SIGINT")?;
    let mut terminate = listen(SignalKind::terminate(), "SIGTERM")?;
    let mut hangup = listen(SignalKind::hangup(), "SIGHUP")?;
    Ok(async move {
        tokio::select! {
            _ = interrupt.recv() => "SIGINT",
            _ = terminate.recv() => "SIGTERM",
            _ = hangup.recv() => "SIGHUP",
        }
    })
}

/// Ctrl-C only, where there are no Unix signals.
#[cfg(not(unix))]
fn stop_signals() -> Result<impl std::future::Future<Output = &'static str>> {
    Ok(async {
        match tokio::signal::ctrl_c().await {
            Ok(()) => "Ctrl-C",
            // No way to listen: never resolve, as before when ctrl_c failed.
            Err(_) => std::future::pending().await,
        }
    })
}

/// What keeps a rig alive for the scan: the simulated rig, or the hardware connections.
enum Session {
    Simulated(sim::SimulatedRig),
    Hardware(Rig),
}

impl Session {
    fn rig(&self) -> Rig {
        match self {
            Session::Simulated(sim) => sim.rig.clone(),
            Session::Hardware(rig) => rig.clone(),
        }
    }
}

/// Connects the controller (LEDs, and the turntable unless a GRBL one is named) and the camera.
async fn connect_hardware(
    hardware: &HardwareSettings,
    camera: &crate::config::CameraConfig,
    grbl_options: rig::GrblOptions,
) -> Result<Rig> {
    let port: rig::PortSelector = hardware.port.parse().unwrap_or_else(|never| match never {});
    let controller = Arc::new(
        rig::SerialController::connect(port, rig::ControllerOptions::default())
            .await
            .with_context(|| format!("no rig controller on {}", hardware.port))?,
    );
    let turntable: Arc<dyn rig::Turntable> = match &hardware.grbl_port {
        Some(grbl) => {
            let selector: rig::PortSelector = grbl.parse().unwrap_or_else(|never| match never {});
            Arc::new(
                rig::GrblTurntable::connect(selector, grbl_options)
                    .await
                    .with_context(|| format!("no GRBL turntable on {grbl}"))?,
            )
        }
        None => controller.clone(),
    };
    Ok(Rig {
        turntable,
        lights: controller,
        camera: open_camera(&hardware.camera, camera).await?,
    })
}

/// Opens the camera `--camera` names: `aravis:ID` through Aravis, `nokhwa:INDEX|NAME` through
/// nokhwa, anything else through V4L2; with rig.toml's `[camera]` exposure and gain where it
/// sets them. A backend not in this build (its cargo feature off) is refused by name.
async fn open_camera(
    spec: &str,
    settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    let context = || format!("cannot use camera {spec}");
    // Unused in a build with neither backend below.
    let _ = &context;
    if spec.starts_with("aravis:") {
        #[cfg(feature = "aravis")]
        {
            let mut options = rig::aravis::AravisOptions::default();
            options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
            options.gain = settings.gain.unwrap_or(options.gain);
            options.hardware_trigger =
                settings
                    .trigger_line
                    .as_ref()
                    .map(|line| rig::aravis::HardwareTrigger {
                        source: line.clone(),
                        ..Default::default()
                    });
            return Ok(Arc::new(
                rig::aravis::AravisCamera::open(spec, options)
                    .await
                    .with_context(context)?,
            ));
        }
        #[cfg(not(feature = "aravis"))]
        bail!("camera {spec}: this build has no Aravis backend (cargo feature `aravis`)");
    }
    if spec.starts_with("nokhwa:") {
        #[cfg(feature = "nokhwa")]
        if let Some(selector) = rig::nokhwa_camera::NokhwaSelector::from_spec(spec) {
            let mut options = rig::nokhwa_camera::NokhwaOptions::default();
            options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
            options.gain = settings.gain.unwrap_or(options.gain);
            return Ok(Arc::new(
                rig::nokhwa_camera::NokhwaCamera::open(&selector, options)
                    .await
                    .with_context(context)?,
            ));
        }
        #[cfg(not(feature = "nokhwa"))]
        bail!("camera {spec}: this build has no nokhwa backend (cargo feature `nokhwa`)");
    }
    open_v4l2(spec, settings).await
}

/// Opens a V4L2 camera (any `--camera` that names no other backend).
#[cfg(all(target_os = "linux", feature = "v4l2"))]
async fn open_v4l2(
    spec: &str,
    settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    let mut options = rig::v4l2::V4l2Options::default();
    options.exposure_us = settings.exposure_us.unwrap_or(options.exposure_us);
    options.gain = settings.gain.unwrap_or(options.gain);
    Ok(Arc::new(
        rig::v4l2::V4l2Camera::open(spec, options)
            .await
            .with_context(|| format!("cannot use camera {spec}"))?,
    ))
}

/// Without the V4L2 backend, a camera that names no other backend cannot be opened.
#[cfg(not(all(target_os = "linux", feature = "v4l2")))]
async fn open_v4l2(
    spec: &str,
    _settings: &crate::config::CameraConfig,
) -> Result<Arc<dyn rig::Camera>> {
    bail!(
        "camera {spec}: this build has no V4L2 backend (Linux, cargo feature `v4l2`); name a camera as aravis:ID or nokhwa:INDEX"
    )
}

/// The calibration a new scan on `camera` carries (from `path`): refused when the camera is
/// focused elsewhere than the intrinsics were calibrated at. Where the file records no focus
/// and the camera reports one, the scan's copy records it beside the intrinsics, so a resume
/// at another focus is refused.
pub fn calibration_for_camera(
    mut calibration: calibration::file::CalibrationFile,
    path: &Path,
    camera: &dyn rig::Camera,
) -> Result<calibration::file::CalibrationFile> {
    let focus = camera.identity().and_then(|identity| identity.focus);
    calibration.check_focus(path, &camera.describe(), focus)?;
    if calibration.camera.focus.is_none()
        && let Some(focus) = focus
    {
        eprintln!(
            "note: {} records no focus for its intrinsics; the scan records the camera's ({focus}) \
             (rig calibrate intrinsics --focus {focus} records it in the file)",
            path.display()
        );
        calibration.camera.focus = Some(focus);
    }
    Ok(calibration)
}

/// Refuses to resume the scan in `dir` on `camera` when the camera is focused elsewhere than
/// the intrinsics of the scan's own `calibration.toml` were calibrated at.
pub fn check_resume_focus(dir: &Path, camera: &dyn rig::Camera) -> Result<()> {
    let path = dir.join(reconstruction::scan::CALIBRATION);
    let calibration = calibration::file::CalibrationFile::load(&path)?;
    let focus = camera.identity().and_then(|identity| identity.focus);
    calibration.check_focus(&path, &camera.describe(), focus)?;
    Ok(())
}

/// Fills what the command line left out of a real-rig scan from rig.toml: the controller port,
/// the camera and the calibration. A simulated scan or a resume takes nothing from it (a
/// resume reconnects to the devices its scan.toml records).
fn apply_rig_toml(args: &mut ScanArgs, config: Option<&RigConfig>) {
    let Some(config) = config else { return };
    if args.sim || args.resume.is_some() {
        return;
    }
    if args.port.is_none() {
        args.port = config.controller.selector();
    }
    if args.camera.is_none() {
        args.camera = config.camera.device.clone();
    }
    // A calibration capture may be making that very file.
    if args.calibration.is_none() && !args.calibration_capture {
        args.calibration = config.calibration.clone();
    }
}

pub fn simulated_rig_config(
    simulation: &SimulationSettings,
    (width, height): (u32, u32),
) -> Result<SimulatedRigConfig> {
    let material = Material::preset(&simulation.material).with_context(|| {
        format!(
            "unknown material {:?}; choose one of {}",
            simulation.material,
            Material::PRESETS.join(", ")
        )
    })?;
    let object = if simulation.mesh == "demo" {
        ObjectSource::Demo
    } else {
        let path = PathBuf::from(&simulation.mesh);
        if !path.exists() {
            bail!("mesh file {} does not exist", path.display());
        }
        ObjectSource::Mesh(path)
    };
    let mut config = SimulatedRigConfig {
        scene: SyntheticScanConfig {
            object,
            material,
            lights: simulation.leds as usize,
            width,
            height,
            ambient: simulation.ambient.unwrap_or(0.0),
            ..SyntheticScanConfig::default()
        },
        ..SimulatedRigConfig::default()
    };
    config.camera.led_drift = simulation
        .led_drift
        .map(|[start, end, frames]| sim::LedDrift { start, end, frames });
    if simulation.fast {
        let firmware = &mut config.controller.controller;
        firmware.max_speed_steps_per_s = 400_000;
        firmware.accel_steps_per_s2 = 4_000_000;
        config.camera = CameraBehaviour {
            frame_interval: None,
            ..config.camera
        };
    }
    if let Some(fps) = simulation.camera_fps {
        if !(fps > 0.0 && fps <= 10_000.0) {
            bail!("--camera-fps {fps} is not a frame rate between 0 and 10000");
        }
        config.camera.frame_interval = Some(Duration::from_secs_f64(1.0 / fps));
    }
    Ok(config)
}

fn manifest_for(
    object: &str,
    profile: &str,
    plan: &ScanPlan,
    frame_size: (u32, u32),
    simulation: Option<&SimulationSettings>,
    now: SystemTime,
) -> ScanManifest {
    let mut manifest = ScanManifest::for_plan(object, plan, frame_size, now);
    manifest.profile = profile.to_string();
    manifest.rig = match simulation {
        Some(simulation) => format!("simulated ({} material)", simulation.material),
        None => "hardware".into(),
    };
    manifest.simulation = simulation.cloned();
    manifest
}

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

/// `<root>/<object>/<timestamp>`, with a suffix if a scan started within the same second.
fn unique_scan_dir(root: &Path, object: &str, now: SystemTime) -> PathBuf {
    let base = root.join(object).join(folder_timestamp(now));
    let mut candidate = base.clone();
    let mut n = 2;
    while candidate.exists() {
        candidate = PathBuf::from(format!("{}-{n}", base.display()));
        n += 1;
    }
    candidate
}

/// Runs the capture sequence on `rig` into `writer`: the sequencer feeds a bounded queue, a
/// writer thread encodes and commits. Returns how the sequence ended, the frames committed and
/// the writer (to finish the scan with).
pub async fn capture(
    rig: &Rig,
    plan: &ScanPlan,
    committed_before: &HashSet<(usize, FrameKind)>,
    mut writer: ScanWriter,
    cancel: Arc<AtomicBool>,
    progress: ProgressBar,
) -> Result<(
    Result<SequenceOutcome, rig::sequencer::SequenceError>,
    usize,
    ScanWriter,
)> {
    let (tx, rx) = mpsc::channel::<CapturedFrame>(FRAME_QUEUE);
    let persist = std::thread::Builder::new()
        .name("scan-writer".into())
        .spawn(move || persist_frames(rx, &mut writer).map(|n| (n, writer)))
        .context("cannot start the writer thread")?;
    let outcome = run_sequence(
        rig,
        plan,
        committed_before,
        tx,
        cancel,
        Box::new(move |done, total| {
            progress.set_length(total as u64);
            progress.set_position(done as u64);
        }),
    )
    .await;
    let persisted = tokio::task::spawn_blocking(move || persist.join())
        .await
        .context("waiting for the writer thread")?
        .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
    let (committed, writer) = persisted.context("writing frames")?;
    Ok((outcome, committed, writer))
}

fn progress_bar(total: u64) -> ProgressBar {
    ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} frames {per_sec} ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    )
}

/// The writer thread: takes frames off the queue, encodes a batch in parallel, commits them in
/// capture order. Returns the number committed; stops at the first failure (the sequencer then
/// sees the queue closed and stops too).
fn persist_frames(mut rx: mpsc::Receiver<CapturedFrame>, writer: &mut ScanWriter) -> Result<usize> {
    let mut committed = 0;
    while let Some(first) = rx.blocking_recv() {
        let mut batch = vec![first];
        while batch.len() < ENCODE_BATCH {
            match rx.try_recv() {
                Ok(frame) => batch.push(frame),
                Err(_) => break,
            }
        }
        let encoded: Vec<Result<Vec<u8>, formats::png16::PngError>> = batch
            .par_iter()
            .map(|c| {
                formats::png16::encode_png16_channels(
                    c.frame.width,
                    c.frame.height,
                    c.frame.channels,
                    &c.frame.data,
                )
            })
            .collect();
        for (captured, png) in batch.iter().zip(encoded) {
            let png = png
                .with_context(|| format!("encoding view {} {:?}", captured.view, captured.kind))?;
            writer.commit_retaken(
                captured.view,
                captured.kind,
                &png,
                captured.frame.exposure_us,
                captured.captured_at,
                captured.retakes,
            )?;
            committed += 1;
            if let FrameKind::Light(_) = captured.kind {
                tracing::debug!(view = captured.view, kind = ?captured.kind, "frame committed");
            }
        }
    }
    Ok(committed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use calibration::file::{CalibrationFile, CameraCalibration, FORMAT_VERSION};
    use rig::HardwareError;
    use rig::camera::{CameraIdentity, Frame};
    use std::future::Future;
    use std::pin::Pin;

    type Answer<'a, T> = Pin<Box<dyn Future<Output = Result<T, HardwareError>> + Send + 'a>>;

    /// A V4L2-like camera behind the trait whose identity reports a focus; it is never asked
    /// for a frame here. (Written out by hand: this crate does not depend on async-trait.)
    struct FocusedCamera(Option<i64>);

    impl rig::Camera for FocusedCamera {
        fn describe(&self) -> String {
            "stand-in /dev/video-test".into()
        }
        fn resolution(&self) -> (u32, u32) {
            (4, 3)
        }
        fn set_exposure_us<'life0, 'async_trait>(
            &'life0 self,
            exposure_us: u32,
        ) -> Answer<'async_trait, u32>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move { Ok(exposure_us) })
        }
        fn set_gain<'life0, 'async_trait>(&'life0 self, gain: f32) -> Answer<'async_trait, f32>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move { Ok(gain) })
        }
        fn capture<'life0, 'async_trait>(&'life0 self) -> Answer<'async_trait, Frame>
        where
            'life0: 'async_trait,
            Self: 'async_trait,
        {
            Box::pin(async move {
                Err(HardwareError::Unsupported {
                    device: "stand-in".into(),
                    capability: "frames",
                })
            })
        }
        fn identity(&self) -> Option<CameraIdentity> {
            Some(CameraIdentity {
                backend: "v4l2".into(),
                vendor: "Test".into(),
                model: "Focus".into(),
                serial: "usb-1".into(),
                focus: self.0,
            })
        }
    }

    fn intrinsics_at(focus: Option<i64>) -> CalibrationFile {
        CalibrationFile {
            format_version: FORMAT_VERSION,
            software: "test".into(),
            created: rfc3339(SystemTime::now()),
            source: "test".into(),
            units: "mm".into(),
            camera: CameraCalibration {
                model: calibration::CameraModel::pinhole(4, 3, 1.0),
                rms_px: Some(0.1),
                focus,
            },
            turntable: None,
            lights: None,
            radiometry: None,
            history: Vec::new(),
        }
    }

    #[test]
    fn a_scan_at_another_focus_than_the_intrinsics_is_refused_naming_both() {
        let path = Path::new("lab/calibration.toml");
        let err = calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(Some(80)))
            .unwrap_err();
        let message = format!("{err:#}");
        assert!(
            message.contains("calibrated at focus 120")
                && message.contains("at focus 80")
                && message.contains("lab/calibration.toml")
                && message.contains("/dev/video-test"),
            "{message}"
        );
        let same =
            calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(Some(120)));
        assert_eq!(same.unwrap().camera.focus, Some(120));
        // A lens without a focus control reports none: nothing to compare.
        calibration_for_camera(intrinsics_at(Some(120)), path, &FocusedCamera(None)).unwrap();
    }

    #[test]
    fn a_scan_records_the_camera_focus_beside_unfocused_intrinsics_and_its_resume_checks_it() {
        let dir = std::env::temp_dir().join(format!("rig-scan-focus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = Path::new("lab/calibration.toml");
        let carried =
            calibration_for_camera(intrinsics_at(None), path, &FocusedCamera(Some(120))).unwrap();
        assert_eq!(carried.camera.focus, Some(120));
        let plan = ScanPlan {
            views: vec![0.0],
            lights: vec![0],
            level: 100,
            exposure: rig::sequencer::ExposurePlan::Fixed(1000),
            settle: Duration::ZERO,
            dark_frames: false,
            discard_frames: 0,
            retries: 0,
            hardware_trigger: false,
            hdr_brackets: Vec::new(),
            reference_led: None,
        };
        let manifest = ScanManifest::for_plan("focus", &plan, (4, 3), SystemTime::now());
        ScanWriter::create(&dir, manifest, &carried).unwrap();
        let written = CalibrationFile::load(&dir.join(reconstruction::scan::CALIBRATION)).unwrap();
        assert_eq!(
            written.camera.focus,
            Some(120),
            "the scan's copy records the focus"
        );

        check_resume_focus(&dir, &FocusedCamera(Some(120))).unwrap();
        let message = format!(
            "{:#}",
            check_resume_focus(&dir, &FocusedCamera(Some(95))).unwrap_err()
        );
        assert!(
            message.contains("calibrated at focus 120") && message.contains("at focus 95"),
            "{message}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
