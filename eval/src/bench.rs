//! The simulator's and the planner's benchmarks (`escape bench sim`, `escape bench astar`):
//! they print their figures; BENCHMARKS.md records them with the machine and the command.

use anyhow::{Result, bail};
use escape_config::Config;
use escape_sim::clutter::Clutter;
use escape_sim::{Env, EnvSpec, Pose, Scan};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

/// `escape bench sim`: environment steps per second on one thread in a cluttered room,
/// with a masked random agent, and the time of each part.
pub fn sim(config: &Config, steps: u64, boxes: usize, discs: usize, seed: u64) -> Result<()> {
    if steps == 0 {
        bail!("--steps must be at least 1");
    }
    let spec = EnvSpec::new(config.sim())?;
    let clutter = Clutter { boxes, discs, ..Clutter::default() };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut env = Env::new(Arc::clone(&spec), seed);
    let worlds: Vec<_> = (0..8).map(|_| Arc::new(clutter.world(&mut rng))).collect();
    let reset = |env: &mut Env, rng: &mut ChaCha8Rng| -> Result<()> {
        for _ in 0..50 {
            let world = Arc::clone(&worlds[rng.random_range(0..worlds.len())]);
            let start = clutter.free_pose(&world, &spec.footprint, rng, 500);
            let target = clutter.free_pose(&world, &spec.footprint, rng, 500);
            if let (Some(s), Some(t)) = (start, target)
                && env.reset(world, s, t).is_ok()
                && !env.mask().all_invalid()
            {
                return Ok(());
            }
        }
        bail!("found no free start and target in the cluttered room: too many obstacles for its size?")
    };
    reset(&mut env, &mut rng)?;

    let mut outcomes: BTreeMap<&str, u64> = BTreeMap::new();
    let mut sample: Vec<(Arc<escape_sim::World>, Pose)> = Vec::new();
    let mut valid = Vec::with_capacity(spec.actions.len());
    let t0 = Instant::now();
    let mut reset_time = 0.0;
    for i in 0..steps {
        valid.clear();
        valid.extend((0..spec.actions.len()).filter(|&a| env.mask().is_valid(a)));
        let action = if valid.is_empty() { 0 } else { valid[rng.random_range(0..valid.len())] };
        let step = env.step(action)?;
        if i % 97 == 0
            && sample.len() < 4096
            && let Some(world) = env.world()
        {
            sample.push((Arc::clone(world), env.pose()));
        }
        if let Some(o) = step.outcome {
            *outcomes.entry(o.as_str()).or_default() += 1;
            let r0 = Instant::now();
            reset(&mut env, &mut rng)?;
            reset_time += r0.elapsed().as_secs_f64();
        }
    }
    let total = t0.elapsed().as_secs_f64() - reset_time;
    let per_step = total / steps as f64;

    // The parts, timed alone over poses sampled from the run.
    let repeat = (200_000 / sample.len().max(1)).max(1);
    let mut scan = Scan::default();
    let t = Instant::now();
    for _ in 0..repeat {
        for (w, p) in &sample {
            spec.lidar.scan_exact(w, p, &mut scan);
            black_box(&scan);
        }
    }
    let lidar_us = t.elapsed().as_secs_f64() * 1e6 / (repeat * sample.len()) as f64;
    let scans: Vec<Scan> = sample
        .iter()
        .map(|(w, p)| {
            let mut s = Scan::default();
            spec.lidar.scan_exact(w, p, &mut s);
            s
        })
        .collect();
    let mut mask = escape_sim::ActionMask::default();
    let t = Instant::now();
    for _ in 0..repeat {
        for s in &scans {
            spec.mask_table.evaluate(s, &mut mask);
            black_box(&mask);
        }
    }
    let mask_us = t.elapsed().as_secs_f64() * 1e6 / (repeat * scans.len()) as f64;
    // The held base's safe commands (escape serve, eval --base hold|accel): the sweep of
    // escape_sim::safety, from rest and from a random action at full speed with 0.1 s of
    // latency.
    let sweep_repeat = (2_000 / scans.len().max(1)).max(1);
    let mut sweep_us = [0.0f64; 2];
    for (i, moving) in [false, true].into_iter().enumerate() {
        let t = Instant::now();
        for r in 0..sweep_repeat {
            for (j, s) in scans.iter().enumerate() {
                let motion = if moving {
                    let a = spec
                        .actions
                        .get((j + r) % spec.actions.len())
                        .unwrap_or(escape_sim::Action { w: 0.0, v: 0.0 });
                    escape_sim::Motion { velocity: a, previous: a, latency: 0.1 }
                } else {
                    escape_sim::Motion::rest()
                };
                black_box(escape_sim::SafeCommands::sweep(&spec, s, &motion));
            }
        }
        sweep_us[i] = t.elapsed().as_secs_f64() * 1e6 / (sweep_repeat * scans.len()) as f64;
    }
    let k = spec.actions.substeps();
    let t = Instant::now();
    let mut hits = 0usize;
    for (w, p) in &sample {
        for a in spec.actions.actions() {
            for s in 1..=k {
                hits += w.collides(&spec.footprint, &spec.actions.substep_pose(p, *a, s)) as usize;
            }
        }
    }
    black_box(hits);
    let collide_us = t.elapsed().as_secs_f64() * 1e6 / (sample.len() * spec.actions.len()) as f64;

    let episodes: u64 = outcomes.values().sum();
    println!("escape bench sim");
    println!(
        "  world: {:.0} m x {:.0} m room, 4 walls + {boxes} boxes + {discs} discs; {} beams, {} actions x {k} sub-steps",
        2.0 * clutter.half_size.x,
        2.0 * clutter.half_size.y,
        spec.lidar.beams(),
        spec.actions.len()
    );
    println!("  agent: uniform over the valid actions (masked), mask.enforce = {}", spec.config.mask.enforce);
    println!(
        "  {steps} steps in {total:.2} s on one thread: {:.0} steps/s ({:.2} us/step), resets excluded",
        1.0 / per_step,
        per_step * 1e6
    );
    let ends: Vec<String> = outcomes.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!("  episodes ended: {episodes} ({})", ends.join(", "));
    println!(
        "  parts alone, mean over {} sampled poses: lidar scan {lidar_us:.2} us, action mask {mask_us:.2} us, \
         collision check of one action's {k} sub-steps {collide_us:.2} us",
        sample.len()
    );
    println!(
        "  safe commands for a held base (the sweep over {} bases, [mask] dynamic): from rest {:.1} us, at full \
         speed with 0.1 s latency {:.1} us",
        escape_sim::base::SWEPT_BASES,
        sweep_us[0],
        sweep_us[1]
    );
    Ok(())
}

