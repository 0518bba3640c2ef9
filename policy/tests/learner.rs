//! Weights, checkpoints and a learning sanity check of the SAC learner.

use burn::tensor::Device;
use escape_policy::inference::Policy;
use escape_policy::weights::{
    Counters, WeightsError, decode_actor, encode_actor, encode_checkpoint, load_checkpoint,
};
use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// burn's device RNG is global: the tests that build seeded networks take turns.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn turn() -> std::sync::MutexGuard<'static, ()> {
    BURN_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

const SHAPE: ObservationShape = ObservationShape { beams: 16, target: 5, actions: 6 };

fn small() -> PolicyConfig {
    PolicyConfig {
        d_model: 16,
        layers: 1,
        heads: 2,
        d_ff: 32,
        hidden: 16,
        batch: 32,
        lr: 3e-3,
        ..PolicyConfig::default()
    }
}

/// A batch where action 3 pays 1 and ends the episode, every other action pays 0 and ends it;
/// in half the states action 3 is masked out, and there action 1 pays 1.
fn bandit_batch(rng: &mut ChaCha8Rng, n: usize, policy: Option<&Policy>) -> Batch {
    let mut b = Batch { size: n, ..Batch::default() };
    for _ in 0..n {
        let lidar: Vec<f32> = (0..SHAPE.beams).map(|_| rng.random::<f32>()).collect();
        let target: Vec<f32> = (0..5).map(|_| rng.random::<f32>()).collect();
        let blocked = rng.random::<bool>();
        let mask: Vec<f32> = (0..SHAPE.actions).map(|a| if blocked && a == 3 { 0.0 } else { 1.0 }).collect();
        let action = match policy {
            Some(p) if rng.random::<f32>() < 0.5 => p.act(&lidar, &target, &mask, Some(rng)).unwrap().action,
            _ => loop {
                let a = rng.random_range(0..SHAPE.actions);
                if mask[a] > 0.0 {
                    break a;
                }
            },
        };
        let good = if blocked { 1 } else { 3 };
        b.reward.push(if action == good { 1.0 } else { 0.0 });
        b.terminated.push(1.0);
        b.action.push(action as i64);
        b.next_lidar.extend(&lidar);
        b.next_target.extend(&target);
        b.next_mask.extend(&mask);
        b.lidar.extend(lidar);
        b.target.extend(target);
        b.mask.extend(mask);
    }
    b
}

#[test]
fn sac_learns_a_masked_bandit() {
    let _turn = turn();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut sac = Sac::new(small(), SHAPE);
    let mut stats = None;
    for _ in 0..300 {
        let policy = Policy::from_actor(&sac.actor, sac.config.clone(), SHAPE);
        let batch = bandit_batch(&mut rng, 32, Some(&policy));
        stats = Some(sac.update(&batch));
    }
    let s = stats.unwrap();
    assert!(s.critic_loss.is_finite() && s.alpha > 0.0, "{s:?}");
    let policy = Policy::from_actor(&sac.actor, sac.config.clone(), SHAPE);
    let test = bandit_batch(&mut rng, 200, None);
    let (mut right, mut masked_chosen) = (0, 0);
    for i in 0..200 {
        let m = &test.mask[i * 6..(i + 1) * 6];
        let d = policy
            .act::<ChaCha8Rng>(&test.lidar[i * 16..(i + 1) * 16], &test.target[i * 5..(i + 1) * 5], m, None)
            .unwrap();
        let good = if m[3] == 0.0 { 1 } else { 3 };
        right += (d.action == good) as usize;
        masked_chosen += (m[d.action] == 0.0) as usize;
        assert_eq!(d.probs.iter().zip(m).filter(|(_, m)| **m == 0.0).map(|(p, _)| *p).sum::<f32>(), 0.0);
    }
    println!("bandit: {right}/200 greedy actions right after 300 updates; last update {s:?}");
    assert_eq!(masked_chosen, 0, "a masked action was chosen");
    assert!(right >= 180, "only {right}/200 right");
}

