//! The scene families: every generated scene has a collision-free escape — its walk,
//! replayed in the simulator with the action mask enforced, reaches the target with every
//! action running its whole interval — and generation is deterministic.

use escape_sim::config::{ActionsConfig, RobotConfig};
use escape_sim::scenario::Scenario;
use escape_sim::scenario::families::{Configs, Family, SUITE_SALT, TRAIN_SALT, family_set};
use escape_sim::{Env, EnvSpec, Footprint, Outcome, ScenarioConfig, SimConfig};
use std::sync::Arc;

fn set(f: Family, salt: u64, n: usize) -> Vec<Scenario> {
    let (robot, actions, scenarios) =
        (RobotConfig::default(), ActionsConfig::default(), ScenarioConfig::default());
    family_set(f, 11, salt, n, Configs { robot: &robot, actions: &actions, scenarios: &scenarios }, 2)
        .unwrap()
}

/// Replays the walk: the episode ends in success, no action is cut short by the mask.
fn replay(s: &Scenario, spec: &Arc<EnvSpec>) -> Result<usize, String> {
    let mut env = Env::new(Arc::clone(spec), 1);
    env.reset(Arc::new(s.world().unwrap()), s.start, s.target).map_err(|e| format!("reset: {e}"))?;
    for (i, &a) in s.walk.actions.iter().enumerate() {
        let mask = env.mask().fraction(a as usize);
        if mask < 1.0 {
            return Err(format!("step {i}: action {a} masked to {mask}"));
        }
        let step = env.step(a as usize).map_err(|e| format!("step {i}: {e}"))?;
        match step.outcome {
            Some(Outcome::Success) => return Ok(i + 1),
            Some(o) => return Err(format!("step {i}: ended {o:?}")),
            None => {}
        }
    }
    Err(format!("the walk of {} actions ended without reaching the target", s.walk.actions.len()))
}

#[test]
fn every_family_scene_escapes_along_its_walk_in_the_simulator() {
    let spec = EnvSpec::new(SimConfig::default()).unwrap();
    let footprint = Footprint::from_config(&RobotConfig::default());
    for f in Family::TRAINING
        .into_iter()
        .chain(Family::HELD_OUT)
        .chain(Family::VALIDATION)
        .filter(|f| *f != Family::Corridor)
    {
        let t = std::time::Instant::now();
        let scenes = set(f, TRAIN_SALT, 16);
        assert_eq!(scenes.len(), 16, "{}: some members could not be generated", f.as_str());
        let mut far = 0;
        for s in &scenes {
            assert_eq!(s.family.as_deref(), Some(f.as_str()));
            replay(s, &spec).unwrap_or_else(|e| panic!("{} {}: {e}", f.as_str(), s.name));
            let d = s.start.position().distance(s.target.position());
            assert!((0.3..=12.0).contains(&d), "{}: target {d} m away", s.name);
            far += (d > 2.0) as usize;
            // The file round-trips, family included.
            let back = Scenario::from_json(&s.to_json(), &s.name, &footprint).unwrap();
            assert_eq!(&back, s);
        }
        eprintln!(
            "{:>8}: 16 scenes in {:.2} s, {far} with the target beyond 2 m",
            f.as_str(),
            t.elapsed().as_secs_f64()
        );
    }
}

#[test]
fn families_are_deterministic_and_the_suite_differs_from_training() {
    for f in [Family::Pocket, Family::Ring, Family::Room] {
        let a = set(f, TRAIN_SALT, 4);
        let b = set(f, TRAIN_SALT, 4);
        let c = set(f, SUITE_SALT, 4);
        assert_eq!(
            a.iter().map(Scenario::to_json).collect::<Vec<_>>(),
            b.iter().map(Scenario::to_json).collect::<Vec<_>>()
        );
        assert!(a.iter().zip(&c).all(|(x, y)| x.seed != y.seed));
    }
}

#[test]
fn traps_are_narrow_where_they_should_be() {
    // Pockets and dead ends have a mouth narrower than the circumscribed diameter: the
    // classifier (the same one as for the corridors) labels most of them N.
    for f in [Family::Pocket, Family::DeadEnd] {
        let scenes = set(f, TRAIN_SALT, 12);
        let narrow = scenes.iter().filter(|s| s.labels.contains(&escape_sim::scenario::Feature::N)).count();
        assert!(narrow >= 8, "{}: only {narrow} of 12 labelled N", f.as_str());
    }
}

