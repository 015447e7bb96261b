//! Tenancy and quotas, end to end, against real coordinators with two
//! tenants' tokens: the workers list is the farm's but a job's id and
//! progress are its owner's; a job's name and priority are bounded (422);
//! each per-tenant quota refuses the request past it with 403 and a message
//! naming the quota and its use, a delete frees room, and the accounting
//! survives a restart; a scene can be given up, but not while a job of its
//! owner uses it.

use anyhow::{Context, Result};
use farm_coordinator::{Config, TenantTokens};
use farm_core::scene::SceneDesc;
use farm_proto::{FarmClient, v1};
use farm_tests::{
    Api, ChildProcess, InProcessCoordinator, InProcessWorker, Render, register_by_hand,
};
use reqwest::StatusCode;
use serde_json::{Value, json};
use tonic::Code;

const ALICE: &str = "alice-token-0123456789";
const BOB: &str = "bob-token-0123456789ab";

fn two_tenants(c: &mut Config) {
    c.access.tenants = TenantTokens::parse(&format!("alice:{ALICE}\nbob:{BOB}")).unwrap();
}

/// Starts a coordinator with the two tenants and `tweak`'s quotas; returns
/// it with Alice's and Bob's clients.
async fn two_tenant_farm(
    tweak: impl FnOnce(&mut Config),
) -> Result<(InProcessCoordinator, Api, Api)> {
    let farm = InProcessCoordinator::start(|c| {
        two_tenants(c);
        tweak(c);
    })
    .await?;
    let (alice, bob) = (
        Api::with_token(&farm.http, ALICE),
        Api::with_token(&farm.http, BOB),
    );
    Ok((farm, alice, bob))
}

/// The `n`th scene of a test's own: a built-in's description followed by
/// `n + 1` newlines, so every one is valid, distinct and the same size up
/// to a few bytes (`scene(n).len()` is the built-in's length plus `n + 1`).
fn scene(n: usize) -> Vec<u8> {
    let mut bytes = SceneDesc::builtin("furnace").unwrap().to_json();
    bytes.extend(std::iter::repeat_n(b'\n', n + 1));
    bytes
}

/// A response's status and JSON body (`null` when it has none).
async fn answer(r: reqwest::RequestBuilder) -> Result<(StatusCode, Value)> {
    let r = r.send().await?;
    let status = r.status();
    let text = r.text().await?;
    let body = if text.is_empty() {
        Value::Null
    } else {
        serde_json::from_str(&text).with_context(|| format!("{status}: {text}"))?
    };
    Ok((status, body))
}

async fn upload(api: &Api, bytes: Vec<u8>) -> Result<(StatusCode, Value)> {
    answer(
        api.client()
            .post(api.url("/api/v1/scenes"))
            .header("content-type", "application/json")
            .body(bytes),
    )
    .await
}

/// Uploads `bytes`, expecting 201; returns the scene's hash.
async fn uploaded(api: &Api, bytes: Vec<u8>) -> Result<String> {
    let (status, body) = upload(api, bytes).await?;
    anyhow::ensure!(status == StatusCode::CREATED, "upload: {status} {body}");
    Ok(body["hash"].as_str().context("a hash")?.to_string())
}

async fn delete_scene(api: &Api, hash: &str) -> Result<(StatusCode, Value)> {
    answer(
        api.client()
            .delete(api.url(&format!("/api/v1/scenes/{hash}"))),
    )
    .await
}

async fn post_job(api: &Api, body: &Value) -> Result<(StatusCode, Value)> {
    answer(api.client().post(api.url("/api/v1/jobs")).json(body)).await
}

async fn delete_job(api: &Api, id: &str) -> Result<StatusCode> {
    Ok(api
        .client()
        .delete(api.url(&format!("/api/v1/jobs/{id}")))
        .send()
        .await?
        .status())
}

async fn cancel_job(api: &Api, id: &str) -> Result<StatusCode> {
    Ok(api
        .client()
        .post(api.url(&format!("/api/v1/jobs/{id}/cancel")))
        .send()
        .await?
        .status())
}

