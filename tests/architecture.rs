//! The layering of docs/architecture.md, enforced from the document itself: the test reads the
//! table under "Layers and what each may import" and checks every `crate::<module>` path of both
//! crates against it, the edge's (`src/`) and the core's inner layers (`core/src/`). The core is
//! a crate of its own, so the compiler already keeps it free of the edge; this keeps each crate's
//! layers acyclic (the `telemetry → api → jobs → telemetry` cycle of issue 10 fails it), and the
//! document true: a module missing from the table, or an import the table does not allow, fails.
//! A last check keeps the files inside one module from importing each other in a circle (the
//! `stream/registry.rs` ↔ `stream/shared.rs` circle of issue 26).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One row of the table: where the layer lives and what it may import.
#[derive(Debug)]
struct Layer {
    core: bool,
    /// The layers named in "may import" (backticked); `core` (plain) adds every core layer.
    may_import: BTreeSet<String>,
}

const HEADER: &str = "| layer | where | may import | knows |";

/// The layer table of docs/architecture.md, by layer name.
fn layer_table(doc: &str) -> BTreeMap<String, Layer> {
    let mut lines = doc.lines().skip_while(|l| l.trim() != HEADER);
    assert!(lines.next().is_some(), "docs/architecture.md has no table headed `{HEADER}`");
    let rows: Vec<Vec<String>> = lines
        .skip(1) // | --- | --- |
        .take_while(|l| l.starts_with('|'))
        .map(|l| l.trim().trim_matches('|').split('|').map(|c| c.trim().to_owned()).collect())
        .collect();
    let mut table: BTreeMap<String, Layer> = rows
        .iter()
        .map(|cells| {
            assert!(cells.len() >= 3, "a short row in the layer table: {cells:?}");
            let names = backticked(&cells[0]);
            assert_eq!(names.len(), 1, "a layer row names one layer: {cells:?}");
            let core = match cells[1].as_str() {
                "core" => true,
                "edge" => false,
                other => panic!("layer `{}`: `where` is `core` or `edge`, not `{other}`", names[0]),
            };
            (names[0].clone(), Layer { core, may_import: backticked(&cells[2]).into_iter().collect() })
        })
        .collect();
    assert_eq!(table.len(), rows.len(), "a layer is listed twice");
    let core: BTreeSet<String> = table.iter().filter(|(_, l)| l.core).map(|(n, _)| n.clone()).collect();
    for row in &rows {
        let name = &backticked(&row[0])[0];
        let layer = table.get_mut(name).expect("read above");
        // Outside backticks, the word `core` means every core layer (an edge's "core, `wire`").
        let plain: String = row[2].split('`').step_by(2).collect();
        if plain.split(|c: char| !c.is_alphanumeric()).any(|w| w == "core") {
            assert!(!layer.core, "core layer `{name}` may not import \"core\": name its layers");
            layer.may_import.extend(core.iter().cloned());
        }
    }
    table
}

/// Every `name` in backticks in a cell.
fn backticked(cell: &str) -> Vec<String> {
    cell.split('`').skip(1).step_by(2).map(str::to_owned).collect()
}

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

