//! Leases of several passes, against a real store in a temporary
//! directory: what a worker is handed, and what happens to a result that
//! overlaps passes done by another.

use std::time::Duration;

use farm_core::{RenderSettings, SampleRange, Scene, SceneDesc, TileRect, render_tile};
use farm_proto::v1;

use super::{ResultSubmission, Scheduler, SchedulerConfig, SumsEncoding};
use crate::api::{JobSpec, JobStateView};
use crate::auth::Tenant;
use crate::job::JobId;

/// One 8×8 tile of the Cornell box, 64 passes of one sample.
fn spec() -> JobSpec {
    JobSpec {
        tenant: Tenant::new("t").unwrap(),
        scene: "cornell-box".into(),
        settings: RenderSettings {
            width: 8,
            height: 8,
            ..serde_json::from_str(r#"{"width":8,"height":8}"#).unwrap()
        },
        spp: 64,
        pass_spp: 1,
        tile_size: 8,
        priority: 0,
        name: None,
    }
}

fn open(dir: &std::path::Path, lease_timeout: Duration, lease_target: Duration) -> Scheduler {
    Scheduler::open(
        dir,
        SchedulerConfig {
            lease_timeout,
            lease_target,
            audit_fraction: 0.0,
            ..SchedulerConfig::default()
        },
    )
    .unwrap()
}

fn range(task: &v1::Task) -> SampleRange {
    let s = task.samples.unwrap();
    SampleRange::new(s.first, s.count).unwrap()
}

/// Renders `task` for real and submits it as `worker`, packed, without a
/// render time.
async fn submit(
    scheduler: &Scheduler,
    scene: &Scene,
    worker: &str,
    task: &v1::Task,
) -> Result<bool, crate::error::FarmError> {
    submit_as(scheduler, scene, worker, task, SumsEncoding::Packed, 0).await
}

/// Renders `task` for real and submits it as `worker` in `encoding`,
/// stating `render_ms`.
async fn submit_as(
    scheduler: &Scheduler,
    scene: &Scene,
    worker: &str,
    task: &v1::Task,
    encoding: SumsEncoding,
    render_ms: u64,
) -> Result<bool, crate::error::FarmError> {
    let t = task.tile.unwrap();
    let rect = TileRect::new(t.x, t.y, t.width, t.height).unwrap();
    let settings: RenderSettings = serde_json::from_slice(&task.settings_json).unwrap();
    let sums = render_tile(scene, &settings, rect, range(task));
    let bytes = match encoding {
        SumsEncoding::Fixed => sums.encode(),
        SumsEncoding::Packed => sums.pack(),
    };
    scheduler
        .submit_result(ResultSubmission {
            worker_id: worker.into(),
            lease_id: task.lease_id.clone(),
            tile: task.tile,
            samples: task.samples,
            sums: bytes,
            encoding,
            rays: 0,
            render_ms,
        })
        .await
}

async fn lease(scheduler: &Scheduler, worker: &str) -> v1::Task {
    scheduler
        .lease(worker, Duration::from_millis(100))
        .await
        .unwrap()
        .expect("work is queued")
}

fn cornell() -> Scene {
    Scene::build(&SceneDesc::builtin("cornell-box").unwrap()).unwrap()
}

/// A worker without a rate gets one pass; once it has one, a lease covers
/// several consecutive passes of the tile, at most half of what is left
/// for each of the fleet's workers, and the job still completes with
/// every pass merged exactly once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_with_a_rate_is_leased_several_passes_of_a_tile() {
    let dir = tempfile::tempdir().unwrap();
    // Any measured rate asks for more passes than the share allows.
    let scheduler = open(
        dir.path(),
        Duration::from_secs(30),
        Duration::from_secs(1_000),
    );
    let scene = cornell();
    let job = scheduler.create_job(spec()).await.unwrap();
    let id: JobId = job.id.parse().unwrap();
    let worker = scheduler.register("w".into(), 1);
    let mut counts = Vec::new();
    let mut next = 0;
    while scheduler.job(id).unwrap().state != JobStateView::Done {
        let task = lease(&scheduler, &worker).await;
        let r = range(&task);
        assert_eq!(r.first(), next, "leases follow the tile's passes in order");
        next = r.end();
        counts.push(r.count());
        assert!(submit(&scheduler, &scene, &worker, &task).await.unwrap());
    }
    assert_eq!(counts[0], 1, "no rate yet: one pass ({counts:?})");
    assert!(counts[1] > 1, "with a rate, several ({counts:?})");
    // The share bound: at most half of what is left, with one worker.
    let mut left = 64;
    for &c in &counts {
        assert!(c <= left / 2 || c == 1, "{c} of {left} left: {counts:?}");
        left -= c;
    }
    assert_eq!(counts.iter().sum::<u32>(), 64);
    let done = scheduler.job(id).unwrap();
    assert_eq!((done.tasks_done, done.tasks_total), (64, 64));
}

