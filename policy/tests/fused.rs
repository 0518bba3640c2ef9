//! The fused CPU update (`escape_policy::sac::fused`, on the passes of
//! `escape_policy::fused`) against burn's autodiff: the same gradients, parameter by
//! parameter, the temperature's by value, the same figures, and the same parameters after a
//! run of updates; with the action mask on and off (the `ours` and the `sac` methods), at a
//! test's size and at the default network on the default observation. Each pass's own
//! operations are checked against finite differences in the crate (`fused::kernels`,
//! `fused::ops`).
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Int, Tensor, TensorData};
use escape_policy::sac::fused::{self, Fallback};
use escape_policy::sac::{
    ObsTensors, actor_loss, critic_loss, entropy, masked_policy, soft_value, target_entropy, td_target,
};
use escape_policy::{Activation, Batch, ObservationShape, PolicyConfig, Sac};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// burn's device RNG is global: the tests that build seeded networks take turns.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn turn() -> std::sync::MutexGuard<'static, ()> {
    BURN_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

const SHAPE: ObservationShape = ObservationShape { beams: 40, target: 5, actions: 12 };

/// Two layers and four heads, as the paper-sized network, at a test's size.
fn config(mask_input: bool) -> PolicyConfig {
    PolicyConfig {
        d_model: 32,
        layers: 2,
        heads: 4,
        d_ff: 48,
        hidden: 24,
        batch: 64,
        mask_input,
        ..PolicyConfig::default()
    }
}

/// The observation of the default config (500 beams, the 5-value target, 42 actions).
const DEFAULT_SHAPE: ObservationShape = ObservationShape { beams: 500, target: 5, actions: 42 };

/// Random observations, a third of the actions masked out, one row with every action
/// masked out, some terminal rows.
fn batch(b: usize, rng: &mut ChaCha8Rng) -> Batch {
    batch_of(&SHAPE, b, rng)
}

fn batch_of(shape: &ObservationShape, b: usize, rng: &mut ChaCha8Rng) -> Batch {
    let fill =
        |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    let mask = |rng: &mut ChaCha8Rng| {
        let mut m: Vec<f32> =
            (0..b * shape.actions).map(|_| if rng.random::<f32>() < 0.67 { 1.0 } else { 0.0 }).collect();
        m[..shape.actions].fill(0.0);
        m
    };
    Batch {
        size: b,
        lidar: fill(b * shape.beams, rng),
        target: fill(b * shape.target, rng),
        mask: mask(rng),
        action: (0..b).map(|_| rng.random_range(0..shape.actions) as i64).collect(),
        reward: fill(b, rng),
        terminated: (0..b).map(|i| (i % 7 == 0) as u8 as f32).collect(),
        next_lidar: fill(b * shape.beams, rng),
        next_target: fill(b * shape.target, rng),
        next_mask: mask(rng),
    }
}

/// burn's gradients of the update's three losses, written as `Sac::update_autodiff` writes
/// them, in one thread.
struct Reference {
    critics: GradientsParams,
    actor: GradientsParams,
    actor_loss: f32,
    /// d/d log_alpha of the temperature's loss.
    log_alpha: f32,
}

fn autodiff_gradients(sac: &Sac, batch: &Batch) -> Reference {
    let (b, dev, cfg, shape) = (batch.size, sac.device.clone(), &sac.config, sac.shape);
    let alpha = sac.temperature.alpha();
    let obs = ObsTensors::new(&batch.lidar, &batch.target, &batch.mask, b, &shape, &dev);
    let next = ObsTensors::new(&batch.next_lidar, &batch.next_target, &batch.next_mask, b, &shape, &dev);
    let actions: Tensor<1, Int> = Tensor::from_data(TensorData::new(batch.action.clone(), [b]), &dev);
    let reward: Tensor<1> = Tensor::from_data(TensorData::new(batch.reward.clone(), [b]), &dev);
    let terminated: Tensor<1> = Tensor::from_data(TensorData::new(batch.terminated.clone(), [b]), &dev);
    let forward = |net: &escape_policy::network::PolicyNet, o: &ObsTensors| {
        net.forward(o.lidar.clone(), o.target.clone(), o.mask.clone())
    };
    let (np, nlp) = masked_policy(forward(&sac.actor, &next).detach(), cfg.masking.then(|| next.valid()));
    let tq = forward(&sac.targets.q1, &next).min_pair(forward(&sac.targets.q2, &next)).detach();
    let y = td_target(reward, terminated, soft_value(np, nlp, tq, alpha), cfg.gamma).detach();
    let q1 = forward(&sac.critics.q1, &obs);
    let q2 = forward(&sac.critics.q2, &obs);
    let q_min = q1.clone().min_pair(q2.clone()).detach();
    let c_loss = critic_loss(q1, actions.clone(), y.clone()) + critic_loss(q2, actions, y);
    let critics = GradientsParams::from_grads(c_loss.backward(), &sac.critics);
    let valid = cfg.masking.then(|| obs.valid());
    let (p, lp) = masked_policy(forward(&sac.actor, &obs), valid.clone());
    let a_loss = actor_loss(p.clone(), lp.clone(), q_min, alpha);
    let actor_loss = a_loss.clone().into_scalar::<f32>();
    let actor = GradientsParams::from_grads(a_loss.backward(), &sac.actor);
    let h = entropy(p.detach(), lp.detach());
    let h_target = target_entropy(valid, b, shape.actions, cfg.target_entropy_ratio, &dev);
    let t_loss = (sac.temperature.log_alpha.val() * (h - h_target).mean()).sum();
    let t_grads = GradientsParams::from_grads(t_loss.backward(), &sac.temperature);
    let log_alpha = t_grads.get::<1>(sac.temperature.log_alpha.id).expect("log alpha has a gradient");
    let log_alpha = log_alpha.into_data().try_to_vec::<f32>().unwrap()[0];
    Reference { critics, actor, actor_loss, log_alpha }
}