/// A small job on scene `scene` (a built-in name or an uploaded hash).
fn job_on(scene: &str) -> Value {
    let mut body = Render::small().job_body();
    body["scene"] = json!(scene);
    body
}

/// Asserts a 403 quota refusal whose message contains every one of `says`.
fn assert_quota_refusal((status, body): &(StatusCode, Value), says: &[&str]) {
    assert_eq!(*status, StatusCode::FORBIDDEN, "{body}");
    let message = body["error"].as_str().unwrap_or_default();
    for s in says {
        assert!(message.contains(s), "`{s}` missing from: {message}");
    }
}

/// Asserts that `DELETE /scenes/{hash}` is 409, naming job `id` that uses it.
async fn assert_in_use(api: &Api, hash: &str, id: &str) -> Result<()> {
    let (status, body) = delete_scene(api, hash).await?;
    assert_eq!(status, StatusCode::CONFLICT, "{body}");
    let message = body["error"].as_str().unwrap();
    assert!(
        message.contains(&format!("used by your job(s) {id}")) && message.contains("DELETE"),
        "{message}"
    );
    Ok(())
}

/// Leases a task for the hand-driven `worker`.
async fn lease(grpc: &mut FarmClient<tonic::transport::Channel>, worker: &str) -> Result<v1::Task> {
    grpc.lease(v1::LeaseRequest {
        worker_id: worker.to_string(),
        wait_ms: 5000,
    })
    .await?
    .into_inner()
    .task
    .context("a task")
}

