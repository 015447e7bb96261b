//! The scheduler: jobs → tasks (tile × pass), leases, validation of results,
//! in-order merging, and the single writer of the store.
//!
//! Reads and lease bookkeeping happen under one mutex in memory. Everything
//! that writes the store goes through one *committer* thread, which drains
//! the results that arrived meanwhile and commits them in one transaction
//! (group commit: one fsync for many results), then publishes the merged
//! state and acknowledges them.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use farm_core::import::{self, ImportLimits};
use farm_core::scene::{Scene, SceneDesc, content_hash};
use farm_core::{SampleRange, TileGrid, TileRect, TileSums};
use farm_proto::v1;
use tokio::sync::{Notify, Semaphore, broadcast, mpsc, oneshot};

use crate::api::{JobLimits, JobSpec, JobStateView, JobView, TaskView, WorkerView, tasks_of};
use crate::auth::Tenant;
use crate::error::FarmError;
use crate::job::{JobId, JobRecord, Lifecycle, now_ms, passes};
use crate::memory::{MemoryBudget, Reservation};
use crate::quota::{self, Quotas, SceneUsage};
use crate::store::{Store, StoreError};

/// Longest an upload's import and BVH build may take before the request is
/// refused: a scene within the default limits builds in seconds, and a
/// hostile file must not hold a request open (its thread finishes alone).
const SCENE_CHECK_TIMEOUT: Duration = Duration::from_secs(120);

/// `farm_scene_imports_running` while an import thread runs.
struct ImportGauge;

impl ImportGauge {
    fn start() -> ImportGauge {
        metrics::gauge!("farm_scene_imports_running").increment(1.0);
        ImportGauge
    }
}

impl Drop for ImportGauge {
    fn drop(&mut self) {
        metrics::gauge!("farm_scene_imports_running").decrement(1.0);
    }
}

/// Raises an import's cancel flag when its request ends, however it ends
/// (answered, timed out, or dropped by a client that went away).
struct CancelOnDrop(Arc<std::sync::atomic::AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Built-in scene names a job may use instead of a hash.
pub const BUILTIN_SCENES: [&str; 3] = ["cornell-box", "cornell-seed", "furnace"];

/// Most results committed in one transaction.
const MAX_BATCH: usize = 256;

#[derive(Clone, Debug)]
pub struct SchedulerConfig {
    /// How long a lease lives without a heartbeat.
    pub lease_timeout: Duration,
    /// About how long a worker renders one lease: a lease covers as many
    /// consecutive passes of one tile as the worker renders in this time
    /// at its measured rate (one, until it has a rate), fewer near a job's
    /// end. Each result costs the coordinator the same (a tile's sums,
    /// one merge) however many samples it holds, so longer leases are
    /// what lets one coordinator keep many workers busy.
    pub lease_target: Duration,
    /// Most passes one lease covers.
    pub max_lease_passes: u32,
    /// Longest a lease long-poll is held open.
    pub max_lease_wait: Duration,
    /// Malformed results after which a worker is quarantined.
    pub strike_limit: u32,
    /// Failures of one task after which its job fails.
    pub retry_budget: u32,
    /// Fraction of merged results that idle workers re-render to audit
    /// determinism (a different worker must produce the same bits).
    pub audit_fraction: f64,
    /// What a job may ask for (sizes, spp, tasks).
    pub limits: JobLimits,
    /// Scene uploads imported and built at once. An import that outlives
    /// its request's timeout keeps its slot until its thread ends, so
    /// hostile uploads cannot pile up threads and memory.
    pub max_concurrent_imports: usize,
    /// How long an upload waits for an import slot before it is refused
    /// with 503.
    pub import_wait: Duration,
    /// A worker silent this long and holding no lease is forgotten: gone
    /// from `GET /workers` and `/metrics` (workers come and go with
    /// autoscaling; a returning one registers again). Quarantined workers
    /// are kept, so their record stays visible.
    pub forget_workers_after: Duration,
    /// What each tenant may hold: jobs, scenes, scene bytes.
    pub quotas: Quotas,
    /// Bytes that memory-heavy work (image encodes, results waiting for
    /// their merge) may reserve at once (`--max-memory`); past it such
    /// work is refused with 503 / UNAVAILABLE.
    pub max_memory: u64,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            lease_timeout: Duration::from_secs(30),
            lease_target: Duration::from_secs(2),
            max_lease_passes: 1024,
            max_lease_wait: Duration::from_secs(10),
            strike_limit: 3,
            retry_budget: 3,
            audit_fraction: 0.01,
            limits: JobLimits::default(),
            forget_workers_after: Duration::from_secs(600),
            max_concurrent_imports: 2,
            import_wait: Duration::from_secs(30),
            quotas: Quotas::default(),
            max_memory: MemoryBudget::default_limit(),
        }
    }
}

/// A snapshot of the farm's load, for `/metrics`.
#[derive(Clone, Debug)]
pub struct FarmStats {
    /// Tasks waiting for a worker.
    pub queued_tasks: u64,
    /// Tasks leased to a worker and not yet done.
    pub leased_tasks: u64,
    /// Pixel samples the queued tasks stand for (what autoscaling should
    /// follow: tasks differ in size).
    pub queued_samples: u64,
    /// Jobs per API state, every state listed.
    pub jobs_by_state: [(JobStateView, u64); 5],
    /// Results merged per second over the last seconds.
    pub results_per_second: f64,
    /// (name, pixel samples merged per second) of every registered worker.
    pub workers: Vec<(String, f64)>,
    /// Size of the store file.
    pub store_bytes: u64,
}

/// What an extend asks for.
#[derive(Clone, Copy, Debug)]
pub enum ExtendTo {
    /// A new total spp for every tile.
    Total(u64),
    /// More spp for every tile.
    Add(u64),
    /// Only tiles whose mean relative standard error is above this get
    /// more passes, as many as should bring them to it.
    Noise(f64),
}

/// A result as received, before validation.
pub struct ResultSubmission {
    /// Who sends it and under which lease.
    pub worker_id: String,
    pub lease_id: String,
    /// The tile the worker says it rendered.
    pub tile: Option<v1::Rect>,
    /// The samples the worker says it rendered.
    pub samples: Option<v1::SampleRange>,
    /// Encoded `TileSums`.
    pub sums: Vec<u8>,
    /// Rays traced, for the metrics.
    pub rays: u64,
}

/// Handle to the scheduler; cheap to clone.
#[derive(Clone)]
pub struct Scheduler {
    inner: Arc<Inner>,
}

struct Inner {
    /// Timeouts and limits.
    config: SchedulerConfig,
    /// The durable store; written only by the committer thread.
    store: Store,
    /// Jobs, leases and workers in memory.
    state: Mutex<State>,
    /// Woken whenever tasks become available, for lease long-polls.
    work_available: Notify,
    /// Commands for the committer thread.
    commands: mpsc::Sender<Command>,
    /// A job changed (progress, state); for the SSE stream.
    events: broadcast::Sender<JobId>,
    /// Prefix of this run's lease ids, so leases of an earlier run are told
    /// apart from forged ones.
    epoch: String,
    /// Slots for scene imports ([`SchedulerConfig::max_concurrent_imports`]).
    imports: Arc<Semaphore>,
    /// The scenes each tenant owns, for its quotas; changed only by the
    /// committer thread, so a quota check and the commit it admits are one
    /// step. Never held together with `state`.
    scene_usage: Mutex<SceneUsage>,
    /// What memory-heavy work reserves from ([`SchedulerConfig::max_memory`]).
    memory: MemoryBudget,
}

enum Command {
    Merge(Box<MergeRequest>),
    Control(Box<dyn FnOnce(&Inner) + Send>),
    /// Stop after the commands before this one; answered once the thread
    /// has let go of the store.
    Stop(oneshot::Sender<()>),
}

struct MergeRequest {
    job: JobId,
    tile: u32,
    /// The result covers passes `[pass, pass + passes)` of the tile.
    pass: u32,
    passes: u32,
    /// Decoded and validated sums.
    sums: TileSums,
    worker: String,
    lease_id: String,
    /// Digest of the sums when this result is picked for an audit.
    audit: Option<u64>,
    reply: oneshot::Sender<Result<bool, FarmError>>,
    /// The memory the decoded sums and their merge take, held from the
    /// budget until the result is answered.
    _memory: Reservation,
}

/// A merged result waiting for a second worker to reproduce it.
struct Audit {
    /// Who computed the merged result (the audit must go to someone else).
    first_worker: String,
    /// Digest of its encoded sums.
    digest: u64,
    /// Consecutive passes the result covers (the audit renders the same).
    passes: u32,
    /// The audit lease in flight, if any.
    leased: Option<String>,
}

fn digest(bytes: &[u8]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    bytes.hash(&mut h);
    h.finish()
}

struct State {
    /// Every job of the store, in id order.
    jobs: BTreeMap<JobId, JobRun>,
    /// Every lease of this run, by id, until its job is done or deleted.
    leases: HashMap<String, Lease>,
    /// Ids of the leases in [`LeaseStatus::Active`], scanned for expiry.
    active: HashSet<String>,
    /// Workers registered with this run (they register again after a restart).
    workers: HashMap<String, WorkerRun>,
    /// Results merged (or stored early) recently, for results/s.
    merged_rate: RateWindow,
    /// Counters for lease and worker ids.
    next_lease: u64,
    next_worker: u64,
}

/// A job's live state.
struct JobRun {
    /// The job as stored; updated together with the store.
    record: JobRecord,
    /// The job's sample ranges in merge order.
    passes: Vec<SampleRange>,
    /// Per tile, the passes it must merge (all of `passes` unless a noise
    /// target spared it some).
    targets: Vec<u32>,
    /// The job's tiles.
    grid: TileGrid,
    /// Merge state per tile.
    tiles: Vec<TileRun>,
    /// Tasks ready to lease, `(pass, tile)`: the lowest pass first, which is
    /// the progressive order.
    queue: BTreeSet<(u32, u32)>,
    /// Tasks being rendered, and the lease that covers each.
    in_flight: HashMap<(u32, u32), String>,
    /// Failures reported per task, for the retry budget.
    failures: HashMap<(u32, u32), u32>,
    /// Per tile, the noise terms of its merged sums, for the job's noise
    /// figure and noise-targeted extensions. The sums themselves stay in
    /// the store (a merge reads the tile it adds to, an image reads a row
    /// of tiles at a time), so a job costs memory per tile, not per pixel.
    stats: Vec<TileStats>,
    /// Tiles whose every pass is merged.
    tiles_complete: usize,
    /// Tasks done (merged or stored early).
    tasks_done: u64,
    /// Whether a task was ever leased or merged (queued vs rendering).
    started: bool,
    /// Leases granted, so equal-priority jobs take turns even on one worker.
    served: u64,
    /// Merged results picked for an audit, by `(first pass, tile)`.
    audits: BTreeMap<(u32, u32), Audit>,
    /// Pixel samples merged recently, for samples/s and ETA.
    rate: RateWindow,
}

