//! The reconstruction builds on a machine with a Rust toolchain and nothing else (a cluster
//! node): its dependency tree, dev-dependencies included, has none of the capture side — the
//! rig drivers, the simulator, the serial port, the camera bindings or the bindgen/libclang
//! chain that V4L2 bindings drag in.

use std::process::Command;

/// Crates that must never reach the reconstruction, and why.
const FORBIDDEN: &[(&str, &str)] = &[
    ("rig", "the hardware drivers"),
    ("sim", "the simulated rig"),
    ("mvps-rig", "the application"),
    ("serialport", "the serial port"),
    ("v4l", "the V4L2 camera backend"),
    ("v4l2-sys-mit", "the V4L2 bindings"),
    ("nokhwa", "the nokhwa camera backend"),
    ("aravis", "the GenICam camera backend"),
    ("bindgen", "libclang at build time"),
    ("clang-sys", "libclang at build time"),
    (
        "clap",
        "the command line (the application maps its arguments)",
    ),
];

#[test]
fn the_reconstruction_depends_on_no_rig_simulator_serial_port_or_camera_crate() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = Command::new(cargo)
        .args([
            "tree",
            "--package",
            "reconstruction",
            "--edges",
            "normal,build,dev",
            "--prefix",
            "none",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    // Lines are `name vX.Y.Z [(path)] [(*)]`, one per dependency.
    let names: std::collections::BTreeSet<&str> = stdout
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .collect();
    assert!(
        names.contains("reconstruction") && names.contains("burn"),
        "unexpected cargo tree output:\n{stdout}"
    );
    let found: Vec<String> = FORBIDDEN
        .iter()
        .filter(|(name, _)| names.contains(name))
        .map(|(name, why)| format!("{name} ({why})"))
        .collect();
    assert!(
        found.is_empty(),
        "the reconstruction crate depends on {}; see `cargo tree -p reconstruction -i NAME`",
        found.join(", ")
    );
}
