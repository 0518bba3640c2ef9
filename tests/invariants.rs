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
        ("escape-config", &["burn"][..], "the config loader takes escape-policy without its `net` feature"),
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
