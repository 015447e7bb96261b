//! What the coordinator refuses: malformed worker results over gRPC and bad
//! REST requests, each with a precise status, without harming anything else.

use anyhow::Result;
use farm_core::{ENCODED_PIXEL_BYTES, TileRect, TileSums};
use farm_proto::FarmClient;
use farm_proto::v1;
use farm_tests::{InProcessCoordinator, InProcessWorker, Render, register_by_hand};
use serde_json::{Value, json};
use tonic::Code;

async fn lease(
    client: &mut FarmClient<tonic::transport::Channel>,
    worker: &str,
) -> Result<v1::Task> {
    let r = client
        .lease(v1::LeaseRequest {
            worker_id: worker.to_string(),
            wait_ms: 5000,
        })
        .await?
        .into_inner();
    r.task.ok_or_else(|| anyhow::anyhow!("no task"))
}

fn result_for(worker: &str, task: &v1::Task, sums: Vec<u8>) -> v1::ResultRequest {
    v1::ResultRequest {
        worker_id: worker.to_string(),
        lease_id: task.lease_id.clone(),
        tile: task.tile,
        samples: task.samples,
        sums,
        rays: 0,
        render_ms: 0,
        sums_encoding: v1::SumsEncoding::Fixed.into(),
    }
}

fn assert_refused(
    r: Result<tonic::Response<v1::ResultResponse>, tonic::Status>,
    code: Code,
    needle: &str,
) {
    match r {
        Ok(_) => panic!("result accepted, expected {code:?} mentioning {needle:?}"),
        Err(s) => {
            assert_eq!(s.code(), code, "status {s:?}");
            assert!(
                s.message().contains(needle),
                "message {:?} should mention {needle:?}",
                s.message()
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_results_are_refused_with_precise_status_and_strikes() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| c.scheduler.strike_limit = 7).await?;
    let api = farm.api();
    let mut render = Render::small();
    render.width = 16;
    render.height = 16;
    render.tile_size = 8;
    render.spp = 8;
    let id = api.submit_render(&render).await?;

    // A hand-driven worker: the real protocol over a real socket.
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let me = register_by_hand(&mut client, "rogue").await?;
    let task = lease(&mut client, &me).await?;
    let t = task.tile.unwrap();
    let rect = TileRect::new(t.x, t.y, t.width, t.height).unwrap();
    let right_size = rect.pixel_count() * ENCODED_PIXEL_BYTES;

    // 1. Wrong-size buffer.
    assert_refused(
        client
            .submit_result(result_for(&me, &task, vec![0; right_size - 1]))
            .await,
        Code::InvalidArgument,
        "bytes",
    );
    // 2. "NaN" values. Sums are fixed-point integers on the wire (see
    // farm_core::accum), so a NaN or infinity cannot be encoded at all; the
    // garbage a broken worker can send is negative sums (sign bit set),
    // which decoding refuses...
    let mut garbage = TileSums::new(rect).encode();
    garbage[15] = 0x80;
    assert_refused(
        client.submit_result(result_for(&me, &task, garbage)).await,
        Code::InvalidArgument,
        "negative",
    );
    // ...or non-negative sums with the wrong sample counts.
    assert_refused(
        client
            .submit_result(result_for(&me, &task, TileSums::new(rect).encode()))
            .await,
        Code::InvalidArgument,
        "samples",
    );
    // 3. A sample range it was not leased.
    let mut wrong_range = result_for(&me, &task, vec![0; right_size]);
    wrong_range.samples = Some(v1::SampleRange {
        first: 1000,
        count: task.samples.unwrap().count,
    });
    assert_refused(
        client.submit_result(wrong_range).await,
        Code::InvalidArgument,
        "was not leased",
    );
    // A tile it was not leased.
    let mut wrong_tile = result_for(&me, &task, vec![0; right_size]);
    wrong_tile.tile = Some(v1::Rect { x: t.x + 1, ..t });
    assert_refused(
        client.submit_result(wrong_tile).await,
        Code::InvalidArgument,
        "does not match",
    );
    // 4. A stale lease: given up by this worker, then submitted anyway.
    client
        .report_failure(v1::FailureRequest {
            worker_id: me.clone(),
            lease_id: task.lease_id.clone(),
            kind: v1::FailureKind::Abandoned as i32,
            message: "test".into(),
        })
        .await?;
    assert_refused(
        client
            .submit_result(result_for(&me, &task, vec![0; right_size]))
            .await,
        Code::FailedPrecondition,
        "released",
    );
    // A lease that was never issued (or by an earlier coordinator run).
    let mut forged = result_for(&me, &task, vec![0; right_size]);
    forged.lease_id = "deadbeef-1".into();
    assert_refused(
        client.submit_result(forged).await,
        Code::NotFound,
        "unknown lease",
    );

    // Nothing was merged; six strikes were counted.
    let job = api.job(&id).await?;
    assert_eq!(job["tasks_done"], 0, "{job}");
    let workers = api.workers().await?;
    let rogue = workers
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["id"] == me.as_str())
        .unwrap();
    assert_eq!(rogue["strikes"], 6, "{rogue}");
    assert!(api.metric("farm_results_refused_total").await? >= 7.0);

    // The seventh strike quarantines it: no more work.
    let task = lease(&mut client, &me).await?;
    assert_refused(
        client
            .submit_result(result_for(&me, &task, vec![1, 2, 3]))
            .await,
        Code::InvalidArgument,
        "bytes",
    );
    let refused = client
        .lease(v1::LeaseRequest {
            worker_id: me.clone(),
            wait_ms: 100,
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::PermissionDenied, "{refused:?}");
    let workers = api.workers().await?;
    let rogue = workers
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["id"] == me.as_str())
        .unwrap();
    assert_eq!(rogue["state"], "quarantined");

    // An honest worker still completes the job, with the local render's bits.
    let honest = InProcessWorker::start(&farm.grpc, 2, "honest");
    api.wait_done(&id).await?;
    farm_tests::assert_same_image(&api.exr(&id).await?, &render.local_exr().await?)?;
    honest.stop().await?;
    farm.stop().await
}

/// POSTs a `declared`-byte JSON body while reading the answer: the
/// coordinator answers 413 as soon as the body passes its limit and stops
/// reading, so the rest of the write may fail (ignored) but the answer
/// arrives. Returns its status and body.
async fn oversized_post(base: &str, path: &str, declared: usize) -> Result<(u16, String)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = base.trim_start_matches("http://");
    let socket = tokio::net::TcpStream::connect(addr).await?;
    let (mut rx, mut tx) = socket.into_split();
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {declared}\r\nConnection: close\r\n\r\n"
    );
    let writer = tokio::spawn(async move {
        let _ = tx.write_all(head.as_bytes()).await;
        let _ = tx.write_all(&vec![b' '; declared]).await;
        let _ = tx.shutdown().await;
    });
    let mut answer = Vec::new();
    let mut buf = [0u8; 4096];
    let read = async {
        loop {
            let n = rx.read(&mut buf).await?;
            answer.extend_from_slice(&buf[..n]);
            let text = String::from_utf8_lossy(&answer);
            if n == 0 || (text.contains("\r\n\r\n") && text.trim_end().ends_with('}')) {
                return anyhow::Ok(());
            }
        }
    };
    tokio::time::timeout(std::time::Duration::from_secs(30), read).await??;
    writer.abort();
    let text = String::from_utf8_lossy(&answer).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("").to_string();
    Ok((status, body))
}

