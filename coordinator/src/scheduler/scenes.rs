//! Scene uploads (imported and built under a budget on their own thread,
//! charged to the tenant's quota), deletion, and the bytes workers fetch.

use super::*;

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

impl Scheduler {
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
            if orphan {
                inner.served().retain(|(h, _)| *h != hash);
            }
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
        self.inner
            .store
            .scene(hash)?
            .ok_or_else(|| FarmError::UnknownScene(hash.to_string()))
    }

    /// Built-in scenes (named by their hash, as job views show them) are
    /// everyone's; an uploaded one is its uploaders'.
    fn scene_visible(&self, tenant: &Tenant, hash: &str) -> Result<bool, FarmError> {
        Ok(
            builtin_name(hash).is_some()
                || self.inner.store.scene_visible(hash, tenant.as_str())?,
        )
    }

    /// Scene `hash` if it is among the few served last (no store read).
    pub fn served_scene(&self, hash: &str) -> Option<Arc<Vec<u8>>> {
        let served = self.inner.served();
        served
            .iter()
            .find(|(h, _)| h == hash)
            .map(|(_, b)| b.clone())
    }

    /// A scene's bytes for a worker, from the few served last when there,
    /// else from the store (a blocking read), kept for the next fetch.
    pub fn scene(&self, hash: &str) -> Result<Arc<Vec<u8>>, FarmError> {
        if let Some(bytes) = self.served_scene(hash) {
            return Ok(bytes);
        }
        let bytes = Arc::new(
            self.inner
                .store
                .scene(hash)?
                .ok_or_else(|| FarmError::UnknownScene(hash.to_string()))?,
        );
        if bytes.len() <= SERVED_SCENE_MAX_BYTES {
            let mut served = self.inner.served();
            if !served.iter().any(|(h, _)| h == hash) {
                served.push_front((hash.to_string(), bytes.clone()));
                served.truncate(SERVED_SCENES);
            }
        }
        Ok(bytes)
    }
}

impl Inner {
    /// The scenes workers fetched last ([`Inner::served_scenes`]).
    fn served(&self) -> MutexGuard<'_, VecDeque<(String, Arc<Vec<u8>>)>> {
        self.served_scenes.lock().unwrap_or_else(|e| e.into_inner())
    }
}