/// Compares two gradients of every parameter of the module visited.
struct Compare<'a> {
    expected: &'a GradientsParams,
    got: &'a GradientsParams,
    /// (worst relative error, parameters compared).
    worst: f32,
    compared: usize,
    missing: usize,
}

impl ModuleVisitor for Compare<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let (Some(e), Some(g)) = (self.expected.get::<D>(param.id), self.got.get::<D>(param.id)) else {
            self.missing += 1;
            return;
        };
        assert_eq!(e.dims(), g.dims(), "a gradient of another shape");
        let e = e.into_data().try_to_vec::<f32>().unwrap();
        let g = g.into_data().try_to_vec::<f32>().unwrap();
        let diff = e.iter().zip(&g).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
        let norm = e.iter().map(|a| a * a).sum::<f32>().sqrt();
        self.worst = self.worst.max(diff / (norm + 1e-6));
        self.compared += 1;
    }
}

fn compare<M: Module>(m: &M, expected: &GradientsParams, got: &GradientsParams) -> (f32, usize, usize) {
    let mut c = Compare { expected, got, worst: 0.0, compared: 0, missing: 0 };
    m.visit(&mut c);
    (c.worst, c.compared, c.missing)
}

/// The fused gradients of one update against burn's, on `config` and `shape`, after a few
/// updates so that the critics, the actor and the targets differ.
fn check_gradients(config: PolicyConfig, shape: ObservationShape, b: usize) {
    let _turn = turn();
    let mut sac = Sac::seeded(config, shape, 11);
    assert!(sac.fused, "the fused update is the CPU's default for this config");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..3 {
        sac.update(&batch_of(&shape, b, &mut rng));
    }
    assert_eq!(sac.fused_fallbacks, 0, "every update took the fused path");
    let batch = batch_of(&shape, b, &mut rng);
    let (stats, fused) = fused::gradients(&mut sac, &batch).expect("the fused path covers this config");
    let reference = autodiff_gradients(&sac, &batch);
    let (worst, compared, missing) = compare(&sac.critics, &reference.critics, &fused.critics);
    let params = sac.critics.num_params();
    eprintln!("critics: {compared} tensors ({params} parameters), worst relative error {worst:.2e}");
    assert_eq!(missing, 0, "every critic parameter has a gradient on both paths");
    assert!(compared >= 2 * 20, "both critics' parameters compared ({compared})");
    assert!(worst < 2e-3, "critic gradients differ: relative error {worst}");
    let (worst, compared, missing) = compare(&sac.actor, &reference.actor, &fused.actor);
    eprintln!("actor: {compared} tensors, worst relative error {worst:.2e}");
    assert_eq!(missing, 0);
    assert!(worst < 2e-3, "actor gradients differ: relative error {worst}");
    let a_value = reference.actor_loss;
    assert!(
        (stats.actor_loss - a_value).abs() <= 1e-4 * (1.0 + a_value.abs()),
        "{} vs {a_value}",
        stats.actor_loss
    );
    // The temperature's gradient, mean(H - H_target), by value: a sign error or a wrong
    // target entropy (the mask's valid count) shows here.
    let g = fused
        .temperature
        .get::<1>(sac.temperature.log_alpha.id)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert_eq!(g.len(), 1);
    let want = reference.log_alpha;
    eprintln!("log alpha's gradient: fused {} autodiff {want}", g[0]);
    assert!(want.abs() > 1e-3, "a temperature gradient of about 0 checks nothing ({want})");
    assert!((g[0] - want).abs() <= 1e-4 * (1.0 + want.abs()), "log alpha's gradient: {} vs {want}", g[0]);
}

#[test]
fn fused_gradients_match_autodiff_with_the_mask_token() {
    check_gradients(config(true), SHAPE, 64);
}

