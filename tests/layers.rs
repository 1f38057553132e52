//! DESIGN §1: a lower layer must not import what it may not use. The scan reads the source, so
//! a new file in a layer is covered without touching this test.

use std::path::Path;

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn violations(layer: &str, forbidden: &[&str]) -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("src")
        .join(layer);
    let mut files = Vec::new();
    if root.is_dir() {
        rust_files(&root, &mut files);
    }
    let mut bad = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for (n, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for word in forbidden {
                if code.contains(word) {
                    bad.push(format!("{}:{}: uses `{word}`", f.display(), n + 1));
                }
            }
        }
    }
    bad
}

#[test]
fn physics_layer_imports_no_io_or_async_crates() {
    let forbidden = [
        "tokio",
        "axum",
        "sqlx",
        "mcap",
        "std::fs",
        "serde_json",
        "std::net",
        "std::env",
    ];
    let bad = violations("physics", &forbidden);
    assert!(
        bad.is_empty(),
        "physics must stay free of I/O and async:\n{}",
        bad.join("\n")
    );
    // the scan itself works: it finds the file it must find
    assert!(!violations("physics", &["pub fn step"]).is_empty());
}

#[test]
fn run_layer_imports_no_service_crates() {
    let bad = violations("run", &["tokio", "axum", "sqlx"]);
    assert!(
        bad.is_empty(),
        "run must not use the service's crates:\n{}",
        bad.join("\n")
    );
}
