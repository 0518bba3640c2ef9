//! The documents a user reads agree with the repository: the specification the code and the
//! docs cite is in it (docs/SPEC.md), every "SPEC section N" points at a section it has, and
//! the defaults the docs quote (flag tables, the sampling temperature, the shipped
//! checkpoint) are the binary's.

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

/// `escape ARGS --help`: each flag's `[default: ...]`, by flag name (without the dashes).
fn help_defaults(args: &[&str]) -> std::collections::HashMap<String, String> {
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_escape")).args(args).arg("--help").output().unwrap();
    assert!(out.status.success(), "escape {args:?} --help failed");
    let text = String::from_utf8(out.stdout).unwrap();
    let mut defaults = std::collections::HashMap::new();
    let mut flag: Option<String> = None;
    let mut block = String::new();
    let mut flush = |flag: &Option<String>, block: &str| {
        if let (Some(f), Some(at)) = (flag, block.find("[default: ")) {
            let rest = &block[at + "[default: ".len()..];
            defaults.insert(f.clone(), rest[..rest.find(']').unwrap_or(rest.len())].to_string());
        }
    };
    for line in text.lines() {
        let t = line.trim_start();
        let starts = t.starts_with("--") || (t.starts_with('-') && t.get(2..4) == Some(", "));
        if starts && line.len() - t.len() <= 6 {
            flush(&flag, &block);
            let name = t.split("--").nth(1).unwrap_or("");
            flag = Some(
                name.split(|c: char| !(c.is_alphanumeric() || c == '-')).next().unwrap_or("").to_string(),
            );
            block.clear();
        }
        block.push_str(line.trim());
        block.push(' ');
    }
    flush(&flag, &block);
    defaults
}

/// Two defaults agree: the same text, or the same number (`1` and `1.0`).
fn same_default(doc: &str, code: &str) -> bool {
    doc == code || matches!((doc.parse::<f64>(), code.parse::<f64>()), (Ok(a), Ok(b)) if a == b)
}

/// The flag tables of docs/ROS2.md give each flag's default: the binary's `--help` agrees
/// (a default changed in code and not in the table, or the other way, fails here). Cells that
/// describe rather than quote a value ("off", "the table above") are not compared.
#[test]
fn documented_flag_defaults_are_the_binarys() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut compared = 0;
    let mut bad = Vec::new();
    for (doc, command) in [("docs/ROS2.md", vec!["ros2"])] {
        let defaults = help_defaults(&command);
        let text = std::fs::read_to_string(root.join(doc)).unwrap();
        for row in text.lines().filter(|l| l.starts_with("| `--")) {
            let cells: Vec<&str> = row.split(" | ").collect();
            let (Some(first), Some(default)) = (cells.first(), cells.get(2)) else { continue };
            let flags: Vec<String> = first
                .split("--")
                .skip(1)
                .map(|f| {
                    f.split(|c: char| !(c.is_alphanumeric() || c == '-')).next().unwrap_or("").to_string()
                })
                .filter(|f| !f.is_empty() && f != "set")
                .collect();
            let values: Vec<String> =
                default.split(", ").map(|v| v.trim().trim_matches('`').to_string()).collect();
            let literal =
                |v: &str| !v.is_empty() && v.chars().all(|c| c.is_alphanumeric() || "._-".contains(c));
            if flags.is_empty() || !values.iter().all(|v| literal(v)) || values.iter().any(|v| v == "off") {
                continue;
            }
            for (i, f) in flags.iter().enumerate() {
                let want = if values.len() == flags.len() { &values[i] } else { &values[0] };
                match defaults.get(f) {
                    Some(code) if same_default(want, code) => compared += 1,
                    Some(code) => bad.push(format!(
                        "{doc}: --{f} documented {want}, `escape {} --help` says {code}",
                        command.join(" ")
                    )),
                    None => bad.push(format!(
                        "{doc}: --{f} documented {want}, `escape {} --help` shows no default",
                        command.join(" ")
                    )),
                }
            }
        }
    }
    assert!(compared >= 8, "only {compared} documented defaults compared: is the table still read?");
    assert!(bad.is_empty(), "documented defaults that are not the code's:\n{}", bad.join("\n"));
}

