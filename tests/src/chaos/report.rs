//! The bench's totals over its schedules: schedules, faults by kind, lost
//! jobs, wrong images, the worst time to finish after the last fault.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Duration;

use serde_json::{Value, json};

use super::run::Outcome;

/// A finding, with the schedule that reproduces it (`--only INDEX`).
#[derive(Clone, Debug)]
pub struct Finding {
    pub index: u64,
    pub what: String,
}

/// Totals over the schedules run.
#[derive(Debug, Default)]
pub struct Report {
    /// The run's seed.
    pub seed: u64,
    /// Schedules that ran to their end (set up, faulted, checked).
    pub schedules: u64,
    /// Faults fired, by kind.
    pub faults: BTreeMap<String, u64>,
    /// Faults not fired: every job was already done, or no worker was running.
    pub skipped_faults: u64,
    /// Jobs submitted and jobs extended.
    pub jobs: u64,
    pub extends: u64,
    pub lost: Vec<Finding>,
    pub wrong: Vec<Finding>,
    /// Surprises that cost no job.
    pub anomalies: Vec<Finding>,
    /// Schedules the bench itself could not run (a port, a spawn).
    pub errors: Vec<Finding>,
    /// The longest time from a schedule's last fault to its last job done,
    /// and that schedule.
    pub worst_recovery: Option<(Duration, u64)>,
    /// The slowest schedule, and its index.
    pub slowest: Option<(Duration, u64)>,
    /// The run's wall time.
    pub elapsed: Duration,
}

impl Report {
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            ..Self::default()
        }
    }

    pub fn add(&mut self, o: &Outcome) {
        let finding = |what: &String| Finding {
            index: o.index,
            what: what.clone(),
        };
        self.schedules += 1;
        for (kind, n) in &o.faults {
            *self.faults.entry(kind.to_string()).or_default() += n;
        }
        self.skipped_faults += o.skipped_faults;
        self.jobs += o.jobs;
        self.extends += o.extends;
        self.lost.extend(o.lost.iter().map(finding));
        self.wrong.extend(o.wrong.iter().map(finding));
        self.anomalies.extend(o.anomalies.iter().map(finding));
        if let Some(r) = o.recovery
            && self.worst_recovery.is_none_or(|(w, _)| r > w)
        {
            self.worst_recovery = Some((r, o.index));
        }
        if self.slowest.is_none_or(|(w, _)| o.elapsed > w) {
            self.slowest = Some((o.elapsed, o.index));
        }
    }

    /// A schedule the bench could not run.
    pub fn error(&mut self, index: u64, e: &anyhow::Error) {
        self.errors.push(Finding {
            index,
            what: format!("{e:#}"),
        });
    }

    /// Nothing lost, nothing wrong, every schedule run.
    pub fn passed(&self) -> bool {
        self.lost.is_empty() && self.wrong.is_empty() && self.errors.is_empty()
    }

    /// The report for people.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "chaos bench, seed {}: {} schedules in {:.0} s",
            self.seed,
            self.schedules,
            self.elapsed.as_secs_f64()
        );
        let faults: Vec<String> = self
            .faults
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        let total: u64 = self.faults.values().sum();
        let _ = writeln!(
            s,
            "faults: {total} ({}); not fired: {}",
            faults.join(", "),
            self.skipped_faults
        );
        let _ = writeln!(s, "jobs: {} ({} extended)", self.jobs, self.extends);
        for (name, list) in [
            ("lost", &self.lost),
            ("wrong", &self.wrong),
            ("anomalies", &self.anomalies),
            ("bench errors", &self.errors),
        ] {
            let _ = writeln!(s, "{name}: {}", list.len());
            for f in list {
                let _ = writeln!(s, "  --only {}: {}", f.index, f.what);
            }
        }
        if let Some((d, i)) = self.worst_recovery {
            let _ = writeln!(
                s,
                "worst time to finish after the last fault: {:.2} s (--only {i})",
                d.as_secs_f64()
            );
        }
        if let Some((d, i)) = self.slowest {
            let _ = writeln!(s, "slowest schedule: {:.2} s (--only {i})", d.as_secs_f64());
        }
        let _ = write!(s, "{}", if self.passed() { "PASS" } else { "FAIL" });
        s
    }

    /// The report as one JSON object.
    pub fn json(&self) -> Value {
        let list = |l: &[Finding]| {
            l.iter()
                .map(|f| json!({ "index": f.index, "what": f.what }))
                .collect::<Vec<_>>()
        };
        json!({
            "seed": self.seed,
            "schedules": self.schedules,
            "faults": self.faults,
            "faults_not_fired": self.skipped_faults,
            "jobs": self.jobs,
            "extends": self.extends,
            "lost": self.lost.len(),
            "wrong": self.wrong.len(),
            "lost_jobs": list(&self.lost),
            "wrong_images": list(&self.wrong),
            "anomalies": list(&self.anomalies),
            "bench_errors": list(&self.errors),
            "worst_recovery_s": self.worst_recovery.map(|(d, _)| d.as_secs_f64()),
            "worst_recovery_schedule": self.worst_recovery.map(|(_, i)| i),
            "slowest_schedule_s": self.slowest.map(|(d, _)| d.as_secs_f64()),
            "elapsed_s": self.elapsed.as_secs_f64(),
            "passed": self.passed(),
        })
    }
}
