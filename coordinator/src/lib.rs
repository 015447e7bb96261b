//! The render farm coordinator: REST API for users, gRPC service for
//! workers, a scheduler that splits jobs into tile × pass tasks and merges
//! their results exactly and in order, and a durable store.
//!
//! [`run`] serves until its shutdown future completes; the `coordinator`
//! binary is a thin command line over it (see [`cli`]).

pub mod api;
pub mod auth;
pub mod cli;
pub mod error;
pub mod grpc;
pub mod http;
pub mod images;
pub mod job;
pub mod limits;
pub mod memory;
pub mod quota;
pub mod scheduler;
pub mod serve;
pub mod store;
pub mod tls;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use farm_proto::FarmServer;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;

pub use crate::api::JobLimits;
pub use crate::auth::{Access, Tenant, TenantTokens, Token};
pub use crate::error::{CoordinatorError, FarmError};
pub use crate::job::JobId;
pub use crate::limits::ServiceLimits;
pub use crate::quota::Quotas;
pub use crate::scheduler::{Scheduler, SchedulerConfig};
pub use crate::tls::TlsFiles;

/// Everything [`run`] needs besides its sockets.
#[derive(Clone, Debug)]
pub struct Config {
    /// Directory of the store file; created if missing.
    pub data_dir: PathBuf,
    /// Leases, strikes, retries and job limits.
    pub scheduler: SchedulerConfig,
    /// Largest scene upload.
    pub max_scene_bytes: usize,
    /// Bounds on what an uploaded scene may ask of the farm (bundle sizes,
    /// triangles, textures), checked at upload so no worker is handed a
    /// scene it cannot load; `max_upload_bytes` is `max_scene_bytes`.
    pub scene_limits: farm_core::import::ImportLimits,
    /// Workers to run inside this process, over gRPC on loopback.
    pub local_workers: usize,
    /// Render threads of each local worker; 0 shares the cores among them.
    pub local_worker_threads: usize,
    /// Tokens of tenants, workers and the metrics scraper (default: open).
    pub access: Access,
    /// Body and message sizes, concurrency, submission rate.
    pub limits: ServiceLimits,
    /// Serve HTTPS and gRPC over TLS with these files; `None`: plaintext
    /// (fine on loopback or behind a TLS-terminating proxy).
    pub tls: Option<TlsFiles>,
}

impl Config {
    pub fn new(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            data_dir: data_dir.into(),
            scheduler: SchedulerConfig::default(),
            max_scene_bytes: 256 << 20,
            scene_limits: farm_core::import::ImportLimits::default(),
            local_workers: 0,
            local_worker_threads: 0,
            access: Access::default(),
            limits: ServiceLimits::default(),
            tls: None,
        }
    }
}

/// The two sockets the coordinator serves; bind port 0 in tests.
pub struct Listeners {
    /// REST API, metrics, health.
    pub http: TcpListener,
    /// gRPC for workers.
    pub grpc: TcpListener,
}

impl Listeners {
    pub async fn bind(http: &str, grpc: &str) -> std::io::Result<Listeners> {
        Ok(Listeners {
            http: TcpListener::bind(http).await?,
            grpc: TcpListener::bind(grpc).await?,
        })
    }

    pub fn http_addr(&self) -> std::io::Result<SocketAddr> {
        self.http.local_addr()
    }

    pub fn grpc_addr(&self) -> std::io::Result<SocketAddr> {
        self.grpc.local_addr()
    }
}

