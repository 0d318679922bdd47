//! The crate names in a `cargo tree` of this workspace and the forbidden ones among them:
//! shared by the dependency tests of the reconstruction (`reconstruction/tests/dependencies.rs`)
//! and of the cluster build (`tests/it/cluster_build.rs`), which include this file.

use std::collections::BTreeSet;
use std::process::Command;

/// The names in `cargo tree ARGS --prefix none --offline`, run in `dir`; fails the test when
/// cargo does, or when the tree lacks any of `expected` (output not understood).
pub fn tree_names(args: &[&str], dir: &str, expected: &[&str]) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = Command::new(cargo)
        .arg("tree")
        .args(args)
        .args(["--prefix", "none", "--offline"])
        .current_dir(dir)
        .output()
        .expect("cargo tree runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    // Lines are `name vX.Y.Z [(path)] [(*)]`, one per dependency.
    let names: BTreeSet<String> = stdout
        .lines()
        .filter_map(|line| line.split_whitespace().next())
        .map(String::from)
        .collect();
    assert!(
        expected.iter().all(|name| names.contains(*name)),
        "unexpected cargo tree output:\n{stdout}"
    );
    names
}

/// `name (why)` of each entry of `forbidden` found in `names`.
pub fn forbidden_in(names: &BTreeSet<String>, forbidden: &[(&str, &str)]) -> Vec<String> {
    forbidden
        .iter()
        .filter(|(name, _)| names.contains(*name))
        .map(|(name, why)| format!("{name} ({why})"))
        .collect()
}
