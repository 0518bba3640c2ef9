//! `escape bench replay`: the replay server's throughput over loopback gRPC.

use crate::{ReplayCore, ReplayOptions};
use anyhow::Context;
use escape_proto::service::Shutdown;
use std::sync::Arc;
use std::time::Instant;
use tokio::net::TcpListener;

/// `escape bench replay`: a replay server and its clients in this process, over loopback
/// gRPC, with transitions of the configured size and the rate limiter off (the figure is
/// the server's, not the limiter's).
pub fn run(
    mut options: ReplayOptions,
    seconds: f64,
    insert_batch: usize,
    sample_batch: u32,
    wal: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    use escape_proto::service::MAX_MESSAGE_BYTES;
    use escape_proto::v1::replay_client::ReplayClient;
    use escape_proto::v1::{InsertRequest, SampleRequest, Transition};
    use rand::{Rng, SeedableRng};
    use tokio_stream::StreamExt;
    if let Some(dir) = wal {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let ckpt = dir.join("bench-replay.ckpt");
        for f in [ckpt.clone(), crate::server::wal_path(&ckpt)] {
            let _ = std::fs::remove_file(f);
        }
        options.checkpoint = Some(ckpt);
        options.config.checkpoint_every_s = 24 * 3600;
        options.config.wal = true;
    } else {
        options.config.wal = false;
    }
    options.config.samples_per_insert = 0.0;
    options.config.min_size = 1;
    options.config.max_insert_batch = options.config.max_insert_batch.max(insert_batch);
    let shape = options.layout;
    // Realistic transitions: a scan of random ranges, the real target and mask lengths.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut obs = || escape_sim::Observation {
        lidar: (0..shape.beams).map(|_| rng.random::<f32>()).collect(),
        target: [0.3, 1.0, 0.0, 1.0, 0.0],
        mask: (0..shape.actions).map(|_| rng.random::<f32>()).collect(),
    };
    let batch: Vec<Transition> = (0..insert_batch)
        .map(|i| Transition {
            observation: Some(crate::wire::observation(&obs())),
            action: (i % shape.actions) as u32,
            reward: -0.01,
            terminated: false,
            truncated: false,
            next_observation: Some(crate::wire::observation(&obs())),
            weights_version: 1,
            guided: false,
            priority: 0.0,
        })
        .collect();
    let bytes = prost::Message::encoded_len(&InsertRequest {
        seq: 0,
        transitions: batch.clone(),
        ..Default::default()
    });
    println!(
        "escape bench replay: {} beams, {} actions: {} bytes per transition on the wire, {} in a full table (observations shared); insert requests of {insert_batch}, samples of {sample_batch}; write-ahead log {}; {}",
        shape.beams,
        shape.actions,
        bytes / insert_batch.max(1),
        crate::table::table_bytes(options.layout, options.config.capacity)
            .div_ceil(options.config.capacity.max(1)),
        wal.map_or_else(
            || "off".to_string(),
            |d| format!("on, in {} (acknowledged once synced)", d.display())
        ),
        escape_proto::security::describe()
    );
    escape_proto::service::runtime()?.block_on(async move {
        let core = ReplayCore::start(options)?;
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        // The process's TLS and token, if any (`escape --tls-cert ... --tls-ca ... bench replay`).
        let url = escape_proto::service::endpoint_url(&listener.local_addr()?.to_string());
        let shutdown = Shutdown::new();
        let server = tokio::spawn(crate::serve(Arc::clone(&core), listener, shutdown.clone()));
        let connect = || async {
            let ch = escape_proto::service::endpoint(&url)?.connect().await?;
            Ok::<_, anyhow::Error>(
                ReplayClient::new(escape_proto::service::authed(ch))
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
        };
        let syncs =
            |core: &ReplayCore| core.counters().iter().find(|c| c.0 == "wal_syncs").map_or(0.0, |c| c.1);
        for clients in [1usize, 4] {
            let start_inserted = core.info().inserted;
            let start_syncs = syncs(&core);
            let t = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let mut c = connect().await?;
                let batch = batch.clone();
                tasks.push(tokio::spawn(async move {
                    let (tx, rx) = tokio::sync::mpsc::channel(8);
                    let mut acks =
                        c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
                    let feeder = tokio::spawn(async move {
                        let mut seq = 0;
                        while t.elapsed().as_secs_f64() < seconds {
                            seq += 1;
                            if tx
                                .send(InsertRequest { seq, transitions: batch.clone(), ..Default::default() })
                                .await
                                .is_err()
                            {
                                break;
                            }
                        }
                    });
                    while let Some(a) = acks.next().await {
                        a?;
                    }
                    feeder.await?;
                    Ok::<_, anyhow::Error>(())
                }));
            }
            for task in tasks {
                task.await??;
            }
            let n = core.info().inserted - start_inserted;
            let dt = t.elapsed().as_secs_f64();
            let synced = syncs(&core) - start_syncs;
            println!(
                "insert, {clients} client(s): {:>9.0} transitions/s ({:.0} MB/s on the wire){}",
                n as f64 / dt,
                n as f64 * (bytes / insert_batch.max(1)) as f64 / dt / 1e6,
                if wal.is_some() {
                    format!(
                        ", {synced:.0} log syncs ({:.1} requests per sync)",
                        n as f64 / insert_batch.max(1) as f64 / synced.max(1.0)
                    )
                } else {
                    String::new()
                }
            );
        }
        for clients in [1usize, 2] {
            let t = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let mut c = connect().await?;
                tasks.push(tokio::spawn(async move {
                    let mut n = 0u64;
                    while t.elapsed().as_secs_f64() < seconds {
                        let b =
                            c.sample(SampleRequest { batch_size: sample_batch, timeout_ms: 1000 }).await?;
                        n += (b.into_inner().size == sample_batch) as u64;
                    }
                    Ok::<_, anyhow::Error>(n)
                }));
            }
            let mut n = 0;
            for task in tasks {
                n += task.await??;
            }
            println!(
                "sample, {clients} client(s): {:>9.0} batches of {sample_batch}/s",
                n as f64 / t.elapsed().as_secs_f64()
            );
        }
        // A learner also decodes each batch into floats: that cost, on one core.
        let mut c = connect().await?;
        let b = c.sample(SampleRequest { batch_size: sample_batch, timeout_ms: 1000 }).await?.into_inner();
        let t = Instant::now();
        let mut k = 0;
        while t.elapsed().as_secs_f64() < 1.0 {
            std::hint::black_box(crate::wire::batch(&b, shape.beams, shape.actions)?);
            k += 1;
        }
        println!("decode a sampled batch to floats: {:.3} ms", 1000.0 * t.elapsed().as_secs_f64() / k as f64);
        shutdown.trigger();
        server.await??;
        Ok(())
    })
}

