//! The `coordinator` command line. Every flag is also an environment variable.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use farm_core::import::ImportLimits;

use crate::auth::{AuthConfigError, TenantTokens, Token};
use crate::{Config, Listeners};

/// How log lines are written to stderr.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object a line, for log collectors.
    Json,
}

#[derive(Debug, Parser)]
#[command(name = "coordinator", version, about = "Render farm coordinator")]
pub struct Args {
    /// Address of the REST API.
    #[arg(long, env = "FARM_HTTP", default_value = "127.0.0.1:8080")]
    pub http: String,
    /// Address of the gRPC service workers connect to.
    #[arg(long, env = "FARM_GRPC", default_value = "127.0.0.1:50051")]
    pub grpc: String,
    /// Directory of the store.
    #[arg(long, env = "FARM_DATA_DIR", default_value = "./farm-data")]
    pub data_dir: PathBuf,
    /// Workers to run inside this process (over gRPC on loopback).
    #[arg(long, env = "FARM_LOCAL_WORKERS", default_value_t = 0)]
    pub local_workers: usize,
    /// Render threads per local worker (0: share the cores).
    #[arg(long, env = "FARM_LOCAL_WORKER_THREADS", default_value_t = 0)]
    pub local_worker_threads: usize,
    /// Lease lifetime without a heartbeat, in milliseconds.
    #[arg(long, env = "FARM_LEASE_TIMEOUT_MS", default_value_t = 30_000)]
    pub lease_timeout_ms: u64,
    /// Seconds of silence (and no lease) after which a worker is forgotten:
    /// dropped from the workers list and its metric series.
    #[arg(long, env = "FARM_FORGET_WORKERS_AFTER_S", default_value_t = 600)]
    pub forget_workers_after_s: u64,
    /// Scene uploads imported at once; an upload waits up to 30 s for a
    /// slot, then gets 503.
    #[arg(long, env = "FARM_MAX_CONCURRENT_IMPORTS", default_value_t = 2)]
    pub max_concurrent_imports: usize,
    /// Malformed results after which a worker is quarantined.
    #[arg(long, env = "FARM_STRIKE_LIMIT", default_value_t = 3)]
    pub strike_limit: u32,
    /// Failures of one task after which its job fails.
    #[arg(long, env = "FARM_RETRY_BUDGET", default_value_t = 3)]
    pub retry_budget: u32,
    /// Fraction of results that idle workers re-render to audit determinism.
    #[arg(long, env = "FARM_AUDIT_FRACTION", default_value_t = 0.01)]
    pub audit_fraction: f64,
    /// Largest target spp a job may ask for.
    #[arg(long, env = "FARM_MAX_SPP", default_value_t = 1 << 20)]
    pub max_spp: u32,
    /// Largest image width and height.
    #[arg(long, env = "FARM_MAX_SIZE", default_value_t = 16384)]
    pub max_size: u32,
    /// Largest image in pixels (the coordinator holds 80 bytes a pixel).
    #[arg(long, env = "FARM_MAX_PIXELS", default_value_t = 7680 * 4320)]
    pub max_pixels: u64,
    /// Largest scene upload in bytes.
    #[arg(long, env = "FARM_MAX_SCENE_BYTES", default_value_t = 256 << 20)]
    pub max_scene_bytes: usize,
    /// Largest total a scene bundle may decompress to, in bytes (bounds memory against zip bombs).
    #[arg(long, env = "FARM_MAX_SCENE_UNCOMPRESSED_BYTES", default_value_t = ImportLimits::default().max_uncompressed_bytes)]
    pub max_scene_uncompressed_bytes: u64,
    /// Most files in a scene bundle (bounds per-file bookkeeping).
    #[arg(long, env = "FARM_MAX_SCENE_ENTRIES", default_value_t = ImportLimits::default().max_entries)]
    pub max_scene_entries: usize,
    /// Largest compression ratio of a bundle entry: higher is taken for a zip bomb.
    #[arg(long, env = "FARM_MAX_SCENE_COMPRESSION_RATIO", default_value_t = ImportLimits::default().max_compression_ratio)]
    pub max_scene_compression_ratio: u64,
    /// Most triangles in a scene (bounds BVH memory and build time on every worker).
    #[arg(long, env = "FARM_MAX_SCENE_TRIANGLES", default_value_t = ImportLimits::default().max_triangles)]
    pub max_scene_triangles: u64,
    /// Largest texture width or height in pixels (bounds decoded image memory).
    #[arg(long, env = "FARM_MAX_TEXTURE_DIMENSION", default_value_t = ImportLimits::default().max_texture_dimension)]
    pub max_texture_dimension: u32,
    /// File of tenants' REST tokens, one `tenant:token` a line. With no
    /// tokens at all the REST API is open (fine on loopback only).
    #[arg(long, env = "FARM_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,
    /// Tenants' REST tokens, `tenant:token,tenant:token` (added to the file's).
    #[arg(long, env = "FARM_TOKENS", hide_env_values = true)]
    pub tokens: Option<String>,
    /// Token workers must present in gRPC metadata; unset: any worker may connect.
    #[arg(long, env = "FARM_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Option<String>,
    /// Bearer token `/metrics` asks for; unset: `/metrics` is open.
    #[arg(long, env = "FARM_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Option<String>,
    /// Largest JSON request body in bytes (scene uploads have their own limit).
    #[arg(long, env = "FARM_MAX_REQUEST_BYTES", default_value_t = 1 << 20)]
    pub max_request_bytes: usize,
    /// REST requests handled at once; more are refused with 429.
    #[arg(long, env = "FARM_MAX_CONCURRENT_REQUESTS", default_value_t = 256)]
    pub max_concurrent_requests: usize,
    /// REST requests one tenant may have in handlers at once (its share of
    /// --max-concurrent-requests); more are refused with 429.
    #[arg(long, env = "FARM_MAX_CONCURRENT_REQUESTS_PER_TENANT", default_value_t = 64)]
    pub max_concurrent_requests_per_tenant: usize,
    /// Largest REST request head (request line and headers) in bytes; more gets 431.
    #[arg(long, env = "FARM_MAX_HEADER_BYTES", default_value_t = 64 << 10)]
    pub max_header_bytes: usize,
    /// Milliseconds a client has to send a request head, from its first
    /// byte (or from connecting); slower connections are closed.
    #[arg(long, env = "FARM_HEADER_TIMEOUT_MS", default_value_t = 10_000)]
    pub header_timeout_ms: u64,
    /// Milliseconds a REST request body may take to arrive after its head
    /// (408 after that); gRPC calls get this plus the longest lease long-poll.
    #[arg(long, env = "FARM_BODY_TIMEOUT_MS", default_value_t = 60_000)]
    pub body_timeout_ms: u64,
    /// Milliseconds a connection may sit with no request in progress and
    /// nothing from its peer before it is closed.
    #[arg(long, env = "FARM_IDLE_TIMEOUT_MS", default_value_t = 60_000)]
    pub idle_timeout_ms: u64,
    /// Connections open at once on both listeners; never more than the
    /// descriptor limit (ulimit -n) less a reserve. When all are in use,
    /// the longest-idle REST connection is closed for a new one, or the new
    /// one is refused (REST: 503).
    #[arg(long, env = "FARM_MAX_CONNECTIONS", default_value_t = 4096)]
    pub max_connections: usize,
    /// Jobs each tenant may submit per second (sustained); unset: unlimited.
    #[arg(long, env = "FARM_SUBMIT_RATE")]
    pub submit_rate: Option<f64>,
    /// Jobs each tenant may submit at once above the sustained rate.
    #[arg(long, env = "FARM_SUBMIT_BURST", default_value_t = 10)]
    pub submit_burst: u32,
    /// Largest gRPC message in bytes, sent or received (a tile's sums).
    #[arg(long, env = "FARM_GRPC_MAX_MESSAGE_BYTES", default_value_t = farm_proto::MAX_MESSAGE_BYTES)]
    pub grpc_max_message_bytes: usize,
    /// PEM certificate chain: serve HTTPS and gRPC over TLS (with --tls-key).
    #[arg(long, env = "FARM_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "FARM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate: workers must present a client certificate it
    /// signed (mutual TLS on gRPC).
    #[arg(long, env = "FARM_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Log format on stderr (levels via RUST_LOG, default info).
    #[arg(long, env = "FARM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

impl Args {
    /// The configuration the flags ask for, or why they are inconsistent.
    pub fn config(&self) -> Result<Config, AuthConfigError> {
        let mut c = Config::new(&self.data_dir);
        let mut tenants = match &self.tokens_file {
            Some(path) => TenantTokens::from_file(path)?,
            None => TenantTokens::default(),
        };
        if let Some(text) = &self.tokens {
            tenants = tenants.merge(TenantTokens::parse(text)?)?;
        }
        c.access.tenants = tenants;
        c.access.worker_token = self.worker_token.as_deref().map(Token::new).transpose()?;
        c.access.metrics_token = self.metrics_token.as_deref().map(Token::new).transpose()?;
        c.limits.max_request_bytes = self.max_request_bytes.max(1);
        c.limits.max_concurrent_requests = self.max_concurrent_requests.max(1);
        c.limits.max_concurrent_requests_per_tenant =
            self.max_concurrent_requests_per_tenant.max(1);
        // Below what hyper buffers, so an oversized head gets our JSON 431.
        c.limits.max_header_bytes = self
            .max_header_bytes
            .clamp(1 << 10, crate::serve::HEADER_BUFFER_BYTES / 2);
        c.limits.body_timeout = Duration::from_millis(self.body_timeout_ms.max(1));
        c.limits.connections = crate::serve::ConnectionLimits {
            header_timeout: Duration::from_millis(self.header_timeout_ms.max(1)),
            idle_timeout: Duration::from_millis(self.idle_timeout_ms.max(1)),
            max_connections: Some(self.max_connections.max(1)),
        };
        c.limits.submit_rate = self.submit_rate;
        c.limits.submit_burst = self.submit_burst.max(1);
        c.limits.grpc_max_message_bytes = self.grpc_max_message_bytes.max(1 << 16);
        c.tls = self
            .tls_cert
            .clone()
            .zip(self.tls_key.clone())
            .map(|(cert, key)| crate::TlsFiles {
                cert,
                key,
                client_ca: self.tls_client_ca.clone(),
            });
        c.local_workers = self.local_workers;
        c.local_worker_threads = self.local_worker_threads;
        c.max_scene_bytes = self.max_scene_bytes;
        c.scene_limits = ImportLimits {
            max_upload_bytes: self.max_scene_bytes as u64,
            max_uncompressed_bytes: self.max_scene_uncompressed_bytes,
            max_entries: self.max_scene_entries.max(1),
            max_compression_ratio: self.max_scene_compression_ratio.max(1),
            max_triangles: self.max_scene_triangles,
            max_texture_dimension: self.max_texture_dimension.max(1),
        };
        c.scheduler.lease_timeout = Duration::from_millis(self.lease_timeout_ms.max(100));
        c.scheduler.forget_workers_after = Duration::from_secs(self.forget_workers_after_s.max(1));
        c.scheduler.max_concurrent_imports = self.max_concurrent_imports.max(1);
        c.scheduler.strike_limit = self.strike_limit.max(1);
        c.scheduler.retry_budget = self.retry_budget.max(1);
        c.scheduler.audit_fraction = self.audit_fraction.clamp(0.0, 1.0);
        c.scheduler.limits.max_spp = self.max_spp.max(1);
        c.scheduler.limits.render.max_width = self.max_size.max(1);
        c.scheduler.limits.render.max_height = self.max_size.max(1);
        c.scheduler.limits.render.max_pixels = self.max_pixels.max(1);
        Ok(c)
    }
}

/// Completes on SIGTERM or Ctrl-C.
pub async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Logs to stderr in `format`, filtered by `RUST_LOG` (default `info`).
pub fn init_logging(format: LogFormat) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// The whole `coordinator` binary.
pub fn main() -> ExitCode {
    let args = Args::parse();
    init_logging(args.log_format);
    let config = match args.config() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("coordinator: {e}");
            return ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("coordinator: cannot start runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let result = runtime.block_on(async {
        let listeners = Listeners::bind(&args.http, &args.grpc).await?;
        // Printed for scripts and tests that bind port 0.
        println!(
            "coordinator listening http={} grpc={}",
            listeners.http_addr()?,
            listeners.grpc_addr()?
        );
        crate::run(config, listeners, termination()).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("coordinator: {e}");
            ExitCode::FAILURE
        }
    }
}
