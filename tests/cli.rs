//! The `escape` binary as a user runs it.

use std::process::Command;

fn escape(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_escape")).args(args).env_remove("ESCAPE_CONFIG").output().unwrap()
}

#[test]
fn help_lists_every_role() {
    let out = escape(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in ["train", "replay", "learner", "actor", "eval", "serve", "scenarios", "bench", "config"] {
        assert!(text.contains(cmd), "--help lacks {cmd}:\n{text}");
    }
}

#[test]
fn pending_subcommands_say_so_and_fail() {
    let out = escape(&["train"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not implemented yet") && err.contains("#6"), "{err}");
    let help = escape(&["serve", "--help"]);
    assert!(String::from_utf8_lossy(&help.stdout).contains("not implemented yet"));
}

#[test]
fn config_check_names_the_bad_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[lidar]\nbeams = 0\n").unwrap();
    let out = escape(&["--config", path.to_str().unwrap(), "config", "check"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("lidar.beams") && err.contains("bad.toml"), "{err}");
    let ok = escape(&["config", "check", "--set", "robot.v_max=0.2"]);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let shown = escape(&["config", "show", "--set", "robot.v_max=0.2"]);
    assert!(String::from_utf8_lossy(&shown.stdout).contains("v_max = 0.2"));
}

#[test]
fn bench_sim_prints_its_figure() {
    let out = escape(&["bench", "sim", "--steps", "2000"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("steps/s") && text.contains("lidar scan"), "{text}");
}
