//! What a fleet run measured, computed from the workers' tallies and the
//! coordinator's `/proc` figures, printed as one JSON line or as text.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use super::coordinator::Usage;
use super::run::FleetConfig;
use super::worker::Tally;

/// Bytes in a megabyte (decimal, as network rates are quoted).
const MB: f64 = 1e6;

/// The run's raw material.
pub struct Measured<'a> {
    pub config: &'a FleetConfig,
    /// The job as the coordinator made it.
    pub job: JobShape,
    /// From the job's submission to its end, by the coordinator's clock
    /// (`finished_at_ms − created_at_ms`).
    pub wall: Duration,
    /// When the job was submitted, by the simulator's clock.
    pub submitted: Instant,
    /// The coordinator's usage at submission and at the end, when known.
    pub coordinator: Option<(Usage, Usage)>,
    /// The simulator's own, likewise.
    pub simulator: (Usage, Usage),
    pub tallies: &'a [Tally],
}

/// A job's size and grid, as the coordinator reports them.
#[derive(Clone, Copy, Debug, Default)]
pub struct JobShape {
    pub width: u32,
    pub height: u32,
    pub spp: u32,
    pub tile_size: u32,
    pub pass_spp: u32,
    /// Tiles × passes.
    pub tasks: u64,
}

/// The figures of one run (`docs/scaling.md` says what each means).
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub workers: usize,
    pub samples_per_second: f64,
    pub width: u32,
    pub height: u32,
    pub spp: u32,
    pub tile_size: u32,
    pub pass_spp: u32,
    pub tasks: u64,
    pub total_samples: u64,
    pub wall_s: f64,
    pub ideal_s: f64,
    pub busy_fraction: f64,
    /// The busy fraction in each tenth of the wall window, first to last:
    /// where the idle time is (a slow start, a long tail).
    pub busy_by_tenth: Vec<f64>,
    pub results: u64,
    pub results_merged: u64,
    /// Pixel samples of the merged results: the job's total when every
    /// sample was merged exactly once, however leases grouped passes.
    pub samples_merged: u64,
    pub results_per_s: f64,
    pub leases: u64,
    pub leases_per_s: f64,
    pub empty_polls: u64,
    pub lease_p50_ms: f64,
    pub lease_p99_ms: f64,
    pub submit_p50_ms: f64,
    pub submit_p99_ms: f64,
    pub ingress_mb_per_s: f64,
    pub wire_bytes_per_pixel: f64,
    pub wire_bytes_per_sample: f64,
    pub coordinator_cpu_percent: Option<f64>,
    pub coordinator_rss_mb: Option<f64>,
    pub coordinator_end_rss_mb: Option<f64>,
    pub coordinator_disk_mb_per_s: Option<f64>,
    pub simulator_cpu_percent: f64,
    pub simulator_lag_p99_ms: f64,
    pub submit_retries: u64,
    pub refused: u64,
    pub abandoned: u64,
    pub heartbeats: u64,
    pub scene_fetches: u64,
    pub errors: Vec<String>,
}

/// The `p`-quantile (0 < p ≤ 1) of `values` in milliseconds, nearest rank.
fn quantile_ms(values: &mut [Duration], p: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_unstable();
    let rank = ((p * values.len() as f64).ceil() as usize).clamp(1, values.len());
    values[rank - 1].as_secs_f64() * 1e3
}

/// The length of `[start, start + len)` that lies in `[from, to)`.
fn overlap(start: Instant, len: Duration, from: Instant, to: Instant) -> Duration {
    let (a, b) = (start.max(from), (start + len).min(to));
    b.saturating_duration_since(a)
}