#[derive(Clone, Default)]
struct TileRun {
    /// Passes merged, in order: passes `[0, merged)`.
    merged: u32,
    /// Results received early, stored, waiting for their predecessors:
    /// first pass → passes covered. They never overlap.
    pending: BTreeMap<u32, u32>,
}

impl TileRun {
    /// Whether a stored early result covers pass `p`.
    fn pending_covers(&self, p: u32) -> bool {
        pending_overlaps(&self.pending, p, 1)
    }
}

/// Whether a result in `pending` covers any pass of `[first, first + n)`.
/// Entries do not overlap, so the last one starting before the end is
/// the only one that can.
fn pending_overlaps(pending: &BTreeMap<u32, u32>, first: u32, n: u32) -> bool {
    pending
        .range(..first.saturating_add(n))
        .next_back()
        .is_some_and(|(&f, &c)| f.saturating_add(c) > first)
}

struct Lease {
    /// What it covers: job, tile index, and passes `[pass, pass + passes)`
    /// of that tile (each pass of a tile is one task, the determinism unit).
    job: JobId,
    tile: u32,
    pass: u32,
    passes: u32,
    /// Only this worker may submit or heartbeat it.
    worker: String,
    /// Requeued when passed without a heartbeat.
    deadline: Instant,
    /// Decides what a result or heartbeat for it is answered.
    status: LeaseStatus,
    /// An audit of a merged task, not a task of the job's queue.
    audit: bool,
}

impl Lease {
    /// The tasks it covers, `(pass, tile)`.
    fn tasks(&self) -> impl Iterator<Item = (u32, u32)> + use<> {
        let tile = self.tile;
        (self.pass..self.pass + self.passes).map(move |p| (p, tile))
    }
}

#[derive(Clone, Debug, PartialEq)]
enum LeaseStatus {
    /// Within its deadline.
    Active,
    /// Deadline passed, task requeued; a result is still accepted (first
    /// valid result wins).
    Expired,
    /// Its worker gave it up; a result for it is a protocol violation.
    Released,
    /// Its result was received (a second copy is acknowledged as a duplicate).
    Completed,
    /// The job was cancelled, failed or deleted, or the task was done by
    /// another worker.
    Revoked(String),
}

struct WorkerRun {
    /// As the worker introduced itself, for `GET /workers`.
    name: String,
    threads: u32,
    registered_at_ms: u64,
    /// Any call refreshes it; a long silence shows the worker as lost.
    last_seen: Instant,
    /// Active leases held (its current tasks).
    leases: HashSet<String>,
    /// Malformed results sent; quarantine at the strike limit.
    strikes: u32,
    /// Audits in which this worker's bits disagreed with another's.
    mismatches: u32,
    /// No more leases or results accepted.
    quarantined: bool,
    /// Statistics for `GET /workers`.
    tasks_done: u64,
    samples: u64,
    /// Pixel samples merged recently, for samples/s.
    rate: RateWindow,
}

/// Amounts over the last [`RateWindow::SPAN`].
#[derive(Default)]
struct RateWindow {
    /// (when, amount), oldest first.
    events: VecDeque<(Instant, u64)>,
    /// When the first amount arrived (rates over a shorter time are scaled).
    first: Option<Instant>,
}

impl RateWindow {
    const SPAN: Duration = Duration::from_secs(10);

    fn add(&mut self, now: Instant, amount: u64) {
        self.first.get_or_insert(now);
        self.events.push_back((now, amount));
        while let Some(&(t, _)) = self.events.front() {
            if now.duration_since(t) > Self::SPAN {
                self.events.pop_front();
            } else {
                break;
            }
        }
    }

    fn per_second(&self, now: Instant) -> f64 {
        let Some(first) = self.first else { return 0.0 };
        let sum: u64 = self
            .events
            .iter()
            .filter(|(t, _)| now.duration_since(*t) <= Self::SPAN)
            .map(|(_, a)| a)
            .sum();
        // Over at least a second: a burst that started a few milliseconds
        // ago is not a rate of thousands per second, and a job that merged
        // in under a second still shows a rate above zero.
        let span = now
            .duration_since(first)
            .clamp(Duration::from_secs(1), Self::SPAN)
            .as_secs_f64();
        sum as f64 / span
    }
}

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    // A panic while holding the lock leaves consistent-enough bookkeeping
    // (every mutation is a few field writes); keep serving.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl JobRun {
    fn new(record: JobRecord) -> JobRun {
        let grid = record.grid();
        let passes = record.passes();
        JobRun {
            targets: Vec::new(),
            tiles: vec![TileRun::default(); grid.len()],
            passes,
            grid,
            queue: BTreeSet::new(),
            in_flight: HashMap::new(),
            failures: HashMap::new(),
            stats: vec![TileStats::default(); grid.len()],
            tiles_complete: 0,
            tasks_done: 0,
            started: false,
            served: 0,
            audits: BTreeMap::new(),
            rate: RateWindow::default(),
            record,
        }
    }

    /// Recomputes the queue and counters from the tiles' merge state.
    fn rebuild(&mut self) {
        let all = self.passes.len() as u32;
        self.targets = match &self.record.tile_passes {
            Some(v) if v.len() == self.tiles.len() => v.iter().map(|&n| n.min(all)).collect(),
            _ => vec![all; self.tiles.len()],
        };
        self.queue.clear();
        self.tiles_complete = 0;
        self.tasks_done = 0;
        for (t, tile) in self.tiles.iter().enumerate() {
            let n = self.targets[t];
            if tile.merged >= n {
                self.tiles_complete += 1;
            }
            self.tasks_done +=
                tile.merged.min(n) as u64 + tile.pending.values().map(|&c| c as u64).sum::<u64>();
            if self.record.lifecycle == Lifecycle::Active {
                for p in tile.merged..n {
                    let key = (p, t as u32);
                    if !tile.pending_covers(p) && !self.in_flight.contains_key(&key) {
                        self.queue.insert(key);
                    }
                }
            }
        }
        self.started |= self.tasks_done > 0;
    }

    /// Mean relative standard error over the image's pixels.
    fn noise(&self) -> f64 {
        let (sum, n) = self.stats.iter().fold((0.0, 0), |(s, n), t| {
            (s + t.relative_error_sum, n + t.pixels)
        });
        if n == 0 { 0.0 } else { sum / n as f64 }
    }

    fn is_task_done(&self, pass: u32, tile: u32) -> bool {
        let t = &self.tiles[tile as usize];
        pass < t.merged || t.pending_covers(pass)
    }

    /// The samples of passes `[pass, pass + passes)`: one range, since
    /// passes are consecutive sample ranges.
    fn span(&self, pass: u32, passes: u32) -> SampleRange {
        let first = self.passes[pass as usize];
        let last = self.passes[(pass + passes - 1) as usize];
        SampleRange::new(first.first(), last.end() - first.first()).expect("passes are ranges")
    }

    fn tasks_total(&self) -> u64 {
        self.targets.iter().map(|&n| n as u64).sum()
    }

    /// Samples per pixel tile `t` has when all its target passes are merged.
    fn tile_target_spp(&self, t: usize) -> u32 {
        self.targets[t]
            .checked_sub(1)
            .and_then(|k| self.passes.get(k as usize))
            .map_or(0, |p| p.end())
    }

    /// Samples per pixel tile `t` has merged.
    fn tile_spp(&self, t: usize) -> u32 {
        self.tiles[t]
            .merged
            .checked_sub(1)
            .and_then(|k| self.passes.get(k as usize))
            .map_or(0, |p| p.end())
    }

    fn state_view(&self) -> JobStateView {
        match self.record.lifecycle {
            Lifecycle::Done => JobStateView::Done,
            Lifecycle::Failed => JobStateView::Failed,
            Lifecycle::Cancelled => JobStateView::Cancelled,
            Lifecycle::Active if self.started => JobStateView::Rendering,
            Lifecycle::Active => JobStateView::Queued,
        }
    }

    fn view(&self, now: Instant) -> JobView {
        let r = &self.record;
        let total = self.tasks_total();
        let spp_reached = (0..self.tiles.len())
            .map(|t| self.tile_spp(t))
            .min()
            .unwrap_or(0);
        let rate = self.rate.per_second(now);
        let remaining: u64 = (0..self.tiles.len())
            .map(|t| {
                let rect = self.grid.tile(t).expect("tile in grid");
                let (done, target) = (self.tile_spp(t), self.tile_target_spp(t));
                (target - done.min(target)) as u64 * rect.pixel_count() as u64
            })
            .sum();
        let eta_seconds = match self.state_view() {
            JobStateView::Rendering if rate > 0.0 => Some(remaining as f64 / rate),
            JobStateView::Done => Some(0.0),
            _ => None,
        };
        JobView {
            id: r.id.to_string(),
            tenant: r.tenant.to_string(),
            name: r.name.clone(),
            scene: r.scene_hash.clone(),
            scene_name: r.scene_name.clone(),
            state: self.state_view(),
            width: r.settings.width,
            height: r.settings.height,
            integrator: r.settings.integrator.name().to_string(),
            max_depth: r.settings.max_depth,
            seed: r.settings.seed,
            spp: r.target_spp(),
            spp_reached,
            pass_spp: r.pass_spp,
            tile_size: r.tile_size,
            priority: r.priority,
            tasks_total: total,
            tasks_done: self.tasks_done.min(total),
            progress: if total == 0 {
                1.0
            } else {
                self.tasks_done.min(total) as f64 / total as f64
            },
            samples_per_second: rate,
            eta_seconds,
            noise: self.noise(),
            created_at_ms: r.created_at_ms,
            started_at_ms: r.started_at_ms,
            finished_at_ms: r.finished_at_ms,
            failure: r.failure.clone(),
            noise_target: r.noise_target,
            renderers: r.renderers.clone(),
        }
    }
}

impl State {
    /// Marks every active lease of `job` revoked and empties its queue.
    fn revoke_job(&mut self, job: JobId, why: &str) {
        let ids: Vec<String> = self
            .leases
            .iter()
            .filter(|(_, l)| l.job == job && l.status == LeaseStatus::Active)
            .map(|(id, _)| id.clone())
            .collect();
        for id in ids {
            self.end_lease(&id, LeaseStatus::Revoked(why.to_string()));
        }
        if let Some(j) = self.jobs.get_mut(&job) {
            j.queue.clear();
            j.in_flight.clear();
            j.audits.clear();
        }
    }

