//! The reconstruction builds on a machine with a Rust toolchain and nothing else (a cluster
//! node): its dependency tree, dev-dependencies included, has none of the capture side — the
//! rig drivers, the simulator, the serial port, the camera bindings or the bindgen/libclang
//! chain that V4L2 bindings drag in.

#[path = "support/cargo_tree.rs"]
mod cargo_tree;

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
    let names = cargo_tree::tree_names(
        &["--package", "reconstruction", "--edges", "normal,build,dev"],
        env!("CARGO_MANIFEST_DIR"),
        &["reconstruction", "burn"],
    );
    let found = cargo_tree::forbidden_in(&names, FORBIDDEN);
    assert!(
        found.is_empty(),
        "the reconstruction crate depends on {}; see `cargo tree -p reconstruction -i NAME`",
        found.join(", ")
    );
}
