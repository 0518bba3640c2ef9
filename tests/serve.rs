//! `escape serve` as a robot meets it: the real binary on loopback, driven by the example
//! client (examples/serve_client.rs) through whole episodes, with bad requests on the same
//! stream, a hot reload under an open stream, health and reflection.

mod common;
use common::{Killed, policy_client, spawn_serve};

#[path = "../examples/serve_client.rs"]
#[allow(dead_code)]
mod client;

use escape_proto::v1::policy_client::PolicyClient;
use escape_proto::v1::{ActMode, ActRequest, LaserScan, PolicyInfoRequest, Pose2D};
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::scenario::{Category, Scenario};
use escape_sim::{EnvSpec, Outcome, SimConfig};
use std::process::Command;
use std::time::{Duration, Instant};

const SHIPPED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/ours-80k/actor.weights");
const SHIPPED_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/ours-80k/config.toml");

/// The shipped run's network, from its config.toml.
fn shipped_policy() -> escape_policy::PolicyConfig {
    let text = std::fs::read_to_string(SHIPPED_CONFIG).unwrap();
    let table: toml::Table = toml::from_str(&text).unwrap();
    table["policy"].clone().try_into().unwrap()
}

async fn start(weights: &std::path::Path) -> (Killed, PolicyClient<escape_proto::service::AuthChannel>, u16) {
    let (child, port) = spawn_serve(&["--checkpoint", weights.to_str().unwrap()]);
    (child, policy_client(port).await, port)
}

fn test_scenarios(category: Category, n: usize) -> Vec<Scenario> {
    let c = SimConfig::default();
    generate_set(SetName::Test, &c.robot, &c.actions, &escape_sim::ScenarioConfig::default(), 2, &|_| {})
        .into_iter()
        .map(|g| g.scenario)
        .filter(|s| s.category == Some(category))
        .take(n)
        .collect()
}

