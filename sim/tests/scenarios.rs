//! The scenario generator, classifier, fixed sets and file format, end to end.

use escape_sim::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use escape_sim::scenario::sets::{self, SetName};
use escape_sim::scenario::{Category, Scenario, ScenarioError, generate::generate};
use escape_sim::{Env, EnvSpec, Footprint, Outcome, SimConfig};
use std::sync::Arc;

fn defaults() -> (RobotConfig, ActionsConfig, ScenarioConfig) {
    (RobotConfig::default(), ActionsConfig::default(), ScenarioConfig::default())
}

/// The escape is guaranteed by construction: replaying the generator's walk in the
/// simulator (actions run for their whole interval, the mask not consulted) never collides
/// and ends on the target. The masked robot is never stuck at the start either.
#[test]
fn every_walk_escapes_in_the_simulator() {
    let (robot, actions, cfg) = defaults();
    let mut replayed = 0;
    for c in Category::ALL {
        for seed in 0..60u64 {
            replay_walk(&generate(c, seed * 31 + 7, &robot, &actions, &cfg));
            replayed += 1;
        }
    }
    assert_eq!(replayed, 300);
}

/// Drives the walk of `s` in the simulator; panics unless it escapes without collision.
fn replay_walk(s: &Scenario) {
    thread_local! {
        static ENVS: (std::cell::RefCell<Env>, std::cell::RefCell<Env>) = {
            let mut unmasked = SimConfig::default();
            unmasked.mask.enforce = false;
            unmasked.episode.max_steps = 1000;
            (
                std::cell::RefCell::new(Env::new(EnvSpec::new(unmasked).unwrap(), 0)),
                std::cell::RefCell::new(Env::new(EnvSpec::new(SimConfig::default()).unwrap(), 0)),
            )
        };
    }
    ENVS.with(|(env, masked_env)| {
        let (mut env, mut masked_env) = (env.borrow_mut(), masked_env.borrow_mut());
        let c = s.category.unwrap();
        let seed = s.seed;
        {
            let world = Arc::new(s.world().unwrap());
            env.reset(Arc::clone(&world), s.start, s.target).unwrap();
            let mut last = None;
            for (i, &a) in s.walk.actions.iter().enumerate() {
                let step = env.step(a as usize).unwrap();
                assert_ne!(
                    step.outcome,
                    Some(Outcome::Collision),
                    "{} seed {seed}: walk step {i} collides",
                    c.as_str()
                );
                if step.outcome.is_some() {
                    last = step.outcome;
                    break;
                }
                // The recorded poses are where the walk goes.
                let p = env.pose();
                let q = s.walk.poses[i];
                assert!((p.x - q[0]).abs() < 1e-3 && (p.y - q[1]).abs() < 1e-3, "pose {i}: {p:?} vs {q:?}");
            }
            assert_eq!(
                last,
                Some(Outcome::Success),
                "{} seed {seed}: the walk does not reach the target",
                c.as_str()
            );
            masked_env.reset(world, s.start, s.target).unwrap();
            assert!(
                !masked_env.mask().all_invalid(),
                "{} seed {seed}: the masked robot is stuck at the start",
                c.as_str()
            );
        }
    });
}

/// Requested features and the classifier's labels on the fixed sets; every member's walk
/// escapes.
#[test]
fn fixed_sets_agree_with_the_classifier_and_are_deterministic() {
    let (robot, actions, cfg) = defaults();
    for set in [SetName::Test, SetName::Train] {
        let members = sets::generate_set(set, &robot, &actions, &cfg, 2, &|_| {});
        assert_eq!(members.len(), set.count(&cfg));
        let first_try = members.iter().filter(|g| g.attempts == 1).count();
        let rate = first_try as f64 / members.len() as f64;
        println!(
            "{}: first-attempt agreement {first_try}/{} ({:.1}%)",
            set.as_str(),
            members.len(),
            100.0 * rate
        );
        for (i, g) in members.iter().enumerate() {
            replay_walk(&g.scenario);
            let c = sets::category_of(i, members.len());
            assert_eq!(g.scenario.category, Some(c));
            assert_eq!(
                Category::from_labels(&g.scenario.labels),
                Some(c),
                "{}: labels {:?}",
                g.scenario.name,
                g.scenario.labels
            );
        }
        for c in Category::ALL {
            assert_eq!(members.iter().filter(|g| g.scenario.category == Some(c)).count(), members.len() / 5);
        }
        assert!(
            rate >= 0.95,
            "the generator's knobs hit their features only {:.1}% of the time",
            100.0 * rate
        );
        if set == SetName::Test {
            // One thread or two, the same bytes.
            let again = sets::generate_set(set, &robot, &actions, &cfg, 1, &|_| {});
            for (a, b) in members.iter().zip(&again) {
                assert_eq!(a.scenario.to_json(), b.scenario.to_json());
            }
            // Train and test never share a scenario.
            let train0 = sets::generate_member(SetName::Train, 0, &robot, &actions, &cfg);
            assert_ne!(train0.scenario.seed, members[0].scenario.seed);
        }
    }
}

