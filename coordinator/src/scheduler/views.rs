//! What the farm shows of itself: load for `/metrics` and the workers for
//! `GET /workers`.

use super::*;

impl Scheduler {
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
            for (tile, first, end) in j.queue.runs() {
                let pixels = j.grid.tile(tile as usize).map_or(0, |r| r.pixel_count()) as u64;
                // Passes are consecutive sample ranges.
                let samples = match (j.passes.get(first as usize), j.passes.get(end as usize - 1)) {
                    (Some(a), Some(b)) => u64::from(b.end() - a.first()),
                    _ => 0,
                };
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
