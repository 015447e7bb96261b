//! Authentication and tenant isolation, end to end: a real coordinator with
//! tenants' tokens and a worker token, real HTTP and gRPC on loopback.

use anyhow::Result;
use farm_coordinator::{TenantTokens, Token};
use farm_core::scene::SceneDesc;
use farm_proto::FarmClient;
use farm_tests::{Api, InProcessCoordinator, InProcessWorker, Render, hand_worker};
use reqwest::{Method, StatusCode};
use serde_json::{Value, json};
use tonic::Code;

const ALICE: &str = "alice-token-0123456789";
const BOB: &str = "bob-token-0123456789ab";
const WORKERS: &str = "worker-token-0123456789";

async fn farm(local_workers: usize) -> Result<InProcessCoordinator> {
    InProcessCoordinator::start(|c| {
        c.access.tenants = TenantTokens::parse(&format!("alice:{ALICE}\nbob:{BOB}")).unwrap();
        c.access.worker_token = Some(Token::new(WORKERS).unwrap());
        c.local_workers = local_workers;
        c.local_worker_threads = 1;
    })
    .await
}

/// Every REST endpoint that reads or changes tenant data, with a body where
/// it takes one. `{id}` and `{hash}` are filled in by the caller.
fn endpoints(id: &str, hash: &str) -> Vec<(Method, String, Option<Value>)> {
    let job = Render::small().job_body();
    vec![
        (Method::GET, "/api/v1/jobs".into(), None),
        (Method::POST, "/api/v1/jobs".into(), Some(job)),
        (Method::GET, format!("/api/v1/jobs/{id}"), None),
        (
            Method::POST,
            format!("/api/v1/jobs/{id}/extend"),
            Some(json!({"add_spp": 8})),
        ),
        (Method::POST, format!("/api/v1/jobs/{id}/cancel"), None),
        (Method::GET, format!("/api/v1/jobs/{id}/image.exr"), None),
        (Method::GET, format!("/api/v1/jobs/{id}/image.png"), None),
        (Method::GET, format!("/api/v1/jobs/{id}/events"), None),
        (Method::DELETE, format!("/api/v1/jobs/{id}"), None),
        (Method::GET, format!("/api/v1/scenes/{hash}"), None),
        (Method::POST, "/api/v1/scenes".into(), Some(json!({}))),
        (Method::GET, "/api/v1/workers".into(), None),
    ]
}

/// A scene of the user's own: a built-in's description with one more byte,
/// so its hash is not a built-in's (those are everyone's).
fn uploaded_scene() -> Vec<u8> {
    let mut bytes = SceneDesc::builtin("furnace").unwrap().to_json();
    bytes.push(b'\n');
    bytes
}

async fn call(api: &Api, method: &Method, path: &str, body: &Option<Value>) -> Result<StatusCode> {
    let mut r = api.client().request(method.clone(), api.url(path));
    if let Some(b) = body {
        r = r.json(b);
    }
    Ok(r.send().await?.status())
}

#[tokio::test]
async fn every_tenant_endpoint_refuses_a_missing_or_unknown_token_with_401() -> Result<()> {
    let farm = farm(0).await?;
    let alice = Api::with_token(&farm.http, ALICE);
    let id = alice.submit_render(&Render::small()).await?;
    let anonymous = Api::new(&farm.http);
    let forger = Api::with_token(&farm.http, "not-a-token-of-this-farm");
    for (method, path, body) in endpoints(&id, "0000") {
        for (who, api) in [("no token", &anonymous), ("unknown token", &forger)] {
            let mut r = api.client().request(method.clone(), api.url(&path));
            if let Some(b) = &body {
                r = r.json(b);
            }
            let resp = r.send().await?;
            assert_eq!(
                resp.status(),
                StatusCode::UNAUTHORIZED,
                "{who}: {method} {path}"
            );
            assert_eq!(
                resp.headers()
                    .get("www-authenticate")
                    .map(|v| v.to_str().unwrap()),
                Some("Bearer")
            );
            let body: Value = resp.json().await?;
            assert!(
                body["error"].as_str().unwrap().contains("bearer token"),
                "{body}"
            );
        }
    }
    // Probes and scrapers need no token; the job was not touched.
    for path in ["/healthz", "/readyz", "/metrics", "/api/v1/openapi.json"] {
        assert_eq!(
            call(&anonymous, &Method::GET, path, &None).await?,
            200,
            "{path}"
        );
    }
    assert_eq!(alice.job(&id).await?["state"], "queued");
    farm.stop().await
}