/// A lease that expired is leased again in other groupings; its late
/// result, overlapping a pass another worker's result merged meanwhile,
/// is dropped whole (its passes are the same bits by determinism), and
/// those of its passes nobody else holds are leased again, so the job
/// still completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_result_overlapping_a_merged_pass_is_dropped_and_the_rest_leased_again() {
    let dir = tempfile::tempdir().unwrap();
    let scheduler = open(
        dir.path(),
        Duration::from_millis(200),
        Duration::from_secs(1_000),
    );
    let scene = cornell();
    let job = scheduler.create_job(spec()).await.unwrap();
    let id: JobId = job.id.parse().unwrap();
    let (a, b) = (
        scheduler.register("a".into(), 1),
        scheduler.register("b".into(), 1),
    );
    // `a` gets a rate, then a lease of several passes.
    let first = lease(&scheduler, &a).await;
    assert!(submit(&scheduler, &scene, &a, &first).await.unwrap());
    let late = lease(&scheduler, &a).await;
    let late_range = range(&late);
    assert!(late_range.count() > 1, "{late_range}");
    // It expires; `b` (no rate: one pass) takes its first pass and merges it.
    tokio::time::sleep(Duration::from_millis(300)).await;
    scheduler.expire_leases();
    let retry = lease(&scheduler, &b).await;
    assert_eq!(range(&retry).first(), late_range.first());
    assert_eq!(range(&retry).count(), 1);
    assert!(submit(&scheduler, &scene, &b, &retry).await.unwrap());
    // `a`'s late result overlaps the merged pass: dropped, not an error.
    assert!(!submit(&scheduler, &scene, &a, &late).await.unwrap());
    // Every other pass is still leased and merged; the job completes.
    let mut merged_from = range(&retry).end();
    while scheduler.job(id).unwrap().state != JobStateView::Done {
        let task = lease(&scheduler, &b).await;
        let r = range(&task);
        assert_eq!(r.first(), merged_from, "no pass is skipped or leased twice");
        merged_from = r.end();
        assert!(submit(&scheduler, &scene, &b, &task).await.unwrap());
    }
    assert_eq!(merged_from, 64);
    assert_eq!(scheduler.job(id).unwrap().tasks_done, 64);
}

/// A late result merges passes another worker's lease also covers, and
/// more: that lease's result is then dropped whole, and its passes the
/// late result did not cover are leased again (they are in no lease
/// any more), so the job completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn passes_of_a_result_dropped_for_overlap_are_leased_again() {
    let dir = tempfile::tempdir().unwrap();
    // A lease of about 4 s at the measured rate: leases grow with the rate.
    let scheduler = open(
        dir.path(),
        Duration::from_millis(200),
        Duration::from_secs(4),
    );
    let scene = cornell();
    let job = scheduler.create_job(spec()).await.unwrap();
    let id: JobId = job.id.parse().unwrap();
    let (a, b, c) = (
        scheduler.register("a".into(), 1),
        scheduler.register("b".into(), 1),
        scheduler.register("c".into(), 1),
    );
    // `a` and `c` get rates, `c` a higher one.
    for w in [&a, &c, &c] {
        let task = lease(&scheduler, w).await;
        assert!(submit(&scheduler, &scene, w, &task).await.unwrap());
    }
    // `a`'s lease expires and is taken over: one pass by `b`, the next
    // ones, more than `a` had, by `c`.
    let late = lease(&scheduler, &a).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    scheduler.expire_leases();
    let one = lease(&scheduler, &b).await;
    let wider = lease(&scheduler, &c).await;
    let (late_r, one_r, wider_r) = (range(&late), range(&one), range(&wider));
    assert_eq!(one_r.first(), late_r.first());
    assert!(
        wider_r.first() == one_r.end() && wider_r.end() > late_r.end(),
        "late {late_r}, one {one_r}, wider {wider_r}"
    );
    // The late result merges first; the two others are dropped.
    assert!(submit(&scheduler, &scene, &a, &late).await.unwrap());
    assert!(!submit(&scheduler, &scene, &c, &wider).await.unwrap());
    assert!(!submit(&scheduler, &scene, &b, &one).await.unwrap());
    // What `wider` covered beyond `late` is leased again, first.
    let again = lease(&scheduler, &b).await;
    assert_eq!(range(&again).first(), late_r.end());
    assert!(submit(&scheduler, &scene, &b, &again).await.unwrap());
    while scheduler.job(id).unwrap().state != JobStateView::Done {
        let task = lease(&scheduler, &c).await;
        assert!(submit(&scheduler, &scene, &c, &task).await.unwrap());
    }
    assert_eq!(scheduler.job(id).unwrap().tasks_done, 64);
}

