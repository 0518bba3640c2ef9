//! PPO with the same network, for the paper's on-policy comparison: a masked categorical
//! actor and a state-value critic (the same architecture with one output), generalised
//! advantage estimation, the clipped surrogate objective, a value loss and an entropy
//! bonus, several epochs of minibatches per rollout.

use crate::config::config_hash;
use crate::config::{ObservationShape, PolicyConfig};
use crate::network::PolicyNet;
use crate::sac::{ObsTensors, adam, entropy, masked_policy};
use crate::weights::{Counters, PPO_CHECKPOINT_MAGIC, WeightsError};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

pub use crate::config::PpoConfig;

/// One rollout of `envs` environments over `steps` steps, time-major (row t * envs + e).
#[derive(Debug, Clone, Default)]
pub struct Rollout {
    pub envs: usize,
    pub steps: usize,
    pub lidar: Vec<f32>,
    pub target: Vec<f32>,
    pub mask: Vec<f32>,
    pub action: Vec<i64>,
    pub log_prob: Vec<f32>,
    pub value: Vec<f32>,
    pub reward: Vec<f32>,
    /// The episode ended after this step (terminated or truncated).
    pub done: Vec<bool>,
    /// Value to bootstrap from after this step: V(s') for a truncation or a running
    /// episode, 0 after a termination (filled for every row).
    pub next_value: Vec<f32>,
}

/// The rows `rows` (indices) of a row-major buffer of rows `width` wide, in that order.
pub fn gather(buffer: &[f32], width: usize, rows: &[usize]) -> Vec<f32> {
    rows.iter().flat_map(|&i| buffer[i * width..(i + 1) * width].iter().copied()).collect()
}

/// Advantages and returns by GAE over a time-major rollout.
pub fn gae(r: &Rollout, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let n = r.envs * r.steps;
    let mut adv = vec![0.0f32; n];
    for e in 0..r.envs {
        let mut running = 0.0f32;
        for t in (0..r.steps).rev() {
            let i = t * r.envs + e;
            let delta = r.reward[i] + gamma * r.next_value[i] - r.value[i];
            running = if r.done[i] { delta } else { delta + gamma * lambda * running };
            adv[i] = running;
        }
    }
    let ret = adv.iter().zip(&r.value).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// What one PPO update did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PpoStats {
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    /// The approximate KL divergence of the new policy from the acting one on the last
    /// minibatch, E[(r - 1) - log r] (Schulman's k3 estimator, CleanRL's `approx_kl`).
    pub approx_kl: f32,
    /// The share of the update's ratios outside [1 - clip, 1 + clip], over every minibatch.
    pub clip_fraction: f32,
    /// 1 - Var(returns - values) / Var(returns) of the rollout, with the values it was
    /// collected with (1: the critic explains the returns; 0 or below: no better than their mean).
    pub explained_variance: f32,
}

/// 1 - Var(returns - values) / Var(returns) (NaN when the returns do not vary).
pub fn explained_variance(returns: &[f32], values: &[f32]) -> f32 {
    let n = returns.len().min(values.len());
    if n == 0 {
        return f32::NAN;
    }
    let var = |v: &mut dyn Iterator<Item = f32>| {
        let v: Vec<f64> = v.map(f64::from).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64
    };
    let vr = var(&mut returns[..n].iter().copied());
    if vr <= 0.0 {
        return f32::NAN;
    }
    let vd = var(&mut returns[..n].iter().zip(&values[..n]).map(|(r, v)| r - v));
    (1.0 - vd / vr) as f32
}

/// The PPO learner.
pub struct Ppo {
    pub config: PolicyConfig,
    pub ppo: PpoConfig,
    pub shape: ObservationShape,
    pub device: Device,
    pub actor: PolicyNet,
    pub critic: PolicyNet,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    pub updates: u64,
}

impl Ppo {
    /// The learner's whole state as checkpoint bytes (format of [`crate::weights`], magic
    /// [`crate::weights::PPO_CHECKPOINT_MAGIC`]); `counters` are the caller's (environment
    /// steps, episodes, seconds), `updates` is added.
    pub fn encode_checkpoint(&self, counters: &Counters) -> Result<Vec<u8>, WeightsError> {
        use crate::weights::{optimizer_bytes, push_section, record_bytes};
        let mut out = crate::weights::header(PPO_CHECKPOINT_MAGIC, config_hash(&self.config, &self.shape));
        let config = toml::to_string(&self.config).map_err(|e| WeightsError::Config(e.to_string()))?;
        push_section(&mut out, "config", config.as_bytes());
        let shape = format!("{} {} {}", self.shape.beams, self.shape.target, self.shape.actions);
        push_section(&mut out, "shape", shape.as_bytes());
        push_section(&mut out, "actor", &record_bytes(&self.actor)?);
        push_section(&mut out, "critic", &record_bytes(&self.critic)?);
        push_section(&mut out, "actor_opt", &optimizer_bytes(&self.actor_opt)?);
        push_section(&mut out, "critic_opt", &optimizer_bytes(&self.critic_opt)?);
        let mut all = counters.clone();
        all.insert("updates".into(), self.updates);
        push_section(&mut out, "counters", crate::weights::counters_text(&all).as_bytes());
        Ok(crate::weights::seal(out))
    }

