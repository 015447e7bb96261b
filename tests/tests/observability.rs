//! `/metrics`, `/readyz` and structured logs, end to end. The Prometheus
//! recorder is process-wide, so this file runs one coordinator at a time
//! (its tests hold a lock) and compares values before and after.

use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use farm_proto::{FarmClient, v1};
use farm_tests::{InProcessCoordinator, InProcessWorker, Render, metric_value, register_by_hand};
use serde_json::Value;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::sync::Mutex;

/// One coordinator at a time in this process: they share the recorder.
static ONE_FARM: Mutex<()> = Mutex::const_new(());

fn value(text: &str, series: &str) -> f64 {
    metric_value(text, series).unwrap_or(0.0)
}

#[tokio::test]
async fn metrics_follow_a_job_from_queued_to_done() -> Result<()> {
    let _one = ONE_FARM.lock().await;
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let before = api.metrics_text().await?;
    let render = Render::small();
    let id = api.submit_render(&render).await?;
    let tiles =
        (render.width / render.tile_size) as f64 * (render.height / render.tile_size) as f64;
    let tasks = tiles * (render.spp / render.pass_spp) as f64;
    let samples = (render.width * render.height * render.spp) as f64;

    // Queued, no worker yet: the whole job is waiting.
    let queued = api.metrics_text().await?;
    assert_eq!(value(&queued, "farm_queue_depth"), tasks);
    assert_eq!(value(&queued, "farm_queue_samples"), samples);
    assert_eq!(value(&queued, r#"farm_jobs{state="queued"}"#), 1.0);
    assert_eq!(value(&queued, r#"farm_jobs{state="done"}"#), 0.0);
    assert!(value(&queued, "farm_store_bytes") > 0.0);

    let worker = InProcessWorker::start(&farm.grpc, 2, "metrics-worker");
    api.wait_done(&id).await?;
    let done = api.metrics_text().await?;
    assert_eq!(value(&done, "farm_queue_depth"), 0.0);
    assert_eq!(value(&done, "farm_queue_samples"), 0.0);
    assert_eq!(value(&done, r#"farm_jobs{state="done"}"#), 1.0);
    assert_eq!(value(&done, r#"farm_jobs{state="queued"}"#), 0.0);
    let moved = |series: &str| value(&done, series) - value(&before, series);
    // A lease, and its result, may cover several tasks (passes of a tile).
    assert!(moved("farm_tasks_granted_total") >= tasks);
    assert!(moved("farm_leases_granted_total") >= moved("farm_results_merged_total"));
    assert_eq!(moved("farm_tasks_merged_total"), tasks);
    let results = moved("farm_results_merged_total");
    assert!(results >= 1.0 && results <= tasks, "{results} results");
    assert_eq!(moved("farm_samples_merged_total"), samples);
    assert_eq!(value(&done, "farm_workers"), 1.0);
    // Rates over the last seconds: the job just finished.
    assert!(value(&done, "farm_results_merged_per_second") > 0.0);
    assert!(
        value(
            &done,
            r#"farm_worker_samples_per_second{worker="metrics-worker"}"#
        ) > 0.0
    );
    assert!(value(&done, "farm_samples_per_second") > 0.0);
    // Request latencies, by route template.
    let submits = r#"farm_http_request_duration_seconds_count{method="POST",route="/api/v1/jobs",status="201"}"#;
    assert!(value(&done, submits) >= 1.0, "{done}");
    assert!(done.contains(r#"route="/api/v1/jobs/{id}""#));
    worker.stop().await?;
    farm.stop().await
}

#[tokio::test]
async fn a_silent_worker_is_forgotten_with_its_metric_series() -> Result<()> {
    let _one = ONE_FARM.lock().await;
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.lease_timeout = Duration::from_millis(200);
        c.scheduler.forget_workers_after = Duration::from_millis(600);
    })
    .await?;
    let api = farm.api();
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let gone = register_by_hand(&mut client, "autoscaled-7").await?;
    let series = r#"farm_worker_samples_per_second{worker="autoscaled-7"}"#;
    let text = api.metrics_text().await?;
    assert_eq!(metric_value(&text, series), Some(0.0), "{text}");
    assert_eq!(value(&text, "farm_workers"), 1.0);
    // A worker that keeps calling is kept meanwhile.
    let stays = register_by_hand(&mut client, "steady").await?;
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        client
            .heartbeat(v1::HeartbeatRequest {
                worker_id: stays.clone(),
                lease_ids: vec![],
            })
            .await?;
        let workers = api.workers().await?;
        let names: Vec<&str> = workers
            .as_array()
            .context("a list")?
            .iter()
            .filter_map(|w| w["name"].as_str())
            .collect();
        if names == ["steady"] {
            break;
        }
        if Instant::now() > deadline {
            bail!("the silent worker was not forgotten: {workers}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let text = api.metrics_text().await?;
    assert_eq!(metric_value(&text, series), None, "{text}");
    assert!(text.contains(r#"farm_worker_samples_per_second{worker="steady"} 0"#));
    assert_eq!(value(&text, "farm_workers"), 1.0);
    // Calling with the forgotten id is answered NotFound, which sends a
    // worker to register again.
    let status = client
        .lease(v1::LeaseRequest {
            worker_id: gone,
            wait_ms: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::NotFound);
    farm.stop().await
}

#[tokio::test]
async fn uploads_beyond_the_import_slots_get_503_and_the_running_import_is_counted() -> Result<()> {
    let _one = ONE_FARM.lock().await;
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.max_concurrent_imports = 1;
        c.scheduler.import_wait = Duration::from_millis(300);
    })
    .await?;
    let api = farm.api();
    let upload = |name: &str, bytes: Vec<u8>| {
        let request = api
            .client()
            .post(api.url(&format!("/api/v1/scenes?name={name}")))
            .body(bytes);
        async move {
            let r = request.send().await?;
            Ok::<_, anyhow::Error>((r.status().as_u16(), r.json::<Value>().await?))
        }
    };
    // A million triangles (a 708 × 708 vertex grid): an import that takes a while.
    let n = 708;
    let mut heavy = String::new();
    for y in 0..n {
        for x in 0..n {
            heavy += &format!("v {x} 0 {y}\n");
        }
    }
    for y in 0..n - 1 {
        for x in 0..n - 1 {
            let v = y * n + x + 1;
            heavy += &format!(
                "f {v} {} {}\nf {} {} {}\n",
                v + 1,
                v + n,
                v + 1,
                v + n + 1,
                v + n
            );
        }
    }
    let small = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".to_vec();
    let first = tokio::spawn(upload("heavy.obj", heavy.into_bytes()));
    let deadline = Instant::now() + Duration::from_secs(60);
    while value(&api.metrics_text().await?, "farm_scene_imports_running") < 1.0 {
        ensure!(
            !first.is_finished(),
            "the heavy import ended before it was seen running"
        );
        ensure!(Instant::now() < deadline, "the heavy import never started");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (status, body) = upload("small.obj", small.clone()).await?;
    assert_eq!(status, 503, "{body}");
    let message = body["error"].as_str().unwrap_or_default();
    assert!(message.contains("scene import"), "{message}");
    let (status, body) = first.await??;
    assert_eq!(status, 201, "{body}");
    assert_eq!(
        value(&api.metrics_text().await?, "farm_scene_imports_running"),
        0.0
    );
    let (status, body) = upload("small.obj", small).await?;
    assert_eq!(status, 201, "{body}");
    farm.stop().await
}

#[tokio::test]
async fn expired_leases_and_refused_results_are_counted() -> Result<()> {
    let _one = ONE_FARM.lock().await;
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.lease_timeout = Duration::from_millis(300);
    })
    .await?;
    let api = farm.api();
    let before = api.metrics_text().await?;
    api.submit_render(&Render::small()).await?;
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let worker_id = register_by_hand(&mut client, "silent").await?;
    let lease = |wait_ms| v1::LeaseRequest {
        worker_id: worker_id.clone(),
        wait_ms,
    };
    let task = client
        .lease(lease(1000))
        .await?
        .into_inner()
        .task
        .context("a task")?;
    // A result whose sums do not fit the tile is refused and counted.
    let refused = client
        .submit_result(v1::ResultRequest {
            worker_id: worker_id.clone(),
            lease_id: task.lease_id.clone(),
            tile: task.tile,
            samples: task.samples,
            sums: vec![0; 7],
            rays: 0,
            render_ms: 0,
            sums_encoding: v1::SumsEncoding::Fixed.into(),
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    // Another lease, then silence: no heartbeat, so it expires.
    client
        .lease(lease(1000))
        .await?
        .into_inner()
        .task
        .context("a task")?;
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let now = api.metrics_text().await?;
        let expired =
            value(&now, "farm_leases_expired_total") - value(&before, "farm_leases_expired_total");
        if expired >= 1.0 {
            let refused: f64 = now
                .lines()
                .filter(|l| l.starts_with("farm_results_refused_total{"))
                .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
                .sum::<f64>()
                - before
                    .lines()
                    .filter(|l| l.starts_with("farm_results_refused_total{"))
                    .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
                    .sum::<f64>();
            assert_eq!(refused, 1.0);
            break;
        }
        if Instant::now() > deadline {
            bail!("no lease expired within 30 s");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    farm.stop().await
}

#[tokio::test]
async fn readyz_reports_an_open_store() -> Result<()> {
    let _one = ONE_FARM.lock().await;
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let r = api.client().get(api.url("/readyz")).send().await?;
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await?["status"], "ready");
    farm.stop().await
}

#[tokio::test]
async fn json_logs_are_one_object_a_line() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_farm-test-coordinator"))
        .args([
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(dir.path())
        .env("FARM_LOG_FORMAT", "json")
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()?;
    let mut lines = BufReader::new(child.stderr.take().context("stderr")?).lines();
    let mut messages = Vec::new();
    while messages.len() < 2 {
        let line = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
            .await??
            .context("coordinator exited")?;
        let v: Value = serde_json::from_str(&line).with_context(|| format!("not JSON: {line}"))?;
        assert_eq!(v["level"], "INFO", "{v}");
        messages.push(
            v["fields"]["message"]
                .as_str()
                .unwrap_or_default()
                .to_string(),
        );
    }
    assert!(
        messages.iter().any(|m| m == "coordinator serving"),
        "{messages:?}"
    );
    child.kill().await?;
    Ok(())
}

#[tokio::test]
async fn help_names_every_option_with_its_environment_variable() -> Result<()> {
    for (bin, vars) in [
        (
            env!("CARGO_BIN_EXE_farm-test-coordinator"),
            &[
                "FARM_TOKENS_FILE",
                "FARM_TOKENS",
                "FARM_WORKER_TOKEN",
                "FARM_METRICS_TOKEN",
                "FARM_MAX_REQUEST_BYTES",
                "FARM_MAX_CONCURRENT_REQUESTS",
                "FARM_SUBMIT_RATE",
                "FARM_SUBMIT_BURST",
                "FARM_GRPC_MAX_MESSAGE_BYTES",
                "FARM_LOG_FORMAT",
            ][..],
        ),
        (
            env!("CARGO_BIN_EXE_farm-test-worker"),
            &[
                "FARM_WORKER_TOKEN",
                "FARM_GRPC_MAX_MESSAGE_BYTES",
                "FARM_LOG_FORMAT",
            ][..],
        ),
    ] {
        let out = std::process::Command::new(bin)
            .arg("--help")
            .env("FARM_WORKER_TOKEN", "worker-token-from-env")
            .output()?;
        let help = String::from_utf8(out.stdout)?;
        for var in vars {
            assert!(reads_env(&help, var), "{bin}: {var} missing");
        }
        // Secrets' values never show in --help.
        assert!(!help.contains("worker-token-from-env"));
    }
    Ok(())
}

/// Whether clap's `--help` lists `var` exactly (`[env: VAR=…]`, or
/// `[env: VAR]` for hidden values), not merely a longer name starting so.
fn reads_env(help: &str, var: &str) -> bool {
    help.contains(&format!("[env: {var}=")) || help.contains(&format!("[env: {var}]"))
}