#[test]
fn weights_round_trip_and_refuse_another_config() {
    let _turn = turn();
    let sac = Sac::new(small(), SHAPE);
    let bytes = encode_actor(&sac.actor, &sac.config, &SHAPE, 42).unwrap();
    let dev = Device::flex();
    let (actor, version) = decode_actor(&bytes, &small(), &SHAPE, &dev).unwrap();
    assert_eq!(version, 42);
    let a = Policy::from_actor(&sac.actor, small(), SHAPE);
    let b = Policy::from_actor(&actor, small(), SHAPE);
    let (l, t, m) = (vec![0.3f32; 16], vec![0.1f32; 5], vec![1.0f32; 6]);
    assert_eq!(
        a.act::<ChaCha8Rng>(&l, &t, &m, None).unwrap(),
        b.act::<ChaCha8Rng>(&l, &t, &m, None).unwrap()
    );

    let other = PolicyConfig { d_model: 32, ..small() };
    let e = decode_actor(&bytes, &other, &SHAPE, &dev).unwrap_err();
    assert!(matches!(e, WeightsError::ConfigMismatch { .. }), "{e}");
    assert!(e.to_string().contains("different network config"));
    let e = decode_actor(&bytes, &small(), &ObservationShape { beams: 500, ..SHAPE }, &dev).unwrap_err();
    assert!(matches!(e, WeightsError::ConfigMismatch { .. }));
    assert!(matches!(decode_actor(&bytes[..10], &small(), &SHAPE, &dev), Err(WeightsError::Truncated(_))));
    let mut bad = bytes.clone();
    bad[0] = b'X';
    assert!(matches!(decode_actor(&bad, &small(), &SHAPE, &dev), Err(WeightsError::BadMagic { .. })));
    let mut v2 = bytes.clone();
    v2[4] = 9;
    assert!(matches!(decode_actor(&v2, &small(), &SHAPE, &dev), Err(WeightsError::Version(9))));
    // Cut short or changed anywhere: the checksum refuses it before anything is loaded.
    let e = decode_actor(&bytes[..bytes.len() - 100], &small(), &SHAPE, &dev).unwrap_err();
    assert!(matches!(e, WeightsError::Corrupt { .. }), "{e}");
    // A wrong-sized observation is an error, not a panic.
    let e = a.act::<ChaCha8Rng>(&l[..3], &t, &m, None).unwrap_err();
    assert_eq!((e.field, e.got, e.expected), ("lidar", 3, 16));
}

