//! The seeded chaos bench: `cargo run --release -p farm-tests --bin chaos --
//! --schedules 200 --seed 1 [--json]`. See `docs/chaos.md`.
//!
//! It is also the coordinator and the worker it runs: started with
//! `FARM_CHAOS_ROLE=coordinator` (or `worker`) it is exactly that binary (one
//! call into the library's `cli::main`, as the real binaries are). `cargo run
//! --bin chaos` builds no other binary of the package, so sibling binaries in
//! the target directory could be stale or missing; this way the processes
//! under test are always the build being benched.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use farm_tests::chaos::process::{Program, ROLE_ENV};
use farm_tests::chaos::report::Report;
use farm_tests::chaos::run::Bench;
use farm_tests::chaos::schedule::Schedule;
use futures_util::StreamExt;

#[derive(Debug, Parser)]
#[command(
    name = "chaos",
    about = "Seeded chaos bench: real farm processes, cut connections, killed and stopped processes; every image checked bit for bit"
)]
struct Args {
    /// Schedules to run (indices 0..N).
    #[arg(long, default_value_t = 200)]
    schedules: u64,
    /// The run's seed: a schedule is a function of (seed, index) alone.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run only these schedule indices (repeat, or separate by commas).
    #[arg(long, value_delimiter = ',')]
    only: Vec<u64>,
    /// Print the report as one JSON line.
    #[arg(long)]
    json: bool,
    /// Seconds without any progress (no task done, no fault) after which an
    /// unfinished job counts as lost.
    #[arg(long, default_value_t = 120)]
    lost_after_s: u64,
    /// Keep every schedule's logs and store here (failing schedules' are
    /// always kept, in the temporary directory).
    #[arg(long)]
    keep_logs: Option<PathBuf>,
    /// Run this coordinator binary instead of the bench's own build (e.g.
    /// another build's `coordinator`, before and after a redesign).
    #[arg(long)]
    coordinator_bin: Option<PathBuf>,
    /// Run this worker binary instead of the bench's own build.
    #[arg(long)]
    worker_bin: Option<PathBuf>,
    /// Print each schedule's plan before running it.
    #[arg(long)]
    verbose: bool,
    /// Schedules run at once, each with its own coordinator, workers and
    /// proxy (faults wait on the clock more than on the CPU).
    #[arg(long, default_value_t = 1)]
    parallel: usize,
}

fn main() -> ExitCode {
    match std::env::var(ROLE_ENV).as_deref() {
        Ok("coordinator") => return farm_coordinator::cli::main(),
        Ok("worker") => return farm_worker::cli::main(),
        Ok(other) => {
            eprintln!("chaos: unknown {ROLE_ENV}={other}");
            return ExitCode::from(2);
        }
        Err(_) => {}
    }
    let args = Args::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("chaos: cannot start runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    runtime.block_on(async {
        tokio::select! {
            code = bench(args) => code,
            // Dropping the bench kills its processes (kill on drop).
            _ = tokio::signal::ctrl_c() => {
                eprintln!("chaos: interrupted");
                ExitCode::from(130)
            }
        }
    })
}

async fn bench(args: Args) -> ExitCode {
    let me = match std::env::current_exe() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("chaos: cannot find its own executable: {e}");
            return ExitCode::FAILURE;
        }
    };
    let program = |bin: &Option<PathBuf>, role| match bin {
        Some(path) => Program {
            path: path.clone(),
            role: None,
        },
        None => Program {
            path: me.clone(),
            role: Some(role),
        },
    };
    let mut bench = Bench::new(
        program(&args.coordinator_bin, "coordinator"),
        program(&args.worker_bin, "worker"),
        Duration::from_secs(args.lost_after_s),
    );
    bench.keep_dir = args.keep_logs.clone();
    let indices: Vec<u64> = if args.only.is_empty() {
        (0..args.schedules).collect()
    } else {
        args.only.clone()
    };
    let mut report = Report::new(args.seed);
    let started = Instant::now();
    let (bench, seed, verbose) = (&bench, args.seed, args.verbose);
    let mut runs = futures_util::stream::iter(indices.iter().copied())
        .map(|index| async move {
            let schedule = Schedule::generate(seed, index);
            if verbose {
                eprintln!("schedule {index}: {}", schedule.describe());
            }
            (index, bench.run(&schedule).await)
        })
        .buffer_unordered(args.parallel.max(1));
    let mut n = 0;
    while let Some((index, result)) = runs.next().await {
        n += 1;
        let head = format!("[{n:>3}/{}] #{index}", indices.len());
        match result {
            Ok(outcome) => {
                let faults: Vec<String> = outcome
                    .faults
                    .iter()
                    .map(|(k, n)| format!("{k} {n}"))
                    .collect();
                eprintln!(
                    "{head} {} jobs {} faults [{}] recovery {} in {:.1} s{}",
                    if outcome.passed() { "ok" } else { "FAIL" },
                    outcome.jobs,
                    faults.join(", "),
                    outcome
                        .recovery
                        .map_or("-".into(), |d| format!("{:.2} s", d.as_secs_f64())),
                    outcome.elapsed.as_secs_f64(),
                    outcome
                        .kept
                        .as_ref()
                        .map_or(String::new(), |p| format!(" (kept {})", p.display())),
                );
                for line in outcome.lost.iter().chain(&outcome.wrong) {
                    eprintln!("      {line}");
                }
                for line in &outcome.anomalies {
                    eprintln!("      anomaly: {line}");
                }
                report.add(&outcome);
            }
            Err(e) => {
                eprintln!("{head} bench error: {e:#}");
                report.error(index, &e);
            }
        }
    }
    drop(runs);
    report.elapsed = started.elapsed();
    if args.json {
        println!("{}", report.json());
    } else {
        println!("{}", report.text());
    }
    if report.passed() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
