//! The cluster build of docs/cluster.md (`cargo build --release --no-default-features`: `rig`
//! without its camera backends) needs the Rust toolchain only: nothing in it runs bindgen
//! (libclang) or links a camera SDK.

use std::process::Command;

/// Crates the cluster build must not contain, and why.
const FORBIDDEN: &[(&str, &str)] = &[
    ("v4l", "the V4L2 camera backend"),
    ("v4l2-sys-mit", "the V4L2 bindings"),
    ("nokhwa", "the nokhwa camera backend"),
    ("aravis", "the GenICam camera backend"),
    ("bindgen", "libclang at build time"),
    ("clang-sys", "libclang at build time"),
    ("libudev-sys", "libudev"),
];

#[test]
fn the_cluster_build_without_camera_backends_needs_no_libclang_or_camera_crate() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = Command::new(cargo)
        .args([
            "tree",
            "--package",
            "mvps-rig",
            "--no-default-features",
            "--edges",
            "normal,build",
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
    let names: std::collections::BTreeSet<&str> = stdout
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .collect();
    assert!(
        names.contains("mvps-rig") && names.contains("reconstruction"),
        "unexpected cargo tree output:\n{stdout}"
    );
    let found: Vec<String> = FORBIDDEN
        .iter()
        .filter(|(name, _)| names.contains(name))
        .map(|(name, why)| format!("{name} ({why})"))
        .collect();
    assert!(
        found.is_empty(),
        "the cluster build contains {}; see `cargo tree -p mvps-rig --no-default-features -i NAME`",
        found.join(", ")
    );
}
