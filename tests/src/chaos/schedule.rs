//! What one schedule does, drawn from `(seed, index)` alone: the farm's
//! shape, the jobs it renders and the faults it suffers. Nothing here looks
//! at a clock or at the farm, so `--only INDEX` replays the same plan.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Render;

/// One schedule's plan.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// Its place in the run: `--only INDEX` replays it.
    pub index: u64,
    /// The run's seed it was drawn from (with `index`).
    pub seed: u64,
    /// Worker processes at once (one render thread each: two cores).
    pub workers: usize,
    /// The coordinator's `--lease-timeout-ms`: short, so that a stopped
    /// worker's lease expires within a schedule of seconds.
    pub lease_timeout_ms: u64,
    /// The jobs submitted at the start, in order.
    pub jobs: Vec<JobPlan>,
    /// Process faults, each fired when the farm's progress reaches its
    /// threshold (sorted by threshold).
    pub faults: Vec<FaultPlan>,
    /// The proxy's plan for the first connections it accepts (the n-th
    /// accepted connection gets `cuts[n]`); later connections pass intact,
    /// so that every schedule can finish.
    pub cuts: Vec<CutPlan>,
}

/// A job of a schedule.
#[derive(Clone, Debug)]
pub struct JobPlan {
    /// The job as submitted (and the local render it must equal, with
    /// `extend`'s total when there is one).
    pub render: Render,
    /// Extend the job to a new total spp once the farm's progress reaches
    /// the threshold (1.0: once the job is done).
    pub extend: Option<Extend>,
}

/// An `extend` of a running or finished job.
#[derive(Clone, Copy, Debug)]
pub struct Extend {
    /// Farm progress (tasks done / tasks in all jobs) that triggers it.
    pub at: f64,
    /// The new total spp (`POST /jobs/{id}/extend {"spp": total}`).
    pub spp: u32,
}

/// A process fault and when it fires.
#[derive(Clone, Copy, Debug)]
pub struct FaultPlan {
    /// Farm progress (tasks done / tasks in all jobs) that triggers it.
    pub at: f64,
    pub kind: FaultKind,
}

/// The process faults of the model; connection cuts are the proxy's
/// ([`CutPlan`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaultKind {
    /// SIGKILL a worker (the slot's next running one); a new worker takes its
    /// slot `replace_after_ms` later.
    WorkerKill {
        worker: usize,
        replace_after_ms: u64,
    },
    /// SIGSTOP a worker for `for_ms` (longer than the lease timeout), then
    /// SIGCONT: its lease expires and its late result races the new one.
    WorkerStop { worker: usize, for_ms: u64 },
    /// SIGTERM a worker: it hands its task back and exits; a new worker takes
    /// its slot `replace_after_ms` later.
    WorkerTerm {
        worker: usize,
        replace_after_ms: u64,
    },
    /// SIGKILL the coordinator, and restart it `down_ms` later on the same
    /// data directory and ports.
    CoordinatorKill { down_ms: u64 },
}

impl FaultKind {
    /// The name the report counts it under.
    pub fn name(&self) -> &'static str {
        match self {
            FaultKind::WorkerKill { .. } => "worker_sigkill",
            FaultKind::WorkerStop { .. } => "worker_sigstop",
            FaultKind::WorkerTerm { .. } => "worker_sigterm",
            FaultKind::CoordinatorKill { .. } => "coordinator_sigkill",
        }
    }
}

/// Where the proxy cuts one connection: after forwarding this many bytes
/// towards the coordinator (`up`) or towards the worker (`down`), whichever
/// comes first; `None`: that direction is never cut.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CutPlan {
    pub up: Option<u64>,
    pub down: Option<u64>,
}

/// Bytes a cut is drawn from, log-uniformly: from inside the HTTP/2 preface
/// (24 bytes) to past a few tiles' results (a 32² tile's sums are ~50 KiB).
const CUT_BYTES: std::ops::RangeInclusive<u32> = 4..=18;

impl Schedule {
    /// The schedule `index` of the run seeded `seed`.
    pub fn generate(seed: u64, index: u64) -> Self {
        // The ChaCha stream is specified (unlike `StdRng`'s, which may change
        // between rand releases), so a seed names the same schedules for good.
        let mut key = [0u8; 32];
        key[..8].copy_from_slice(&seed.to_le_bytes());
        key[8..16].copy_from_slice(&index.to_le_bytes());
        let mut rng = ChaCha8Rng::from_seed(key);

        let workers = rng.random_range(2..=3);
        let lease_timeout_ms = [1000, 1500, 2000][rng.random_range(0..3)];
        let jobs = (0..if rng.random_bool(0.3) { 2 } else { 1 })
            .map(|_| JobPlan::draw(&mut rng))
            .collect();
        let mut faults: Vec<FaultPlan> = (0..rng.random_range(1..=4))
            .map(|_| FaultPlan {
                at: rng.random_range(0.0..0.85),
                kind: FaultKind::draw(&mut rng, workers, lease_timeout_ms),
            })
            .collect();
        faults.sort_by(|a, b| a.at.total_cmp(&b.at));
        let cuts = (0..rng.random_range(0..=4))
            .map(|_| CutPlan::draw(&mut rng))
            .collect();
        Self {
            index,
            seed,
            workers,
            lease_timeout_ms,
            jobs,
            faults,
            cuts,
        }
    }

