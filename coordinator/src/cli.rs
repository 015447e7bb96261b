//! The `coordinator` command line. Every flag is also an environment variable.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use farm_core::import::ImportLimits;
use thiserror::Error;

use crate::auth::{AuthConfigError, TenantTokens, Token};
use crate::{Config, JobLimits, Listeners, Quotas};

/// Why the flags do not make a configuration.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error(transparent)]
    Auth(#[from] AuthConfigError),
    #[error("--min-priority {min} is above --max-priority {max}: no job could be submitted")]
    PriorityRange { min: i32, max: i32 },
}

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
    /// About how long one lease keeps a worker rendering, in milliseconds:
    /// a lease covers as many passes of a tile as the worker renders in
    /// that time at its measured rate (fewer near a job's end).
    #[arg(long, env = "FARM_LEASE_TARGET_MS", default_value_t = 2_000)]
    pub lease_target_ms: u64,
    /// Most passes of a tile one lease covers (1: one pass a lease).
    #[arg(long, env = "FARM_MAX_LEASE_PASSES", default_value_t = 1024)]
    pub max_lease_passes: u32,
    /// Results a second the fleet should send at most: with N workers a
    /// lease lasts at least N / this many seconds.
    #[arg(long, env = "FARM_MAX_RESULTS_PER_SECOND", default_value_t = 100.0)]
    pub max_results_per_second: f64,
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
    /// Longest job name in bytes.
    #[arg(long, env = "FARM_MAX_NAME_BYTES", default_value_t = JobLimits::default().max_name_bytes)]
    pub max_name_bytes: usize,
    /// Lowest priority a job may ask for.
    #[arg(long, env = "FARM_MIN_PRIORITY", allow_negative_numbers = true, default_value_t = JobLimits::default().min_priority)]
    pub min_priority: i32,
    /// Highest priority a job may ask for (priority runs before fair share:
    /// the top of the range starves everything below it).
    #[arg(long, env = "FARM_MAX_PRIORITY", allow_negative_numbers = true, default_value_t = JobLimits::default().max_priority)]
    pub max_priority: i32,
    /// Jobs each tenant may have queued or rendering at once (403 beyond).
    #[arg(long, env = "FARM_MAX_ACTIVE_JOBS", default_value_t = Quotas::default().max_active_jobs)]
    pub max_active_jobs: u64,
    /// Jobs each tenant may keep, finished ones included (403 beyond).
    #[arg(long, env = "FARM_MAX_JOBS", default_value_t = Quotas::default().max_jobs)]
    pub max_jobs: u64,
    /// Scenes each tenant may own (403 beyond; built-ins do not count).
    #[arg(long, env = "FARM_MAX_SCENES", default_value_t = Quotas::default().max_scenes)]
    pub max_scenes: u64,
    /// Bytes of scenes each tenant may own (403 beyond); a scene counts
    /// against every tenant that uploaded it.
    #[arg(long, env = "FARM_MAX_STORED_SCENE_BYTES", default_value_t = Quotas::default().max_scene_bytes)]
    pub max_stored_scene_bytes: u64,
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
    /// Deepest nesting of glTF nodes, USD prims and USDA brackets (bounds
    /// the readers' recursion; at most 1024).
    #[arg(long, env = "FARM_MAX_SCENE_DEPTH", default_value_t = ImportLimits::default().max_depth)]
    pub max_scene_depth: usize,
    /// Most node (glTF) or prim (USD) instances a scene flattens to; a node
    /// listed twice counts twice (bounds hierarchies with exponentially many paths).
    #[arg(long, env = "FARM_MAX_SCENE_NODES", default_value_t = ImportLimits::default().max_nodes)]
    pub max_scene_nodes: u64,
    /// Most texels decoded, summed over a scene's textures (bounds texture memory).
    #[arg(long, env = "FARM_MAX_SCENE_TEXELS", default_value_t = ImportLimits::default().max_texels)]
    pub max_scene_texels: u64,
    /// Most bytes of referenced files (buffers, layers, images) a scene's
    /// import reads, each read counted (bounds copies of a file named many times).
    #[arg(long, env = "FARM_MAX_SCENE_REFERENCED_BYTES", default_value_t = ImportLimits::default().max_referenced_bytes)]
    pub max_scene_referenced_bytes: u64,
    /// Longest one scene import may take, in seconds; it is stopped inside
    /// its loops and its import slot freed.
    #[arg(long, env = "FARM_MAX_SCENE_IMPORT_SECONDS", default_value_t = ImportLimits::default().max_import_time.as_secs_f64())]
    pub max_scene_import_seconds: f64,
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
    #[arg(
        long,
        env = "FARM_MAX_CONCURRENT_REQUESTS_PER_TENANT",
        default_value_t = 64
    )]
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
    /// Memory that image encodes and results waiting for their merge may
    /// hold at once, in bytes or with a suffix (`512MiB`, `4GiB`); past it
    /// they are refused with 503 + Retry-After (workers retry). Default:
    /// half the machine's or the container's memory.
    #[arg(long, env = "FARM_MAX_MEMORY", value_parser = parse_bytes)]
    pub max_memory: Option<u64>,
    /// Log format on stderr (levels via RUST_LOG, default info).
    #[arg(long, env = "FARM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