fn scan(ranges: Vec<f32>) -> LaserScan {
    let n = ranges.len().max(1) as f32;
    LaserScan {
        angle_min: 0.0,
        angle_max: std::f32::consts::TAU * (n - 1.0) / n,
        angle_increment: std::f32::consts::TAU / n,
        range_min: 0.05,
        range_max: 6.0,
        ranges,
        time_increment: 0.0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_escapes_through_serve_and_bad_requests_do_not_stop_it() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("actor.weights");
    std::fs::copy(SHIPPED, &weights).unwrap();
    // The run's config beside the weights tells serve which network they are.
    std::fs::copy(SHIPPED_CONFIG, dir.path().join("config.toml")).unwrap();
    let (_serve, mut c, port) = start(&weights).await;

    // The served decision equals the local policy's on the simulator's own observation:
    // a 500-beam scan from angle 0 resamples to itself, the mask is the simulator's.
    let spec = EnvSpec::new(SimConfig::default()).unwrap();
    let policy_config = shipped_policy();
    let shape = escape_policy::ObservationShape { beams: 500, target: 5, actions: 42 };
    let (actor, version) = escape_policy::weights::decode_actor(
        &std::fs::read(&weights).unwrap(),
        &policy_config,
        &shape,
        &burn::tensor::Device::flex(),
    )
    .unwrap();
    let local = escape_policy::inference::Policy::from_actor(&actor, policy_config, shape);
    // What serve computes for a robot at rest that sends no previous command (the client
    // sends none): the safe commands swept through the default latency.
    let safe = |env: &escape_sim::Env| {
        let motion =
            escape_sim::Motion { latency: escape_serve::DEFAULT_HOLD_LATENCY, ..escape_sim::Motion::rest() };
        escape_sim::SafeCommands::of(&spec, env.mask_ranges(), &motion)
    };
    // The local policy's greedy decision on the simulator's own observation of `env`, with
    // the mask serve sweeps for a held base.
    let local_decision = |env: &escape_sim::Env| {
        let mask: Vec<f32> = safe(env).mask.fractions().collect();
        let lidar: Vec<f32> = env.scan().ranges.iter().map(|r| r / spec.config.lidar.range_max).collect();
        let target = escape_sim::observation::encode_target(&env.pose(), &env.target(), 5.0);
        local.act::<rand_chacha::ChaCha8Rng>(&lidar, &target, &mask, None).unwrap()
    };
    // Greedy: every served action is the local policy's most likely one.
    let mut steps_checked = 0;
    for s in test_scenarios(Category::Simple, 3) {
        client::drive(&mut c, &spec, &s, false, |env, req, resp| {
            let safe = safe(env);
            let mask: Vec<f32> = safe.mask.fractions().collect();
            assert_eq!(resp.mask, mask, "served mask = the sweep's at step {}", req.seq);
            let d = local_decision(env);
            assert_eq!(resp.action as usize, d.action, "step {}", req.seq);
            assert_eq!(resp.weights_version, version);
            let (a, f) = safe.command(d.action);
            assert_eq!((resp.angular_z, resp.linear_x, resp.safe_fraction), (a.w, a.v, f));
            steps_checked += 1;
        })
        .await
        .unwrap();
    }
    // Sampled, as SAC trains: the served distribution is the local one, the action is one it
    // allows, and the robot escapes.
    let mut successes = 0;
    for s in test_scenarios(Category::Simple, 10) {
        let (outcome, _) = client::drive(&mut c, &spec, &s, true, |env, req, resp| {
            let d = local_decision(env);
            assert_eq!(resp.probabilities, d.probs, "step {}", req.seq);
            assert!(d.probs[resp.action as usize] > 0.0, "a masked action was drawn at step {}", req.seq);
            steps_checked += 1;
        })
        .await
        .unwrap();
        successes += (outcome == Outcome::Success) as usize;
    }
    assert!(successes >= 8, "the shipped policy escapes simple scenarios through serve: {successes}/10");
    assert!(steps_checked > 20);

    // Bad requests get INVALID_ARGUMENT naming the field; the stream goes on.
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut out = c.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let good = ActRequest {
        scan: Some(scan(vec![2.0; 360])),
        target: Some(Pose2D { x: 1.0, y: 0.0, theta: 0.0 }),
        stochastic: false,
        seq: 1,
        mode: ActMode::Greedy as i32,
        ..Default::default()
    };
    let mut nan = good.clone();
    nan.target.as_mut().unwrap().y = f32::NAN;
    let mut empty = good.clone();
    empty.scan.as_mut().unwrap().ranges.clear();
    let mut inc = good.clone();
    inc.scan.as_mut().unwrap().angle_increment = 0.0;
    // Finite but absurd: a target 1e20 m away (once NaN probabilities), a scan starting at
    // 1e30 rad (once accepted, changing the mask), an unknown mode.
    let mut far = good.clone();
    far.target.as_mut().unwrap().x = 1e20;
    let mut spun = good.clone();
    spun.scan.as_mut().unwrap().angle_min = 1e30;
    let mut heading = good.clone();
    heading.target.as_mut().unwrap().theta = 6.28e5;
    let mut mode = good.clone();
    mode.mode = 7;
    for (req, field) in [
        (nan, "target.y"),
        (empty, "scan.ranges"),
        (inc, "scan.angle_increment"),
        (far, "target.x"),
        (spun, "scan.angle_min"),
        (heading, "target.theta"),
        (mode, "mode"),
    ] {
        // Unary: the INVALID_ARGUMENT status naming the field.
        let e = c.act(req.clone()).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with(field), "{}", e.message());
        // Stream: the error in the response, and the same stream answers the next request.
        tx.send(req).await.unwrap();
        let r = out.message().await.unwrap().unwrap();
        assert!(r.error.starts_with("InvalidArgument: ") && r.error.contains(field), "{}", r.error);
        tx.send(good.clone()).await.unwrap();
        let r = out.message().await.unwrap().unwrap();
        assert!(r.error.is_empty() && r.probabilities.len() == 42);
    }
    let r = c.act(good.clone()).await.unwrap().into_inner();
    assert_eq!(r.probabilities.len(), 42);
    assert!((r.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    assert!(!r.all_masked);

    // The largest accepted target still gives a finite distribution.
    let mut edge = good.clone();
    edge.target.as_mut().unwrap().x = 1e4;
    edge.target.as_mut().unwrap().y = -1e4;
    let r = c.act(edge).await.unwrap().into_inner();
    assert!(
        r.probabilities.iter().all(|p| p.is_finite())
            && (r.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-4
    );
    // Every action masked (an obstacle all round at 1 cm): probabilities all 0, as the
    // proto says, and the command is a stop.
    let mut boxed = good.clone();
    boxed.scan = Some(scan(vec![0.06; 360]));
    let r = c.act(boxed).await.unwrap().into_inner();
    assert!(r.all_masked);
    assert!(r.probabilities.iter().all(|&p| p == 0.0), "{:?}", r.probabilities);
    assert_eq!((r.angular_z, r.linear_x), (0.0, 0.0));

    // REP 117 and resampling: 360 beams of +Inf are open space; -Inf right ahead masks the
    // forward actions; a scan from -pi/2 covering only the front half is accepted.
    let mut open = good.clone();
    open.scan = Some(scan(vec![f32::INFINITY; 360]));
    let r = c.act(open).await.unwrap().into_inner();
    assert!(r.mask.iter().all(|&m| m == 1.0), "{:?}", r.mask);
    let mut blocked = good.clone();
    let mut ranges = vec![f32::INFINITY; 360];
    for i in (0..10).chain(350..360) {
        ranges[i] = f32::NEG_INFINITY;
    }
    blocked.scan = Some(scan(ranges));
    let r = c.act(blocked).await.unwrap().into_inner();
    let info = c.info(PolicyInfoRequest {}).await.unwrap().into_inner();
    for a in 0..42 {
        if info.action_linear_x[a] > 0.0 {
            assert_eq!(r.mask[a], 0.0, "forward action {a} masked by an obstacle at the bumper");
        }
    }
    let mut half = good.clone();
    half.scan = Some(LaserScan {
        angle_min: -std::f32::consts::FRAC_PI_2,
        angle_max: std::f32::consts::FRAC_PI_2,
        angle_increment: std::f32::consts::PI / 719.0,
        range_min: 0.05,
        range_max: 12.0,
        ranges: vec![3.0; 720],
        time_increment: 0.0,
    });
    assert!(c.act(half).await.is_ok());
    // Oversized messages are refused, and the server keeps serving.
    let mut huge = good.clone();
    huge.scan.as_mut().unwrap().ranges = vec![1.0; 400_000];
    assert!(c.act(huge).await.is_err());
    assert!(c.act(good.clone()).await.is_ok());

    // Hot reload: a newer weights file replaces the old one under an open stream.
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut out = c.act_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(good.clone()).await.unwrap();
    assert_eq!(out.message().await.unwrap().unwrap().weights_version, version);
    let newer =
        escape_policy::weights::encode_actor(&actor, &shipped_policy(), &shape, version + 1000).unwrap();
    escape_sim::files::write_atomic(&weights, &newer).unwrap();
    let t = Instant::now();
    loop {
        tx.send(good.clone()).await.unwrap();
        let v = out.message().await.unwrap().unwrap().weights_version;
        if v == version + 1000 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "no reload");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A broken file is not loaded: the server keeps the weights it has.
    std::fs::write(&weights, b"not weights").unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    tx.send(good.clone()).await.unwrap();
    assert_eq!(out.message().await.unwrap().unwrap().weights_version, version + 1000);
    // Nor an older version (a learner restarted from an older checkpoint), nor weights
    // with a NaN in them (a diverged learner's, checksum and all): each refused, counted.
    let older =
        escape_policy::weights::encode_actor(&actor, &shipped_policy(), &shape, version + 10).unwrap();
    escape_sim::files::write_atomic(&weights, &older).unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    struct Poison;
    impl burn::module::ModuleMapper for Poison {
        fn map_float<const D: usize>(
            &mut self,
            p: burn::module::Param<burn::tensor::Tensor<D>>,
        ) -> burn::module::Param<burn::tensor::Tensor<D>> {
            p.map(|t| t.mul_scalar(f32::NAN))
        }
    }
    let poisoned = {
        use burn::module::Module;
        actor.clone().map(&mut Poison)
    };
    let nan =
        escape_policy::weights::encode_actor(&poisoned, &shipped_policy(), &shape, version + 2000).unwrap();
    escape_sim::files::write_atomic(&weights, &nan).unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    tx.send(good.clone()).await.unwrap();
    let r = out.message().await.unwrap().unwrap();
    assert_eq!(r.weights_version, version + 1000);
    assert!(r.error.is_empty(), "still answering: {}", r.error);

    // Standard health and reflection, as grpcurl and Kubernetes probes use them.
    let url = format!("http://127.0.0.1:{port}");
    let ch = tonic::transport::Endpoint::from_shared(url).unwrap().connect().await.unwrap();
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    let st = h
        .check(tonic_health::pb::HealthCheckRequest { service: "escape.v1.Policy".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(st.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut r = ServerReflectionClient::new(ch.clone());
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut resp = r.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) =
        resp.message().await.unwrap().unwrap().message_response
    else {
        panic!("no service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for want in ["escape.v1.Policy", "grpc.health.v1.Health", "escape.v1.StatusService"] {
        assert!(names.iter().any(|n| n == want), "{want} not listed: {names:?}");
    }
    // Only what this port serves: not the Replay and Learner services of the same proto.
    for not in ["escape.v1.Replay", "escape.v1.Learner"] {
        assert!(!names.iter().any(|n| n == not), "{not} listed on the policy port: {names:?}");
    }
    // The v1alpha protocol answers the same (grpcurl and grpcio-reflection's client ask it).
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient as AlphaClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest as AlphaRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse as AlphaResponse;
    let mut r = AlphaClient::new(ch);
    let req = tonic_reflection::pb::v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(AlphaRequest::ListServices(String::new())),
    };
    let mut resp = r.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let Some(AlphaResponse::ListServicesResponse(list)) =
        resp.message().await.unwrap().unwrap().message_response
    else {
        panic!("no v1alpha service list")
    };
    let alpha: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(alpha.iter().any(|n| n == "escape.v1.Policy"), "{alpha:?}");
}

/// Raw request bytes out, `ActResponse` in: what a broken or hostile client sends.
#[derive(Clone, Default)]
struct RawCodec;
struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = escape_proto::v1::ActResponse;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}
impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use prost::bytes::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}
impl tonic::codec::Decoder for RawDecoder {
    type Item = escape_proto::v1::ActResponse;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Self::Item>, tonic::Status> {
        prost::Message::decode(src).map(Some).map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

fn counters(port: u16) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["status", "--json", &format!("127.0.0.1:{port}")])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()["counters"].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_and_oversize_bodies_are_invalid_arguments_and_a_stream_goes_on() {
    use tonic::codegen::http::uri::PathAndQuery;
    let (_serve, _client, port) = start(std::path::Path::new(SHIPPED)).await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://127.0.0.1:{port}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    let good = |seq: u64| {
        prost::Message::encode_to_vec(&ActRequest {
            scan: Some(scan(vec![2.0; 500])),
            target: Some(Pose2D { x: 1.0, y: 0.5, theta: 0.0 }),
            seq,
            ..ActRequest::default()
        })
    };
    // Field 1 (scan) as a length-delimited field whose length runs past the end.
    let garbage = vec![0x0a, 0xff, 0xff, 0x03, 0x00];
    // A well-formed request far over the 1 MiB the policy uses: 300,000 beams of padding.
    let oversize = {
        let mut b = good(0);
        b.extend(prost::Message::encode_to_vec(&ActRequest {
            scan: Some(scan(vec![1.0; 300_000])),
            ..ActRequest::default()
        }));
        b
    };

    // Unary: each is INVALID_ARGUMENT naming what was wrong (tonic's own codec said INTERNAL).
    for (body, want) in [(&garbage, "not a valid escape.v1.ActRequest"), (&oversize, "at most 1048576")] {
        grpc.ready().await.unwrap();
        let e = grpc
            .unary(
                tonic::Request::new(body.clone()),
                PathAndQuery::from_static("/escape.v1.Policy/Act"),
                RawCodec,
            )
            .await
            .expect_err("an unusable body must be refused");
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains(want), "{e:?}");
    }
    grpc.ready().await.unwrap();
    let ok = grpc
        .unary(tonic::Request::new(good(5)), PathAndQuery::from_static("/escape.v1.Policy/Act"), RawCodec)
        .await
        .expect("the server keeps serving")
        .into_inner();
    assert_eq!(ok.seq, 5);

    // A stream: good, garbage, oversize, good. Each is answered, in order; the stream goes on.
    let reqs = vec![good(1), garbage.clone(), oversize.clone(), good(2)];
    grpc.ready().await.unwrap();
    let mut answers = grpc
        .streaming(
            tonic::Request::new(tokio_stream::iter(reqs)),
            PathAndQuery::from_static("/escape.v1.Policy/ActStream"),
            RawCodec,
        )
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while let Some(a) = answers.message().await.expect("the stream must not end on a bad message") {
        got.push(a);
    }
    assert_eq!(got.len(), 4, "{got:?}");
    assert!(got[0].error.is_empty() && got[0].seq == 1 && got[0].probabilities.len() == 42);
    assert!(
        got[1].error.starts_with("InvalidArgument") && got[1].error.contains("not a valid"),
        "{:?}",
        got[1]
    );
    assert!(got[2].error.contains("at most"), "{:?}", got[2]);
    assert!(got[3].error.is_empty() && got[3].seq == 2, "{:?}", got[3]);

    // Counted: 4 unusable bodies, each also an invalid request; Act latency recorded.
    let c = counters(port);
    assert_eq!(c["undecodable_requests"].as_f64(), Some(4.0), "{c}");
    assert_eq!(c["invalid_requests"].as_f64(), Some(4.0), "{c}");
    assert_eq!(c["requests"].as_f64(), Some(7.0), "{c}");
    assert!(c["act_seconds_p50"].as_f64().unwrap() > 0.0, "{c}");
}