/// Sends a request and checks the status and that the body is a JSON error
/// with a message.
async fn expect_error(req: reqwest::RequestBuilder, status: u16) -> Result<String> {
    let r = req.send().await?;
    let got = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let text = r.text().await?;
    assert_eq!(got, status, "body: {text}");
    assert!(
        ct.starts_with("application/json"),
        "content type {ct} for {text}"
    );
    let v: Value = serde_json::from_str(&text)?;
    let msg = v["error"].as_str().unwrap_or("").to_string();
    assert!(!msg.is_empty(), "error message in {text}");
    Ok(msg)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_rest_input_gets_its_status_and_a_json_error() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.max_scene_bytes = 64 * 1024;
        c.scheduler.limits.max_spp = 4096;
    })
    .await?;
    let api = farm.api();
    let http = api.client().clone();
    let job_url = api.url("/api/v1/jobs");
    let good = Render::small().job_body();
    let with = |k: &str, v: Value| {
        let mut b = good.clone();
        b[k] = v;
        b
    };

    // Unknown job or scene: 404.
    let m = expect_error(http.get(api.url("/api/v1/jobs/999")), 404).await?;
    assert!(m.contains("999"), "{m}");
    expect_error(http.get(api.url("/api/v1/jobs/not-a-number")), 404).await?;
    expect_error(http.get(api.url("/api/v1/jobs/999/image.exr")), 404).await?;
    expect_error(http.get(api.url("/api/v1/jobs/999/image.png")), 404).await?;
    expect_error(http.get(api.url("/api/v1/jobs/999/events")), 404).await?;
    expect_error(http.post(api.url("/api/v1/jobs/999/cancel")), 404).await?;
    expect_error(http.delete(api.url("/api/v1/jobs/999")), 404).await?;
    expect_error(
        http.post(api.url("/api/v1/jobs/999/extend"))
            .json(&json!({"add_spp": 8})),
        404,
    )
    .await?;
    expect_error(
        http.get(api.url(&format!("/api/v1/scenes/{}", "0".repeat(64)))),
        404,
    )
    .await?;
    let m = expect_error(
        http.post(&job_url)
            .json(&with("scene", json!("no-such-scene"))),
        404,
    )
    .await?;
    assert!(m.contains("POST /api/v1/scenes"), "{m}");
    expect_error(http.get(api.url("/api/v1/no-such-endpoint")), 404).await?;
    expect_error(http.put(api.url("/api/v1/jobs")), 405).await?;

    // Zero or absurd sizes and spp, unknown integrator: 422.
    for (field, value, needle) in [
        ("width", json!(0), "width"),
        ("height", json!(0), "height"),
        ("width", json!(1_000_000), "width"),
        ("width", json!(1u64 << 40), "width"),
        ("spp", json!(0), "spp"),
        ("spp", json!(1_000_000_000u64), "spp"),
        ("max_depth", json!(0), "max_depth"),
        ("tile_size", json!(1), "tile_size"),
        ("pass_spp", json!(0), "pass_spp"),
        ("integrator", json!("photon-mapping"), "unknown integrator"),
    ] {
        let m = expect_error(http.post(&job_url).json(&with(field, value)), 422).await?;
        assert!(m.contains(needle), "{field}: {m}");
    }
    let mut too_many = good.clone();
    too_many["width"] = json!(16000);
    too_many["height"] = json!(16000);
    let m = expect_error(http.post(&job_url).json(&too_many), 422).await?;
    assert!(m.contains("pixels"), "{m}");
    let m = expect_error(http.post(&job_url).json(&with("width", json!(-3))), 422).await?;
    assert!(m.contains("width"), "{m}");
    // Malformed JSON: 400.
    let m = expect_error(
        http.post(&job_url)
            .header("content-type", "application/json")
            .body("{\"scene\": \"cornell-box\", "),
        400,
    )
    .await?;
    assert!(m.contains("JSON"), "{m}");
    // Oversized body: 413. Over a raw socket: the coordinator answers from
    // the declared length without reading the body, and an HTTP client still
    // writing the body would see a broken pipe instead of the answer.
    for (path, declared) in [
        ("/api/v1/jobs", 2usize << 20),
        ("/api/v1/scenes", 128 << 10),
    ] {
        let (status, body) = oversized_post(&api.base, path, declared).await?;
        assert_eq!(status, 413, "{path}: {body}");
        let v: Value = serde_json::from_str(&body)?;
        assert!(v["error"].as_str().unwrap().contains("too large"), "{body}");
    }
    // A scene that does not parse: 422 naming the problem.
    expect_error(
        http.post(api.url("/api/v1/scenes"))
            .body("{\"not\": \"a scene\"}"),
        422,
    )
    .await?;

    // Extend and cancel on a real job: bad amounts 422, wrong state 409.
    let id = api.submit(&good).await?["id"].as_str().unwrap().to_string();
    let extend = api.url(&format!("/api/v1/jobs/{id}/extend"));
    expect_error(http.post(&extend).json(&json!({})), 422).await?;
    expect_error(
        http.post(&extend).json(&json!({"spp": 64, "add_spp": 8})),
        422,
    )
    .await?;
    expect_error(http.post(&extend).json(&json!({"spp": 16})), 422).await?;
    expect_error(http.post(&extend).json(&json!({"add_spp": 100_000})), 422).await?;
    expect_error(
        http.post(&extend)
            .body("nope")
            .header("content-type", "application/json"),
        400,
    )
    .await?;
    let cancel = api.url(&format!("/api/v1/jobs/{id}/cancel"));
    assert_eq!(http.post(&cancel).send().await?.status().as_u16(), 200);
    expect_error(http.post(&cancel), 409).await?;
    expect_error(http.post(&extend).json(&json!({"add_spp": 8})), 409).await?;

    // Still serving, and a good job is still accepted and works end to end.
    assert_eq!(
        http.get(api.url("/healthz"))
            .send()
            .await?
            .status()
            .as_u16(),
        200
    );
    let openapi: Value = http
        .get(api.url("/api/v1/openapi.json"))
        .send()
        .await?
        .json()
        .await?;
    assert!(openapi["paths"]["/api/v1/jobs"].is_object());
    let mut small = Render::small();
    small.width = 8;
    small.height = 8;
    small.spp = 4;
    small.pass_spp = 4;
    small.tile_size = 8;
    let ok = api.submit_render(&small).await?;
    let worker = InProcessWorker::start(&farm.grpc, 1, "w");
    api.wait_done(&ok).await?;
    let png = http
        .get(api.url(&format!("/api/v1/jobs/{ok}/image.png")))
        .send()
        .await?;
    assert_eq!(png.status().as_u16(), 200);
    assert_eq!(&png.bytes().await?[..4], b"\x89PNG");
    assert_eq!(
        http.delete(api.url(&format!("/api/v1/jobs/{ok}")))
            .send()
            .await?
            .status()
            .as_u16(),
        204
    );
    expect_error(http.get(api.url(&format!("/api/v1/jobs/{ok}"))), 404).await?;
    worker.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_task_failing_three_times_fails_its_job_with_the_reason() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let api = farm.api();
    let mut render = Render::small();
    render.width = 8;
    render.height = 8;
    render.tile_size = 8;
    render.spp = 8;
    let id = api.submit_render(&render).await?;
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let me = register_by_hand(&mut client, "unlucky").await?;
    for attempt in 1..=3 {
        let task = lease(&mut client, &me).await?;
        assert_eq!(
            task.samples.unwrap().first,
            0,
            "the failed task comes back first"
        );
        client
            .report_failure(v1::FailureRequest {
                worker_id: me.clone(),
                lease_id: task.lease_id,
                kind: v1::FailureKind::Failed as i32,
                message: format!("out of memory (attempt {attempt})"),
            })
            .await?;
    }
    let job = api
        .wait_for(&id, |j| j["state"] != "queued" && j["state"] != "rendering")
        .await;
    let job = match job {
        Ok(j) => j,
        Err(_) => api.job(&id).await?,
    };
    assert_eq!(job["state"], "failed", "{job}");
    let reason = job["failure"].as_str().unwrap();
    assert!(
        reason.contains("failed 3 times") && reason.contains("out of memory (attempt 3)"),
        "{reason}"
    );
    // Nothing more to lease.
    let none = client
        .lease(v1::LeaseRequest {
            worker_id: me,
            wait_ms: 200,
        })
        .await?
        .into_inner()
        .task;
    assert!(none.is_none());
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_audit_that_reproduces_different_bits_is_flagged_on_both_workers() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| c.scheduler.audit_fraction = 1.0).await?;
    let api = farm.api();
    let mut render = Render::small();
    render.width = 8;
    render.height = 8;
    render.tile_size = 8;
    render.spp = 8;
    let id = api.submit_render(&render).await?;
    let honest = InProcessWorker::start(&farm.grpc, 1, "honest");
    api.wait_done(&id).await?;
    honest.stop().await?;

    // The only task is done; an idle worker is handed its audit.
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let me = register_by_hand(&mut client, "auditor").await?;
    let task = lease(&mut client, &me).await?;
    assert_eq!(task.job_id, id);
    // Well-formed (right size, non-negative, right counts) but different bits.
    let t = task.tile.unwrap();
    let rect = TileRect::new(t.x, t.y, t.width, t.height).unwrap();
    let count = task.samples.unwrap().count;
    let mut sums = TileSums::new(rect).encode();
    for px in sums.chunks_exact_mut(ENCODED_PIXEL_BYTES) {
        px[64..68].copy_from_slice(&count.to_le_bytes());
    }
    let merged = client
        .submit_result(result_for(&me, &task, sums))
        .await?
        .into_inner()
        .merged;
    assert!(!merged, "an audit never changes the image");
    let workers = api.workers().await?;
    let mismatches: Vec<u64> = workers
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["audit_mismatches"].as_u64().unwrap())
        .collect();
    assert_eq!(mismatches, vec![1, 1], "{workers}");
    assert!(
        api.metric("farm_audits_total{outcome=\"mismatch\"}")
            .await?
            >= 1.0
    );
    farm_tests::assert_same_image(&api.exr(&id).await?, &render.local_exr().await?)?;
    farm.stop().await
}

