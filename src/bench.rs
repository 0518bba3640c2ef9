//! `escape bench ...`: benchmarks that print their figures. Record them in BENCHMARKS.md
//! with the machine and the command.

use crate::config::Config;
use anyhow::{Result, bail};
use escape_sim::clutter::Clutter;
use escape_sim::{Env, EnvSpec, Pose, Scan};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::hint::black_box;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Subcommand, Debug)]
pub enum Bench {
    /// Environment steps per second on one thread (lidar, mask, collision, reward) in a
    /// cluttered 6 m x 6 m room, with a masked random agent, plus the time of each part.
    Sim {
        /// Environment steps to time.
        #[arg(long, default_value_t = 300_000)]
        steps: u64,
        /// Boxes scattered in the room (plus 4 walls).
        #[arg(long, default_value_t = 40)]
        boxes: usize,
        /// Chair-leg discs scattered in the room.
        #[arg(long, default_value_t = 10)]
        discs: usize,
        /// Seed of the worlds, poses and agent.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// A* planning time on the test-set scenarios (0.02 m cells by default), as the guide
    /// and the ros-nav baselines run it, and the evaluator's episodes per second.
    Astar {
        /// Inflation radii to time, metres.
        #[arg(long, value_delimiter = ',', default_value = "0.18,0.2475")]
        inflation: Vec<f32>,
        /// Grid cell, metres.
        #[arg(long, default_value_t = 0.02)]
        cell: f32,
    },
    /// SAC updates per second at the configured batch (default network and the paper-sized
    /// one), and actor inference latency at batch 1 and 64.
    Learner {
        /// Seconds to time each measurement.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// Replay server over loopback gRPC: transitions/s inserted from 1 and 4 clients, and
    /// batches/s sampled, with transitions of the configured size (500 beams, 42 actions).
    /// `escape serve`'s Act latency over loopback gRPC (p50/p99) at 1 and 16 concurrent
    /// clients, and requests/s, with a 500-beam scan.
    Serve {
        /// Weights to serve.
        #[arg(long, default_value = "checkpoints/ours-families/actor.weights")]
        checkpoint: std::path::PathBuf,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    Replay {
        /// Seconds per measurement.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Transitions per insert request.
        #[arg(long, default_value_t = 64)]
        insert_batch: usize,
        /// Transitions per sampled batch.
        #[arg(long, default_value_t = 256)]
        sample_batch: u32,
        /// Run the replay with its write-ahead log in this folder (inserts acknowledged once
        /// synced to disk, as `escape replay --checkpoint` does by default); default: no log.
        #[arg(long, value_name = "DIR")]
        wal: Option<std::path::PathBuf>,
    },
}

pub fn run(bench: &Bench, config: &Config) -> Result<ExitCode> {
    match bench {
        Bench::Sim { steps, boxes, discs, seed } => sim(config, *steps, *boxes, *discs, *seed),
        Bench::Astar { inflation, cell } => astar(config, inflation, *cell),
        Bench::Learner { seconds } => learner(config, *seconds),
        Bench::Serve { checkpoint, seconds } => crate::serve::bench(config, checkpoint, *seconds),
        Bench::Replay { seconds, insert_batch, sample_batch, wal } => {
            crate::services::bench_replay(config, *seconds, *insert_batch, *sample_batch, wal.as_deref())
        }
    }
}

fn sim(config: &Config, steps: u64, boxes: usize, discs: usize, seed: u64) -> Result<ExitCode> {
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
        if i % 97 == 0 && sample.len() < 4096 {
            sample.push((Arc::clone(env.world().expect("reset")), env.pose()));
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
    Ok(ExitCode::SUCCESS)
}

fn astar(config: &Config, inflations: &[f32], cell: f32) -> Result<ExitCode> {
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
    Ok(ExitCode::SUCCESS)
}

fn learner(config: &Config, seconds: f64) -> Result<ExitCode> {
    use escape_policy::inference::Policy;
    use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
    let shape = ObservationShape {
        beams: config.lidar.beams,
        target: escape_sim::observation::TARGET_LEN,
        actions: escape_sim::ActionSet::new(&config.robot, &config.actions).len(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    println!(
        "escape bench learner: burn flex backend (CPU), {} threads available",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    for (label, pc) in [("default ([policy])", config.policy.clone()), ("paper-sized", PolicyConfig::paper())]
    {
        let b = pc.batch;
        let mut batch = Batch { size: b, ..Batch::default() };
        let fill = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random::<f32>()).collect::<Vec<f32>>();
        batch.lidar = fill(b * shape.beams, &mut rng);
        batch.next_lidar = fill(b * shape.beams, &mut rng);
        batch.target = fill(b * shape.target, &mut rng);
        batch.next_target = fill(b * shape.target, &mut rng);
        batch.mask =
            (0..b * shape.actions).map(|_| if rng.random::<f32>() < 0.8 { 1.0 } else { 0.0 }).collect();
        batch.next_mask = batch.mask.clone();
        batch.action = (0..b).map(|_| rng.random_range(0..shape.actions) as i64).collect();
        batch.reward = fill(b, &mut rng);
        batch.terminated = (0..b).map(|_| (rng.random::<f32>() < 0.05) as u8 as f32).collect();
        let mut sac = Sac::new(pc.clone(), shape);
        let params = {
            use burn::module::Module;
            sac.actor.num_params()
        };
        sac.update(&batch); // warm-up
        let t = Instant::now();
        let mut n = 0;
        while t.elapsed().as_secs_f64() < seconds || n < 3 {
            sac.update(&batch);
            n += 1;
        }
        let ups = n as f64 / t.elapsed().as_secs_f64();
        let policy = Policy::from_actor(&sac.actor, pc.clone(), shape);
        let lat = |rows: usize| {
            let (l, tg, m) = (
                batch.lidar[..rows * shape.beams].to_vec(),
                batch.target[..rows * shape.target].to_vec(),
                batch.mask[..rows * shape.actions].to_vec(),
            );
            let _ = policy.act_batch::<ChaCha8Rng>(&l, &tg, &m, rows, None);
            let mut times = Vec::new();
            let t0 = Instant::now();
            while t0.elapsed().as_secs_f64() < seconds.min(2.0) || times.len() < 5 {
                let t = Instant::now();
                let _ = black_box(policy.act_batch::<ChaCha8Rng>(&l, &tg, &m, rows, None));
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            times[times.len() / 2]
        };
        let (l1, l64) = (lat(1), lat(64));
        println!(
            "  {label}: d_model {} layers {} heads {} d_ff {} hidden {}, {params} parameters per network: \
             {ups:.1} SAC updates/s at batch {b}; inference median {l1:.3} ms at batch 1, {l64:.3} ms at batch 64",
            pc.d_model, pc.layers, pc.heads, pc.d_ff, pc.hidden
        );
    }
    Ok(ExitCode::SUCCESS)
}
