//! The three roles as libraries in one runtime, no processes, wired as `escape train` wires
//! them (`escape_learner::cluster`): a replay server, the learner (`escape_learner::service`)
//! and an actor (`escape_actor::remote`) over loopback gRPC, until the learner reaches its
//! update budget; then stopped in order.

use escape_config::Config;
use escape_learner::cluster::{Cluster, ClusterArgs};
use escape_proto::service::Shutdown;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

#[test]
fn a_replay_a_learner_and_an_actor_train_together_as_libraries() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::load_text(
        None,
        &[
            "policy.batch=32",
            "policy.d_model=16",
            "policy.hidden=16",
            "policy.d_ff=32",
            "replay.min_size=200",
            "replay.samples_per_insert=8.0",
            "replay.error_buffer=64.0",
            "replay.wal=false",
            "learner.publish_every=5",
            "actor.send_batch=32",
            "scenarios.train=10",
        ]
        .map(String::from),
    )
    .unwrap();
    let updates = 40u64;
    let categories = vec!["simple".to_string()];
    let args = ClusterArgs {
        out: dir.path().to_path_buf(),
        seed: 1,
        actors: 1,
        envs: 4,
        categories: categories.clone(),
        max_updates: updates,
        follow_weights: false,
    };
    let plan = escape_config::Plan::of(&config, escape_policy::Method::Ours).unwrap();
    let tasks = Arc::new(escape_actor::training_tasks(&config, &categories, 1).unwrap());
    let (learner_stats, actor_stats, replay) = train_to_budget(&args, &config, &plan, tasks);
    let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    assert_eq!(g(&learner_stats.updates), updates);
    assert_eq!(g(&learner_stats.version), updates, "the last published version is the update count");
    assert!(dir.path().join("learner.ckpt").exists() && dir.path().join("actor.weights").exists());
    assert!(dir.path().join("replay.ckpt").exists(), "the replay's final checkpoint");
    // The actor followed the weights, and everything it sent was acknowledged: the actors
    // stop first, while the replay still runs.
    assert!(g(&actor_stats.weights_updates) >= 2, "the actor saw new weights");
    assert!(g(&actor_stats.weights_version) > 0);
    let (sent, acked) = (g(&actor_stats.sent), g(&actor_stats.acked));
    assert!(acked >= 200 && acked == sent, "sent {sent}, acknowledged {acked}");
    let counters: std::collections::HashMap<String, f64> = replay.counters().into_iter().collect();
    assert!(counters["inserted"] as u64 >= acked, "{counters:?}");
    assert_eq!(counters["evicted"], 0.0);
}

