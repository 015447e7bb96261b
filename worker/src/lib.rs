//! The render farm worker: registers with a coordinator, leases tasks (one
//! tile × one sample range), renders them with `farm-core` on its own rayon
//! pool, heartbeats while rendering and returns the sums. It leases the
//! next task while one renders (prefetch), so no core waits for a lease
//! round trip between tasks, and uploads results in the background.
//!
//! [`run`] works until its shutdown future completes; the `worker` binary is
//! a thin command line over it (see [`cli`]).

pub mod backoff;
pub mod cache;
pub mod cli;
pub mod connection;

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use farm_core::import::ImportLimits;
use farm_core::render::render_tile_cancellable;
use farm_core::scene::{Scene, content_hash};
use farm_core::{RenderSettings, SampleRange, TileRect};
use farm_proto::v1::{self, FailureKind};
use thiserror::Error;
use tonic::{Code, Status};

use crate::backoff::Backoff;
use crate::cache::SceneCache;
use crate::connection::Client;

/// How a worker is set up.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// gRPC URL of the coordinator, e.g. `http://127.0.0.1:50051`.
    pub coordinator: String,
    /// Render threads (size of the worker's rayon pool).
    pub threads: usize,
    /// Name the coordinator shows.
    pub name: String,
    /// How long one lease long-poll may wait for work.
    pub lease_wait: Duration,
    /// Built scenes kept in memory.
    pub scene_cache: usize,
    /// First delay between retries when the coordinator is unreachable.
    pub backoff_base: Duration,
    /// Largest delay between retries.
    pub backoff_cap: Duration,
    /// Token presented to a coordinator that asks for one.
    pub token: Option<String>,
    /// Largest gRPC message sent or accepted; must be at least the
    /// coordinator's for large tiles.
    pub max_message_bytes: usize,
    /// TLS towards an `https://` coordinator; `None`: plaintext.
    pub tls: Option<connection::WorkerTls>,
    /// Lease the next task while one renders, so the cores do not idle
    /// for a lease round trip between tasks. Off: one task at a time.
    pub prefetch: bool,
}

impl WorkerConfig {
    pub fn new(coordinator: impl Into<String>) -> Self {
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "worker".into());
        Self {
            coordinator: coordinator.into(),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            name: format!("{host}-{}", std::process::id()),
            lease_wait: Duration::from_secs(5),
            scene_cache: 8,
            backoff_base: Duration::from_millis(100),
            backoff_cap: Duration::from_secs(3),
            token: None,
            max_message_bytes: farm_proto::MAX_MESSAGE_BYTES,
            tls: None,
            prefetch: true,
        }
    }
}

