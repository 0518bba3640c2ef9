//! Discrete soft actor-critic with action masking (paper "RL Network", SPEC section 6),
//! written top to bottom as the equations:
//!
//! - policy: pi(.|s) = softmax(logits(s)) over the valid actions (invalid ones get
//!   probability 0 when `masking` is on);
//! - soft value of the next state: V(s') = sum_a pi(a|s') (min(Q1', Q2')(s', a) - alpha log pi(a|s'))
//!   — the expectation over the masked policy, no sampling;
//! - target: y = r + gamma (1 - terminated) V(s') — a time-limit truncation still
//!   bootstraps;
//! - critics: 0.5 (Q_i(s, a) - y)^2 for both;
//! - actor: sum_a pi(a|s) (alpha log pi(a|s) - min(Q1, Q2)(s, a)), against the critics as
//!   they were before this update's critic step;
//! - temperature: log_alpha (H(pi(.|s)) - H_target(s)) with H_target = ratio * ln(valid
//!   actions), so alpha falls while the entropy is above its target;
//! - Polyak averaging of the target critics.
//!
//! The equations are [`losses`], each on tensors and on host rows side by side; the state
//! and the dispatch are here; the update runs as [`Sac::update_autodiff`] ([`autodiff`]:
//! burn differentiates the tensor losses, on any device) or as [`fused::update`] (the host
//! rows through the hand-written network passes of [`crate::fused`], on the CPU: the
//! default there).

mod autodiff;
pub mod fused;
pub mod losses;

use crate::config::{ObservationShape, PolicyConfig};
use crate::network::PolicyNet;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::{Bool, Device, Tensor, TensorData};
pub use losses::{actor_loss, critic_loss, entropy, masked_policy, soft_value, target_entropy, td_target};

/// Logits pushed this far down stand for "invalid": exp underflows to exactly 0, and, unlike
/// -inf, a row with no valid action still gives a finite (uniform) softmax.
pub const INVALID_LOGIT: f32 = -1e9;

pub use crate::batch::Batch;

/// Observation tensors.
pub struct ObsTensors {
    pub lidar: Tensor<2>,
    pub target: Tensor<2>,
    pub mask: Tensor<2>,
}

pub fn tensor2(data: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(data.to_vec(), [rows, cols]), device)
}

impl ObsTensors {
    pub fn new(
        lidar: &[f32],
        target: &[f32],
        mask: &[f32],
        rows: usize,
        shape: &ObservationShape,
        device: &Device,
    ) -> Self {
        Self {
            lidar: tensor2(lidar, rows, shape.beams, device),
            target: tensor2(target, rows, shape.target, device),
            mask: tensor2(mask, rows, shape.actions, device),
        }
    }

    /// Which actions the mask allows.
    pub fn valid(&self) -> Tensor<2, Bool> {
        self.mask.clone().greater_elem(0.0)
    }
}

/// The learned temperature, log alpha.
#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

impl Temperature {
    fn new(alpha: f32, device: &Device) -> Self {
        Self { log_alpha: Param::from_tensor(Tensor::full([1], alpha.ln(), device)) }
    }

    pub fn alpha(&self) -> f32 {
        self.log_alpha.val().exp().into_scalar::<f32>()
    }
}

/// The twin critics, trained by one optimizer.
#[derive(Module, Debug)]
pub struct Critics {
    pub q1: PolicyNet,
    pub q2: PolicyNet,
}

/// What one update did, for logs: a collapse of the entropy or a runaway Q shows here.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub alpha: f32,
    pub entropy: f32,
    pub q_mean: f32,
}

/// Copies `online` into `target` as target <- tau online + (1 - tau) target.
struct Collect(Vec<Tensor<1>>);
impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().detach();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}
struct Polyak {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f32,
}
impl ModuleMapper for Polyak {
    #[expect(clippy::expect_used, reason = "the target network is a copy of the online one")]
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self.online.next().expect("target and online have the same parameters");
        let tau = self.tau;
        param.map(|t| {
            let dims = t.dims();
            (t.mul_scalar(1.0 - tau) + online.reshape(dims).mul_scalar(tau)).detach()
        })
    }
}

/// Counts the parameters of `m` that are not finite.
struct NonFinite(usize);
impl ModuleVisitor for NonFinite {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let data = param.val().into_data();
        self.0 += data.iter::<f32>().filter(|x| !x.is_finite()).count();
    }
}

/// How many of `m`'s parameters are NaN or infinite (0 for a usable network).
pub fn non_finite<M: Module>(m: &M) -> usize {
    let mut v = NonFinite(0);
    m.visit(&mut v);
    v.0
}

/// Frees what burn's autodiff keeps of parameters that are gone.
///
/// Every optimiser step makes new parameters that require a gradient, and burn registers
/// each as a graph of its own in a process-wide table; graphs whose tensors have been dropped
/// are swept only inside a `backward()` call. The autodiff update calls `backward()` every
/// time, the fused one ([`fused::update`]) never does: without this, each fused update left the
/// previous parameters' graphs behind (about 410 KB an update on the default network, a
/// straight line to out-of-memory; `policy/tests/endurance.rs`). A backward pass of one
/// fresh element runs that sweep and costs microseconds.
pub fn sweep_graphs(device: &Device) {
    if !device.is_autodiff() {
        return;
    }
    let leaf: Tensor<1> = Tensor::zeros([1], device).require_grad();
    let _ = leaf.sum().backward();
}

/// Moves `target` a step `tau` towards `online`.
pub fn polyak<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut c = Collect(Vec::new());
    online.visit(&mut c);
    target.map(&mut Polyak { online: c.0.into_iter(), tau }).no_grad()
}

