//! `escape bench serve`: the server and its clients in one process, over loopback gRPC.

use super::*;

/// `escape bench serve`: the server and its clients in this process, over loopback gRPC.
pub fn bench(config: &Config, checkpoint: &Path, seconds: f64) -> Result<std::process::ExitCode> {
    use escape_proto::v1::Pose2D;
    use escape_proto::v1::policy_client::PolicyClient;
    use rand::Rng;
    let server = Server::new(config, escape_policy::Method::Ours, checkpoint)?;
    let beams = config.lidar.beams;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let scan = LaserScan {
        angle_min: 0.0,
        angle_max: std::f32::consts::TAU * (beams - 1) as f32 / beams as f32,
        angle_increment: std::f32::consts::TAU / beams as f32,
        range_min: config.lidar.range_min,
        range_max: config.lidar.range_max,
        ranges: (0..beams).map(|_| rng.random_range(0.3..4.0)).collect(),
        time_increment: 0.0,
    };
    let req = ActRequest {
        scan: Some(scan),
        target: Some(Pose2D { x: 1.0, y: 0.5, theta: 0.3 }),
        stochastic: false,
        seq: 0,
        mode: ActMode::Greedy as i32,
        ..Default::default()
    };
    println!(
        "escape bench serve: {} (weights version {}), unary Act with a {beams}-beam scan over loopback gRPC ({}), {seconds} s per row",
        server.path.display(),
        server.version(),
        escape_proto::security::describe()
    );
    escape_proto::service::runtime()?.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = escape_proto::service::endpoint_url(&listener.local_addr()?.to_string());
        let shutdown = Shutdown::new();
        let task = tokio::spawn(serve(Arc::clone(&server), listener, shutdown.clone(), 0.0));
        for clients in [1usize, 16] {
            let t = std::time::Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let ch = escape_proto::service::endpoint(&url)?.connect().await?;
                let mut c = PolicyClient::new(escape_proto::service::authed(ch));
                let req = req.clone();
                tasks.push(tokio::spawn(async move {
                    let mut lat = Vec::new();
                    while t.elapsed().as_secs_f64() < seconds {
                        let s = std::time::Instant::now();
                        c.act(req.clone()).await?;
                        lat.push(s.elapsed().as_secs_f64() * 1e3);
                    }
                    Ok::<_, anyhow::Error>(lat)
                }));
            }
            let mut lat = Vec::new();
            for task in tasks {
                lat.extend(task.await??);
            }
            let wall = t.elapsed().as_secs_f64();
            lat.sort_by(|a, b| a.total_cmp(b));
            let q = |p: f64| lat[((lat.len() as f64 * p) as usize).min(lat.len() - 1)];
            println!(
                "{clients:>2} client(s): p50 {:.3} ms  p99 {:.3} ms  {:.0} requests/s",
                q(0.5),
                q(0.99),
                lat.len() as f64 / wall
            );
        }
        shutdown.trigger();
        task.await??;
        Ok(std::process::ExitCode::SUCCESS)
    })
}
