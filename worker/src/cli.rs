//! The `worker` command line. Every flag is also an environment variable.

use std::process::ExitCode;

use clap::{Parser, ValueEnum};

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
    /// Token to present to a coordinator that requires one (its --worker-token).
    #[arg(long, env = "FARM_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Option<String>,
    /// Largest gRPC message in bytes, sent or received; at least the coordinator's.
    #[arg(long, env = "FARM_GRPC_MAX_MESSAGE_BYTES", default_value_t = farm_proto::MAX_MESSAGE_BYTES)]
    pub grpc_max_message_bytes: usize,
    /// PEM CA certificate the coordinator's TLS certificate must chain to
    /// (use with an https:// --coordinator).
    #[arg(long, env = "FARM_TLS_CA")]
    pub tls_ca: Option<std::path::PathBuf>,
    /// PEM client certificate, for a coordinator that requires one (mTLS).
    #[arg(long, env = "FARM_TLS_CERT", requires = "tls_key", requires = "tls_ca")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "FARM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
    /// Name to verify the coordinator's certificate against (default: the URL's host).
    #[arg(long, env = "FARM_TLS_DOMAIN", requires = "tls_ca")]
    pub tls_domain: Option<String>,
    /// Lease one task at a time, instead of leasing the next while one
    /// renders (prefetch keeps the cores busy between tasks).
    #[arg(long, env = "FARM_NO_PREFETCH")]
    pub no_prefetch: bool,
    /// Log format on stderr (levels via RUST_LOG, default info).
    #[arg(long, env = "FARM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

/// How log lines are written to stderr.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object a line, for log collectors.
    Json,
}

/// Completes on SIGTERM or Ctrl-C. The SIGTERM handler is installed here,
/// before the future is first polled: a SIGTERM that arrives while the
/// worker is still connecting is a graceful stop too, not the default
/// action's death by signal. Call inside the runtime.
fn termination() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    async move {
        #[cfg(unix)]
        if let Some(mut term) = term {
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            return;
        }
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// The whole `worker` binary.
pub fn main() -> ExitCode {
    let args = Args::parse();
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match args.log_format {
        LogFormat::Text => logs.init(),
        LogFormat::Json => logs.json().init(),
    }
    let mut config = WorkerConfig::new(args.coordinator);
    config.token = args.worker_token;
    config.max_message_bytes = args.grpc_max_message_bytes.max(1 << 16);
    config.tls = args.tls_ca.map(|ca| crate::connection::WorkerTls {
        ca,
        identity: args.tls_cert.zip(args.tls_key),
        domain: args.tls_domain,
    });
    if let Some(t) = args.threads {
        config.threads = t.max(1);
    }
    if let Some(n) = args.name {
        config.name = n;
    }
    config.prefetch = !args.no_prefetch;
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
    let shutdown = {
        let _inside = runtime.enter();
        termination()
    };
    match runtime.block_on(crate::run(config, shutdown)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("worker: {e}");
            ExitCode::FAILURE
        }
    }
}