/// PPO across processes' parts: the actor's transitions go through the replay as a queue
/// (each sampled once, in order) to the PPO learner, which turns them back into
/// trajectories, recomputes the acting probabilities from its copies of the weights that
/// acted them and publishes after every update; until its update budget.
#[test]
fn ppo_trains_through_the_replay_as_a_queue() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::load_text(
        None,
        &[
            "policy.d_model=16",
            "policy.hidden=16",
            "policy.d_ff=32",
            "replay.queue=true",
            "replay.capacity=128",
            "actor.max_unacked=2",
            "replay.wal=false",
            "ppo.rollout=16",
            "ppo.minibatch=32",
            "ppo.epochs=2",
            "actor.envs=4",
            "actor.send_batch=16",
            "scenarios.train=10",
        ]
        .map(String::from),
    )
    .unwrap();
    // 64 rows an update, 2 epochs of 2 minibatches: 4 minibatch updates each (fewer when
    // rows were dropped for their lag), 6 updates or so.
    let (rows, per_update, updates) = (64u64, 4u64, 24u64);
    assert_eq!(config.queue_rows(), rows);
    let categories = vec!["simple".to_string()];
    let args = ClusterArgs {
        out: dir.path().to_path_buf(),
        seed: 1,
        actors: 1,
        envs: 4,
        categories: categories.clone(),
        max_updates: updates,
        follow_weights: false,
    };
    // Refused without the queue, and SAC refused with it.
    let off = Config::load_text(None, &["replay.queue=false".to_string()]).unwrap();
    let e = escape_config::Plan::of(&off, escape_policy::Method::Ppo).unwrap_err().to_string();
    assert!(e.contains("replay.queue"), "{e}");
    let e = escape_config::Plan::of(&config, escape_policy::Method::Ours).unwrap_err().to_string();
    assert!(e.contains("replay.queue"), "{e}");
    let plan = escape_config::Plan::of(&config, escape_policy::Method::Ppo).unwrap();
    let tasks = Arc::new(escape_actor::training_tasks(&config, &categories, 1).unwrap());
    let (learner_stats, actor_stats, replay) = train_to_budget(&args, &config, &plan, tasks);
    let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    // A PPO update is whole: the budget is reached within its last one.
    let done = g(&learner_stats.updates);
    assert!((updates..updates + per_update).contains(&done), "{done} updates");
    assert_eq!(g(&learner_stats.version), done, "published after every update");
    assert!(dir.path().join("ppo.ckpt").exists() && dir.path().join("actor.weights").exists());
    let counters: std::collections::HashMap<String, f64> = replay.counters().into_iter().collect();
    let (inserted, sampled) = (counters["inserted"] as u64, counters["sampled"] as u64);
    // Each row sampled once: never more samples than inserts; whole updates' worth.
    assert!(sampled <= inserted && sampled % rows == 0, "{counters:?}");
    let (learned, dropped) = (g(&learner_stats.rows_learned), g(&learner_stats.stale_dropped));
    assert!((learned + dropped) % rows == 0, "every update on whole samples: {learned} + {dropped}");
    assert!(learned + dropped <= sampled, "learned {learned} + dropped {dropped} of {sampled} served");
    assert!(learned >= (updates / per_update) * rows / 2, "learned {learned}, dropped {dropped}");
    let status: std::collections::HashMap<String, f64> = learner_stats.counters().into_iter().collect();
    assert!(status["rollout_chains"] >= 4.0, "at least one chain per environment: {status:?}");
    assert!(status["explained_variance"].is_finite() && status.contains_key("approx_kl"), "{status:?}");
    let (sent, acked) = (g(&actor_stats.sent), g(&actor_stats.acked));
    assert!(acked == sent && acked >= sampled, "sent {sent}, acknowledged {acked}, sampled {sampled}");
}

/// The cluster of `plan` started, run until the learner stops at its budget (bounded), and
/// stopped in order: the learner's, the first actor's and the replay's counters.
#[expect(clippy::expect_used, reason = "a test's helper: each expectation is what the test needs")]
fn train_to_budget(
    args: &ClusterArgs,
    config: &Config,
    plan: &escape_config::Plan,
    tasks: Arc<escape_actor::TaskPool>,
) -> (
    Arc<escape_learner::service::LearnerStats>,
    Arc<escape_actor::remote::ActorStats>,
    Arc<escape_replay::ReplayCore>,
) {
    let rt = escape_proto::service::runtime().unwrap();
    rt.block_on(async {
        let cluster = Cluster::start(args, config, plan, tasks, Shutdown::new()).await.unwrap();
        // The learner stops at its budget; a bound on the wait.
        let wait = async {
            while !cluster.part_stopped() {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        };
        tokio::time::timeout(Duration::from_secs(300), wait).await.expect("the learner stops by itself");
        let stats = (
            Arc::clone(cluster.learner_stats()),
            Arc::clone(&cluster.actor_stats()[0]),
            Arc::clone(cluster.replay()),
        );
        tokio::time::timeout(Duration::from_secs(60), cluster.stop())
            .await
            .expect("the parts stop in order")
            .unwrap();
        stats
    })
}