#[derive(Debug, Error)]
pub enum WorkerError {
    #[error("invalid coordinator address `{0}`: {1}")]
    Endpoint(String, String),
    #[error("cannot start render threads: {0}")]
    Pool(#[from] rayon::ThreadPoolBuildError),
    #[error("the coordinator quarantined this worker: {0}")]
    Quarantined(String),
    #[error("the coordinator refused this worker's credentials: {0}")]
    Unauthenticated(String),
    /// The coordinator runs another build of the renderer
    /// (`farm_core::RENDERER`): this worker's images would not match.
    #[error("the coordinator refused this worker's renderer: {0}")]
    WrongRenderer(String),
    #[error("the worker token contains characters a gRPC header cannot carry")]
    Token,
    #[error("TLS: {0}")]
    Tls(String),
}

/// Why a step of the loop did not complete.
enum StepError {
    /// The coordinator is unreachable or answered with a transient error: back off.
    Retry(Status),
    /// Stop the worker.
    Fatal(WorkerError),
}

impl From<Status> for StepError {
    fn from(s: Status) -> Self {
        if let Some(problem) = connection::certificate_problem(&s) {
            // The same certificates fail the same way on every attempt:
            // stop with the reason (a supervisor shows it) instead of
            // retrying unseen.
            StepError::Fatal(WorkerError::Tls(problem))
        } else if s.code() == Code::PermissionDenied {
            StepError::Fatal(WorkerError::Quarantined(s.message().to_string()))
        } else if s.code() == Code::Unauthenticated {
            // Retrying with the same credentials cannot succeed.
            StepError::Fatal(WorkerError::Unauthenticated(s.message().to_string()))
        } else {
            StepError::Retry(s)
        }
    }
}

type Shutdown<'a> = Pin<&'a mut (dyn Future<Output = ()> + Send)>;

/// Works for the coordinator until `shutdown` completes. A task being
/// rendered then is abandoned and reported as such.
pub async fn run(
    config: WorkerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), WorkerError> {
    let client = connection::client(&config)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(config.threads.max(1))
        .thread_name(|i| format!("render-{i}"))
        .build()?;
    let mut worker = Worker {
        client,
        pool: Arc::new(pool),
        cache: SceneCache::new(config.scene_cache),
        backoff: Backoff::new(config.backoff_base, config.backoff_cap),
        id: None,
        heartbeat: Duration::from_secs(5),
        uploads: tokio::task::JoinSet::new(),
        next: Next::Nothing,
        config,
    };
    let mut shutdown: Pin<Box<dyn Future<Output = ()> + Send + '_>> = Box::pin(shutdown);
    loop {
        match worker.step(shutdown.as_mut()).await {
            Ok(Step::Continue) => worker.backoff.reset(),
            Ok(Step::Shutdown) => break,
            Err(StepError::Fatal(e)) => return Err(e),
            Err(StepError::Retry(status)) => {
                let delay = worker.backoff.next_delay();
                tracing::warn!(code = ?status.code(), error = %status.message(), ?delay, "coordinator call failed; retrying");
                tokio::select! {
                    _ = &mut shutdown => break,
                    _ = tokio::time::sleep(delay) => {}
                }
            }
        }
    }
    worker.drain_uploads().await;
    tracing::info!(name = %worker.config.name, "worker stopped");
    Ok(())
}

enum Step {
    Continue,
    Shutdown,
}

struct Worker {
    /// gRPC client of the coordinator (cheap to clone).
    client: Client,
    /// Render threads; tasks run inside `pool.install`.
    pool: Arc<rayon::ThreadPool>,
    /// Built scenes by hash.
    cache: SceneCache,
    /// Delay policy for unreachable coordinators.
    backoff: Backoff,
    /// Id given by the coordinator; `None` until registered (again).
    id: Option<String>,
    /// Heartbeat period the coordinator asked for.
    heartbeat: Duration,
    /// Results being delivered in the background.
    uploads: tokio::task::JoinSet<Result<(), Status>>,
    /// The next task, leased while the last one rendered (prefetch).
    next: Next,
    config: WorkerConfig,
}

/// A lease call whose answer has not arrived.
type LeaseCall =
    Pin<Box<dyn Future<Output = Result<tonic::Response<v1::LeaseResponse>, Status>> + Send>>;

/// What the worker holds of its next task.
enum Next {
    Nothing,
    /// A lease call (a long poll) made during a render, still open.
    Asked(LeaseCall),
    /// A task leased during a render, heartbeated until it starts.
    Leased(v1::Task),
}

/// How long a shutting-down worker waits for the answer to a prefetch
/// lease call, so that a lease granted at that moment is given back rather
/// than left to expire.
const PREFETCH_ANSWER_WAIT: Duration = Duration::from_millis(500);

/// The task a lease call in flight at shutdown grants, if it answers
/// within [`PREFETCH_ANSWER_WAIT`] (a grant is answered at once; a long
/// poll with nothing to grant is cancelled by dropping it).
async fn granted_at_shutdown(call: LeaseCall) -> Option<v1::Task> {
    match tokio::time::timeout(PREFETCH_ANSWER_WAIT, call).await {
        Ok(Ok(r)) => r.into_inner().task,
        _ => None,
    }
}

/// Results delivered in the background at once; one more renders meanwhile.
const MAX_UPLOADS: usize = 2;

/// Sends a result, retrying while the coordinator is unreachable. Returns the
/// coordinator's refusal, if any.
async fn deliver(
    mut client: Client,
    request: v1::ResultRequest,
    mut backoff: Backoff,
) -> Result<(), Status> {
    // Past this, the lease has long expired and someone else has the task.
    let give_up = Instant::now() + Duration::from_secs(120);
    loop {
        match client.submit_result(request.clone()).await {
            Ok(_) => return Ok(()),
            Err(s)
                if matches!(
                    s.code(),
                    Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded
                ) && Instant::now() < give_up =>
            {
                let delay = backoff.next_delay();
                tracing::warn!(error = %s.message(), ?delay, "result not delivered; retrying");
                tokio::time::sleep(delay).await;
            }
            Err(s) => {
                tracing::warn!(code = ?s.code(), error = %s.message(), "result refused");
                return Err(s);
            }
        }
    }
}

/// One leased task, parsed.
struct Job {
    /// Named in heartbeats, the result and failure reports.
    lease: String,
    /// Which scene to fetch (or take from the cache).
    scene_hash: String,
    /// Everything a sample depends on besides the scene.
    settings: RenderSettings,
    /// The tile and sample range to render.
    rect: TileRect,
    range: SampleRange,
}

impl Worker {
    async fn step(&mut self, mut shutdown: Shutdown<'_>) -> Result<Step, StepError> {
        self.reap_uploads()?;
        let id = match &self.id {
            Some(id) => id.clone(),
            None => {
                let r = tokio::select! {
                    _ = &mut shutdown => return Ok(Step::Shutdown),
                    r = self.client.register(v1::RegisterRequest {
                        name: self.config.name.clone(),
                        threads: self.config.threads as u32,
                        version: env!("CARGO_PKG_VERSION").to_string(),
                        renderer: farm_core::RENDERER.to_string(),
                    }) => match r {
                        Ok(r) => r.into_inner(),
                        // This build is refused on every attempt: stop with
                        // the reason (a supervisor shows it).
                        Err(s) if s.code() == Code::FailedPrecondition => {
                            return Err(StepError::Fatal(WorkerError::WrongRenderer(
                                s.message().to_string(),
                            )));
                        }
                        Err(s) => return Err(s.into()),
                    },
                };
                tracing::info!(worker_id = %r.worker_id, "registered");
                self.heartbeat = Duration::from_millis(r.heartbeat_interval_ms.max(20) as u64);
                self.id = Some(r.worker_id.clone());
                r.worker_id
            }
        };
        let mut call = match std::mem::replace(&mut self.next, Next::Nothing) {
            Next::Leased(task) => return self.work(&id, task, shutdown).await,
            Next::Asked(call) => call,
            Next::Nothing => self.lease_call(&id),
        };
        let leased = tokio::select! {
            _ = &mut shutdown => {
                // As in `work`: a lease granted just now is given back.
                if let Some(task) = granted_at_shutdown(call).await {
                    self.report(&id, &task.lease_id, FailureKind::Abandoned, "worker shutting down".into())
                        .await;
                }
                return Ok(Step::Shutdown);
            }
            r = &mut call => r,
        };
        let task = match leased {
            Ok(r) => r.into_inner().task,
            Err(s) if s.code() == Code::NotFound => {
                tracing::info!("coordinator forgot this worker (restarted?); registering again");
                self.id = None;
                return Ok(Step::Continue);
            }
            Err(s) => return Err(s.into()),
        };
        let Some(task) = task else {
            return Ok(Step::Continue);
        };
        self.work(&id, task, shutdown).await
    }

