//! The coordinator's memory budget (`--max-memory`): work whose memory is
//! large and known in advance (an image encode, a result waiting for its
//! merge, an upload being imported) reserves its estimated bytes before it
//! starts and gives them back when it ends. Past the budget the work is
//! refused with [`FarmError::Busy`] (503 with `Retry-After` on REST,
//! UNAVAILABLE to a worker, which retries) instead of growing the process
//! until the kernel's OOM killer ends it for every tenant.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::FarmError;

/// Share of the machine's (or the container's) memory the default budget
/// takes: the rest is for what is not reserved (connections, the store's
/// cache, the runtime) and for the other processes.
const DEFAULT_SHARE: f64 = 0.5;

/// The default budget where the machine's memory cannot be read.
const FALLBACK_BYTES: u64 = 4 << 30;

/// A number of bytes shared by everything that reserves from it; cheap to
/// clone (all clones share the one count).
#[derive(Clone, Debug)]
pub struct MemoryBudget {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    /// What may be reserved at once.
    limit: u64,
    /// What is reserved now.
    reserved: AtomicU64,
}

/// Bytes held from a [`MemoryBudget`]; given back when dropped.
#[derive(Debug)]
pub struct Reservation {
    /// The budget to give them back to.
    inner: Arc<Inner>,
    /// How many.
    bytes: u64,
}

impl MemoryBudget {
    pub fn new(limit: u64) -> MemoryBudget {
        metrics::gauge!("farm_memory_budget_bytes").set(limit as f64);
        MemoryBudget {
            inner: Arc::new(Inner {
                limit,
                reserved: AtomicU64::new(0),
            }),
        }
    }

    /// Half the memory this process may use: the container's limit
    /// (cgroup v2 `memory.max`) or the machine's, whichever is smaller.
    pub fn default_limit() -> u64 {
        let machine = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("MemTotal:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
                .map(|kib| kib * 1024)
        });
        let container = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok());
        match (machine, container) {
            (None, None) => FALLBACK_BYTES,
            (m, c) => {
                (m.unwrap_or(u64::MAX).min(c.unwrap_or(u64::MAX)) as f64 * DEFAULT_SHARE) as u64
            }
        }
    }

    pub fn limit(&self) -> u64 {
        self.inner.limit
    }

    /// Bytes reserved now.
    pub fn reserved(&self) -> u64 {
        self.inner.reserved.load(Ordering::Relaxed)
    }

    /// Reserves `bytes` for `what` (named in the refusal), or refuses if
    /// they do not fit beside what is reserved already. A reservation
    /// larger than the whole budget can never succeed, and the refusal
    /// says so (the operator must raise the budget).
    pub fn reserve(&self, bytes: u64, what: &str) -> Result<Reservation, FarmError> {
        let limit = self.inner.limit;
        if bytes > limit {
            metrics::counter!("farm_memory_refused_total").increment(1);
            return Err(FarmError::Busy(format!(
                "{what} needs about {} of memory, more than this coordinator's whole budget of {} (--max-memory)",
                mib(bytes),
                mib(limit)
            )));
        }
        let taken = self
            .inner
            .reserved
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |now| {
                now.checked_add(bytes).filter(|&total| total <= limit)
            });
        match taken {
            Ok(before) => {
                metrics::gauge!("farm_memory_reserved_bytes").set((before + bytes) as f64);
                Ok(Reservation {
                    inner: self.inner.clone(),
                    bytes,
                })
            }
            Err(now) => {
                metrics::counter!("farm_memory_refused_total").increment(1);
                Err(FarmError::Busy(format!(
                    "{what} needs about {} of memory and {} of this coordinator's {} budget is in use (--max-memory); retry when other downloads, uploads or merges have finished",
                    mib(bytes),
                    mib(now),
                    mib(limit)
                )))
            }
        }
    }
}

impl Reservation {
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        let after = self.inner.reserved.fetch_sub(self.bytes, Ordering::AcqRel) - self.bytes;
        metrics::gauge!("farm_memory_reserved_bytes").set(after as f64);
    }
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1 << 20) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reservations_share_the_budget_and_give_it_back_when_dropped() {
        let budget = MemoryBudget::new(100);
        let a = budget.reserve(60, "a").unwrap();
        assert!(matches!(budget.reserve(50, "b"), Err(FarmError::Busy(_))));
        let b = budget.reserve(40, "b").unwrap();
        assert_eq!(budget.reserved(), 100);
        drop(a);
        assert_eq!(budget.reserved(), 40);
        assert!(budget.reserve(60, "c").is_ok());
        drop(b);
        assert_eq!(budget.reserved(), 0);
        assert!(
            matches!(budget.reserve(101, "d"), Err(FarmError::Busy(m)) if m.contains("whole budget"))
        );
        assert!(MemoryBudget::default_limit() > 0);
    }
}