    /// Takes an active lease out of circulation with `status`.
    fn end_lease(&mut self, id: &str, status: LeaseStatus) {
        let Some(lease) = self.leases.get_mut(id) else {
            return;
        };
        if lease.status != LeaseStatus::Active {
            return;
        }
        lease.status = status;
        self.active.remove(id);
        if let Some(w) = self.workers.get_mut(&lease.worker) {
            w.leases.remove(id);
        }
        if lease.audit
            && let Some(a) = self
                .jobs
                .get_mut(&lease.job)
                .and_then(|j| j.audits.get_mut(&(lease.pass, lease.tile)))
            && a.leased.as_deref() == Some(id)
        {
            a.leased = None;
        }
    }

    /// Returns the lease's task to the queue if nothing else covers it.
    fn requeue(&mut self, id: &str) -> bool {
        let Some(lease) = self.leases.get(id) else {
            return false;
        };
        if lease.audit {
            return false;
        }
        let (job, tasks) = (lease.job, lease.tasks());
        let Some(j) = self.jobs.get_mut(&job) else {
            return false;
        };
        let mut queued = false;
        for key in tasks {
            if j.in_flight.get(&key).map(String::as_str) == Some(id) {
                j.in_flight.remove(&key);
            }
            if j.record.lifecycle == Lifecycle::Active
                && !j.is_task_done(key.0, key.1)
                && !j.in_flight.contains_key(&key)
            {
                j.queue.insert(key);
                queued = true;
            }
        }
        queued
    }

    fn queue_depth(&self) -> usize {
        self.jobs.values().map(|j| j.queue.len()).sum()
    }

    /// Counts a malformed result against `worker`; quarantines it at the limit.
    fn strike(&mut self, worker: &str, limit: u32, reason: &'static str) {
        metrics::counter!("farm_results_refused_total", "reason" => reason).increment(1);
        let Some(w) = self.workers.get_mut(worker) else {
            return;
        };
        w.strikes += 1;
        if w.strikes >= limit && !w.quarantined {
            w.quarantined = true;
            tracing::warn!(worker, strikes = w.strikes, "worker quarantined");
            let ids: Vec<String> = w.leases.iter().cloned().collect();
            for id in ids {
                self.end_lease(&id, LeaseStatus::Revoked("worker quarantined".into()));
                self.requeue(&id);
            }
        }
    }
}

/// What a job keeps in memory of a tile's merged sums: the terms of
/// `TileSums::mean_relative_error`, so tiles add up to the image's figure.
#[derive(Clone, Copy, Debug, Default)]
struct TileStats {
    /// Σ relative standard error over the pixels counted.
    relative_error_sum: f64,
    /// Pixels counted (at least two samples, not black).
    pixels: u64,
}

impl TileStats {
    fn of(t: &TileSums) -> TileStats {
        let mut stats = TileStats::default();
        for p in t.pixels() {
            let m = p.mean_luminance();
            if p.count >= 2 && m > 1e-6 {
                stats.relative_error_sum += p.standard_error() / m;
                stats.pixels += 1;
            }
        }
        stats
    }

    /// The tile's mean relative standard error.
    fn noise(&self) -> f64 {
        if self.pixels == 0 {
            0.0
        } else {
            self.relative_error_sum / self.pixels as f64
        }
    }
}

/// The built-in scene whose description has content hash `hash`.
fn builtin_name(hash: &str) -> Option<&'static str> {
    static BUILTIN_HASHES: std::sync::OnceLock<Vec<(String, &'static str)>> =
        std::sync::OnceLock::new();
    BUILTIN_HASHES
        .get_or_init(|| {
            BUILTIN_SCENES
                .iter()
                .filter_map(|&name| {
                    Some((content_hash(&SceneDesc::builtin(name)?.to_json()), name))
                })
                .collect()
        })
        .iter()
        .find(|(h, _)| h == hash)
        .map(|&(_, name)| name)
}

fn lock_usage(m: &Mutex<SceneUsage>) -> MutexGuard<'_, SceneUsage> {
    // Each change is one map update: consistent after a panic elsewhere.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn rect_of(r: &v1::Rect) -> Option<TileRect> {
    TileRect::new(r.x, r.y, r.width, r.height)
}

impl Scheduler {
    /// Opens the store in `data_dir`, resumes every job in it, and starts the
    /// committer thread. Leased tasks of an earlier run are queued again.
    pub fn open(
        data_dir: &std::path::Path,
        config: SchedulerConfig,
    ) -> Result<Scheduler, FarmError> {
        let store = Store::open(data_dir)?;
        // Tiles are read one at a time and kept as their statistics only.
        let mut tiles: Vec<(JobId, u32, u32, TileStats)> = Vec::new();
        let mut grids: HashMap<JobId, TileGrid> = HashMap::new();
        let snapshot =
            store.load_with(
                |job, tile, records| {
                    let grid = match grids.entry(job) {
                        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                        std::collections::hash_map::Entry::Vacant(e) => {
                            e.insert(records.iter().find(|r| r.id == job)?.grid())
                        }
                    };
                    Some(grid.tile(tile as usize).ok_or_else(|| {
                        StoreError::Corrupt(format!("job {job} has no tile {tile}"))
                    }))
                },
                |job, tile, merged, sums| tiles.push((job, tile, merged, TileStats::of(&sums))),
            )?;
        let mut jobs = BTreeMap::new();
        // Unfinished jobs are rendered on by this build from now on: a
        // job that another build started says so (`JobRecord::renderers`).
        let mut joined = Vec::new();
        for mut record in snapshot.jobs {
            if record.lifecycle == Lifecycle::Active && record.rendered_by(farm_core::RENDERER) {
                tracing::warn!(job = %record.id, renderers = ?record.renderers, "resuming a job another renderer build started: its image will mix their samples");
                joined.push(record.clone());
            }
            jobs.insert(record.id, JobRun::new(record));
        }
        if !joined.is_empty() {
            let mut txn = store.write()?;
            for record in &joined {
                txn.put_job(record)?;
            }
            txn.commit()?;
        }
        for (job, tile, merged, stats) in tiles {
            let Some(j) = jobs.get_mut(&job) else {
                continue;
            };
            j.stats[tile as usize] = stats;
            j.tiles[tile as usize].merged = merged;
        }
        for (job, tile, pass, passes) in snapshot.pending {
            if let Some(t) = jobs
                .get_mut(&job)
                .and_then(|j| j.tiles.get_mut(tile as usize))
            {
                t.pending.insert(pass, passes);
            }
        }
        for j in jobs.values_mut() {
            j.rebuild();
        }
        let scene_usage = SceneUsage::from_owners(
            store
                .scene_holdings()?
                .iter()
                .map(|(tenant, bytes)| (tenant.as_str(), *bytes)),
        );
        tracing::info!(jobs = jobs.len(), "store loaded");
        let (commands, rx) = mpsc::channel(4096);
        let (events, _) = broadcast::channel(1024);
        let epoch = format!("{:08x}", rand::random::<u32>());
        let imports = Arc::new(Semaphore::new(config.max_concurrent_imports.max(1)));
        let inner = Arc::new(Inner {
            memory: MemoryBudget::new(config.max_memory),
            imports,
            scene_usage: Mutex::new(scene_usage),
            config,
            store,
            state: Mutex::new(State {
                jobs,
                leases: HashMap::new(),
                active: HashSet::new(),
                workers: HashMap::new(),
                merged_rate: RateWindow::default(),
                next_lease: 1,
                next_worker: 1,
            }),
            work_available: Notify::new(),
            commands,
            events,
            epoch,
        });
        let committer = inner.clone();
        std::thread::Builder::new()
            .name("farm-committer".into())
            .spawn(move || committer.run_committer(rx))
            .map_err(|e| FarmError::Invalid(format!("cannot start committer: {e}")))?;
        Ok(Scheduler { inner })
    }

    pub fn config(&self) -> &SchedulerConfig {
        &self.inner.config
    }

    /// Stops the committer thread after the commands already sent, and
    /// waits until it has let go of the store.
    pub async fn stop(&self) {
        let (tx, rx) = oneshot::channel();
        if self.inner.commands.send(Command::Stop(tx)).await.is_ok() {
            let _ = rx.await;
        }
    }

    pub fn subscribe(&self) -> broadcast::Receiver<JobId> {
        self.inner.events.subscribe()
    }

    // ----- workers -------------------------------------------------------

    pub fn register(&self, name: String, threads: u32) -> String {
        let mut st = lock(&self.inner.state);
        let id = format!("w{}-{}", st.next_worker, self.inner.epoch);
        st.next_worker += 1;
        st.workers.insert(
            id.clone(),
            WorkerRun {
                name,
                threads,
                registered_at_ms: now_ms(),
                last_seen: Instant::now(),
                leases: HashSet::new(),
                strikes: 0,
                mismatches: 0,
                quarantined: false,
                tasks_done: 0,
                samples: 0,
                rate: RateWindow::default(),
            },
        );
        metrics::gauge!("farm_workers").set(st.workers.len() as f64);
        id
    }

