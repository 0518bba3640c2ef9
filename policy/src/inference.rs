//! Acting with a trained actor: one observation or a batch, deterministic (argmax of the
//! masked policy) or stochastic (a sample of it). Runs without autodiff.

use crate::config::{ObservationShape, PolicyConfig};
use crate::network::PolicyNet;
use crate::sac::{ObsTensors, masked_policy};
use burn::module::Module;
use burn::tensor::Device;
use rand::Rng;

pub use crate::errors::{ProbeError, ShapeError};

/// The actor, ready to act.
pub struct Policy {
    pub config: PolicyConfig,
    pub shape: ObservationShape,
    actor: PolicyNet,
    device: Device,
}

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub action: usize,
    /// pi(.|s) over all actions (0 for masked ones).
    pub probs: Vec<f32>,
}

impl Policy {
    /// A no-grad copy of `actor` on its inner device.
    pub fn from_actor(actor: &PolicyNet, config: PolicyConfig, shape: ObservationShape) -> Self {
        let actor = actor.valid();
        let device = actor.devices().first().cloned().unwrap_or_else(Device::flex);
        Self { config, shape, actor, device }
    }

    /// Actor weights (the `ESCW` bytes of `weights::encode_actor`) as a policy on the CPU:
    /// (policy, weights version). Weights of another network config are refused.
    pub fn from_weights(
        bytes: &[u8],
        config: PolicyConfig,
        shape: ObservationShape,
    ) -> Result<(Self, u64), crate::weights::WeightsError> {
        let (actor, version) = crate::weights::decode_actor(bytes, &config, &shape, &Device::flex())?;
        let policy = Self::from_actor(&actor, config, shape);
        policy.probe().map_err(|why| crate::weights::WeightsError::Unusable { why })?;
        Ok((policy, version))
    }

    /// This actor as an ONNX model (`escape export onnx`; [`crate::onnx::actor_model`]).
    pub fn onnx(
        &self,
        version: u64,
        metadata: &[(String, String)],
    ) -> Result<crate::onnx::ModelProto, crate::onnx::OnnxError> {
        crate::onnx::actor_model(&self.actor, &self.config, &self.shape, version, metadata)
    }

    /// Runs probe observations through the network (an open scan, a near wall, a scan at
    /// mid range; every action valid, then two thirds of them) and checks that every answer
    /// is a distribution: finite, non-negative, summing to 1. Weights that are finite but
    /// unusable (scaled past what the layers can hold: every answer NaN) fail it, so they are
    /// refused when they are loaded instead of failing every request afterwards.
    pub fn probe(&self) -> Result<(), ProbeError> {
        let (b, t, a) = (self.shape.beams, self.shape.target, self.shape.actions);
        let rows = 6;
        let mut lidar = Vec::with_capacity(rows * b);
        let mut mask = Vec::with_capacity(rows * a);
        for r in 0..rows {
            let level = [1.0f32, 0.02, 0.4][r % 3];
            lidar.extend((0..b).map(|i| level * (1.0 - 0.3 * (i as f32 / b as f32))));
            mask.extend((0..a).map(|i| if r < 3 || i % 3 != 0 { 1.0f32 } else { 0.0 }));
        }
        let target: Vec<f32> =
            (0..rows * t).map(|i| [0.3f32, 0.1, 0.5, 1.0, 0.0][i % t.clamp(1, 5)]).collect();
        let decisions =
            self.act_batch_tempered::<rand_chacha::ChaCha8Rng>(&lidar, &target, &mask, rows, None, 1.0)?;
        for (row, d) in decisions.iter().enumerate() {
            let sum: f32 = d.probs.iter().sum();
            if let Some(&p) = d.probs.iter().find(|p| !p.is_finite() || **p < 0.0) {
                return Err(ProbeError::Probability { row, p });
            }
            if (sum - 1.0).abs() > 1e-3 {
                return Err(ProbeError::Sum { row, sum });
            }
        }
        Ok(())
    }

    fn check(&self, lidar: &[f32], target: &[f32], mask: &[f32], rows: usize) -> Result<(), ShapeError> {
        for (field, got, n) in [
            ("lidar", lidar.len(), self.shape.beams),
            ("target", target.len(), self.shape.target),
            ("mask", mask.len(), self.shape.actions),
        ] {
            if got != n * rows {
                return Err(ShapeError { field, got, expected: n * rows });
            }
        }
        Ok(())
    }

    /// Decisions for `rows` observations given as flat row-major vectors. With an `rng` the
    /// action is sampled from the policy; without, it is the most probable one.
    pub fn act_batch<R: Rng + ?Sized>(
        &self,
        lidar: &[f32],
        target: &[f32],
        mask: &[f32],
        rows: usize,
        rng: Option<&mut R>,
    ) -> Result<Vec<Decision>, ShapeError> {
        self.act_batch_tempered(lidar, target, mask, rows, rng, 1.0)
    }

    /// As [`Policy::act_batch`], sampling (with an `rng`) from the policy sharpened by
    /// `temperature`: p_i^(1/T), renormalised (T = 1 is the policy itself; T -> 0 tends to
    /// greedy). `Decision::probs` is always the policy's own distribution. A temperature
    /// that is not finite and positive samples at 1.
    #[expect(clippy::expect_used, reason = "the policy's outputs are f32 tensors")]
    pub fn act_batch_tempered<R: Rng + ?Sized>(
        &self,
        lidar: &[f32],
        target: &[f32],
        mask: &[f32],
        rows: usize,
        rng: Option<&mut R>,
        temperature: f32,
    ) -> Result<Vec<Decision>, ShapeError> {
        let inv_t = if temperature.is_finite() && temperature > 0.0 { 1.0 / temperature } else { 1.0 };
        self.check(lidar, target, mask, rows)?;
        let obs = ObsTensors::new(lidar, target, mask, rows, &self.shape, &self.device);
        let valid = self.config.masking.then(|| obs.valid());
        let logits = self.actor.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
        let (probs, _) = masked_policy(logits, valid);
        let flat: Vec<f32> = probs.into_data().try_to_vec::<f32>().expect("f32 probabilities");
        let a = self.shape.actions;
        let mut rng = rng;
        Ok(flat
            .chunks_exact(a)
            .map(|p| {
                let action = match rng.as_deref_mut() {
                    Some(r) if inv_t != 1.0 => {
                        let q: Vec<f32> =
                            p.iter().map(|&x| if x > 0.0 { x.powf(inv_t) } else { 0.0 }).collect();
                        let total: f32 = q.iter().sum();
                        if total.is_finite() && total > 0.0 {
                            sample(&q, r.random::<f32>() * total)
                        } else {
                            argmax(p)
                        }
                    }
                    Some(r) => sample(p, r.random()),
                    None => argmax(p),
                };
                Decision { action, probs: p.to_vec() }
            })
            .collect())
    }

    /// One observation.
    pub fn act<R: Rng + ?Sized>(
        &self,
        lidar: &[f32],
        target: &[f32],
        mask: &[f32],
        rng: Option<&mut R>,
    ) -> Result<Decision, ShapeError> {
        Ok(self.act_batch(lidar, target, mask, 1, rng)?.remove(0))
    }
}

/// The first index whose cumulative weight exceeds `u` (the most probable one if rounding
/// leaves `u` beyond the total).
fn sample(p: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    p.iter()
        .position(|&x| {
            acc += x;
            u < acc
        })
        .unwrap_or_else(|| argmax(p))
}

fn argmax(p: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in p.iter().enumerate() {
        if x > p[best] {
            best = i;
        }
    }
    best
}