/// A fleet larger than the committer's results rate allows for gets
/// longer leases: N workers ÷ `max_results_per_second` seconds, even when
/// `lease_target` alone would give one pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_grow_with_the_fleet_past_the_results_rate() {
    let scene = cornell();
    let mut first_multi = Vec::new();
    for max_results_per_second in [1e9, 1.0] {
        let dir = tempfile::tempdir().unwrap();
        let scheduler = Scheduler::open(
            dir.path(),
            SchedulerConfig {
                lease_target: Duration::from_millis(1),
                max_results_per_second,
                audit_fraction: 0.0,
                ..SchedulerConfig::default()
            },
        )
        .unwrap();
        // 4,096 passes for a fleet of ten: the share allows 200 a lease.
        scheduler
            .create_job(JobSpec {
                spp: 4096,
                ..spec()
            })
            .await
            .unwrap();
        let worker = scheduler.register("w".into(), 1);
        for i in 0..9 {
            scheduler.register(format!("idle-{i}"), 1);
        }
        let first = lease(&scheduler, &worker).await;
        assert!(submit(&scheduler, &scene, &worker, &first).await.unwrap());
        first_multi.push(range(&lease(&scheduler, &worker).await).count());
    }
    assert_eq!(
        first_multi[0], 1,
        "a 1 ms target is one pass: {first_multi:?}"
    );
    assert!(
        first_multi[1] > 1,
        "a 1000 s lease for the fleet: {first_multi:?}"
    );
}

/// Leases follow the rate at which a worker's results say it rendered
/// (samples ÷ render time), not the samples merged over a wall-clock
/// window: 64 samples in 1 s is 64 a second, so a 4 s lease is 4 one-
/// sample passes of the 8×8 tile; then 256 in 0.5 s moves the rate
/// halfway to 512 a second (288), 18 passes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_follow_the_render_time_results_state() {
    let dir = tempfile::tempdir().unwrap();
    let scheduler = open(dir.path(), Duration::from_secs(30), Duration::from_secs(4));
    let scene = cornell();
    scheduler.create_job(spec()).await.unwrap();
    let worker = scheduler.register("w".into(), 1);
    let mut counts = Vec::new();
    for render_ms in [1_000, 500, 0] {
        let task = lease(&scheduler, &worker).await;
        counts.push(range(&task).count());
        let merged = submit_as(
            &scheduler,
            &scene,
            &worker,
            &task,
            SumsEncoding::Packed,
            render_ms,
        )
        .await;
        assert!(merged.unwrap());
    }
    assert_eq!(counts, [1, 4, 18]);
}

/// Audits compare sums, not bytes: a result sent in the fixed encoding
/// and its audit sent packed agree, and nobody is struck.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_audit_in_the_other_encoding_agrees() {
    let dir = tempfile::tempdir().unwrap();
    let scheduler = Scheduler::open(
        dir.path(),
        SchedulerConfig {
            audit_fraction: 1.0,
            ..SchedulerConfig::default()
        },
    )
    .unwrap();
    let scene = cornell();
    let job = scheduler
        .create_job(JobSpec { spp: 1, ..spec() })
        .await
        .unwrap();
    let id: JobId = job.id.parse().unwrap();
    let (a, b) = (
        scheduler.register("a".into(), 1),
        scheduler.register("b".into(), 1),
    );
    let task = lease(&scheduler, &a).await;
    assert!(
        submit_as(&scheduler, &scene, &a, &task, SumsEncoding::Fixed, 10)
            .await
            .unwrap()
    );
    assert_eq!(scheduler.job(id).unwrap().state, JobStateView::Done);
    let audit = lease(&scheduler, &b).await;
    assert_eq!(audit.samples, task.samples, "the audit re-renders the task");
    let merged = submit_as(&scheduler, &scene, &b, &audit, SumsEncoding::Packed, 10).await;
    assert!(!merged.unwrap(), "an audit is not merged");
    let workers = scheduler.workers(None);
    assert!(
        workers
            .iter()
            .all(|w| w.strikes == 0 && w.audit_mismatches == 0),
        "{:?}",
        workers
            .iter()
            .map(|w| (w.strikes, w.audit_mismatches))
            .collect::<Vec<_>>()
    );
}

