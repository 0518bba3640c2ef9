//! The documents a user reads agree with the repository: the specification the code and the
//! docs cite is in it (docs/SPEC.md), and every "SPEC section N" points at a section it has.

use std::path::{Path, PathBuf};

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let p = e.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if p.is_dir() {
            if !matches!(name, "target" | "third_party" | ".git" | "runs" | "node_modules") {
                files(&p, out);
            }
        } else if ["md", "rs", "toml", "sh", "py", "yml", "yaml", "proto"]
            .iter()
            .any(|x| p.extension().is_some_and(|e| e == *x))
        {
            out.push(p);
        }
    }
}

#[test]
fn every_spec_reference_names_a_section_of_docs_spec_md() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let spec = std::fs::read_to_string(root.join("docs/SPEC.md")).expect("docs/SPEC.md is in the repository");
    let sections: Vec<u32> = spec
        .lines()
        .filter_map(|l| l.strip_prefix("## "))
        .filter_map(|l| l.split('.').next().and_then(|n| n.trim().parse().ok()))
        .collect();
    assert_eq!(sections, (1..=11).collect::<Vec<_>>(), "docs/SPEC.md's numbered sections");
    let mut all = Vec::new();
    files(root, &mut all);
    let mut bad = Vec::new();
    let mut seen = 0;
    for f in &all {
        if f.ends_with("tests/docs.rs") {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(f) else { continue };
        for needle in ["SPEC section ", "SPEC §", "SPEC sections "] {
            for (at, _) in text.match_indices(needle) {
                let rest = &text[at + needle.len()..];
                let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
                seen += 1;
                match digits.parse::<u32>() {
                    Ok(n) if sections.contains(&n) => {}
                    _ => bad.push(format!("{}: {needle}{}", f.display(), &rest[..rest.len().min(12)])),
                }
            }
        }
        // The specification is docs/SPEC.md: no file points a reader at a copy outside it.
        if text.contains("../shared/SPEC.md") {
            bad.push(format!(
                "{}: points at ../shared/SPEC.md (docs/SPEC.md is the repository's)",
                f.display()
            ));
        }
    }
    assert!(seen >= 10, "only {seen} SPEC references found: is the search reading the tree?");
    assert!(bad.is_empty(), "references a reader cannot follow:\n{}", bad.join("\n"));
}
