//! The layering of docs/architecture.md, enforced: every `crate::<module>` path in `src/` must
//! point at the same module or at a layer the table below allows. The pure core is a crate of its
//! own (`core/`), so the compiler already keeps it free of the edge; this test keeps the edge's
//! own layers acyclic (the `telemetry → api → jobs → telemetry` cycle of issue 10 fails it).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The core modules the service re-exports from `driftcast-core`: any edge module may use them.
const CORE: [&str; 9] = ["cancel", "compare", "excerpt", "formats", "honesty", "model", "predict", "sim", "validate"];

/// What each edge module may import besides the core, lowest layer first. Keep in step with the
/// table in docs/architecture.md.
const EDGE: [(&str, &[&str]); 10] = [
    ("wire", &[]),
    ("telemetry", &[]),
    ("config", &[]),
    ("stream", &["telemetry", "wire"]),
    ("jobs", &["telemetry", "wire"]),
    ("api", &["config", "jobs", "stream", "telemetry", "wire"]),
    ("server", &["api", "config", "jobs", "stream", "telemetry", "wire"]),
    ("cli", &["config", "server", "stream", "telemetry", "wire"]),
    ("lib", &[]),
    ("main", &[]),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The top-level module a file belongs to: `src/api/jobs.rs` → `api`, `src/server.rs` → `server`.
fn top_module(src: &Path, file: &Path) -> String {
    let first = file.strip_prefix(src).unwrap().components().next().unwrap();
    first.as_os_str().to_str().unwrap().trim_end_matches(".rs").to_owned()
}

/// Every module named right after `crate::`, including each name of a `crate::{a, b::c}` group.
fn crate_paths(text: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    for (i, _) in text.match_indices("crate::") {
        // `driftcast_core::` and the like are other crates, not this one.
        if text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &text[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let group = &group[..group.find('}').unwrap_or(group.len())];
            for item in group.split(',') {
                let name: String = item.trim().chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                names.insert(name);
            }
        } else {
            names.insert(rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect());
        }
    }
    names.retain(|n| !n.is_empty());
    names
}

#[test]
fn edge_modules_import_only_lower_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut violations = Vec::new();
    for file in &files {
        let module = top_module(&src, file);
        let Some((_, allowed)) = EDGE.iter().find(|(m, _)| *m == module) else {
            violations.push(format!("{}: module `{module}` is missing from the layer table", file.display()));
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap();
        for target in crate_paths(&text) {
            if target == module || CORE.contains(&target.as_str()) || allowed.contains(&target.as_str()) {
                continue;
            }
            violations.push(format!("{}: `{module}` imports `crate::{target}`", file.display()));
        }
    }
    assert!(violations.is_empty(), "imports against docs/architecture.md:\n{}", violations.join("\n"));
}

#[test]
fn the_layer_check_sees_grouped_and_plain_imports() {
    let text = "use crate::api::AppState;\nuse crate::{jobs::Job, stream};\nlet x = driftcast_core::model::X;";
    let found: Vec<_> = crate_paths(text).into_iter().collect();
    assert_eq!(found, ["api", "jobs", "stream"]);
}