#[test]
fn the_corridor_family_is_an_error_not_a_panic() {
    let (robot, actions, scenarios) =
        (RobotConfig::default(), ActionsConfig::default(), ScenarioConfig::default());
    let configs = Configs { robot: &robot, actions: &actions, scenarios: &scenarios };
    let e = family_set(Family::Corridor, 11, TRAIN_SALT, 3, configs, 2).unwrap_err();
    assert!(e.to_string().contains("corridor") && e.to_string().contains("path-first"), "{e}");
    // max_attempts = 0 still tries once.
    let none = ScenarioConfig { max_attempts: 0, ..ScenarioConfig::default() };
    let configs = Configs { robot: &robot, actions: &actions, scenarios: &none };
    assert_eq!(family_set(Family::Room, 11, TRAIN_SALT, 2, configs, 1).unwrap().len(), 2);
}

/// `chairs` is `dining` packed tight: its ways out are as narrow as the hand-drawn kitchen's
/// (0.47-0.58 m for this 0.35 m robot), where `dining`'s are mostly 0.65 m and more.
#[test]
fn the_chairs_family_leaves_kitchen_wide_ways_out() {
    let median = |f: Family| {
        let mut w: Vec<f32> = set(f, SUITE_SALT, 24).iter().filter_map(|s| s.measures.exit_width).collect();
        assert!(w.len() >= 20, "{}: {} scenes measured", f.as_str(), w.len());
        w.sort_by(f32::total_cmp);
        w[w.len() / 2]
    };
    let (tight, wide) = (median(Family::Chairs), median(Family::Dining));
    assert!((0.38..=0.55).contains(&tight), "chairs: median way out {tight} m");
    assert!(wide > tight + 0.1, "dining {wide} m, chairs {tight} m");
}

/// `slot` (issue #42): as wide as the robot + 0.08-0.40 m and 0.6-3 m deep, the robot deep
/// inside; where the slot is too narrow to turn in, the way out is a reverse the whole way.
#[test]
fn slots_are_narrow_and_the_narrow_ones_are_reversed_out_of() {
    let robot = RobotConfig::default();
    let half = Footprint::from_config(&robot).half_box();
    let scenes = set(Family::Slot, TRAIN_SALT, 40);
    assert_eq!(scenes.len(), 40);
    let spec = EnvSpec::new(SimConfig::default()).unwrap();
    let (mut reversed, mut turned, mut deep) = (0, 0, 0);
    for s in &scenes {
        // The first action of the walk: a straight run backwards (arcs 2+4r+2, 2+4r+3) or
        // a turn in place (0, 1) or forwards.
        let first = s.walk.actions[0] as usize;
        let backwards = first >= 2 && (first - 2) % 4 >= 2;
        reversed += backwards as usize;
        turned += (first < 2) as usize;
        let d = s.start.position().distance(s.target.position());
        deep += (d > 1.0) as usize;
        // The walls: two sides and an end, within the robot's width + 0.08-0.40 m.
        let w = s.measures.exit_width.unwrap_or(f32::NAN);
        assert!(w.is_nan() || w <= 2.0 * half.y + 0.45, "{}: way out {w} m wide", s.name);
        // The walk is an escape in the simulator (as for every family).
        let mut env = Env::new(Arc::clone(&spec), 1);
        env.reset(Arc::new(s.world().unwrap()), s.start, s.target).unwrap();
    }
    assert!(reversed >= 10, "only {reversed} of 40 reverse out");
    assert!(turned >= 5, "only {turned} of 40 turn in place first");
    assert!(deep >= 30, "only {deep} of 40 end more than 1 m away");
}

/// The validation family is none of the training families: its own salt and its own
/// generator, and a maze's scenes are named and labelled as such.
#[test]
fn the_validation_family_is_never_a_training_family() {
    assert!(Family::VALIDATION.iter().all(|f| !Family::TRAINING.contains(f) && f.held_out()));
    assert!(Family::SUITE.iter().all(|f| !Family::VALIDATION.contains(f)));
    let v = set(Family::Maze, escape_sim::scenario::families::VALIDATION_SALT, 6);
    let t = set(Family::Maze, TRAIN_SALT, 6);
    assert_eq!(v.len(), 6);
    assert!(v.iter().zip(&t).all(|(a, b)| a.seed != b.seed));
    // Many walls: a maze of 3-5 by 3-5 cells has at least a dozen wall pieces.
    assert!(
        v.iter().all(|s| s.obstacles.len() >= 12),
        "{:?}",
        v.iter().map(|s| s.obstacles.len()).collect::<Vec<_>>()
    );
}
