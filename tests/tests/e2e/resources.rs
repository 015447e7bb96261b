//! Memory and disk, exhausted on purpose against real coordinators: image
//! downloads hold a row of tiles, not the image, and stall nothing; a
//! finished job keeps no sums in memory; `--max-memory` refuses with 503 +
//! Retry-After instead of the OOM killer; a full store refuses new work
//! with 507, keeps serving what it has, loses no acknowledged result, and
//! carries on when space returns.
//!
//! Memory is measured from outside, on a coordinator process of its own
//! (`/proc/<pid>/status`: VmRSS, and VmHWM after resetting it through
//! `clear_refs`); the disk is "full" through RLIMIT_FSIZE, lowered and
//! raised on the running process with `prlimit --pid`.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use farm_tests::{
    Api, ChildProcess, InProcessCoordinator, InProcessWorker, JOB_TIMEOUT, Render,
    assert_same_image,
};
use serde_json::{Value, json};

const COORDINATOR: &str = env!("CARGO_BIN_EXE_farm-test-coordinator");

/// The large job of the memory tests: 2048² pixels at 1 spp with direct
/// lighting, rendered in seconds, whose sums take 80 bytes a pixel (755 MB)
/// wherever they are held whole.
const SIDE: u64 = 2048;
const SUMS_BYTES: u64 = SIDE * SIDE * 80;

fn large_job() -> Value {
    json!({
        "scene": "cornell-box",
        "width": SIDE,
        "height": SIDE,
        "spp": 1,
        "pass_spp": 1,
        "tile_size": 64,
        "max_depth": 1,
        "integrator": "direct",
    })
}

/// A `/proc/<pid>/status` field in bytes (`VmRSS`, `VmHWM`).
fn status_bytes(pid: u32, field: &str) -> Result<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kib: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .with_context(|| format!("no {field} in /proc/{pid}/status"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()?;
    Ok(kib * 1024)
}

/// Resets the process's peak RSS (VmHWM) to its current RSS.
fn reset_peak(pid: u32) -> Result<()> {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5")
        .with_context(|| format!("resetting the peak RSS of {pid}"))
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1 << 20) as f64
}

async fn download(api: &Api, id: &str) -> Result<Vec<u8>> {
    let r = api
        .client()
        .get(api.url(&format!("/api/v1/jobs/{id}/image.exr")))
        .timeout(Duration::from_secs(300))
        .send()
        .await?;
    ensure!(r.status() == 200, "download: {}", r.status());
    Ok(r.bytes().await?.to_vec())
}