    fn touch_worker<'a>(st: &'a mut State, worker: &str) -> Result<&'a mut WorkerRun, FarmError> {
        let w = st
            .workers
            .get_mut(worker)
            .ok_or_else(|| FarmError::UnknownWorker(worker.to_string()))?;
        w.last_seen = Instant::now();
        if w.quarantined {
            return Err(FarmError::Quarantined {
                worker: worker.to_string(),
                strikes: w.strikes,
            });
        }
        Ok(w)
    }

    /// Long-polls for a task for `worker` for at most `wait`.
    pub async fn lease(&self, worker: &str, wait: Duration) -> Result<Option<v1::Task>, FarmError> {
        let deadline = tokio::time::Instant::now() + wait.min(self.inner.config.max_lease_wait);
        loop {
            let notified = self.inner.work_available.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if let Some(task) = self.try_lease(worker)? {
                return Ok(Some(task));
            }
            tokio::select! {
                _ = &mut notified => {}
                _ = tokio::time::sleep_until(deadline) => return Ok(None),
            }
        }
    }

    fn try_lease(&self, worker: &str) -> Result<Option<v1::Task>, FarmError> {
        let inner = &self.inner;
        let mut guard = lock(&inner.state);
        let st = &mut *guard;
        Self::touch_worker(st, worker)?;
        // Priority first; among equals, fair share: the job with the fewest
        // tasks in flight, then the one served least, then the oldest.
        let Some(job_id) = st
            .jobs
            .values()
            .filter(|j| j.record.lifecycle == Lifecycle::Active && !j.queue.is_empty())
            .max_by_key(|j| {
                (
                    j.record.priority,
                    std::cmp::Reverse(j.in_flight.len()),
                    std::cmp::Reverse(j.served),
                    std::cmp::Reverse(j.record.id),
                )
            })
            .map(|j| j.record.id)
        else {
            return Ok(self.try_audit(st, worker));
        };
        let lease_id = format!("{}-{}", inner.epoch, st.next_lease);
        st.next_lease += 1;
        let rate = st
            .workers
            .get(worker)
            .map_or(0.0, |w| w.rate.per_second(Instant::now()));
        let fleet = st
            .workers
            .values()
            .filter(|w| !w.quarantined)
            .count()
            .max(1);
        let j = st.jobs.get_mut(&job_id).expect("picked job exists");
        let (pass, tile) = j.queue.pop_first().expect("picked job has queued tasks");
        let most = self.lease_passes(j, pass, tile, rate, fleet);
        // The tile's next passes, as long as they are queued.
        let mut passes = 1;
        while passes < most && j.queue.remove(&(pass + passes, tile)) {
            passes += 1;
        }
        for p in pass..pass + passes {
            j.in_flight.insert((p, tile), lease_id.clone());
        }
        j.started = true;
        j.served += 1;
        metrics::gauge!("farm_queue_depth").set(st.queue_depth() as f64);
        metrics::histogram!("farm_lease_passes").record(passes as f64);
        Ok(Some(self.grant(
            st, worker, job_id, pass, passes, tile, lease_id, false,
        )))
    }

    /// How many passes of `tile` from `pass` a lease should cover for a
    /// worker rendering `rate` pixel samples a second, with `fleet`
    /// workers sharing the job: enough for about
    /// [`SchedulerConfig::lease_target`], but no more than a share of what
    /// is left, so that near the end every worker still gets work and the
    /// tail stays short. A worker without a rate yet gets one pass.
    fn lease_passes(&self, j: &JobRun, pass: u32, tile: u32, rate: f64, fleet: usize) -> u32 {
        let config = &self.inner.config;
        let pixels = j.grid.tile(tile as usize).map_or(1, |r| r.pixel_count()) as f64;
        let per_pass = pixels * j.passes[pass as usize].count() as f64;
        let by_rate = (rate * config.lease_target.as_secs_f64() / per_pass).floor();
        // Half of the queue's fair share per worker.
        let by_share = (j.queue.len() as f64 + 1.0) / (2.0 * fleet as f64);
        by_rate
            .min(by_share)
            .min(config.max_lease_passes as f64)
            .max(1.0) as u32
    }

    /// With no queued work, an idle worker audits a merged task that another
    /// worker computed: by determinism it must reproduce the same bits.
    fn try_audit(&self, st: &mut State, worker: &str) -> Option<v1::Task> {
        let (job_id, (pass, tile), passes) = st
            .jobs
            .values()
            .filter(|j| matches!(j.record.lifecycle, Lifecycle::Active | Lifecycle::Done))
            .flat_map(|j| {
                j.audits
                    .iter()
                    .filter(|(_, a)| a.leased.is_none() && a.first_worker != worker)
                    .map(move |(k, a)| (j.record.id, *k, a.passes))
                    .take(1)
            })
            .next()?;
        let lease_id = format!("{}-{}", self.inner.epoch, st.next_lease);
        st.next_lease += 1;
        let j = st.jobs.get_mut(&job_id).expect("job of the audit");
        j.audits.get_mut(&(pass, tile)).expect("audit").leased = Some(lease_id.clone());
        Some(self.grant(st, worker, job_id, pass, passes, tile, lease_id, true))
    }

    /// Records a lease and builds its task.
    #[allow(clippy::too_many_arguments)]
    fn grant(
        &self,
        st: &mut State,
        worker: &str,
        job_id: JobId,
        pass: u32,
        passes: u32,
        tile: u32,
        lease_id: String,
        audit: bool,
    ) -> v1::Task {
        let timeout = self.inner.config.lease_timeout;
        let j = &st.jobs[&job_id];
        let rect = j.grid.tile(tile as usize).expect("queued tile in grid");
        let range = j.span(pass, passes);
        let task = v1::Task {
            lease_id: lease_id.clone(),
            job_id: job_id.to_string(),
            scene_hash: j.record.scene_hash.clone(),
            settings_json: serde_json::to_vec(&j.record.settings).expect("settings serialise"),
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
            lease_timeout_ms: timeout.as_millis() as u32,
        };
        st.leases.insert(
            lease_id.clone(),
            Lease {
                job: job_id,
                tile,
                pass,
                passes,
                worker: worker.to_string(),
                deadline: Instant::now() + timeout,
                status: LeaseStatus::Active,
                audit,
            },
        );
        st.active.insert(lease_id.clone());
        if let Some(w) = st.workers.get_mut(worker) {
            w.leases.insert(lease_id);
        }
        metrics::counter!("farm_leases_granted_total").increment(1);
        if !audit {
            metrics::counter!("farm_tasks_granted_total").increment(passes as u64);
        }
        task
    }

    /// Extends `leases` of `worker`; returns the ones it must abandon.
    pub fn heartbeat(&self, worker: &str, leases: &[String]) -> Result<Vec<String>, FarmError> {
        let inner = &self.inner;
        let mut guard = lock(&inner.state);
        let st = &mut *guard;
        Self::touch_worker(st, worker)?;
        let deadline = Instant::now() + inner.config.lease_timeout;
        let mut abandon = Vec::new();
        for id in leases {
            let Some(lease) = st.leases.get_mut(id) else {
                abandon.push(id.clone());
                continue;
            };
            if lease.worker != worker {
                abandon.push(id.clone());
                continue;
            }
            let key = (lease.pass, lease.tile);
            let job = st.jobs.get_mut(&lease.job);
            match (&lease.status, job) {
                (LeaseStatus::Active, Some(j)) if lease.audit => {
                    if j.audits.get(&key).and_then(|a| a.leased.as_deref()) == Some(id.as_str()) {
                        lease.deadline = deadline;
                    } else {
                        abandon.push(id.clone());
                    }
                }
                // Expired but nobody took its tasks over: the worker may carry on.
                (LeaseStatus::Expired, Some(j))
                    if j.record.lifecycle == Lifecycle::Active
                        && lease.tasks().all(|k| j.queue.contains(&k)) =>
                {
                    for k in lease.tasks() {
                        j.queue.remove(&k);
                        j.in_flight.insert(k, id.clone());
                    }
                    lease.deadline = deadline;
                    lease.status = LeaseStatus::Active;
                    st.active.insert(id.clone());
                    if let Some(w) = st.workers.get_mut(worker) {
                        w.leases.insert(id.clone());
                    }
                }
                // Its result can merge only while none of its tasks is done.
                (LeaseStatus::Active, Some(j))
                    if lease.tasks().all(|(p, t)| !j.is_task_done(p, t)) =>
                {
                    lease.deadline = deadline;
                }
                _ => abandon.push(id.clone()),
            }
        }
        let mut requeued = false;
        for id in &abandon {
            if st.leases.get(id).is_none_or(|l| l.worker != worker) {
                continue;
            }
            st.end_lease(
                id,
                LeaseStatus::Revoked("task done elsewhere or cancelled".into()),
            );
            // Tasks of the lease that are not done go back to the queue.
            requeued |= st.requeue(id);
        }
        drop(guard);
        if requeued {
            inner.work_available.notify_waiters();
        }
        Ok(abandon)
    }

    /// Expires every active lease past its deadline and requeues its task.
    pub fn expire_leases(&self) {
        let now = Instant::now();
        let mut guard = lock(&self.inner.state);
        let st = &mut *guard;
        let expired: Vec<String> = st
            .active
            .iter()
            .filter(|id| st.leases.get(*id).is_some_and(|l| l.deadline <= now))
            .cloned()
            .collect();
        if expired.is_empty() {
            return;
        }
        let mut requeued = false;
        for id in &expired {
            st.end_lease(id, LeaseStatus::Expired);
            requeued |= st.requeue(id);
            tracing::info!(lease = %id, "lease expired");
        }
        metrics::counter!("farm_leases_expired_total").increment(expired.len() as u64);
        metrics::gauge!("farm_queue_depth").set(st.queue_depth() as f64);
        drop(guard);
        if requeued {
            self.inner.work_available.notify_waiters();
        }
    }

    /// Forgets the workers silent for longer than
    /// [`SchedulerConfig::forget_workers_after`] (see there).
    pub fn forget_lost_workers(&self) {
        let now = Instant::now();
        let after = self.inner.config.forget_workers_after;
        let mut st = lock(&self.inner.state);
        let before = st.workers.len();
        st.workers.retain(|id, w| {
            let keep =
                w.quarantined || !w.leases.is_empty() || now.duration_since(w.last_seen) <= after;
            if !keep {
                tracing::info!(worker = %id, name = %w.name, "forgot a worker silent for {after:?}");
            }
            keep
        });
        if st.workers.len() != before {
            metrics::gauge!("farm_workers").set(st.workers.len() as f64);
        }
    }

    /// A worker could not finish a task.
    pub async fn report_failure(
        &self,
        worker: &str,
        lease_id: &str,
        failed: bool,
        message: &str,
    ) -> Result<(), FarmError> {
        let fail_job = {
            let mut guard = lock(&self.inner.state);
            let st = &mut *guard;
            st.workers
                .get_mut(worker)
                .ok_or_else(|| FarmError::UnknownWorker(worker.to_string()))?
                .last_seen = Instant::now();
            let lease = st
                .leases
                .get(lease_id)
                .ok_or_else(|| FarmError::UnknownLease(lease_id.to_string()))?;
            if lease.worker != worker {
                return Err(FarmError::StaleLease(format!(
                    "lease {lease_id} belongs to another worker"
                )));
            }
            let (job, tasks) = (lease.job, lease.tasks().collect::<Vec<_>>());
            let (pass, passes, tile) = (lease.pass, lease.passes, lease.tile);
            st.end_lease(lease_id, LeaseStatus::Released);
            let mut fail_job = None;
            if failed {
                metrics::counter!("farm_task_failures_total").increment(1);
                if let Some(j) = st.jobs.get_mut(&job) {
                    // Every task of the lease failed once: the budget is per
                    // task, however tasks are grouped into leases.
                    let mut n = 0;
                    for key in tasks {
                        let count = j.failures.entry(key).or_insert(0);
                        *count += 1;
                        n = n.max(*count);
                    }
                    if n >= self.inner.config.retry_budget
                        && j.record.lifecycle == Lifecycle::Active
                    {
                        let range = j.span(pass, passes);
                        let rect = j.grid.tile(tile as usize).expect("tile in grid");
                        fail_job = Some((
                            job,
                            format!(
                                "tile {rect} samples {range} failed {n} times; last error: {message}"
                            ),
                        ));
                    }
                }
            }
            st.requeue(lease_id);
            fail_job
        };
        self.inner.work_available.notify_waiters();
        if let Some((job, reason)) = fail_job {
            tracing::warn!(%job, %reason, "job failed");
            self.control(move |inner| inner.finish_job(job, Lifecycle::Failed, Some(reason)))
                .await?;
        }
        Ok(())
    }

    /// Validates a result and, once merged or stored durably, returns whether
    /// it was merged (false: a duplicate of a task already done).
    pub async fn submit_result(&self, r: ResultSubmission) -> Result<bool, FarmError> {
        let limit = self.inner.config.strike_limit;
        let (job, tile, pass, passes, rect, range, is_audit) = {
            let mut guard = lock(&self.inner.state);
            let st = &mut *guard;
            Self::touch_worker(st, &r.worker_id)?;
            let checked = self.check_lease(st, &r);
            match checked {
                Ok(v) => v,
                Err((e, Some(reason))) => {
                    st.strike(&r.worker_id, limit, reason);
                    return Err(e);
                }
                Err((e, None)) => {
                    metrics::counter!("farm_results_refused_total", "reason" => "stale")
                        .increment(1);
                    return Err(e);
                }
            }
        };
        // The sums, and the tile they are merged into, until the merge.
        let memory = self.inner.memory.reserve(
            2 * (rect.pixel_count() * farm_core::ENCODED_PIXEL_BYTES) as u64,
            &format!("merging the result of lease {}", r.lease_id),
        )?;
        let sums = TileSums::decode(rect, &r.sums)
            .and_then(|s| s.check_samples(range.count()).map(|()| s))
            .map_err(|e| {
                FarmError::MalformedResult(format!("result for lease {}: {e}", r.lease_id))
            });
        let sums = match sums {
            Ok(s) => s,
            Err(e) => {
                lock(&self.inner.state).strike(&r.worker_id, limit, "malformed_sums");
                return Err(e);
            }
        };
        metrics::counter!("farm_rays_total").increment(r.rays);
        if is_audit {
            self.finish_audit(&r.worker_id, &r.lease_id, job, pass, tile, digest(&r.sums));
            return Ok(false);
        }
        let audit =
            (rand::random::<f64>() < self.inner.config.audit_fraction).then(|| digest(&r.sums));
        let (reply, rx) = oneshot::channel();
        let request = MergeRequest {
            job,
            tile,
            pass,
            passes,
            sums,
            worker: r.worker_id,
            lease_id: r.lease_id,
            audit,
            reply,
            _memory: memory,
        };
        self.inner
            .commands
            .send(Command::Merge(Box::new(request)))
            .await
            .map_err(|_| FarmError::ShuttingDown)?;
        rx.await.map_err(|_| FarmError::ShuttingDown)?
    }

    /// Compares an audit's result with the merged one.
    fn finish_audit(&self, worker: &str, lease: &str, job: JobId, pass: u32, tile: u32, got: u64) {
        let mut guard = lock(&self.inner.state);
        let st = &mut *guard;
        st.end_lease(lease, LeaseStatus::Completed);
        let Some(audit) = st
            .jobs
            .get_mut(&job)
            .and_then(|j| j.audits.remove(&(pass, tile)))
        else {
            return;
        };
        if audit.digest == got {
            metrics::counter!("farm_audits_total", "outcome" => "match").increment(1);
            return;
        }
        metrics::counter!("farm_audits_total", "outcome" => "mismatch").increment(1);
        tracing::error!(%job, pass, tile, first = %audit.first_worker, second = worker,
            "audit mismatch: two workers rendered different bits for the same task");
        for w in [audit.first_worker.as_str(), worker] {
            if let Some(w) = st.workers.get_mut(w) {
                w.mismatches += 1;
            }
        }
    }

    /// Checks a result against its lease. The error carries the strike reason
    /// when the worker is at fault.
    #[allow(clippy::type_complexity)]
    fn check_lease(
        &self,
        st: &State,
        r: &ResultSubmission,
    ) -> Result<
        (JobId, u32, u32, u32, TileRect, SampleRange, bool),
        (FarmError, Option<&'static str>),
    > {
        let Some(lease) = st.leases.get(&r.lease_id) else {
            return Err((FarmError::UnknownLease(r.lease_id.clone()), None));
        };
        if lease.worker != r.worker_id {
            return Err((
                FarmError::StaleLease(format!("lease {} belongs to another worker", r.lease_id)),
                Some("foreign_lease"),
            ));
        }
        match &lease.status {
            LeaseStatus::Active | LeaseStatus::Expired | LeaseStatus::Completed => {}
            LeaseStatus::Released => {
                return Err((
                    FarmError::StaleLease(format!(
                        "lease {} was released by this worker (failure or abandon reported); its task was requeued",
                        r.lease_id
                    )),
                    Some("released_lease"),
                ));
            }
            LeaseStatus::Revoked(why) => {
                return Err((
                    FarmError::StaleLease(format!("lease {} was revoked: {why}", r.lease_id)),
                    None,
                ));
            }
        }
        let Some(j) = st.jobs.get(&lease.job) else {
            return Err((FarmError::UnknownJob(lease.job.to_string()), None));
        };
        let rect = j
            .grid
            .tile(lease.tile as usize)
            .expect("leased tile in grid");
        let range = j.span(lease.pass, lease.passes);
        let got_rect = r.tile.as_ref().and_then(rect_of);
        if got_rect != Some(rect) {
            return Err((
                FarmError::MalformedResult(format!(
                    "result tile {} does not match tile {rect} of lease {}",
                    got_rect.map_or("(missing)".to_string(), |g| g.to_string()),
                    r.lease_id
                )),
                Some("wrong_tile"),
            ));
        }
        let got_range = r
            .samples
            .as_ref()
            .and_then(|s| SampleRange::new(s.first, s.count));
        if got_range != Some(range) {
            return Err((
                FarmError::MalformedResult(format!(
                    "sample range {} was not leased: lease {} covers {range}",
                    got_range.map_or("(missing)".to_string(), |g| g.to_string()),
                    r.lease_id
                )),
                Some("wrong_samples"),
            ));
        }
        Ok((
            lease.job,
            lease.tile,
            lease.pass,
            lease.passes,
            rect,
            range,
            lease.audit,
        ))
    }

    // ----- jobs ----------------------------------------------------------

    async fn control<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Inner) -> Result<T, FarmError> + Send + 'static,
    ) -> Result<T, FarmError> {
        let (tx, rx) = oneshot::channel();
        self.inner
            .commands
            .send(Command::Control(Box::new(move |inner| {
                let _ = tx.send(f(inner));
            })))
            .await
            .map_err(|_| FarmError::ShuttingDown)?;
        rx.await.map_err(|_| FarmError::ShuttingDown)?
    }

    /// Stores an uploaded scene (one file or a bundle) as `tenant`'s after
    /// checking that it imports under `limits` and builds, exactly as a
    /// worker will load it, so that no worker is handed a scene that fails
    /// to load, and that the tenant's scene quotas have room for it (a
    /// scene it owns already costs nothing). `name` only labels errors.
    pub async fn put_scene(
        &self,
        tenant: &Tenant,
        bytes: Vec<u8>,
        name: Option<String>,
        limits: ImportLimits,
    ) -> Result<String, FarmError> {
        let hash = content_hash(&bytes);
        // Refused before the import's CPU is spent; checked again, for
        // good, where it is stored.
        if !self.inner.store.scene_visible(&hash, tenant.as_str())? {
            let held = lock_usage(&self.inner.scene_usage).of(tenant);
            self.inner
                .config
                .quotas
                .admit_scene(tenant, held, bytes.len() as u64)?;
        }
        let slots = self.inner.config.max_concurrent_imports.max(1);
        let slot = tokio::time::timeout(
            self.inner.config.import_wait,
            self.inner.imports.clone().acquire_owned(),
        )
        .await
        .map_err(|_| {
            FarmError::Busy(format!(
                "{slots} scene import(s) are already running on this coordinator; retry shortly"
            ))
        })?
        .map_err(|_| FarmError::ShuttingDown)?;
        // The import runs on its own thread with a stack sized for the
        // deepest nesting the limits let through (tokio's blocking threads
        // have 2 MiB, and a thread that overflows aborts the coordinator).
        // The budget's deadline stops the import inside its loops; a
        // request that times out or goes away raises `cancel`, which stops
        // it at its next check, so its slot is freed instead of held by a
        // thread nobody waits for.
        let cancel = CancelOnDrop(Arc::new(std::sync::atomic::AtomicBool::new(false)));
        let budget = import::ImportBudget::new(&limits).cancelled_by(cancel.0.clone());
        let (done, checked) = oneshot::channel();
        import::import_thread("scene-import")
            .spawn(move || {
                // Held by the thread, not the request: released when the import
                // really ends.
                let _slot = slot;
                let _running = ImportGauge::start();
                let check = || {
                    let desc =
                        import::load_with(name.as_deref(), &bytes, budget).map_err(
                            |e| match &e {
                                import::ImportError::Limit { limit, .. } if limit.is_size() => {
                                    FarmError::TooLarge(e.to_string())
                                }
                                _ => FarmError::Invalid(e.to_string()),
                            },
                        )?;
                    Scene::build(&desc).map_err(|e| FarmError::Invalid(e.to_string()))?;
                    Ok::<_, FarmError>(())
                };
                let _ = done.send(check().map(|()| bytes));
            })
            .map_err(|e| FarmError::Busy(format!("cannot start a scene import thread: {e}")))?;
        let bytes = match tokio::time::timeout(SCENE_CHECK_TIMEOUT, checked).await {
            Ok(Ok(checked)) => checked?,
            Ok(Err(_)) => {
                return Err(FarmError::Invalid(
                    "the scene could not be imported (the importer failed)".into(),
                ));
            }
            Err(_) => {
                return Err(FarmError::Invalid(format!(
                    "the scene took longer than {} s to import and build; simplify it or split it",
                    SCENE_CHECK_TIMEOUT.as_secs()
                )));
            }
        };
        let (tenant, h) = (tenant.clone(), hash.clone());
        self.control(move |inner| {
            // The bytes and their owner in one transaction: a scene is never
            // stored without the owner it is charged to.
            let mut txn = inner.store.write()?;
            if txn.owns_scene(&h, tenant.as_str())? {
                return Ok(());
            }
            let size = bytes.len() as u64;
            let mut usage = lock_usage(&inner.scene_usage);
            inner
                .config
                .quotas
                .admit_scene(&tenant, usage.of(&tenant), size)?;
            txn.put_scene(&h, &bytes)?;
            txn.add_scene_owner(&h, tenant.as_str())?;
            txn.commit()?;
            usage.add(tenant.as_str(), size);
            Ok(())
        })
        .await?;
        Ok(hash)
    }

    /// Takes scene `hash` away from `tenant`, and deletes its bytes once no
    /// tenant owns it and no job names it. Refused while a job of the
    /// tenant (in any state, until it is deleted: a finished job may be
    /// extended) uses it; another tenant's scene is unknown, like a
    /// missing one.
    pub async fn delete_scene(&self, tenant: &Tenant, hash: &str) -> Result<(), FarmError> {
        if let Some(name) = builtin_name(hash) {
            return Err(FarmError::Conflict(format!(
                "scene {hash} is the built-in `{name}`: built-in scenes are every tenant's and cannot be deleted"
            )));
        }
        let (tenant, hash) = (tenant.clone(), hash.to_string());
        self.control(move |inner| {
            if !inner.store.scene_visible(&hash, tenant.as_str())? {
                return Err(FarmError::UnknownScene(hash));
            }
            let (mine, used) = {
                let st = lock(&inner.state);
                let users = st.jobs.values().filter(|j| j.record.scene_hash == hash);
                let mine: Vec<String> = users
                    .clone()
                    .filter(|j| j.record.tenant == tenant)
                    .map(|j| j.record.id.to_string())
                    .collect();
                (mine, users.count() > 0)
            };
            if !mine.is_empty() {
                const SHOWN: usize = 10;
                let more = if mine.len() > SHOWN {
                    format!(" and {} more", mine.len() - SHOWN)
                } else {
                    String::new()
                };
                return Err(FarmError::Conflict(format!(
                    "scene {hash} is used by your job(s) {}{more}: delete them first (DELETE /api/v1/jobs/{{id}}); a finished or cancelled job keeps its scene until it is deleted",
                    mine[..mine.len().min(SHOWN)].join(", ")
                )));
            }
            let mut txn = inner.store.write()?;
            let owned = txn.remove_scene_owner(&hash, tenant.as_str())?;
            let size = txn.scene_size(&hash)?.unwrap_or(0);
            let orphan = !used && !txn.scene_has_owners(&hash)?;
            if orphan {
                txn.delete_scene(&hash)?;
            }
            txn.commit()?;
            if owned {
                lock_usage(&inner.scene_usage).remove(tenant.as_str(), size);
            }
            tracing::info!(scene = %hash, %tenant, deleted = orphan, "scene given up");
            Ok(())
        })
        .await
    }

    /// Scene `hash` if `tenant` may see it; another tenant's scene is
    /// unknown, exactly like a missing one.
    pub fn scene_of(&self, tenant: &Tenant, hash: &str) -> Result<Vec<u8>, FarmError> {
        if !self.scene_visible(tenant, hash)? {
            return Err(FarmError::UnknownScene(hash.to_string()));
        }
        self.scene(hash)
    }

    /// Built-in scenes (named by their hash, as job views show them) are
    /// everyone's; an uploaded one is its uploaders'.
    fn scene_visible(&self, tenant: &Tenant, hash: &str) -> Result<bool, FarmError> {
        Ok(
            builtin_name(hash).is_some()
                || self.inner.store.scene_visible(hash, tenant.as_str())?,
        )
    }

    /// `job` if it belongs to `tenant`; another tenant's job is unknown,
    /// exactly like a missing one, so its existence does not leak.
    pub fn owned(&self, tenant: &Tenant, job: JobId) -> Result<JobId, FarmError> {
        let st = lock(&self.inner.state);
        match st.jobs.get(&job) {
            Some(j) if j.record.tenant == *tenant => Ok(job),
            _ => Err(FarmError::UnknownJob(job.to_string())),
        }
    }

    /// Whether the store answers (for `/readyz`).
    pub fn check_store(&self) -> Result<(), FarmError> {
        Ok(self.inner.store.check()?)
    }

    /// Figures for `/metrics` that are read rather than counted.
    pub fn stats(&self) -> FarmStats {
        let now = Instant::now();
        let st = lock(&self.inner.state);
        let mut stats = FarmStats {
            queued_tasks: 0,
            leased_tasks: 0,
            queued_samples: 0,
            jobs_by_state: JobStateView::ALL.map(|s| (s, 0)),
            results_per_second: 0.0,
            workers: Vec::new(),
            store_bytes: self.inner.store.size_bytes(),
        };
        for j in st.jobs.values() {
            stats.queued_tasks += j.queue.len() as u64;
            stats.leased_tasks += j.in_flight.len() as u64;
            for &(pass, tile) in &j.queue {
                let pixels = j.grid.tile(tile as usize).map_or(0, |r| r.pixel_count()) as u64;
                let samples = j.passes.get(pass as usize).map_or(0, |p| p.count()) as u64;
                stats.queued_samples += pixels * samples;
            }
            let state = j.state_view();
            let k = JobStateView::ALL
                .iter()
                .position(|s| *s == state)
                .expect("every state is listed");
            stats.jobs_by_state[k].1 += 1;
        }
        stats.results_per_second = st.merged_rate.per_second(now);
        stats.workers = st
            .workers
            .values()
            .map(|w| (w.name.clone(), w.rate.per_second(now)))
            .collect();
        stats
    }

    pub fn scene(&self, hash: &str) -> Result<Vec<u8>, FarmError> {
        self.inner
            .store
            .scene(hash)?
            .ok_or_else(|| FarmError::UnknownScene(hash.to_string()))
    }

    pub async fn create_job(&self, spec: JobSpec) -> Result<JobView, FarmError> {
        let builtin = if BUILTIN_SCENES.contains(&spec.scene.as_str()) {
            let desc = SceneDesc::builtin(&spec.scene)
                .ok_or_else(|| FarmError::UnknownScene(spec.scene.clone()))?;
            Some(desc.to_json())
        } else {
            None
        };
        let view = self
            .control(move |inner| {
                // Checked by the committer, which also deletes scenes and
                // creates jobs: no scene is deleted under a job being
                // created, and no two submissions both take the last slot
                // of a quota. Another tenant's scene is as unknown as a
                // missing one.
                if builtin.is_none()
                    && builtin_name(&spec.scene).is_none()
                    && !inner
                        .store
                        .scene_visible(&spec.scene, spec.tenant.as_str())?
                {
                    return Err(FarmError::UnknownScene(spec.scene.clone()));
                }
                let held = quota::jobs_held(
                    lock(&inner.state).jobs.values().map(|j| &j.record),
                    &spec.tenant,
                );
                inner.config.quotas.admit_job(&spec.tenant, held, true)?;
                let mut txn = inner.store.write()?;
                let (scene_hash, scene_name) = match &builtin {
                    Some(bytes) => {
                        let hash = content_hash(bytes);
                        txn.put_scene(&hash, bytes)?;
                        (hash, Some(spec.scene.clone()))
                    }
                    None => (spec.scene.clone(), None),
                };
                let record = JobRecord {
                    id: txn.next_job_id()?,
                    tenant: spec.tenant,
                    name: spec.name,
                    scene_hash,
                    scene_name,
                    settings: spec.settings,
                    pass_spp: spec.pass_spp,
                    tile_size: spec.tile_size,
                    priority: spec.priority,
                    spp_history: vec![spec.spp],
                    tile_passes: None,
                    noise_target: None,
                    started_at_ms: None,
                    lifecycle: Lifecycle::Active,
                    failure: None,
                    created_at_ms: now_ms(),
                    finished_at_ms: None,
                    renderers: vec![farm_core::RENDERER.to_string()],
                };
                txn.put_job(&record)?;
                txn.commit()?;
                let id = record.id;
                let mut run = JobRun::new(record);
                run.rebuild();
                let view = run.view(Instant::now());
                let mut st = lock(&inner.state);
                st.jobs.insert(id, run);
                metrics::gauge!("farm_queue_depth").set(st.queue_depth() as f64);
                drop(st);
                inner.work_available.notify_waiters();
                let _ = inner.events.send(id);
                tracing::info!(job = %id, "job created");
                Ok(view)
            })
            .await?;
        Ok(view)
    }

    /// Gives a running or finished job more passes.
    pub async fn extend(&self, job: JobId, to: ExtendTo) -> Result<JobView, FarmError> {
        let limits = self.inner.config.limits;
        self.control(move |inner| {
            let mut record = {
                let st = lock(&inner.state);
                let j = st
                    .jobs
                    .get(&job)
                    .ok_or_else(|| FarmError::UnknownJob(job.to_string()))?;
                j.record.clone()
            };
            match record.lifecycle {
                Lifecycle::Active | Lifecycle::Done => {}
                Lifecycle::Failed | Lifecycle::Cancelled => {
                    return Err(FarmError::Conflict(format!(
                        "job {job} is {}; submit a new job instead",
                        if record.lifecycle == Lifecycle::Failed {
                            "failed"
                        } else {
                            "cancelled"
                        }
                    )));
                }
            }
            if record.lifecycle != Lifecycle::Active {
                // A finished job extended is active again: it counts.
                let held = quota::jobs_held(
                    lock(&inner.state).jobs.values().map(|j| &j.record),
                    &record.tenant,
                );
                inner.config.quotas.admit_job(&record.tenant, held, false)?;
            }
            let current = record.target_spp() as u64;
            let (target, needs): (u64, Option<Vec<u32>>) = match to {
                ExtendTo::Total(spp) => (spp, None),
                ExtendTo::Add(0) => {
                    return Err(FarmError::Invalid("add_spp must be at least 1".into()));
                }
                ExtendTo::Add(n) => (current.saturating_add(n), None),
                ExtendTo::Noise(x) => {
                    if !(x.is_finite() && x > 0.0) {
                        return Err(FarmError::Invalid(format!(
                            "noise must be a positive number (a relative standard error, e.g. 0.02), got {x}"
                        )));
                    }
                    let st = lock(&inner.state);
                    let j = &st.jobs[&job];
                    // Noise falls as 1/sqrt(spp): a tile above the target
                    // needs spp * (noise / target)^2; the others keep theirs.
                    // A target no tile can reach within the spp limit is
                    // refused, saying the estimate and the lowest target
                    // the limit reaches, rather than silently rendering
                    // every noisy tile to the limit.
                    let max_spp = limits.max_spp as f64;
                    let mut worst: Option<f64> = None;
                    let needs: Vec<u32> = (0..j.tiles.len())
                        .map(|t| {
                            let planned = j.tile_target_spp(t);
                            let noise = j.stats[t].noise();
                            if noise <= x {
                                return planned;
                            }
                            let have = j.tile_spp(t).max(1) as f64;
                            let need = (have * (noise / x).powi(2)).ceil();
                            if need > max_spp && worst.is_none_or(|w| need > w) {
                                worst = Some(need);
                            }
                            (need.min(max_spp) as u32).max(planned)
                        })
                        .collect();
                    if let Some(need) = worst {
                        // The noise the limit reaches in the worst tile.
                        let reachable = (0..j.tiles.len())
                            .filter_map(|t| {
                                let noise = j.stats[t].noise();
                                let have = j.tile_spp(t).max(1) as f64;
                                (noise > x).then(|| noise * (have / max_spp).sqrt())
                            })
                            .fold(0.0f64, f64::max);
                        return Err(FarmError::Invalid(format!(
                            "reaching noise {x} would take an estimated {need:.3e} spp in the noisiest tile, more than this farm's limit of {} spp: ask for a noise target of at least {:.3e}, the lowest the limit reaches, or extend by `spp` or `add_spp`",
                            limits.max_spp,
                            reachable * 1.000_001
                        )));
                    }
                    if needs.iter().enumerate().all(|(t, &n)| n <= j.tile_target_spp(t)) {
                        return Err(FarmError::Invalid(format!(
                            "every tile is already at or below noise {x} (or at the spp limit): nothing to add"
                        )));
                    }
                    let max = needs.iter().copied().max().unwrap_or(0) as u64;
                    (max.max(current), Some(needs))
                }
            };
            if needs.is_none() && target <= current {
                return Err(FarmError::Invalid(format!(
                    "the new total spp {target} must exceed the current target {current}"
                )));
            }
            if target > limits.max_spp as u64 {
                return Err(FarmError::Invalid(format!(
                    "spp must be between 1 and {}, got {target}",
                    limits.max_spp
                )));
            }
            let target = target as u32;
            let s = &record.settings;
            let tasks = tasks_of(s.width, s.height, record.tile_size, target, record.pass_spp)
                + record.spp_history.len() as u64 * record.grid().len() as u64;
            if tasks > limits.max_tasks {
                return Err(FarmError::Invalid(format!(
                    "the job would have {tasks} tasks, more than the limit of {}",
                    limits.max_tasks
                )));
            }
            if target as u64 > current {
                record.spp_history.push(target);
            }
            let all = passes(record.pass_spp, &record.spp_history);
            // A tile's target is the first pass boundary at or past its need.
            record.tile_passes = needs.map(|needs| {
                needs
                    .iter()
                    .map(|&need| {
                        all.iter()
                            .position(|p| p.end() >= need)
                            .map_or(all.len(), |i| i + 1) as u32
                    })
                    .collect()
            });
            record.noise_target = match to {
                ExtendTo::Noise(x) => Some(x),
                _ => None,
            };
            record.lifecycle = Lifecycle::Active;
            record.finished_at_ms = None;
            record.rendered_by(farm_core::RENDERER);
            let mut txn = inner.store.write()?;
            txn.put_job(&record)?;
            txn.commit()?;
            let mut st = lock(&inner.state);
            let j = st
                .jobs
                .get_mut(&job)
                .expect("job still present: only we delete");
            j.passes = passes(record.pass_spp, &record.spp_history);
            j.record = record;
            j.rebuild();
            let view = j.view(Instant::now());
            drop(st);
            inner.work_available.notify_waiters();
            let _ = inner.events.send(job);
            Ok(view)
        })
        .await
    }

    pub async fn cancel(&self, job: JobId) -> Result<JobView, FarmError> {
        self.control(move |inner| {
            {
                let st = lock(&inner.state);
                let j = st
                    .jobs
                    .get(&job)
                    .ok_or_else(|| FarmError::UnknownJob(job.to_string()))?;
                if j.record.lifecycle != Lifecycle::Active {
                    return Err(FarmError::Conflict(
                        format!("job {job} is already {:?}", j.state_view()).to_lowercase(),
                    ));
                }
            }
            inner.finish_job(job, Lifecycle::Cancelled, None)?;
            let st = lock(&inner.state);
            Ok(st.jobs[&job].view(Instant::now()))
        })
        .await
    }

    pub async fn delete(&self, job: JobId) -> Result<(), FarmError> {
        self.control(move |inner| {
            if !lock(&inner.state).jobs.contains_key(&job) {
                return Err(FarmError::UnknownJob(job.to_string()));
            }
            let mut txn = inner.store.write()?;
            txn.delete_job(job)?;
            txn.commit()?;
            let mut st = lock(&inner.state);
            st.revoke_job(job, "job deleted");
            st.jobs.remove(&job);
            st.leases
                .retain(|_, l| l.job != job || l.status == LeaseStatus::Active);
            drop(st);
            let _ = inner.events.send(job);
            Ok(())
        })
        .await
    }

    pub fn job(&self, job: JobId) -> Result<JobView, FarmError> {
        let st = lock(&self.inner.state);
        st.jobs
            .get(&job)
            .map(|j| j.view(Instant::now()))
            .ok_or_else(|| FarmError::UnknownJob(job.to_string()))
    }

    /// The jobs of `tenant`, in id order.
    pub fn jobs(&self, tenant: &Tenant) -> Vec<JobView> {
        let now = Instant::now();
        let st = lock(&self.inner.state);
        st.jobs
            .values()
            .filter(|j| j.record.tenant == *tenant)
            .map(|j| j.view(now))
            .collect()
    }

    /// The job's image as it is now, to be read from the store a row of
    /// tiles at a time ([`crate::images`]). Taken on the committer thread,
    /// between batches, so the store's snapshot and the job's merge counts
    /// (its EXR's `spp`) describe the same merges.
    pub async fn image(&self, job: JobId) -> Result<crate::images::JobImage, FarmError> {
        self.control(move |inner| {
            let st = lock(&inner.state);
            let j = st
                .jobs
                .get(&job)
                .ok_or_else(|| FarmError::UnknownJob(job.to_string()))?;
            let spp = (0..j.tiles.len()).map(|t| j.tile_spp(t)).min().unwrap_or(0);
            let (record, grid) = (j.record.clone(), j.grid);
            drop(st);
            Ok(crate::images::JobImage {
                snapshot: inner.store.image_snapshot()?,
                record,
                grid,
                spp,
            })
        })
        .await
    }

    /// The coordinator's memory budget (`--max-memory`).
    pub fn memory(&self) -> &MemoryBudget {
        &self.inner.memory
    }

    /// Every worker (they are the farm's), showing `viewer`'s tasks and
    /// only counting other tenants'; `None` (the operator of a farm without
    /// tokens) sees every task.
    pub fn workers(&self, viewer: Option<&Tenant>) -> Vec<WorkerView> {
        let now = Instant::now();
        let lost_after = self.inner.config.lease_timeout * 3;
        let st = lock(&self.inner.state);
        let mut out: Vec<WorkerView> = st
            .workers
            .iter()
            .map(|(id, w)| {
                let mut other_tenants_tasks = 0;
                let current_tasks = w
                    .leases
                    .iter()
                    .filter_map(|l| st.leases.get(l))
                    .filter_map(|l| {
                        let j = st.jobs.get(&l.job)?;
                        let range = j.span(l.pass, l.passes);
                        if viewer.is_some_and(|t| *t != j.record.tenant) {
                            other_tenants_tasks += 1;
                            return None;
                        }
                        Some(TaskView {
                            job: l.job.to_string(),
                            tile: l.tile,
                            first_sample: range.first(),
                            samples: range.count(),
                        })
                    })
                    .collect::<Vec<_>>();
                let idle_for = now.duration_since(w.last_seen);
                let state = if w.quarantined {
                    "quarantined"
                } else if idle_for > lost_after {
                    "lost"
                } else if current_tasks.is_empty() && other_tenants_tasks == 0 {
                    "idle"
                } else {
                    "busy"
                };
                WorkerView {
                    id: id.clone(),
                    name: w.name.clone(),
                    threads: w.threads,
                    state: state.to_string(),
                    current_tasks,
                    other_tenants_tasks,
                    tasks_done: w.tasks_done,
                    samples_total: w.samples,
                    samples_per_second: w.rate.per_second(now),
                    strikes: w.strikes,
                    audit_mismatches: w.mismatches,
                    registered_at_ms: w.registered_at_ms,
                    last_seen_ms_ago: idle_for.as_millis() as u64,
                }
            })
            .collect();
        out.sort_by(|a, b| {
            a.registered_at_ms
                .cmp(&b.registered_at_ms)
                .then(a.id.cmp(&b.id))
        });
        out
    }
}