/// What the docs say of the sampling temperature and the shipped checkpoint is what the
/// code serves: `escape serve --help`'s temperature, and the embedded checkpoint's name.
#[test]
fn documented_temperature_and_shipped_checkpoint_are_the_codes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let temperature =
        help_defaults(&["serve"]).remove("temperature").expect("escape serve --help: --temperature");
    let mut quoted = 0;
    let mut bad = Vec::new();
    let mut all = Vec::new();
    files(&root.join("docs"), &mut all);
    all.push(root.join("README.md"));
    for f in all.iter().filter(|f| f.extension().is_some_and(|e| e == "md")) {
        let text = std::fs::read_to_string(f).unwrap();
        for needle in ["by default, at temperature ", "draw from them (temperature "] {
            for (at, _) in text.match_indices(needle) {
                let rest = &text[at + needle.len()..];
                let n: String = rest.chars().take_while(|c| c.is_ascii_digit() || *c == '.').collect();
                let n = n.trim_end_matches('.');
                quoted += 1;
                if !same_default(n, &temperature) {
                    bad.push(format!("{}: \"{needle}{n}\", the code samples at {temperature}", f.display()));
                }
            }
        }
    }
    assert!(quoted >= 2, "only {quoted} quotes of the default temperature found");
    // README: "The shipped checkpoint (`checkpoints/NAME/`": the one embedded in the binary.
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let needle = "The shipped checkpoint (`checkpoints/";
    let at = readme.find(needle).expect("README names the shipped checkpoint") + needle.len();
    let name = &readme[at..at + readme[at..].find('/').unwrap()];
    let embedded = escape_serve::EMBEDDED_NAME;
    if !embedded.contains(&format!("checkpoints/{name}/")) {
        bad.push(format!(
            "README.md: the shipped checkpoint is checkpoints/{name}/, the binary embeds {embedded}"
        ));
    }
    assert!(bad.is_empty(), "docs that disagree with the code:\n{}", bad.join("\n"));
}

/// Every issue the tree cites ("issue #24", "#41's ...") is listed in docs/ISSUES.md, with
/// its title and where its work is described: the tracker itself is not public.
#[test]
fn every_issue_reference_names_an_issue_of_docs_issues_md() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let page =
        std::fs::read_to_string(root.join("docs/ISSUES.md")).expect("docs/ISSUES.md is in the repository");
    let listed: Vec<u32> = page
        .lines()
        .filter_map(|l| l.strip_prefix("| #"))
        .filter_map(|l| l.split(' ').next().and_then(|n| n.parse().ok()))
        .collect();
    assert!(listed.len() >= 20, "docs/ISSUES.md lists {} issues", listed.len());
    let mut all = Vec::new();
    files(root, &mut all);
    let (mut seen, mut bad) = (0, Vec::new());
    for f in all.iter().filter(|f| !f.ends_with("tests/docs.rs") && !f.ends_with("docs/ISSUES.md")) {
        let Ok(text) = std::fs::read_to_string(f) else { continue };
        let b = text.as_bytes();
        for (at, _) in text.match_indices('#') {
            let before_ok = at == 0 || b" (\"'`\n".contains(&b[at - 1]);
            let digits: String = text[at + 1..].chars().take_while(char::is_ascii_digit).collect();
            let after = text[at + 1 + digits.len()..].chars().next();
            if !before_ok
                || digits.is_empty()
                || digits.len() > 2
                || after.is_some_and(|c| c.is_alphanumeric())
            {
                continue;
            }
            seen += 1;
            let n: u32 = digits.parse().unwrap();
            if !listed.contains(&n) {
                bad.push(format!("{}: #{n}", f.display()));
            }
        }
    }
    assert!(seen >= 50, "only {seen} issue references found: is the search reading the tree?");
    assert!(bad.is_empty(), "references to issues docs/ISSUES.md does not list:\n{}", bad.join("\n"));
}