/// The learner's whole state.
pub struct Sac {
    pub config: PolicyConfig,
    pub shape: ObservationShape,
    pub device: Device,
    pub actor: PolicyNet,
    pub critics: Critics,
    pub targets: Critics,
    pub temperature: Temperature,
    pub actor_opt: ModuleOptimizer,
    pub critic_opt: ModuleOptimizer,
    pub alpha_opt: ModuleOptimizer,
    /// Updates done.
    pub updates: u64,
    /// Whether [`Sac::update`] computes the gradients with [`fused::update`] (on the CPU,
    /// for the configs it covers; the default there) rather than burn's autodiff. Both give
    /// the same update to float rounding (`policy/tests/fused.rs`); the learner's config
    /// (`learner.fused = false`) turns it off.
    pub fused: bool,
    /// Updates that took the autodiff path although [`Sac::fused`] was on (the fused
    /// passes did not cover the batch or the networks: logged, and the learner's
    /// `fused_fallbacks` metric).
    pub fused_fallbacks: u64,
    pub(crate) scratch: fused::Scratch,
}

pub(crate) fn adam(config: &PolicyConfig) -> ModuleOptimizer {
    let mut a = AdamConfig::new();
    if config.grad_clip > 0.0 {
        a = a.with_grad_clipping(Some(GradientClippingConfig::Norm(config.grad_clip)));
    }
    a.init()
}

impl Sac {
    /// Fresh networks on the CPU (flex backend), with autodiff, initialised from seed 0.
    pub fn new(config: PolicyConfig, shape: ObservationShape) -> Self {
        Self::seeded(config, shape, 0)
    }

    /// Fresh networks initialised from `seed` (the same seed, the same initial weights);
    /// [`Sac::seeded_on`] (with the checkpoint format, in [`crate::weights`]) for another
    /// device.
    pub fn seeded(config: PolicyConfig, shape: ObservationShape, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        Self::on_device(config, shape, device)
    }

    pub fn on_device(config: PolicyConfig, shape: ObservationShape, device: Device) -> Self {
        let actor = PolicyNet::new(&config, &shape, &device);
        let critics = Critics {
            q1: PolicyNet::new(&config, &shape, &device),
            q2: PolicyNet::new(&config, &shape, &device),
        };
        // The targets start as a copy of the critics' values in parameters of their own: a
        // `clone().no_grad()` would share the critics' parameters and switch off their
        // gradients too (burn parameters are shared handles).
        let fresh = Critics {
            q1: PolicyNet::new(&config, &shape, &device),
            q2: PolicyNet::new(&config, &shape, &device),
        };
        let targets = polyak(fresh, &critics, 1.0);
        // burn draws a parameter's initial values when it is first read: read the actor's
        // now, so that they come from the seed in this order whichever update path reads
        // them first.
        let _ = non_finite(&actor);
        let temperature = Temperature::new(config.initial_alpha, &device);
        let fused = crate::fused::supports(&config) && crate::device::is_cpu(&device);
        Self {
            fused,
            fused_fallbacks: 0,
            scratch: Default::default(),
            actor_opt: adam(&config),
            critic_opt: adam(&config),
            alpha_opt: AdamConfig::new().init(),
            config,
            shape,
            device,
            actor,
            critics,
            targets,
            temperature,
            updates: 0,
        }
    }

    /// One SAC update on `batch`: with [`fused::update`] where [`Sac::fused`] is on
    /// and they cover the batch, else [`Sac::update_autodiff`] (counted in
    /// [`Sac::fused_fallbacks`] and logged: the first time, then at every power of two).
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        if self.fused {
            match fused::update(self, batch) {
                Ok(stats) => {
                    sweep_graphs(&self.device);
                    return stats;
                }
                Err(why) => {
                    self.fused_fallbacks += 1;
                    if self.fused_fallbacks.is_power_of_two() {
                        tracing::warn!(
                            "update {}: {why}; computed with burn's autodiff instead ({} such updates)",
                            self.updates + 1,
                            self.fused_fallbacks
                        );
                    }
                }
            }
        }
        self.update_autodiff(batch)
    }
}

/// Everything an update changes, kept to go back to (burn's modules and optimiser states are
/// shared handles: the copy costs references, and an update makes new tensors rather than
/// writing into these).
#[derive(Clone)]
pub struct SacState {
    actor: PolicyNet,
    critics: Critics,
    targets: Critics,
    temperature: Temperature,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    alpha_opt: ModuleOptimizer,
    updates: u64,
}

impl Sac {
    /// The learner's state now, to [`Sac::restore`] later.
    pub fn snapshot(&self) -> SacState {
        SacState {
            actor: self.actor.clone(),
            critics: self.critics.clone(),
            targets: self.targets.clone(),
            temperature: self.temperature.clone(),
            actor_opt: self.actor_opt.clone(),
            critic_opt: self.critic_opt.clone(),
            alpha_opt: self.alpha_opt.clone(),
            updates: self.updates,
        }
    }

    /// Goes back to `state` (from [`Sac::snapshot`]).
    pub fn restore(&mut self, state: SacState) {
        self.actor = state.actor;
        self.critics = state.critics;
        self.targets = state.targets;
        self.temperature = state.temperature;
        self.actor_opt = state.actor_opt;
        self.critic_opt = state.critic_opt;
        self.alpha_opt = state.alpha_opt;
        self.updates = state.updates;
    }

    /// Parameters of the actor and the critics that are NaN or infinite.
    pub fn non_finite_parameters(&self) -> usize {
        non_finite(&self.actor) + non_finite(&self.critics) + non_finite(&self.targets)
    }
}

impl std::fmt::Debug for Sac {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sac")
            .field("config", &self.config)
            .field("shape", &self.shape)
            .field("updates", &self.updates)
            .finish_non_exhaustive()
    }
}
