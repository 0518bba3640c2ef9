//! ARCHITECTURE.md's dependency invariants, read from `cargo tree`: a crate that gains a
//! dependency its invariant forbids fails here, not in a reviewer's reading.
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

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
        (
            "escape",
            &["tempfile", "proptest"][..],
            "test-only crates are dev-dependencies: the binary and its images never link them",
        ),
    ] {
        let linked = tree(krate);
        assert!(linked.iter().any(|n| n == krate), "cargo tree -p {krate} lists {krate}: {linked:?}");
        let bad: Vec<&&str> = forbidden.iter().filter(|f| linked.iter().any(|n| n == **f)).collect();
        assert!(bad.is_empty(), "{krate} links {bad:?}, but {why} (ARCHITECTURE.md)");
    }
}

/// The library sources of every crate of the workspace (each crate's `src/`, without the
/// generated protobuf code).
fn library_sources() -> Vec<(std::path::PathBuf, String)> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut dirs = vec![root.join("src")];
    for c in MEMBERS {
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
                out.push((p, text));
            }
        }
    }
    out
}

const MEMBERS: [&str; 11] =
    ["sim", "policy", "replay", "config", "eval", "proto", "actor", "learner", "serve", "evaluator", "ros2"];

/// The lints are configuration (`[workspace.lints]`: `unsafe_code` denied, clippy's
/// `expect_used`), and every crate takes them: a crate that drops `[lints] workspace = true`
/// would leave the compiler's checks, which this test cannot replace, blind to it.
#[test]
fn every_crate_takes_the_workspace_lints() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let top = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    for needle in
        ["[workspace.lints.rust]\nunsafe_code = \"deny\"", "[workspace.lints.clippy]\nexpect_used = \"warn\""]
    {
        assert!(top.contains(needle), "Cargo.toml has lost {needle:?}");
    }
    for c in std::iter::once(".").chain(MEMBERS) {
        let manifest = std::fs::read_to_string(root.join(c).join("Cargo.toml")).unwrap();
        assert!(
            manifest.contains("[lints]\nworkspace = true"),
            "{c}/Cargo.toml does not take the workspace lints"
        );
    }
}

/// Library code states its invariants as errors or handled cases: clippy refuses `.expect(`
/// (`-D warnings` in CI) but where an invariant truly holds, each site an
/// `#[expect(clippy::expect_used, reason = "...")]` that says which, at most 15 in all; and
/// `unsafe` is in the two places that need it only (gemm's kernels, SIGPIPE's disposition).
#[test]
fn library_code_expects_only_where_an_invariant_holds() {
    let (mut expects, mut unsafes) = (Vec::new(), Vec::new());
    for (path, text) in library_sources() {
        let rel = path.strip_prefix(env!("CARGO_MANIFEST_DIR")).unwrap().display().to_string();
        // Without whitespace: rustfmt may break an attribute over lines.
        let compact: String = text.split_whitespace().collect();
        for kept in ["#[expect(clippy::expect_used", "#[allow(clippy::expect_used"] {
            for (at, _) in compact.match_indices(kept) {
                let rest = &compact[at + kept.len()..];
                assert!(rest.starts_with(",reason=\""), "{rel}: a kept .expect( says why (reason = ...)");
                expects.push(format!("{rel}: {}", &rest[..rest.find(')').unwrap_or(rest.len())]));
            }
        }
        if compact.contains("expect(unsafe_code") || compact.contains("allow(unsafe_code") {
            unsafes.push(rel.clone());
        }
    }
    assert!(
        expects.len() <= 15,
        "{} kept `.expect(` sites (at most 15):\n{}",
        expects.len(),
        expects.join("\n")
    );
    unsafes.sort();
    assert_eq!(unsafes, ["policy/src/fused/kernels.rs", "src/main.rs"], "unsafe code outside its two places");
}

