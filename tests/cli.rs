//! The `escape` binary as a user runs it.

mod common;
use common::free_port;

use std::process::Command;

fn escape(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_escape")).args(args).env_remove("ESCAPE_CONFIG").output().unwrap()
}

/// `escape scenarios families --family FAMILY --count COUNT --out OUT`, which must succeed.
fn write_family(out: &std::path::Path, family: &str, count: &str) {
    let o = escape(&[
        "scenarios",
        "families",
        "--out",
        out.to_str().unwrap(),
        "--family",
        family,
        "--count",
        count,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn help_lists_every_role() {
    let out = escape(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in
        ["train", "replay", "learner", "actor", "status", "eval", "serve", "scenarios", "bench", "config"]
    {
        assert!(text.contains(cmd), "--help lacks {cmd}:\n{text}");
    }
}

#[test]
fn bad_tls_and_token_files_stop_the_process_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    std::fs::write(p("junk.pem"), "not a certificate\n").unwrap();
    std::fs::write(p("short"), "abc\n").unwrap();
    let made = escape(&["certs", "--out", &p("c"), "--hosts", "localhost"]);
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    // A bad option is named before the folder is looked at: --if-missing on a folder that
    // has its files does not hide a --days or --hosts nobody could use.
    let out_dir = p("c");
    for (flag, value) in [("--days", "0"), ("--hosts", " ")] {
        let mut args = vec!["certs", "--out", &out_dir, "--if-missing"];
        args.extend([flag, value]);
        if flag == "--days" {
            args.extend(["--hosts", "localhost"]);
        }
        let out = escape(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(flag), "{args:?}: {err}");
    }
    let (cert, key, other_key) = (p("c/server.pem"), p("c/server-key.pem"), p("c/client-key.pem"));
    let (junk, missing, short) = (p("junk.pem"), p("missing.pem"), p("short"));
    let cases: [(Vec<&str>, &str); 7] = [
        (vec!["--tls-cert", &cert], "--tls-cert needs --tls-key"),
        (vec!["--tls-key", &key], "--tls-key needs --tls-cert"),
        (vec!["--tls-cert", &junk, "--tls-key", &key], "junk.pem: not a PEM file with a CERTIFICATE"),
        (
            vec!["--tls-cert", &cert, "--tls-key", &other_key],
            "--tls-key is not the private key of --tls-cert",
        ),
        (vec!["--tls-client-ca", &cert], "--tls-client-ca needs --tls-cert"),
        (vec!["--tls-ca", &missing], "--tls-ca"),
        (vec!["--token-file", &short], "16 to 4096"),
    ];
    for (flags, says) in cases {
        let args: Vec<&str> = flags.iter().copied().chain(["status", "127.0.0.1:1"]).collect();
        let out = escape(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{flags:?}: {err}");
        assert!(err.contains(says) && !err.contains("not reachable"), "{flags:?}: {err}");
    }
    // A right pair starts (the status call then fails on the port, not on the files).
    let ok = escape(&[
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-ca",
        &p("c/ca.pem"),
        "status",
        "127.0.0.1:1",
    ]);
    assert!(
        String::from_utf8_lossy(&ok.stderr).contains("not reachable"),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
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

#[test]
fn scenarios_generate_show_render_and_import() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sets");
    let o = escape(&[
        "scenarios",
        "generate",
        "--out",
        out.to_str().unwrap(),
        "--set",
        "scenarios.train=10",
        "--set",
        "scenarios.test=5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("first-attempt agreement") && text.contains("test: 5 scenarios"), "{text}");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["test"]["count"], 5);
    let mut files: Vec<_> = std::fs::read_dir(out.join("test")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    assert_eq!(files.len(), 5);
    assert_eq!(std::fs::read_dir(out.join("train")).unwrap().count(), 10);

    let o = escape(&["scenarios", "show", files[4].to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && text.contains("N+C+S+L") && text.contains("exit width"), "{text}");

    let png = dir.path().join("s.png");
    let o = escape(&["scenarios", "render", files[2].to_str().unwrap(), "--out", png.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 2000);

    // A broken file: the error names it, and show fails.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"format\": \"escape-scenario\", \"version\": 2}").unwrap();
    let o = escape(&["scenarios", "show", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.json"));

    // A Nav2 map: a 3 m x 2 m room of 5 cm pixels.
    let (w, h) = (60usize, 40usize);
    let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
    for r in 0..h {
        for c in 0..w {
            pgm.push(if r == 0 || c == 0 || r == h - 1 || c == w - 1 { 0 } else { 254 });
        }
    }
    std::fs::write(dir.path().join("map.pgm"), pgm).unwrap();
    std::fs::write(dir.path().join("map.yaml"), "image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").unwrap();
    let imported = dir.path().join("imported.json");
    let o = escape(&[
        "scenarios",
        "import-map",
        dir.path().join("map.yaml").to_str().unwrap(),
        "--start",
        "0.6,1.0,0",
        "--target",
        "2.4,1.0,3.14",
        "--out",
        imported.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(escape(&["scenarios", "show", imported.to_str().unwrap()]).status.success());
    let o = escape(&[
        "scenarios",
        "import-map",
        "x.yaml",
        "--start",
        "0,0",
        "--target",
        "1,1,0",
        "--out",
        "y.json",
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("x,y,theta"));
}

#[test]
fn eval_prints_tables_and_writes_json_mcap_and_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let mcap = dir.path().join("mcap");
    let pngs = dir.path().join("png");
    let sets = dir.path().join("sets");
    let o = escape(&[
        "scenarios",
        "generate",
        "--only",
        "test",
        "--out",
        sets.to_str().unwrap(),
        "--set",
        "scenarios.test=10",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = escape(&[
        "eval",
        "--scenarios",
        sets.to_str().unwrap(),
        "--methods",
        "ros-nav@0.20,rrt@0.18",
        "--per-category",
        "2",
        "--set",
        "scenarios.test=10",
        "--json",
        json.to_str().unwrap(),
        "--mcap",
        mcap.to_str().unwrap(),
        "--render",
        pngs.to_str().unwrap(),
        "--mcap-every",
        "5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("Table I") && text.contains("Table II") && text.contains("| N+C+S+L |"), "{text}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["episodes"], 10);
    assert_eq!(report["methods"].as_array().unwrap().len(), 2);
    assert_eq!(report["results"]["rrt@0.18"].as_array().unwrap().len(), 10);
    // Episodes 0 and 5 of each method are logged and drawn.
    assert_eq!(std::fs::read_dir(&mcap).unwrap().count(), 4);
    assert_eq!(std::fs::read_dir(&pngs).unwrap().count(), 4);
    // An episode's trajectory drawn over its scenario, from the MCAP log.
    let report_results = report["results"]["rrt@0.18"].as_array().unwrap();
    let scenario_index = report_results[5]["scenario"].as_u64().unwrap() as usize;
    let mut files: Vec<_> =
        std::fs::read_dir(sets.join("test")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let traj = dir.path().join("traj.png");
    let o = escape(&[
        "scenarios",
        "render",
        files[scenario_index].to_str().unwrap(),
        "--mcap",
        mcap.join("rrt-0.18-episode-0005.mcap").to_str().unwrap(),
        "--out",
        traj.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(&std::fs::read(&traj).unwrap()[..4], b"\x89PNG");
    let o = escape(&["eval", "--methods", "dwa@0.2", "--per-category", "1"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("unknown method \"dwa@0.2\""));
}

#[test]
fn eval_measures_the_training_guide_and_its_narrow_fallback() {
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &[&str], name: &str| {
        let json = dir.path().join(name);
        let mut args = extra.to_vec();
        args.extend(["eval", "--methods", "guide", "--per-category", "10", "--json", json.to_str().unwrap()]);
        let o = escape(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let episodes = r["results"]["guide"].as_array().unwrap().clone();
        assert_eq!(episodes.len(), 50);
        // (planned, succeeded) over the four narrow categories.
        let narrow: Vec<_> = episodes.iter().filter(|e| e["category"] != "simple").collect();
        let planned = narrow.iter().filter(|e| e["planned"] == true).count();
        let escaped = narrow.iter().filter(|e| e["outcome"] == "success").count();
        (planned, escaped)
    };
    // SPEC's guide (the default: the circumscribed inflation alone) finds no way out of a
    // narrow exit.
    let (planned, escaped) = run(&[], "spec.json");
    assert_eq!((planned, escaped), (0, 0));
    // The widest-path fallback plans every one, and drives most of them out.
    let (planned, escaped) = run(&["--set", "guide.min_inflation=0.18"], "narrow.json");
    assert_eq!(planned, 40);
    assert!(escaped >= 24, "the fallback guide escaped only {escaped} of 40 narrow episodes");
}

#[test]
fn train_writes_a_run_that_eval_can_load() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = escape(&[
        "train",
        "--method",
        "ours",
        "--env-steps",
        "400",
        "--eval-every",
        "0",
        "--set",
        "replay.min_size=200",
        "--envs",
        "2",
        "--categories",
        "simple",
        "--out",
        run.to_str().unwrap(),
        "--set",
        "policy.batch=32",
        "--set",
        "scenarios.train=20",
        "--set",
        "families.per_family=5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["learner.ckpt", "actor.weights", "curve.csv", "config.toml"] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    // The default method (PPO) never trains over a SAC run's folder: refused by name.
    let before = std::fs::read(run.join("actor.weights")).unwrap();
    let r = escape(&["train", "--env-steps", "16", "--out", run.to_str().unwrap()]);
    let refusal = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && refusal.contains("holds a SAC run") && refusal.contains("--method ours"),
        "{refusal}"
    );
    assert_eq!(std::fs::read(run.join("actor.weights")).unwrap(), before, "the SAC run's weights untouched");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("done:") && err.contains("env steps"), "{err}");
    // The actors stop first, while the replay still runs: everything they sent is acknowledged.
    let line = err.lines().find(|l| l.contains("actors stopped (")).unwrap_or_else(|| panic!("{err}"));
    let nums: Vec<u64> = line.split(['(', ' ']).filter_map(|w| w.parse().ok()).collect();
    assert!(nums.len() == 2 && nums[0] == nums[1] && nums[1] > 0, "{line}");
    let curve = std::fs::read_to_string(run.join("curve.csv")).unwrap();
    assert!(curve.lines().count() >= 2, "a header and at least one row:\n{curve}");
    // One curve layout for every loop (the in-process one below writes the same header).
    let header = curve.lines().next().unwrap().to_string();
    assert!(
        header.starts_with("seconds,env_steps,updates,episodes,success_recent,entropy,alpha"),
        "{header}"
    );
    // The single-loop trainer (and PPO's) still runs with --in-process; this one trains the
    // SAC ablation (no mask token: another network).
    let o = escape(&[
        "train",
        "--in-process",
        "--method",
        "sac",
        "--env-steps",
        "200",
        "--set",
        "replay.min_size=100",
        "--set",
        "replay.error_buffer=64",
        "--envs",
        "2",
        "--categories",
        "simple",
        "--out",
        dir.path().join("loop").to_str().unwrap(),
        "--set",
        "policy.batch=32",
        "--set",
        "scenarios.train=20",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(dir.path().join("loop/learner.ckpt").exists());
    let looped = std::fs::read_to_string(dir.path().join("loop/curve.csv")).unwrap();
    assert_eq!(looped.lines().next(), Some(header.as_str()), "the in-process curve's layout");
    // The old loop's own flags are refused with the config value that replaced them.
    let o = escape(&[
        "train",
        "--in-process",
        "--learning-starts",
        "100",
        "--out",
        dir.path().join("old").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--set replay.min_size=100"), "{err}");
    let o = escape(&[
        "--config",
        run.join("config.toml").to_str().unwrap(),
        "eval",
        "--checkpoint",
        run.join("actor.weights").to_str().unwrap(),
        "--per-category",
        "1",
        "--set",
        "scenarios.test=10",
        "--json",
        dir.path().join("e.json").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("policy:run"));
    // Runs of different networks in one table with a baseline: each network's config comes
    // from the config.toml beside its weights.
    let o = escape(&[
        "eval",
        "--methods",
        "ros-nav@0.20",
        "--policy-mode",
        "both",
        "--checkpoint",
        run.join("actor.weights").to_str().unwrap(),
        "--checkpoint",
        dir.path().join("loop/actor.weights").to_str().unwrap(),
        "--per-category",
        "1",
        "--set",
        "scenarios.test=10",
        "--json",
        dir.path().join("e2.json").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    for column in ["policy:run", "sampled:run", "policy:loop", "sampled:loop", "ros-nav@0.20"] {
        assert!(table.contains(column), "no {column} column:\n{table}");
    }
    // Sampled actions are seeded per episode: the same numbers again.
    let sampled = |json: &str| {
        let o = escape(&[
            "eval",
            "--policy-mode",
            "sample",
            "--checkpoint",
            run.join("actor.weights").to_str().unwrap(),
            "--per-category",
            "2",
            "--set",
            "scenarios.test=10",
            "--json",
            dir.path().join(json).to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(dir.path().join(json)).unwrap()
    };
    assert_eq!(sampled("s1.json"), sampled("s2.json"));
    // A run whose observations differ from the config in effect is refused, naming the section.
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(run.join("actor.weights"), other.join("actor.weights")).unwrap();
    let sidecar = std::fs::read_to_string(run.join("config.toml")).unwrap();
    std::fs::write(other.join("config.toml"), sidecar.replace("beams = 500", "beams = 400")).unwrap();
    let o = escape(&[
        "eval",
        "--checkpoint",
        other.join("actor.weights").to_str().unwrap(),
        "--per-category",
        "1",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("[lidar]"), "{err}");
    // Weights without a config.toml are read with the config in effect; another network
    // config is refused with a clear error.
    std::fs::remove_file(other.join("config.toml")).unwrap();
    let o = escape(&[
        "eval",
        "--checkpoint",
        other.join("actor.weights").to_str().unwrap(),
        "--set",
        "policy.d_model=32",
        "--per-category",
        "1",
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("different network config"));
}

#[test]
fn eval_scenarios_reports_a_row_per_family_of_any_folder() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mine");
    // Generated families (a `family` field each) ...
    let o = escape(&[
        "scenarios",
        "families",
        "--family",
        "pocket,doorway",
        "--count",
        "2",
        "--suite",
        "--out",
        root.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // ... and a hand-made scene with neither family nor category, in a sub-folder of its own.
    let pocket = std::fs::read_to_string(root.join("pocket/pocket-0000.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&pocket).unwrap();
    v.as_object_mut().unwrap().remove("family");
    v["name"] = "by-hand".into();
    std::fs::create_dir_all(root.join("handmade")).unwrap();
    std::fs::write(root.join("handmade/by-hand.json"), serde_json::to_string(&v).unwrap()).unwrap();
    let json = dir.path().join("eval.json");
    let o = escape(&[
        "eval",
        "--scenarios",
        root.to_str().unwrap(),
        "--methods",
        "rrt@0.18",
        "--per-category",
        "3",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    for row in ["| pocket |", "| doorway |", "| handmade |"] {
        assert!(text.contains(row), "no row {row}:\n{text}");
    }
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows: Vec<&str> = report["methods"][0]["per_category"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["category"].as_str().unwrap())
        .collect();
    assert_eq!(rows, ["doorway", "handmade", "pocket"]); // files in path order
    assert_eq!(report["episodes"], 9);
    // The same folder twice: the same numbers.
    let again = escape(&[
        "eval",
        "--scenarios",
        root.to_str().unwrap(),
        "--methods",
        "rrt@0.18",
        "--per-category",
        "3",
        "--json",
        dir.path().join("b.json").to_str().unwrap(),
    ]);
    assert_eq!(String::from_utf8_lossy(&again.stdout), text);
    // One file is a set of one: its family's row only.
    let one = root.join("handmade/by-hand.json");
    let one_json = dir.path().join("one.json");
    let o = escape(&[
        "eval",
        "--scenarios",
        one.to_str().unwrap(),
        "--methods",
        "rrt@0.18",
        "--per-category",
        "2",
        "--json",
        one_json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&one_json).unwrap()).unwrap();
    assert_eq!(report["episodes"], 2);
    assert_eq!(report["methods"][0]["per_category"].as_array().unwrap().len(), 1, "{report}");
    // An empty folder is refused by name.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = escape(&["eval", "--scenarios", empty.to_str().unwrap(), "--methods", "rrt@0.18"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no scenario files"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn the_shipped_hand_drawn_rooms_load_and_every_one_has_an_escape() {
    // scenarios/rooms: ROS maps drawn by hand (scripts/draw_rooms.py), imported. The map
    // planner with the whole map escapes in every room: no room is sealed.
    let rooms = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/rooms");
    let json = tempfile::tempdir().unwrap();
    let out = json.path().join("rooms.json");
    let o = escape(&[
        "eval",
        "--scenarios",
        rooms,
        "--methods",
        "rrt@0.18",
        "--per-category",
        "30",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let rows = report["methods"][0]["per_category"].as_array().unwrap();
    assert_eq!(rows.len(), 5, "{rows:?}");
    for r in rows {
        assert!(r["category"].as_str().unwrap().starts_with("map:"), "{r}");
        assert!(r["success"].as_f64().unwrap() > 0.0, "rrt@0.18 never escapes {r}");
    }
}

/// A slice of docs/SERVING.md's robustness table: a base that ramps (at TurtleBot3's limits,
/// quicker than the gentler ones the mask assumes, 100 ms late), every lidar profile, a lidar
/// 5 cm ahead of the centre and a 270-degree one, a round and a polygon footprint, both
/// modes: no collision; and the ideal
/// base's mask on the same base does collide (what the sweep is for).
#[test]
fn a_base_that_ramps_never_collides_under_every_lidar_profile_mount_and_field_of_view() {
    let rooms = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/rooms");
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/ppo-swa/actor.weights");
    let dir = tempfile::tempdir().unwrap();
    let collisions = |sets: &[&str]| -> Vec<f64> {
        let out = dir.path().join("accel.json");
        let mut args = vec!["eval", "--scenarios", rooms, "--checkpoint", weights, "--policy-mode", "both"];
        args.extend([
            "--per-category",
            "4",
            "--base",
            "accel",
            "--base-accel",
            "2.5,3.2",
            "--latency",
            "0.1",
        ]);
        args.extend(["--json", out.to_str().unwrap()]);
        for s in sets {
            args.extend(["--set", s]);
        }
        let o = escape(&args);
        assert!(o.status.success(), "{sets:?}: {}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let methods = report["methods"].as_array().unwrap();
        assert_eq!(methods.len(), 2, "greedy and sampled");
        methods.iter().map(|m| m["collision"].as_f64().unwrap()).collect()
    };
    for sets in [
        &[][..],
        &["lidar.profile=\"lds02\""],
        &["lidar.profile=\"hokuyo\""],
        &["lidar.mount=[0.05, 0.0, 0.0]"],
        &["lidar.fov_deg=270.0"],
        // A round robot and a D-shaped one (Nav2's string form), the lidar ahead on the flat
        // front's side, LDS-02 noise.
        &["robot.robot_radius=0.17", "lidar.profile=\"lds02\""],
        &[
            "robot.footprint=\"[[0.22, 0.0], [0.19, 0.11], [0.11, 0.19], [-0.12, 0.17], [-0.12, -0.17], [0.11, -0.19], [0.19, -0.11]]\"",
            "lidar.mount=[0.05, 0.0, 0.0]",
        ],
    ] {
        assert_eq!(collisions(sets), vec![0.0, 0.0], "{sets:?}");
    }
    let ideal = collisions(&["mask.dynamic=false"]);
    assert!(ideal.iter().any(|&c| c > 0.0), "the ideal base's mask on a ramping base: {ideal:?}");
}

#[test]
fn serve_runs_from_any_folder_on_the_embedded_checkpoint() {
    // No --checkpoint, and a working directory without checkpoints/: the shipped weights are
    // in the binary. `escape health` says SERVING; a wrong address says why and exits 1.
    let dir = tempfile::tempdir().unwrap();
    let addr = format!("127.0.0.1:{}", free_port());
    let metrics = format!("127.0.0.1:{}", free_port());
    let mut child = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["serve", "--listen", &addr, "--metrics", &metrics])
        .current_dir(dir.path())
        .env_remove("ESCAPE_CONFIG")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let mut ok = false;
    while std::time::Instant::now() < deadline {
        let o = escape(&["health", &addr]);
        if o.status.success() {
            assert!(String::from_utf8_lossy(&o.stdout).contains("SERVING"));
            ok = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(300));
    }
    let status = escape(&["status", "--json", &addr]);
    // Its metrics, read by the Prometheus client's own parser: monotonic counts are
    // counters (`_total`), the rest gauges, each with a HELP line.
    let have = Command::new("python3")
        .args(["-c", "import prometheus_client"])
        .output()
        .is_ok_and(|o| o.status.success());
    if have || std::env::var_os("CI").is_some() {
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_metrics.py");
        let o = Command::new("python3").arg(script).arg(&metrics).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        // The parser strips `_total` from a counter family's name.
        for c in [
            "escape_serve_requests",
            "escape_serve_reload_failures",
            "escape_serve_invalid_requests",
            "escape_serve_undecodable_requests",
            // Once a gauge: it only grows.
            "escape_serve_blind_scans",
        ] {
            assert_eq!(m[c][0], "counter", "{c}: {m}");
            assert_eq!(m[c][2], true, "{c} has no HELP: {m}");
        }
        assert_eq!(m["escape_serve_weights_version"][0], "gauge", "{m}");
        assert_eq!(m["escape_serve_act_seconds"][0], "histogram", "{m}");
        assert_eq!(m["escape_serve_act_seconds"][2], true, "{m}");
    } else {
        eprintln!(
            "SKIPPED the Prometheus parser check: pip install -r eval/tests/requirements.txt (CI requires it)"
        );
    }
    child.kill().unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(ok, "serve never became healthy: {}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("embedded:checkpoints/ppo-swa"));
    assert!(String::from_utf8_lossy(&status.stdout).contains("weights_version"));
    let o = escape(&["health", "127.0.0.1:1", "--timeout", "1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stdout).contains("not reachable"));
}

/// `escape train` killed with SIGKILL a little after it started resumes its learner from
/// the checkpoint it wrote early (at most 30 s in, whatever learner.checkpoint_every_s says),
/// not from a fresh network.
#[test]
fn train_killed_early_resumes_its_learner() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = |limit: &[&str]| -> Vec<String> {
        let mut v: Vec<String> =
            ["train", "--method", "ours", "--eval-every", "0", "--envs", "2", "--categories", "simple"]
                .iter()
                .map(|s| s.to_string())
                .collect();
        v.extend(limit.iter().map(|s| s.to_string()));
        for kv in ["replay.min_size=200", "policy.batch=32", "scenarios.train=20", "families.per_family=5"] {
            v.extend(["--set".to_string(), kv.to_string()]);
        }
        v.extend(["--out".to_string(), run.to_str().unwrap().to_string()]);
        v
    };
    let log = std::fs::File::create(dir.path().join("first.log")).unwrap();
    let mut first = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(args(&["--minutes", "10"]))
        .env_remove("ESCAPE_CONFIG")
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let t = std::time::Instant::now();
    while !run.join("learner.ckpt").exists() {
        let log = std::fs::read_to_string(dir.path().join("first.log")).unwrap_or_default();
        assert!(t.elapsed().as_secs() < 240, "no learner checkpoint in 240 s:\n{log}");
        assert!(first.try_wait().unwrap().is_none(), "train ended early:\n{log}");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    first.kill().unwrap(); // SIGKILL
    first.wait().unwrap();
    let o = escape(&args(&["--env-steps", "100"]).iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("resumed network"), "the second run started from a fresh network:\n{err}");
}

/// A PPO run resumes from its checkpoint; `--init-weights` fine-tunes from weights (the
/// versions go on from theirs); `--stop-at` stops at the first evaluation that reaches it
/// and prints the time to quality; the PPO-only flags are refused for SAC.
#[test]
fn ppo_resumes_fine_tunes_and_stops_at_a_quality() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ppo");
    let small = [
        "--set",
        "scenarios.train=10",
        "--set",
        "families.per_family=3",
        "--set",
        "ppo.rollout=16",
        "--set",
        "ppo.minibatch=64",
        "--set",
        "ppo.critic_warmup=1",
        "--envs",
        "2",
        "--categories",
        "simple",
        "--eval-every",
        "0",
    ];
    let train = |extra: &[&str]| {
        let mut a = vec!["train", "--method", "ppo", "--out", run.to_str().unwrap()];
        a.extend_from_slice(&small);
        a.extend_from_slice(extra);
        escape(&a)
    };
    let o = train(&["--env-steps", "64"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(run.join("ppo.ckpt").exists() && run.join("actor.weights").exists());
    let rows = |p: &std::path::Path| std::fs::read_to_string(p).unwrap().lines().count();
    let first = rows(&run.join("curve.csv"));
    // Again: it goes on from the checkpoint (steps counted from where it stopped).
    let o = train(&["--env-steps", "128"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("resuming"), "{err}");
    assert!(err.contains("done: 128 env steps"), "{err}");
    assert!(rows(&run.join("curve.csv")) > first, "the curve goes on");

    // Fine-tuning another run from these weights; the versions go on from theirs.
    let weights = run.join("actor.weights");
    let tuned = dir.path().join("tuned");
    let suite = dir.path().join("suite");
    write_family(&suite, "dining", "2");
    let mut a = vec![
        "train",
        "--method",
        "ppo",
        "--out",
        tuned.to_str().unwrap(),
        "--init-weights",
        weights.to_str().unwrap(),
        "--minutes",
        "5",
    ];
    a.extend_from_slice(&small[..small.len() - 2]);
    a.extend_from_slice(&[
        "--eval-every",
        "0.0001",
        "--eval-scenarios",
        suite.to_str().unwrap(),
        "--eval-per-category",
        "2",
        "--eval-temperature",
        "1",
        "--stop-at",
        "0,0",
    ]);
    let o = escape(&a);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("the actor starts from") && err.contains("critic warm-up"), "{err}");
    assert!(err.contains("time to quality: success"), "{err}");
    let eval = std::fs::read_to_string(tuned.join("eval.csv")).unwrap();
    assert!(
        eval.starts_with("trained_seconds,") && eval.contains("sampled@1") && eval.contains("dining="),
        "{eval}"
    );
    let version = |p: &std::path::Path| {
        let b = std::fs::read(p).unwrap();
        u64::from_le_bytes(b[16..24].try_into().unwrap())
    };
    assert!(
        version(&tuned.join("actor.weights")) > version(&weights),
        "fine-tuned versions go on from the weights'"
    );

    let o = escape(&["train", "--method", "ours", "--init-weights", weights.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--init-weights works with --method ppo only"), "{err}");
}

/// Every method evaluates periodically on any scenario set, into the one eval.csv layout,
/// and stops at a quality: SAC in one loop and SAC as the services, as PPO does.
#[test]
fn sac_evaluates_on_a_scenario_set_and_stops_at_a_quality_in_both_loops() {
    let dir = tempfile::tempdir().unwrap();
    let suite = dir.path().join("suite");
    write_family(&suite, "room", "2");
    for (name, extra) in [("in-process", &["--in-process"][..]), ("services", &[][..])] {
        let run = dir.path().join(name);
        let mut a = vec![
            "train",
            "--method",
            "sac-am",
            "--minutes",
            "3",
            "--envs",
            "2",
            "--categories",
            "simple",
            "--out",
            run.to_str().unwrap(),
            "--eval-every",
            "0.0001",
            "--eval-scenarios",
            suite.to_str().unwrap(),
            "--eval-per-category",
            "2",
            "--eval-temperature",
            "1",
            "--stop-at",
            "0,0",
        ];
        for kv in [
            "replay.min_size=100",
            "replay.error_buffer=64",
            "policy.batch=32",
            "scenarios.train=20",
            "families.per_family=5",
            "learner.checkpoint_every_s=1",
        ] {
            a.extend(["--set", kv]);
        }
        a.extend_from_slice(extra);
        let o = escape(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{name}: {err}");
        assert!(err.contains("time to quality: success"), "{name}: {err}");
        let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
        let mut lines = eval.lines();
        assert_eq!(
            lines.next(),
            Some("trained_seconds,env_steps,updates,set,mode,episodes,success,spl,groups"),
            "{name}"
        );
        let row: Vec<&str> =
            lines.next().unwrap_or_else(|| panic!("{name}: no row:\n{eval}")).split(',').collect();
        assert_eq!((row[4], row[5]), ("sampled@1", "2"), "{name}: {eval}");
        assert!(row[8].starts_with("room="), "{name}: {eval}");
    }
}

/// SIGTERM stops a PPO run at the end of its rollout with its checkpoint written (nothing
/// trained is lost), and the same command resumes it.
#[test]
fn ppo_stops_on_sigterm_with_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = [
        "train",
        "--method",
        "ppo",
        "--minutes",
        "10",
        "--envs",
        "2",
        "--categories",
        "simple",
        "--eval-every",
        "0",
        "--set",
        "ppo.rollout=16",
        "--set",
        "ppo.minibatch=16",
        "--set",
        "scenarios.train=20",
        "--set",
        "families.per_family=5",
        "--set",
        "learner.checkpoint_every_s=3600",
        "--out",
        run.to_str().unwrap(),
    ];
    let log = dir.path().join("train.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(args)
        .env_remove("ESCAPE_CONFIG")
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let t = std::time::Instant::now();
    // A few rollouts in (the periodic save is an hour away: only the stop can save).
    while std::fs::read_to_string(&log).unwrap_or_default().matches("env steps").count() < 3 {
        assert!(
            t.elapsed().as_secs() < 240,
            "no rollouts in 240 s:\n{}",
            std::fs::read_to_string(&log).unwrap()
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "train ended early:\n{}",
            std::fs::read_to_string(&log).unwrap()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let ok = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success();
    assert!(ok);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t.elapsed().as_secs() < 300, "train did not stop on SIGTERM");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "{status}:\n{text}");
    assert!(text.contains("stopping on a signal"), "{text}");
    // The checkpoint holds every step taken, not the first save's zero.
    let done: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("done: ")?.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("{text}"));
    assert!(done >= 3 * 32, "{text}");
    let o = escape(&args.iter().map(|s| if *s == "10" { "0" } else { *s }).collect::<Vec<_>>());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("resuming") && err.contains(&format!("{done} env steps")), "{err}");
}

/// `escape train --in-process` resumes its learner from learner.ckpt (updates, counters and
/// versions go on, as the services' learner does) instead of starting a fresh network.
#[test]
fn the_in_process_trainer_resumes_its_learner() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let train = |steps: &str| {
        let mut a =
            vec!["train", "--in-process", "--method", "sac-am", "--env-steps", steps, "--eval-every", "0"];
        for kv in [
            "replay.min_size=100",
            "replay.error_buffer=64",
            "policy.batch=32",
            "scenarios.train=20",
            "families.per_family=5",
        ] {
            a.extend(["--set", kv]);
        }
        a.extend(["--envs", "2", "--categories", "simple", "--out", run.to_str().unwrap()]);
        escape(&a)
    };
    let version = |p: &std::path::Path| {
        let b = std::fs::read(p).unwrap();
        u64::from_le_bytes(b[16..24].try_into().unwrap())
    };
    let o = train("300");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first = version(&run.join("actor.weights"));
    assert!(first > 0, "the first run updated");
    let o = train("600");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("resuming") && err.contains("300 env steps"), "{err}");
    assert!(version(&run.join("actor.weights")) > first, "the versions go on:\n{err}");
    let curve = std::fs::read_to_string(run.join("curve.csv")).unwrap();
    assert_eq!(curve.matches("seconds,env_steps").count(), 1, "one header, the curve goes on:\n{curve}");
}

/// `escape average` writes the mean of weights files that `escape eval` loads, and refuses
/// a file that is not weights of the network, naming it.
#[test]
fn escape_average_writes_weights_that_evaluate_and_names_a_bad_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mean.weights");
    let (a, b) = ("checkpoints/ppo-chairs/actor.weights", "checkpoints/ppo-swa/actor.weights");
    let cfg = "checkpoints/ppo-swa/config.toml";
    let o = escape(&["--config", cfg, "average", "--out", out.to_str().unwrap(), a, b]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("mean of 2 weights files"));
    let mean = std::fs::read(&out).unwrap();
    assert_ne!(mean, std::fs::read(a).unwrap());
    assert_ne!(mean, std::fs::read(b).unwrap());
    let json = dir.path().join("eval.json");
    let e = escape(&[
        "--config",
        cfg,
        "eval",
        "--checkpoint",
        out.to_str().unwrap(),
        "--per-category",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let bad = dir.path().join("not.weights");
    std::fs::write(&bad, b"not weights at all").unwrap();
    let o = escape(&["--config", cfg, "average", "--out", out.to_str().unwrap(), a, bad.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("not.weights"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The curves of a live run in TensorBoard: `escape train` (PPO, and SAC in one process)
/// writes event files under `<out>/tensorboard/` that TensorBoard's own reader
/// (tests/read_tensorboard.py) reads back with PPO's KL, clip fraction and explained
/// variance, SAC's temperature, the rates, the episode return and the periodic evaluation,
/// each at the env steps of its curve.csv row.
#[test]
fn training_curves_read_back_in_tensorboard() {
    let has = Command::new("python3")
        .args(["-c", "import tensorboard.backend.event_processing.event_accumulator"])
        .status()
        .is_ok_and(|s| s.success());
    if !has {
        assert!(
            std::env::var("CI").is_err(),
            "CI: tensorboard is missing (pip install -r eval/tests/requirements.txt)"
        );
        eprintln!("skipped: no tensorboard for python3 (pip install -r eval/tests/requirements.txt)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    write_family(&scenes, "room", "1");
    let read = |run: &std::path::Path| -> serde_json::Value {
        let out = Command::new("python3")
            .args(["tests/read_tensorboard.py", run.join("tensorboard").to_str().unwrap()])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let steps = |tags: &serde_json::Value, tag: &str| -> Vec<u64> {
        tags[tag]
            .as_array()
            .unwrap_or_else(|| panic!("no {tag} in {tags}"))
            .iter()
            .map(|p| p[0].as_u64().unwrap())
            .collect()
    };
    let curve_steps = |run: &std::path::Path| -> Vec<u64> {
        let text = std::fs::read_to_string(run.join("curve.csv")).unwrap();
        text.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect()
    };

    let ppo = dir.path().join("ppo");
    let mut a = vec!["train", "--method", "ppo", "--out", ppo.to_str().unwrap(), "--env-steps", "96"];
    a.extend(["--envs", "2", "--categories", "simple", "--eval-every", "0.0001"]);
    a.extend(["--eval-scenarios", scenes.to_str().unwrap(), "--eval-per-category", "1"]);
    for kv in [
        "scenarios.train=10",
        "families.per_family=3",
        "ppo.rollout=16",
        "ppo.minibatch=16",
        "ppo.critic_warmup=0",
    ] {
        a.extend(["--set", kv]);
    }
    let o = escape(&a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tags = read(&ppo);
    for t in [
        "ppo/approx_kl",
        "ppo/clip_fraction",
        "ppo/explained_variance",
        "ppo/value_loss",
        "train/success_recent",
        "train/entropy",
        "eval/success",
        "eval/spl",
    ] {
        assert!(tags.get(t).is_some(), "PPO: no {t} in {tags}");
    }
    assert_eq!(
        steps(&tags, "train/entropy"),
        curve_steps(&ppo),
        "one event per curve.csv row, at its env steps"
    );
    assert!(tags.get("perf/env_steps_per_s").is_some(), "the rate from the second row on: {tags}");
    let clip = tags["ppo/clip_fraction"][0][1].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&clip), "{clip}");
    assert!(tags.get("sac/alpha").is_none(), "PPO has no temperature");

    let sac = dir.path().join("sac");
    let mut a =
        vec!["train", "--in-process", "--method", "sac-am", "--env-steps", "400", "--eval-every", "0"];
    for kv in [
        "replay.min_size=100",
        "replay.error_buffer=64",
        "policy.batch=32",
        "scenarios.train=20",
        "families.per_family=5",
    ] {
        a.extend(["--set", kv]);
    }
    a.extend(["--envs", "2", "--categories", "simple", "--out", sac.to_str().unwrap()]);
    let o = escape(&a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let tags = read(&sac);
    for t in ["sac/alpha", "sac/critic_loss", "train/success_recent"] {
        assert!(tags.get(t).is_some(), "SAC: no {t} in {tags}");
    }
    assert_eq!(steps(&tags, "sac/alpha"), curve_steps(&sac));
}

/// The follower's flags: the tables' flags it cannot honour are refused with the flag's
/// name, not ignored, and its own flags are refused without `--follow` — all before any
/// connection is tried (the address is never reachable here).
#[test]
fn eval_follow_refuses_what_it_cannot_honour() {
    let dir = tempfile::tempdir().unwrap();
    let follow = format!("127.0.0.1:{}", free_port());
    let missing = dir.path().join("nothing-here");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["eval", "--target", "0.9"], "--follow <ADDR>"),
        (vec!["eval", "--every", "60"], "--follow <ADDR>"),
        (vec!["eval", "--follow", &follow, "--policy-mode", "both"], "one mode"),
        (
            vec!["eval", "--follow", &follow, "--policy-mode", "sample", "--temperature", "1,2"],
            "one --temperature",
        ),
        (vec!["eval", "--follow", &follow, "--base", "accel"], "masked base"),
        (vec!["eval", "--follow", &follow, "--checkpoint", "x.weights"], "cannot be used with"),
        (vec!["eval", "--follow", &follow, "--target", "1.5"], "--target 1.5"),
        (vec!["eval", "--follow", &follow, "--target", "0.9,0.8,0.7"], "SUCCESS,SPL"),
        (vec!["eval", "--follow", &follow, "--every=-1"], "--every -1"),
        (
            vec!["eval", "--follow", &follow, "--scenarios", missing.to_str().unwrap()],
            "no such file or folder",
        ),
    ];
    for (args, says) in cases {
        let o = escape(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{args:?}: expected an error saying {says:?}, got: {err}"
        );
    }
}
