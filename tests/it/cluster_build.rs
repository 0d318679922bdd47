//! The cluster build of docs/cluster.md (`cargo build --release --no-default-features`: `rig`
//! without its camera backends) needs the Rust toolchain only: nothing in it runs bindgen
//! (libclang) or links a camera SDK.

#[path = "../../reconstruction/tests/support/cargo_tree.rs"]
mod cargo_tree;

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
    let names = cargo_tree::tree_names(
        &[
            "--package",
            "mvps-rig",
            "--no-default-features",
            "--edges",
            "normal,build",
        ],
        env!("CARGO_MANIFEST_DIR"),
        &["mvps-rig", "reconstruction"],
    );
    let found = cargo_tree::forbidden_in(&names, FORBIDDEN);
    assert!(
        found.is_empty(),
        "the cluster build contains {}; see `cargo tree -p mvps-rig --no-default-features -i NAME`",
        found.join(", ")
    );
}
