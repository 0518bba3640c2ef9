//! A scenario file (`escape scenarios`, `import-map`, a user's own): any bytes give a scenario
//! or an error, never a panic; a scenario that loads writes back to JSON that loads the same.
#![no_main]
use escape_sim::config::RobotConfig;
use escape_sim::robot::Footprint;
use escape_sim::scenario::Scenario;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let footprint = Footprint::from_config(&RobotConfig::default());
    if let Ok(s) = Scenario::from_json(text, "fuzz.json", &footprint) {
        let back = Scenario::from_json(&s.to_json(), "fuzz.json", &footprint).expect("its own JSON loads");
        assert_eq!(back.to_json(), s.to_json());
    }
});
