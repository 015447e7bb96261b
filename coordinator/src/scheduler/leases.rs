//! Workers and their leases: registration, lease long-polls (a lease
//! covers consecutive passes of one tile, sized by the worker's rate),
//! audits handed to idle workers, heartbeats, expiry and failure reports.

use super::*;

impl Scheduler {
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
                render_rate: 0.0,
                reported: false,
                lease_news: Arc::new(Notify::new()),
            },
        );
        metrics::gauge!("farm_workers").set(st.workers.len() as f64);
        id
    }

    pub(super) fn touch_worker<'a>(
        st: &'a mut State,
        worker: &str,
    ) -> Result<&'a mut WorkerRun, FarmError> {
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
        let now = tokio::time::Instant::now();
        let deadline = now + wait.min(self.inner.config.max_lease_wait);
        // How long a worker's second lease may wait for its first result.
        let rate_wait = (now + self.inner.config.lease_target).min(deadline);
        let news = lock(&self.inner.state)
            .workers
            .get(worker)
            .map(|w| w.lease_news.clone());
        loop {
            let notified = self.inner.work_available.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let lease_news = news.as_ref().map(|n| n.notified());
            let mut lease_news = std::pin::pin!(lease_news);
            if let Some(lease_news) = lease_news.as_mut().as_pin_mut() {
                lease_news.enable();
            }
            let waiting_for_rate = tokio::time::Instant::now() < rate_wait;
            if let Some(task) = self.try_lease(worker, waiting_for_rate)? {
                return Ok(Some(task));
            }
            tokio::select! {
                _ = &mut notified => {}
                _ = async { lease_news.as_mut().as_pin_mut().expect("guarded").await },
                    if lease_news.is_some() => {}
                _ = tokio::time::sleep_until(rate_wait), if waiting_for_rate => {}
                _ = tokio::time::sleep_until(deadline) => return Ok(None),
            }
        }
    }

    /// A lease for `worker` if there is work; while `wait_for_rate`, none
    /// for a worker whose first lease has not reported yet.
    fn try_lease(&self, worker: &str, wait_for_rate: bool) -> Result<Option<v1::Task>, FarmError> {
        let inner = &self.inner;
        let mut guard = lock(&inner.state);
        let st = &mut *guard;
        let (reported, holds_a_lease, rate) = {
            let w = Self::touch_worker(st, worker)?;
            let rate = if w.render_rate > 0.0 {
                w.render_rate
            } else {
                w.rate.per_second(Instant::now())
            };
            (w.reported, !w.leases.is_empty(), rate)
        };
        // A worker rendering its first lease (this is its prefetch) waits
        // for that lease's result, which gives it a rate, instead of
        // taking a second single pass: 2,000 workers starting at once sent
        // 4,000 single-pass results that held the coordinator up for
        // seconds. It waits at most `lease_target`: a client may hold
        // several leases before it reports.
        if wait_for_rate && !reported && holds_a_lease {
            return Ok(None);
        }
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
        let fleet = st
            .workers
            .values()
            .filter(|w| !w.quarantined)
            .count()
            .max(1);
        // In a job's last shortest leases, a worker still rendering gets
        // no second lease to hold behind it (its long-poll waits for its
        // result): what is left goes to workers with nothing to render,
        // and the tail is one short lease, not two.
        if holds_a_lease && self.in_tail(&st.jobs[&job_id], rate, fleet) {
            return Ok(None);
        }
        let lease_id = format!("{}-{}", inner.epoch, st.next_lease);
        st.next_lease += 1;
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

    /// The shortest lease near a job's end, in seconds: short enough for a
    /// short tail, long enough that `fleet` workers' results stay within
    /// ten times [`SchedulerConfig::max_results_per_second`].
    fn shortest_lease(&self, fleet: usize) -> f64 {
        fleet as f64 / (10.0 * self.inner.config.max_results_per_second.max(1.0))
    }

    /// Whether what `j` has queued is less than two shortest leases for
    /// each of `fleet` workers rendering `rate` pixel samples a second.
    fn in_tail(&self, j: &JobRun, rate: f64, fleet: usize) -> bool {
        let Some((tile, first, _)) = j.queue.runs().next() else {
            return false;
        };
        if rate <= 0.0 {
            return false;
        }
        let queued_seconds =
            j.queue.len() as f64 * j.pass_samples(first, tile) / (fleet as f64 * rate);
        queued_seconds < 2.0 * self.shortest_lease(fleet)
    }

    /// How many passes of `tile` from `pass` a lease should cover for a
    /// worker rendering `rate` pixel samples a second, with `fleet`
    /// workers sharing the job: enough for about
    /// [`SchedulerConfig::lease_target`], but no more than a share of what
    /// is left, so that near the end every worker still gets work and the
    /// tail stays short. A worker without a rate yet gets one pass.
    fn lease_passes(&self, j: &JobRun, pass: u32, tile: u32, rate: f64, fleet: usize) -> u32 {
        let config = &self.inner.config;
        let per_pass = j.pass_samples(pass, tile);
        // Long enough that the fleet's results stay within what the
        // committer absorbs: N workers at one result per T seconds send
        // N / T results a second.
        let target = config
            .lease_target
            .as_secs_f64()
            .max(fleet as f64 / config.max_results_per_second.max(1.0));
        let by_rate = (rate * target / per_pass).floor();
        // Half of the queue's fair share per worker, but not so short that
        // the tail's results outrun the committer.
        let by_share = (j.queue.len() as f64 + 1.0) / (2.0 * fleet as f64);
        let floor = (rate * self.shortest_lease(fleet) / per_pass).floor();
        by_rate
            .min(by_share.max(floor))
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
}
