//! The committer thread, the store's one writer: it drains the results
//! that arrived meanwhile, merges each tile's passes in order in one
//! transaction (group commit, one fsync), then publishes the new state and
//! answers the results; and it moves jobs to their terminal states.

use super::*;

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
    pub(super) fn run_committer(self: Arc<Self>, mut rx: mpsc::Receiver<Command>) {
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
                        let sums = txn
                            .take_pending(m.job, m.tile, w.rect, w.merged)?
                            .ok_or_else(|| {
                                StoreError::Corrupt(format!(
                                    "job {} tile {} pass {} pending but not stored",
                                    m.job, m.tile, w.merged
                                ))
                            })?;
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
    pub(super) fn finish_job(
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
