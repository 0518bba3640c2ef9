//! PPO across processes (`escape learner --method ppo`): rollouts come from remote actors
//! through the replay as a queue (`replay.queue`: Reverb's queue table, each transition
//! sampled once, in insertion order; a full queue holds the actors back), not from the
//! learner's own environments. [`QueuedPpo`] is [`PpoLearner`] behind the [`Learner`]
//! seam for such rows ([`QueuedRows`]), turning them into a [`Rollout`] first:
//!
//! - **Trajectories from transitions.** The queue interleaves the transitions of every
//!   environment of every actor. The observation of step t + 1 of an episode is, byte for
//!   byte, the next observation of step t (the replay stores them so, and shares the slot),
//!   so the rows are linked into chains by that equality, in the order they came; each
//!   chain is one environment's steps. A chain ends where its episode terminated (no
//!   bootstrap), or where the rows end or the episode was cut (bootstrapped from
//!   V(next observation)): the GAE of `escape train --method ppo` over each chain.
//! - **Values from the learner's critic**, V(s) and V(s') of every row: the actors have no
//!   critic.
//! - **Lag, corrected or dropped.** A row was acted by the weights of its version, which may
//!   be a few updates behind the learner's. PPO's probability ratio is already an
//!   importance weight against the acting policy: the acting probability of each row is
//!   recomputed from the learner's own copy of those weights (it keeps the last
//!   `ppo.max_lag + 1` versions it published), so the clipped surrogate corrects for the lag
//!   as for the epochs within one update (Sample Factory's and Acme's PPO do the same with
//!   the probability the actor sent). A row whose version is older, or one this process never
//!   published (a learner restarted since), is dropped and counted (`stale_dropped`).

use crate::ppo::{PpoLearner, PpoUpdate};
use crate::{Diverged, Learner, RunCounters};
use anyhow::Result;
use escape_policy::inference::Policy;
use escape_policy::ppo::{Rollout, gather};
use escape_policy::{Batch, ObservationShape};
use escape_proto::v1::Weights;
use std::collections::{HashMap, VecDeque};
use std::path::Path;

/// Rows sampled from the queue, in insertion order, with the weights version that acted
/// each.
#[derive(Debug, Clone, Default)]
pub struct QueuedRows {
    pub batch: Batch,
    pub versions: Vec<u64>,
}

/// What one update did with its rows.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct QueuedUpdate {
    pub ppo: PpoUpdate,
    /// Rows learned from.
    pub rows: usize,
    /// Rows dropped: acted by weights older than `ppo.max_lag` updates, or unknown here.
    pub dropped: usize,
    /// The chains (environment trajectories) the rows made.
    pub chains: usize,
}

/// [`PpoLearner`] on rows from the queue.
pub struct QueuedPpo {
    pub inner: PpoLearner,
    /// The actor at each of the last versions it had, newest last.
    history: VecDeque<(u64, Policy)>,
    max_lag: usize,
    /// Rows dropped for their lag, in all (this process).
    pub stale_dropped: u64,
    /// Rows learned from, in all (this process).
    pub rows_used: u64,
}

/// One row's observation (or next observation), for linking rows into chains.
fn obs<'a>(b: &'a Batch, shape: &ObservationShape, i: usize, next: bool) -> [&'a [f32]; 3] {
    let (l, t, m) =
        if next { (&b.next_lidar, &b.next_target, &b.next_mask) } else { (&b.lidar, &b.target, &b.mask) };
    let (nb, nt, na) = (shape.beams, shape.target, shape.actions);
    [&l[i * nb..(i + 1) * nb], &t[i * nt..(i + 1) * nt], &m[i * na..(i + 1) * na]]
}

fn hash(o: &[&[f32]; 3]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for part in o {
        for x in *part {
            x.to_bits().hash(&mut h);
        }
    }
    h.finish()
}

fn same(a: &[&[f32]; 3], b: &[&[f32]; 3]) -> bool {
    a.iter()
        .zip(b)
        .all(|(x, y)| x.len() == y.len() && x.iter().zip(*y).all(|(p, q)| p.to_bits() == q.to_bits()))
}