#[tokio::test]
async fn the_workers_list_shows_other_tenants_tasks_as_a_count_without_their_ids() -> Result<()> {
    let (farm, alice, bob) = two_tenant_farm(|_| {}).await?;
    let theirs = alice.submit_render(&Render::small()).await?;
    // A worker driven by hand over gRPC holds one of Alice's tasks, then
    // (fair share: Bob's job has none in flight) one of Bob's.
    let mut grpc = FarmClient::connect(farm.grpc.clone()).await?;
    let worker = register_by_hand(&mut grpc, "shared").await?;
    assert_eq!(lease(&mut grpc, &worker).await?.job_id, theirs);
    assert_eq!(alice.job(&theirs).await?["state"], "rendering");

    let listed = bob.workers().await?;
    assert_eq!(listed.as_array().unwrap().len(), 1, "{listed}");
    let w = &listed[0];
    assert_eq!(w["name"], "shared");
    assert_eq!(w["state"], "busy");
    assert_eq!(w["current_tasks"], json!([]), "{w}");
    assert_eq!(w["other_tenants_tasks"], 1, "{w}");

    let mine = bob.submit_render(&Render::small()).await?;
    assert_eq!(lease(&mut grpc, &worker).await?.job_id, mine);
    for (api, own, other) in [(&bob, &mine, &theirs), (&alice, &theirs, &mine)] {
        let w = &api.workers().await?[0];
        let jobs: Vec<&Value> = w["current_tasks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| &t["job"])
            .collect();
        assert_eq!(
            jobs,
            vec![&json!(own)],
            "each tenant sees its own task: {w}"
        );
        assert!(!jobs.contains(&&json!(other)), "{w}");
        assert_eq!(w["other_tenants_tasks"], 1, "{w}");
    }
    farm.stop().await
}

#[tokio::test]
async fn a_megabyte_name_and_a_priority_outside_the_range_are_422_naming_the_limit() -> Result<()> {
    let (farm, alice, _) = two_tenant_farm(|_| {}).await?;
    let mut body = Render::small().job_body();
    body["name"] = json!("x".repeat(1_000_000));
    let (status, refused) = post_job(&alice, &body).await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{refused}");
    let message = refused["error"].as_str().unwrap();
    assert!(
        message.contains("1000000 bytes") && message.contains("256 bytes"),
        "{message}"
    );
    assert!(message.len() < 200, "the name is not echoed back");
    body["name"] = json!("é".repeat(128));
    assert_eq!(post_job(&alice, &body).await?.0, StatusCode::CREATED);

    body["name"] = json!("ok");
    for priority in [i32::MAX as i64, 101, -101, i32::MIN as i64] {
        body["priority"] = json!(priority);
        let (status, refused) = post_job(&alice, &body).await?;
        assert_eq!(
            status,
            StatusCode::UNPROCESSABLE_ENTITY,
            "{priority}: {refused}"
        );
        assert!(
            refused["error"]
                .as_str()
                .unwrap()
                .contains("priority must be between -100 and 100"),
            "{refused}"
        );
    }
    for priority in [-100, 100] {
        body["priority"] = json!(priority);
        let (status, job) = post_job(&alice, &body).await?;
        assert_eq!(status, StatusCode::CREATED, "{job}");
        assert_eq!(job["priority"], priority);
    }
    farm.stop().await?;

    // The range is the operator's.
    let (farm, alice, _) = two_tenant_farm(|c| c.scheduler.limits.max_priority = 1000).await?;
    body["priority"] = json!(1000);
    assert_eq!(post_job(&alice, &body).await?.0, StatusCode::CREATED);
    farm.stop().await
}

#[tokio::test]
async fn job_quotas_refuse_the_next_job_with_403_until_one_is_cancelled_or_deleted() -> Result<()> {
    // No workers: every job stays queued.
    let (farm, alice, bob) = two_tenant_farm(|c| {
        c.scheduler.quotas.max_active_jobs = 2;
        c.scheduler.quotas.max_jobs = 3;
    })
    .await?;
    let body = Render::small().job_body();
    let first = alice.submit(&body).await?["id"]
        .as_str()
        .unwrap()
        .to_string();
    alice.submit(&body).await?;
    assert_quota_refusal(
        &post_job(&alice, &body).await?,
        &["tenant `alice` has 2 active", "(--max-active-jobs) is 2"],
    );
    // Another tenant's quota is its own.
    assert_eq!(post_job(&bob, &body).await?.0, StatusCode::CREATED);

    // A cancelled job is no longer active, but still stored.
    assert_eq!(cancel_job(&alice, &first).await?, StatusCode::OK);
    let third = alice.submit(&body).await?["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(cancel_job(&alice, &third).await?, StatusCode::OK);
    assert_quota_refusal(
        &post_job(&alice, &body).await?,
        &["tenant `alice` keeps 3 jobs", "(--max-jobs) is 3"],
    );
    assert_eq!(delete_job(&alice, &first).await?, StatusCode::NO_CONTENT);
    assert_eq!(post_job(&alice, &body).await?.0, StatusCode::CREATED);
    let listed: Value = alice
        .client()
        .get(alice.url("/api/v1/jobs"))
        .send()
        .await?
        .json()
        .await?;
    assert_eq!(listed.as_array().unwrap().len(), 3);
    farm.stop().await
}

#[tokio::test]
async fn extending_a_finished_job_counts_against_the_active_job_quota() -> Result<()> {
    let (farm, alice, _) = two_tenant_farm(|c| c.scheduler.quotas.max_active_jobs = 1).await?;
    let done = alice.submit_render(&Render::small()).await?;
    let worker = InProcessWorker::start(&farm.grpc, 1, "renders-one");
    alice.wait_done(&done).await?;
    worker.stop().await?;
    // No worker any more: this one stays queued, the one active job.
    let queued = alice.submit_render(&Render::small()).await?;
    let extend = async || {
        answer(
            alice
                .client()
                .post(alice.url(&format!("/api/v1/jobs/{done}/extend")))
                .json(&json!({"add_spp": 8})),
        )
        .await
    };
    assert_quota_refusal(
        &extend().await?,
        &["tenant `alice` has 1 active", "(--max-active-jobs) is 1"],
    );
    assert_eq!(alice.job(&done).await?["state"], "done");
    assert_eq!(delete_job(&alice, &queued).await?, StatusCode::NO_CONTENT);
    let (status, extended) = extend().await?;
    assert_eq!(status, StatusCode::OK, "{extended}");
    assert_eq!(extended["spp"], 40);
    farm.stop().await
}

#[tokio::test]
async fn the_scene_quota_refuses_the_next_upload_with_403_until_one_is_deleted() -> Result<()> {
    let (farm, alice, bob) = two_tenant_farm(|c| c.scheduler.quotas.max_scenes = 2).await?;
    let first = uploaded(&alice, scene(0)).await?;
    uploaded(&alice, scene(1)).await?;
    assert_quota_refusal(
        &upload(&alice, scene(2)).await?,
        &["tenant `alice` has 2 scenes", "(--max-scenes) is 2"],
    );
    // Uploading a scene it owns again costs nothing; Bob's quota is his own.
    assert_eq!(uploaded(&alice, scene(0)).await?, first);
    uploaded(&bob, scene(2)).await?;
    // Built-in scenes are nobody's: a job on one needs no room.
    alice.submit(&Render::small().job_body()).await?;

    assert_eq!(
        delete_scene(&alice, &first).await?.0,
        StatusCode::NO_CONTENT
    );
    uploaded(&alice, scene(2)).await?;
    farm.stop().await
}

#[tokio::test]
async fn the_scene_bytes_quota_refuses_the_next_upload_with_403_until_one_is_deleted() -> Result<()>
{
    let size = scene(0).len() as u64;
    // Room for two scenes of about `size`, not three.
    let quota = size * 5 / 2;
    let (farm, alice, bob) =
        two_tenant_farm(|c| c.scheduler.quotas.max_scene_bytes = quota).await?;
    let first = uploaded(&alice, scene(0)).await?;
    uploaded(&alice, scene(1)).await?;
    let held = scene(0).len() + scene(1).len();
    assert_quota_refusal(
        &upload(&alice, scene(2)).await?,
        &[
            &format!("tenant `alice` stores {held} bytes of scenes"),
            &format!("this one has {}", scene(2).len()),
            &format!("(--max-stored-scene-bytes) of {quota} bytes"),
        ],
    );
    // The same bytes count against every tenant that owns them.
    uploaded(&bob, scene(0)).await?;
    uploaded(&bob, scene(1)).await?;
    assert_quota_refusal(&upload(&bob, scene(2)).await?, &["tenant `bob` stores"]);

    assert_eq!(
        delete_scene(&alice, &first).await?.0,
        StatusCode::NO_CONTENT
    );
    uploaded(&alice, scene(2)).await?;
    // Bob still has the scene Alice gave up.
    assert_eq!(
        bob.client()
            .get(bob.url(&format!("/api/v1/scenes/{first}")))
            .send()
            .await?
            .status(),
        StatusCode::OK
    );
    farm.stop().await
}

#[tokio::test]
async fn a_scene_is_409_while_a_job_uses_it_204_once_deleted_and_404_for_another_tenant()
-> Result<()> {
    let (farm, alice, bob) = two_tenant_farm(|_| {}).await?;
    let hash = uploaded(&alice, scene(0)).await?;
    let job = alice.submit(&job_on(&hash)).await?;
    let id = job["id"].as_str().unwrap();

    // Without a token nobody may; another tenant's scene reads exactly
    // like a missing one.
    let anonymous = Api::new(&farm.http);
    assert_eq!(
        delete_scene(&anonymous, &hash).await?.0,
        StatusCode::UNAUTHORIZED
    );
    let missing = "0".repeat(64);
    for h in [&hash, &missing] {
        let (status, body) = delete_scene(&bob, h).await?;
        assert_eq!(status, StatusCode::NOT_FOUND, "{body}");
        assert!(
            body["error"]
                .as_str()
                .unwrap()
                .starts_with(&format!("unknown scene `{h}`"))
        );
    }
    // Alice's job uses it, queued and then cancelled: it stays until the job goes.
    assert_in_use(&alice, &hash, id).await?;
    assert_eq!(cancel_job(&alice, id).await?, StatusCode::OK);
    assert_in_use(&alice, &hash, id).await?;
    assert_eq!(
        alice
            .client()
            .get(alice.url(&format!("/api/v1/scenes/{hash}")))
            .send()
            .await?
            .status(),
        StatusCode::OK
    );
    assert_eq!(delete_job(&alice, id).await?, StatusCode::NO_CONTENT);
    assert_eq!(
        delete_scene(&alice, &hash).await?,
        (StatusCode::NO_CONTENT, Value::Null)
    );

    // Gone: for Alice, for jobs, and (no tenant owns it, no job uses it)
    // from the store, which workers fetch from by hash.
    assert_eq!(delete_scene(&alice, &hash).await?.0, StatusCode::NOT_FOUND);
    assert_eq!(
        post_job(&alice, &job_on(&hash)).await?.0,
        StatusCode::NOT_FOUND
    );
    let mut grpc = FarmClient::connect(farm.grpc.clone()).await?;
    let fetched = grpc
        .fetch_scene(v1::FetchSceneRequest { hash: hash.clone() })
        .await
        .map(|_| ())
        .unwrap_err();
    assert_eq!(fetched.code(), Code::NotFound, "{fetched:?}");

    // Built-ins are everyone's and stay.
    let builtin = alice.submit(&Render::small().job_body()).await?;
    let (status, body) = delete_scene(&bob, builtin["scene"].as_str().unwrap()).await?;
    assert_eq!(status, StatusCode::CONFLICT, "{body}");
    assert!(
        body["error"]
            .as_str()
            .unwrap()
            .contains("built-in `cornell-box`")
    );
    farm.stop().await
}

#[tokio::test]
async fn quotas_and_their_use_survive_a_coordinator_restart() -> Result<()> {
    let bin = env!("CARGO_BIN_EXE_farm-test-coordinator");
    let dir = tempfile::tempdir()?;
    let size = scene(0).len();
    let bytes_quota = (size * 3 / 2).to_string();
    let tokens = format!("alice:{ALICE},bob:{BOB}");
    let data_dir = dir.path().to_str().unwrap();
    // The quotas as an operator sets them: flags, a negative one included.
    let args = [
        "--http",
        "127.0.0.1:0",
        "--grpc",
        "127.0.0.1:0",
        "--data-dir",
        data_dir,
        "--tokens",
        &tokens,
        "--max-active-jobs",
        "1",
        "--max-stored-scene-bytes",
        &bytes_quota,
        "--min-priority",
        "-5",
        "--max-priority",
        "5",
    ];
    let coordinator = ChildProcess::coordinator(bin, &args).await?;
    let alice = Api::with_token(&coordinator.http, ALICE);
    let hash = uploaded(&alice, scene(0)).await?;
    let mut body = job_on(&hash);
    body["priority"] = json!(-5);
    let id = alice.submit(&body).await?["id"]
        .as_str()
        .unwrap()
        .to_string();
    body["priority"] = json!(6);
    let (status, refused) = post_job(&alice, &body).await?;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{refused}");
    assert!(
        refused["error"]
            .as_str()
            .unwrap()
            .contains("between -5 and 5")
    );
    body["priority"] = json!(0);
    let active = ["tenant `alice` has 1 active", "(--max-active-jobs) is 1"];
    let stored = format!("tenant `alice` stores {size} bytes of scenes");
    assert_quota_refusal(&post_job(&alice, &body).await?, &active);
    assert_quota_refusal(&upload(&alice, scene(1)).await?, &[&stored]);
    // Every refusal stands after the process dies and comes back on its store.
    coordinator.kill().await?;

    let coordinator = ChildProcess::coordinator(bin, &args).await?;
    let alice = Api::with_token(&coordinator.http, ALICE);
    assert_quota_refusal(&post_job(&alice, &body).await?, &active);
    assert_quota_refusal(&upload(&alice, scene(1)).await?, &[&stored]);
    assert_eq!(
        delete_scene(&alice, &hash).await?.0,
        StatusCode::CONFLICT,
        "the job still uses its scene"
    );
    // Deleting frees the room, counted from the store.
    assert_eq!(delete_job(&alice, &id).await?, StatusCode::NO_CONTENT);
    assert_eq!(delete_scene(&alice, &hash).await?.0, StatusCode::NO_CONTENT);
    let other = uploaded(&alice, scene(1)).await?;
    assert_eq!(
        post_job(&alice, &job_on(&other)).await?.0,
        StatusCode::CREATED
    );
    coordinator.kill().await
}