/// The resident memory of this process (VmRSS), bytes; None off Linux.
fn resident_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kb| kb * 1024)
}

/// `escape bench replay --fill N`: the memory of a table holding `capacity` transitions
/// of `layout`, measured as the growth of this process's resident set while it fills. The
/// transitions are a training stream: 8 environments interleaved, episodes of 200 steps,
/// each observation distinct and the next one of step t the observation of step t+1 (so the
/// table shares them as it does in training); twice `capacity` of them, so that every ring
/// has wrapped and every page is touched.
pub fn memory(layout: crate::table::Layout, capacity: usize) -> anyhow::Result<()> {
    use crate::table::{Record, Sampler, Table};
    const ENVS: u64 = 8;
    const EPISODE: u64 = 200;
    let before = resident_bytes().context("reading /proc/self/status (VmRSS)")?;
    let t0 = Instant::now();
    let mut table = Table::new(layout, capacity, Sampler::Uniform);
    // The quantised scan as the wire carries it (2 bytes per beam), tagged by environment,
    // episode and step in its first 24 bytes.
    let scan = |e: u64, episode: u64, t: u64| -> Vec<u8> {
        let mut v: Vec<u8> = (0..2 * layout.beams).map(|i| (i * 131 % 251) as u8).collect();
        let tag = [e.to_le_bytes(), episode.to_le_bytes(), t.to_le_bytes()].concat();
        let n = tag.len().min(v.len());
        v[..n].copy_from_slice(&tag[..n]);
        v
    };
    let mask: Vec<u8> = (0..layout.actions).map(|i| (i * 7 % 251) as u8).collect();
    let target = [0.3f32, 1.0, 0.0, 1.0, 0.0];
    let (mut step, mut episode) = (vec![0u64; ENVS as usize], vec![0u64; ENVS as usize]);
    for i in 0..2 * capacity as u64 {
        let e = i % ENVS;
        let (t, ep) = (step[e as usize], episode[e as usize]);
        let (obs, next) = (scan(e, ep, t), scan(e, ep, t + 1));
        let end = (t + 1) % EPISODE == 0;
        table.push(&Record {
            lidar_q16: &obs,
            target: &target,
            mask_q8: &mask,
            action: (i % layout.actions as u64) as u8,
            reward: -0.01,
            terminated: end,
            next_lidar_q16: &next,
            next_target: &target,
            next_mask_q8: &mask,
            weights_version: 1,
            priority: 0.0,
        });
        // A new episode starts from an observation of its own.
        step[e as usize] = if end { 0 } else { t + 1 };
        episode[e as usize] += end as u64;
    }
    let after = resident_bytes().context("reading /proc/self/status (VmRSS)")?;
    let grown = after.saturating_sub(before);
    println!(
        "escape bench replay --fill {capacity}: {} beams, {} actions: {} bytes per transition in the table \
         ({} observations stored for {} transitions, {} evicted early); a full table of {} transitions grew \
         this process by {:.0} MB resident ({:.0} bytes per transition), filled in {:.1} s",
        layout.beams,
        layout.actions,
        table.record_bytes(),
        table.observations().0,
        table.inserted(),
        table.evicted_early(),
        table.len(),
        grown as f64 / 1e6,
        grown as f64 / capacity.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
