//! A random agent in random cluttered worlds: with the mask it never collides; without it,
//! it does.

use escape_sim::clutter::Clutter;
use escape_sim::{Env, EnvSpec, Outcome, SimConfig};
use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::sync::Arc;

fn run(masked: bool, episodes: usize) -> HashMap<Outcome, usize> {
    let mut config = SimConfig::default();
    config.mask.enforce = masked;
    config.episode.max_steps = 300;
    let spec = EnvSpec::new(config).unwrap();
    let clutter = Clutter {
        half_size: Vec2::new(2.0, 2.0),
        boxes: 25,
        discs: 10,
        box_half: (0.02, 0.3),
        disc_radius: (0.02, 0.05),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut env = Env::new(Arc::clone(&spec), 5);
    let mut outcomes = HashMap::new();
    let mut done = 0;
    while done < episodes {
        let world = Arc::new(clutter.world(&mut rng));
        let (Some(start), Some(target)) = (
            clutter.free_pose(&world, &spec.footprint, &mut rng, 1000),
            clutter.free_pose(&world, &spec.footprint, &mut rng, 1000),
        ) else {
            continue;
        };
        env.reset(world, start, target).unwrap();
        loop {
            let action = if masked {
                let valid: Vec<usize> = (0..spec.actions.len()).filter(|&a| env.mask().is_valid(a)).collect();
                if valid.is_empty() { 0 } else { valid[rng.random_range(0..valid.len())] }
            } else {
                rng.random_range(0..spec.actions.len())
            };
            let step = env.step(action).unwrap();
            assert_eq!(step.terminated || step.truncated, step.outcome.is_some());
            if let Some(o) = step.outcome {
                *outcomes.entry(o).or_default() += 1;
                break;
            }
        }
        done += 1;
    }
    outcomes
}

#[test]
fn masked_random_agent_never_collides() {
    let outcomes = run(true, 200);
    println!("masked random agent, 200 episodes: {outcomes:?}");
    assert_eq!(outcomes.get(&Outcome::Collision), None, "{outcomes:?}");
    // It did drive: most episodes ran to the time limit rather than getting stuck at once.
    assert!(outcomes.get(&Outcome::Timeout).copied().unwrap_or(0) > 100, "{outcomes:?}");
}

#[test]
fn unmasked_random_agent_collides() {
    let outcomes = run(false, 200);
    println!("unmasked random agent, 200 episodes: {outcomes:?}");
    assert!(outcomes.get(&Outcome::Collision).copied().unwrap_or(0) > 50, "{outcomes:?}");
}
