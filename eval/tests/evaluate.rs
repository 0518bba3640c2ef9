//! The evaluator end to end on a small test set: reproducible, parallel, and the baselines
//! do what a planner should.

use escape_eval::episodes::episodes;
use escape_eval::method::{Baseline, Method};
use escape_eval::report::summarize;
use escape_eval::run::{Specs, Workload, evaluate};
use escape_sim::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use escape_sim::scenario::Category;
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::{ActionSet, Footprint, SimConfig, World};
use std::sync::Arc;

fn small_test_set() -> Vec<escape_sim::scenario::Scenario> {
    let cfg = ScenarioConfig { test: 20, ..ScenarioConfig::default() };
    generate_set(SetName::Test, &RobotConfig::default(), &ActionsConfig::default(), &cfg, 2, &|_| {})
        .into_iter()
        .map(|g| g.scenario)
        .collect()
}

#[test]
fn episodes_start_and_end_on_the_walk_and_are_seeded() {
    let test = small_test_set();
    let f = Footprint::from_config(&RobotConfig::default());
    let actions = ActionSet::new(&RobotConfig::default(), &ActionsConfig::default());
    let a = episodes(&test, 12, 5, &actions, &f);
    let b = episodes(&test, 12, 5, &actions, &f);
    let c = episodes(&test, 12, 6, &actions, &f);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_eq!(a.len(), 60);
    for c in Category::ALL {
        assert_eq!(a.iter().filter(|e| e.category == c.as_str()).count(), 12);
    }
    for e in &a {
        let s = &test[e.scenario];
        assert_eq!(s.category.map(|c| c.as_str()), Some(e.category.as_str()));
        let world = s.world().unwrap();
        assert!(!world.collides(&f, &e.start), "episode {} starts in collision", e.index);
        assert!(!world.collides(&f, &e.target), "episode {} targets a collision", e.index);
        assert!(e.start.position().distance(s.start.position()) <= 0.11);
        let end = s.walk.poses.last().unwrap();
        assert!(e.target.position().distance(glam::Vec2::new(end[0], end[1])) <= 0.31);
    }
}

#[test]
fn evaluation_is_reproducible_across_thread_counts() {
    let test = small_test_set();
    let worlds: Vec<Arc<World>> = test.iter().map(|s| Arc::new(s.world().unwrap())).collect();
    let f = Footprint::from_config(&RobotConfig::default());
    let actions = ActionSet::new(&RobotConfig::default(), &ActionsConfig::default());
    let eps = episodes(&test, 6, 9, &actions, &f);
    let specs = Specs::new(&SimConfig::default()).unwrap();
    for name in ["ros-nav@0.20", "rrt@0.18"] {
        let make = || -> Box<dyn Method> { Box::new(Baseline::parse(name).unwrap()) };
        let work = Workload { specs: &specs, test: &test, worlds: &worlds, episodes: &eps };
        let one = evaluate(&make, &work, 1, &|_| false, &|_, _| {});
        let two = evaluate(&make, &work, 2, &|_| false, &|_, _| {});
        assert_eq!(one, two, "{name}");
        let report = summarize(name, &one);
        println!("{name}: total {:.3}, planning {:?}", report.total, report.planning);
        // Planning can only help in categories whose exits the inflated robot fits.
        assert!(report.planning.unwrap() > 0.0);
        assert!(report.per_category[0].success > 0.5, "{name} fails the simple scenarios: {report:?}");
    }
}

#[test]
fn the_inflation_decides_what_a_planner_can_plan() {
    // A 0.44 m door: a 0.18 m inflation fits through it, a 0.25 m one cannot.
    let mut o = escape_sim::clutter::walls(glam::Vec2::new(1.5, 1.0));
    o.push(escape_sim::Obstacle::rect(glam::Vec2::new(0.0, -0.61), glam::Vec2::new(0.05, 0.39), 0.0));
    o.push(escape_sim::Obstacle::rect(glam::Vec2::new(0.0, 0.61), glam::Vec2::new(0.05, 0.39), 0.0));
    let world = Arc::new(World::new(o).unwrap());
    let bounds = (glam::Vec2::new(-1.6, -1.1), glam::Vec2::new(1.6, 1.1));
    let (s, t) = (escape_sim::Pose::new(-1.0, 0.0, 0.0), escape_sim::Pose::new(1.0, 0.0, 0.0));
    let ctx = escape_eval::method::EpisodeContext { world: &world, bounds, start: s, target: t, seed: 1 };
    for (name, expect) in
        [("ros-nav@0.18", true), ("ros-nav@0.25", false), ("rrt@0.18", true), ("rrt@0.25", false)]
    {
        let mut b = Baseline::parse(name).unwrap();
        b.rrt_config.max_samples = 4000;
        assert_eq!(b.begin(&ctx), Some(expect), "{name}");
    }
    assert!(Baseline::parse("ros-nav@-1").is_none() && Baseline::parse("dwa@0.2").is_none());
}
