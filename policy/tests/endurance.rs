//! A learner must run for hours: thousands of SAC updates leave its memory where it was.
//!
//! The fused CPU update once grew by about 410 KB an update on the default network (burn's
//! autodiff kept a graph for every parameter each optimiser step made, swept only by a
//! `backward()` the fused path never called: `escape_policy::sac::sweep_graphs`). The leak
//! grows with the number of parameter tensors, not their size, so a test-sized network shows
//! it as clearly as the default one: here about 0.2 MB an update, 600 MB over this test.
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SHAPE: ObservationShape = ObservationShape { beams: 24, target: 5, actions: 12 };

/// Resident memory of this process in bytes (Linux: the second field of /proc/self/statm,
/// in pages).
fn rss_bytes() -> u64 {
    let statm = std::fs::read_to_string("/proc/self/statm").expect("/proc/self/statm (Linux)");
    let pages: u64 =
        statm.split_whitespace().nth(1).and_then(|p| p.parse().ok()).expect("statm's resident field");
    pages * 4096
}

fn batch(b: usize, rng: &mut ChaCha8Rng) -> Batch {
    let fill =
        |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random_range(0.0f32..1.0)).collect::<Vec<_>>();
    let mask = |rng: &mut ChaCha8Rng| {
        (0..b * SHAPE.actions).map(|_| if rng.random::<f32>() < 0.7 { 1.0 } else { 0.0 }).collect::<Vec<_>>()
    };
    Batch {
        size: b,
        lidar: fill(b * SHAPE.beams, rng),
        target: fill(b * SHAPE.target, rng),
        mask: mask(rng),
        action: (0..b).map(|_| rng.random_range(0..SHAPE.actions) as i64).collect(),
        reward: fill(b, rng),
        terminated: (0..b).map(|i| (i % 9 == 0) as u8 as f32).collect(),
        next_lidar: fill(b * SHAPE.beams, rng),
        next_target: fill(b * SHAPE.target, rng),
        next_mask: mask(rng),
    }
}

#[test]
fn thousands_of_fused_updates_leave_the_resident_memory_flat() {
    // The default network's layout (one pre-norm layer, the token MLPs, the head) at a
    // test's width: the same number of parameter tensors, so the same per-update growth.
    let config =
        PolicyConfig { d_model: 16, heads: 2, d_ff: 16, hidden: 16, batch: 16, ..PolicyConfig::default() };
    let mut sac = Sac::seeded(config, SHAPE, 3);
    assert!(sac.fused, "the fused CPU update is the default on the CPU");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let batches: Vec<Batch> = (0..8).map(|_| batch(16, &mut rng)).collect();
    // Warm up: buffers, the allocator's arenas and the optimisers' states reach their size.
    for i in 0..300 {
        sac.update(&batches[i % batches.len()]);
    }
    let before = rss_bytes();
    let updates = 3000;
    for i in 0..updates {
        let s = sac.update(&batches[i % batches.len()]);
        assert!(s.critic_loss.is_finite(), "update {i}: {s:?}");
    }
    let grown = rss_bytes().saturating_sub(before);
    assert_eq!(sac.fused_fallbacks, 0, "every update took the fused path");
    let bound = 48 << 20;
    println!(
        "resident memory grew {:.1} MB over {updates} fused updates ({:.1} KB an update; bound {} MB)",
        grown as f64 / 1e6,
        grown as f64 / 1e3 / updates as f64,
        bound >> 20
    );
    assert!(
        grown < bound,
        "resident memory grew {:.1} MB over {updates} updates ({:.1} KB an update): something the update \
         makes is kept",
        grown as f64 / 1e6,
        grown as f64 / 1e3 / updates as f64
    );
}