#[test]
fn the_same_seed_gives_the_same_files() {
    let (robot, actions, cfg) = defaults();
    let dir = tempfile::tempdir().unwrap();
    let small = ScenarioConfig { test: 10, ..cfg.clone() };
    let a = sets::generate_set(SetName::Test, &robot, &actions, &small, 2, &|_| {});
    sets::write_set(&dir.path().join("a"), SetName::Test, &a).unwrap();
    let b = sets::generate_set(SetName::Test, &robot, &actions, &small, 1, &|_| {});
    sets::write_set(&dir.path().join("b"), SetName::Test, &b).unwrap();
    let names: Vec<_> =
        std::fs::read_dir(dir.path().join("a/test")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 10);
    for n in names {
        let x = std::fs::read(dir.path().join("a/test").join(&n)).unwrap();
        let y = std::fs::read(dir.path().join("b/test").join(&n)).unwrap();
        assert_eq!(x, y, "{n:?} differs");
    }
    let f = Footprint::from_config(&robot);
    let loaded = sets::load_set(&dir.path().join("a"), SetName::Test, &f).unwrap();
    assert_eq!(loaded.len(), 10);
    assert_eq!(loaded[3], a[3].scenario);
    // A different seed, different scenarios.
    let other = ScenarioConfig { seed: small.seed + 1, ..small };
    let c = sets::generate_member(SetName::Test, 0, &robot, &actions, &other);
    assert_ne!(c.scenario.to_json(), a[0].scenario.to_json());
}

#[test]
fn malformed_files_name_the_file_and_the_field() {
    let (robot, actions, cfg) = defaults();
    let f = Footprint::from_config(&robot);
    let s = generate(Category::NC, 3, &robot, &actions, &cfg);
    let good = s.to_json();
    assert_eq!(Scenario::from_json(&good, "ok.json", &f).unwrap(), s);
    let edit = |from: &str, to: &str| {
        assert!(good.contains(from), "{from}");
        good.replacen(from, to, 1)
    };
    let err = |text: String| Scenario::from_json(&text, "bad.json", &f).unwrap_err();

    let e = err(edit("\"version\": 1", "\"version\": 7"));
    assert!(matches!(e, ScenarioError::Version { found: 7, .. }), "{e}");
    assert!(e.to_string().contains("bad.json") && e.to_string().contains("version 7"), "{e}");
    let e = err(edit("\"format\": \"escape-scenario\"", "\"format\": \"something-else\""));
    assert!(e.to_string().contains("format"), "{e}");
    let e = err("{ not json".into());
    assert!(e.to_string().contains("bad.json") && e.to_string().contains("invalid JSON"), "{e}");
    let e = err(edit("\"angle\": ", "\"angle\": \"steep\", \"x\": "));
    assert!(e.to_string().contains("obstacles[0]"), "{e}");
    let e = err(edit("\"type\": \"box\"", "\"type\": \"blob\""));
    assert!(e.to_string().contains("obstacles["), "{e}");
    let e = err(edit("\"half_extents\": [", "\"half_extents\": [-1.0, "));
    assert!(e.to_string().contains("obstacles["), "{e}");
    let e = err(edit("\"name\":", "\"colour\": 1, \"name\":"));
    assert!(e.to_string().contains("colour"), "{e}");
    let e = err(edit("\"start\": {", "\"start\": { \"x\": 1e999, \"y_\": 0, "));
    assert!(e.to_string().contains("bad.json"), "{e}");
    // A start inside an obstacle: put it on the first obstacle's centre.
    let mut inside = s.clone();
    if let escape_sim::Obstacle::Box { center, .. } = &s.obstacles[0] {
        inside.start = escape_sim::Pose::new(center[0], center[1], 0.0);
    }
    let e = Scenario::from_json(&inside.to_json(), "bad.json", &f).unwrap_err();
    assert!(e.to_string().contains("`start`"), "{e}");
    let e = Scenario::load(std::path::Path::new("/nonexistent/s.json"), &f).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/s.json"), "{e}");
    // Finite but absurd: an obstacle at 1e30 m (a panic in the grid once), bounds of
    // +-1e30 or 1e6 m (an abort on allocation, a render that never ended), a target
    // outside the bounds: each refused naming the field.
    let mut far = s.clone();
    far.obstacles.push(escape_sim::Obstacle::disc(glam::Vec2::new(1e30, 0.0), 0.1));
    let e = Scenario::from_json(&far.to_json(), "bad.json", &f).unwrap_err().to_string();
    assert!(e.contains(&format!("obstacles[{}]", s.obstacles.len())) && e.contains("beyond"), "{e}");
    let mut huge = s.clone();
    huge.obstacles.push(escape_sim::Obstacle::disc(glam::Vec2::new(0.0, 40.0), 5e3));
    let e = Scenario::from_json(&huge.to_json(), "bad.json", &f).unwrap_err().to_string();
    assert!(e.contains("at most"), "{e}");
    for (min, max) in [(-1e30f32, 1e30f32), (0.0, 1e6), (-60.0, 60.0)] {
        let mut wide = s.clone();
        wide.bounds.min = [min, min];
        wide.bounds.max = [max, max];
        let e = Scenario::from_json(&wide.to_json(), "bad.json", &f).unwrap_err().to_string();
        assert!(e.contains("`bounds`") && e.contains("at most 100 m"), "{min}..{max}: {e}");
    }
    let mut out = s.clone();
    out.target = escape_sim::Pose::new(out.bounds.max[0] + 1.0, out.target.y, 0.0);
    let e = Scenario::from_json(&out.to_json(), "bad.json", &f).unwrap_err().to_string();
    assert!(e.contains("`target`") && e.contains("outside the bounds"), "{e}");
}

