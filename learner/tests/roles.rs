//! The three roles as libraries in one runtime, no processes: a replay server, the learner
//! (`escape_learner::service`) and an actor (`escape_actor::remote`) over loopback gRPC,
//! until the learner reaches its update budget.

use escape_actor::remote::{ActorArgs, ActorStats};
use escape_config::Config;
use escape_learner::service::{LearnerArgs, LearnerStats};
use escape_proto::service::Shutdown;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::net::TcpListener;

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
    let rt = escape_proto::service::runtime().unwrap();
    let (learner_stats, actor_stats, replay) = rt.block_on(async {
        let shutdown = Shutdown::new();
        let options = escape_config::replay_options(&config, None, 1).unwrap();
        let core = escape_replay::ReplayCore::start(options).unwrap();
        let rl = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let ll = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (raddr, laddr) = (rl.local_addr().unwrap().to_string(), ll.local_addr().unwrap().to_string());
        let replay = tokio::spawn(escape_replay::serve(Arc::clone(&core), rl, shutdown.clone()));
        let learner_stats = Arc::new(LearnerStats::default());
        let learner = tokio::spawn(escape_learner::service::run(
            LearnerArgs {
                replay: raddr.clone(),
                listen: laddr.clone(),
                metrics: None,
                out: dir.path().to_path_buf(),
                method: escape_policy::Method::Ours,
                max_updates: updates,
                seed: 1,
            },
            config.clone(),
            escape_config::Plan::of(&config, escape_policy::Method::Ours).unwrap(),
            ll,
            shutdown.clone(),
            Arc::clone(&learner_stats),
        ));
        let actor_stats = Arc::new(ActorStats::default());
        let actor = tokio::spawn(escape_actor::remote::run(
            ActorArgs {
                replay: raddr,
                learner: laddr,
                id: 3,
                method: escape_policy::Method::Ours,
                categories: vec!["simple".into()],
                envs: Some(4),
                metrics: None,
                max_steps: 0,
                seed: 1,
                scene_cache: None,
            },
            config.clone(),
            escape_config::Plan::of(&config, escape_policy::Method::Ours).unwrap(),
            None,
            shutdown.clone(),
            Arc::clone(&actor_stats),
        ));
        // The learner triggers the shared shutdown at its budget; a bound on the wait.
        let all = async {
            learner.await.unwrap().unwrap();
            actor.await.unwrap().unwrap();
            replay.await.unwrap().unwrap();
        };
        tokio::time::timeout(Duration::from_secs(300), all).await.expect("the roles stop by themselves");
        (learner_stats, actor_stats, core)
    });
    let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    assert_eq!(g(&learner_stats.updates), updates);
    assert_eq!(g(&learner_stats.version), updates, "the last published version is the update count");
    assert!(dir.path().join("learner.ckpt").exists() && dir.path().join("actor.weights").exists());
    // The actor followed the weights, and every transition the replay acknowledged is in its
    // table (the batches the rate limiter still held at the shared shutdown were never
    // acknowledged: the actor keeps those, and says so).
    assert!(g(&actor_stats.weights_updates) >= 2, "the actor saw new weights");
    assert!(g(&actor_stats.weights_version) > 0);
    let (sent, acked) = (g(&actor_stats.sent), g(&actor_stats.acked));
    assert!(acked >= 200 && acked <= sent, "sent {sent}, acknowledged {acked}");
    let counters: std::collections::HashMap<String, f64> = replay.counters().into_iter().collect();
    // Acknowledged means inserted (a batch inserted as everything stopped may have lost its
    // acknowledgement on the way: the actor would have sent it again).
    assert!(counters["inserted"] as u64 >= acked, "{counters:?}");
    assert_eq!(counters["evicted"], 0.0);
}