/// `escape bench astar`: A* planning time on the test-set scenarios, as the guide and the
/// ros-nav baselines run it, and the evaluator's episodes per second.
pub fn astar(config: &Config, inflations: &[f32], cell: f32) -> Result<()> {
    use escape_sim::scenario::sets::{SetName, generate_set};
    if !(cell.is_finite() && cell > 0.0 && cell <= 0.1) {
        bail!("--cell must be in (0, 0.1] m (got {cell})");
    }
    let test: Vec<_> =
        generate_set(SetName::Test, &config.robot, &config.actions, &config.scenarios, 2, &|_| {})
            .into_iter()
            .map(|g| g.scenario)
            .collect();
    let worlds: Vec<_> = test.iter().map(|s| s.world()).collect::<Result<_, _>>()?;
    println!("escape bench astar: {} test-set scenarios, {cell} m cells, one thread", test.len());
    for &r in inflations {
        if !(r.is_finite() && r > 0.0) {
            bail!("inflation radii must be > 0 (got {r})");
        }
        let mut times = Vec::with_capacity(test.len());
        let mut found = 0;
        for (s, w) in test.iter().zip(&worlds) {
            let t = Instant::now();
            let p = escape_sim::planning::plan_astar(
                w,
                (s.bounds.min.into(), s.bounds.max.into()),
                s.start.position(),
                s.target.position(),
                r,
                cell,
            );
            times.push(t.elapsed().as_secs_f64() * 1e3);
            found += p.is_some() as usize;
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        println!(
            "  inflation {r:.4} m: mean {mean:.2} ms, median {:.2} ms, max {:.2} ms per plan; path found in {found}/{}",
            times[times.len() / 2],
            times[times.len() - 1],
            test.len()
        );
    }
    Ok(())
}
