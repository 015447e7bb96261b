//! The scheduler: jobs → tasks (tile × pass), leases, validation of results,
//! in-order merging, and the single writer of the store.
//!
//! Reads and lease bookkeeping happen under one mutex in memory. Everything
//! that writes the store goes through one *committer* thread, which drains
//! the results that arrived meanwhile and commits them in one transaction
//! (group commit: one fsync for many results), then publishes the merged
//! state and acknowledges them.
//!
//! This module holds the state and its types; the operations are in:
//! [`leases`] (workers, leases, heartbeats, audits handed out), [`results`]
//! (a result checked against its lease), [`commit`] (the committer thread:
//! merge and commit), [`jobs`] (create, extend, cancel, delete, views,
//! images), [`scenes`] (uploads under a budget, deletion) and [`views`]
//! (`/metrics` load, `GET /workers`).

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
use queue::TaskQueue;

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
    /// Results a second the fleet should send at most: with N workers a
    /// lease lasts at least N / this many seconds (the committer merges
    /// and commits each result, whatever its samples; a few hundred a
    /// second on two cores, `docs/scaling.md`). Near a job's end leases
    /// shrink to a share of what is left, but not below N / (10 × this)
    /// seconds: the committer absorbs ten times this rate for the
    /// tail's few seconds, and single-pass leases to 2,000 workers were
    /// far more than it could take (a 16 s tail, `docs/scaling.md`).
    pub max_results_per_second: f64,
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
            max_results_per_second: 100.0,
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
    /// The tile's sums, laid out as `encoding` says.
    pub sums: Vec<u8>,
    pub encoding: SumsEncoding,
    /// Rays traced, for the metrics.
    pub rays: u64,
    /// How long the worker says the render took (0: not said), for the
    /// size of its next leases.
    pub render_ms: u64,
}

/// How a result's sums are laid out on the wire (`v1::SumsEncoding`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SumsEncoding {
    /// `TileSums::encode`: 68 bytes a pixel.
    Fixed,
    /// `TileSums::pack`: a width byte a pixel, the sums in that width.
    Packed,
}

impl SumsEncoding {
    fn decode(self, rect: TileRect, bytes: &[u8]) -> Result<TileSums, farm_core::AccumError> {
        match self {
            Self::Fixed => TileSums::decode(rect, bytes),
            Self::Packed => TileSums::unpack(rect, bytes),
        }
    }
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
    /// The scenes workers fetched last, newest first: a fleet starting on
    /// a job fetches one scene once per worker, and 2,000 store reads on
    /// as many blocking threads delayed the first renders.
    served_scenes: Mutex<VecDeque<(String, Arc<Vec<u8>>)>>,
}

/// Scenes kept in [`Inner::served_scenes`], and the largest kept.
const SERVED_SCENES: usize = 4;
const SERVED_SCENE_MAX_BYTES: usize = 16 << 20;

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

/// What audits compare: a hash of the sums' canonical (packed) bytes, so
/// results sent in either encoding compare equal when their sums are.
fn digest(sums: &TileSums) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    sums.pack().hash(&mut h);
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
    /// the progressive order; runs of passes per tile, not tasks.
    queue: TaskQueue,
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
    /// Pixel samples a second of rendering, from the render times its
    /// results state (0: none yet). Leases are sized by it: the merged
    /// samples over a wall-clock window lag behind while results wait in
    /// line and count the time between leases, and a worker sized by them
    /// grew its leases a pass or two at a time.
    render_rate: f64,
    /// Whether a valid result of it arrived (its rate is known, unless
    /// the results state no render time).
    reported: bool,
    /// Woken by each of its results and whenever one of its leases ends:
    /// a prefetch long-poll that waits for the worker's first rate, or for
    /// its lease to end in a job's tail.
    lease_news: Arc<Notify>,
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
            queue: TaskQueue::default(),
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
                let t = t as u32;
                let open =
                    |p: u32| !tile.pending_covers(p) && !self.in_flight.contains_key(&(p, t));
                if tile.pending.is_empty() && self.in_flight.is_empty() {
                    self.queue.insert_run(t, tile.merged, n);
                    continue;
                }
                let mut p = tile.merged;
                while p < n {
                    let start = p;
                    while p < n && open(p) {
                        p += 1;
                    }
                    self.queue.insert_run(t, start, p);
                    p += 1;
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

    /// Pixel samples of one pass of one tile (at least 1).
    fn pass_samples(&self, pass: u32, tile: u32) -> f64 {
        let pixels = self.grid.tile(tile as usize).map_or(1, |r| r.pixel_count());
        let samples = self.passes.get(pass as usize).map_or(1, |p| p.count());
        (pixels as f64 * f64::from(samples)).max(1.0)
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
            w.lease_news.notify_waiters();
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
                j.queue.insert(&key);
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
            served_scenes: Mutex::new(VecDeque::new()),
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

    /// Whether the store answers (for `/readyz`).
    pub fn check_store(&self) -> Result<(), FarmError> {
        Ok(self.inner.store.check()?)
    }

    /// The coordinator's memory budget (`--max-memory`).
    pub fn memory(&self) -> &MemoryBudget {
        &self.inner.memory
    }
}

mod commit;
mod jobs;
mod leases;
mod queue;
mod results;
mod scenes;
mod views;

#[cfg(test)]
mod tests;
