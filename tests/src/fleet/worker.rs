//! One simulated worker: the real worker's protocol over its own gRPC
//! connection (register, long-poll leases, fetch each scene once, heartbeat
//! while "rendering", submit in the background while leasing the next task,
//! at most two uploads in flight, retry with backoff), with the render
//! replaced by a wait of samples ÷ rate and [`sums::tile_sums`].
//!
//! It follows `worker/src/lib.rs` step for step so that the coordinator sees
//! the same calls in the same order as from a fleet of real workers; only
//! the CPU work is gone.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use farm_core::RenderSettings;
use farm_core::scene::content_hash;
use farm_core::{SampleRange, TileRect};
use farm_proto::FarmClient;
use farm_proto::v1::{self, FailureKind};
use farm_worker::backoff::Backoff;
use tokio::sync::watch;
use tokio::task::JoinSet;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Status};

use super::sums;

/// Results delivered in the background at once, as the real worker
/// (`MAX_UPLOADS` in `worker/src/lib.rs`).
const MAX_UPLOADS: usize = 2;

/// What one simulated worker is.
#[derive(Clone, Debug)]
pub struct WorkerSpec {
    pub index: usize,
    /// gRPC URL of the coordinator.
    pub grpc: String,
    /// Pixel samples it "renders" per second.
    pub samples_per_second: f64,
    /// How long one lease long-poll may wait (the real worker's default: 5 s).
    pub lease_wait: Duration,
}

/// A granted lease: when it was asked for and when it came. A long-poll
/// made before the job existed waited for the job, not for the
/// coordinator; the report counts its latency from the job's submission.
#[derive(Clone, Copy, Debug)]
pub struct LeaseCall {
    pub asked: Instant,
    pub at: Instant,
}

/// One "render": when it started, how long it rendered (samples ÷ rate),
/// and how late the simulator woke up after it (its own scheduling lag,
/// which is idle time the coordinator did not cause).
#[derive(Clone, Copy, Debug)]
pub struct RenderSpan {
    pub start: Instant,
    pub busy: Duration,
    pub lag: Duration,
}

/// An acknowledged result.
#[derive(Clone, Copy, Debug)]
pub struct Ack {
    pub at: Instant,
    /// The successful `SubmitResult` call's latency.
    pub latency: Duration,
    /// Whether the coordinator merged it (false: an audit or a duplicate).
    pub merged: bool,
    /// Pixels × samples it carried.
    pub samples: u64,
    pub pixels: u64,
}

/// Everything one worker saw.
#[derive(Debug, Default)]
pub struct Tally {
    pub leases: Vec<LeaseCall>,
    /// Long-polls that ended without a task.
    pub empty_polls: u64,
    pub renders: Vec<RenderSpan>,
    pub acks: Vec<Ack>,
    /// Encoded sum bytes put on the wire, every attempt counted.
    pub bytes_sent: u64,
    /// Submit attempts that failed on a transient error and were retried.
    pub submit_retries: u64,
    /// Results the coordinator refused (they count against the worker).
    pub refused: u64,
    pub heartbeats: u64,
    /// Tasks the coordinator told it to abandon, or it abandoned at stop.
    pub abandoned: u64,
    pub scene_fetches: u64,
    /// Registrations (more than one: the coordinator forgot it).
    pub registrations: u64,
    /// The first few errors, for the report.
    pub errors: Vec<String>,
}

impl Tally {
    fn error(&mut self, what: String) {
        if self.errors.len() < 5 {
            self.errors.push(what);
        }
    }
}

/// What a background upload reports.
struct Upload {
    attempts: u64,
    bytes: u64,
    ack: Result<Ack, Status>,
}

/// Runs one simulated worker until `stop` turns true; `registered` counts
/// the workers that have registered at least once.
pub async fn run(
    spec: WorkerSpec,
    registered: Arc<AtomicUsize>,
    mut stop: watch::Receiver<bool>,
) -> Tally {
    let mut w = match Sim::new(spec, registered) {
        Ok(w) => w,
        Err(e) => {
            let mut t = Tally::default();
            t.error(format!("invalid coordinator address: {e}"));
            return t;
        }
    };
    loop {
        if *stop.borrow() {
            break;
        }
        w.reap_uploads();
        match w.step(&mut stop).await {
            Ok(()) => w.backoff.reset(),
            Err(Stop::Fatal(e)) => {
                w.tally.error(e);
                break;
            }
            Err(Stop::Retry(s)) => {
                let delay = w.backoff.next_delay();
                w.tally.error(format!("{:?}: {}", s.code(), s.message()));
                tokio::select! {
                    _ = stopping(&mut stop) => break,
                    _ = tokio::time::sleep(delay) => {}
                }
            }
        }
    }
    w.drain_uploads().await;
    w.tally
}

