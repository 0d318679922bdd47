//! The README's picture of which workspace crate depends on which stays true: every line of
//! its dependency block names exactly the workspace crates `cargo metadata` lists for that
//! crate, and every workspace crate has a line.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Crates of the workspace that are not part of the picture: the patched V4L2 bindings.
const NOT_PICTURED: &[&str] = &["v4l2-sys-mit"];

/// The README's names for crates whose folder, not package name, it writes.
fn package_of(readme_name: &str) -> &str {
    match readme_name {
        "firmware/core" => "firmware-core",
        other => other,
    }
}

/// Per workspace crate, the workspace crates it depends on (normal dependencies).
fn workspace_edges() -> BTreeMap<String, BTreeSet<String>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let output = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root)
        .output()
        .expect("run cargo metadata");
    assert!(
        output.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let packages = metadata["packages"].as_array().unwrap();
    let names: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|name| names.contains(name))
                .collect();
            (p["name"].as_str().unwrap().to_string(), deps)
        })
        .collect()
}

/// Per crate of the README's dependency block, the workspace crates its line names.
fn readme_edges(workspace: &BTreeSet<String>) -> BTreeMap<String, BTreeSet<String>> {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let block = readme
        .split_once("Dependencies point one way")
        .and_then(|(_, rest)| rest.split_once("```text\n"))
        .and_then(|(_, rest)| rest.split_once("```"))
        .map(|(block, _)| block)
        .expect("the README's dependency block");
    block
        .lines()
        .filter_map(|line| line.split_once('─'))
        .map(|(crate_name, rest)| {
            let listed = rest
                .trim_start_matches(['─', '►', ' '])
                .split(['(', '`'])
                .next()
                .unwrap_or_default()
                .split(',')
                .map(|name| package_of(name.trim()).to_string())
                .filter(|name| workspace.contains(name))
                .collect();
            (package_of(crate_name.trim()).to_string(), listed)
        })
        .collect()
}

#[test]
fn the_readme_names_every_workspace_dependency_of_every_crate() {
    let actual = workspace_edges();
    let workspace: BTreeSet<String> = actual.keys().cloned().collect();
    let pictured = readme_edges(&workspace);
    for (name, deps) in &actual {
        if NOT_PICTURED.contains(&name.as_str()) {
            continue;
        }
        let Some(listed) = pictured.get(name) else {
            panic!("README.md's dependency block has no line for {name} (it depends on {deps:?})");
        };
        assert_eq!(
            listed, deps,
            "README.md's line for {name} names {listed:?}; cargo metadata says {deps:?}"
        );
    }
}
