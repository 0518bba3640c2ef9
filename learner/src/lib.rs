//! # escape-learner
//!
//! What a learner does, as a library. [`SacLearner`] is discrete SAC with what every
//! learner of this project does around an update: time it (the
//! `escape_learner_update_seconds` histogram), say when a loss is not finite, publish
//! versioned actor weights ([`SacLearner::weights`]: version = updates, with the network's
//! config hash) and write the checkpoint beside `actor.weights` ([`SacLearner::save`]).
//! It learns from one of two batch sources:
//!
//! - [`service`]: the distributed learner (`escape learner`): batches sampled from the
//!   replay server over gRPC and prefetched while an update computes; weights broadcast to
//!   every watcher (`escape.v1.Learner/WatchWeights`); periodic and final checkpoints;
//!   resume from `learner.ckpt`.
//! - [`local`]: the same learner fed from a table in memory through the replay server's
//!   rate limiter ([`local::LocalReplay`]), with the environments of an
//!   [`escape_actor::EnvPool`] stepping between updates (`escape train --in-process`);
//!   and PPO's on-policy loop ([`local::PpoRunner`]) over the same pool.
//!
//! Invariants: a published weights version is the number of updates that made it, and
//! versions only grow; a checkpoint and its `actor.weights` are written atomically
//! (a reader sees the old file or the new one, never a torn one).

pub mod local;
pub mod service;

use anyhow::Result;
use escape_policy::weights::{Counters, encode_actor, save_checkpoint};
use escape_policy::{Batch, Sac, UpdateStats};
use escape_proto::v1::Weights;
use std::path::Path;
use std::time::Instant;

/// Discrete SAC and its bookkeeping, the same for both batch sources.
pub struct SacLearner {
    pub sac: Sac,
    /// The config hash of the network it trains (actors of another network refuse it).
    pub hash: u64,
}

impl SacLearner {
    pub fn new(sac: Sac) -> Self {
        let hash = escape_policy::config_hash(&sac.config, &sac.shape);
        Self { sac, hash }
    }

    /// One update on `batch`, timed into the update-latency histogram.
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        let t = Instant::now();
        let s = self.sac.update(batch);
        escape_proto::service::LEARNER_UPDATE_SECONDS.observe(t.elapsed());
        if !(s.critic_loss.is_finite() && s.actor_loss.is_finite()) {
            tracing::error!("update {} gave a non-finite loss ({s:?})", self.sac.updates);
        }
        s
    }

    /// The actor's weights now, as the learner publishes them (version = updates).
    pub fn weights(&self) -> Result<Weights> {
        let s = &self.sac;
        let data = encode_actor(&s.actor, &s.config, &s.shape, s.updates)?;
        Ok(Weights { version: s.updates, config_hash: self.hash, data: data.into() })
    }

    /// Writes the checkpoint (with `counters`) to `ckpt` and `weights` (as from
    /// [`Self::weights`]) to `weights_path`, each atomically.
    pub fn save(
        &self,
        ckpt: &Path,
        weights_path: &Path,
        counters: &Counters,
        weights: &Weights,
    ) -> Result<()> {
        save_checkpoint(ckpt, &self.sac, counters)?;
        escape_sim::scenario::write_atomic(weights_path, &weights.data)?;
        Ok(())
    }
}

/// `escape bench learner`: SAC updates per second at the configured batch (the default
/// network and the paper-sized one), and actor inference latency at batch 1 and 64.
pub fn bench(config: &escape_config::Config, seconds: f64) -> Result<()> {
    use escape_policy::inference::Policy;
    use escape_policy::{ObservationShape, PolicyConfig};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::hint::black_box;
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
    Ok(())
}
