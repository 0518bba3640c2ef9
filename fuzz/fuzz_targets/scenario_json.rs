//! A scenario file (`escape scenarios`, `import-map`, a user's own): any bytes give a scenario
//! or an error, never a panic; a scenario that loads writes back to JSON that loads the same,
//! and goes on through what `escape eval` does with it first: its world is built, and the
//! planners' clearance grid over its bounds (here at 0.25 m cells, so that a 100 m scene
//! stays quick to fuzz) answers clearances and an A* query from start to target.
#![no_main]
use escape_sim::config::RobotConfig;
use escape_sim::grid::ClearanceGrid;
use escape_sim::robot::Footprint;
use escape_sim::scenario::Scenario;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let footprint = Footprint::from_config(&RobotConfig::default());
    if let Ok(s) = Scenario::from_json(text, "fuzz.json", &footprint) {
        let back = Scenario::from_json(&s.to_json(), "fuzz.json", &footprint).expect("its own JSON loads");
        assert_eq!(back.to_json(), s.to_json());
        let world = s.world().expect("a scenario that loads has a world");
        let mut grid = ClearanceGrid::new(&world, s.bounds.min.into(), s.bounds.max.into(), 0.25, 1.0);
        let (nx, ny) = grid.size();
        for (ix, iy) in [(0, 0), (nx / 2, ny / 2), (nx.saturating_sub(1), ny.saturating_sub(1))] {
            if ix < nx && iy < ny {
                assert!(!grid.clearance(ix, iy).is_nan());
            }
        }
        let _ = grid.astar(s.start.position(), s.target.position(), footprint.inscribed_radius());
    }
});