/// The binary is argument parsing and wiring (issue #44 item 5): every training loop runs in
/// escape-learner (`Training`, `Learning`), the evaluator role in escape-evaluator, the
/// evaluation pipeline and the scene sets in escape-eval. A ratchet on `src/`'s size (it
/// only comes down: the target, under 1,200 lines, is met) and no learner loop in it.
#[test]
fn the_binary_stays_thin() {
    const MAX_LINES: usize = 1_199;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut dirs = vec![root];
    let (mut lines, mut loops) = (0, Vec::new());
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                lines += text.lines().count();
                for needle in ["Learning::start", ".update(&", "fn drive", "collect_rollout"] {
                    if text.contains(needle) {
                        loops.push(format!("{}: {needle}", p.display()));
                    }
                }
            }
        }
    }
    assert!(
        lines <= MAX_LINES,
        "src/ is {lines} lines, over the ratchet's {MAX_LINES}: move the logic into a crate"
    );
    assert!(loops.is_empty(), "a learner loop in the binary: {loops:?}");
}

/// `text` without its `#[cfg(test)] mod ... { ... }` blocks (each ends at the first `}` in
/// column 0 after it, as rustfmt writes them) and without comments.
fn library_code(text: &str) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(at) = rest.find("#[cfg(test)]\nmod ") {
        out.push_str(&rest[..at]);
        rest = rest[at..].find("\n}\n").map_or("", |end| &rest[at + end + 3..]);
    }
    out.push_str(rest);
    out.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .filter(|l| !l.trim().is_empty())
        .collect::<Vec<_>>()
        .join("\n")
}

/// escape-policy's modules and the files of each (`src/x.rs`, or every file under `src/x/`).
fn policy_modules() -> std::collections::BTreeMap<String, Vec<std::path::PathBuf>> {
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policy/src");
    let mut mods = std::collections::BTreeMap::<String, Vec<std::path::PathBuf>>::new();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_stem().unwrap().to_string_lossy().to_string();
        if p.is_dir() {
            let files = std::fs::read_dir(&p).unwrap().map(|e| e.unwrap().path()).filter(|f| f.is_file());
            mods.entry(name).or_default().extend(files);
        } else if name != "lib" && p.extension().is_some_and(|x| x == "rs") {
            mods.entry(name).or_default().push(p);
        }
    }
    mods
}

/// Issue #44 item 1: the policy's modules import in one direction (the fused passes know
/// networks, not SAC; SAC knows no weights format), and no file of it holds more than 800
/// lines of library code (tests and comments aside), so the SAC update reads in one place.
#[test]
fn the_policy_crate_imports_in_one_direction_and_its_files_stay_small() {
    let mods = policy_modules();
    assert!(mods.contains_key("sac") && mods.contains_key("fused"), "{:?}", mods.keys());
    let mut uses = std::collections::BTreeMap::<&str, std::collections::BTreeSet<&str>>::new();
    let mut big = Vec::new();
    for (m, files) in &mods {
        for f in files {
            let code = library_code(&std::fs::read_to_string(f).unwrap());
            if code.lines().count() > 800 {
                big.push(format!("{}: {} lines", f.display(), code.lines().count()));
            }
            for (at, _) in code.match_indices("crate::") {
                let name: String =
                    code[at + 7..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                if let Some((other, _)) = mods.get_key_value(&name)
                    && other != m
                {
                    uses.entry(m.as_str()).or_default().insert(other.as_str());
                }
            }
        }
    }
    assert!(big.is_empty(), "policy files over 800 lines of library code: {big:?}");
    // Depth-first: a module met again while still on the path closes a circle.
    fn visit<'a>(
        m: &'a str,
        uses: &std::collections::BTreeMap<&'a str, std::collections::BTreeSet<&'a str>>,
        path: &mut Vec<&'a str>,
        done: &mut std::collections::BTreeSet<&'a str>,
    ) {
        if let Some(at) = path.iter().position(|p| *p == m) {
            panic!("escape-policy's modules import in a circle: {} -> {m}", path[at..].join(" -> "));
        }
        if !done.insert(m) {
            return;
        }
        path.push(m);
        for next in uses.get(m).into_iter().flatten() {
            visit(next, uses, path, done);
        }
        path.pop();
    }
    let mut done = std::collections::BTreeSet::new();
    for m in mods.keys() {
        visit(m, &uses, &mut Vec::new(), &mut done);
    }
    // The direction itself: the passes know no losses, SAC no weights format.
    for (from, to) in [("fused", "sac"), ("sac", "weights"), ("sac", "inference"), ("weights", "inference")] {
        assert!(!uses.get(from).is_some_and(|u| u.contains(to)), "escape-policy's {from} imports {to}");
    }
}
