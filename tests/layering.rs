//! The module layering of `src/`, read from the source: every `crate::<module>` path a module
//! names (in `use` items, paths and doc links alike) must point to a module it may build on.
//!
//! From the bottom: `simd` (vector-width dispatch), `decode`, `can`, `guidance`, `vlm` → `model` (the seam) → `pack` → `pipeline` (the real
//! model); `server` and `eval` build on those and never on each other; `cli` and the binaries
//! compose everything.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use regex::Regex;

/// The top-level modules each module may name. A module may always name itself.
fn allowed() -> BTreeMap<&'static str, &'static [&'static str]> {
    BTreeMap::from([
        ("simd", &[][..]),
        ("decode", &[][..]),
        ("can", &[][..]),
        ("guidance", &["decode", "simd"][..]),
        ("vlm", &["decode", "simd"][..]),
        ("model", &["can"][..]),
        ("pack", &["can", "model"][..]),
        (
            "pipeline",
            &["decode", "can", "guidance", "vlm", "model", "pack", "simd"][..],
        ),
        ("server", &["decode", "can", "model"][..]),
        ("eval", &["decode", "can", "model", "pack"][..]),
        (
            "cli",
            &[
                "decode", "can", "guidance", "vlm", "model", "pack", "pipeline", "server", "eval",
                "simd",
            ][..],
        ),
    ])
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

/// The top-level module a file of `src/` belongs to (`src/server/api/mod.rs` → `server`,
/// `src/model.rs` → `model`); `None` for the crate root, `main.rs` and `src/bin/`.
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    match first.as_str() {
        "lib.rs" | "main.rs" | "bin" => None,
        f => Some(f.trim_end_matches(".rs").to_string()),
    }
}

/// Every `crate::<module>` named in `text`, with `use crate::{a, b::c}` groups expanded.
fn named_modules(text: &str) -> Vec<String> {
    let path = Regex::new(r"\bcrate::([a-z_]+)").unwrap();
    let group = Regex::new(r"\bcrate::\{([^}]*)").unwrap();
    let head = Regex::new(r"(?:^|,)\s*([a-z_]+)").unwrap();
    let mut names: Vec<String> = path.captures_iter(text).map(|c| c[1].to_string()).collect();
    for g in group.captures_iter(text) {
        names.extend(head.captures_iter(&g[1]).map(|c| c[1].to_string()));
    }
    names
}

#[test]
fn every_module_names_only_the_modules_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let allowed = allowed();
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut violations = Vec::new();
    let mut seen = BTreeMap::<String, usize>::new();
    for file in &files {
        let Some(module) = module_of(&src, file) else {
            continue;
        };
        let may = allowed.get(module.as_str()).unwrap_or_else(|| {
            panic!(
                "{}: module `{module}` has no place in the layering",
                file.display()
            )
        });
        *seen.entry(module.clone()).or_default() += 1;
        let text = std::fs::read_to_string(file).unwrap();
        for named in named_modules(&text) {
            if named != module
                && allowed.contains_key(named.as_str())
                && !may.contains(&named.as_str())
            {
                violations.push(format!(
                    "{} ({module}) names crate::{named}",
                    file.display()
                ));
            }
        }
    }
    assert!(
        violations.is_empty(),
        "layering broken:\n{}",
        violations.join("\n")
    );
    // The scan really read every layer (a moved folder would otherwise pass unseen).
    for module in allowed.keys() {
        assert!(
            seen.contains_key(*module),
            "no source file of `{module}` found"
        );
    }
}

#[test]
fn the_scan_sees_paths_groups_and_doc_links() {
    let names = named_modules(
        "use crate::server::api;\nuse crate::{eval::runner, model};\n/// See [`crate::pack::ModelPack`].",
    );
    assert_eq!(names, ["server", "pack", "eval", "model"]);
}
