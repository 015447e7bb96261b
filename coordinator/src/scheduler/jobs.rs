//! Jobs: creation, extension (more passes, or a noise target), cancel,
//! delete, their views and their images.

use super::*;

impl Scheduler {
    /// `job` if it belongs to `tenant`; another tenant's job is unknown,
    /// exactly like a missing one, so its existence does not leak.
    pub fn owned(&self, tenant: &Tenant, job: JobId) -> Result<JobId, FarmError> {
        let st = lock(&self.inner.state);
        match st.jobs.get(&job) {
            Some(j) if j.record.tenant == *tenant => Ok(job),
            _ => Err(FarmError::UnknownJob(job.to_string())),
        }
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
}