#[tokio::test]
async fn another_tenants_jobs_scenes_and_images_are_not_found() -> Result<()> {
    let farm = farm(0).await?;
    let alice = Api::with_token(&farm.http, ALICE);
    let bob = Api::with_token(&farm.http, BOB);
    let scene = uploaded_scene();
    let r = alice
        .client()
        .post(alice.url("/api/v1/scenes"))
        .header("content-type", "application/json")
        .body(scene)
        .send()
        .await?;
    assert_eq!(r.status(), 201);
    let hash = r.json::<Value>().await?["hash"]
        .as_str()
        .unwrap()
        .to_string();
    let mut body = Render::small().job_body();
    body["scene"] = json!(hash);
    let job = alice.submit(&body).await?;
    let id = job["id"].as_str().unwrap();
    assert_eq!(job["tenant"], "alice");

    for (method, path, body) in endpoints(id, &hash) {
        if path == "/api/v1/jobs" || path.ends_with("/scenes") || path.ends_with("/workers") {
            continue;
        }
        assert_eq!(
            call(&bob, &method, &path, &body).await?,
            StatusCode::NOT_FOUND,
            "bob: {method} {path}"
        );
    }
    // Bob cannot even name Alice's scene in a job, nor see her job listed.
    let r = bob
        .client()
        .post(bob.url("/api/v1/jobs"))
        .json(&body)
        .send()
        .await?;
    assert_eq!(r.status(), StatusCode::NOT_FOUND);
    let listed: Value = bob
        .client()
        .get(bob.url("/api/v1/jobs"))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(listed, json!([]));
    // A 404 for Alice's job reads exactly like one for a job that never was.
    let theirs: Value = bob
        .client()
        .get(bob.url(&format!("/api/v1/jobs/{id}")))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(theirs["error"], format!("unknown job {id}"));

    // Alice still has everything, untouched by Bob's attempts.
    let mine = alice.job(id).await?;
    assert_eq!(mine["state"], "queued");
    assert_eq!(
        call(
            &alice,
            &Method::GET,
            &format!("/api/v1/scenes/{hash}"),
            &None
        )
        .await?,
        200
    );
    assert_eq!(
        call(
            &alice,
            &Method::GET,
            &format!("/api/v1/jobs/{id}/image.png"),
            &None
        )
        .await?,
        200
    );
    let listed: Value = alice
        .client()
        .get(alice.url("/api/v1/jobs"))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(listed.as_array().unwrap().len(), 1);
    // Built-in scenes are everyone's, by name and by hash.
    let builtin = bob.submit(&Render::small().job_body()).await?;
    let builtin_hash = builtin["scene"].as_str().unwrap();
    assert_eq!(
        call(
            &alice,
            &Method::GET,
            &format!("/api/v1/scenes/{builtin_hash}"),
            &None
        )
        .await?,
        200
    );
    // Uploading the same bytes makes the scene Bob's too (he has them).
    let r = bob
        .client()
        .post(bob.url("/api/v1/scenes"))
        .header("content-type", "application/json")
        .body(uploaded_scene())
        .send()
        .await?;
    assert_eq!(r.status(), 201);
    assert_eq!(
        call(&bob, &Method::GET, &format!("/api/v1/scenes/{hash}"), &None).await?,
        200
    );
    farm.stop().await
}

#[tokio::test]
async fn local_workers_are_given_the_worker_token_and_render_the_same_bits() -> Result<()> {
    let farm = farm(1).await?;
    let alice = Api::with_token(&farm.http, ALICE);
    let render = Render::small();
    let id = alice.submit_render(&render).await?;
    alice.wait_done(&id).await?;
    farm_tests::assert_same_image(&alice.exr(&id).await?, &render.local_exr().await?)?;
    farm.stop().await
}

