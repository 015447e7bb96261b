//! The farm's determinism and scheduling contracts, end to end: an
//! in-process coordinator and in-process workers talking real gRPC and HTTP
//! over loopback sockets.

use std::time::Duration;

use anyhow::Result;
use farm_tests::{InProcessCoordinator, InProcessWorker, Render, assert_same_image};
use serde_json::json;

/// Waits for an audit (a second worker re-rendering a merged result) to
/// match, and asserts that none mismatched.
async fn assert_an_audit_matched_and_none_mismatched(api: &farm_tests::Api) -> Result<()> {
    let deadline = std::time::Instant::now() + farm_tests::JOB_TIMEOUT;
    while api.metric("farm_audits_total{outcome=\"match\"}").await? < 1.0 {
        assert!(std::time::Instant::now() < deadline, "no audit completed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        api.metric("farm_audits_total{outcome=\"mismatch\"}")
            .await?,
        0.0
    );
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn farm_render_with_two_workers_equals_local_render_bit_for_bit() -> Result<()> {
    // Every result is also audited: re-rendered by the other worker when it
    // is idle, which must give the same bits.
    let farm = InProcessCoordinator::start(|c| c.scheduler.audit_fraction = 1.0).await?;
    let w1 = InProcessWorker::start(&farm.grpc, 1, "w1");
    let w2 = InProcessWorker::start(&farm.grpc, 1, "w2");
    let api = farm.api();
    api.wait_workers(2).await?;
    let render = Render::small();
    let job = api.submit(&render.job_body()).await?;
    let id = job["id"].as_str().unwrap().to_string();
    let local = render.local_exr().await?;
    let done = api.wait_done(&id).await?;
    assert_eq!(done["spp_reached"], render.spp);
    assert_eq!(done["tasks_done"], done["tasks_total"]);
    let (created, started, finished) = (
        done["created_at_ms"].as_u64().unwrap(),
        done["started_at_ms"].as_u64().unwrap(),
        done["finished_at_ms"].as_u64().unwrap(),
    );
    assert!(created <= started && started <= finished, "{done}");
    // Both workers took part.
    let workers = api.workers().await?;
    let busy = workers
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["tasks_done"].as_u64().unwrap_or(0) > 0)
        .count();
    assert_eq!(busy, 2, "both workers rendered tasks: {workers}");
    assert_same_image(&api.exr(&id).await?, &local)?;
    assert_an_audit_matched_and_none_mismatched(&api).await?;
    w1.stop().await?;
    w2.stop().await?;
    farm.stop().await
}

/// A lease covers several passes of a tile once its worker has a rate
/// (`SchedulerConfig::lease_target`): one result for all of them. The
/// sums are exact integers, so the image is still the local render's, bit
/// for bit, and every such result audited by the other worker matches.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_of_several_passes_give_the_local_render_bit_for_bit() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| c.scheduler.audit_fraction = 1.0).await?;
    let w1 = InProcessWorker::start(&farm.grpc, 1, "w1");
    let w2 = InProcessWorker::start(&farm.grpc, 1, "w2");
    let api = farm.api();
    api.wait_workers(2).await?;
    // Four tiles of 64 one-sample passes each.
    let render = Render {
        width: 32,
        height: 32,
        spp: 64,
        pass_spp: 1,
        tile_size: 16,
        ..Render::small()
    };
    let job = api.submit(&render.job_body()).await?;
    let id = job["id"].as_str().unwrap().to_string();
    let local = render.local_exr().await?;
    let done = api.wait_done(&id).await?;
    assert_eq!(done["tasks_done"], 256);
    let (leases, passes) = (
        api.metric("farm_lease_passes_count").await?,
        api.metric("farm_lease_passes_sum").await?,
    );
    assert!(
        passes >= 256.0 && leases < passes / 2.0,
        "{passes} passes in {leases} leases"
    );
    assert_same_image(&api.exr(&id).await?, &local)?;
    assert_an_audit_matched_and_none_mismatched(&api).await?;
    w1.stop().await?;
    w2.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn extending_64_by_64_equals_128_bit_for_bit() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    let api = farm.api();
    let mut base = Render::small();
    base.width = 16;
    base.height = 16;
    base.tile_size = 8;
    base.pass_spp = 16;

    let mut r64 = base.clone();
    r64.spp = 64;
    let extended = api.submit_render(&r64).await?;
    api.wait_done(&extended).await?;
    let after = api.extend(&extended, &json!({ "add_spp": 64 })).await?;
    assert_eq!(after["spp"], 128);
    let done = api.wait_done(&extended).await?;
    assert_eq!(done["spp_reached"], 128);

    let mut r128 = base.clone();
    r128.spp = 128;
    let direct = api.submit_render(&r128).await?;
    api.wait_done(&direct).await?;
    assert_same_image(&api.exr(&extended).await?, &api.exr(&direct).await?)?;

    // Off the pass grid too: 40 (passes of 16, the last one 8) extended to
    // 64 by total equals 64 from the start, because sums are exact integers.
    let mut r40 = base.clone();
    r40.spp = 40;
    let off_grid = api.submit_render(&r40).await?;
    api.wait_done(&off_grid).await?;
    api.extend(&off_grid, &json!({ "spp": 64 })).await?;
    api.wait_done(&off_grid).await?;
    let direct64 = api.submit_render(&r64).await?;
    api.wait_done(&direct64).await?;
    assert_same_image(&api.exr(&off_grid).await?, &api.exr(&direct64).await?)?;
    assert_same_image(&api.exr(&direct64).await?, &r64.local_exr().await?)?;

    worker.stop().await?;
    farm.stop().await
}