/// The order of `rows` (indices into `b`, in the order they came) chain by chain, and for
/// each position whether a chain ends there: row j is followed by the first later row
/// whose observation is j's next observation, unless j terminated.
pub fn chains(b: &Batch, shape: &ObservationShape, rows: &[usize]) -> (Vec<usize>, Vec<bool>) {
    let mut succ: HashMap<usize, usize> = HashMap::new();
    let mut has_pred = vec![false; b.size];
    // Rows waiting for their successor, by the hash of their next observation.
    let mut open: HashMap<u64, Vec<usize>> = HashMap::new();
    for &i in rows {
        let o = obs(b, shape, i, false);
        if let Some(waiting) = open.get_mut(&hash(&o))
            && let Some(at) = waiting.iter().position(|&j| same(&obs(b, shape, j, true), &o))
        {
            let j = waiting.remove(at);
            succ.insert(j, i);
            has_pred[i] = true;
        }
        if b.terminated[i] == 0.0 {
            open.entry(hash(&obs(b, shape, i, true))).or_default().push(i);
        }
    }
    let (mut order, mut ends) = (Vec::with_capacity(rows.len()), Vec::with_capacity(rows.len()));
    for &head in rows.iter().filter(|&&i| !has_pred[i]) {
        let mut at = head;
        loop {
            order.push(at);
            match succ.get(&at) {
                Some(&next) => {
                    ends.push(false);
                    at = next;
                }
                None => {
                    ends.push(true);
                    break;
                }
            }
        }
    }
    (order, ends)
}

impl QueuedPpo {
    pub fn new(inner: PpoLearner) -> Self {
        let max_lag = inner.ppo.ppo.max_lag;
        let mut q = Self { inner, history: VecDeque::new(), max_lag, stale_dropped: 0, rows_used: 0 };
        q.remember();
        q
    }

    /// Keeps the actor at its current version (the one it publishes), forgetting the
    /// versions more than `max_lag` updates back.
    fn remember(&mut self) {
        let p = &self.inner.ppo;
        let policy = Policy::from_actor(&p.actor, p.config.clone(), p.shape);
        self.history.push_back((self.inner.version(), policy));
        while self.history.len() > self.max_lag + 1 {
            self.history.pop_front();
        }
    }

    /// The versions it can still correct for, oldest first.
    pub fn versions(&self) -> Vec<u64> {
        self.history.iter().map(|(v, _)| *v).collect()
    }

    /// `rows` as a rollout (envs 1, the chains one after another, each ending `done`), the
    /// rows dropped and the chains; None when every row was dropped.
    pub fn rollout(&self, rows: &QueuedRows) -> Result<(Option<Rollout>, usize, usize), Diverged> {
        let (b, shape) = (&rows.batch, self.inner.ppo.shape);
        let n = b.size.min(rows.versions.len());
        // The acting probability of each row's action, by the weights that acted it.
        let mut prob = vec![f32::NAN; n];
        for (v, policy) in &self.history {
            let mine: Vec<usize> = (0..n).filter(|&i| rows.versions[i] == *v).collect();
            if mine.is_empty() {
                continue;
            }
            let (l, t, m) = (
                gather(&b.lidar, shape.beams, &mine),
                gather(&b.target, shape.target, &mine),
                gather(&b.mask, shape.actions, &mine),
            );
            let decided =
                policy.act_batch::<rand_chacha::ChaCha8Rng>(&l, &t, &m, mine.len(), None).map_err(|e| {
                    Diverged {
                        run: 1,
                        max: 1,
                        last: format!("queued rows: {e}"),
                        updates: self.inner.updates(),
                    }
                })?;
            for (&i, d) in mine.iter().zip(decided) {
                let a = b.action[i] as usize;
                prob[i] = d.probs.get(a).copied().unwrap_or(0.0);
            }
        }
        // Rows of an unknown version, or whose action the acting policy could not take.
        let kept: Vec<usize> = (0..n).filter(|&i| prob[i].is_finite() && prob[i] > 0.0).collect();
        let dropped = n - kept.len();
        if kept.is_empty() {
            return Ok((None, dropped, 0));
        }
        let (order, ends) = chains(b, &shape, &kept);
        let k = order.len();
        let terminated = |j: usize| b.terminated[order[j]] != 0.0;
        let (l, t, m) = (
            gather(&b.lidar, shape.beams, &order),
            gather(&b.target, shape.target, &order),
            gather(&b.mask, shape.actions, &order),
        );
        let value = self.inner.ppo.values(&l, &t, &m, k);
        // V(s') of a row inside a chain is its successor's V(s), the next in `order` (the
        // same observation, byte for byte); only a chain cut open needs a pass of its own.
        let open: Vec<usize> = (0..k).filter(|&j| ends[j] && !terminated(j)).map(|j| order[j]).collect();
        let mut open_values = if open.is_empty() {
            Vec::new()
        } else {
            let (nl, nt, nm) = (
                gather(&b.next_lidar, shape.beams, &open),
                gather(&b.next_target, shape.target, &open),
                gather(&b.next_mask, shape.actions, &open),
            );
            self.inner.ppo.values(&nl, &nt, &nm, open.len())
        }
        .into_iter();
        let next_value = (0..k)
            .map(|j| match (terminated(j), ends[j]) {
                (true, _) => 0.0,
                (false, true) => open_values.next().unwrap_or(0.0),
                (false, false) => value[j + 1],
            })
            .collect();
        let chains = ends.iter().filter(|&&e| e).count();
        let r = Rollout {
            envs: 1,
            steps: k,
            lidar: l,
            target: t,
            mask: m,
            action: order.iter().map(|&i| b.action[i]).collect(),
            log_prob: order.iter().map(|&i| prob[i].max(1e-12).ln()).collect(),
            value,
            reward: order.iter().map(|&i| b.reward[i]).collect(),
            done: (0..k).map(|j| ends[j] || terminated(j)).collect(),
            next_value,
        };
        Ok((Some(r), dropped, chains))
    }
}

