//! ARCHITECTURE.md's dependency invariants, read from `cargo tree`: a crate that gains a
//! dependency its invariant forbids fails here, not in a reviewer's reading.

use std::process::Command;

/// The crates `krate` links (normal dependencies, the whole tree, features as built).
fn tree(krate: &str) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["tree", "-p", krate, "-e", "normal", "--prefix", "none", "--locked", "--offline"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    assert!(out.status.success(), "cargo tree -p {krate}: {}", String::from_utf8_lossy(&out.stderr));
    let mut names: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect();
    names.sort();
    names.dedup();
    names
}

#[test]
fn crates_link_only_what_their_invariants_allow() {
    for (krate, forbidden, why) in [
        (
            "escape-sim",
            &["tokio", "tonic", "hyper", "burn", "escape-policy", "escape-proto"][..],
            "the simulator depends on no async runtime, no gRPC and no neural network crate",
        ),
        (
            "escape-config",
            &["burn", "tonic", "tokio", "escape-proto"][..],
            "the config loader takes escape-policy without its `net` feature and escape-replay without `grpc`",
        ),
        (
            "escape-eval",
            &["tonic", "tokio", "hyper", "escape-proto"][..],
            "the evaluator has no gRPC and no async runtime",
        ),
        (
            "escape-proto",
            &["burn", "escape-sim", "escape-policy"][..],
            "the wire knows nothing of burn or of the simulator",
        ),
        ("escape-replay", &["burn"][..], "the replay stores bytes and floats, never a network"),
    ] {
        let linked = tree(krate);
        assert!(linked.iter().any(|n| n == krate), "cargo tree -p {krate} lists {krate}: {linked:?}");
        let bad: Vec<&&str> = forbidden.iter().filter(|f| linked.iter().any(|n| n == **f)).collect();
        assert!(bad.is_empty(), "{krate} links {bad:?}, but {why} (ARCHITECTURE.md)");
    }
}

/// The library sources of every crate of the workspace (each crate's `src/`, without the
/// generated protobuf code), with each file's text up to its `#[cfg(test)]` module.
/// `text` without its `#[cfg(test)] mod … { … }` blocks, wherever they stand: library code
/// after a mid-file test module is read too (braces counted; string literals with
/// unbalanced braces in test modules would fool it, and the test below checks it on itself).
fn without_test_modules(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(at) = rest.find("#[cfg(test)]") {
        out.push_str(&rest[..at]);
        let after = &rest[at..];
        let Some(open) = after.find('{') else { return out };
        if !after[..open].contains("mod ") {
            // Another item under the attribute (a use, a fn): left in, the attribute dropped.
            rest = &after["#[cfg(test)]".len()..];
            continue;
        }
        let mut depth = 0usize;
        let mut end = after.len();
        for (i, c) in after[open..].char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        end = open + i + 1;
                        break;
                    }
                }
                _ => {}
            }
        }
        rest = &after[end..];
    }
    out.push_str(rest);
    out
}

#[test]
fn the_ratchet_reads_library_code_after_a_test_module() {
    let text = "fn a() { x.expect(\"1\"); }\n#[cfg(test)]\nmod tests {\n fn t() { y.expect(\"t\"); { } }\n}\nfn b() { z.expect(\"2\"); }\n";
    let lib = without_test_modules(text);
    assert_eq!(lib.matches(".expect(").count(), 2, "{lib}");
    assert!(lib.contains("fn b()") && !lib.contains("fn t()"));
}

fn library_sources() -> Vec<(std::path::PathBuf, String)> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut dirs = vec![root.join("src")];
    for c in ["sim", "policy", "replay", "config", "eval", "proto", "actor", "learner", "serve", "ros2"] {
        dirs.push(root.join(c).join("src"));
    }
    let mut out = Vec::new();
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.unwrap().path();
            if p.is_dir() {
                if p.file_name().is_some_and(|n| n != "gen") {
                    dirs.push(p);
                }
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                out.push((p, without_test_modules(&text)));
            }
        }
    }
    out
}

/// Library code states its invariants as errors or handled cases; `.expect(` is kept only
/// where an invariant truly holds (each says why), at most 15 in all (issue #28).
#[test]
fn library_code_expects_only_where_an_invariant_holds() {
    let mut found = Vec::new();
    for (path, lib) in library_sources() {
        for (n, line) in lib.lines().enumerate() {
            if line.contains(".expect(") && !line.trim_start().starts_with("//") {
                found.push(format!("{}:{}: {}", path.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        found.len() <= 15,
        "{} `.expect(` in library code (at most 15):\n{}",
        found.len(),
        found.join("\n")
    );
}