/// Completes once `stop` turns true (or its sender is gone), holding no
/// borrow of the value past that point.
async fn stopping(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

enum Stop {
    Retry(Status),
    Fatal(String),
}

impl From<Status> for Stop {
    fn from(s: Status) -> Self {
        match s.code() {
            Code::PermissionDenied | Code::Unauthenticated | Code::FailedPrecondition => {
                Stop::Fatal(format!("{:?}: {}", s.code(), s.message()))
            }
            _ => Stop::Retry(s),
        }
    }
}

/// A lease call whose answer has not arrived, and when it was made.
type PendingLease = (
    Instant,
    std::pin::Pin<
        Box<
            dyn std::future::Future<Output = Result<tonic::Response<v1::LeaseResponse>, Status>>
                + Send,
        >,
    >,
);

/// What a simulated worker holds of its next task (as `worker/src/lib.rs`).
enum Next {
    Nothing,
    Asked(PendingLease),
    Leased(v1::Task),
}

struct Sim {
    spec: WorkerSpec,
    client: FarmClient<Channel>,
    id: Option<String>,
    heartbeat: Duration,
    /// Scene hashes fetched (and checked) already.
    scenes: HashSet<String>,
    uploads: JoinSet<Upload>,
    /// The next task, leased while the last one "rendered" (the real
    /// worker's prefetch).
    next: Next,
    backoff: Backoff,
    /// Counts this worker's first registration.
    registered: Arc<AtomicUsize>,
    tally: Tally,
}

impl Sim {
    fn new(
        spec: WorkerSpec,
        registered: Arc<AtomicUsize>,
    ) -> Result<Self, tonic::transport::Error> {
        // The real worker's channel (worker/src/connection.rs): one
        // connection per worker, lazily connected.
        let endpoint = Endpoint::from_shared(spec.grpc.clone())?
            .connect_timeout(Duration::from_secs(3))
            .tcp_nodelay(true)
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(20));
        let client = FarmClient::new(endpoint.connect_lazy())
            .max_decoding_message_size(farm_proto::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(farm_proto::MAX_MESSAGE_BYTES);
        Ok(Self {
            spec,
            client,
            id: None,
            heartbeat: Duration::from_secs(5),
            scenes: HashSet::new(),
            uploads: JoinSet::new(),
            next: Next::Nothing,
            backoff: Backoff::new(Duration::from_millis(100), Duration::from_secs(3)),
            registered,
            tally: Tally::default(),
        })
    }

    async fn register(&mut self) -> Result<String, Stop> {
        let r = self
            .client
            .register(v1::RegisterRequest {
                name: format!("fleet-{}", self.spec.index),
                threads: 1,
                version: "fleet".into(),
                renderer: farm_core::RENDERER.into(),
            })
            .await?
            .into_inner();
        self.tally.registrations += 1;
        if self.tally.registrations == 1 {
            self.registered.fetch_add(1, Ordering::SeqCst);
        }
        self.heartbeat = Duration::from_millis(u64::from(r.heartbeat_interval_ms.max(20)));
        self.id = Some(r.worker_id.clone());
        Ok(r.worker_id)
    }

    async fn step(&mut self, stop: &mut watch::Receiver<bool>) -> Result<(), Stop> {
        let id = match self.id.clone() {
            Some(id) => id,
            None => self.register().await?,
        };
        let (asked, call) = match std::mem::replace(&mut self.next, Next::Nothing) {
            Next::Leased(task) => return self.work(&id, task, stop).await,
            Next::Asked(call) => call,
            Next::Nothing => self.lease_call(&id),
        };
        let leased = tokio::select! {
            _ = stopping(stop) => return Ok(()),
            r = call => r,
        };
        let task = match leased {
            Ok(r) => r.into_inner().task,
            Err(s) if s.code() == Code::NotFound => {
                self.id = None;
                return Ok(());
            }
            Err(s) => return Err(s.into()),
        };
        let Some(task) = task else {
            self.tally.empty_polls += 1;
            return Ok(());
        };
        self.tally.leases.push(LeaseCall {
            asked,
            at: Instant::now(),
        });
        self.work(&id, task, stop).await
    }

    /// A lease call of its own, so it can stay open while a task renders.
    fn lease_call(&self, id: &str) -> PendingLease {
        let mut client = self.client.clone();
        let request = v1::LeaseRequest {
            worker_id: id.to_string(),
            wait_ms: self.spec.lease_wait.as_millis() as u32,
        };
        (
            Instant::now(),
            Box::pin(async move { client.lease(request).await }),
        )
    }

    async fn work(
        &mut self,
        id: &str,
        task: v1::Task,
        stop: &mut watch::Receiver<bool>,
    ) -> Result<(), Stop> {
        let lease = task.lease_id.clone();
        let parsed = (|| {
            let settings: RenderSettings = serde_json::from_slice(&task.settings_json).ok()?;
            let r = task.tile?;
            let s = task.samples?;
            Some((
                settings.seed,
                TileRect::new(r.x, r.y, r.width, r.height)?,
                SampleRange::new(s.first, s.count)?,
            ))
        })();
        let Some((seed, rect, range)) = parsed else {
            self.report(id, &lease, FailureKind::Failed, "unparsable task")
                .await;
            return Ok(());
        };
        if !self.scenes.contains(&task.scene_hash) {
            self.fetch_scene(&task.scene_hash).await?;
        }
        // "Render": the wait a worker of this rate would take.
        let samples = rect.pixel_count() as u64 * u64::from(range.count());
        let busy = Duration::from_secs_f64(samples as f64 / self.spec.samples_per_second);
        let start = Instant::now();
        let end = tokio::time::Instant::from_std(start + busy);
        let mut ticks =
            tokio::time::interval_at(tokio::time::Instant::now() + self.heartbeat, self.heartbeat);
        // Prefetch, as the real worker does.
        let mut asked: Option<PendingLease> = None;
        let mut leased: Option<v1::Task> = None;
        match std::mem::replace(&mut self.next, Next::Nothing) {
            Next::Asked(call) => asked = Some(call),
            Next::Leased(task) => leased = Some(task),
            Next::Nothing => asked = Some(self.lease_call(id)),
        }
        let keep = |this: &mut Self, asked: Option<PendingLease>, leased: Option<v1::Task>| {
            if this.id.is_some() {
                this.next = match (leased, asked) {
                    (Some(task), _) => Next::Leased(task),
                    (None, Some(call)) => Next::Asked(call),
                    (None, None) => Next::Nothing,
                };
            }
        };
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(end) => break,
                r = async { (&mut asked.as_mut().expect("guarded").1).await }, if asked.is_some() => {
                    let when = asked.take().expect("guarded").0;
                    match r.map(|r| r.into_inner().task) {
                        Ok(Some(task)) => {
                            self.tally.leases.push(LeaseCall { asked: when, at: Instant::now() });
                            leased = Some(task);
                        }
                        Ok(None) => {
                            self.tally.empty_polls += 1;
                            asked = Some(self.lease_call(id));
                        }
                        Err(_) => {}
                    }
                }
                _ = stopping(stop) => {
                    self.tally.abandoned += 1;
                    self.report(id, &lease, FailureKind::Abandoned, "fleet simulator stopping").await;
                    if let Some(next) = leased {
                        self.report(id, &next.lease_id, FailureKind::Abandoned, "fleet simulator stopping").await;
                    }
                    return Ok(());
                }
                _ = ticks.tick() => {
                    self.tally.heartbeats += 1;
                    let mut lease_ids = vec![lease.clone()];
                    lease_ids.extend(leased.as_ref().map(|t| t.lease_id.clone()));
                    let hb = self.client.heartbeat(v1::HeartbeatRequest {
                        worker_id: id.to_string(),
                        lease_ids,
                    });
                    match tokio::time::timeout(self.heartbeat * 2, hb).await {
                        Ok(Ok(r)) => {
                            let abandon = &r.get_ref().abandon_lease_ids;
                            if leased.as_ref().is_some_and(|t| abandon.contains(&t.lease_id)) {
                                leased = None;
                            }
                            if abandon.contains(&lease) {
                                self.tally.abandoned += 1;
                                keep(self, asked, leased);
                                return Ok(());
                            }
                        }
                        Ok(Err(s)) if s.code() == Code::NotFound => {
                            self.id = None;
                            self.tally.abandoned += 1;
                            return Ok(());
                        }
                        _ => {}
                    }
                }
            }
        }
        keep(self, asked, leased);
        self.tally.renders.push(RenderSpan {
            start,
            busy,
            lag: Instant::now().saturating_duration_since(start + busy),
        });
        let request = v1::ResultRequest {
            worker_id: id.to_string(),
            lease_id: lease,
            tile: Some(v1::Rect {
                x: rect.x(),
                y: rect.y(),
                width: rect.width(),
                height: rect.height(),
            }),
            samples: Some(v1::SampleRange {
                first: range.first(),
                count: range.count(),
            }),
            sums: sums::tile_sums(seed, rect, range).pack(),
            sums_encoding: v1::SumsEncoding::Packed.into(),
            rays: samples,
            render_ms: busy.as_millis() as u64,
        };
        while self.uploads.len() >= MAX_UPLOADS {
            if let Some(r) = self.uploads.join_next().await {
                self.uploaded(r);
            }
        }
        let pixels = rect.pixel_count() as u64;
        self.uploads
            .spawn(deliver(self.client.clone(), request, samples, pixels));
        Ok(())
    }

    /// Fetches a scene as the real worker does (streamed, hash checked);
    /// nothing is built from it.
    async fn fetch_scene(&mut self, hash: &str) -> Result<(), Stop> {
        self.tally.scene_fetches += 1;
        let mut stream = self
            .client
            .fetch_scene(v1::FetchSceneRequest { hash: hash.into() })
            .await?
            .into_inner();
        let mut bytes = Vec::new();
        while let Some(chunk) = stream.message().await? {
            bytes.extend_from_slice(&chunk.data);
        }
        if content_hash(&bytes) != hash {
            return Err(Stop::Fatal(format!(
                "scene {hash}: received bytes hash otherwise"
            )));
        }
        self.scenes.insert(hash.to_string());
        Ok(())
    }

    /// Best-effort report that a task will not be finished.
    async fn report(&mut self, id: &str, lease: &str, kind: FailureKind, message: &str) {
        let call = self.client.report_failure(v1::FailureRequest {
            worker_id: id.to_string(),
            lease_id: lease.to_string(),
            kind: kind as i32,
            message: message.to_string(),
        });
        let _ = tokio::time::timeout(Duration::from_secs(3), call).await;
    }

    fn reap_uploads(&mut self) {
        while let Some(r) = self.uploads.try_join_next() {
            self.uploaded(r);
        }
    }

    fn uploaded(&mut self, r: Result<Upload, tokio::task::JoinError>) {
        let Ok(u) = r else { return };
        self.tally.bytes_sent += u.bytes;
        self.tally.submit_retries += u.attempts.saturating_sub(1);
        match u.ack {
            Ok(ack) => self.tally.acks.push(ack),
            Err(s) => {
                self.tally.refused += 1;
                if s.message().contains("unknown worker") {
                    self.id = None;
                }
                self.tally
                    .error(format!("result refused: {:?}: {}", s.code(), s.message()));
            }
        }
    }

    /// Waits (bounded) for results still being uploaded.
    async fn drain_uploads(&mut self) {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        while let Ok(Some(r)) = tokio::time::timeout_at(deadline, self.uploads.join_next()).await {
            self.uploaded(r);
        }
        self.uploads.abort_all();
    }
}

/// Sends a result, retrying transient failures like the real worker.
async fn deliver(
    mut client: FarmClient<Channel>,
    request: v1::ResultRequest,
    samples: u64,
    pixels: u64,
) -> Upload {
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(3));
    let give_up = Instant::now() + Duration::from_secs(120);
    let mut upload = Upload {
        attempts: 0,
        bytes: 0,
        ack: Err(Status::cancelled("not sent")),
    };
    loop {
        upload.attempts += 1;
        upload.bytes += request.sums.len() as u64;
        let sent = Instant::now();
        match client.submit_result(request.clone()).await {
            Ok(r) => {
                upload.ack = Ok(Ack {
                    at: Instant::now(),
                    latency: sent.elapsed(),
                    merged: r.into_inner().merged,
                    samples,
                    pixels,
                });
                return upload;
            }
            Err(s)
                if matches!(
                    s.code(),
                    Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded
                ) && Instant::now() < give_up =>
            {
                tokio::time::sleep(backoff.next_delay()).await;
            }
            Err(s) => {
                upload.ack = Err(s);
                return upload;
            }
        }
    }
}
