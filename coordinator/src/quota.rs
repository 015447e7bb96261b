//! Per-tenant quotas: how much of the farm one tenant may hold at once, so
//! that no tenant fills the queue, the store or the coordinator's memory at
//! the others' expense.
//!
//! A refusal is [`FarmError::QuotaExceeded`] (HTTP 403): the request is
//! well-formed and the tenant authenticated, but it may hold no more until
//! it frees some (jobs finish, or it deletes jobs or scenes). That is not a
//! rate (429 with `Retry-After` is the submission rate's answer): waiting
//! alone does not help for stored jobs and scenes. Each message names the
//! quota, its flag and the tenant's current use.
//!
//! Jobs are counted from the scheduler's job table, which is loaded from the
//! store on open; scenes and their bytes from the store's owner rows
//! ([`SceneUsage`], built on open), so the accounting survives a restart.

use std::collections::HashMap;

use crate::auth::Tenant;
use crate::error::FarmError;
use crate::job::{JobRecord, Lifecycle};

/// The quotas of every tenant (one set for all). Configurable per
/// coordinator (`cli`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Quotas {
    /// Jobs a tenant may have queued or rendering at once. Fair share
    /// splits workers among jobs, not tenants, so without it one tenant's
    /// thousand jobs would take a thousand shares of the farm.
    pub max_active_jobs: u64,
    /// Jobs a tenant may keep, finished ones included: every stored job
    /// costs the coordinator memory and every `GET /jobs` its view.
    pub max_jobs: u64,
    /// Scenes a tenant may own (built-ins are nobody's and do not count).
    pub max_scenes: u64,
    /// Bytes of scenes a tenant may own; a scene counts in full against
    /// every tenant that owns it, since each could have uploaded it alone.
    pub max_scene_bytes: u64,
}

impl Default for Quotas {
    fn default() -> Self {
        Self {
            max_active_jobs: 100,
            max_jobs: 1000,
            max_scenes: 1000,
            // 64 uploads of the default 256 MiB upload limit.
            max_scene_bytes: 16 << 30,
        }
    }
}

/// What a tenant holds of the scene quotas.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Held {
    /// Scenes it owns.
    pub scenes: u64,
    /// Their bytes, summed.
    pub bytes: u64,
}

/// Every tenant's [`Held`] scenes, keyed by tenant name as the store spells it.
#[derive(Debug, Default)]
pub struct SceneUsage {
    /// Tenants that own at least one scene.
    held: HashMap<String, Held>,
}

impl SceneUsage {
    /// The usage of the owner rows `(tenant, scene bytes)`, one per scene a
    /// tenant owns.
    pub fn from_owners<'a>(rows: impl IntoIterator<Item = (&'a str, u64)>) -> SceneUsage {
        let mut usage = SceneUsage::default();
        for (tenant, bytes) in rows {
            usage.add(tenant, bytes);
        }
        usage
    }

    pub fn of(&self, tenant: &Tenant) -> Held {
        self.held.get(tenant.as_str()).copied().unwrap_or_default()
    }

    /// `tenant` now owns one more scene, of `bytes`.
    pub fn add(&mut self, tenant: &str, bytes: u64) {
        let h = self.held.entry(tenant.to_string()).or_default();
        h.scenes += 1;
        h.bytes += bytes;
    }

    /// `tenant` no longer owns a scene of `bytes`.
    pub fn remove(&mut self, tenant: &str, bytes: u64) {
        if let Some(h) = self.held.get_mut(tenant) {
            h.scenes = h.scenes.saturating_sub(1);
            h.bytes = h.bytes.saturating_sub(bytes);
            if h.scenes == 0 {
                self.held.remove(tenant);
            }
        }
    }
}

/// (active, stored) jobs of `tenant` among `jobs`: active ones are queued
/// or rendering; stored ones are all of them.
pub fn jobs_held<'a>(jobs: impl IntoIterator<Item = &'a JobRecord>, tenant: &Tenant) -> (u64, u64) {
    jobs.into_iter()
        .filter(|r| r.tenant == *tenant)
        .fold((0, 0), |(active, stored), r| {
            (
                active + (r.lifecycle == Lifecycle::Active) as u64,
                stored + 1,
            )
        })
}

