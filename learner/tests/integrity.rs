//! What the learner does with batches that would poison it: a NaN in the batch, or finite
//! numbers so absurd (rewards of 3e38) that the update is not finite. Neither is applied:
//! the parameters stay the last good ones, nothing non-finite is published or written,
//! versions keep rising, and a long run of them stops the learner with a clear error.
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

use escape_learner::{Learner, SacLearner, VersionMark};
use escape_policy::weights::decode_actor;
use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

fn batch(rng: &mut ChaCha8Rng, reward: f32) -> Batch {
    let n = 32;
    let f = |k: usize, rng: &mut ChaCha8Rng| (0..k).map(|_| rng.random::<f32>()).collect::<Vec<_>>();
    Batch {
        size: n,
        lidar: f(n * SHAPE.beams, rng),
        next_lidar: f(n * SHAPE.beams, rng),
        target: f(n * 5, rng),
        next_target: f(n * 5, rng),
        mask: vec![1.0; n * SHAPE.actions],
        next_mask: vec![1.0; n * SHAPE.actions],
        action: (0..n).map(|_| rng.random_range(0..SHAPE.actions) as i64).collect(),
        reward: (0..n).map(|i| if i % 2 == 0 { reward } else { 0.5 }).collect(),
        terminated: vec![0.0; n],
    }
}

fn actor_bytes(l: &SacLearner) -> Vec<u8> {
    // The record bytes without the version stamp (which moves on by design) and the checksum.
    let w = l.weights().unwrap().expect("finite weights");
    w.data[24..w.data.len() - 4].to_vec()
}

#[test]
fn poisoned_updates_are_not_applied_and_versions_never_repeat() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut l = SacLearner::new(Sac::seeded(small(), SHAPE, 1));
    l.max_skipped_in_a_row = 5;
    for _ in 0..2 {
        assert!(l.update(&batch(&mut rng, 1.0)).unwrap().is_some());
    }
    let before_last_good = actor_bytes(&l);
    assert!(l.update(&batch(&mut rng, 1.0)).unwrap().is_some());
    let good = actor_bytes(&l);
    assert_ne!(good, before_last_good);
    let mut versions = vec![l.version()];

    // A NaN in the batch: refused before the update.
    let mut nan = batch(&mut rng, 1.0);
    nan.target[7] = f32::NAN;
    assert!(l.update(&nan).unwrap().is_none());
    assert_eq!(actor_bytes(&l), good);
    versions.push(l.version());

    // Finite but absurd rewards: the update's numbers are not finite; not applied.
    for _ in 0..2 {
        assert!(l.update(&batch(&mut rng, 3e38)).unwrap().is_none());
        assert_eq!(l.sac.non_finite_parameters(), 0, "the parameters stay finite");
        // Back to the state before the last update that gave finite numbers (the one after
        // it is suspect: its parameters gave the non-finite numbers).
        assert_eq!(actor_bytes(&l), before_last_good);
        versions.push(l.version());
    }
    assert_eq!(l.skipped, 3);
    // What is published and written is the last good network (or the one before it: the
    // update before a bad one is taken back too, its parameters being suspect).
    let w = l.weights().unwrap().unwrap();
    let (_, v) = decode_actor(&w.data, &small(), &SHAPE, &burn::tensor::Device::flex()).unwrap();
    assert_eq!(v, l.version());
    let dir = tempfile::tempdir().unwrap();
    l.save(&dir.path().join("learner.ckpt"), &dir.path().join("actor.weights"), &Default::default(), &w)
        .unwrap();

    // Training goes on from there, and versions only ever rise, even over the updates taken back.
    assert!(l.update(&batch(&mut rng, 1.0)).unwrap().is_some());
    versions.push(l.version());
    for pair in versions.windows(2) {
        assert!(pair[1] >= pair[0], "{versions:?}");
    }
    assert!(l.version() > versions[0]);

    // A run of bad updates stops the learner with a clear error.
    let mut last = None;
    for _ in 0..5 {
        last = Some(l.update(&batch(&mut rng, 3e38)));
    }
    let e = last.unwrap().unwrap_err();
    assert!(e.to_string().contains("5 updates in a row were not finite"), "{e}");
    assert!(e.to_string().contains("max_skipped_updates"), "{e}");
    assert_eq!(l.sac.non_finite_parameters(), 0);
}

#[test]
fn the_version_mark_is_durable_and_covers_what_is_published() {
    let dir = tempfile::tempdir().unwrap();
    let (mut m, found) = VersionMark::open(dir.path()).unwrap();
    assert_eq!(found, None);
    m.cover(7).unwrap();
    let (_, found) = VersionMark::open(dir.path()).unwrap();
    assert_eq!(found, Some(7 + VersionMark::STEP), "reserved ahead of what is published");
    m.cover(7 + VersionMark::STEP + 1).unwrap();
    let (_, found) = VersionMark::open(dir.path()).unwrap();
    assert!(found.unwrap() > 7 + VersionMark::STEP + 1);
    m.close(1500).unwrap();
    assert_eq!(VersionMark::open(dir.path()).unwrap().1, Some(1500));
    std::fs::write(dir.path().join("versions"), "garbage").unwrap();
    let e = VersionMark::open(dir.path()).err().unwrap();
    assert!(e.to_string().contains("not a version mark"), "{e}");
}
