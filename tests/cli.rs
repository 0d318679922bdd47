//! The `rig` binary as an operator meets it: help that lists what it can do, errors that name
//! the device at fault, and the simulated rig's scan sequence from the command line.

use std::process::{Command, Output};

fn rig(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rig"))
        .args(args)
        .output()
        .expect("run rig")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn help_lists_every_command_with_its_purpose() {
    let out = rig(&["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for command in ["controller", "sim", "ports"] {
        assert!(
            help.contains(&format!("  {command} ")),
            "`{command}` missing from:\n{help}"
        );
    }
}

#[test]
fn a_missing_port_is_named_in_the_error() {
    let out = rig(&["controller", "--port", "/dev/rig-cli-missing", "status"]);
    assert!(!out.status.success());
    let error = text(&out.stderr);
    assert!(
        error.contains("/dev/rig-cli-missing") && error.contains("does not exist"),
        "{error}"
    );
}

#[test]
fn the_simulated_scan_sequence_runs_and_verifies_itself() {
    // Home, then per view a move, 8 LEDs on and off, all off: 1 + 3 × 18 commands.
    let out = rig(&[
        "sim", "exercise", "--views", "3", "--lights", "8", "--speed", "200000", "--accel",
        "2000000",
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.contains("3 views × 8 lights: 55 commands"),
        "{stdout}"
    );
    assert!(stdout.contains("exactly once"), "{stdout}");
}

#[test]
fn bad_fault_rates_are_refused_with_the_flag_named() {
    let out = rig(&["sim", "exercise", "--corrupt", "1.5"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--corrupt 1.5"),
        "{}",
        text(&out.stderr)
    );
}
