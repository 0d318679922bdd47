//! `rig controller --port PORT …`: a person at a rig talking to the controller directly —
//! status, homing, moves, lights, emergency stop.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use firmware_protocol::{Capabilities, Faults, Status};
use rig::{ControllerOptions, PortSelector, SerialController, steps_to_angle};
use std::time::Duration;

/// Arguments of `rig controller`.
#[derive(Debug, Args)]
pub struct ControllerArgs {
    /// The controller's serial port: a path (/dev/ttyACM0, /dev/serial/by-id/…) or
    /// usb:SERIAL to find it by USB serial number. `rig ports` lists them.
    #[arg(long, short, env = "RIG_PORT", value_parser = parse_port)]
    pub port: PortSelector,

    /// How long one attempt waits for the controller's reply, milliseconds.
    #[arg(long, default_value_t = 100)]
    pub reply_timeout_ms: u64,

    /// What to ask the controller.
    #[command(subcommand)]
    pub action: ControllerAction,
}

/// What `rig controller` does.
#[derive(Debug, Subcommand)]
pub enum ControllerAction {
    /// Show capabilities, position, lights and faults.
    Status,
    /// Turn to the index mark and define 0° there (needed before any move).
    Home,
    /// Turn to an absolute angle in degrees from the index mark (counter-clockwise seen from
    /// above is positive); waits until the turntable has stopped.
    #[command(allow_negative_numbers = true)]
    Move {
        /// Target angle, degrees.
        degrees: f64,
    },
    /// Set one LED's level (0 switches it off; other LEDs keep theirs). The controller switches
    /// every LED off by itself after its safety timeout without host traffic (see `status`).
    Light {
        /// LED index, from 0.
        led: u16,
        /// Level, 0 to the controller's maximum (see `status`).
        level: u16,
    },
    /// Switch every LED off.
    Off,
    /// Stop the motor at once and switch every LED off; `clear-faults` and `home` afterwards.
    Estop,
    /// Clear latched faults (stall, end-stop, over-current, emergency stop).
    ClearFaults,
    /// Measure round-trip time.
    Ping {
        /// How many pings.
        #[arg(long, default_value_t = 10)]
        count: u32,
    },
}

fn parse_port(text: &str) -> Result<PortSelector, String> {
    text.parse().map_err(|e| format!("{e}"))
}

/// Runs one action against the controller.
pub async fn run(args: ControllerArgs) -> Result<()> {
    let options = ControllerOptions {
        reply_timeout: Duration::from_millis(args.reply_timeout_ms.max(1)),
        ..ControllerOptions::default()
    };
    let port = args.port.to_string();
    let rig = SerialController::connect(args.port, options)
        .await
        .with_context(|| format!("no controller reachable on {port}"))?;
    let steps_per_rev = rig.capabilities().steps_per_rev;
    match args.action {
        ControllerAction::Status => {
            let status = rig.status().await?;
            print!(
                "{}",
                describe(&rig.port_name(), &rig.capabilities(), &status)
            );
        }
        ControllerAction::Home => {
            rig.home().await?;
            println!("homed: 0 steps is the index mark");
        }
        ControllerAction::Move { degrees } => {
            let target = rig::angle_to_steps(degrees.to_radians(), steps_per_rev);
            let reached = rig.move_to_steps(target).await?;
            let angle = steps_to_angle(reached, steps_per_rev).to_degrees();
            println!("at {angle:.3}° ({reached} steps)");
        }
        ControllerAction::Light { led, level } => {
            let caps = rig.capabilities();
            if led >= caps.led_count {
                bail!(
                    "there is no LED {led}: the controller has LEDs 0–{}",
                    caps.led_count - 1
                );
            }
            if level > caps.max_led_level {
                bail!(
                    "level {level} is above the controller's maximum {}",
                    caps.max_led_level
                );
            }
            rig.set_led(led, level).await?;
            println!("LED {led} at level {level}");
        }
        ControllerAction::Off => {
            rig.all_leds_off().await?;
            println!("all LEDs off");
        }
        ControllerAction::Estop => {
            rig.emergency_stop_now().await?;
            println!("emergency stop: motor halted, LEDs off; run clear-faults, then home");
        }
        ControllerAction::ClearFaults => {
            rig.clear_faults().await?;
            println!("faults cleared; home before moving");
        }
        ControllerAction::Ping { count } => {
            let mut times = Vec::new();
            for _ in 0..count.max(1) {
                times.push(rig.ping().await?);
            }
            times.sort();
            let micros = |d: Duration| d.as_secs_f64() * 1e6;
            println!(
                "{} pings: min {:.0} µs, median {:.0} µs, max {:.0} µs",
                times.len(),
                micros(times[0]),
                micros(times[times.len() / 2]),
                micros(times[times.len() - 1])
            );
        }
    }
    Ok(())
}

/// The status report, one fact per line.
pub fn describe(port: &str, caps: &Capabilities, status: &Status) -> String {
    let angle = steps_to_angle(status.position, caps.steps_per_rev).to_degrees();
    let motion = if status.moving {
        format!("moving to {}", status.target)
    } else {
        "idle".into()
    };
    let homed = if status.homed { "homed" } else { "NOT homed" };
    let lit = match status.lit {
        Some(led) if status.lit_count == 1 => format!("LED {led}"),
        Some(led) => format!("{} LEDs (lowest {led})", status.lit_count),
        None => "none".into(),
    };
    format!(
        "port       {port}\n\
         board      {} (firmware {}.{}.{}, build {:08x}, boot {})\n\
         protocol   v{}\n\
         LEDs       {} (levels 0–{}), camera trigger: {}\n\
         turntable  {} steps/rev, {} steps/s, {} steps/s²\n\
         position   {} steps ({angle:.3}°), {motion}, {homed}\n\
         lit        {lit}\n\
         faults     {}\n\
         safety     LEDs off after {:.1} s without host traffic\n",
        String::from_utf8_lossy(&caps.identity.serial_hex()),
        caps.identity.firmware_version[0],
        caps.identity.firmware_version[1],
        caps.identity.firmware_version[2],
        caps.identity.build_id,
        caps.identity.boot_count,
        caps.protocol_version,
        caps.led_count,
        caps.max_led_level,
        if caps.has_trigger { "yes" } else { "no" },
        caps.steps_per_rev,
        caps.max_speed_steps_per_s,
        caps.accel_steps_per_s2,
        status.position,
        describe_faults(status.faults),
        caps.safety_timeout_ms as f64 / 1000.0,
    )
}

fn describe_faults(faults: Faults) -> String {
    let names = [
        (Faults::STALL, "stall"),
        (Faults::ENDSTOP, "end-stop"),
        (Faults::OVER_CURRENT, "over-current"),
        (Faults::EMERGENCY_STOP, "emergency stop"),
    ];
    let set: Vec<&str> = names
        .iter()
        .filter(|(flag, _)| faults.contains(*flag))
        .map(|(_, name)| *name)
        .collect();
    if set.is_empty() {
        "none".into()
    } else {
        set.join(", ")
    }
}