    /// A learner from checkpoint bytes made for `config` and `shape` (the network's config
    /// hash must match; the rest, the learning rate say, is taken from `config`), and the
    /// caller's counters.
    pub fn decode_checkpoint(
        bytes: &[u8],
        config: PolicyConfig,
        ppo: PpoConfig,
        shape: ObservationShape,
        seed: u64,
    ) -> Result<(Self, Counters), WeightsError> {
        use crate::weights::{load, optimizer_from};
        let hash = config_hash(&config, &shape);
        let rest = crate::weights::check_header(bytes, PPO_CHECKPOINT_MAGIC, "PPO checkpoint", hash)?;
        let sections = crate::weights::read_sections(rest)?;
        let get = |name: &str| sections.get(name).copied().ok_or_else(|| WeightsError::Missing(name.into()));
        let mut p = Self::seeded(config, ppo, shape, seed);
        p.actor = load(p.actor, get("actor")?)?;
        p.critic = load(p.critic, get("critic")?)?;
        p.actor_opt = optimizer_from(adam(&p.config), get("actor_opt")?)?;
        p.critic_opt = optimizer_from(adam(&p.config), get("critic_opt")?)?;
        let mut counters = crate::weights::parse_counters(get("counters")?)?;
        p.updates = counters.remove("updates").unwrap_or(0);
        let bad = crate::sac::non_finite(&p.actor) + crate::sac::non_finite(&p.critic);
        if bad > 0 {
            return Err(WeightsError::NonFinite { what: "PPO checkpoint's networks", count: bad });
        }
        Ok((p, counters))
    }

    pub fn seeded(config: PolicyConfig, ppo: PpoConfig, shape: ObservationShape, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        Self {
            actor: PolicyNet::new(&config, &shape, &device),
            critic: PolicyNet::with_outputs(&config, &shape, 1, &device),
            actor_opt: adam(&config),
            critic_opt: adam(&config),
            config,
            ppo,
            shape,
            device,
            updates: 0,
        }
    }

    /// V(s) for `rows` observations (no gradient).
    #[expect(clippy::expect_used, reason = "the critic's outputs are f32 tensors")]
    pub fn values(&self, lidar: &[f32], target: &[f32], mask: &[f32], rows: usize) -> Vec<f32> {
        let critic = burn::module::Module::valid(&self.critic);
        let dev = Device::flex();
        let o = ObsTensors::new(lidar, target, mask, rows, &self.shape, &dev);
        critic.forward(o.lidar, o.target, o.mask).into_data().try_to_vec::<f32>().expect("f32 values")
    }

