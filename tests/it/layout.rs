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

/// The source of the app's module `name` (a top-level module of `src/`), test modules cut off:
/// every `.rs` file under `src/NAME/` or `src/NAME.rs`, as (path, text) pairs.
fn module_sources(src: &Path) -> BTreeMap<String, Vec<(String, String)>> {
    fn walk(dir: &Path, files: &mut Vec<std::path::PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, files);
            } else if path.extension().is_some_and(|e| e == "rs") {
                files.push(path);
            }
        }
    }
    let mut files = Vec::new();
    walk(src, &mut files);
    let mut modules: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
    for path in files {
        let relative = path.strip_prefix(src).unwrap();
        let top = relative
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        if top == "lib" || top == "main" {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        // Unit tests may drive the whole command line (they test what the operator types).
        let code = match text.find("#[cfg(test)]\nmod tests") {
            Some(at) => text[..at].to_string(),
            None => text,
        };
        // Comments name other modules freely; only code makes an arrow.
        let code: String = code
            .lines()
            .filter(|line| !line.trim_start().starts_with("//"))
            .collect::<Vec<_>>()
            .join("\n");
        modules
            .entry(top)
            .or_default()
            .push((relative.display().to_string(), code));
    }
    modules
}

/// The top-level modules `code` refers to through `crate::NAME` (also inside `use crate::{…}`).
fn crate_references(code: &str, known: &BTreeSet<String>) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        rest = &rest[at + "crate::".len()..];
        let names: Vec<&str> = if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            group[..end]
                .split(',')
                .map(|part| part.trim().split("::").next().unwrap_or_default())
                .collect()
        } else {
            vec![
                rest.split(|c: char| !c.is_alphanumeric() && c != '_')
                    .next()
                    .unwrap_or_default(),
            ]
        };
        found.extend(
            names
                .into_iter()
                .filter(|name| known.contains(*name))
                .map(String::from),
        );
    }
    found
}

#[test]
fn the_apps_modules_have_no_cycle_and_nothing_beneath_the_commands_knows_the_command_line() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let modules = module_sources(&src);
    let known: BTreeSet<String> = modules.keys().cloned().collect();
    let edges: BTreeMap<String, BTreeSet<String>> = modules
        .iter()
        .map(|(name, files)| {
            let mut to = BTreeSet::new();
            for (_, code) in files {
                to.extend(crate_references(code, &known));
            }
            to.remove(name);
            (name.clone(), to)
        })
        .collect();
    for expected in ["cli", "commands", "scan", "queue", "store"] {
        assert!(
            known.contains(expected),
            "no module {expected} in {known:?}"
        );
    }

    // No library module reaches up to the command line, nor uses clap.
    for (name, to) in &edges {
        if name == "cli" || name == "commands" {
            continue;
        }
        for upward in ["cli", "commands"] {
            assert!(
                !to.contains(upward),
                "library module {name} depends on {upward} (edges: {edges:?})"
            );
        }
        for (file, code) in &modules[name] {
            assert!(
                !code.contains("clap::") && !code.contains("use clap"),
                "library file src/{file} uses clap; the command layer maps its types"
            );
        }
    }
    assert!(
        !edges["commands"].contains("cli"),
        "the commands depend on the top-level parser (edges: {edges:?})"
    );

    // No cycle: a depth-first search that meets a module on its own path has found one.
    fn visit<'a>(
        module: &'a str,
        edges: &'a BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<&'a str>,
        done: &mut BTreeSet<&'a str>,
    ) {
        if done.contains(module) {
            return;
        }
        assert!(
            !path.contains(&module),
            "module cycle: {} → {module}",
            path.join(" → ")
        );
        path.push(module);
        for next in &edges[module] {
            visit(next, edges, path, done);
        }
        path.pop();
        done.insert(module);
    }
    let mut done = BTreeSet::new();
    for module in edges.keys() {
        visit(module, &edges, &mut Vec::new(), &mut done);
    }

    // No command calls another: a command module names only itself, the shared argument types
    // and the library.
    let commands: BTreeSet<String> = modules["commands"]
        .iter()
        .map(|(file, _)| {
            Path::new(file)
                .file_stem()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .filter(|stem| stem != "mod")
        .collect();
    for (file, code) in &modules["commands"] {
        let this = Path::new(file).file_stem().unwrap().to_string_lossy();
        for other in commands.iter().filter(|c| **c != this && *c != "args") {
            // `rig sim render`'s arguments and run live in their own file, for its size.
            if this == "sim" && other == "render" {
                continue;
            }
            for spelling in [
                format!("super::{other}::"),
                format!("crate::commands::{other}::"),
                format!("super::{{{other}"),
            ] {
                assert!(
                    !code.contains(&spelling),
                    "command src/{file} calls command {other} ({spelling})"
                );
            }
        }
    }
}