#[tokio::test]
async fn a_worker_of_another_renderer_build_is_refused_before_it_can_lease() -> Result<()> {
    let farm = InProcessCoordinator::start(|_| {}).await?;
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let other = "farm-core 0.0.0+0123456789abcdef x86_64";
    // Another build, and a worker too old to say which build it is.
    for renderer in [other, ""] {
        let refused = client
            .register(v1::RegisterRequest {
                renderer: renderer.into(),
                ..farm_tests::hand_worker("stranger")
            })
            .await
            .unwrap_err();
        assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
        assert!(
            refused.message().contains(&format!("`{renderer}`"))
                && refused.message().contains(farm_core::RENDERER),
            "the message names both builds: {refused:?}"
        );
    }
    // Nobody registered; the farm says which renderer it wants, and this
    // build's own workers join as before.
    assert_eq!(farm.api().workers().await?, json!([]));
    let api = farm.api();
    let health: Value = api
        .client()
        .get(api.url("/healthz"))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(health["renderer"], farm_core::RENDERER);
    let me = register_by_hand(&mut client, "native").await?;
    let names: Vec<Value> = farm.api().workers().await?.as_array().unwrap().clone();
    assert_eq!(names.len(), 1);
    assert_eq!(names[0]["name"], "native");
    assert!(!me.is_empty());
    farm.stop().await
}
