//! A worker's result, before the committer: checked against its lease,
//! decoded and bounded, answered at once when it is an audit, otherwise
//! handed to the committer thread.

use super::*;

impl Scheduler {
    /// Validates a result and, once merged or stored durably, returns whether
    /// it was merged (false: a duplicate of a task already done).
    pub async fn submit_result(&self, mut r: ResultSubmission) -> Result<bool, FarmError> {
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
        // The bytes as received are dropped once decoded: held until the
        // committer answers, they added to the memory of every result
        // waiting in line.
        let wire = std::mem::take(&mut r.sums);
        let sums = r
            .encoding
            .decode(rect, &wire)
            .and_then(|s| s.check_samples(range.count()).map(|()| s))
            .map_err(|e| {
                FarmError::MalformedResult(format!("result for lease {}: {e}", r.lease_id))
            });
        drop(wire);
        let sums = match sums {
            Ok(s) => s,
            Err(e) => {
                lock(&self.inner.state).strike(&r.worker_id, limit, "malformed_sums");
                return Err(e);
            }
        };
        metrics::counter!("farm_rays_total").increment(r.rays);
        if let Some(w) = lock(&self.inner.state).workers.get_mut(&r.worker_id) {
            if r.render_ms > 0 {
                let samples = rect.pixel_count() as f64 * f64::from(range.count());
                let measured = samples / (r.render_ms as f64 / 1000.0);
                // Half the last result, half the ones before: a rate that
                // follows a change (another scene, a busier host) within a
                // few leases without jumping on one odd render.
                w.render_rate = if w.render_rate > 0.0 {
                    0.5 * (w.render_rate + measured)
                } else {
                    measured
                };
            }
            w.reported = true;
            w.lease_news.notify_waiters();
        }
        if is_audit {
            self.finish_audit(&r.worker_id, &r.lease_id, job, pass, tile, digest(&sums));
            return Ok(false);
        }
        let audit =
            (rand::random::<f64>() < self.inner.config.audit_fraction).then(|| digest(&sums));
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
}
