//! The same SAC update on the CPU backend and on a second one (issue #29): a GPU backend
//! built in by a cargo feature (`cuda`, `wgpu`, `vulkan`), run where a device it can use is
//! present — a software Vulkan such as Mesa's lavapipe counts:
//!
//! ```sh
//! apt-get install mesa-vulkan-drivers      # lavapipe, where there is no GPU
//! cargo test --profile backend-check -p escape-policy --features wgpu --test backend -- --nocapture
//! ```
//!
//! `backend-check` (Cargo.toml) is an unoptimised profile: the feature changes burn's own
//! features, so `--release` would compile burn's stack a second time at full optimisation
//! (35 minutes cold on 2 cores, against about 10). `--release` gives the same numbers.
//!
//! Built without a GPU feature, or with no device the feature can open, the test says so
//! and passes; `ESCAPE_REQUIRE_DEVICE=1` (CI, where lavapipe is installed) makes that a
//! failure instead. `ESCAPE_TEST_DEVICE` names the device (default: the first GPU one built).

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use escape_policy::weights::{decode_actor, encode_actor};
use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac, UpdateStats, device};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SHAPE: ObservationShape = ObservationShape { beams: 64, target: 5, actions: 42 };
const UPDATES: usize = 3;
/// Relative tolerance on each update's losses and statistics: the two backends reduce in
/// different orders, so f32 sums over a batch differ by a few ulps (lavapipe, Mesa's Vulkan on
/// the CPU, through wgpu: 2e-7 at most).
const REL_LOSS: f32 = 1e-4;
/// Absolute tolerance on every parameter after the updates (lavapipe: 3.4e-8 at most). Adam
/// divides by the gradient's running size, so a parameter whose gradient is near zero can move
/// by up to `lr` (3e-4) a step on either side of it; this allows a tenth of one such step.
const ABS_PARAM: f32 = 3e-5;

fn config() -> PolicyConfig {
    PolicyConfig {
        d_model: 32,
        layers: 1,
        heads: 2,
        d_ff: 64,
        hidden: 32,
        batch: 64,
        ..PolicyConfig::default()
    }
}

fn batch(seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = config().batch;
    let fill = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random::<f32>()).collect::<Vec<f32>>();
    let mut batch = Batch { size: b, ..Batch::default() };
    batch.lidar = fill(b * SHAPE.beams, &mut rng);
    batch.next_lidar = fill(b * SHAPE.beams, &mut rng);
    batch.target = fill(b * SHAPE.target, &mut rng);
    batch.next_target = fill(b * SHAPE.target, &mut rng);
    batch.mask = (0..b * SHAPE.actions).map(|_| if rng.random::<f32>() < 0.8 { 1.0 } else { 0.0 }).collect();
    batch.next_mask = batch.mask.clone();
    batch.action = (0..b)
        .map(|i| {
            // A valid action of row i (the first one, if the draw fell on a masked one).
            let a = rng.random_range(0..SHAPE.actions);
            let row = &batch.mask[i * SHAPE.actions..(i + 1) * SHAPE.actions];
            if row[a] > 0.0 { a as i64 } else { row.iter().position(|&m| m > 0.0).unwrap_or(0) as i64 }
        })
        .collect();
    batch.reward = fill(b, &mut rng);
    batch.terminated = (0..b).map(|_| (rng.random::<f32>() < 0.1) as u8 as f32).collect();
    batch
}

struct Flat(Vec<f32>);
impl ModuleVisitor for Flat {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.extend(param.val().into_data().iter::<f32>());
    }
}
fn flat<M: Module>(m: &M) -> Vec<f32> {
    let mut f = Flat(Vec::new());
    m.visit(&mut f);
    f.0
}

fn stats(s: &UpdateStats) -> [(&'static str, f32); 4] {
    [
        ("critic_loss", s.critic_loss),
        ("actor_loss", s.actor_loss),
        ("entropy", s.entropy),
        ("q_mean", s.q_mean),
    ]
}

#[test]
fn a_sac_update_on_the_second_backend_matches_the_cpu() {
    let required = std::env::var("ESCAPE_REQUIRE_DEVICE").is_ok_and(|v| v == "1");
    let skip = |why: String| {
        assert!(!required, "ESCAPE_REQUIRE_DEVICE=1 but {why}");
        eprintln!("SKIPPED: {why}");
    };
    let name = match std::env::var("ESCAPE_TEST_DEVICE") {
        Ok(n) => n,
        Err(_) => match device::built().into_iter().find(|n| *n != "cpu") {
            Some(n) => n.to_string(),
            None => {
                return skip(
                    "built without a GPU feature (cargo test -p escape-policy --features wgpu --test backend)"
                        .into(),
                );
            }
        },
    };
    let gpu = match device::open_autodiff(&name) {
        Ok(d) => d,
        Err(e) => return skip(format!("{e}")),
    };
    eprintln!("second backend: {name} = {}", device::describe(&gpu));

    // The same initial state on both: the seeded CPU networks (burn initialises parameters
    // lazily, from a global RNG, so they are made concrete first, through the checkpoint's
    // bytes), then moved.
    let cpu_device = burn::tensor::Device::flex().autodiff();
    let mut cpu = Sac::seeded(config(), SHAPE, 5).to_device(&cpu_device).expect("the CPU state");
    let mut other = cpu.to_device(&gpu).expect("moving the learner to the device");
    assert_eq!(flat(&cpu.actor), flat(&other.actor), "the moved networks start identical");
    assert_eq!(flat(&cpu.critics), flat(&other.critics));

    for step in 0..UPDATES {
        let b = batch(100 + step as u64);
        let (a, g) = (cpu.update(&b), other.update(&b));
        for ((what, x), (_, y)) in stats(&a).into_iter().zip(stats(&g)) {
            let rel = (x - y).abs() / x.abs().max(1e-3);
            eprintln!("update {step}: {what} cpu {x:.6} {name} {y:.6} (relative {rel:.2e})");
            assert!(rel <= REL_LOSS, "update {step}: {what} {x} on the CPU, {y} on {name}");
        }
    }
    for (what, c, g) in [
        ("actor", flat(&cpu.actor), flat(&other.actor)),
        ("critics", flat(&cpu.critics), flat(&other.critics)),
        ("targets", flat(&cpu.targets), flat(&other.targets)),
    ] {
        assert_eq!(c.len(), g.len());
        let worst = c.iter().zip(&g).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        eprintln!(
            "{what}: {} parameters, largest difference {worst:.2e} (tolerance {ABS_PARAM:.1e})",
            c.len()
        );
        assert!(worst <= ABS_PARAM, "{what}: parameters {worst} apart after {UPDATES} updates");
    }
    assert_eq!(other.updates, UPDATES as u64);

    // The weights a learner on the device writes are the CPU's format: read back on the CPU,
    // they are the device's parameters exactly.
    let bytes = encode_actor(&other.actor, &other.config, &SHAPE, 9).expect("encoding on the device");
    let (on_cpu, version) = decode_actor(&bytes, &config(), &SHAPE, &burn::tensor::Device::flex()).unwrap();
    assert_eq!(version, 9);
    assert_eq!(flat(&on_cpu), flat(&other.actor));
    // And a checkpoint written there resumes on the CPU.
    let back = other.to_device(&cpu_device).expect("back to the CPU");
    assert_eq!(flat(&back.critics), flat(&other.critics));
    assert_eq!(back.updates, UPDATES as u64);
}