#[test]
fn fused_gradients_match_autodiff_without_the_mask_token() {
    check_gradients(config(false), SHAPE, 64);
}

/// The `sac` and `sac-hy` methods: no mask token and no masking (every action has
/// probability, the target entropy counts every action).
#[test]
fn fused_gradients_match_autodiff_without_masking() {
    check_gradients(PolicyConfig { masking: false, ..config(false) }, SHAPE, 64);
}

/// The default network on the default observation (500 beams, 42 actions).
#[test]
fn fused_gradients_match_autodiff_at_the_default_shape() {
    check_gradients(PolicyConfig::default(), DEFAULT_SHAPE, 32);
}

/// The same updates from the same start on both paths: the same figures, and parameters that
/// moved the same way.
#[test]
fn a_run_of_fused_updates_follows_the_autodiff_run() {
    let _turn = turn();
    let mut fused = Sac::seeded(config(true), SHAPE, 21);
    let mut reference = Sac::seeded(config(true), SHAPE, 21);
    reference.fused = false;
    let start = flat(&reference.actor);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for i in 0..8 {
        let b = batch(64, &mut rng);
        let (s, r) = (fused.update(&b), reference.update(&b));
        for (name, x, y) in [
            ("critic loss", s.critic_loss, r.critic_loss),
            ("actor loss", s.actor_loss, r.actor_loss),
            ("entropy", s.entropy, r.entropy),
            ("alpha", s.alpha, r.alpha),
            ("mean Q", s.q_mean, r.q_mean),
        ] {
            assert!(
                (x - y).abs() <= 2e-3 * (1.0 + y.abs()),
                "update {i}: {name} {x} (fused) vs {y} (autodiff)"
            );
        }
    }
    assert_eq!(fused.updates, 8);
    let (a, b) = (flat(&fused.actor), flat(&reference.actor));
    let moved: f32 = b.iter().zip(&start).map(|(x, s)| (x - s).abs()).sum::<f32>() / b.len() as f32;
    let apart: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f32>() / b.len() as f32;
    eprintln!("actor parameters moved {moved:.2e} on average; the two runs are {apart:.2e} apart");
    assert!(moved > 1e-4, "the updates moved the actor");
    assert!(apart < 0.05 * moved, "the fused run left the autodiff run: {apart} apart after moving {moved}");
    for (x, y) in [(&fused.critics, &reference.critics), (&fused.targets, &reference.targets)] {
        let (a, b) = (flat(x), flat(y));
        let apart: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f32>() / b.len() as f32;
        assert!(apart < 0.05 * moved, "critics or targets apart by {apart}");
    }
}

#[test]
fn what_the_fused_update_does_not_cover_takes_the_autodiff_path() {
    let _turn = turn();
    let gelu = PolicyConfig { activation: Activation::Gelu, ..config(true) };
    let mut sac = Sac::seeded(gelu, SHAPE, 1);
    assert!(!sac.fused, "GELU is not fused");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let b = batch(16, &mut rng);
    assert!(fused::gradients(&mut sac, &b).is_err());
    let stats = sac.update(&b);
    assert!(stats.critic_loss.is_finite());
    assert_eq!(sac.updates, 1);
    assert_eq!(sac.fused_fallbacks, 0, "a config that is not fused is not a fallback");
    // Forced on, the fused path says why it cannot and Sac::update counts the fallback.
    sac.fused = true;
    let e = fused::update(&mut sac, &b).err();
    assert!(matches!(e, Some(Fallback::Networks(_))), "{e:?}");
    assert_eq!(sac.updates, 1, "a refused fused update changes nothing");
    let stats = sac.update(&b);
    assert!(stats.critic_loss.is_finite());
    assert_eq!((sac.updates, sac.fused_fallbacks), (2, 1));
    // A batch whose action is out of range is not the fused path's to judge either.
    let mut sac = Sac::seeded(config(true), SHAPE, 1);
    let mut bad = b.clone();
    bad.action[0] = SHAPE.actions as i64;
    assert!(fused::gradients(&mut sac, &bad).is_err());
    assert_eq!(fused::update(&mut sac, &bad).err(), Some(Fallback::Batch));
    let mut short = b.clone();
    short.next_mask.pop();
    assert_eq!(fused::update(&mut sac, &short).err(), Some(Fallback::Batch));
    assert_eq!(sac.updates, 0, "a refused fused update changes nothing");
    assert_eq!(sac.fused_fallbacks, 0, "fused::update itself counts nothing");
}

fn flat<M: Module>(m: &M) -> Vec<f32> {
    struct Flat(Vec<f32>);
    impl ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.extend(param.val().into_data().try_to_vec::<f32>().unwrap());
        }
    }
    let mut f = Flat(Vec::new());
    m.visit(&mut f);
    f.0
}