    /// Epochs of clipped-surrogate minibatch updates on `rollout`.
    /// With `critic_only` the actor is left as it is (the critic's warm-up after a run
    /// starts from trained actor weights: `escape train --init-weights`).
    pub fn update(&mut self, rollout: &Rollout, rng: &mut ChaCha8Rng, critic_only: bool) -> PpoStats {
        let (adv, ret) = gae(rollout, self.config.gamma, self.ppo.lambda);
        let n = adv.len();
        let mean = adv.iter().sum::<f32>() / n as f32;
        let sd = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / n as f32).sqrt().max(1e-6);
        let adv: Vec<f32> = adv.iter().map(|a| (a - mean) / sd).collect();
        let (b, t, a) = (self.shape.beams, self.shape.target, self.shape.actions);
        let mut order: Vec<usize> = (0..n).collect();
        let mut stats =
            PpoStats { explained_variance: explained_variance(&ret, &rollout.value), ..PpoStats::default() };
        let (mut clipped_n, mut ratios_n) = (0f64, 0usize);
        let dev = self.device.clone();
        for _ in 0..self.ppo.epochs {
            order.shuffle(rng);
            for chunk in order.chunks(self.ppo.minibatch) {
                let m = chunk.len();
                let pick = |v: &[f32], w: usize| gather(v, w, chunk);
                let obs = ObsTensors::new(
                    &pick(&rollout.lidar, b),
                    &pick(&rollout.target, t),
                    &pick(&rollout.mask, a),
                    m,
                    &self.shape,
                    &dev,
                );
                let actions: Tensor<1, Int> = Tensor::from_data(
                    TensorData::new(chunk.iter().map(|&i| rollout.action[i]).collect::<Vec<i64>>(), [m]),
                    &dev,
                );
                let old: Tensor<1> =
                    Tensor::from_data(TensorData::new(pick(&rollout.log_prob, 1), [m]), &dev);
                let advantage: Tensor<1> = Tensor::from_data(
                    TensorData::new(chunk.iter().map(|&i| adv[i]).collect::<Vec<f32>>(), [m]),
                    &dev,
                );
                let returns: Tensor<1> = Tensor::from_data(
                    TensorData::new(chunk.iter().map(|&i| ret[i]).collect::<Vec<f32>>(), [m]),
                    &dev,
                );

                if !critic_only {
                    let valid = self.config.masking.then(|| obs.valid());
                    let (p, lp) = masked_policy(
                        self.actor.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone()),
                        valid,
                    );
                    let lp_a: Tensor<1> = lp.clone().gather(1, actions.reshape([m, 1])).reshape([m]);
                    let log_ratio = lp_a - old;
                    let ratio = log_ratio.clone().exp();
                    {
                        // Diagnostics, outside the graph.
                        let (lr, r) = (log_ratio.detach(), ratio.clone().detach());
                        stats.approx_kl = (r.clone().sub_scalar(1.0) - lr).mean().into_scalar::<f32>();
                        let out = r.sub_scalar(1.0).abs().greater_elem(self.ppo.clip).float().sum();
                        clipped_n += out.into_scalar::<f32>() as f64;
                        ratios_n += m;
                    }
                    let clipped = ratio.clone().clamp(1.0 - self.ppo.clip, 1.0 + self.ppo.clip);
                    let surrogate = (ratio * advantage.clone()).min_pair(clipped * advantage);
                    let h = entropy(p, lp).mean();
                    let policy_loss = surrogate.mean().neg() - h.clone().mul_scalar(self.ppo.entropy_weight);
                    stats.policy_loss = policy_loss.clone().into_scalar::<f32>();
                    stats.entropy = h.into_scalar::<f32>();
                    let grads = GradientsParams::from_grads(policy_loss.backward(), &self.actor);
                    self.actor = self.actor_opt.step(self.config.lr, self.actor.clone(), grads);
                }

                let v: Tensor<1> = self.critic.forward(obs.lidar, obs.target, obs.mask).reshape([m]);
                let value_loss = (v - returns).powi_scalar(2).mean().mul_scalar(self.ppo.value_weight);
                stats.value_loss = value_loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(value_loss.backward(), &self.critic);
                self.critic = self.critic_opt.step(self.config.lr, self.critic.clone(), grads);
                self.updates += 1;
            }
        }
        if ratios_n > 0 {
            stats.clip_fraction = (clipped_n / ratios_n as f64) as f32;
        }
        stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_by_hand() {
        let ret = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(explained_variance(&ret, &ret), 1.0, "values that are the returns explain all");
        let mean = [2.5; 4];
        assert!(explained_variance(&ret, &mean).abs() < 1e-6, "their mean explains none");
        // Residuals 0.5 each way: Var = 0.25 against Var(ret) = 1.25.
        let v = [0.5, 2.5, 2.5, 4.5];
        assert!((explained_variance(&ret, &v) - 0.8).abs() < 1e-6);
        assert!(explained_variance(&[1.0, 1.0], &[0.0, 0.0]).is_nan(), "constant returns");
    }

    #[test]
    fn gae_by_hand() {
        // One env, three steps, the episode ends after step 1 (terminated: next value 0).
        let r = Rollout {
            envs: 1,
            steps: 3,
            value: vec![0.5, 0.2, 0.1],
            reward: vec![1.0, 0.0, 2.0],
            done: vec![false, true, false],
            next_value: vec![0.2, 0.0, 0.3],
            ..Rollout::default()
        };
        let (gamma, lambda) = (0.9f32, 0.8f32);
        let d0 = 1.0 + 0.9 * 0.2 - 0.5;
        let d1 = 0.0 + 0.0 - 0.2;
        let d2 = 2.0 + 0.9 * 0.3 - 0.1;
        let (adv, ret) = gae(&r, gamma, lambda);
        let want = [d0 + gamma * lambda * d1, d1, d2];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?} vs {want:?}");
        }
        assert!((ret[0] - (want[0] + 0.5)).abs() < 1e-6);
    }
}
