//! The `worker` command line. Every flag is also an environment variable.

use std::process::ExitCode;

use clap::Parser;

use crate::WorkerConfig;

#[derive(Debug, Parser)]
#[command(name = "worker", version, about = "Render farm worker")]
pub struct Args {
    /// gRPC address of the coordinator.
    #[arg(
        long,
        env = "FARM_COORDINATOR",
        default_value = "http://127.0.0.1:50051"
    )]
    pub coordinator: String,
    /// Render threads (default: all cores).
    #[arg(long, env = "FARM_THREADS")]
    pub threads: Option<usize>,
    /// Name shown by the coordinator (default: host name and process id).
    #[arg(long, env = "FARM_WORKER_NAME")]
    pub name: Option<String>,
}

/// Completes on SIGTERM or Ctrl-C.
async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

/// The whole `worker` binary.
pub fn main() -> ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let mut config = WorkerConfig::new(args.coordinator);
    if let Some(t) = args.threads {
        config.threads = t.max(1);
    }
    if let Some(n) = args.name {
        config.name = n;
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("worker: cannot start runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(crate::run(config, termination())) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("worker: {e}");
            ExitCode::FAILURE
        }
    }
}