    /// A lease call of its own (the client is cheap to clone), so it can
    /// stay open while a render runs.
    fn lease_call(&self, worker_id: &str) -> LeaseCall {
        let mut client = self.client.clone();
        let request = v1::LeaseRequest {
            worker_id: worker_id.to_string(),
            wait_ms: self.config.lease_wait.as_millis() as u32,
        };
        Box::pin(async move { client.lease(request).await })
    }

    async fn work(
        &mut self,
        worker_id: &str,
        task: v1::Task,
        mut shutdown: Shutdown<'_>,
    ) -> Result<Step, StepError> {
        let lease = task.lease_id.clone();
        let job = match parse_task(task) {
            Ok(j) => j,
            Err(message) => {
                self.report(worker_id, &lease, FailureKind::Failed, message)
                    .await;
                return Ok(Step::Continue);
            }
        };
        let scene = match self.scene(&job.scene_hash).await {
            Ok(s) => s,
            Err(SceneFetchError::Transport(s)) => {
                // The lease expires on its own if we cannot reach the coordinator.
                return Err(s.into());
            }
            Err(SceneFetchError::Invalid(message)) => {
                self.report(worker_id, &lease, FailureKind::Failed, message)
                    .await;
                return Ok(Step::Continue);
            }
        };

        let cancel = Arc::new(AtomicBool::new(false));
        let started = Instant::now();
        let render = {
            let (pool, cancel, scene) = (self.pool.clone(), cancel.clone(), scene.clone());
            let (settings, rect, range) = (job.settings.clone(), job.rect, job.range);
            // CPU-bound: on a blocking thread that hands it to our rayon pool,
            // never on the runtime's threads.
            tokio::task::spawn_blocking(move || {
                pool.install(|| {
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        render_tile_cancellable(&scene, &settings, rect, range, &cancel)
                    }))
                })
            })
        };
        tokio::pin!(render);
        // Prefetch: the next lease is asked for while this task renders.
        // A long poll that ends empty is asked again; one that fails is
        // left for the next step, which backs off.
        let mut asked: Option<LeaseCall> = None;
        let mut leased: Option<v1::Task> = None;
        match std::mem::replace(&mut self.next, Next::Nothing) {
            Next::Asked(call) => asked = Some(call),
            Next::Leased(task) => leased = Some(task),
            Next::Nothing if self.config.prefetch => asked = Some(self.lease_call(worker_id)),
            Next::Nothing => {}
        }
        let mut ticks =
            tokio::time::interval_at(tokio::time::Instant::now() + self.heartbeat, self.heartbeat);
        let mut shutting_down = false;
        let mut abandoned = false;
        let rendered = loop {
            tokio::select! {
                r = &mut render => break r,
                r = async { asked.as_mut().expect("guarded").await }, if asked.is_some() => {
                    asked = None;
                    match r.map(|r| r.into_inner().task) {
                        Ok(Some(task)) => leased = Some(task),
                        Ok(None) if !shutting_down && !abandoned => {
                            asked = Some(self.lease_call(worker_id));
                        }
                        Ok(None) => {}
                        Err(s) => tracing::debug!(error = %s, "prefetch lease failed"),
                    }
                }
                _ = &mut shutdown, if !shutting_down => {
                    tracing::info!(lease = %job.lease, "shutting down: abandoning task");
                    shutting_down = true;
                    cancel.store(true, Ordering::Relaxed);
                }
                _ = ticks.tick(), if !shutting_down && !abandoned => {
                    let mut lease_ids = vec![job.lease.clone()];
                    lease_ids.extend(leased.as_ref().map(|t| t.lease_id.clone()));
                    let hb = self.client.heartbeat(v1::HeartbeatRequest {
                        worker_id: worker_id.to_string(),
                        lease_ids,
                    });
                    match tokio::time::timeout(self.heartbeat * 2, hb).await {
                        Ok(Ok(r)) => {
                            let abandon = &r.get_ref().abandon_lease_ids;
                            if leased.as_ref().is_some_and(|t| abandon.contains(&t.lease_id)) {
                                leased = None;
                            }
                            if abandon.contains(&job.lease) {
                                tracing::info!(lease = %job.lease, "coordinator says abandon");
                                abandoned = true;
                                cancel.store(true, Ordering::Relaxed);
                            }
                        }
                        Ok(Err(s)) if s.code() == Code::NotFound => {
                            // The coordinator restarted: the leases are gone.
                            self.id = None;
                            abandoned = true;
                            (asked, leased) = (None, None);
                            cancel.store(true, Ordering::Relaxed);
                        }
                        // Unreachable: keep rendering; the result may still be accepted.
                        Ok(Err(s)) => tracing::debug!(error = %s, "heartbeat failed"),
                        Err(_) => tracing::debug!("heartbeat timed out"),
                    }
                }
            }
        };
        if shutting_down {
            // A prefetch the coordinator may have granted already is
            // given back too.
            if let (None, Some(call)) = (&leased, asked) {
                leased = granted_at_shutdown(call).await;
            }
            for lease in std::iter::once(job.lease.clone()).chain(leased.map(|t| t.lease_id)) {
                self.report(
                    worker_id,
                    &lease,
                    FailureKind::Abandoned,
                    "worker shutting down".into(),
                )
                .await;
            }
            return Ok(Step::Shutdown);
        }
        // What was prefetched is for the next step (under this worker id
        // only: after a re-registration the leases are gone).
        if self.id.is_some() {
            self.next = match (leased, asked) {
                (Some(task), _) => Next::Leased(task),
                (None, Some(call)) => Next::Asked(call),
                (None, None) => Next::Nothing,
            };
        }
        let (sums, stats) = match rendered {
            Ok(Ok(Some(r))) => r,
            Ok(Ok(None)) => return Ok(Step::Continue),
            Ok(Err(panic)) => {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                self.report(
                    worker_id,
                    &job.lease,
                    FailureKind::Failed,
                    format!("render panicked: {message}"),
                )
                .await;
                return Ok(Step::Continue);
            }
            Err(e) => {
                self.report(
                    worker_id,
                    &job.lease,
                    FailureKind::Failed,
                    format!("render thread failed: {e}"),
                )
                .await;
                return Ok(Step::Continue);
            }
        };
        if abandoned {
            return Ok(Step::Continue);
        }
        let request = v1::ResultRequest {
            worker_id: worker_id.to_string(),
            lease_id: job.lease.clone(),
            tile: Some(v1::Rect {
                x: job.rect.x(),
                y: job.rect.y(),
                width: job.rect.width(),
                height: job.rect.height(),
            }),
            samples: Some(v1::SampleRange {
                first: job.range.first(),
                count: job.range.count(),
            }),
            sums: sums.pack(),
            sums_encoding: v1::SumsEncoding::Packed.into(),
            rays: stats.rays,
            render_ms: started.elapsed().as_millis() as u64,
        };
        self.submit(request).await
    }

    /// Hands a result to a background upload and returns at once, so the
    /// next task renders while this one is merged and committed. At most
    /// [`MAX_UPLOADS`] are in flight.
    async fn submit(&mut self, request: v1::ResultRequest) -> Result<Step, StepError> {
        while self.uploads.len() >= MAX_UPLOADS {
            if let Some(r) = self.uploads.join_next().await {
                self.uploaded(r)?;
            }
        }
        let (client, base, cap) = (
            self.client.clone(),
            self.config.backoff_base,
            self.config.backoff_cap,
        );
        self.uploads
            .spawn(deliver(client, request, Backoff::new(base, cap)));
        Ok(Step::Continue)
    }

    /// Takes note of finished uploads.
    fn reap_uploads(&mut self) -> Result<(), StepError> {
        while let Some(r) = self.uploads.try_join_next() {
            self.uploaded(r)?;
        }
        Ok(())
    }

    fn uploaded(
        &mut self,
        r: Result<Result<(), Status>, tokio::task::JoinError>,
    ) -> Result<(), StepError> {
        match r {
            Ok(Ok(())) => Ok(()),
            Ok(Err(s)) if s.code() == Code::PermissionDenied => Err(s.into()),
            Ok(Err(s)) => {
                if s.message().contains("unknown worker") {
                    self.id = None;
                }
                Ok(())
            }
            Err(e) => {
                tracing::warn!(error = %e, "upload task failed");
                Ok(())
            }
        }
    }

    /// Waits (bounded) for results still being uploaded.
    async fn drain_uploads(&mut self) {
        let wait = async {
            while let Some(r) = self.uploads.join_next().await {
                let _ = self.uploaded(r);
            }
        };
        if tokio::time::timeout(Duration::from_secs(10), wait)
            .await
            .is_err()
        {
            tracing::warn!("results still undelivered at shutdown");
        }
    }

    /// Best-effort report that a task will not be finished.
    async fn report(&mut self, worker_id: &str, lease: &str, kind: FailureKind, message: String) {
        // Abandoning a task at shutdown is routine (the coordinator leases
        // it again); a failed render is worth a warning.
        if kind == FailureKind::Abandoned {
            tracing::info!(lease, ?kind, %message, "giving up task");
        } else {
            tracing::warn!(lease, ?kind, %message, "giving up task");
        }
        let call = self.client.report_failure(v1::FailureRequest {
            worker_id: worker_id.to_string(),
            lease_id: lease.to_string(),
            kind: kind as i32,
            message,
        });
        match tokio::time::timeout(Duration::from_secs(3), call).await {
            Ok(Ok(_)) => {}
            Ok(Err(s)) => tracing::warn!(error = %s, "failure report refused"),
            Err(_) => tracing::warn!("failure report timed out"),
        }
    }

    /// The built scene with this hash, fetched and built once.
    async fn scene(&mut self, hash: &str) -> Result<Arc<Scene>, SceneFetchError> {
        if let Some(scene) = self.cache.get(hash) {
            return Ok(scene);
        }
        let mut stream = self
            .client
            .fetch_scene(v1::FetchSceneRequest {
                hash: hash.to_string(),
            })
            .await
            .map_err(SceneFetchError::from_status)?
            .into_inner();
        let mut bytes = Vec::new();
        while let Some(chunk) = stream
            .message()
            .await
            .map_err(SceneFetchError::from_status)?
        {
            if bytes.is_empty() {
                bytes.reserve(chunk.total_size.min(1 << 30) as usize);
            }
            bytes.extend_from_slice(&chunk.data);
        }
        let got = content_hash(&bytes);
        if got != hash {
            return Err(SceneFetchError::Invalid(format!(
                "scene {hash}: received bytes hash to {got}"
            )));
        }
        let t = Instant::now();
        // On an import thread, whose stack holds the deepest nesting a
        // coordinator may accept (a blocking-pool thread's 2 MiB does not).
        let (done, built) = tokio::sync::oneshot::channel();
        farm_core::import::import_thread("scene-import")
            .spawn(move || {
                // The coordinator checked the upload against its limits; any format it took loads here.
                let build = || {
                    let desc =
                        farm_core::import::load(None, &bytes, &ImportLimits::already_checked())
                            .map_err(|e| e.to_string())?;
                    Scene::build(&desc).map_err(|e| e.to_string())
                };
                let _ = done.send(build());
            })
            .map_err(|e| SceneFetchError::Invalid(format!("scene build thread: {e}")))?;
        let scene = built
            .await
            .map_err(|_| SceneFetchError::Invalid("scene build thread failed".into()))?
            .map_err(|e| SceneFetchError::Invalid(format!("scene {hash}: {e}")))?;
        tracing::info!(
            hash,
            build_ms = t.elapsed().as_millis() as u64,
            "scene built"
        );
        let scene = Arc::new(scene);
        self.cache.insert(hash.to_string(), scene.clone());
        Ok(scene)
    }
}