/// A worker's second lease (its prefetch) waits for the result of its
/// first, which gives it a rate, rather than take another single pass;
/// it is then sized by that rate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_prefetch_waits_for_the_first_result_and_is_sized_by_it() {
    let dir = tempfile::tempdir().unwrap();
    let scheduler = open(dir.path(), Duration::from_secs(30), Duration::from_secs(4));
    let scene = cornell();
    scheduler.create_job(spec()).await.unwrap();
    let worker = scheduler.register("w".into(), 1);
    let first = lease(&scheduler, &worker).await;
    assert_eq!(range(&first).count(), 1, "no rate yet: one pass");
    let prefetch = {
        let (scheduler, worker) = (scheduler.clone(), worker.clone());
        tokio::spawn(async move { scheduler.lease(&worker, Duration::from_secs(5)).await })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!prefetch.is_finished(), "it waits for the first result");
    let merged = submit_as(
        &scheduler,
        &scene,
        &worker,
        &first,
        SumsEncoding::Packed,
        1_000,
    )
    .await;
    assert!(merged.unwrap());
    let task = prefetch
        .await
        .unwrap()
        .unwrap()
        .expect("a lease once the result is in");
    // 64 samples a second for 4 s: four one-sample passes.
    assert_eq!(range(&task).count(), 4);
}

/// It waits at most `lease_target`: a client that holds several leases
/// before it reports still gets them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_lease_without_a_result_comes_after_the_lease_target() {
    let dir = tempfile::tempdir().unwrap();
    let scheduler = open(
        dir.path(),
        Duration::from_secs(30),
        Duration::from_millis(200),
    );
    scheduler.create_job(spec()).await.unwrap();
    let worker = scheduler.register("w".into(), 1);
    let first = lease(&scheduler, &worker).await;
    let second = scheduler
        .lease(&worker, Duration::from_secs(5))
        .await
        .unwrap()
        .expect("leased after the wait for a rate");
    assert_eq!(range(&second).first(), range(&first).end());
    assert_eq!(range(&second).count(), 1, "still no rate: one pass");
}

/// In a job's tail (less queued than two shortest leases per worker), a
/// worker still rendering gets no second lease to hold behind its first:
/// the rest goes to workers with nothing to render. Once its lease ends,
/// it gets work again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_the_tail_a_rendering_worker_gets_no_second_lease() {
    let dir = tempfile::tempdir().unwrap();
    // Shortest lease: 2 workers / (10 × 0.05 results/s) = 4 s, far more
    // than the whole job at the rate below.
    let scheduler = Scheduler::open(
        dir.path(),
        SchedulerConfig {
            lease_target: Duration::from_millis(1),
            max_results_per_second: 0.05,
            max_lease_passes: 8,
            audit_fraction: 0.0,
            ..SchedulerConfig::default()
        },
    )
    .unwrap();
    let scene = cornell();
    scheduler.create_job(spec()).await.unwrap();
    let (a, b) = (
        scheduler.register("a".into(), 1),
        scheduler.register("b".into(), 1),
    );
    // `a` gets a rate (64 samples in 1 ms), then a lease of 8 passes.
    let first = lease(&scheduler, &a).await;
    let merged = submit_as(&scheduler, &scene, &a, &first, SumsEncoding::Packed, 1).await;
    assert!(merged.unwrap());
    let held = lease(&scheduler, &a).await;
    assert_eq!(range(&held).count(), 8);
    let second = scheduler
        .lease(&a, Duration::from_millis(300))
        .await
        .unwrap();
    assert!(second.is_none(), "no second lease in the tail: {second:?}");
    // `b`, with nothing to render, still gets work.
    assert!(
        scheduler
            .lease(&b, Duration::from_millis(300))
            .await
            .unwrap()
            .is_some()
    );
    let merged = submit_as(&scheduler, &scene, &a, &held, SumsEncoding::Packed, 1).await;
    assert!(merged.unwrap());
    assert!(
        scheduler
            .lease(&a, Duration::from_millis(300))
            .await
            .unwrap()
            .is_some()
    );
}
