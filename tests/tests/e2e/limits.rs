//! Service limits, end to end: each one refused with its status and a
//! message, and nothing already accepted is lost.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use farm_coordinator::TenantTokens;
use farm_proto::{FarmClient, v1};
use farm_tests::{Api, InProcessCoordinator, Render, register_by_hand};
use reqwest::StatusCode;
use serde_json::{Value, json};

#[tokio::test]
async fn a_body_over_the_request_limit_is_413_with_a_message() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| c.limits.max_request_bytes = 2048).await?;
    let api = farm.api();
    let mut body = Render::small().job_body();
    body["name"] = json!("x".repeat(4096));
    let r = api
        .client()
        .post(api.url("/api/v1/jobs"))
        .json(&body)
        .send()
        .await?;
    assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let v: Value = r.json().await?;
    assert!(v["error"].as_str().unwrap().contains("too large"), "{v}");
    // Under the limit the same request is fine.
    body["name"] = json!("small");
    api.submit(&body).await?;
    farm.stop().await
}

#[tokio::test]
async fn submissions_over_a_tenants_rate_are_429_and_other_tenants_are_unaffected() -> Result<()> {
    let alice_token = "alice-token-0123456789";
    let bob_token = "bob-token-0123456789ab";
    let farm = InProcessCoordinator::start(|c| {
        c.access.tenants =
            TenantTokens::parse(&format!("alice:{alice_token},bob:{bob_token}")).unwrap();
        // Two at once, then one every 1000 s: the third is refused for sure.
        c.limits.submit_rate = Some(0.001);
        c.limits.submit_burst = 2;
    })
    .await?;
    let alice = Api::with_token(&farm.http, alice_token);
    let bob = Api::with_token(&farm.http, bob_token);
    let body = Render::small().job_body();
    // A submission refused as invalid spends none of the budget.
    let mut invalid = body.clone();
    invalid["width"] = json!(0);
    let r = alice
        .client()
        .post(alice.url("/api/v1/jobs"))
        .json(&invalid)
        .send()
        .await?;
    assert!(r.status().is_client_error() && r.status() != StatusCode::TOO_MANY_REQUESTS);
    alice.submit(&body).await?;
    alice.submit(&body).await?;
    let r = alice
        .client()
        .post(alice.url("/api/v1/jobs"))
        .json(&body)
        .send()
        .await?;
    assert_eq!(r.status(), StatusCode::TOO_MANY_REQUESTS);
    let retry: u64 = r
        .headers()
        .get("retry-after")
        .context("Retry-After")?
        .to_str()?
        .parse()?;
    assert!(retry >= 900, "retry after {retry} s");
    let v: Value = r.json().await?;
    let message = v["error"].as_str().unwrap();
    assert!(
        message.contains("tenant `alice`") && message.contains("retry in"),
        "{v}"
    );
    // Bob has his own budget; Alice's accepted jobs are all there.
    bob.submit(&body).await?;
    let listed: Value = alice
        .client()
        .get(alice.url("/api/v1/jobs"))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(listed.as_array().unwrap().len(), 2);
    // Reading is not submitting: Alice can still look at her jobs.
    assert_eq!(alice.job("1").await?["tenant"], "alice");
    farm.stop().await
}

#[tokio::test]
async fn requests_over_the_concurrency_limit_are_429() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.limits.max_concurrent_requests = 1;
        c.scheduler.max_concurrent_imports = 1;
    })
    .await?;
    let api = farm.api();
    // An upload being imported holds the only slot while its handler runs.
    // (A body still arriving holds none: see `hygiene::slow_bodies_...`.)
    let mut obj = String::new();
    for i in 0..200_000 {
        let (x, y) = ((i % 1000) as f32, (i / 1000) as f32);
        obj.push_str(&format!(
            "v {x} {y} 0\nv {} {y} 0\nv {x} {} 0\n",
            x + 1.0,
            y + 1.0
        ));
        obj.push_str(&format!("f {} {} {}\n", 3 * i + 1, 3 * i + 2, 3 * i + 3));
    }
    let upload = {
        let api = api.clone();
        tokio::spawn(async move {
            api.client()
                .post(api.url("/api/v1/scenes?name=big.obj"))
                .body(obj)
                .send()
                .await
        })
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    let refused = loop {
        let r = api.client().get(api.url("/api/v1/jobs")).send().await?;
        if r.status() == StatusCode::TOO_MANY_REQUESTS {
            break r;
        }
        if upload.is_finished() || Instant::now() > deadline {
            bail!("the upload never held the slot");
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    assert!(refused.headers().contains_key("retry-after"));
    let v: Value = refused.json().await?;
    assert!(
        v["error"]
            .as_str()
            .unwrap()
            .contains("too many concurrent requests"),
        "{v}"
    );
    // Probes are not behind the limit.
    assert_eq!(
        api.client().get(api.url("/healthz")).send().await?.status(),
        200
    );
    // The upload completes normally, and gives its slot back.
    assert_eq!(upload.await??.status(), 201);
    assert_eq!(
        api.client()
            .get(api.url("/api/v1/jobs"))
            .send()
            .await?
            .status(),
        200
    );
    farm.stop().await
}

#[tokio::test]
async fn grpc_messages_over_the_limit_are_refused_with_the_limit_named() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| c.limits.grpc_max_message_bytes = 100_000).await?;
    let api = farm.api();
    let mut render = Render::small();
    render.width = 64;
    render.height = 64;
    render.tile_size = 64;
    let id = api.submit_render(&render).await?;
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let worker_id = register_by_hand(&mut client, "big").await?;
    let task = client
        .lease(v1::LeaseRequest {
            worker_id: worker_id.clone(),
            wait_ms: 1000,
        })
        .await?
        .into_inner()
        .task
        .context("a task")?;
    // A 64×64 tile's sums are 278 KiB: more than this coordinator accepts.
    let refused = client
        .submit_result(v1::ResultRequest {
            worker_id,
            lease_id: task.lease_id,
            tile: task.tile,
            samples: task.samples,
            sums: vec![0; 64 * 64 * 68],
            rays: 0,
            render_ms: 0,
            sums_encoding: v1::SumsEncoding::Fixed.into(),
        })
        .await
        .unwrap_err();
    assert!(
        matches!(
            refused.code(),
            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted
        ),
        "{refused:?}"
    );
    assert!(refused.message().contains("100000"), "{refused:?}");
    // The job is unharmed: still waiting for that task.
    assert_eq!(api.job(&id).await?["tasks_done"], 0);
    farm.stop().await
}