    /// What the plan holds, on one line (printed with a failing schedule).
    pub fn describe(&self) -> String {
        let jobs: Vec<String> = self
            .jobs
            .iter()
            .map(|j| {
                let r = &j.render;
                let mut s = format!(
                    "{}x{} spp {} pass {} tile {} depth {} seed {}",
                    r.width, r.height, r.spp, r.pass_spp, r.tile_size, r.max_depth, r.seed
                );
                if let Some(e) = j.extend {
                    s += &format!(" extend to {} at {:.2}", e.spp, e.at);
                }
                s
            })
            .collect();
        let faults: Vec<String> = self
            .faults
            .iter()
            .map(|f| format!("{:?} at {:.2}", f.kind, f.at))
            .collect();
        format!(
            "workers {}, lease {} ms; jobs [{}]; faults [{}]; cuts {:?}",
            self.workers,
            self.lease_timeout_ms,
            jobs.join("; "),
            faults.join("; "),
            self.cuts
        )
    }
}

impl JobPlan {
    fn draw(rng: &mut ChaCha8Rng) -> Self {
        let pick = |rng: &mut ChaCha8Rng, v: &[u32]| v[rng.random_range(0..v.len())];
        // Few distinct images (size, spp, depth, seed), so the local
        // references are mostly cached; tiles and passes vary freely, since
        // no split of the samples may change a bit.
        let render = Render {
            scene: "cornell-box",
            width: pick(rng, &[32, 48, 64]),
            height: pick(rng, &[32, 64]),
            spp: pick(rng, &[16, 32, 48]),
            pass_spp: pick(rng, &[4, 8, 16]),
            tile_size: pick(rng, &[16, 24, 32, 64]),
            max_depth: pick(rng, &[4, 6]),
            seed: pick(rng, &[1, 2]) as u64,
        };
        let extend = rng.random_bool(0.3).then(|| Extend {
            // A third of extends land on a finished job.
            at: if rng.random_bool(0.33) {
                1.0
            } else {
                rng.random_range(0.1..0.9)
            },
            spp: render.spp + pick(rng, &[8, 16]),
        });
        Self { render, extend }
    }

    /// The total the job ends with.
    pub fn final_spp(&self) -> u32 {
        self.extend.map_or(self.render.spp, |e| e.spp)
    }
}

impl FaultKind {
    fn draw(rng: &mut ChaCha8Rng, workers: usize, lease_timeout_ms: u64) -> Self {
        let worker = rng.random_range(0..workers);
        match rng.random_range(0..4) {
            0 => FaultKind::WorkerKill {
                worker,
                replace_after_ms: rng.random_range(0..1000),
            },
            1 => FaultKind::WorkerStop {
                worker,
                for_ms: lease_timeout_ms + rng.random_range(300..1500),
            },
            2 => FaultKind::WorkerTerm {
                worker,
                replace_after_ms: rng.random_range(0..1000),
            },
            _ => FaultKind::CoordinatorKill {
                down_ms: rng.random_range(0..1500),
            },
        }
    }
}

impl CutPlan {
    fn draw(rng: &mut ChaCha8Rng) -> Self {
        let bytes = |rng: &mut ChaCha8Rng| {
            let bits = rng.random_range(CUT_BYTES);
            let low = 1u64 << (bits - 1);
            rng.random_range(low..=low * 2)
        };
        match rng.random_range(0..3) {
            0 => CutPlan {
                up: Some(bytes(rng)),
                down: None,
            },
            1 => CutPlan {
                up: None,
                down: Some(bytes(rng)),
            },
            _ => CutPlan {
                up: Some(bytes(rng)),
                down: Some(bytes(rng)),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_and_index_name_one_schedule() {
        let a = Schedule::generate(1, 17).describe();
        assert_eq!(a, Schedule::generate(1, 17).describe());
        assert_ne!(a, Schedule::generate(1, 18).describe());
        assert_ne!(a, Schedule::generate(2, 17).describe());
    }

    #[test]
    fn two_hundred_schedules_draw_every_fault_kind_and_cuts() {
        let schedules: Vec<Schedule> = (0..200).map(|i| Schedule::generate(1, i)).collect();
        for kind in [
            "worker_sigkill",
            "worker_sigstop",
            "worker_sigterm",
            "coordinator_sigkill",
        ] {
            let n = schedules
                .iter()
                .flat_map(|s| &s.faults)
                .filter(|f| f.kind.name() == kind)
                .count();
            assert!(n >= 40, "{kind}: {n}");
        }
        assert!(schedules.iter().map(|s| s.cuts.len()).sum::<usize>() >= 200);
        for s in &schedules {
            for f in &s.faults {
                if let FaultKind::WorkerStop { for_ms, .. } = f.kind {
                    assert!(for_ms > s.lease_timeout_ms, "stopped longer than a lease");
                }
            }
        }
    }
}
