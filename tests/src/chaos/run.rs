//! Runs one schedule against real processes: starts the farm, submits the
//! jobs, fires the faults as the farm's progress reaches their thresholds,
//! waits for every job, and compares each EXR bit for bit with a local
//! render.

use std::collections::{BTreeMap, HashMap};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde_json::{Value, json};

use super::process::{Coordinator, Program, Signal, Worker, note, signal};
use super::proxy::CuttingProxy;
use super::schedule::{FaultKind, Schedule};
use crate::{Api, Render, assert_same_image};

/// What the bench needs across schedules.
pub struct Bench {
    /// How to start the coordinator.
    pub coordinator: Program,
    /// How to start a worker.
    pub worker: Program,
    /// A job not done this long after the schedule's last fault is lost:
    /// generous, since the machine may be loaded by other work.
    pub lost_after: Duration,
    /// Keep every schedule's logs and store under this directory (failed
    /// schedules' are always kept, in the system temporary directory).
    pub keep_dir: Option<PathBuf>,
    /// Local renders by what an image depends on, computed once (shared by
    /// the schedules that run at once).
    references: Mutex<HashMap<ReferenceKey, Arc<Vec<u8>>>>,
}

/// What a reference image depends on (the determinism contract): not the
/// tile size nor the pass size, which the schedules vary freely.
type ReferenceKey = (&'static str, u32, u32, u32, u32, u64);

/// What one schedule found.
#[derive(Debug, Default)]
pub struct Outcome {
    /// The schedule's index.
    pub index: u64,
    /// Faults fired, by kind (`connection_cut` from the proxy).
    pub faults: BTreeMap<&'static str, u64>,
    /// Faults whose threshold came only after every job was done, or that
    /// found no running worker to hit: not fired.
    pub skipped_faults: u64,
    /// Jobs submitted, and how many of them were extended.
    pub jobs: u64,
    pub extends: u64,
    /// Jobs that never finished, failed, or vanished after a restart.
    pub lost: Vec<String>,
    /// Jobs whose EXR differs from the local render.
    pub wrong: Vec<String>,
    /// Surprises that cost no job (a process exiting by itself, a restart
    /// that forgot acknowledged work), reported rather than hidden.
    pub anomalies: Vec<String>,
    /// From the end of the last fault to the last job done (zero when the
    /// jobs were done first); `None` without faults.
    pub recovery: Option<Duration>,
    /// The schedule's wall time.
    pub elapsed: Duration,
    /// Where its logs and store were kept, if they were.
    pub kept: Option<PathBuf>,
}

impl Outcome {
    /// Nothing lost, nothing wrong.
    pub fn passed(&self) -> bool {
        self.lost.is_empty() && self.wrong.is_empty()
    }
}

/// A worker slot: a worker always comes back to it after a fault.
enum Slot {
    Running(Worker),
    /// SIGSTOPped until `until`.
    Stopped {
        worker: Worker,
        until: Instant,
    },
    /// Killed or terminated; a new worker starts at `replace_at`.
    Gone {
        replace_at: Instant,
    },
}

/// A job as the bench follows it.
struct Tracked {
    id: String,
    /// What it must equal at the end (the extended total, once extended).
    render: Render,
    /// Its extend is still to come.
    extend_pending: bool,
    tasks_done: u64,
    tasks_total: u64,
    /// When the bench saw it done (cleared by an extend).
    done_at: Option<Instant>,
    /// Why it is lost, once it is.
    lost: Option<String>,
}

impl Bench {
    pub fn new(coordinator: Program, worker: Program, lost_after: Duration) -> Self {
        Self {
            coordinator,
            worker,
            lost_after,
            keep_dir: None,
            references: Mutex::new(HashMap::new()),
        }
    }

    /// Runs `schedule` and reports what it found. An `Err` is the bench
    /// failing to set up (a port, a spawn), not the farm failing a job.
    pub async fn run(&self, schedule: &Schedule) -> Result<Outcome> {
        let started = Instant::now();
        let dir = tempfile::Builder::new()
            .prefix(&format!("chaos-{}-{}-", schedule.seed, schedule.index))
            .tempdir()?;
        let mut outcome = Outcome {
            index: schedule.index,
            ..Outcome::default()
        };
        let result = self.drive(schedule, dir.path(), &mut outcome).await;
        outcome.elapsed = started.elapsed();
        let log = dir.path().join("farm.log");
        if let Err(e) = &result {
            note(&log, &format!("bench error: {e:#}"));
        }
        if !outcome.passed() || !outcome.anomalies.is_empty() || result.is_err() {
            note(&log, &format!("schedule: {}", schedule.describe()));
            note(&log, &format!("outcome: {outcome:?}"));
            outcome.kept = Some(dir.keep());
        } else if let Some(keep) = &self.keep_dir {
            let to = keep.join(format!("schedule-{}", schedule.index));
            std::fs::create_dir_all(keep)?;
            std::fs::rename(dir.keep(), &to)?;
            outcome.kept = Some(to);
        }
        result.map(|()| outcome)
    }

    async fn drive(&self, s: &Schedule, dir: &Path, out: &mut Outcome) -> Result<()> {
        let log = dir.join("farm.log");
        let mut coordinator = Coordinator::start(
            self.coordinator.clone(),
            &dir.join("data"),
            &log,
            s.lease_timeout_ms,
        )
        .await?;
        let target: SocketAddr = coordinator.grpc.parse()?;
        let proxy = CuttingProxy::start(target, s.cuts.clone()).await?;
        let api = coordinator.api();
        let mut generation = vec![0u32; s.workers];
        let mut slots: Vec<Slot> = (0..s.workers)
            .map(|i| Worker::start(&self.worker, &proxy.url, &format!("w{i}.0"), &log))
            .map(|w| w.map(Slot::Running))
            .collect::<Result<_>>()?;
        // Workers that were sent SIGTERM, until they exit, and when.
        let mut leaving: Vec<(Worker, Instant)> = Vec::new();

        let mut jobs = Vec::new();
        for plan in &s.jobs {
            let view = api.submit(&plan.render.job_body()).await?;
            jobs.push(Tracked {
                id: view["id"].as_str().context("job without id")?.to_string(),
                render: plan.render.clone(),
                extend_pending: plan.extend.is_some(),
                tasks_done: 0,
                tasks_total: view["tasks_total"].as_u64().unwrap_or(1),
                done_at: None,
                lost: None,
            });
        }
        out.jobs = jobs.len() as u64;

        let mut next_fault = 0;
        // When each fault ended: the signal, the SIGCONT, the restart.
        let mut fault_ends: Vec<Instant> = Vec::new();
        // The farm's last change of progress, for the lost-job bound.
        let mut last_tasks = (0, 0);
        let mut last_change = Instant::now();
        loop {
            let now = Instant::now();
            // Due recoveries: SIGCONT, replacement workers.
            for (i, slot) in slots.iter_mut().enumerate() {
                match slot {
                    Slot::Stopped { worker, until } if *until <= now => {
                        signal(worker.pid()?, Signal::Cont).await?;
                        fault_ends.push(Instant::now());
                        let Slot::Stopped { worker, .. } =
                            std::mem::replace(slot, Slot::Gone { replace_at: now })
                        else {
                            unreachable!("matched as stopped")
                        };
                        *slot = Slot::Running(worker);
                    }
                    Slot::Gone { replace_at } if *replace_at <= now => {
                        generation[i] += 1;
                        let name = format!("w{i}.{}", generation[i]);
                        *slot =
                            Slot::Running(Worker::start(&self.worker, &proxy.url, &name, &log)?);
                    }
                    Slot::Running(worker) => {
                        if let Some(status) = worker.exited() {
                            out.anomalies
                                .push(format!("worker {} exited by itself: {status}", worker.name));
                            *slot = Slot::Gone { replace_at: now };
                        }
                    }
                    _ => {}
                }
            }
            leaving.retain_mut(|(w, since)| match w.exited() {
                Some(status) => {
                    if !status.success() {
                        out.anomalies
                            .push(format!("worker {} exited {status} on SIGTERM", w.name));
                    }
                    false
                }
                None if since.elapsed() > Duration::from_secs(30) => {
                    out.anomalies.push(format!(
                        "worker {} still running 30 s after SIGTERM",
                        w.name
                    ));
                    let _ = w.child.start_kill();
                    false
                }
                None => true,
            });
            if let Some(status) = coordinator.exited() {
                out.anomalies
                    .push(format!("the coordinator exited by itself: {status}"));
                coordinator.restart().await?;
            }

            poll(&api, &mut jobs).await;
            let (done, total) = jobs
                .iter()
                .fold((0, 0), |(d, t), j| (d + j.tasks_done, t + j.tasks_total));
            let progress = done as f64 / total.max(1) as f64;
            let all_done = jobs
                .iter()
                .all(|j| j.lost.is_some() || (j.done_at.is_some() && !j.extend_pending));

            for (job, plan) in jobs.iter_mut().zip(&s.jobs) {
                let Some(extend) = plan.extend else { continue };
                if job.extend_pending && job.lost.is_none() && progress >= extend.at {
                    // `at` 1.0: the job is extended once it is done.
                    if extend.at >= 1.0 && job.done_at.is_none() {
                        continue;
                    }
                    if api
                        .extend(&job.id, &json!({ "spp": extend.spp }))
                        .await
                        .is_ok()
                    {
                        job.extend_pending = false;
                        job.render.spp = extend.spp;
                        job.done_at = None;
                        out.extends += 1;
                    }
                }
            }

            while next_fault < s.faults.len() && progress >= s.faults[next_fault].at {
                let fault = s.faults[next_fault];
                next_fault += 1;
                if all_done {
                    out.skipped_faults += 1;
                    continue;
                }
                let fired = match fault.kind {
                    FaultKind::CoordinatorKill { down_ms } => {
                        let before: Vec<u64> = jobs.iter().map(|j| j.tasks_done).collect();
                        coordinator.kill().await?;
                        tokio::time::sleep(Duration::from_millis(down_ms)).await;
                        coordinator.restart().await?;
                        fault_ends.push(Instant::now());
                        after_restart(&api, &mut jobs, &before, out).await;
                        true
                    }
                    FaultKind::WorkerKill {
                        worker,
                        replace_after_ms,
                    }
                    | FaultKind::WorkerTerm {
                        worker,
                        replace_after_ms,
                    } => match running(&mut slots, worker) {
                        Some(i) => {
                            let Slot::Running(mut w) = std::mem::replace(
                                &mut slots[i],
                                Slot::Gone {
                                    replace_at: Instant::now()
                                        + Duration::from_millis(replace_after_ms),
                                },
                            ) else {
                                unreachable!("matched as running")
                            };
                            if matches!(fault.kind, FaultKind::WorkerKill { .. }) {
                                w.child.kill().await?;
                            } else {
                                signal(w.pid()?, Signal::Term).await?;
                                leaving.push((w, Instant::now()));
                            }
                            fault_ends.push(Instant::now());
                            true
                        }
                        None => false,
                    },
                    FaultKind::WorkerStop { worker, for_ms } => match running(&mut slots, worker) {
                        Some(i) => {
                            let until = Instant::now() + Duration::from_millis(for_ms);
                            let Slot::Running(w) =
                                std::mem::replace(&mut slots[i], Slot::Gone { replace_at: until })
                            else {
                                unreachable!("matched as running")
                            };
                            signal(w.pid()?, Signal::Stop).await?;
                            slots[i] = Slot::Stopped { worker: w, until };
                            true
                        }
                        None => false,
                    },
                };
                if fired {
                    *out.faults.entry(fault.kind.name()).or_default() += 1;
                    note(
                        &log,
                        &format!("fired {:?} at progress {progress:.2}", fault.kind),
                    );
                } else {
                    out.skipped_faults += 1;
                }
            }

            let settled = next_fault == s.faults.len()
                && slots.iter().all(|s| matches!(s, Slot::Running(_)))
                && leaving.is_empty();
            if settled && all_done {
                break;
            }
            // Lost: nothing happened (no fault, no cut, no task done) for
            // `lost_after`, and some job is still not done.
            if (done, total) != last_tasks {
                last_tasks = (done, total);
                last_change = Instant::now();
            }
            let quiet_since = fault_ends
                .iter()
                .chain(proxy.cuts().iter())
                .chain([&last_change])
                .max()
                .copied()
                .unwrap_or(last_change);
            if quiet_since.elapsed() > self.lost_after {
                for j in jobs
                    .iter_mut()
                    .filter(|j| j.lost.is_none() && j.done_at.is_none())
                {
                    j.lost = Some(format!(
                        "no progress for {:?} ({}/{} tasks done{})",
                        self.lost_after,
                        j.tasks_done,
                        j.tasks_total,
                        if settled {
                            ""
                        } else {
                            "; faults still pending"
                        }
                    ));
                }
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }

        let cuts = proxy.cuts();
        if !cuts.is_empty() {
            out.faults.insert("connection_cut", cuts.len() as u64);
        }
        let last_fault = fault_ends.iter().chain(cuts.iter()).max().copied();
        let finished = jobs.iter().filter_map(|j| j.done_at).max();
        if let (Some(f), Some(d)) = (last_fault, finished) {
            out.recovery = Some(d.saturating_duration_since(f));
        }

        for j in &jobs {
            if let Some(why) = &j.lost {
                out.lost.push(format!("job {}: {why}", j.id));
                continue;
            }
            if let Err(e) = self.check_image(&api, j).await {
                out.wrong.push(format!("job {}: {e:#}", j.id));
            }
        }
        for (i, slot) in slots.into_iter().enumerate() {
            if let Slot::Running(mut w) | Slot::Stopped { worker: mut w, .. } = slot {
                w.child
                    .kill()
                    .await
                    .with_context(|| format!("killing worker {i}"))?;
            }
        }
        for (mut w, _) in leaving {
            let _ = w.child.kill().await;
        }
        coordinator.kill().await?;
        Ok(())
    }

    /// The job's EXR against the local render of its final settings.
    async fn check_image(&self, api: &Api, job: &Tracked) -> Result<()> {
        let view = api.job(&job.id).await?;
        if view["spp_reached"] != job.render.spp {
            anyhow::bail!(
                "spp_reached {} but the job asked for {}",
                view["spp_reached"],
                job.render.spp
            );
        }
        let farm = api.exr(&job.id).await?;
        let r = &job.render;
        let key = (r.scene, r.width, r.height, r.spp, r.max_depth, r.seed);
        let cached = self
            .references
            .lock()
            .expect("references lock")
            .get(&key)
            .cloned();
        let local = match cached {
            Some(local) => local,
            None => {
                let local = Arc::new(r.local_exr().await?);
                self.references
                    .lock()
                    .expect("references lock")
                    .insert(key, local.clone());
                local
            }
        };
        assert_same_image(&farm, &local)
    }
}

/// The running slot `preferred` or the next running one.
fn running(slots: &mut [Slot], preferred: usize) -> Option<usize> {
    (0..slots.len())
        .map(|k| (preferred + k) % slots.len())
        .find(|&i| matches!(slots[i], Slot::Running(_)))
}

/// Updates each job from `GET /jobs/{id}`; a 404 or a failed job is lost.
async fn poll(api: &Api, jobs: &mut [Tracked]) {
    for j in jobs.iter_mut().filter(|j| j.lost.is_none()) {
        match view(api, &j.id).await {
            Ok(Some(v)) => observe(j, &v),
            Ok(None) => j.lost = Some("404: the job disappeared".into()),
            // The coordinator is restarting or slow: ask again.
            Err(_) => {}
        }
    }
}

fn observe(j: &mut Tracked, v: &Value) {
    j.tasks_done = v["tasks_done"].as_u64().unwrap_or(j.tasks_done);
    j.tasks_total = v["tasks_total"].as_u64().unwrap_or(j.tasks_total);
    match v["state"].as_str() {
        Some("done") if v["spp"] == j.render.spp => {
            j.done_at.get_or_insert_with(Instant::now);
        }
        Some(state @ ("failed" | "cancelled")) => {
            j.lost = Some(format!("{state}: {}", v["failure"]));
        }
        _ => j.done_at = None,
    }
}

/// `Some(view)`, `None` on 404, `Err` when the coordinator did not answer.
async fn view(api: &Api, id: &str) -> Result<Option<Value>> {
    let r = api
        .client()
        .get(api.url(&format!("/api/v1/jobs/{id}")))
        .send()
        .await?;
    if r.status() == reqwest::StatusCode::NOT_FOUND {
        return Ok(None);
    }
    Ok(Some(r.error_for_status()?.json().await?))
}

/// Right after a restart every job is there, with no acknowledged task
/// forgotten.
async fn after_restart(api: &Api, jobs: &mut [Tracked], before: &[u64], out: &mut Outcome) {
    for (j, &was) in jobs.iter_mut().zip(before) {
        if j.lost.is_some() {
            continue;
        }
        match view(api, &j.id).await {
            Ok(Some(v)) => {
                let now = v["tasks_done"].as_u64().unwrap_or(0);
                if now < was {
                    out.anomalies.push(format!(
                        "job {}: {was} tasks done before the restart, {now} after",
                        j.id
                    ));
                }
                observe(j, &v);
            }
            Ok(None) => j.lost = Some("404 after a coordinator restart".into()),
            Err(e) => out
                .anomalies
                .push(format!("job {}: unreadable after a restart: {e:#}", j.id)),
        }
    }
}
