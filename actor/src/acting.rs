//! The one actor loop (Acme's `EnvironmentLoop` over an actor with a `VariableSource`):
//! [`Actor::step`] restarts the environments whose episodes ended (a task drawn, the A*
//! guide on the `[actor]` schedule), steps them all with the policy its [`WeightsSource`]
//! holds now, and hands every transition to an [`Adder`]. The distributed actor
//! (`escape actor`: weights followed over gRPC, transitions streamed to the replay) and
//! `escape train --in-process` (the learner's own weights, a table in memory) are this loop
//! with another source and another adder.

use crate::{Adder, EnvPool, Stepped, Task};
use anyhow::Result;
use escape_config::ActorConfig;
use escape_policy::inference::Policy;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Where an actor's weights come from (Acme's `VariableSource`): the learner's broadcast
/// followed over gRPC (`remote`), or the learner itself in the same loop (escape-learner's
/// `local`).
pub trait WeightsSource {
    /// Calls `act` with the policy to step with now and its weights version, and answers
    /// true; false (without calling it) while there are no usable weights yet.
    fn with_policy(&mut self, act: &mut dyn FnMut(&Policy, u64) -> Result<()>) -> Result<bool>;
}

/// An actor: the environments of an [`EnvPool`], its random stream and its guidance.
pub struct Actor {
    pub pool: EnvPool,
    /// Its random stream (the in-process loop samples its replay from it too).
    pub rng: ChaCha8Rng,
    /// Whether the A* guide leads episodes (the methods `ours` and `sac-hy`).
    guided: bool,
    schedule: ActorConfig,
}

impl Actor {
    /// `pool`, its random stream seeded with `seed`; guided episodes on `schedule`'s
    /// probability (by weights version) when `guided`.
    pub fn new(pool: EnvPool, seed: u64, guided: bool, schedule: ActorConfig) -> Self {
        Self { pool, rng: ChaCha8Rng::seed_from_u64(seed), guided, schedule }
    }

    /// The probability that an episode starting at weights `version` is guided.
    pub fn guide_probability(&self, version: u64) -> f64 {
        if self.guided { self.schedule.guide_probability(version) } else { 0.0 }
    }

    /// One step of every environment with the policy `weights` holds (episodes that ended
    /// restart on a task of `next_task` first), every transition added to `adder` with the
    /// version of the weights that chose it. The transitions, or None while `weights` has
    /// none to step with (nothing stepped). An error: the environments or the adder failed.
    pub fn step(
        &mut self,
        weights: &mut dyn WeightsSource,
        next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
        adder: &mut dyn Adder,
    ) -> Result<Option<Vec<Stepped>>> {
        let mut stepped = None;
        let Self { pool, rng, guided, schedule } = self;
        let ready = weights.with_policy(&mut |policy, version| {
            let p = if *guided { schedule.guide_probability(version) } else { 0.0 };
            pool.reset_finished(rng, next_task, Some(p))?;
            let steps = pool.step(policy, rng)?;
            for s in &steps {
                adder.add(s, version)?;
            }
            stepped = Some(steps);
            Ok(())
        })?;
        Ok(if ready { stepped } else { None })
    }
}