impl Quotas {
    /// Whether `tenant`, holding `active` and `stored` jobs, may add one
    /// more (`new_record`: a new job, which also counts as stored; otherwise
    /// a finished job that becomes active again).
    pub fn admit_job(
        &self,
        tenant: &Tenant,
        (active, stored): (u64, u64),
        new_record: bool,
    ) -> Result<(), FarmError> {
        if active >= self.max_active_jobs {
            return Err(FarmError::QuotaExceeded(format!(
                "tenant `{tenant}` has {active} active (queued or rendering) jobs and the active-job quota (--max-active-jobs) is {}: wait for some to finish, or cancel or delete some",
                self.max_active_jobs
            )));
        }
        if new_record && stored >= self.max_jobs {
            return Err(FarmError::QuotaExceeded(format!(
                "tenant `{tenant}` keeps {stored} jobs, finished ones included, and the job quota (--max-jobs) is {}: delete some (DELETE /api/v1/jobs/{{id}})",
                self.max_jobs
            )));
        }
        Ok(())
    }

    /// Whether `tenant`, holding `held`, may own one more scene of `bytes`.
    pub fn admit_scene(&self, tenant: &Tenant, held: Held, bytes: u64) -> Result<(), FarmError> {
        if held.scenes >= self.max_scenes {
            return Err(FarmError::QuotaExceeded(format!(
                "tenant `{tenant}` has {} scenes and the scene quota (--max-scenes) is {}: delete some (DELETE /api/v1/scenes/{{hash}})",
                held.scenes, self.max_scenes
            )));
        }
        if held.bytes.saturating_add(bytes) > self.max_scene_bytes {
            return Err(FarmError::QuotaExceeded(format!(
                "tenant `{tenant}` stores {} bytes of scenes and this one has {bytes}, over the scene-bytes quota (--max-stored-scene-bytes) of {} bytes: delete some scenes (DELETE /api/v1/scenes/{{hash}})",
                held.bytes, self.max_scene_bytes
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(r: Result<(), FarmError>) -> String {
        match r {
            Err(FarmError::QuotaExceeded(m)) => m,
            other => panic!("expected a quota refusal, got {other:?}"),
        }
    }

    #[test]
    fn a_refusal_names_the_quota_and_the_current_use() {
        let q = Quotas {
            max_active_jobs: 2,
            max_jobs: 3,
            max_scenes: 2,
            max_scene_bytes: 100,
        };
        let a = Tenant::new("a").unwrap();
        assert!(q.admit_job(&a, (1, 2), true).is_ok());
        let m = message(q.admit_job(&a, (2, 2), true));
        assert!(
            m.contains("`a` has 2 active") && m.contains("quota (--max-active-jobs) is 2"),
            "{m}"
        );
        let m = message(q.admit_job(&a, (1, 3), true));
        assert!(m.contains("keeps 3 jobs") && m.contains("is 3"), "{m}");
        // Reactivating a stored job adds no record.
        assert!(q.admit_job(&a, (1, 3), false).is_ok());

        let held = Held {
            scenes: 1,
            bytes: 60,
        };
        assert!(q.admit_scene(&a, held, 40).is_ok());
        let m = message(q.admit_scene(&a, held, 41));
        assert!(
            m.contains("stores 60 bytes") && m.contains("has 41") && m.contains("100 bytes"),
            "{m}"
        );
        let m = message(q.admit_scene(
            &a,
            Held {
                scenes: 2,
                bytes: 0,
            },
            1,
        ));
        assert!(m.contains("has 2 scenes") && m.contains("is 2"), "{m}");
    }

    #[test]
    fn scene_usage_adds_and_frees_per_tenant() {
        let mut u = SceneUsage::from_owners([("a", 10), ("a", 5), ("b", 10)]);
        let (a, b) = (Tenant::new("a").unwrap(), Tenant::new("b").unwrap());
        assert_eq!(
            u.of(&a),
            Held {
                scenes: 2,
                bytes: 15
            }
        );
        u.remove("a", 10);
        u.remove("a", 5);
        assert_eq!(u.of(&a), Held::default());
        assert_eq!(
            u.of(&b),
            Held {
                scenes: 1,
                bytes: 10
            }
        );
    }
}