enum SceneFetchError {
    Transport(Status),
    Invalid(String),
}

impl SceneFetchError {
    fn from_status(s: Status) -> Self {
        match s.code() {
            Code::NotFound | Code::InvalidArgument => {
                SceneFetchError::Invalid(format!("scene fetch: {}", s.message()))
            }
            _ => SceneFetchError::Transport(s),
        }
    }
}

fn parse_task(task: v1::Task) -> Result<Job, String> {
    let settings: RenderSettings = serde_json::from_slice(&task.settings_json)
        .map_err(|e| format!("task settings do not parse: {e}"))?;
    let rect = task
        .tile
        .and_then(|r| TileRect::new(r.x, r.y, r.width, r.height))
        .ok_or("task has no valid tile")?;
    let range = task
        .samples
        .and_then(|s| SampleRange::new(s.first, s.count))
        .ok_or("task has no valid sample range")?;
    Ok(Job {
        lease: task.lease_id,
        scene_hash: task.scene_hash,
        settings,
        rect,
        range,
    })
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use farm_proto::{Farm, FarmServer};
    use tonic::{Request, Response};

    use super::*;

    /// What a coordinator of another renderer build answers: every
    /// registration refused with `FAILED_PRECONDITION`, as the real one does
    /// (its message names both builds); nothing else is ever reached.
    struct OtherBuild {
        registrations: Arc<AtomicUsize>,
    }

    const REFUSAL: &str = "this farm merges farm-core 0.0.0+other x86_64";

    #[tonic::async_trait]
    impl Farm for OtherBuild {
        async fn register(
            &self,
            _: Request<v1::RegisterRequest>,
        ) -> Result<Response<v1::RegisterResponse>, Status> {
            self.registrations.fetch_add(1, Ordering::SeqCst);
            Err(Status::failed_precondition(REFUSAL))
        }

        async fn lease(
            &self,
            _: Request<v1::LeaseRequest>,
        ) -> Result<Response<v1::LeaseResponse>, Status> {
            Err(Status::unimplemented("never registered"))
        }

        async fn heartbeat(
            &self,
            _: Request<v1::HeartbeatRequest>,
        ) -> Result<Response<v1::HeartbeatResponse>, Status> {
            Err(Status::unimplemented("never registered"))
        }

        async fn submit_result(
            &self,
            _: Request<v1::ResultRequest>,
        ) -> Result<Response<v1::ResultResponse>, Status> {
            Err(Status::unimplemented("never registered"))
        }

        async fn report_failure(
            &self,
            _: Request<v1::FailureRequest>,
        ) -> Result<Response<v1::FailureResponse>, Status> {
            Err(Status::unimplemented("never registered"))
        }

        type FetchSceneStream = tonic::codegen::BoxStream<v1::SceneChunk>;

        async fn fetch_scene(
            &self,
            _: Request<v1::FetchSceneRequest>,
        ) -> Result<Response<Self::FetchSceneStream>, Status> {
            Err(Status::unimplemented("never registered"))
        }
    }

    /// A worker whose renderer build the coordinator refuses stops, with
    /// the coordinator's reason, after one attempt: retrying could never
    /// succeed, and a supervisor should show why it exited.
    #[tokio::test]
    async fn a_worker_refused_for_its_renderer_build_stops_with_the_reason() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let registrations = Arc::new(AtomicUsize::new(0));
        let service = FarmServer::new(OtherBuild {
            registrations: registrations.clone(),
        });
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
        );
        let config = WorkerConfig {
            threads: 1,
            backoff_base: Duration::from_millis(10),
            backoff_cap: Duration::from_millis(50),
            ..WorkerConfig::new(format!("http://{address}"))
        };
        let ended =
            tokio::time::timeout(Duration::from_secs(30), run(config, std::future::pending()))
                .await
                .expect("a refused worker stops within 30 s instead of retrying");
        match ended {
            Err(WorkerError::WrongRenderer(reason)) => assert!(
                reason.contains(REFUSAL),
                "the reason is the coordinator's: {reason}"
            ),
            other => panic!("expected WrongRenderer, got {other:?}"),
        }
        assert_eq!(
            registrations.load(Ordering::SeqCst),
            1,
            "one attempt, no retries"
        );
    }

    /// A coordinator that leases 64² × 64-spp tasks of the Cornell box
    /// forever and notes when each lease call and each result arrive.
    struct Ledger {
        scene: Vec<u8>,
        /// When the ledger started.
        epoch: Instant,
        granted: AtomicUsize,
        /// Results and failure reports received.
        finished: AtomicUsize,
        /// Arrival of each lease call, in order.
        leases_at: std::sync::Mutex<Vec<Duration>>,
        /// Per lease number: (arrival of its result, its render time).
        results: std::sync::Mutex<std::collections::BTreeMap<usize, (Duration, Duration)>>,
    }

    impl Ledger {
        fn new() -> Ledger {
            Ledger {
                scene: farm_core::SceneDesc::builtin("cornell-box")
                    .unwrap()
                    .to_json(),
                epoch: Instant::now(),
                granted: AtomicUsize::new(0),
                finished: AtomicUsize::new(0),
                leases_at: std::sync::Mutex::new(Vec::new()),
                results: std::sync::Mutex::new(Default::default()),
            }
        }
    }

    /// The served side of a shared [`Ledger`].
    struct LedgerService(Arc<Ledger>);

    impl std::ops::Deref for LedgerService {
        type Target = Ledger;
        fn deref(&self) -> &Ledger {
            &self.0
        }
    }

    #[tonic::async_trait]
    impl Farm for LedgerService {
        async fn register(
            &self,
            _: Request<v1::RegisterRequest>,
        ) -> Result<Response<v1::RegisterResponse>, Status> {
            Ok(Response::new(v1::RegisterResponse {
                worker_id: "w".into(),
                heartbeat_interval_ms: 50,
                lease_timeout_ms: 10_000,
            }))
        }

        async fn lease(
            &self,
            _: Request<v1::LeaseRequest>,
        ) -> Result<Response<v1::LeaseResponse>, Status> {
            self.leases_at.lock().unwrap().push(self.epoch.elapsed());
            let n = self.granted.fetch_add(1, Ordering::SeqCst);
            let settings = RenderSettings {
                width: 64,
                height: 64,
                ..serde_json::from_str(r#"{"width":64,"height":64}"#).unwrap()
            };
            Ok(Response::new(v1::LeaseResponse {
                task: Some(v1::Task {
                    lease_id: format!("lease-{n}"),
                    job_id: "1".into(),
                    scene_hash: content_hash(&self.scene),
                    settings_json: serde_json::to_vec(&settings).unwrap(),
                    tile: Some(v1::Rect {
                        x: 0,
                        y: 0,
                        width: 64,
                        height: 64,
                    }),
                    samples: Some(v1::SampleRange {
                        first: 64 * n as u32,
                        count: 64,
                    }),
                    lease_timeout_ms: 10_000,
                }),
            }))
        }

        async fn heartbeat(
            &self,
            _: Request<v1::HeartbeatRequest>,
        ) -> Result<Response<v1::HeartbeatResponse>, Status> {
            Ok(Response::new(v1::HeartbeatResponse {
                abandon_lease_ids: Vec::new(),
                lease_timeout_ms: 10_000,
            }))
        }

        async fn submit_result(
            &self,
            request: Request<v1::ResultRequest>,
        ) -> Result<Response<v1::ResultResponse>, Status> {
            let r = request.into_inner();
            let n: usize = r.lease_id.trim_start_matches("lease-").parse().unwrap();
            let render = Duration::from_millis(r.render_ms);
            self.results
                .lock()
                .unwrap()
                .insert(n, (self.epoch.elapsed(), render));
            self.finished.fetch_add(1, Ordering::SeqCst);
            Ok(Response::new(v1::ResultResponse { merged: true }))
        }

        async fn report_failure(
            &self,
            _: Request<v1::FailureRequest>,
        ) -> Result<Response<v1::FailureResponse>, Status> {
            self.finished.fetch_add(1, Ordering::SeqCst);
            Ok(Response::new(v1::FailureResponse {}))
        }

        type FetchSceneStream = std::pin::Pin<
            Box<dyn futures_util::Stream<Item = Result<v1::SceneChunk, Status>> + Send>,
        >;

        async fn fetch_scene(
            &self,
            _: Request<v1::FetchSceneRequest>,
        ) -> Result<Response<Self::FetchSceneStream>, Status> {
            let chunk = v1::SceneChunk {
                total_size: self.scene.len() as u64,
                data: self.scene.clone(),
            };
            Ok(Response::new(Box::pin(futures_util::stream::iter([Ok(
                chunk,
            )]))))
        }
    }

    /// Runs a worker against a [`Ledger`] until it has finished `tasks`
    /// tasks, stops it, and returns the ledger.
    async fn work_for_a_ledger(prefetch: bool, tasks: usize) -> Arc<Ledger> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let ledger = Arc::new(Ledger::new());
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(FarmServer::new(LedgerService(ledger.clone())))
                .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
        );
        let config = WorkerConfig {
            threads: 1,
            prefetch,
            ..WorkerConfig::new(format!("http://{address}"))
        };
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let worker = tokio::spawn(run(config, async {
            let _ = stopped.await;
        }));
        while ledger.finished.load(Ordering::SeqCst) < tasks {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let _ = stop.send(());
        tokio::time::timeout(Duration::from_secs(30), worker)
            .await
            .expect("the worker stops")
            .unwrap()
            .unwrap();
        ledger
    }

    /// For each task k that was rendered and submitted, whether lease
    /// call k + 1 arrived in the first half of k's render (`true`) or
    /// after it (`false`). A render takes far longer than a loopback round
    /// trip, so the two cases are far apart.
    fn next_lease_during_render(ledger: &Ledger) -> Vec<bool> {
        let leases = ledger.leases_at.lock().unwrap().clone();
        let results = ledger.results.lock().unwrap().clone();
        results
            .iter()
            .filter_map(|(&k, &(arrived, render))| {
                let next = *leases.get(k + 1)?;
                Some(next < arrived - render / 2)
            })
            .collect()
    }

    /// Prefetch: the next lease is asked for while a task renders, and a
    /// shutdown gives up what the worker holds (all but, at most, a lease
    /// whose answer was still on its way, which then expires).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_worker_leases_its_next_task_while_one_renders() {
        let ledger = work_for_a_ledger(true, 4).await;
        let during = next_lease_during_render(&ledger);
        assert!(during.len() >= 3 && during.iter().all(|&d| d), "{during:?}");
        let (granted, finished) = (
            ledger.granted.load(Ordering::SeqCst),
            ledger.finished.load(Ordering::SeqCst),
        );
        assert!(
            finished + 1 >= granted,
            "{granted} granted, {finished} finished"
        );
    }

    /// Without prefetch a worker asks for its next task only once the
    /// last has rendered.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn without_prefetch_a_worker_leases_one_task_at_a_time() {
        let ledger = work_for_a_ledger(false, 3).await;
        let during = next_lease_during_render(&ledger);
        assert!(
            during.len() >= 2 && during.iter().all(|&d| !d),
            "{during:?}"
        );
    }
}
