//! The layers' invariants, checked on the source (`ARCHITECTURE.md`):
//!
//! - the engine, the modules from `units` to `evaluation` (with `report`, `wire`, `problem` and
//!   `fhir`, which turn engine values into documents), never reaches the application layer, the
//!   store or a facade, and never touches HTTP, SQL, a runtime or a clock;
//! - a facade (`api`, `http`, `cds`, `ui`, `commands`, the binary) reaches storage only through the
//!   application layer: it never names the store or SQL.
//!
//! Test modules are exempt: a test may drive the service to get a real answer.

use std::path::{Path, PathBuf};

/// The modules the invariant covers (a directory or a single file under `src/`).
const ENGINE: [&str; 13] = [
    "units.rs",
    "window",
    "model",
    "control",
    "protocol",
    "advice.rs",
    "sim",
    "evaluation",
    "local_time.rs",
    "report",
    "wire",
    "problem.rs",
    "fhir",
];

/// What the engine may not name, with why.
const FORBIDDEN: [(&str, &str); 14] = [
    ("crate::service", "the application layer"),
    ("crate::store", "the store"),
    ("crate::api", "the HTTP facade"),
    ("crate::ui", "the pages"),
    ("crate::cds", "the CDS Hooks facade"),
    ("crate::commands", "the command line"),
    ("axum::", "HTTP"),
    ("tower_http::", "HTTP"),
    ("reqwest::", "the network"),
    ("sqlx::", "SQL"),
    ("tokio::", "a runtime"),
    ("now_utc(", "the clock"),
    ("SystemTime::now", "the clock"),
    ("Instant::now", "the clock"),
];

/// The facades (a directory or a single file under `src/`).
const FACADES: [&str; 6] = ["api", "http", "cds", "ui", "commands", "main.rs"];

/// What a facade may not name, with why.
const FACADE_FORBIDDEN: [(&str, &str); 3] = [
    ("crate::store", "the store (go through the service)"),
    ("glycemic_cds::store", "the store (go through the service)"),
    ("sqlx::", "SQL"),
];

fn rust_files(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(path).into_iter().flatten().flatten().map(|e| e.path()).collect();
        entries.sort();
        for p in entries {
            rust_files(&p, out);
        }
    } else if path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_path_buf());
    }
}

/// The text of a source file before its test module (by this crate's habit, the last item).
fn outside_tests(text: &str) -> &str {
    text.find("#[cfg(test)]").map_or(text, |k| &text[..k])
}

/// Every `(file, line, pattern, why)` where an engine file names something it may not.
fn violations(src: &Path) -> Vec<(String, usize, &'static str, &'static str)> {
    violations_of(src, &ENGINE, &FORBIDDEN)
}

/// Every `(file, line, pattern, why)` where a file of `modules` names one of `forbidden`.
fn violations_of(
    src: &Path,
    modules: &[&str],
    forbidden: &[(&'static str, &'static str)],
) -> Vec<(String, usize, &'static str, &'static str)> {
    let mut files = Vec::new();
    for m in modules {
        rust_files(&src.join(m), &mut files);
    }
    let mut found = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap_or_default();
        for (k, line) in outside_tests(&text).lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for &(pattern, why) in forbidden {
                if code.contains(pattern) {
                    found.push((file.display().to_string(), k + 1, pattern, why));
                }
            }
        }
    }
    found
}

/// The source files of `modules` under `src/`, checked to be there (at least `at_least`), so
/// that a check over them cannot pass by reading nothing.
fn files_of(src: &Path, modules: &[&str], at_least: usize) -> usize {
    let mut files = Vec::new();
    for m in modules {
        rust_files(&src.join(m), &mut files);
    }
    assert!(files.len() >= at_least, "only {} files of {modules:?} under {}", files.len(), src.display());
    files.len()
}

#[test]
fn the_engine_reaches_no_service_store_facade_network_or_clock() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    files_of(&src, &ENGINE, 41);
    let found = violations(&src);
    assert!(found.is_empty(), "the engine reaches outside itself: {found:#?}");
}

#[test]
fn the_facades_reach_storage_only_through_the_service() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    files_of(&src, &FACADES, 21);
    let found = violations_of(&src, &FACADES, &FACADE_FORBIDDEN);
    assert!(found.is_empty(), "a facade reaches the store: {found:#?}");
}

#[test]
fn the_check_sees_a_forbidden_name_and_ignores_tests_and_comments() {
    let dir = std::env::temp_dir().join(format!("glycemic-cds-layering-{}", std::process::id()));
    let model = dir.join("model");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(
        model.join("bad.rs"),
        "// crate::store in a comment is fine\nfn f() { crate::service::advise(); }\n\
         #[cfg(test)]\nmod tests { fn g() { crate::store::open(); } }\n",
    )
    .unwrap();
    let found = violations(&dir);
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!((found[0].1, found[0].2), (2, "crate::service"));
}
