//! Architecture rules of DESIGN.md, checked on the manifests and sources: dependencies point down, the
//! heavy libraries (faer, tch) enter through one crate each, every library says what it is for.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Normal (non-dev, non-build) dependency names of every crate under `crates/`, by folder name.
fn dependencies() -> BTreeMap<String, Vec<String>> {
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(root().join("crates")).unwrap() {
        let dir = entry.unwrap().path();
        let Ok(text) = std::fs::read_to_string(dir.join("Cargo.toml")) else { continue };
        let mut section = String::new();
        let mut deps = Vec::new();
        for line in text.lines().map(str::trim) {
            if line.starts_with('[') {
                section = line.trim_matches(['[', ']']).to_string();
                if let Some(name) = section.strip_prefix("dependencies.") {
                    deps.push(name.to_string());
                }
                continue;
            }
            let in_dependencies = section == "dependencies" || section.starts_with("target.") && section.ends_with(".dependencies");
            if in_dependencies && let Some((name, _)) = line.split_once('=') {
                let name = name.trim().trim_end_matches(".workspace").to_string();
                if !name.is_empty() && !name.starts_with('#') {
                    deps.push(name);
                }
            }
        }
        out.insert(dir.file_name().unwrap().to_string_lossy().into_owned(), deps);
    }
    out
}

#[test]
fn heavy_libraries_enter_through_one_crate_each() {
    let deps = dependencies();
    for k in ["mesh", "render", "loss", "init", "data", "map", "synth", "refine", "ingest", "pipeline", "terramesh"] {
        assert!(deps.contains_key(k), "crate `{k}` of DESIGN.md is missing, found {:?}", deps.keys());
    }
    for (krate, list) in &deps {
        for d in list {
            if d == "faer" {
                assert_eq!(krate, "init", "only `init` may name faer, but `{krate}` does");
            }
            if d == "tch" {
                assert!(krate == "refine" || krate == "terramesh", "only `refine` and the binary may name tch, but `{krate}` does");
            }
            // torch-sys only for the build scripts' rpath (DESIGN.md "External parts"), in the crates
            // whose binaries (tests, the Python extension) load libtorch.
            if d == "torch-sys" {
                assert!(
                    ["refine", "pipeline", "python", "terramesh"].contains(&krate.as_str()),
                    "only `refine`, `pipeline`, `python` and the binary may name torch-sys, but `{krate}` does"
                );
            }
        }
    }
}

#[test]
fn dependencies_point_down() {
    // Allowed workspace dependencies per DESIGN.md's crate table.
    let allowed: BTreeMap<&str, &[&str]> = BTreeMap::from([
        ("mesh", &[][..]),
        ("render", &["mesh"][..]),
        ("loss", &["mesh", "render"][..]),
        ("init", &["mesh", "render", "loss"][..]),
        ("data", &["mesh", "render"][..]),
        ("synth", &["mesh", "render", "data"][..]),
        ("map", &["mesh", "render"][..]),
        ("ingest", &["mesh", "data"][..]),
        ("refine", &["mesh", "render", "loss", "init", "data"][..]),
        ("pipeline", &["mesh", "data", "init", "refine", "map"][..]),
        ("python", &["mesh", "render", "loss", "init", "data", "refine", "map", "pipeline"][..]),
        ("terramesh", &["mesh", "render", "loss", "init", "data", "refine", "map", "synth", "ingest", "pipeline"][..]),
    ]);
    for (krate, list) in dependencies() {
        let ok = allowed.get(krate.as_str()).unwrap_or_else(|| panic!("crate `{krate}` is not in DESIGN.md's map"));
        for d in list.iter().filter_map(|d| d.strip_prefix("terramesh-")) {
            assert!(ok.contains(&d), "`{krate}` must not depend on `{d}` (allowed: {ok:?})");
        }
    }
}

#[test]
fn every_library_opens_with_its_purpose() {
    for entry in std::fs::read_dir(root().join("crates")).unwrap() {
        let lib = entry.unwrap().path().join("src/lib.rs");
        if let Ok(text) = std::fs::read_to_string(&lib) {
            let first = text.lines().next().unwrap_or("");
            assert!(first.starts_with("//!"), "{} must open with a `//!` paragraph", lib.display());
            let para: usize = text.lines().take_while(|l| l.starts_with("//!")).map(str::len).sum();
            assert!(para > 120, "{}: the opening paragraph should say what the crate is and is not for", lib.display());
        }
    }
}

#[test]
fn the_map_stays_light() {
    // `map` is usable without libtorch or faer: a mapping engineer links it with `mesh` alone.
    let deps = dependencies();
    for d in &deps["map"] {
        assert!(!["faer", "tch", "torch-sys", "terramesh-init", "terramesh-refine", "terramesh-data"].contains(&d.as_str()), "`map` must not depend on {d}");
    }
}

#[test]
fn only_the_bindings_name_pyo3() {
    for (krate, list) in dependencies() {
        for d in list.iter().filter(|d| ["pyo3", "numpy"].contains(&d.as_str())) {
            assert_eq!(krate, "python", "only `python` may name {d}, but `{krate}` does");
        }
    }
}

#[test]
fn xtask_never_links_libtorch() {
    let text = std::fs::read_to_string(root().join("xtask/Cargo.toml")).unwrap();
    for banned in ["tch", "torch-sys", "terramesh-refine", "terramesh\""] {
        assert!(!text.contains(banned), "xtask must not depend on {banned}");
    }
}

/// Every `.rs` file under `dir`, recursively.
fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn errors_say_each_cause_once() {
    // The rule (docs/ARCHITECTURE.md, "Errors"): a library error's message includes its cause, so no
    // variant also returns the cause from `source()` (the CLI prints `{:#}`, which would say it twice).
    // Hence no `#[source]`, no field named `source` (thiserror's implicit source), and `#[from]` only on
    // `#[error(transparent)]` variants, which forward message and source unchanged.
    let mut files = Vec::new();
    rust_files(&root().join("crates"), &mut files);
    let mut checked = 0;
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        if !text.contains("thiserror::Error") {
            continue;
        }
        checked += 1;
        let mut last_error_attr = String::new();
        for (i, line) in text.lines().enumerate() {
            let t = line.trim();
            let at = format!("{}:{}", file.display(), i + 1);
            if t.starts_with("#[error(") {
                last_error_attr = t.to_string();
            }
            assert!(!t.contains("#[source]"), "{at}: `#[source]` on an error whose message already says its cause");
            assert!(!(t.starts_with("source: ") && t.ends_with(',')), "{at}: a field named `source` is an implicit #[source]");
            if t.contains("#[from]") {
                assert!(last_error_attr.starts_with("#[error(transparent)]"), "{at}: `#[from]` outside an `#[error(transparent)]` variant");
            }
        }
    }
    assert!(checked >= 8, "found only {checked} error modules");
}