impl Report {
    pub fn new(m: &Measured) -> Self {
        let (c, j) = (m.config, m.job);
        let wall = m.wall.as_secs_f64().max(1e-9);
        let end = m.submitted + m.wall;
        let all = || m.tallies.iter();
        let acks = || all().flat_map(|t| &t.acks);
        let busy: Duration = all()
            .flat_map(|t| &t.renders)
            .map(|r| overlap(r.start, r.busy, m.submitted, end))
            .sum();
        let mut lease = all()
            .flat_map(|t| &t.leases)
            .map(|l| l.at.saturating_duration_since(l.asked.max(m.submitted)))
            .collect::<Vec<_>>();
        let mut submit = acks().map(|a| a.latency).collect::<Vec<_>>();
        let mut lag = all()
            .flat_map(|t| t.renders.iter().map(|r| r.lag))
            .collect::<Vec<_>>();
        let bytes: u64 = all().map(|t| t.bytes_sent).sum();
        let pixels: u64 = acks().map(|a| a.pixels).sum();
        let samples: u64 = acks().map(|a| a.samples).sum();
        let sum = |f: fn(&Tally) -> u64| all().map(f).sum::<u64>();
        let total_samples = u64::from(j.width) * u64::from(j.height) * u64::from(j.spp);
        let cpu = |(a, b): (Usage, Usage)| 100.0 * (b.cpu - a.cpu).as_secs_f64() / wall;
        let per = |n: u64, d: u64| if d == 0 { 0.0 } else { n as f64 / d as f64 };
        Self {
            workers: c.workers,
            samples_per_second: c.samples_per_second,
            width: j.width,
            height: j.height,
            spp: j.spp,
            tile_size: j.tile_size,
            pass_spp: j.pass_spp,
            tasks: j.tasks,
            total_samples,
            wall_s: m.wall.as_secs_f64(),
            ideal_s: total_samples as f64 / (c.workers as f64 * c.samples_per_second),
            busy_fraction: busy.as_secs_f64() / (c.workers as f64 * wall),
            busy_by_tenth: (0..10)
                .map(|k| {
                    let from = m.submitted + m.wall * k / 10;
                    let to = m.submitted + m.wall * (k + 1) / 10;
                    let busy: Duration = all()
                        .flat_map(|t| &t.renders)
                        .map(|r| overlap(r.start, r.busy, from, to))
                        .sum();
                    busy.as_secs_f64() / (c.workers as f64 * wall / 10.0)
                })
                .collect(),
            results: acks().count() as u64,
            results_merged: acks().filter(|a| a.merged).count() as u64,
            samples_merged: acks().filter(|a| a.merged).map(|a| a.samples).sum(),
            results_per_s: acks().count() as f64 / wall,
            leases: lease.len() as u64,
            leases_per_s: lease.len() as f64 / wall,
            empty_polls: sum(|t| t.empty_polls),
            lease_p50_ms: quantile_ms(&mut lease, 0.5),
            lease_p99_ms: quantile_ms(&mut lease, 0.99),
            submit_p50_ms: quantile_ms(&mut submit, 0.5),
            submit_p99_ms: quantile_ms(&mut submit, 0.99),
            ingress_mb_per_s: bytes as f64 / MB / wall,
            wire_bytes_per_pixel: per(bytes, pixels),
            wire_bytes_per_sample: per(bytes, samples),
            coordinator_cpu_percent: m.coordinator.map(cpu),
            coordinator_rss_mb: m.coordinator.map(|(_, b)| b.peak_rss as f64 / MB),
            coordinator_end_rss_mb: m.coordinator.map(|(_, b)| b.rss as f64 / MB),
            coordinator_disk_mb_per_s: m
                .coordinator
                .map(|(a, b)| b.written.saturating_sub(a.written) as f64 / MB / wall),
            simulator_cpu_percent: cpu(m.simulator),
            simulator_lag_p99_ms: quantile_ms(&mut lag, 0.99),
            submit_retries: sum(|t| t.submit_retries),
            refused: sum(|t| t.refused),
            abandoned: sum(|t| t.abandoned),
            heartbeats: sum(|t| t.heartbeats),
            scene_fetches: sum(|t| t.scene_fetches),
            errors: all()
                .flat_map(|t| t.errors.iter().cloned())
                .take(5)
                .collect(),
        }
    }

