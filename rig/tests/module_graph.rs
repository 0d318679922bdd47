//! The modules of `rig` depend one way: no module reaches, through `crate::` or `super::`
//! paths, a module that reaches back to it (error.rs once named every backend while each
//! backend imported it). Read from the sources, test code left out, so a new cycle fails here
//! rather than in review.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every module file of `src/`, by module path (`""` is the crate root, `a::b` is `a/b.rs` or
/// `a/b/mod.rs`).
fn module_files(src: &Path) -> BTreeMap<String, PathBuf> {
    let mut found = BTreeMap::new();
    let mut dirs = vec![src.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let relative = path.strip_prefix(src).unwrap().with_extension("");
            let mut parts: Vec<String> = relative
                .iter()
                .map(|p| p.to_string_lossy().into_owned())
                .collect();
            if parts.last().is_some_and(|p| p == "mod" || p == "lib") {
                parts.pop();
            }
            found.insert(parts.join("::"), path);
        }
    }
    found
}

/// The source without its `#[cfg(test)] mod tests` block (always last) and comments.
fn production_code(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests {") {
        Some(at) => &text[..at],
        None => text,
    };
    text.lines()
        .map(|line| line.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The longest module path that `parts` starts with.
fn module_of(parts: &[&str], modules: &BTreeMap<String, PathBuf>) -> String {
    (0..=parts.len())
        .rev()
        .map(|n| parts[..n].join("::"))
        .find(|candidate| modules.contains_key(candidate))
        .unwrap_or_default()
}

/// The modules each module's paths name: `crate::a::b`, `crate::{a, b}`, `super::x`.
fn dependencies(modules: &BTreeMap<String, PathBuf>) -> BTreeMap<String, BTreeSet<String>> {
    let mut graph = BTreeMap::new();
    for (name, path) in modules {
        if name.ends_with("tests") {
            continue;
        }
        let own: Vec<&str> = name.split("::").filter(|p| !p.is_empty()).collect();
        let code = production_code(&std::fs::read_to_string(path).unwrap());
        let mut targets = BTreeSet::new();
        for (anchor, base) in [
            ("crate::", &[][..]),
            ("super::", &own[..own.len().saturating_sub(1)]),
        ] {
            for (at, _) in code.match_indices(anchor) {
                let rest = &code[at + anchor.len()..];
                let listed: Vec<&str> = match rest.strip_prefix('{') {
                    Some(group) => group[..group.find('}').unwrap_or(0)].split(',').collect(),
                    None => vec![rest],
                };
                for item in listed {
                    let path: String = item
                        .trim()
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                        .collect();
                    let mut parts: Vec<&str> = base.to_vec();
                    parts.extend(path.split("::").filter(|p| !p.is_empty() && *p != "self"));
                    targets.insert(module_of(&parts, modules));
                }
            }
        }
        targets.remove(name);
        graph.insert(name.clone(), targets);
    }
    graph
}

/// A path from `from` back to `from`, if there is one.
fn cycle_through(from: &str, graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    let mut stack = vec![(from.to_string(), vec![from.to_string()])];
    let mut seen = BTreeSet::new();
    while let Some((node, path)) = stack.pop() {
        for next in graph.get(&node).into_iter().flatten() {
            if next == from {
                return Some([path.clone(), vec![from.to_string()]].concat());
            }
            if seen.insert(next.clone()) {
                stack.push((next.clone(), [path.clone(), vec![next.clone()]].concat()));
            }
        }
    }
    None
}

#[test]
fn no_module_of_rig_depends_on_itself_through_others() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let modules = module_files(&src);
    let graph = dependencies(&modules);
    assert!(graph.contains_key("camera::worker"), "{:?}", graph.keys());
    let cycles: Vec<String> = graph
        .keys()
        .filter_map(|module| cycle_through(module, &graph))
        .map(|cycle| cycle.join(" -> "))
        .collect();
    assert!(cycles.is_empty(), "module cycles: {cycles:#?}");
}

#[test]
fn the_hardware_error_names_no_backend() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let modules = module_files(&src);
    let graph = dependencies(&modules);
    assert_eq!(
        graph["error"],
        BTreeSet::new(),
        "error.rs depends on {:?}",
        graph["error"]
    );
}
