//! A normal build of the workspace compiles no bindgen (nor clang-sys under it): the committed
//! bindings are copied, and bindgen is behind the `regenerate` feature. Asking to regenerate
//! without the feature fails the build with a message that says to enable it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The packages of `cargo tree -e build` over the workspace, one `name vX.Y.Z` a line.
fn build_tree(extra: &[&str]) -> String {
    let output = Command::new(env!("CARGO"))
        .current_dir(workspace_root())
        .args([
            "tree",
            "--workspace",
            "--locked",
            "-e",
            "build",
            "--prefix",
            "none",
        ])
        .args(extra)
        .output()
        .expect("cannot run cargo tree");
    assert!(
        output.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn has_package(tree: &str, name: &str) -> bool {
    tree.lines()
        .any(|line| line.split_whitespace().next() == Some(name))
}

#[test]
fn a_normal_build_compiles_no_bindgen() {
    let tree = build_tree(&[]);
    assert!(
        !has_package(&tree, "bindgen") && !has_package(&tree, "clang-sys"),
        "bindgen is a build-dependency of the default build:\n{tree}"
    );
    // The control: the same query sees bindgen once the feature asks for it, so the check
    // above cannot pass just because cargo tree's output changed shape.
    let regenerating = build_tree(&["--features", "v4l2-sys-mit/regenerate"]);
    assert!(
        has_package(&regenerating, "bindgen"),
        "no bindgen even with v4l2-sys-mit/regenerate:\n{regenerating}"
    );
}

#[test]
fn regenerating_without_the_feature_says_to_enable_it() {
    let outer = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"));
    // A folder of its own: the outer `cargo test` holds the lock on its target folder, and
    // this build must not leave a failed build script's state there.
    let target_dir = outer.join("v4l2-sys-mit-regenerate-check");
    let output = Command::new(env!("CARGO"))
        .current_dir(workspace_root())
        .args(["check", "--locked", "-p", "v4l2-sys-mit"])
        .env("CARGO_TARGET_DIR", &target_dir)
        .env("V4L2_SYS_MIT_REGENERATE", "1")
        .env_remove("RUSTFLAGS")
        .output()
        .expect("cannot run cargo check");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "regenerating without bindgen succeeded:\n{stderr}"
    );
    assert!(
        stderr.contains("enable the `regenerate` feature of v4l2-sys-mit"),
        "the failure does not say to enable the feature:\n{stderr}"
    );
}