/// The longest answer of `path` polled back to back until `until` is done.
async fn slowest_answer(
    api: &Api,
    path: &str,
    until: &tokio::sync::watch::Receiver<bool>,
) -> Result<Duration> {
    let mut slowest = Duration::ZERO;
    while !*until.borrow() {
        let t = Instant::now();
        let r = api.client().get(api.url(path)).send().await?;
        ensure!(r.status() == 200, "{path}: {}", r.status());
        r.bytes().await?;
        slowest = slowest.max(t.elapsed());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    Ok(slowest)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_job_keeps_no_image_in_memory_and_its_downloads_hold_a_row_of_tiles() -> Result<()>
{
    let dir = tempfile::tempdir()?;
    let coordinator = ChildProcess::coordinator(
        COORDINATOR,
        &[
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
            "--data-dir",
            dir.path().to_str().unwrap(),
            "--local-workers",
            "1",
        ],
    )
    .await?;
    let pid = coordinator.child.id().context("coordinator pid")?;
    let api = Api::new(&coordinator.http);
    let before = status_bytes(pid, "VmRSS")?;
    let id = api.submit(&large_job()).await?["id"]
        .as_str()
        .context("job id")?
        .to_string();
    api.wait_done(&id).await?;

    // 1. Done, the job holds its record and per-tile figures, not its sums.
    let resident = status_bytes(pid, "VmRSS")?.saturating_sub(before);
    eprintln!(
        "resident after the job: +{:.0} MiB (its sums: {:.0} MiB)",
        mib(resident),
        mib(SUMS_BYTES)
    );
    assert!(
        resident < SUMS_BYTES / 3,
        "a finished job keeps its sums in memory: RSS grew {:.0} MiB for sums of {:.0} MiB",
        mib(resident),
        mib(SUMS_BYTES)
    );

    // 2. One download's peak is a row of tiles and the blocks being
    //    compressed, not the image.
    reset_peak(pid)?;
    let base = status_bytes(pid, "VmRSS")?;
    let exr = download(&api, &id).await?;
    let peak = status_bytes(pid, "VmHWM")?.saturating_sub(base);
    eprintln!(
        "peak during a download: +{:.0} MiB (the image's sums: {:.0} MiB)",
        mib(peak),
        mib(SUMS_BYTES)
    );
    let image = farm_core::output::exr::decode(&exr)?;
    assert_eq!((image.width, image.height), (SIDE as usize, SIDE as usize));
    assert_eq!(image.attributes["spp"], "1");
    assert!(
        peak < 160 << 20,
        "a download held {:.0} MiB at its peak: more than a row of tiles",
        mib(peak)
    );

    // 3. Parallel downloads leave the API answering: nothing is encoded
    //    under the scheduler's lock or on the runtime's threads.
    let (done_tx, done_rx) = tokio::sync::watch::channel(false);
    let downloads: Vec<_> = (0..3)
        .map(|_| {
            let (api, id) = (api.clone(), id.clone());
            tokio::spawn(async move {
                // Until the bytes start: the first encoding pass and the
                // snapshot, where the old code held the lock.
                let r = api
                    .client()
                    .get(api.url(&format!("/api/v1/jobs/{id}/image.exr")))
                    .timeout(Duration::from_secs(300))
                    .send()
                    .await?;
                ensure!(r.status() == 200, "download: {}", r.status());
                let mut r = r;
                r.chunk().await?;
                Ok::<_, anyhow::Error>(())
            })
        })
        .collect();
    let health = {
        let (api, rx) = (api.clone(), done_rx.clone());
        tokio::spawn(async move { slowest_answer(&api, "/healthz", &rx).await })
    };
    let jobs = {
        let (api, rx) = (api.clone(), done_rx.clone());
        tokio::spawn(async move { slowest_answer(&api, "/api/v1/jobs", &rx).await })
    };
    for d in downloads {
        d.await??;
    }
    done_tx.send(true)?;
    let (health, jobs) = (health.await??, jobs.await??);
    eprintln!("slowest answers during 3 downloads: /healthz {health:?}, GET /jobs {jobs:?}");
    assert!(
        health < Duration::from_millis(750) && jobs < Duration::from_millis(750),
        "downloads stalled the API: /healthz {health:?}, GET /jobs {jobs:?}"
    );
    coordinator.kill().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_the_memory_budget_a_download_gets_503_and_retry_after_until_memory_frees()
-> Result<()> {
    // 2048² in 64-pixel tiles: its EXR (tens of MB) cannot hide in the
    // sockets' buffers, so a client that does not read keeps its encode
    // waiting. The budget holds one encode (and the job's merges), not two.
    let one = farm_coordinator::images::encode_estimate(2048, 64);
    let farm = InProcessCoordinator::start(|c| c.scheduler.max_memory = one * 3 / 2).await?;
    let api = farm.api();
    let worker = InProcessWorker::start(&farm.grpc, 2, "w");
    let mut job = large_job();
    job["width"] = json!(2048);
    job["height"] = json!(2048);
    let id = api.submit(&job).await?["id"]
        .as_str()
        .context("job id")?
        .to_string();
    api.wait_done(&id).await?;
    let url = api.url(&format!("/api/v1/jobs/{id}/image.exr"));
    // Downloads are bounded by how long a read waits, not by a total time:
    // the held one stays unread on purpose while the others are made.
    let downloads = reqwest::Client::builder()
        .read_timeout(Duration::from_secs(120))
        .build()?;

    // A client that does not read: its encode waits, holding its memory.
    let mut held = downloads.get(&url).send().await?;
    assert_eq!(held.status(), 200);
    let refused = downloads.get(&url).send().await?;
    assert_eq!(
        refused.status(),
        503,
        "a second encode does not fit the budget"
    );
    let retry_after: u64 = refused
        .headers()
        .get("retry-after")
        .context("503 without Retry-After")?
        .to_str()?
        .parse()?;
    assert!(
        (1..=60).contains(&retry_after),
        "Retry-After: {retry_after}"
    );
    let body: Value = refused.json().await?;
    let message = body["error"].as_str().context("JSON error")?;
    assert!(message.contains("--max-memory"), "{message}");
    assert!(
        api.metric("farm_memory_refused_total").await? >= 1.0,
        "the refusal is counted"
    );

    // The held download completes; its memory is given back and the next
    // download succeeds.
    let mut bytes = Vec::new();
    while let Some(piece) = held.chunk().await? {
        bytes.extend_from_slice(&piece);
    }
    farm_core::output::exr::decode(&bytes)?;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let r = downloads.get(&url).send().await?;
        if r.status() == 200 {
            assert_eq!(r.bytes().await?, bytes, "the same image, the same bytes");
            break;
        }
        ensure!(r.status() == 503, "unexpected {}", r.status());
        ensure!(Instant::now() < deadline, "memory never freed");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    worker.stop().await?;
    farm.stop().await
}

/// Sets the running process's soft file-size limit (the hard one stays, so
/// that raising it back needs no privilege).
fn set_file_size_limit(pid: u32, limit: &str) -> Result<()> {
    let out = std::process::Command::new("prlimit")
        .args(["--pid", &pid.to_string(), &format!("--fsize={limit}:")])
        .output()
        .context("running prlimit")?;
    if !out.status.success() {
        bail!("prlimit: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

fn file_size(path: &Path) -> Result<u64> {
    Ok(std::fs::metadata(path)?.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_store_refuses_new_work_serves_what_it_has_and_loses_no_result() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut coordinator = ChildProcess::coordinator(
        COORDINATOR,
        &[
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
            "--data-dir",
            dir.path().to_str().unwrap(),
        ],
    )
    .await?;
    let pid = coordinator.child.id().context("coordinator pid")?;
    let api = Api::new(&coordinator.http);

    // A finished job to keep serving, and a queued one to finish later.
    let small = Render::small();
    let done_id = api.submit_render(&small).await?;
    let worker = InProcessWorker::start(&coordinator.grpc, 2, "before");
    api.wait_done(&done_id).await?;
    worker.stop().await?;
    let mut large = Render::small();
    (large.width, large.height, large.tile_size) = (384, 384, 64);
    (large.spp, large.pass_spp, large.max_depth) = (4, 1, 2);
    let queued_id = api.submit_render(&large).await?;
    let (small_local, large_local) = (small.local_exr().await?, large.local_exr().await?);

    // The disk is full: the store file may not grow.
    let store = dir.path().join("farm.redb");
    let cap = file_size(&store)? + (64 << 10);
    set_file_size_limit(pid, &cap.to_string())?;
    let worker = InProcessWorker::start(&coordinator.grpc, 2, "during");
    let deadline = Instant::now() + JOB_TIMEOUT;
    while api.metric("farm_store_full_total").await? < 1.0 {
        ensure!(Instant::now() < deadline, "no write ever failed");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    ensure!(file_size(&store)? <= cap, "the store outgrew its limit");
    let stuck = api.job(&queued_id).await?;
    assert_ne!(stuck["state"], "done", "{stuck}");

    // New work is refused with 507 and a message that says why ...
    let refused = api
        .client()
        .post(api.url("/api/v1/jobs"))
        .json(&small.job_body())
        .send()
        .await?;
    assert_eq!(refused.status(), 507, "a new job on a full store");
    let body: Value = refused.json().await?;
    let message = body["error"].as_str().context("JSON error")?;
    assert!(message.contains("store is full"), "{message}");
    // ... what is stored is still served, bit for bit ...
    assert_eq!(api.job(&done_id).await?["state"], "done");
    let listed = api.client().get(api.url("/api/v1/jobs")).send().await?;
    assert_eq!(listed.status(), 200);
    assert_same_image(&api.exr(&done_id).await?, &small_local)?;
    // ... and the coordinator survived SIGXFSZ.
    assert!(
        coordinator.child.try_wait()?.is_none(),
        "the coordinator died"
    );

    // Space returns: the refused results are delivered again and the job
    // finishes with every sample, the local render's bits.
    set_file_size_limit(pid, "unlimited")?;
    let done = api.wait_done(&queued_id).await?;
    assert_eq!(done["spp_reached"], 4);
    assert_same_image(&api.exr(&queued_id).await?, &large_local)?;
    let accepted = api
        .client()
        .post(api.url("/api/v1/jobs"))
        .json(&small.job_body())
        .send()
        .await?;
    assert_eq!(accepted.status(), 201, "new work once space is back");
    worker.stop().await?;
    coordinator.kill().await
}