/// A walk pose that is not finite or lies far outside the scene is refused when the file is
/// read, naming the pose (a pose of 1e30 once made the renderer panic); a folder of scenes
/// with a symbolic link back up the tree is read once, not for ever.
#[test]
fn walk_poses_are_checked_and_folder_loops_are_not_followed() {
    let (robot, actions, cfg) = defaults();
    let footprint = Footprint::from_config(&robot);
    let dir = tempfile::tempdir().unwrap();
    let good = generate(Category::Simple, 11, &robot, &actions, &cfg);
    let mut bad = good.clone();
    bad.walk.poses[0] = [1.0e30, 0.0, 0.0];
    let path = dir.path().join("bad.json");
    std::fs::write(&path, bad.to_json()).unwrap();
    let e = Scenario::load(&path, &footprint).unwrap_err().to_string();
    assert!(e.contains("walk.poses[0]") && e.contains("bad.json"), "{e}");

    let scenes = dir.path().join("scenes");
    std::fs::create_dir_all(scenes.join("room")).unwrap();
    std::fs::write(scenes.join("room/a.json"), good.to_json()).unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&scenes, scenes.join("room/loop")).unwrap();
    let loaded = sets::load_dir(&scenes, &footprint).unwrap();
    assert_eq!(loaded.len(), 1, "the scene is read once, the loop not followed");
}

/// A measure too large for an f32 reads as infinite and would be written back as null, a
/// file that does not load: it is refused, naming the field (found by the fuzzer).
#[test]
fn a_scenario_with_an_infinite_measure_is_refused() {
    let (robot, actions, cfg) = defaults();
    let s = escape_sim::scenario::generate::generate(Category::N, 3, &robot, &actions, &cfg);
    let footprint = escape_sim::Footprint::from_config(&robot);
    let mut v: serde_json::Value = serde_json::from_str(&s.to_json()).unwrap();
    v["measures"]["exit_at"] = serde_json::json!([1.0, 1e39]);
    let text = v.to_string();
    let e = Scenario::from_json(&text, "x.json", &footprint).unwrap_err().to_string();
    assert!(e.contains("measures.exit_at[1]"), "{e}");
    assert!(Scenario::from_json(&s.to_json(), "x.json", &footprint).is_ok());
}