async fn stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// Serves until `shutdown` completes, then stops local workers (which give
/// back their tasks), then the servers.
pub async fn run(
    config: Config,
    listeners: Listeners,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), CoordinatorError> {
    let tls = config
        .tls
        .as_ref()
        .map(tls::TlsMaterial::load)
        .transpose()?;
    if tls.is_some() && config.local_workers > 0 {
        return Err(CoordinatorError::Config(
            "--local-workers cannot be combined with TLS: local workers dial plaintext loopback; run workers as their own processes with --tls-ca".into(),
        ));
    }
    let data_dir = config.data_dir.clone();
    let scheduler_config = config.scheduler.clone();
    let scheduler =
        tokio::task::spawn_blocking(move || Scheduler::open(&data_dir, scheduler_config))
            .await
            .map_err(std::io::Error::other)??;
    let grpc_addr = listeners.grpc.local_addr()?;
    let http_addr = listeners.http.local_addr()?;
    tracing::info!(%http_addr, %grpc_addr, data_dir = %config.data_dir.display(), "coordinator serving");
    warn_if_exposed(&config.access, http_addr, grpc_addr);

    let (stop_servers, servers_rx) = watch::channel(false);
    let (stop_workers, workers_rx) = watch::channel(false);

    let reaper = {
        let scheduler = scheduler.clone();
        let rx = servers_rx.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let stop = stopped(rx);
            tokio::pin!(stop);
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        scheduler.expire_leases();
                        scheduler.forget_lost_workers();
                    }
                    _ = &mut stop => break,
                }
            }
        })
    };

    // One budget of connections for both listeners, below the descriptor
    // limit.
    let connections = serve::Connections::new(config.limits.connections);
    tracing::info!(
        max_connections = connections.max(),
        "connection budget (both listeners)"
    );
    let timeouts = config.limits.connections;

    let max_message = config.limits.grpc_max_message_bytes;
    let service = InterceptedService::new(
        FarmServer::new(grpc::FarmService::new(scheduler.clone()))
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message),
        auth::WorkerAuth::new(config.access.worker_token.clone()),
    );
    // A call must end within the body deadline plus the longest lease
    // long-poll it may legitimately wait; pings every third of the idle
    // timeout keep live workers' connections from looking idle (the
    // `serve` layer closes silent ones) and find dead peers.
    let ping = (timeouts.idle_timeout / 3).max(Duration::from_millis(100));
    let mut grpc_builder = tonic::transport::Server::builder()
        .timeout(config.limits.body_timeout + config.scheduler.max_lease_wait)
        .http2_keepalive_interval(Some(ping))
        .http2_keepalive_timeout(Some(ping));
    if let Some(m) = &tls {
        grpc_builder = grpc_builder.tls_config(m.grpc_config())?;
    }
    let grpc_server = tokio::spawn(
        grpc_builder
            .add_service(service)
            .serve_with_incoming_shutdown(
                // No Nagle (set per socket there): small responses would
                // otherwise wait for the client's delayed ACK (~40 ms per
                // call).
                serve::grpc_incoming(listeners.grpc, connections.clone()),
                stopped(servers_rx.clone()),
            ),
    );

    let state = http::AppState {
        scheduler: scheduler.clone(),
        metrics: http::metrics_handle(),
        shutdown: servers_rx.clone(),
        max_scene_bytes: config.max_scene_bytes,
        scene_limits: farm_core::import::ImportLimits {
            max_upload_bytes: config.max_scene_bytes as u64,
            ..config.scene_limits
        },
        access: config.access.clone(),
        submissions: limits::SubmitLimiter::new(
            config.limits.submit_rate,
            config.limits.submit_burst,
        ),
        limits: config.limits.clone(),
    };
    let router = http::router(state);
    let acceptor = tls.as_ref().map(|m| m.http_acceptor()).transpose()?;
    let http_server = tokio::spawn(serve::serve_http(
        listeners.http,
        acceptor,
        router,
        connections,
        servers_rx.clone(),
    ));

    let mut workers = Vec::new();
    if config.local_workers > 0 {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = if config.local_worker_threads > 0 {
            config.local_worker_threads
        } else {
            cores.checked_div(config.local_workers).unwrap_or(1).max(1)
        };
        for i in 0..config.local_workers {
            let mut wc = farm_worker::WorkerConfig::new(format!("http://{grpc_addr}"));
            wc.threads = threads;
            wc.name = format!("local-{i}");
            wc.token = config
                .access
                .worker_token
                .as_ref()
                .map(|t| t.secret().to_string());
            wc.max_message_bytes = max_message;
            let rx = workers_rx.clone();
            workers.push(tokio::spawn(farm_worker::run(wc, stopped(rx))));
        }
        tracing::info!(
            workers = config.local_workers,
            threads,
            "local workers started"
        );
    }

    shutdown.await;
    tracing::info!("shutting down");
    let _ = stop_workers.send(true);
    for w in workers {
        match tokio::time::timeout(Duration::from_secs(10), w).await {
            Ok(Ok(Err(e))) => tracing::warn!(error = %e, "local worker ended with an error"),
            Ok(_) => {}
            Err(_) => tracing::warn!("local worker did not stop within 10 s"),
        }
    }
    let _ = stop_servers.send(true);
    let _ = reaper.await;
    // Long-polls, event streams and idle client connections end with the
    // servers; do not wait forever for remote clients. Aborting drops the
    // servers' handles on the scheduler, so the store is closed on return.
    let grace = Duration::from_secs(3);
    let grpc_result = finish(grpc_server, grace, "gRPC").await;
    let http_result = finish(http_server, grace, "HTTP").await;
    scheduler.stop().await;
    grpc_result?;
    http_result?;
    Ok(())
}

/// Says loudly when a port is reachable from other machines with nobody
/// checking who calls: fine on a trusted network, a hole anywhere else.
fn warn_if_exposed(access: &Access, http: SocketAddr, grpc: SocketAddr) {
    if !http.ip().is_loopback() && access.tenants.is_empty() {
        tracing::warn!(%http, "REST API listens beyond loopback WITHOUT AUTHENTICATION: anyone who reaches it can submit, read and delete jobs; set --tokens-file or FARM_TOKENS");
        eprintln!(
            "coordinator: WARNING: REST API on {http} accepts requests from anyone (no --tokens-file / FARM_TOKENS)"
        );
    }
    if !grpc.ip().is_loopback() && access.worker_token.is_none() {
        tracing::warn!(%grpc, "gRPC listens beyond loopback WITHOUT A WORKER TOKEN: anyone who reaches it can pose as a worker; set --worker-token or FARM_WORKER_TOKEN");
        eprintln!(
            "coordinator: WARNING: gRPC on {grpc} accepts any worker (no --worker-token / FARM_WORKER_TOKEN)"
        );
    }
}

/// Waits `grace` for a server task to drain, then aborts it.
async fn finish<E>(
    mut task: tokio::task::JoinHandle<Result<(), E>>,
    grace: Duration,
    what: &str,
) -> Result<(), CoordinatorError>
where
    CoordinatorError: From<E>,
{
    match tokio::time::timeout(grace, &mut task).await {
        Ok(Ok(r)) => Ok(r?),
        Ok(Err(e)) => {
            tracing::warn!(error = %e, "{what} server task failed");
            Ok(())
        }
        Err(_) => {
            tracing::info!("{what} server did not drain within {grace:?}; closing connections");
            task.abort();
            let _ = task.await;
            Ok(())
        }
    }
}