impl Learner for QueuedPpo {
    type Data = QueuedRows;
    type Stats = QueuedUpdate;
    const CHECKPOINT: &'static str = PpoLearner::CHECKPOINT;

    /// The rows as a rollout, then one PPO update on it; None (nothing learned) when every
    /// row was too old.
    fn update(&mut self, rows: &QueuedRows) -> Result<Option<QueuedUpdate>, Diverged> {
        let (rollout, dropped, chains) = self.rollout(rows)?;
        self.stale_dropped += dropped as u64;
        let Some(rollout) = rollout else {
            tracing::warn!(
                "{dropped} queued rows dropped: acted by weights versions none of {:?} (ppo.max_lag {})",
                self.versions(),
                self.max_lag
            );
            return Ok(None);
        };
        let Some(ppo) = self.inner.update(&rollout)? else { return Ok(None) };
        self.rows_used += rollout.steps as u64;
        self.remember();
        Ok(Some(QueuedUpdate { ppo, rows: rollout.steps, dropped, chains }))
    }

    fn updates(&self) -> u64 {
        self.inner.updates()
    }

    fn version(&self) -> u64 {
        self.inner.version()
    }

    fn weights(&self) -> Result<Option<Weights>> {
        self.inner.weights()
    }

    fn save(
        &self,
        ckpt: &Path,
        weights_path: &Path,
        counters: &RunCounters,
        weights: &Weights,
    ) -> Result<()> {
        self.inner.save(ckpt, weights_path, counters, weights)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: ObservationShape = ObservationShape { beams: 2, target: 1, actions: 1 };

    /// Rows of two environments interleaved: (environment, step) with observation
    /// value env*100 + step and next observation env*100 + step + 1.
    fn rows(steps: &[(u32, u32, bool)]) -> Batch {
        let mut b = Batch { size: steps.len(), ..Batch::default() };
        for &(e, t, term) in steps {
            let (o, n) = ((e * 100 + t) as f32, (e * 100 + t + 1) as f32);
            b.lidar.extend([o, o]);
            b.target.push(o);
            b.mask.push(1.0);
            b.next_lidar.extend([n, n]);
            b.next_target.push(n);
            b.next_mask.push(1.0);
            b.action.push(0);
            b.reward.push(0.0);
            b.terminated.push(term as u8 as f32);
        }
        b
    }

    #[test]
    fn interleaved_environments_come_apart_into_their_chains() {
        // Environment 1 steps 0..3, environment 2 steps 5..7 with a termination at 6 (its
        // next row, step 7, starts a new chain even though it links by value).
        let b =
            rows(&[(1, 0, false), (2, 5, false), (1, 1, false), (2, 6, true), (1, 2, false), (2, 7, false)]);
        let all: Vec<usize> = (0..b.size).collect();
        let (order, ends) = chains(&b, &SHAPE, &all);
        assert_eq!(order, vec![0, 2, 4, 1, 3, 5]);
        assert_eq!(ends, vec![false, false, true, false, true, true]);
        // A row left out (dropped for its lag) cuts its chain in two.
        let (order, ends) = chains(&b, &SHAPE, &[0, 1, 3, 4, 5]);
        assert_eq!(order, vec![0, 1, 3, 4, 5]);
        assert_eq!(ends, vec![true, false, true, true, true]);
    }
}