/// The code the layering is about: comments (doc links name what they like) and test modules
/// (a test may build its input with a higher layer: the models' tests run the Monte Carlo) are
/// left out. A file named `tests.rs` is a test module; one in a file starts at a
/// `#[cfg(test)]` line followed by a `mod` line and runs to the end of the file.
fn code(file: &Path, text: &str) -> String {
    if file.file_name().is_some_and(|n| n == "tests.rs") {
        return String::new();
    }
    let lines: Vec<&str> = text.lines().collect();
    let end = (0..lines.len())
        .find(|&i| {
            lines[i].trim() == "#[cfg(test)]" && lines.get(i + 1).is_some_and(|l| l.trim_start().starts_with("mod "))
        })
        .unwrap_or(lines.len());
    lines[..end]
        .iter()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn ident(s: &str) -> String {
    s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect()
}

/// Every module named right after `<prefix>::`, including each name of a `<prefix>::{a, b::c}`
/// group; a macro at the crate root (`crate::objects_only!`) is not a module.
fn paths_after(text: &str, prefix: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    let needle = format!("{prefix}::");
    for (i, _) in text.match_indices(&needle) {
        // `driftcast_core::` and the like are other crates, not this one.
        if text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &text[i + needle.len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let group = &group[..group.find('}').unwrap_or(group.len())];
            names.extend(group.split(',').map(|item| ident(item.trim())));
        } else {
            let name = ident(rest);
            if !rest[name.len()..].starts_with('!') {
                names.insert(name);
            }
        }
    }
    names.retain(|n| !n.is_empty());
    names
}

fn crate_paths(text: &str) -> BTreeSet<String> {
    paths_after(text, "crate")
}

/// The imports in `dir` (a crate's `src`) against the table: one line per violation.
fn violations(dir: &Path, core: bool, table: &BTreeMap<String, Layer>) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(dir, &mut files);
    let mut out = Vec::new();
    for file in &files {
        let module = top_module(dir, file);
        // The crate roots declare the modules and re-export them: above every layer.
        if module == "lib" || module == "main" {
            continue;
        }
        let Some(layer) = table.get(&module).filter(|l| l.core == core) else {
            out.push(format!("{}: module `{module}` is missing from the layer table", file.display()));
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap();
        for target in crate_paths(&code(file, &text)) {
            if target != module && !layer.may_import.contains(&target) {
                out.push(format!("{}: `{module}` imports `crate::{target}`", file.display()));
            }
        }
    }
    out
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn doc_table() -> BTreeMap<String, Layer> {
    layer_table(&std::fs::read_to_string(root().join("docs/architecture.md")).unwrap())
}

#[test]
fn edge_modules_import_only_what_the_documented_table_allows() {
    let v = violations(&root().join("src"), false, &doc_table());
    assert!(v.is_empty(), "imports against docs/architecture.md:\n{}", v.join("\n"));
}

#[test]
fn core_modules_import_only_what_the_documented_table_allows() {
    let v = violations(&root().join("core/src"), true, &doc_table());
    assert!(v.is_empty(), "imports against docs/architecture.md:\n{}", v.join("\n"));
}

/// A cycle in the table itself would let a cycle of imports through.
#[test]
fn the_documented_layers_have_no_cycle() {
    let table = doc_table();
    let edges: BTreeMap<&str, Vec<&str>> =
        table.iter().map(|(n, l)| (n.as_str(), l.may_import.iter().map(String::as_str).collect())).collect();
    if let Some(cycle) = find_cycle(&edges) {
        panic!("the layer table of docs/architecture.md has a cycle: {}", cycle.join(" → "));
    }
}

/// Inside each module with a folder, the files' imports of each other (`super::x`,
/// `crate::<module>::x`) form no circle.
#[test]
fn no_files_of_a_module_import_each_other_in_a_circle() {
    let mut cycles = Vec::new();
    for src in [root().join("src"), root().join("core/src")] {
        for entry in std::fs::read_dir(&src).unwrap() {
            let dir = entry.unwrap().path();
            if !dir.is_dir() {
                continue;
            }
            let module = dir.file_name().unwrap().to_str().unwrap().to_owned();
            let mut files = Vec::new();
            rust_files(&dir, &mut files);
            let stem = |f: &Path| f.file_stem().unwrap().to_str().unwrap().to_owned();
            let own: Vec<&PathBuf> = files.iter().filter(|f| f.parent() == Some(dir.as_path())).collect();
            let siblings: BTreeSet<String> = own.iter().map(|f| stem(f.as_path())).filter(|s| s != "mod").collect();
            let mut edges: BTreeMap<String, Vec<String>> = BTreeMap::new();
            for file in own.into_iter().filter(|f| siblings.contains(&stem(f.as_path()))) {
                let text = code(file, &std::fs::read_to_string(file).unwrap());
                let mut targets = paths_after(&text, "super");
                let inner = format!("crate::{module}");
                targets.extend(paths_after(&text, &inner));
                targets.retain(|t| siblings.contains(t) && *t != stem(file));
                edges.insert(stem(file), targets.into_iter().collect());
            }
            let edges: BTreeMap<&str, Vec<&str>> =
                edges.iter().map(|(k, v)| (k.as_str(), v.iter().map(String::as_str).collect())).collect();
            if let Some(cycle) = find_cycle(&edges) {
                cycles.push(format!("{}: {}", dir.display(), cycle.join(" → ")));
            }
        }
    }
    assert!(cycles.is_empty(), "files importing each other in a circle:\n{}", cycles.join("\n"));
}

/// A cycle of `edges`, as the names along it (the first repeated at the end).
fn find_cycle<'a>(edges: &BTreeMap<&'a str, Vec<&'a str>>) -> Option<Vec<&'a str>> {
    fn visit<'a>(
        node: &'a str,
        edges: &BTreeMap<&'a str, Vec<&'a str>>,
        path: &mut Vec<&'a str>,
        done: &mut BTreeSet<&'a str>,
    ) -> Option<Vec<&'a str>> {
        if let Some(at) = path.iter().position(|n| *n == node) {
            let mut cycle = path[at..].to_vec();
            cycle.push(node);
            return Some(cycle);
        }
        if !done.insert(node) {
            return None;
        }
        path.push(node);
        for next in edges.get(node).into_iter().flatten() {
            if let Some(cycle) = visit(next, edges, path, done) {
                return Some(cycle);
            }
        }
        path.pop();
        None
    }
    let mut done = BTreeSet::new();
    edges.keys().find_map(|n| visit(n, edges, &mut Vec::new(), &mut done))
}

