//! `rig ports`: the serial ports this machine has, so an operator can find the controller.

use anyhow::Result;
use clap::Args;

/// Arguments of `rig ports` (none).
#[derive(Debug, Args)]
pub struct PortsArgs {}

/// Prints one port per line.
pub fn run(_: PortsArgs) -> Result<()> {
    let ports = rig::available_ports();
    if ports.is_empty() {
        println!("no serial ports found (is the controller plugged in and powered?)");
    }
    for port in ports {
        println!("{port}");
    }
    Ok(())
}