/// What the committer decided for one result of a batch.
enum Outcome {
    Refused(FarmError),
    Duplicate,
    Merged,
    Stored,
}

/// A tile touched by a batch: its state as the batch leaves it.
struct TileWork {
    /// The tile's pixels (to decode its stored passes).
    rect: TileRect,
    /// Passes merged in order after the batch.
    merged: u32,
    /// Early results stored after the batch (first pass → passes).
    pending: BTreeMap<u32, u32>,
    /// The tile's accumulated sums after the batch's merges, read from the
    /// store when the batch first merges into the tile.
    acc: Option<TileSums>,
    /// Whether `merged`/`acc` changed (the tile row must be written).
    dirty: bool,
    /// Pixel samples the batch merged into this tile.
    samples: u64,
    /// Results done by the batch (merged or stored), as (first pass,
    /// passes), to clear from the queue.
    done: Vec<(u32, u32)>,
    /// Whether the tile had all its passes before the batch.
    was_complete: bool,
}

impl Inner {
    fn run_committer(self: Arc<Self>, mut rx: mpsc::Receiver<Command>) {
        while let Some(first) = rx.blocking_recv() {
            let mut merges = Vec::new();
            let mut controls = Vec::new();
            let mut stop = None;
            let mut take = |c: Command, merges: &mut Vec<MergeRequest>| match c {
                Command::Merge(m) => merges.push(*m),
                Command::Control(f) => controls.push(f),
                Command::Stop(reply) => stop = Some(reply),
            };
            take(first, &mut merges);
            while merges.len() < MAX_BATCH {
                match rx.try_recv() {
                    Ok(c) => take(c, &mut merges),
                    Err(_) => break,
                }
            }
            if !merges.is_empty() {
                self.merge_batch(merges);
            }
            for f in controls {
                f(&self);
            }
            if let Some(reply) = stop {
                tracing::debug!("committer stopped");
                drop(self);
                let _ = reply.send(());
                return;
            }
        }
    }

