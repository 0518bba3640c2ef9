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

use crate::config::{ObservationShape, PolicyConfig};
use crate::network::PolicyNet;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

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

/// (pi, log pi) of `logits`, invalid actions (where `valid` is false) at probability 0.
pub fn masked_policy(logits: Tensor<2>, valid: Option<Tensor<2, Bool>>) -> (Tensor<2>, Tensor<2>) {
    let l = match valid {
        Some(v) => logits.mask_fill(v.bool_not(), INVALID_LOGIT),
        None => logits,
    };
    (softmax(l.clone(), 1), log_softmax(l, 1))
}

/// V(s) = sum_a pi (q - alpha log pi), per row: [B].
pub fn soft_value(probs: Tensor<2>, log_probs: Tensor<2>, q: Tensor<2>, alpha: f32) -> Tensor<1> {
    let b = probs.dims()[0];
    (probs * (q - log_probs.mul_scalar(alpha))).sum_dim(1).reshape([b])
}

/// y = r + gamma (1 - terminated) V(s').
pub fn td_target(reward: Tensor<1>, terminated: Tensor<1>, next_value: Tensor<1>, gamma: f32) -> Tensor<1> {
    reward + terminated.neg().add_scalar(1.0).mul(next_value).mul_scalar(gamma)
}

/// mean 0.5 (Q(s, a) - y)^2.
pub fn critic_loss(q: Tensor<2>, actions: Tensor<1, Int>, y: Tensor<1>) -> Tensor<1> {
    let b = q.dims()[0];
    let qa: Tensor<1> = q.gather(1, actions.reshape([b, 1])).reshape([b]);
    (qa - y).powi_scalar(2).mean().mul_scalar(0.5)
}

/// mean sum_a pi (alpha log pi - q).
pub fn actor_loss(probs: Tensor<2>, log_probs: Tensor<2>, q: Tensor<2>, alpha: f32) -> Tensor<1> {
    (probs * (log_probs.mul_scalar(alpha) - q)).sum_dim(1).mean()
}

/// H(pi) = -sum_a pi log pi, per row: [B].
pub fn entropy(probs: Tensor<2>, log_probs: Tensor<2>) -> Tensor<1> {
    let b = probs.dims()[0];
    (probs * log_probs).sum_dim(1).neg().reshape([b])
}

