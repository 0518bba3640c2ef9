//! Prints how often the generator's first attempt gets its category's labels, per category.
//! `cargo run --release -p escape-sim --example scenario_stats [N per category]`
use escape_sim::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use escape_sim::scenario::{Category, generate::generate};
use std::time::Instant;

fn main() {
    let n: u64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(40);
    let (robot, actions, cfg) = (RobotConfig::default(), ActionsConfig::default(), ScenarioConfig::default());
    for c in Category::ALL {
        let t = Instant::now();
        let mut ok = 0;
        let mut wrong = std::collections::BTreeMap::new();
        for seed in 0..n {
            let s = generate(c, seed * 7919 + 13, &robot, &actions, &cfg);
            if Category::from_labels(&s.labels) == Some(c) {
                ok += 1;
            } else {
                *wrong.entry(format!("{:?}", s.labels)).or_insert(0) += 1;
                if std::env::var("VERBOSE").is_ok() {
                    println!("  seed {} labels {:?} {:?}", seed * 7919 + 13, s.labels, s.measures);
                }
            }
        }
        println!(
            "{:8} first-try agreement {ok}/{n}  ({:.1} ms/scenario)  wrong: {wrong:?}",
            c.as_str(),
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
}