    /// Merges (or stores for later) a batch of validated results in one
    /// transaction, then publishes the new state and answers each result.
    fn merge_batch(&self, batch: Vec<MergeRequest>) {
        let started = Instant::now();
        let mut outcomes: Vec<Outcome> = Vec::with_capacity(batch.len());
        let mut works: HashMap<(JobId, u32), TileWork> = HashMap::new();
        {
            let st = lock(&self.state);
            for m in &batch {
                let Some(j) = st.jobs.get(&m.job) else {
                    outcomes.push(Outcome::Refused(FarmError::UnknownJob(m.job.to_string())));
                    continue;
                };
                if matches!(j.record.lifecycle, Lifecycle::Cancelled | Lifecycle::Failed) {
                    outcomes.push(Outcome::Refused(FarmError::StaleLease(
                        format!("job {} is {:?}: result dropped", m.job, j.record.lifecycle)
                            .to_lowercase(),
                    )));
                    continue;
                }
                outcomes.push(Outcome::Duplicate);
                works.entry((m.job, m.tile)).or_insert_with(|| {
                    let rect = j.grid.tile(m.tile as usize).expect("tile in grid");
                    let t = &j.tiles[m.tile as usize];
                    TileWork {
                        rect,
                        merged: t.merged,
                        pending: t.pending.clone(),
                        acc: None,
                        dirty: false,
                        samples: 0,
                        done: Vec::new(),
                        was_complete: t.merged >= j.targets[m.tile as usize],
                    }
                });
            }
        }
        let committed = (|| -> Result<Vec<JobRecord>, StoreError> {
            let mut txn = self.store.write()?;
            for (m, outcome) in batch.iter().zip(outcomes.iter_mut()) {
                if matches!(outcome, Outcome::Refused(_)) {
                    continue;
                }
                let w = works.get_mut(&(m.job, m.tile)).expect("work prepared");
                // A result covering a pass that is done already is dropped
                // whole: it was computed again (a lease expired, its tasks
                // were leased anew), and by determinism the passes it shares
                // are the same bits. Its other passes are leased again.
                if m.pass < w.merged || pending_overlaps(&w.pending, m.pass, m.passes) {
                    *outcome = Outcome::Duplicate;
                } else if m.pass == w.merged {
                    if w.acc.is_none() {
                        let stored = txn.tile(m.job, m.tile, w.rect)?;
                        w.acc = Some(stored.unwrap_or_else(|| TileSums::new(w.rect)));
                    }
                    let acc = w.acc.as_mut().expect("read above");
                    // `add` changes nothing when it fails (overflow).
                    if let Err(e) = acc.add(&m.sums) {
                        *outcome = Outcome::Refused(FarmError::MalformedResult(e.to_string()));
                        continue;
                    }
                    w.samples += m.sums.pixels().iter().map(|p| p.count as u64).sum::<u64>();
                    w.done.push((m.pass, m.passes));
                    w.merged += m.passes;
                    w.dirty = true;
                    while let Some(passes) = w.pending.remove(&w.merged) {
                        let bytes =
                            txn.take_pending(m.job, m.tile, w.merged)?.ok_or_else(|| {
                                StoreError::Corrupt(format!(
                                    "job {} tile {} pass {} pending but not stored",
                                    m.job, m.tile, w.merged
                                ))
                            })?;
                        let sums = TileSums::decode(w.rect, &bytes)
                            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
                        acc.add(&sums)
                            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
                        w.samples += sums.pixels().iter().map(|p| p.count as u64).sum::<u64>();
                        w.merged += passes;
                    }
                    *outcome = Outcome::Merged;
                } else {
                    txn.put_pending(m.job, m.tile, m.pass, m.passes, &m.sums)?;
                    w.pending.insert(m.pass, m.passes);
                    w.done.push((m.pass, m.passes));
                    *outcome = Outcome::Stored;
                }
            }
            for ((job, tile), w) in &works {
                if let (true, Some(acc)) = (w.dirty, &w.acc) {
                    txn.put_tile(*job, *tile, w.merged, acc)?;
                }
            }
            // Jobs this batch completes are marked done in the same transaction.
            let mut finished = Vec::new();
            {
                let st = lock(&self.state);
                let mut newly: HashMap<JobId, i64> = HashMap::new();
                for ((job, tile), w) in &works {
                    let Some(j) = st.jobs.get(job) else { continue };
                    let now_complete = w.merged >= j.targets[*tile as usize];
                    *newly.entry(*job).or_default() += now_complete as i64 - w.was_complete as i64;
                }
                for (job, delta) in newly {
                    let j = &st.jobs[&job];
                    let finishing = j.record.lifecycle == Lifecycle::Active
                        && j.tiles_complete as i64 + delta == j.grid.len() as i64;
                    let starting = j.record.started_at_ms.is_none();
                    if finishing || starting {
                        let mut record = j.record.clone();
                        record.started_at_ms.get_or_insert_with(now_ms);
                        if finishing {
                            record.lifecycle = Lifecycle::Done;
                            record.finished_at_ms = Some(now_ms());
                        }
                        finished.push(record);
                    }
                }
            }
            for record in &finished {
                txn.put_job(record)?;
            }
            let t = Instant::now();
            txn.commit()?;
            metrics::histogram!("farm_commit_fsync_seconds").record(t.elapsed().as_secs_f64());
            Ok(finished)
        })();
        let finished = match committed {
            Ok(f) => f,
            Err(e) => {
                tracing::error!(error = %e, "commit failed; results refused");
                for m in batch {
                    // A full disk stays `Full` (UNAVAILABLE: the worker
                    // retries); anything else is the store's failure.
                    let refused = match &e {
                        StoreError::Full(m) => StoreError::Full(m.clone()),
                        StoreError::Reopening => StoreError::Reopening,
                        e => StoreError::Corrupt(format!("commit failed: {e}")),
                    };
                    let _ = m.reply.send(Err(FarmError::Store(refused)));
                }
                return;
            }
        };
        // Durable: the merged tiles leave memory as their statistics,
        // computed before the state is locked.
        let stats: HashMap<(JobId, u32), TileStats> = works
            .iter_mut()
            .filter(|(_, w)| w.dirty)
            .filter_map(|(k, w)| Some((*k, TileStats::of(&w.acc.take()?))))
            .collect();
        // Publish.
        let now = Instant::now();
        let mut changed: BTreeSet<JobId> = BTreeSet::new();
        let mut merged_count = 0u64;
        let mut tasks_count = 0u64;
        let mut samples_count = 0u64;
        let mut audits_added = false;
        let mut requeued = false;
        {
            let mut guard = lock(&self.state);
            let st = &mut *guard;
            for ((job, tile), w) in works {
                let Some(j) = st.jobs.get_mut(&job) else {
                    continue;
                };
                changed.insert(job);
                if w.dirty {
                    j.rate.add(now, w.samples);
                    samples_count += w.samples;
                    if let Some(s) = stats.get(&(job, tile)) {
                        j.stats[tile as usize] = *s;
                    }
                }
                let target = j.targets[tile as usize];
                let t = &mut j.tiles[tile as usize];
                t.merged = w.merged;
                t.pending = w.pending;
                let now_complete = t.merged >= target;
                if now_complete && !w.was_complete {
                    j.tiles_complete += 1;
                }
                j.tasks_done += w.done.iter().map(|&(_, n)| n as u64).sum::<u64>();
                j.started = true;
                for (first, passes) in w.done {
                    for pass in first..first + passes {
                        j.queue.remove(&(pass, tile));
                        j.in_flight.remove(&(pass, tile));
                    }
                }
            }
            for record in finished {
                let id = record.id;
                let done = record.lifecycle == Lifecycle::Done;
                if let Some(j) = st.jobs.get_mut(&id) {
                    j.record = record;
                }
                if done {
                    tracing::info!(job = %id, "job done");
                    // Spent leases of a finished job are only memory now; a
                    // late result for one is answered "unknown lease".
                    st.leases
                        .retain(|_, l| l.job != id || l.status == LeaseStatus::Active);
                    metrics::counter!("farm_jobs_done_total").increment(1);
                }
            }
            for (m, outcome) in batch.iter().zip(&outcomes) {
                if matches!(outcome, Outcome::Merged | Outcome::Stored) {
                    merged_count += 1;
                    tasks_count += m.passes as u64;
                    if let Some(w) = st.workers.get_mut(&m.worker) {
                        let samples = m.sums.pixels().iter().map(|p| p.count as u64).sum::<u64>();
                        w.tasks_done += 1;
                        w.samples += samples;
                        w.rate.add(now, samples);
                    }
                }
                // The submitter's lease is over whatever the outcome; what
                // of it a dropped result leaves undone is leased again.
                st.end_lease(&m.lease_id, LeaseStatus::Completed);
                requeued |= st.requeue(&m.lease_id);
                if let (Some(digest), Outcome::Merged | Outcome::Stored) = (m.audit, outcome)
                    && let Some(j) = st.jobs.get_mut(&m.job)
                {
                    audits_added = true;
                    j.audits.insert(
                        (m.pass, m.tile),
                        Audit {
                            first_worker: m.worker.clone(),
                            digest,
                            passes: m.passes,
                            leased: None,
                        },
                    );
                }
            }
            if merged_count > 0 {
                st.merged_rate.add(now, merged_count);
            }
            metrics::gauge!("farm_queue_depth").set(st.queue_depth() as f64);
        }
        metrics::counter!("farm_results_merged_total").increment(merged_count);
        metrics::counter!("farm_tasks_merged_total").increment(tasks_count);
        metrics::counter!("farm_samples_merged_total").increment(samples_count);
        metrics::histogram!("farm_commit_batch_size").record(batch.len() as f64);
        metrics::histogram!("farm_commit_seconds").record(started.elapsed().as_secs_f64());
        for job in changed {
            let _ = self.events.send(job);
        }
        if audits_added || requeued {
            self.work_available.notify_waiters();
        }
        for (m, outcome) in batch.into_iter().zip(outcomes) {
            let _ = m.reply.send(match outcome {
                Outcome::Refused(e) => Err(e),
                Outcome::Duplicate => Ok(false),
                Outcome::Merged | Outcome::Stored => Ok(true),
            });
        }
    }

    /// Moves an active job to a terminal state, durably, and revokes its leases.
    fn finish_job(
        &self,
        job: JobId,
        to: Lifecycle,
        failure: Option<String>,
    ) -> Result<(), FarmError> {
        let mut record = {
            let st = lock(&self.state);
            let Some(j) = st.jobs.get(&job) else {
                return Err(FarmError::UnknownJob(job.to_string()));
            };
            if j.record.lifecycle != Lifecycle::Active {
                return Ok(());
            }
            j.record.clone()
        };
        record.lifecycle = to;
        record.failure = failure;
        record.finished_at_ms = Some(now_ms());
        let mut txn = self.store.write()?;
        txn.put_job(&record)?;
        txn.commit()?;
        let mut st = lock(&self.state);
        let why = match to {
            Lifecycle::Failed => "job failed",
            _ => "job cancelled",
        };
        st.revoke_job(job, why);
        if let Some(j) = st.jobs.get_mut(&job) {
            j.record = record;
        }
        metrics::gauge!("farm_queue_depth").set(st.queue_depth() as f64);
        drop(st);
        let _ = self.events.send(job);
        Ok(())
    }
}

#[cfg(test)]
mod tests;