    /// One JSON object (the `--json` line).
    pub fn json(&self) -> Value {
        let r3 = |v: f64| (v * 1e3).round() / 1e3;
        json!({
            "workers": self.workers,
            "samples_per_second": self.samples_per_second,
            "width": self.width,
            "height": self.height,
            "spp": self.spp,
            "tile_size": self.tile_size,
            "pass_spp": self.pass_spp,
            "tasks": self.tasks,
            "total_samples": self.total_samples,
            "wall_s": r3(self.wall_s),
            "ideal_s": r3(self.ideal_s),
            "busy_fraction": r3(self.busy_fraction),
            "busy_by_tenth": self.busy_by_tenth.iter().map(|&b| r3(b)).collect::<Vec<_>>(),
            "results": self.results,
            "results_merged": self.results_merged,
            "samples_merged": self.samples_merged,
            "results_per_s": r3(self.results_per_s),
            "leases": self.leases,
            "leases_per_s": r3(self.leases_per_s),
            "empty_polls": self.empty_polls,
            "lease_p50_ms": r3(self.lease_p50_ms),
            "lease_p99_ms": r3(self.lease_p99_ms),
            "submit_p50_ms": r3(self.submit_p50_ms),
            "submit_p99_ms": r3(self.submit_p99_ms),
            "ingress_mb_per_s": r3(self.ingress_mb_per_s),
            "wire_bytes_per_pixel": r3(self.wire_bytes_per_pixel),
            "wire_bytes_per_sample": r3(self.wire_bytes_per_sample),
            "coordinator_cpu_percent": self.coordinator_cpu_percent.map(r3),
            "coordinator_rss_mb": self.coordinator_rss_mb.map(r3),
            "coordinator_end_rss_mb": self.coordinator_end_rss_mb.map(r3),
            "coordinator_disk_mb_per_s": self.coordinator_disk_mb_per_s.map(r3),
            "simulator_cpu_percent": r3(self.simulator_cpu_percent),
            "simulator_lag_p99_ms": r3(self.simulator_lag_p99_ms),
            "submit_retries": self.submit_retries,
            "refused": self.refused,
            "abandoned": self.abandoned,
            "heartbeats": self.heartbeats,
            "scene_fetches": self.scene_fetches,
            "errors": self.errors,
        })
    }

    /// A few lines for a person.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let opt = |v: Option<f64>, unit: &str| v.map_or("n/a".into(), |v| format!("{v:.1}{unit}"));
        let _ = writeln!(
            s,
            "fleet: {} workers at {:.2} M samples/s; job {}x{} {} spp, tiles {} px, passes {} spp: {} tasks",
            self.workers,
            self.samples_per_second / 1e6,
            self.width,
            self.height,
            self.spp,
            self.tile_size,
            self.pass_spp,
            self.tasks
        );
        let _ = writeln!(
            s,
            "  wall {:.2} s (ideal {:.2} s), busy fraction {:.3}",
            self.wall_s, self.ideal_s, self.busy_fraction
        );
        let tenths: Vec<String> = self
            .busy_by_tenth
            .iter()
            .map(|b| format!("{b:.2}"))
            .collect();
        let _ = writeln!(s, "  busy by tenth of the run: {}", tenths.join(" "));
        let _ = writeln!(
            s,
            "  {} results ({} merged, {} samples) = {:.0}/s, {} leases = {:.0}/s, {} empty polls",
            self.results,
            self.results_merged,
            self.samples_merged,
            self.results_per_s,
            self.leases,
            self.leases_per_s,
            self.empty_polls
        );
        let _ = writeln!(
            s,
            "  lease p50 {:.2} ms p99 {:.2} ms; submit p50 {:.2} ms p99 {:.2} ms",
            self.lease_p50_ms, self.lease_p99_ms, self.submit_p50_ms, self.submit_p99_ms
        );
        let _ = writeln!(
            s,
            "  ingress {:.1} MB/s, {:.1} B/pixel, {:.3} B/sample",
            self.ingress_mb_per_s, self.wire_bytes_per_pixel, self.wire_bytes_per_sample
        );
        let _ = writeln!(
            s,
            "  coordinator CPU {}, peak RSS {}, disk writes {}; simulator CPU {:.1} %, its timer lag p99 {:.2} ms",
            opt(self.coordinator_cpu_percent, " %"),
            opt(self.coordinator_rss_mb, " MB"),
            opt(self.coordinator_disk_mb_per_s, " MB/s"),
            self.simulator_cpu_percent,
            self.simulator_lag_p99_ms
        );
        let _ = write!(
            s,
            "  {} submit retries, {} refused, {} abandoned, {} heartbeats, {} scene fetches",
            self.submit_retries, self.refused, self.abandoned, self.heartbeats, self.scene_fetches
        );
        for e in &self.errors {
            let _ = write!(s, "\n  error: {e}");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank() {
        let mut v: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        assert_eq!(quantile_ms(&mut v, 0.99), 99.0);
        assert_eq!(quantile_ms(&mut v, 0.5), 50.0);
        assert_eq!(quantile_ms(&mut [], 0.99), 0.0);
    }

    #[test]
    fn busy_time_counts_only_inside_the_window() {
        let t = Instant::now();
        let s = Duration::from_secs(1);
        assert_eq!(overlap(t, 2 * s, t + s, t + 10 * s), s);
        assert_eq!(overlap(t + 9 * s, 2 * s, t, t + 10 * s), s);
        assert_eq!(overlap(t + 11 * s, s, t, t + 10 * s), Duration::ZERO);
    }
}
