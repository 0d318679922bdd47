//! `rig sim …`: the simulated rig.
//!
//! - `rig sim controller` runs the controller firmware on a pseudo-terminal and prints its
//!   port, so a person (or another program) can drive it with `rig controller --port …`.
//! - `rig sim exercise` starts one and drives it, through the real serial driver, through a
//!   scan's motion and lighting sequence, then checks the firmware's own log that every command
//!   ran exactly once.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use firmware_protocol::{ControllerConfig, Request};
use rig::{ControllerOptions, LightArray, SerialController, Turntable, angle_to_steps};
use sim::{FaultInjection, SimController, SimControllerConfig};
use std::f64::consts::TAU;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `rig sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Which part of the simulated rig.
    #[command(subcommand)]
    pub command: SimCommand,
}

/// The simulated-rig subcommands.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Run the simulated controller firmware on a pseudo-terminal until Ctrl-C; prints the
    /// port to pass to `rig controller --port`.
    Controller(SimControllerArgs),
    /// Drive a simulated rig through a scan's motion and lighting sequence with the real
    /// serial driver, and verify that every command ran exactly once.
    Exercise(ExerciseArgs),
    /// Render a synthetic scan with exact ground truth (mask, normals, depth, mesh,
    /// calibration), in the scan-store or the DiLiGenT-MV layout.
    Render(super::render::RenderArgs),
}

/// The simulated firmware's settings and line faults.
#[derive(Debug, Clone, Args)]
pub struct FirmwareArgs {
    /// LEDs on the simulated light array.
    #[arg(long, default_value_t = 96)]
    pub leds: u16,
    /// Motor steps per turntable revolution.
    #[arg(long, default_value_t = 32_000)]
    pub steps_per_rev: u32,
    /// Cruise speed, steps per second.
    #[arg(long, default_value_t = 4_000)]
    pub speed: u32,
    /// Acceleration, steps per second squared.
    #[arg(long, default_value_t = 8_000)]
    pub accel: u32,
    /// LEDs go off after this long without host traffic, milliseconds.
    #[arg(long, default_value_t = 30_000)]
    pub safety_timeout_ms: u32,
    /// Simulate a controller without a camera trigger line.
    #[arg(long)]
    pub no_trigger: bool,
    /// Probability that a byte on the line is corrupted (both directions), e.g. 0.01.
    #[arg(long, default_value_t = 0.0)]
    pub corrupt: f64,
    /// Probability that a byte on the line is lost (both directions).
    #[arg(long, default_value_t = 0.0)]
    pub drop: f64,
    /// Extra delay before each reply, milliseconds.
    #[arg(long, default_value_t = 0)]
    pub reply_delay_ms: u64,
    /// Seed of the fault generator.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

impl FirmwareArgs {
    fn config(&self, link_dir: Option<PathBuf>) -> Result<SimControllerConfig> {
        for (name, rate) in [("--corrupt", self.corrupt), ("--drop", self.drop)] {
            if !(0.0..=1.0).contains(&rate) {
                bail!("{name} {rate} is not a probability between 0 and 1");
            }
        }
        if self.leds == 0 || self.leds as usize > firmware_protocol::MAX_LEDS {
            bail!(
                "--leds {} is outside 1–{}",
                self.leds,
                firmware_protocol::MAX_LEDS
            );
        }
        if self.steps_per_rev == 0 || self.speed == 0 || self.accel == 0 {
            bail!("--steps-per-rev, --speed and --accel must be positive");
        }
        Ok(SimControllerConfig {
            controller: ControllerConfig {
                led_count: self.leds,
                steps_per_rev: self.steps_per_rev,
                max_speed_steps_per_s: self.speed,
                accel_steps_per_s2: self.accel,
                safety_timeout_ms: self.safety_timeout_ms,
                has_trigger: !self.no_trigger,
                position_limit_steps: self.steps_per_rev.saturating_mul(4).min(i32::MAX as u32)
                    as i32,
                ..ControllerConfig::default()
            },
            faults: FaultInjection {
                corrupt_rate: self.corrupt,
                drop_rate: self.drop,
                reply_delay: Duration::from_millis(self.reply_delay_ms),
                seed: self.seed,
            },
            link_dir,
        })
    }
}

/// Arguments of `rig sim controller`.
#[derive(Debug, Args)]
pub struct SimControllerArgs {
    /// Firmware settings and line faults.
    #[command(flatten)]
    pub firmware: FirmwareArgs,
    /// Folder for the stable port link (default: a fresh temporary folder).
    #[arg(long)]
    pub link_dir: Option<PathBuf>,
}

/// Arguments of `rig sim exercise`.
#[derive(Debug, Args)]
pub struct ExerciseArgs {
    /// Firmware settings and line faults.
    #[command(flatten)]
    pub firmware: FirmwareArgs,
    /// Turntable positions, evenly spaced over one revolution.
    #[arg(long, default_value_t = 36)]
    pub views: u32,
    /// LEDs lit one after another at each view (default: all of them).
    #[arg(long)]
    pub lights: Option<u16>,
    /// LED level while lit.
    #[arg(long, default_value_t = 3000)]
    pub level: u16,
}

/// Runs the chosen simulated-rig command.
pub async fn run(args: SimArgs) -> Result<()> {
    match args.command {
        SimCommand::Controller(args) => run_controller(args).await,
        SimCommand::Exercise(args) => run_exercise(args).await,
        SimCommand::Render(args) => {
            tokio::task::spawn_blocking(move || super::render::run(args).map(drop)).await?
        }
    }
}

async fn run_controller(args: SimControllerArgs) -> Result<()> {
    let sim = SimController::start(args.firmware.config(args.link_dir)?)?;
    println!("simulated controller on {}", sim.path().display());
    println!(
        "drive it with: rig controller --port {} status   (Ctrl-C stops it)",
        sim.path().display()
    );
    let mut last = String::new();
    loop {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => break,
            _ = tokio::time::sleep(Duration::from_millis(500)) => {}
        }
        let executed = sim.execution_log().len();
        let line = sim.inspect(|c| {
            let lit = c.led_levels().iter().filter(|&&l| l > 0).count();
            format!(
                "position {} steps{}, {} LED(s) lit, faults {:#04x}, {executed} requests executed",
                c.position_steps(),
                if c.is_moving() { " (moving)" } else { "" },
                lit,
                c.faults().0,
            )
        });
        if line != last {
            eprintln!("{line}");
            last = line;
        }
    }
    println!("simulated controller stopped");
    Ok(())
}

/// What a run of the scan sequence did.
#[derive(Debug, Clone, PartialEq)]
pub struct ExerciseReport {
    /// Every state-changing command the host issued, in order.
    pub issued: Vec<Request>,
    /// Wall time of the whole sequence.
    pub elapsed: Duration,
}

/// Homes the turntable, then at each of `views` evenly spaced angles lights `lights` LEDs one
/// at a time (on, then off) and finally switches all off — the motion and lighting of a scan.
/// `progress` is called after each view with (view, views).
pub async fn exercise_sequence(
    rig: &SerialController,
    views: u32,
    lights: u16,
    level: u16,
    mut progress: impl FnMut(u32, u32),
) -> Result<ExerciseReport> {
    let started = Instant::now();
    let steps_per_rev = rig.capabilities().steps_per_rev;
    let mut issued = vec![Request::Home];
    Turntable::home(rig).await.context("homing")?;
    for view in 0..views {
        let angle = TAU * view as f64 / views as f64;
        Turntable::move_to(rig, angle)
            .await
            .with_context(|| format!("moving to view {view}"))?;
        issued.push(Request::MoveTo {
            position_steps: angle_to_steps(angle, steps_per_rev),
        });
        for led in 0..lights {
            rig.set_light(led, level)
                .await
                .with_context(|| format!("lighting LED {led}"))?;
            rig.set_light(led, 0)
                .await
                .with_context(|| format!("switching LED {led} off"))?;
            issued.push(Request::SetLight { led, level });
            issued.push(Request::SetLight { led, level: 0 });
        }
        rig.all_off().await.context("switching all LEDs off")?;
        issued.push(Request::AllLightsOff);
        progress(view + 1, views);
    }
    Ok(ExerciseReport {
        issued,
        elapsed: started.elapsed(),
    })
}

/// The commands the simulated firmware executed, queries left out (the driver polls status
/// while waiting for motion, and queries change nothing).
pub fn executed_commands(sim: &SimController) -> Vec<Request> {
    sim.execution_log()
        .into_iter()
        .map(|e| e.request)
        .filter(|r| !r.is_query())
        .collect()
}

async fn run_exercise(args: ExerciseArgs) -> Result<()> {
    if args.views == 0 {
        bail!("--views must be at least 1");
    }
    let sim = SimController::start(args.firmware.config(None)?)?;
    let port = sim.path().to_string_lossy().parse()?;
    let rig = SerialController::connect(port, ControllerOptions::default()).await?;
    let caps = rig.capabilities();
    let lights = args.lights.unwrap_or(caps.led_count);
    if lights > caps.led_count {
        bail!(
            "--lights {lights} is more than the {} LEDs of the simulated rig",
            caps.led_count
        );
    }
    if args.level == 0 || args.level > caps.max_led_level {
        bail!("--level {} is outside 1–{}", args.level, caps.max_led_level);
    }
    eprintln!(
        "simulated rig on {}: {} views × {lights} lights, {} steps/rev",
        sim.path().display(),
        args.views,
        caps.steps_per_rev
    );
    let report = exercise_sequence(&rig, args.views, lights, args.level, |view, views| {
        eprintln!("view {view:>3}/{views} done");
    })
    .await?;
    let executed = executed_commands(&sim);
    let stats = rig.stats();
    let seconds = report.elapsed.as_secs_f64();
    println!(
        "{} views × {lights} lights: {} commands ({} requests with status polls) in {seconds:.2} s, {} retransmits, {} reconnects",
        args.views,
        report.issued.len(),
        stats.requests,
        stats.retransmits,
        stats.reconnects,
    );
    if executed != report.issued {
        bail!(
            "the controller executed {} commands but {} were issued: commands were lost or repeated",
            executed.len(),
            report.issued.len()
        );
    }
    println!("verified against the firmware's log: every command executed exactly once");
    Ok(())
}