#[test]
fn the_layer_check_sees_grouped_and_plain_imports_not_comments_tests_or_macros() {
    let text = "use crate::api::AppState;\nuse crate::{jobs::Job, stream};\nlet x = driftcast_core::model::X;\n\
                crate::objects_only!(Spec);\n/// [`Y`](crate::config::Y)\n#[cfg(test)]\nmod tests {\n    use crate::cli;\n}";
    let found: Vec<_> = crate_paths(&code(Path::new("x.rs"), text)).into_iter().collect();
    assert_eq!(found, ["api", "jobs", "stream"]);
}

#[test]
fn the_table_reader_takes_names_in_backticks_and_core_for_every_core_layer() {
    let doc = "text\n\n| layer | where | may import | knows |\n| --- | --- | --- | --- |\n\
               | `math` | core | std | numbers |\n| `model` | core | `math` | models |\n\
               | `wire` | edge | core | types, `not_a_layer` in prose is not read |\n\
               | `api` | edge | core, `wire` | routes |\n\nafter";
    let table = layer_table(doc);
    let names = |n: &str| table[n].may_import.iter().cloned().collect::<Vec<_>>();
    assert_eq!(names("math"), Vec::<String>::new());
    assert_eq!(names("model"), ["math"]);
    assert_eq!(names("wire"), ["math", "model"]);
    assert_eq!(names("api"), ["math", "model", "wire"]);
    let cyclic: BTreeMap<&str, Vec<&str>> = [("a", vec!["b"]), ("b", vec!["c"]), ("c", vec!["a"])].into();
    assert_eq!(find_cycle(&cyclic), Some(vec!["a", "b", "c", "a"]));
    let acyclic: BTreeMap<&str, Vec<&str>> = [("a", vec!["b", "c"]), ("b", vec!["c"]), ("c", vec![])].into();
    assert_eq!(find_cycle(&acyclic), None);
}