impl Args {
    /// The configuration the flags ask for, or why they are inconsistent.
    pub fn config(&self) -> Result<Config, ConfigError> {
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
            max_depth: self.max_scene_depth.clamp(1, farm_core::import::MAX_DEPTH),
            max_nodes: self.max_scene_nodes.max(1),
            max_texels: self.max_scene_texels.max(1),
            max_referenced_bytes: self.max_scene_referenced_bytes,
            // Too large to represent is no deadline; NaN or ≤ 0 is the shortest.
            max_import_time: Duration::try_from_secs_f64(self.max_scene_import_seconds.max(0.001))
                .unwrap_or(Duration::MAX),
        };
        c.scheduler.lease_timeout = Duration::from_millis(self.lease_timeout_ms.max(100));
        c.scheduler.lease_target = Duration::from_millis(self.lease_target_ms);
        c.scheduler.max_lease_passes = self.max_lease_passes.max(1);
        c.scheduler.max_results_per_second = if self.max_results_per_second.is_finite() {
            self.max_results_per_second.max(1.0)
        } else {
            f64::MAX
        };
        c.scheduler.forget_workers_after = Duration::from_secs(self.forget_workers_after_s.max(1));
        c.scheduler.max_concurrent_imports = self.max_concurrent_imports.max(1);
        c.scheduler.strike_limit = self.strike_limit.max(1);
        c.scheduler.retry_budget = self.retry_budget.max(1);
        c.scheduler.audit_fraction = self.audit_fraction.clamp(0.0, 1.0);
        c.scheduler.limits.max_spp = self.max_spp.max(1);
        c.scheduler.limits.render.max_width = self.max_size.max(1);
        c.scheduler.limits.render.max_height = self.max_size.max(1);
        c.scheduler.limits.render.max_pixels = self.max_pixels.max(1);
        if self.min_priority > self.max_priority {
            return Err(ConfigError::PriorityRange {
                min: self.min_priority,
                max: self.max_priority,
            });
        }
        c.scheduler.limits.min_priority = self.min_priority;
        c.scheduler.limits.max_priority = self.max_priority;
        c.scheduler.limits.max_name_bytes = self.max_name_bytes;
        c.scheduler.quotas = Quotas {
            max_active_jobs: self.max_active_jobs,
            max_jobs: self.max_jobs,
            max_scenes: self.max_scenes,
            max_scene_bytes: self.max_stored_scene_bytes,
        };
        if let Some(bytes) = self.max_memory {
            c.scheduler.max_memory = bytes;
        }
        Ok(c)
    }
}

/// A byte count: digits, optionally followed by `K`, `M`, `G`, `T` (powers
/// of 1024, with or without `iB`/`B`).
fn parse_bytes(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let digits = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (number, unit) = t.split_at(digits);
    let number: u64 = number
        .parse()
        .map_err(|_| format!("`{text}` is not a byte count such as 536870912, 512MiB or 4GiB"))?;
    let shift = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 0,
        "K" | "KB" | "KIB" => 10,
        "M" | "MB" | "MIB" => 20,
        "G" | "GB" | "GIB" => 30,
        "T" | "TB" | "TIB" => 40,
        other => {
            return Err(format!(
                "unknown unit `{other}` in `{text}`: use K, M, G or T (powers of 1024)"
            ));
        }
    };
    number
        .checked_mul(1 << shift)
        .filter(|&b| b > 0)
        .ok_or_else(|| format!("`{text}` must be between 1 byte and 16 EiB"))
}

/// Lets writes past the file-size limit (`ulimit -f`, RLIMIT_FSIZE) fail
/// with EFBIG, which the store reports as full, instead of the kernel's
/// SIGXFSZ killing the process.
fn ignore_file_size_signal() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_IGN before any thread
    // is started installs no handler code and races with nothing.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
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
    ignore_file_size_signal();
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

#[cfg(test)]
mod tests {
    use super::*;

    fn config(args: &[&str]) -> Result<Config, ConfigError> {
        Args::try_parse_from(std::iter::once("coordinator").chain(args.iter().copied()))
            .expect("the flags parse")
            .config()
    }

    #[test]
    fn quota_flags_reach_the_configuration_and_a_negative_priority_parses() {
        let c = config(&[
            "--min-priority",
            "-5",
            "--max-priority",
            "7",
            "--max-name-bytes",
            "32",
            "--max-active-jobs",
            "3",
            "--max-stored-scene-bytes",
            "1000",
        ])
        .unwrap();
        let l = c.scheduler.limits;
        assert_eq!(
            (l.min_priority, l.max_priority, l.max_name_bytes),
            (-5, 7, 32)
        );
        assert_eq!(c.scheduler.quotas.max_active_jobs, 3);
        assert_eq!(c.scheduler.quotas.max_scene_bytes, 1000);
        assert_eq!(c.scheduler.quotas.max_jobs, Quotas::default().max_jobs);
    }

    #[test]
    fn an_empty_priority_range_is_refused_with_the_flags_named() {
        let e = config(&["--min-priority", "5", "--max-priority", "-5"]).unwrap_err();
        assert!(
            e.to_string()
                .contains("--min-priority 5 is above --max-priority -5"),
            "{e}"
        );
    }

    #[test]
    fn byte_counts_take_binary_suffixes() {
        assert_eq!(parse_bytes("1048576"), Ok(1 << 20));
        assert_eq!(parse_bytes("512MiB"), Ok(512 << 20));
        assert_eq!(parse_bytes("4G"), Ok(4 << 30));
        assert_eq!(parse_bytes("64 kb"), Ok(64 << 10));
        assert!(parse_bytes("0").is_err());
        assert!(parse_bytes("lots").is_err());
        assert!(
            parse_bytes("3 parsecs")
                .unwrap_err()
                .contains("unknown unit")
        );
    }
}