/// Per-row target entropy: ratio * ln(max(valid actions, 1)) (all actions without masking).
pub fn target_entropy(
    valid: Option<Tensor<2, Bool>>,
    rows: usize,
    actions: usize,
    ratio: f32,
    device: &Device,
) -> Tensor<1> {
    let counts: Tensor<1> = match valid {
        Some(v) => v.float().sum_dim(1).reshape([rows]),
        None => Tensor::full([rows], actions as f32, device),
    };
    counts.clamp_min(1.0).log().mul_scalar(ratio)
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
/// time, the fused one ([`crate::fused`]) never does: without this, each fused update left the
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
    /// Whether [`Sac::update`] computes the gradients with [`crate::fused`] (on the CPU,
    /// for the configs it covers; the default there) rather than burn's autodiff. Both give
    /// the same update to float rounding (`policy/tests/fused.rs`); `ESCAPE_FUSED=0` in the
    /// environment turns it off for a process.
    pub fused: bool,
    /// Updates that took the autodiff path although [`Sac::fused`] was on (the fused
    /// passes did not cover the batch or the networks: logged, and the learner's
    /// `fused_fallbacks` metric).
    pub fused_fallbacks: u64,
    pub(crate) scratch: crate::fused::Scratch,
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

    /// Fresh networks initialised from `seed` (the same seed, the same initial weights).
    pub fn seeded(config: PolicyConfig, shape: ObservationShape, seed: u64) -> Self {
        let device = Device::flex().autodiff();
        device.seed(seed);
        Self::on_device(config, shape, device)
    }

    /// Fresh networks from `seed` as [`Sac::seeded`] makes them on the CPU, then moved to
    /// `device` (an autodiff device from [`crate::device::open_autodiff`]): the same seed
    /// gives the same initial weights whatever the device.
    pub fn seeded_on(
        config: PolicyConfig,
        shape: ObservationShape,
        seed: u64,
        device: &Device,
    ) -> Result<Self, crate::weights::WeightsError> {
        let sac = Self::seeded(config, shape, seed);
        if *device == sac.device { Ok(sac) } else { sac.to_device(device) }
    }

    /// This learner's whole state (networks, optimisers, temperature, update count) on
    /// another device, through the checkpoint's bytes.
    pub fn to_device(&self, device: &Device) -> Result<Self, crate::weights::WeightsError> {
        let bytes = crate::weights::encode_checkpoint(self, &Default::default())?;
        let (sac, _) = crate::weights::decode_checkpoint(&bytes, &self.config, &self.shape, device)?;
        Ok(sac)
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
        let fused = crate::fused::supports(&config)
            && crate::device::is_cpu(&device)
            && std::env::var("ESCAPE_FUSED").map_or(true, |v| v != "0");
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

    /// One SAC update on `batch`: with [`crate::fused`]'s passes where [`Sac::fused`] is on
    /// and they cover the batch, else [`Sac::update_autodiff`] (counted in
    /// [`Sac::fused_fallbacks`] and logged: the first time, then at every power of two).
    pub fn update(&mut self, batch: &Batch) -> UpdateStats {
        if self.fused {
            match crate::fused::update(self, batch) {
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

    /// [`Sac::update`] through burn's autodiff, whatever [`Sac::fused`] says.
    ///
    /// The critics' side and the actor's side run on two threads: the actor is trained
    /// against the critics' values from before this update's critic step, and the TD target
    /// needs only the pre-update actor and the target critics, so the two halves meet only
    /// to swap two small tensors (min Q on the batch's states one way, the TD target the
    /// other). The numbers are the same as in the sequential order; on two cores an update
    /// takes 56% as long (BENCHMARKS.md).
    #[expect(clippy::expect_used, reason = "both sides are computed from one batch")]
    pub fn update_autodiff(&mut self, batch: &Batch) -> UpdateStats {
        let (b, shape, dev) = (batch.size, self.shape, self.device.clone());
        let cfg = self.config.clone();
        let alpha = self.temperature.alpha();
        // No-grad copies on the inner device for the passes that need no gradient.
        let actor_before = self.actor.valid();
        let targets = (self.targets.q1.valid(), self.targets.q2.valid());
        let inner = actor_before.devices().first().cloned().unwrap_or_else(Device::flex);
        let obs = ObsTensors::new(&batch.lidar, &batch.target, &batch.mask, b, &shape, &dev);
        let actions: Tensor<1, Int> = Tensor::from_data(TensorData::new(batch.action.clone(), [b]), &dev);
        let (q_tx, q_rx) = std::sync::mpsc::sync_channel::<TensorData>(1);
        let (y_tx, y_rx) = std::sync::mpsc::sync_channel::<TensorData>(1);
        let (critics, critic_opt) = (&mut self.critics, &mut self.critic_opt);
        let (actor, actor_opt) = (&mut self.actor, &mut self.actor_opt);
        let (temperature, alpha_opt) = (&mut self.temperature, &mut self.alpha_opt);
        let (obs, cfg, batch) = (&obs, &cfg, batch);
        let (dev_c, dev_a) = (dev.clone(), dev.clone());

        let (critic_side, actor_side) = std::thread::scope(|scope| {
            let critic_side = scope.spawn(move || {
                let dev = dev_c;
                let q1 = critics.q1.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let q2 = critics.q2.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let q_mean = q1.clone().mean().into_scalar::<f32>();
                // The other side waits for this; if it has gone (a panic there), the join
                // below reports it.
                let _ = q_tx.send(q1.clone().min_pair(q2.clone()).detach().into_data());
                let y = y_rx.recv().ok()?;
                let y: Tensor<1> = Tensor::from_data(y, &dev);
                let c_loss = critic_loss(q1, actions.clone(), y.clone()) + critic_loss(q2, actions, y);
                let c_value = c_loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(c_loss.backward(), &*critics);
                *critics = critic_opt.step(cfg.lr, critics.clone(), grads);
                Some((c_value, q_mean))
            });
            let actor_side = scope.spawn(move || {
                let dev = dev_a;
                // Target: y = r + gamma (1 - terminated) V(s'), no gradient.
                let next = ObsTensors::new(
                    &batch.next_lidar,
                    &batch.next_target,
                    &batch.next_mask,
                    b,
                    &shape,
                    &inner,
                );
                let reward: Tensor<1> = Tensor::from_data(TensorData::new(batch.reward.clone(), [b]), &inner);
                let terminated: Tensor<1> =
                    Tensor::from_data(TensorData::new(batch.terminated.clone(), [b]), &inner);
                let logits_next =
                    actor_before.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let (np, nlp) = masked_policy(logits_next, cfg.masking.then(|| next.valid()));
                let tq1 = targets.0.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let tq2 = targets.1.forward(next.lidar.clone(), next.target.clone(), next.mask.clone());
                let v_next = soft_value(np, nlp, tq1.min_pair(tq2), alpha);
                let _ = y_tx.send(td_target(reward, terminated, v_next, cfg.gamma).into_data());

                // Actor, against the critics' values before their step.
                let valid = cfg.masking.then(|| obs.valid());
                let logits_now = actor.forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone());
                let (p, lp) = masked_policy(logits_now, valid.clone());
                let q_min: Tensor<2> = Tensor::from_data(q_rx.recv().ok()?, &dev);
                let a_loss = actor_loss(p.clone(), lp.clone(), q_min, alpha);
                let a_value = a_loss.clone().into_scalar::<f32>();
                let grads = GradientsParams::from_grads(a_loss.backward(), &*actor);
                *actor = actor_opt.step(cfg.lr, actor.clone(), grads);

                // The temperature's loss, on the policy's entropy at these states.
                let h = entropy(p.detach(), lp.detach());
                let h_mean = h.clone().mean().into_scalar::<f32>();
                let h_target = target_entropy(valid, b, shape.actions, cfg.target_entropy_ratio, &dev);
                let t_loss = (temperature.log_alpha.val() * (h - h_target).mean()).sum();
                let grads = GradientsParams::from_grads(t_loss.backward(), &*temperature);
                *temperature = alpha_opt.step(cfg.lr, temperature.clone(), grads);
                Some((a_value, h_mean))
            });
            (critic_side.join(), actor_side.join())
        });
        let critic_side = critic_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
        let actor_side = actor_side.unwrap_or_else(|e| std::panic::resume_unwind(e));
        let ((c_value, q_mean), (a_value, h_mean)) = critic_side.zip(actor_side).expect(
            "one side of the SAC update stopped without a panic, which only a panic on the other side causes",
        );
        self.targets = polyak(self.targets.clone(), &self.critics, cfg.tau);
        self.updates += 1;
        UpdateStats { critic_loss: c_value, actor_loss: a_value, alpha, entropy: h_mean, q_mean }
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
