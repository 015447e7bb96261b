//! The fleet simulator: `cargo run --release -p farm-tests --bin fleet --
//! --workers 2000 --samples-per-second 2.3e6 [--json]`. See
//! `docs/scaling.md`.
//!
//! It is also the coordinator it measures: started with
//! `FARM_FLEET_ROLE=coordinator` it is exactly that binary (one call into
//! the library's `cli::main`), so the coordinator under measurement is
//! always this build, never a stale sibling binary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use farm_tests::fleet::coordinator::{Launch, ROLE_ENV, Target};
use farm_tests::fleet::run::{FleetConfig, run};

#[derive(Debug, Parser)]
#[command(
    name = "fleet",
    about = "Fleet simulator: N simulated workers against a real coordinator over real gRPC"
)]
struct Args {
    /// Simulated workers.
    #[arg(long, default_value_t = 100)]
    workers: usize,
    /// Pixel samples per second of each worker.
    #[arg(long, default_value_t = 2.3e6)]
    samples_per_second: f64,
    #[arg(long, default_value = "cornell-box")]
    scene: String,
    #[arg(long, default_value_t = 1920)]
    width: u32,
    #[arg(long, default_value_t = 1080)]
    height: u32,
    #[arg(long, default_value_t = 1024)]
    spp: u32,
    /// Tile edge in pixels (default: the farm's).
    #[arg(long)]
    tile_size: Option<u32>,
    /// Samples per pass (default: the farm's).
    #[arg(long)]
    pass_spp: Option<u32>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Seconds the job may take before the run fails.
    #[arg(long, default_value_t = 600)]
    timeout_s: u64,
    /// Print the report as one JSON line.
    #[arg(long)]
    json: bool,
    /// Measure a running coordinator (REST base URL) instead of starting
    /// one; needs --coordinator-grpc.
    #[arg(long, requires = "coordinator_grpc")]
    coordinator_http: Option<String>,
    /// gRPC URL of that coordinator.
    #[arg(long, requires = "coordinator_http")]
    coordinator_grpc: Option<String>,
    /// Its pid, for its CPU and memory figures.
    #[arg(long)]
    coordinator_pid: Option<u32>,
    /// Start this coordinator binary instead of this build's own.
    #[arg(long)]
    coordinator_bin: Option<PathBuf>,
    /// Run the started coordinator on these CPUs (`taskset -c`), e.g. `0`;
    /// pin the simulator itself with `taskset -c 1 fleet …`.
    #[arg(long)]
    coordinator_cpus: Option<String>,
    /// A flag for the started coordinator, e.g. `--coordinator-arg=--audit-fraction=0`
    /// (repeat).
    #[arg(long, allow_hyphen_values = true)]
    coordinator_arg: Vec<String>,
    /// Put the started coordinator's temporary store in this directory
    /// (e.g. `/dev/shm`: no disk in the measurement).
    #[arg(long)]
    store_in: Option<PathBuf>,
    /// The simulator's runtime threads (default: the CPUs it may use).
    #[arg(long)]
    threads: Option<usize>,
}

fn main() -> ExitCode {
    match std::env::var(ROLE_ENV).as_deref() {
        Ok("coordinator") => return farm_coordinator::cli::main(),
        Ok(other) => {
            eprintln!("fleet: unknown {ROLE_ENV}={other}");
            return ExitCode::from(2);
        }
        Err(_) => {}
    }
    let args = Args::parse();
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads.max(1))
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("fleet: cannot start runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    runtime.block_on(async {
        tokio::select! {
            code = simulate(args) => code,
            // Dropping the run kills the coordinator it started.
            _ = tokio::signal::ctrl_c() => {
                eprintln!("fleet: interrupted");
                ExitCode::from(130)
            }
        }
    })
}

async fn simulate(args: Args) -> ExitCode {
    let target = match (&args.coordinator_http, &args.coordinator_grpc) {
        (Some(http), Some(grpc)) => Target::Connect {
            http: http.clone(),
            grpc: grpc.clone(),
            pid: args.coordinator_pid,
        },
        _ => {
            let (program, role) = match &args.coordinator_bin {
                Some(path) => (path.clone(), None),
                None => match std::env::current_exe() {
                    Ok(me) => (me, Some("coordinator")),
                    Err(e) => {
                        eprintln!("fleet: cannot find its own executable: {e}");
                        return ExitCode::FAILURE;
                    }
                },
            };
            Target::Spawn(Launch {
                program,
                role,
                args: args.coordinator_arg.clone(),
                cpus: args.coordinator_cpus.clone(),
                store_in: args.store_in.clone(),
            })
        }
    };
    let config = FleetConfig {
        scene: args.scene.clone(),
        width: args.width,
        height: args.height,
        spp: args.spp,
        tile_size: args.tile_size,
        pass_spp: args.pass_spp,
        seed: args.seed,
        timeout: Duration::from_secs(args.timeout_s),
        ..FleetConfig::new(args.workers, args.samples_per_second)
    };
    match run(&config, &target).await {
        Ok(report) => {
            if args.json {
                println!("{}", report.json());
            } else {
                println!("{}", report.text());
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("fleet: {e:#}");
            ExitCode::FAILURE
        }
    }
}
