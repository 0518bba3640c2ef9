//! The action mask against the simulator's truth: sweep the exact footprint through each
//! action's sub-steps with parry2d, on thousands of random poses in random cluttered worlds.

use escape_sim::clutter::Clutter;
use escape_sim::{EnvSpec, Scan, SimConfig};
use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn mask_never_allows_a_colliding_substep_and_is_not_needlessly_strict() {
    let spec = EnvSpec::new(SimConfig::default()).unwrap();
    let k_max = spec.actions.substeps();
    // Obstacles at least 4 cm thick: thicker than the beam spacing (6 mm at 0.5 m) at any
    // range the swept footprint reaches.
    let clutter = Clutter {
        half_size: Vec2::new(2.0, 2.0),
        boxes: 30,
        discs: 15,
        box_half: (0.02, 0.3),
        disc_radius: (0.02, 0.05),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut scan = Scan::default();
    let (mut poses, mut checked, mut violations) = (0usize, 0usize, 0usize);
    let (mut safe_substeps, mut forbidden_safe) = (0usize, 0usize);
    let (mut tight, mut blocked_actions) = (0usize, 0usize);
    for _world in 0..100 {
        let world = clutter.world(&mut rng);
        let mut here = 0;
        while here < 160 {
            let Some(pose) = clutter.free_pose(&world, &spec.footprint, &mut rng, 1000) else { break };
            // Mostly poses close to something: that is where the mask matters.
            let clearance = world.clearance(&spec.footprint, &pose, 1.0);
            if clearance > 0.3 && rng.random::<f32>() < 0.8 {
                continue;
            }
            if clearance < 0.05 {
                tight += 1;
            }
            here += 1;
            poses += 1;
            spec.lidar.scan_exact(&world, &pose, &mut scan);
            let mask = spec.mask_table.mask(&scan);
            for a in 0..spec.actions.len() {
                let action = spec.actions.get(a).unwrap();
                // Brute force: the first sub-step at which the exact footprint collides.
                let safe = (1..=k_max)
                    .find(|&k| world.collides(&spec.footprint, &spec.actions.substep_pose(&pose, action, k)))
                    .map_or(k_max, |k| k - 1);
                let allowed = mask.max_step[a] as usize;
                checked += 1;
                if allowed > safe {
                    violations += 1;
                    eprintln!(
                        "pose {pose:?} action {a}: mask allows {allowed} sub-steps, only {safe} are safe"
                    );
                }
                if safe < k_max {
                    blocked_actions += 1;
                }
                safe_substeps += safe;
                forbidden_safe += safe.saturating_sub(allowed);
            }
        }
    }
    let strictness = forbidden_safe as f64 / safe_substeps as f64;
    println!(
        "mask vs brute force: {poses} poses ({tight} within 5 cm of an obstacle), {checked} actions, \
         {blocked_actions} with a collision inside the interval, {violations} violations; \
         the mask forbids {forbidden_safe} of {safe_substeps} safe sub-steps ({:.2}%)",
        100.0 * strictness
    );
    assert!(poses >= 12_000, "only {poses} poses sampled");
    assert!(
        blocked_actions > checked / 20,
        "the worlds are too open to test anything ({blocked_actions} blocked)"
    );
    assert_eq!(violations, 0, "the mask allowed sub-steps that collide");
    // Conservative, but not needlessly so: the margin and beam spacing cost a few percent.
    assert!(strictness < 0.10, "the mask forbids {:.1}% of safe sub-steps", 100.0 * strictness);
}
