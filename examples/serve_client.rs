//! A robot's side of `escape serve`: drives a simulated robot out of a test scenario, one
//! `ActStream` request per control step, sending what a real robot has — its lidar as a
//! `sensor_msgs/LaserScan` and the target in its own frame — and executing the returned
//! command.
//!
//! ```sh
//! cargo run --release -- serve &                           # the shipped checkpoint on 127.0.0.1:50061
//! cargo run --release --example serve_client -- 127.0.0.1:50061 simple 3
//! cargo run --release --example serve_client -- 127.0.0.1:50061 N+C 5 greedy
//! ```
//! (address, category, episodes, `sample` (the default) or `greedy`). `tests/serve.rs` runs the same code against a real server.
//! Against a server with TLS and tokens, the same variables as `escape`'s flags:
//! `ESCAPE_TLS_CA` (then https, the server's name checked), `ESCAPE_TLS_CERT` and
//! `ESCAPE_TLS_KEY` (a client certificate, for mutual TLS) and `ESCAPE_TOKEN_FILE`.

use escape_proto::v1::policy_client::PolicyClient;
use escape_proto::v1::{ActMode, ActRequest, ActResponse, LaserScan, Pose2D};
use escape_sim::geometry::wrap_angle;
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::scenario::{Category, Scenario};
use escape_sim::{Env, EnvSpec, Outcome, SimConfig};
use std::sync::Arc;

/// The robot's lidar as a LaserScan: beam 0 ahead, counter-clockwise, metres; a rotating
/// lidar's time between readings (`[lidar] scan_time` / beams), as a driver reports it.
pub fn laser_scan(env: &Env) -> LaserScan {
    let l = &env.spec().config.lidar;
    let n = env.scan().ranges.len();
    let inc = std::f32::consts::TAU / n as f32;
    LaserScan {
        angle_min: 0.0,
        angle_max: inc * (n - 1) as f32,
        angle_increment: inc,
        range_min: l.range_min,
        range_max: l.range_max,
        ranges: env.scan().ranges.clone(),
        time_increment: l.noise().scan_time / n as f32,
    }
}

/// The target in the robot's frame.
pub fn target_in_robot_frame(env: &Env) -> Pose2D {
    let (pose, target) = (env.pose(), env.target());
    let p = pose.inverse_transform_point(target.position());
    Pose2D { x: p.x, y: p.y, theta: wrap_angle(target.theta - pose.theta) }
}

/// One episode of `scenario` driven by the server at `client`, the action drawn from the
/// policy (`stochastic`, as SAC trains it: it escapes far more often than the greedy choice,
/// see docs/EVALUATION.md) or the most likely one; calls `each` with the request and the
/// response of every step. Returns the outcome and the steps taken.
pub async fn drive(
    client: &mut PolicyClient<escape_proto::service::AuthChannel>,
    spec: &Arc<EnvSpec>,
    scenario: &Scenario,
    stochastic: bool,
    mut each: impl FnMut(&Env, &ActRequest, &ActResponse),
) -> Result<(Outcome, u32), Box<dyn std::error::Error>> {
    let mut env = Env::new(Arc::clone(spec), 1);
    env.reset(Arc::new(scenario.world()?), scenario.start, scenario.target)?;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut responses =
        client.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
    let mut seq = 0;
    loop {
        seq += 1;
        let req = ActRequest {
            scan: Some(laser_scan(&env)),
            target: Some(target_in_robot_frame(&env)),
            stochastic,
            seq,
            mode: if stochastic { ActMode::Sample } else { ActMode::Greedy } as i32,
            ..Default::default()
        };
        tx.send(req.clone()).await?;
        let resp = responses.message().await?.ok_or("the server closed the stream")?;
        each(&env, &req, &resp);
        let step = env.step(resp.action as usize)?;
        if let Some(outcome) = step.outcome {
            return Ok((outcome, env.steps()));
        }
    }
}

#[allow(dead_code)]
#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let addr = args.first().map_or("127.0.0.1:50061", |s| s.as_str());
    let category = Category::parse(args.get(1).map_or("simple", |s| s.as_str())).ok_or("unknown category")?;
    let episodes: usize = args.get(2).map_or(Ok(3), |s| s.parse())?;
    let stochastic = match args.get(3).map_or("sample", |s| s.as_str()) {
        "sample" => true,
        "greedy" => false,
        other => return Err(format!("mode {other:?}: sample or greedy").into()),
    };
    let config = SimConfig::default();
    let spec = EnvSpec::new(config)?;
    let test: Vec<Scenario> = generate_set(
        SetName::Test,
        &spec.config.robot,
        &spec.config.actions,
        &escape_sim::ScenarioConfig::default(),
        1,
        &|_| {},
    )
    .into_iter()
    .map(|g| g.scenario)
    .filter(|s| s.category == Some(category))
    .take(episodes)
    .collect();
    let var = |k: &str| std::env::var_os(k).map(std::path::PathBuf::from);
    escape_proto::security::set_tls(&escape_proto::security::TlsFiles {
        cert: var("ESCAPE_TLS_CERT"),
        key: var("ESCAPE_TLS_KEY"),
        ca: var("ESCAPE_TLS_CA"),
        client_ca: None,
    })?;
    if let Some(path) = var("ESCAPE_TOKEN_FILE") {
        escape_proto::service::set_token(escape_proto::service::read_token_file(&path)?);
    }
    let ch = escape_proto::service::endpoint(addr)?.connect().await?;
    let mut client = PolicyClient::new(escape_proto::service::authed(ch));
    for s in &test {
        let (outcome, steps) = drive(&mut client, &spec, s, stochastic, |_, _, _| {}).await?;
        println!("{}: {outcome:?} after {steps} steps", s.name);
    }
    Ok(())
}