#[test]
fn a_checkpoint_resumes_exactly() {
    let _turn = turn();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut a = Sac::new(small(), SHAPE);
    for _ in 0..3 {
        a.update(&bandit_batch(&mut rng, 32, None));
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("learner.ckpt");
    let mut counters = Counters::new();
    counters.insert("env_steps".into(), 1234);
    std::fs::write(&path, encode_checkpoint(&a, &counters).unwrap()).unwrap();
    let (mut b, back) = load_checkpoint(&path, &small(), &SHAPE, &a.device).unwrap();
    assert_eq!(b.updates, 3);
    assert_eq!(back.get("env_steps"), Some(&1234));
    // The same next update on both: the same weights (optimiser moments included).
    let batch = bandit_batch(&mut rng, 32, None);
    let sa = a.update(&batch);
    let sb = b.update(&batch);
    assert!((sa.critic_loss - sb.critic_loss).abs() < 1e-5, "{sa:?} vs {sb:?}");
    let pa = Policy::from_actor(&a.actor, small(), SHAPE);
    let pb = Policy::from_actor(&b.actor, small(), SHAPE);
    let (l, t, m) = (vec![0.7f32; 16], vec![0.2f32; 5], vec![1.0f32; 6]);
    let (da, db) =
        (pa.act::<ChaCha8Rng>(&l, &t, &m, None).unwrap(), pb.act::<ChaCha8Rng>(&l, &t, &m, None).unwrap());
    for (x, y) in da.probs.iter().zip(&db.probs) {
        assert!((x - y).abs() < 1e-6, "{:?} vs {:?}", da.probs, db.probs);
    }
    // Another config refuses the checkpoint.
    let e = load_checkpoint(&path, &PolicyConfig { heads: 4, ..small() }, &SHAPE, &a.device).unwrap_err();
    assert!(
        matches!(&e, WeightsError::InFile { source, .. } if matches!(**source, WeightsError::ConfigMismatch { .. })),
        "{e}"
    );
    assert!(e.to_string().contains("learner.ckpt"), "the error names the file: {e}");
    // A flipped byte: refused, naming the file, never loaded.
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x40;
    std::fs::write(&path, &bytes).unwrap();
    let e = load_checkpoint(&path, &small(), &SHAPE, &a.device).unwrap_err();
    assert!(e.to_string().contains("learner.ckpt") && e.to_string().contains("corrupt checkpoint"), "{e}");
    let e = load_checkpoint(&dir.path().join("none.ckpt"), &small(), &SHAPE, &a.device).unwrap_err();
    assert!(e.to_string().contains("none.ckpt"));
}

#[test]
fn targets_follow_the_critics_by_tau() {
    let _turn = turn();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut sac = Sac::new(PolicyConfig { tau: 1.0, ..small() }, SHAPE);
    sac.update(&bandit_batch(&mut rng, 32, None));
    // With tau = 1 the targets equal the critics after an update.
    let (l, t, m) = (vec![0.5f32; 16], vec![0.5f32; 5], vec![1.0f32; 6]);
    let dev = sac.device.clone();
    let obs = escape_policy::sac::ObsTensors::new(&l, &t, &m, 1, &SHAPE, &dev);
    let q = sac
        .critics
        .q1
        .forward(obs.lidar.clone(), obs.target.clone(), obs.mask.clone())
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let tq = sac.targets.q1.forward(obs.lidar, obs.target, obs.mask).into_data().try_to_vec::<f32>().unwrap();
    for (a, b) in q.iter().zip(&tq) {
        assert!((a - b).abs() < 1e-5, "{q:?} vs {tq:?}");
    }
}

/// The update runs its two halves on two threads: the same seed and batches give the same
/// losses and the same weights, bit for bit, whatever the threads' timing.
#[test]
fn the_two_threaded_update_is_deterministic() {
    let run = || {
        let _t = turn();
        let mut sac = Sac::seeded(small(), SHAPE, 11);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut stats = Vec::new();
        for _ in 0..20 {
            let mut b = bandit_batch(&mut rng, 32, None);
            // Bootstrapped targets too: half the transitions do not end the episode.
            for (i, t) in b.terminated.iter_mut().enumerate() {
                *t = (i % 2) as f32;
            }
            stats.push(sac.update(&b));
        }
        // The actor's outputs on fresh observations (its weights' bytes carry random
        // parameter ids, so compare what the weights compute).
        let probe = bandit_batch(&mut rng, 16, None);
        let policy = Policy::from_actor(&sac.actor, sac.config.clone(), SHAPE);
        let probs: Vec<Vec<f32>> = policy
            .act_batch::<ChaCha8Rng>(&probe.lidar, &probe.target, &probe.mask, 16, None)
            .unwrap()
            .into_iter()
            .map(|d| d.probs)
            .collect();
        (stats, probs)
    };
    let (a, wa) = run();
    let (b, wb) = run();
    assert_eq!(a, b);
    assert_eq!(wa, wb, "the actor computes differently after two identical runs");
    assert!(a.iter().all(|s| s.critic_loss.is_finite() && s.actor_loss.is_finite()));
    assert_ne!(a.first(), a.last(), "the updates changed nothing");
}