fn state(j: &serde_json::Value) -> String {
    j["state"].as_str().unwrap_or("").to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn higher_priority_finishes_first_and_equal_priorities_share_workers() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    // Eight tasks of 32² × 16 samples each: long enough that the poll below
    // sees the low-priority job still running when the high one is done.
    let mut r = Render::small();
    r.width = 64;
    r.height = 64;
    r.tile_size = 32;
    r.spp = 32;
    r.pass_spp = 16;
    // Submitted before any worker exists, the low-priority job first.
    let mut low = r.job_body();
    low["priority"] = json!(0);
    let mut high = r.job_body();
    high["priority"] = json!(5);
    let low = api.submit(&low).await?["id"].as_str().unwrap().to_string();
    let high = api.submit(&high).await?["id"].as_str().unwrap().to_string();
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    let high_done = api.wait_done(&high).await?;
    let low_then = api.job(&low).await?;
    assert!(
        low_then["tasks_done"].as_u64().unwrap() < low_then["tasks_total"].as_u64().unwrap(),
        "the low-priority job must still be running when the high one is done: {low_then}"
    );
    let low_done = api.wait_done(&low).await?;
    assert!(high_done["finished_at_ms"].as_u64() < low_done["finished_at_ms"].as_u64());

    // Equal priorities: neither waits for the other. When the first is done
    // the second has most of its tasks done too (strict FIFO would leave it
    // at zero).
    let a = api.submit_render(&r).await?;
    let b = api.submit_render(&r).await?;
    let deadline = std::time::Instant::now() + farm_tests::JOB_TIMEOUT;
    let (first, other) = loop {
        let (ja, jb) = (api.job(&a).await?, api.job(&b).await?);
        if state(&ja) == "done" {
            break (ja, jb);
        }
        if state(&jb) == "done" {
            break (jb, ja);
        }
        assert!(std::time::Instant::now() < deadline, "jobs did not finish");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let progress = other["progress"].as_f64().unwrap();
    assert!(
        progress >= 0.5,
        "equal-priority jobs share the worker: when {} finished, {} was at {progress}",
        first["id"],
        other["id"]
    );
    worker.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploaded_scene_renders_by_hash_with_the_builtin_bits() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let bytes = farm_core::scene::SceneDesc::builtin("cornell-box")
        .unwrap()
        .to_json();
    let r = api
        .client()
        .post(api.url("/api/v1/scenes"))
        .body(bytes.clone())
        .send()
        .await?;
    assert_eq!(r.status().as_u16(), 201);
    let hash = r.json::<serde_json::Value>().await?["hash"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(hash, farm_core::scene::content_hash(&bytes));
    let stored = api
        .client()
        .get(api.url(&format!("/api/v1/scenes/{hash}")))
        .send()
        .await?
        .bytes()
        .await?;
    assert_eq!(stored.as_ref(), bytes.as_slice());

    let mut render = Render::small();
    render.width = 16;
    render.height = 16;
    let mut body = render.job_body();
    body["scene"] = json!(hash);
    let id = api.submit(&body).await?["id"].as_str().unwrap().to_string();
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    api.wait_done(&id).await?;
    assert_same_image(&api.exr(&id).await?, &render.local_exr().await?)?;
    worker.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn event_stream_reports_progress_until_done() -> Result<()> {
    use futures_util::StreamExt;
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let mut render = Render::small();
    render.spp = 16;
    let id = api.submit_render(&render).await?;
    let response = api
        .client()
        .get(api.url(&format!("/api/v1/jobs/{id}/events")))
        .send()
        .await?;
    assert_eq!(
        response.headers()["content-type"].to_str()?,
        "text/event-stream"
    );
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    let mut stream = response.bytes_stream();
    let mut text = String::new();
    let deadline = tokio::time::Instant::now() + farm_tests::JOB_TIMEOUT;
    while !text.contains("event: done") {
        let chunk = tokio::time::timeout_at(deadline, stream.next())
            .await?
            .expect("stream ends only after the done event")?;
        text.push_str(std::str::from_utf8(&chunk)?);
    }
    // Progress is reported along the way, ending with the finished job.
    let progress: Vec<f64> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .filter_map(|d| serde_json::from_str::<serde_json::Value>(d).ok())
        .filter_map(|v| v["progress"].as_f64())
        .collect();
    assert!(progress.len() >= 2, "{text}");
    assert!(progress.windows(2).all(|w| w[0] <= w[1]), "{progress:?}");
    assert_eq!(*progress.last().unwrap(), 1.0);
    worker.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn extending_to_a_noise_target_adds_passes_only_to_noisy_tiles() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    let api = farm.api();
    let mut render = Render::small();
    render.spp = 16;
    render.pass_spp = 8;
    let id = api.submit_render(&render).await?;
    let before = api.wait_done(&id).await?;
    let noise = before["noise"].as_f64().unwrap();
    assert!(noise > 0.0);
    // The job's mean: some tiles are above it, some below.
    let after = api.extend(&id, &json!({ "noise": noise })).await?;
    assert_eq!(after["noise_target"].as_f64(), Some(noise));
    assert!(after["spp"].as_u64().unwrap() > 16, "{after}");
    let done = api.wait_done(&id).await?;
    assert_eq!(
        done["spp_reached"], 16,
        "quiet tiles got no more samples: {done}"
    );
    assert!(done["noise"].as_f64().unwrap() < noise, "{done}");
    // Per tile the sample counts are uniform; quiet tiles stayed at 16.
    let exr = farm_core::output::exr::decode(&api.exr(&id).await?)?;
    let samples = exr.samples.expect("sample-count layer");
    let mut per_tile = std::collections::BTreeMap::new();
    for y in 0..32usize {
        for x in 0..32usize {
            per_tile
                .entry((x / 16, y / 16))
                .or_insert_with(std::collections::BTreeSet::new)
                .insert(samples[y * 32 + x] as u32);
        }
    }
    assert!(per_tile.values().all(|s| s.len() == 1), "{per_tile:?}");
    let counts: std::collections::BTreeSet<u32> = per_tile
        .values()
        .map(|s| *s.iter().next().unwrap())
        .collect();
    assert!(counts.contains(&16) && counts.len() >= 2, "{counts:?}");
    // Asking for a level every tile already meets is refused.
    let r = api
        .client()
        .post(api.url(&format!("/api/v1/jobs/{id}/extend")))
        .json(&json!({ "noise": 1000.0 }))
        .send()
        .await?;
    assert_eq!(r.status().as_u16(), 422);
    worker.stop().await?;
    farm.stop().await
}
