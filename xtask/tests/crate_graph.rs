//! docs/ARCHITECTURE.md's list of crate edges is the workspace's: the test reads
//! `cargo metadata` and fails, naming the missing and the extra edges, when the list between
//! the document's `crate-edges` markers and the real workspace-internal dependencies differ.
//!
//! An edge `a -> b` is a normal (or build) dependency of workspace crate `a` on workspace crate
//! `b`, target-specific ones included; dev-dependencies are not edges.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

const DOC: &str = "docs/ARCHITECTURE.md";
const BEGIN: &str = "<!-- crate-edges: begin -->";
const END: &str = "<!-- crate-edges: end -->";

type Edges = BTreeSet<(String, String)>;

/// The workspace-internal edges `cargo metadata` reports.
fn real_edges(root: &Path) -> Edges {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let output = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(root)
        .output()
        .expect("cargo metadata runs");
    assert!(
        output.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("cargo metadata prints JSON");
    let packages = metadata["packages"].as_array().expect("a list of packages");
    let members: BTreeSet<&str> = packages
        .iter()
        .map(|p| p["name"].as_str().expect("a package name"))
        .collect();
    let mut edges = Edges::new();
    for package in packages {
        let from = package["name"].as_str().expect("a package name");
        for dependency in package["dependencies"].as_array().expect("dependencies") {
            let to = dependency["name"].as_str().expect("a dependency name");
            let dev = dependency["kind"].as_str() == Some("dev");
            if members.contains(to) && !dev {
                edges.insert((from.to_owned(), to.to_owned()));
            }
        }
    }
    edges
}

/// The edges listed in `text` between the markers: lines `- a -> b, c`.
fn listed_edges(text: &str) -> Edges {
    let start = text
        .find(BEGIN)
        .unwrap_or_else(|| panic!("{DOC} has no `{BEGIN}` line"));
    let end = text
        .find(END)
        .unwrap_or_else(|| panic!("{DOC} has no `{END}` line"));
    let mut edges = Edges::new();
    for line in text[start + BEGIN.len()..end].lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with("```") {
            continue;
        }
        let (from, to) = line
            .strip_prefix("- ")
            .and_then(|edge| edge.split_once(" -> "))
            .unwrap_or_else(|| panic!("{DOC}: `{line}` is not `- crate -> dependency, ...`"));
        for to in to.split(',') {
            edges.insert((from.trim().to_owned(), to.trim().to_owned()));
        }
    }
    edges
}

/// `a -> b, c -> d`, or `none`.
fn show(edges: &[&(String, String)]) -> String {
    if edges.is_empty() {
        return "none".into();
    }
    let shown: Vec<String> = edges.iter().map(|(a, b)| format!("{a} -> {b}")).collect();
    shown.join(", ")
}

#[test]
fn the_documented_crate_edges_are_the_workspace_s() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives in the workspace root");
    let text = std::fs::read_to_string(root.join(DOC)).expect("docs/ARCHITECTURE.md is readable");
    let listed = listed_edges(&text);
    let real = real_edges(root);
    let missing: Vec<_> = real.difference(&listed).collect();
    let extra: Vec<_> = listed.difference(&real).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "{DOC}'s crate edges differ from `cargo metadata`'s normal dependencies between \
         workspace crates.\n  missing (a dependency the list lacks): {}\n  extra (listed, but \
         no such dependency): {}\nUpdate the list between `{BEGIN}` and `{END}`, and the \
         drawing above it.",
        show(&missing),
        show(&extra)
    );
}
