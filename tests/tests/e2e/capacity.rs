//! Coordinator capacity: how many 64×64-tile results per second it validates,
//! merges and commits durably, fed by many simulated workers over real gRPC.
//!
//! Ignored by default (it is a measurement, not a check); run with
//! `cargo test -p farm-tests --test e2e capacity:: -- --ignored --nocapture`.
//! `FARM_LOAD_WORKERS` (default 32) and `FARM_LOAD_RESULTS` (default 4000)
//! tune it.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Result;
use farm_core::ENCODED_PIXEL_BYTES;
use farm_proto::FarmClient;
use farm_proto::v1;
use farm_tests::InProcessCoordinator;
use serde_json::json;

/// A valid result for a 64×64 tile of `count` samples: every pixel holds
/// `count` samples of some non-negative radiance.
fn synthetic_sums(pixels: usize, count: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity(pixels * ENCODED_PIXEL_BYTES);
    for i in 0..pixels {
        let v = (i as i128 + 1) << 40;
        for c in 0..3 {
            out.extend_from_slice(&(v * (c + 1) * count as i128).to_le_bytes());
        }
        out.extend_from_slice(&(v * count as i128).to_le_bytes());
        out.extend_from_slice(&count.to_le_bytes());
    }
    out
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "load generator; run explicitly with --ignored --nocapture"]
async fn coordinator_capacity_for_64px_tile_results() -> Result<()> {
    let workers = env_usize("FARM_LOAD_WORKERS", 32);
    let target = env_usize("FARM_LOAD_RESULTS", 4000) as u64;
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.lease_timeout = Duration::from_secs(120);
    })
    .await?;
    let api = farm.api();
    // 16 × 16 tiles of 64², one sample per pass: 256 tasks per pass.
    let job = api
        .submit(&json!({
            "scene": "cornell-box", "width": 1024, "height": 1024,
            "spp": 256, "pass_spp": 1, "tile_size": 64,
        }))
        .await?;
    let id = job["id"].as_str().unwrap().to_string();
    let sums = Arc::new(synthetic_sums(64 * 64, 1));
    let done = Arc::new(AtomicU64::new(0));
    let started = Instant::now();
    let mut handles = Vec::new();
    for w in 0..workers {
        let (grpc, sums, done) = (farm.grpc.clone(), sums.clone(), done.clone());
        handles.push(tokio::spawn(async move {
            let mut client = FarmClient::connect(grpc)
                .await?
                .max_encoding_message_size(farm_proto::MAX_MESSAGE_BYTES);
            let me = client
                .register(v1::RegisterRequest {
                    name: format!("load-{w}"),
                    threads: 1,
                    version: "load".into(),
                    renderer: farm_core::RENDERER.into(),
                })
                .await?
                .into_inner()
                .worker_id;
            let mut latencies = Vec::new();
            while done.load(Ordering::Relaxed) < target {
                let Some(task) = client
                    .lease(v1::LeaseRequest {
                        worker_id: me.clone(),
                        wait_ms: 1000,
                    })
                    .await?
                    .into_inner()
                    .task
                else {
                    break;
                };
                let t = Instant::now();
                client
                    .submit_result(v1::ResultRequest {
                        worker_id: me.clone(),
                        lease_id: task.lease_id,
                        tile: task.tile,
                        samples: task.samples,
                        sums: sums.as_ref().clone(),
                        rays: 0,
                        render_ms: 0,
                        sums_encoding: v1::SumsEncoding::Fixed.into(),
                    })
                    .await?;
                latencies.push(t.elapsed());
                done.fetch_add(1, Ordering::Relaxed);
            }
            anyhow::Ok(latencies)
        }));
    }
    let mut latencies = Vec::new();
    for h in handles {
        latencies.extend(h.await??);
    }
    let elapsed = started.elapsed();
    let results = done.load(Ordering::Relaxed);
    latencies.sort();
    let pct = |p: f64| latencies[((latencies.len() - 1) as f64 * p) as usize];
    let batches = api.metric("farm_commit_batch_size_count").await?;
    let commit_s = api.metric("farm_commit_seconds_sum").await?;
    let fsync_s = api.metric("farm_commit_fsync_seconds_sum").await?;
    let job = api.job(&id).await?;
    println!(
        "capacity: {results} results of 64x64 tiles ({:.0} KiB each) from {workers} concurrent workers in {:.2} s = {:.0} results/s",
        (64 * 64 * ENCODED_PIXEL_BYTES) as f64 / 1024.0,
        elapsed.as_secs_f64(),
        results as f64 / elapsed.as_secs_f64()
    );
    println!(
        "  submit latency p50 {:?} p99 {:?}; {batches} commits (mean batch {:.1} results, mean commit {:.2} ms, committer busy {:.0} %)",
        pct(0.5),
        pct(0.99),
        results as f64 / batches.max(1.0),
        commit_s * 1000.0 / batches.max(1.0),
        100.0 * commit_s / elapsed.as_secs_f64()
    );
    println!(
        "  of the committer's time, redb commit (write-out + fsync) {:.0} %",
        100.0 * fsync_s / commit_s.max(1e-9)
    );
    println!(
        "  job: {} of {} tasks merged",
        job["tasks_done"], job["tasks_total"]
    );
    assert!(job["tasks_done"].as_u64().unwrap() >= results);
    farm.stop().await
}