#[tokio::test]
async fn grpc_calls_without_the_worker_token_are_unauthenticated() -> Result<()> {
    let farm = farm(0).await?;
    let register = || hand_worker("intruder");
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let refused = client.register(register()).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unauthenticated);
    assert!(refused.message().contains("worker token"), "{refused:?}");

    let mut wrong = tonic::Request::new(register());
    wrong
        .metadata_mut()
        .insert("authorization", "Bearer guessed-token-123456".parse()?);
    let refused = client.register(wrong).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unauthenticated);
    assert!(
        refused.message().contains("wrong worker token"),
        "{refused:?}"
    );

    let mut right = tonic::Request::new(register());
    right
        .metadata_mut()
        .insert("authorization", format!("Bearer {WORKERS}").parse()?);
    assert!(
        !client
            .register(right)
            .await?
            .into_inner()
            .worker_id
            .is_empty()
    );

    // A real worker with a wrong token stops with the reason instead of
    // retrying forever, and never registered.
    let worker = InProcessWorker::start_with(&farm.grpc, 1, "wrong-token", |c| {
        c.token = Some("guessed-token-123456".into());
    });
    let ended = tokio::time::timeout(std::time::Duration::from_secs(30), worker.join()).await??;
    let err = ended.unwrap_err();
    assert!(
        matches!(err, farm_worker::WorkerError::Unauthenticated(_)),
        "{err}"
    );
    let alice = Api::with_token(&farm.http, ALICE);
    let names: Vec<String> = alice
        .workers()
        .await?
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, vec!["intruder".to_string()]);
    farm.stop().await
}

#[tokio::test]
async fn metrics_can_require_a_token_of_their_own() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.access.metrics_token = Some(Token::new("scraper-token-0123456789").unwrap());
    })
    .await?;
    let anonymous = Api::new(&farm.http);
    assert_eq!(
        call(&anonymous, &Method::GET, "/metrics", &None).await?,
        StatusCode::UNAUTHORIZED
    );
    let scraper = Api::with_token(&farm.http, "scraper-token-0123456789");
    assert!(scraper.metrics_text().await?.contains("farm_queue_depth"));
    // Without tenant tokens the REST API stays open, as on a laptop.
    assert_eq!(
        call(&anonymous, &Method::GET, "/api/v1/jobs", &None).await?,
        200
    );
    farm.stop().await
}

#[tokio::test]
async fn listening_beyond_loopback_without_tokens_warns_loudly() -> Result<()> {
    use tokio::io::{AsyncBufReadExt, BufReader};
    let dir = tempfile::tempdir()?;
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_farm-test-coordinator"))
        .args(["--http", "0.0.0.0:0", "--grpc", "0.0.0.0:0", "--data-dir"])
        .arg(dir.path())
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()?;
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut warnings = Vec::new();
    while warnings.len() < 2 {
        let line = tokio::time::timeout(std::time::Duration::from_secs(60), lines.next_line())
            .await??
            .expect("the coordinator keeps running");
        if line.contains("WARNING") {
            warnings.push(line);
        }
    }
    assert!(warnings[0].contains("REST API") && warnings[0].contains("FARM_TOKENS"));
    assert!(warnings[1].contains("gRPC") && warnings[1].contains("FARM_WORKER_TOKEN"));
    child.kill().await?;
    Ok(())
}

#[tokio::test]
async fn a_bad_tokens_file_stops_the_coordinator_with_the_reason() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, "alice:short\n")?;
    let out = tokio::process::Command::new(env!("CARGO_BIN_EXE_farm-test-coordinator"))
        .args([
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(dir.path())
        .arg("--tokens-file")
        .arg(&tokens)
        .output()
        .await?;
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8(out.stderr)?;
    assert!(stderr.contains("shorter than 16 characters"), "{stderr}");
    Ok(())
}
