//! Crashes: real worker and coordinator processes killed with SIGKILL in the
//! middle of a job. The job still completes with the local render's bits.

use std::time::Duration;

use anyhow::Result;
use farm_tests::{
    Api, ChildProcess, InProcessCoordinator, InProcessWorker, Render, assert_same_image,
    hand_worker,
};

const COORDINATOR: &str = env!("CARGO_BIN_EXE_farm-test-coordinator");
const WORKER: &str = env!("CARGO_BIN_EXE_farm-test-worker");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_worker_holding_a_lease_only_delays_the_job() -> Result<()> {
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.lease_timeout = Duration::from_millis(1500);
    })
    .await?;
    let api = farm.api();
    // One tile, two long passes, so the killed worker is mid-render.
    let mut render = Render::small();
    render.width = 48;
    render.height = 48;
    render.tile_size = 48;
    render.spp = 64;
    render.pass_spp = 32;
    let id = api.submit_render(&render).await?;

    let doomed = ChildProcess::worker(WORKER, &farm.grpc, 1, "doomed")?;
    let deadline = std::time::Instant::now() + farm_tests::JOB_TIMEOUT;
    loop {
        let workers = api.workers().await?;
        let holding =
            workers.as_array().unwrap().iter().any(|w| {
                w["name"] == "doomed" && !w["current_tasks"].as_array().unwrap().is_empty()
            });
        if holding {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "worker never leased: {workers}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let expired_before = api.metric("farm_leases_expired_total").await?;
    doomed.kill().await?;

    let survivor = InProcessWorker::start(&farm.grpc, 2, "survivor");
    let local = render.local_exr().await?;
    let done = api.wait_done(&id).await?;
    assert_eq!(done["spp_reached"], 64);
    assert!(
        api.metric("farm_leases_expired_total").await? > expired_before,
        "the killed worker's lease expired and its task was requeued"
    );
    assert_same_image(&api.exr(&id).await?, &local)?;
    survivor.stop().await?;
    farm.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_coordinator_resumes_from_its_store_with_the_same_bits() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let data_dir = dir.path().to_str().unwrap().to_string();
    let args = |grpc: &str| {
        vec![
            "--http".to_string(),
            "127.0.0.1:0".to_string(),
            "--grpc".to_string(),
            grpc.to_string(),
            "--data-dir".to_string(),
            data_dir.clone(),
            "--lease-timeout-ms".to_string(),
            "2000".to_string(),
        ]
    };
    let first_args = args("127.0.0.1:0");
    let first = ChildProcess::coordinator(
        COORDINATOR,
        &first_args.iter().map(String::as_str).collect::<Vec<_>>(),
    )
    .await?;
    let grpc = first.grpc.clone();
    let api = Api::new(&first.http);
    // 4 tiles x 32 passes: long enough to be killed in the middle.
    let mut render = Render::small();
    render.spp = 256;
    render.pass_spp = 8;
    let id = api.submit_render(&render).await?;
    let total = 4 * 32;

    // A worker that lives through the crash: it retries with backoff and
    // registers again with the restarted coordinator.
    let worker = InProcessWorker::start(&grpc, 1, "steady");
    let before = api
        .wait_for(&id, |j| j["tasks_done"].as_u64().unwrap_or(0) >= 6)
        .await?;
    let acknowledged = before["tasks_done"].as_u64().unwrap();
    assert!(acknowledged < total, "killed mid-job: {before}");
    first.kill().await?;

    // Same data directory and gRPC address; a new HTTP port.
    let again_args = args(grpc.trim_start_matches("http://"));
    let second = ChildProcess::coordinator(
        COORDINATOR,
        &again_args.iter().map(String::as_str).collect::<Vec<_>>(),
    )
    .await?;
    let api = Api::new(&second.http);
    let resumed = api.job(&id).await?;
    assert!(
        resumed["tasks_done"].as_u64().unwrap() >= acknowledged,
        "no acknowledged pass is lost: {acknowledged} before, {resumed} after"
    );
    let local = render.local_exr().await?;
    let done = api.wait_done(&id).await?;
    assert_eq!(done["tasks_done"], total);
    assert_eq!(done["spp_reached"], 256);
    // Bits equal to the local render, sample counts included: a pass merged
    // twice or lost would change both.
    assert_same_image(&api.exr(&id).await?, &local)?;
    worker.stop().await?;
    second.kill().await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_worker_hands_its_task_back_at_once() -> Result<()> {
    // Leases that would take a minute to expire: the job can only finish in
    // time if the worker reports the abandoned task itself.
    let farm = InProcessCoordinator::start(|c| {
        c.scheduler.lease_timeout = Duration::from_secs(600);
    })
    .await?;
    let api = farm.api();
    let mut render = Render::small();
    render.width = 48;
    render.height = 48;
    render.tile_size = 48;
    render.spp = 64;
    render.pass_spp = 32;
    let id = api.submit_render(&render).await?;
    let mut leaving = ChildProcess::worker(WORKER, &farm.grpc, 1, "leaving")?;
    let deadline = std::time::Instant::now() + farm_tests::JOB_TIMEOUT;
    loop {
        let workers = api.workers().await?;
        let holding =
            workers.as_array().unwrap().iter().any(|w| {
                w["name"] == "leaving" && !w["current_tasks"].as_array().unwrap().is_empty()
            });
        if holding {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "worker never leased: {workers}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let pid = leaving.child.id().expect("running").to_string();
    let status = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()?;
    assert!(status.success());
    let exit = tokio::time::timeout(Duration::from_secs(30), leaving.child.wait()).await??;
    assert!(exit.success(), "clean exit on SIGTERM: {exit:?}");
    let survivor = InProcessWorker::start(&farm.grpc, 2, "survivor");
    let done = tokio::time::timeout(Duration::from_secs(120), api.wait_done(&id)).await??;
    assert_eq!(done["spp_reached"], 64);
    assert_same_image(&api.exr(&id).await?, &render.local_exr().await?)?;
    survivor.stop().await?;
    farm.stop().await
}

/// Renders a leased task with the core, as a worker would.
fn render_task(task: &farm_proto::v1::Task) -> Vec<u8> {
    use farm_core::scene::{Scene, SceneDesc};
    let t = task.tile.unwrap();
    let s = task.samples.unwrap();
    let settings: farm_core::RenderSettings = serde_json::from_slice(&task.settings_json).unwrap();
    let scene = Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap();
    farm_core::render::render_tile(
        &scene,
        &settings,
        farm_core::TileRect::new(t.x, t.y, t.width, t.height).unwrap(),
        farm_core::SampleRange::new(s.first, s.count).unwrap(),
    )
    .encode()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn early_pass_waits_for_its_predecessor_across_a_restart() -> Result<()> {
    use farm_proto::{FarmClient, v1};
    let dir = tempfile::tempdir()?;
    let mut render = Render::small();
    render.width = 16;
    render.height = 16;
    render.tile_size = 16;
    render.spp = 16;
    render.pass_spp = 8;

    let farm = InProcessCoordinator::start_in(dir.path(), |_| {}).await?;
    let api = farm.api();
    let id = api.submit_render(&render).await?;
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let register = hand_worker("by-hand");
    let me = client
        .register(register.clone())
        .await?
        .into_inner()
        .worker_id;
    let lease = |worker: String| v1::LeaseRequest {
        worker_id: worker,
        wait_ms: 5000,
    };
    let pass0 = client
        .lease(lease(me.clone()))
        .await?
        .into_inner()
        .task
        .unwrap();
    let pass1 = client
        .lease(lease(me.clone()))
        .await?
        .into_inner()
        .task
        .unwrap();
    assert_eq!(
        (pass0.samples.unwrap().first, pass1.samples.unwrap().first),
        (0, 8)
    );
    let result = |worker: &str, task: &v1::Task| v1::ResultRequest {
        worker_id: worker.to_string(),
        lease_id: task.lease_id.clone(),
        tile: task.tile,
        samples: task.samples,
        sums: render_task(task),
        rays: 0,
        render_ms: 0,
        sums_encoding: v1::SumsEncoding::Fixed.into(),
    };
    // Pass 1 first: acknowledged (stored durably) but not merged yet.
    client.submit_result(result(&me, &pass1)).await?;
    let job = api.job(&id).await?;
    assert_eq!(
        (job["tasks_done"].as_u64(), job["spp_reached"].as_u64()),
        (Some(1), Some(0))
    );
    drop(client);
    farm.stop().await?;

    let farm = InProcessCoordinator::start_in(dir.path(), |_| {}).await?;
    let api = farm.api();
    let job = api.job(&id).await?;
    assert_eq!(
        (job["tasks_done"].as_u64(), job["spp_reached"].as_u64()),
        (Some(1), Some(0))
    );
    let mut client = FarmClient::connect(farm.grpc.clone()).await?;
    let me = client.register(register).await?.into_inner().worker_id;
    // Only pass 0 is left to do; its merge pulls in the stored pass 1.
    let again = client
        .lease(lease(me.clone()))
        .await?
        .into_inner()
        .task
        .unwrap();
    assert_eq!(again.samples.unwrap().first, 0);
    client.submit_result(result(&me, &again)).await?;
    let done = api.wait_done(&id).await?;
    assert_eq!(done["spp_reached"], 16);
    assert_same_image(&api.exr(&id).await?, &render.local_exr().await?)?;
    farm.stop().await
}

#[tokio::test]
async fn a_job_resumed_by_another_renderer_build_says_it_mixes_two() -> Result<()> {
    let dir = tempfile::tempdir()?;
    // No workers: the job stays unfinished across the restarts.
    let farm = InProcessCoordinator::start_in(dir.path(), |_| {}).await?;
    let id = farm.api().submit_render(&Render::small()).await?;
    assert_eq!(
        farm.api().job(&id).await?["renderers"],
        serde_json::json!([farm_core::RENDERER])
    );
    farm.stop().await?;

    // As if an older build had started it: rewrite the stored record.
    let old = "farm-core 0.0.0+0123456789abcdef x86_64";
    {
        let store = farm_coordinator::store::Store::open(dir.path())?;
        let mut record = store.load()?.jobs.pop().expect("the job is stored");
        record.renderers = vec![old.to_string()];
        let mut txn = store.write()?;
        txn.put_job(&record)?;
        txn.commit()?;
    }
    // This build resumes it and says so, once, durably.
    for _ in 0..2 {
        let farm = InProcessCoordinator::start_in(dir.path(), |_| {}).await?;
        assert_eq!(
            farm.api().job(&id).await?["renderers"],
            serde_json::json!([old, farm_core::RENDERER])
        );
        // And so does its image, in the EXR header.
        let image = farm_core::output::exr::decode(&farm.api().exr(&id).await?)?;
        assert_eq!(
            image.attributes["renderers"],
            format!("{old}; {}", farm_core::RENDERER)
        );
        farm.stop().await?;
    }
    Ok(())
}
