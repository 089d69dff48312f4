//! docs/MODEL.md's equation map names where each equation lives; every path it names must exist.

use std::path::{Path, PathBuf};

fn sources() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// The backticked entries of the "Where" column of the map's table.
fn mapped_paths() -> Vec<String> {
    let model =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/MODEL.md"))
            .expect("docs/MODEL.md");
    let section = model
        .split("## Equations and where they are implemented")
        .nth(1)
        .expect("the equation map section")
        .split("\n## ")
        .next()
        .unwrap();
    let mut paths = Vec::new();
    for row in section.lines().filter(|l| l.starts_with('|')).skip(2) {
        let place = row.trim_end_matches('|').rsplit('|').next().unwrap();
        paths.extend(place.split('`').skip(1).step_by(2).map(str::to_string));
    }
    paths
}

/// The file of module `segments` (`a/b.rs` or `a/b/mod.rs`), and for a folder module its other files
/// (where its `impl` blocks may live).
fn module_files(segments: &[&str]) -> Option<Vec<PathBuf>> {
    let base = segments.iter().fold(sources(), |path, s| path.join(s));
    if segments.is_empty() {
        return Some(vec![sources().join("lib.rs")]);
    }
    let file = base.with_extension("rs");
    if file.is_file() {
        return Some(vec![file]);
    }
    let folder = base.join("mod.rs");
    if !folder.is_file() {
        return None;
    }
    let mut files = vec![folder];
    for entry in std::fs::read_dir(&base).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "rs") && !files.contains(&path) {
            files.push(path);
        }
    }
    Some(files)
}

/// Whether `source` defines `name` as an item, a method or a field.
fn defines(source: &str, name: &str) -> bool {
    let keywords = [
        "fn", "struct", "enum", "trait", "type", "const", "static", "mod",
    ];
    source.lines().any(|line| {
        let line = line.trim_start();
        let line = line
            .strip_prefix("pub(crate) ")
            .or_else(|| line.strip_prefix("pub(super) "))
            .or_else(|| line.strip_prefix("pub "))
            .unwrap_or(line);
        let item = keywords.iter().any(|k| {
            line.strip_prefix(k)
                .and_then(|rest| rest.strip_prefix(' '))
                .and_then(|rest| rest.strip_prefix(name))
                .is_some_and(|rest| !rest.starts_with(|c: char| c.is_alphanumeric() || c == '_'))
        });
        let field = line
            .strip_prefix(name)
            .is_some_and(|rest| rest.starts_with(": "));
        item || field
    })
}

/// Resolve `a::b::Item` or `a::b::Type::member` against the crate's sources.
fn resolves(path: &str) -> bool {
    let segments: Vec<&str> = path.split("::").collect();
    if segments
        .iter()
        .any(|s| s.is_empty() || !s.chars().all(|c| c.is_alphanumeric() || c == '_'))
    {
        return false;
    }
    // The longest prefix that is a module; at most a type and a member after it.
    for split in (0..=segments.len()).rev() {
        let Some(files) = module_files(&segments[..split]) else {
            continue;
        };
        let text: String = files
            .iter()
            .map(|f| std::fs::read_to_string(f).unwrap())
            .collect::<Vec<_>>()
            .join("\n");
        return match &segments[split..] {
            [] => split > 0,
            [item] => defines(&text, item),
            [ty, member] => defines(&text, ty) && defines(&text, member),
            _ => false,
        };
    }
    false
}

#[test]
fn every_path_in_the_equation_map_exists() {
    let paths = mapped_paths();
    assert!(paths.len() > 30, "the map names {} paths", paths.len());
    let missing: Vec<&String> = paths.iter().filter(|p| !resolves(p)).collect();
    assert!(
        missing.is_empty(),
        "docs/MODEL.md names paths that do not exist: {missing:?}"
    );
}

#[test]
fn a_misspelt_or_moved_name_does_not_resolve() {
    assert!(resolves("plant::dynamics::hydrostatic_force"));
    assert!(resolves("plant::body::RigidBody::added_mass"));
    assert!(resolves("reference::TrajectorySpec::paper"));
    assert!(resolves("control::mpc"));
    for wrong in [
        "plant::dynamics::hydrostatic_forces",
        "plant::dynamics::hydrostatic",
        "simulation::tracking_error",
        "simulation::Simulation::body_force_4dof",
        "trajectory::TrajectorySpec::paper",
        "plant::body::RigidBody::added_masses",
        "plant::nowhere",
        "hydrostatic_force",
        "environment.current_m_s",
    ] {
        assert!(!resolves(wrong), "{wrong} resolves");
    }
}
