//! The connection layer under both listeners: header, idle and body
//! deadlines that hyper and tonic do not enforce by themselves, and a budget
//! of open connections kept below the process's descriptor limit.
//!
//! Every accepted socket is wrapped in a [`Tracked`] stream that knows what
//! its connection is doing ([`Phase`]): opening, reading a request head,
//! busy with a request, or idle between requests. Its reads fail with
//! `TimedOut` once the phase's deadline passes, which makes hyper (HTTP/1.1)
//! or h2 (gRPC) drop the connection. A connection that is busy has no
//! deadline here: its body has one in `limits::admit` (REST) or in tonic's
//! request timeout (gRPC).
//!
//! The budget ([`Connections`]) counts the sockets of both listeners. When it
//! is full a new connection evicts the REST connection idle the longest; with
//! none idle, a REST connection is answered 503 (JSON) and closed and a gRPC
//! one is closed, each with a log line, so the process never reaches
//! `EMFILE`, where it could no longer open its store or accept anyone.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::Request;
use futures_util::task::AtomicWaker;
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, watch};
use tokio::task::JoinSet;
use tokio::time::{Instant, Sleep};
use tokio_rustls::TlsAcceptor;

/// Descriptors kept back from the connection budget at least: the store,
/// log files, local workers' own sockets, import temporaries, the runtime.
const RESERVED_DESCRIPTORS: u64 = 64;

/// The largest request head hyper buffers. Far above the limit the REST
/// middleware enforces (`ServiceLimits::max_header_bytes`), so an oversized
/// head reaches it and gets a JSON 431 instead of hyper's empty one; only a
/// head beyond this still gets hyper's.
pub const HEADER_BUFFER_BYTES: usize = 2 << 20;

/// Most header fields hyper parses; the middleware allows fewer
/// (`ServiceLimits::max_header_count`), for the same reason.
pub const HEADER_FIELDS_PARSED: usize = 1024;

/// Longest a client may take to finish its TLS handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Refusals written at once; past this a refused socket is just closed.
const MAX_REFUSALS_IN_FLIGHT: usize = 32;

/// The connection deadlines and the budget, as configured.
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// A new connection's first request head (HTTP) or first bytes (gRPC)
    /// must arrive within this of the accept, and a later head within this
    /// of its first byte: a client dribbling a head holds no socket longer.
    pub header_timeout: Duration,
    /// A connection with no request in progress and nothing from its peer
    /// for this long is closed (gRPC peers answer the server's keepalive
    /// pings, so a live worker is never idle this long).
    pub idle_timeout: Duration,
    /// Connections of both listeners open at once; `None`: as many as the
    /// descriptor limit allows.
    pub max_connections: Option<usize>,
}

/// The budget of open connections this process can afford: the configured
/// number, never more than the soft `RLIMIT_NOFILE` less a reserve.
pub fn connection_budget(configured: Option<usize>) -> usize {
    let limit = descriptor_limit();
    let reserve = RESERVED_DESCRIPTORS.max(limit / 8);
    let affordable = usize::try_from(limit.saturating_sub(reserve))
        .unwrap_or(usize::MAX)
        .max(8);
    configured.map_or(affordable, |n| n.clamp(1, affordable))
}

/// The soft limit on open descriptors of this process.
fn descriptor_limit() -> u64 {
    let mut rl = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit only writes the struct it is given, which lives for
    // the call.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut rl) } == 0;
    if !ok || rl.rlim_cur == libc::RLIM_INFINITY {
        return 1 << 20;
    }
    #[allow(clippy::unnecessary_cast)] // rlim_t is not u64 on every target
    {
        rl.rlim_cur as u64
    }
}

/// Which server a connection belongs to: their idle rules differ.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// REST over HTTP/1.1: idle between requests, one request at a time.
    Http,
    /// gRPC over HTTP/2: multiplexed calls, kept alive by pings.
    Grpc,
}

/// What a connection is doing, and since when: its deadline follows.
#[derive(Clone, Copy, Debug)]
enum Phase {
    /// Accepted; nothing received yet (header timeout).
    Opening(Instant),
    /// HTTP: the first bytes of a request head arrived (header timeout).
    Head(Instant),
    /// HTTP: requests in progress (no deadline here).
    Busy(usize),
    /// HTTP: the last response finished; gRPC: the last bytes arrived
    /// (idle timeout).
    Idle(Instant),
}

/// The state one connection's stream, its service and the budget share.
pub struct Activity {
    /// Which rules apply.
    protocol: Protocol,
    /// The deadlines.
    limits: ConnectionLimits,
    /// The phase; locked briefly by reads and by request starts and ends.
    phase: Mutex<Phase>,
    /// Set when the budget evicts this connection: its next read ends it.
    evicted: AtomicBool,
    /// The task reading the stream, woken to see an eviction or a new
    /// deadline.
    reader: AtomicWaker,
}

impl Activity {
    fn new(protocol: Protocol, limits: ConnectionLimits) -> Self {
        Self {
            protocol,
            limits,
            phase: Mutex::new(Phase::Opening(Instant::now())),
            evicted: AtomicBool::new(false),
            reader: AtomicWaker::new(),
        }
    }

    fn phase(&self) -> std::sync::MutexGuard<'_, Phase> {
        self.phase.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Bytes arrived from the peer.
    fn received(&self) {
        let mut phase = self.phase();
        *phase = match (self.protocol, *phase) {
            (Protocol::Grpc, _) => Phase::Idle(Instant::now()),
            (Protocol::Http, Phase::Idle(_)) => Phase::Head(Instant::now()),
            (Protocol::Http, p) => p,
        };
    }

    /// A request's head is complete and its handler starts; the returned
    /// guard ends it when dropped (after its response body is sent).
    pub fn begin_request(self: &Arc<Self>) -> RequestInFlight {
        let mut phase = self.phase();
        *phase = match *phase {
            Phase::Busy(n) => Phase::Busy(n + 1),
            _ => Phase::Busy(1),
        };
        RequestInFlight(self.clone())
    }

    fn end_request(&self) {
        let mut phase = self.phase();
        *phase = match *phase {
            Phase::Busy(n) if n > 1 => Phase::Busy(n - 1),
            _ => Phase::Idle(Instant::now()),
        };
        drop(phase);
        // The reader may be parked without a deadline: give it one.
        self.reader.wake();
    }

    /// When the current phase runs out; `None` while busy.
    fn deadline(&self) -> Option<Instant> {
        match *self.phase() {
            Phase::Opening(t) | Phase::Head(t) => Some(t + self.limits.header_timeout),
            Phase::Idle(t) => Some(t + self.limits.idle_timeout),
            Phase::Busy(_) => None,
        }
    }

    /// Since when an HTTP connection has been idle between requests.
    fn idle_since(&self) -> Option<Instant> {
        match (self.protocol, *self.phase()) {
            (Protocol::Http, Phase::Idle(t)) => Some(t),
            _ => None,
        }
    }

    fn evict(&self) {
        self.evicted.store(true, Ordering::Release);
        self.reader.wake();
    }

    fn is_evicted(&self) -> bool {
        self.evicted.load(Ordering::Acquire)
    }
}

/// A request in progress on its connection (see [`Activity::begin_request`]).
pub struct RequestInFlight(Arc<Activity>);

impl Drop for RequestInFlight {
    fn drop(&mut self) {
        self.0.end_request();
    }
}

/// The open connections of both listeners, against the budget.
#[derive(Clone)]
pub struct Connections {
    /// Most connections open at once.
    max: usize,
    /// The deadlines every connection gets.
    limits: ConnectionLimits,
    /// Open connections by id.
    open: Arc<Mutex<Registry>>,
}

#[derive(Default)]
struct Registry {
    /// The next connection's id.
    next: u64,
    /// Every open connection's shared state.
    open: HashMap<u64, Arc<Activity>>,
}

/// A connection's place in the budget, given back when dropped.
pub struct Slot {
    /// The connection's key in the registry.
    id: u64,
    /// Its state.
    activity: Arc<Activity>,
    /// The registry to leave.
    open: Arc<Mutex<Registry>>,
}

impl Drop for Slot {
    fn drop(&mut self) {
        lock(&self.open).open.remove(&self.id);
    }
}

fn lock(m: &Mutex<Registry>) -> std::sync::MutexGuard<'_, Registry> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Connections {
    pub fn new(limits: ConnectionLimits) -> Self {
        let max = connection_budget(limits.max_connections);
        Self {
            max,
            limits,
            open: Arc::default(),
        }
    }

    /// The budget in force.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Connections open now.
    pub fn open(&self) -> usize {
        lock(&self.open).open.len()
    }

    /// A slot for a new connection: free, or freed by evicting the REST
    /// connection idle the longest; `None` when every slot is in use.
    pub fn admit(&self, protocol: Protocol) -> Option<Slot> {
        let mut registry = lock(&self.open);
        let live = registry.open.values().filter(|a| !a.is_evicted()).count();
        if live >= self.max {
            let victim = registry
                .open
                .values()
                .filter(|a| !a.is_evicted())
                .filter_map(|a| Some((a.idle_since()?, a)))
                .min_by_key(|(since, _)| *since)
                .map(|(_, a)| a.clone())?;
            victim.evict();
            metrics::counter!("farm_connections_evicted_total").increment(1);
        }
        let id = registry.next;
        registry.next += 1;
        let activity = Arc::new(Activity::new(protocol, self.limits));
        registry.open.insert(id, activity.clone());
        Some(Slot {
            id,
            activity,
            open: self.open.clone(),
        })
    }
}

/// A socket whose reads enforce its connection's deadlines and eviction.
pub struct Tracked<IO> {
    /// The socket.
    io: IO,
    /// Its place in the budget and its shared state.
    slot: Slot,
    /// Fires at the current deadline.
    timer: Pin<Box<Sleep>>,
    /// The deadline `timer` is set for.
    armed: Option<Instant>,
}

impl<IO> Tracked<IO> {
    pub fn new(io: IO, slot: Slot) -> Self {
        Self {
            io,
            slot,
            timer: Box::pin(tokio::time::sleep(Duration::ZERO)),
            armed: None,
        }
    }

    /// The connection's shared state.
    pub fn activity(&self) -> Arc<Activity> {
        self.slot.activity.clone()
    }
}

impl<IO: AsyncRead + Unpin> AsyncRead for Tracked<IO> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let activity = &this.slot.activity;
        if activity.is_evicted() {
            // End of stream: hyper closes an idle connection quietly.
            return Poll::Ready(Ok(()));
        }
        let before = buf.filled().len();
        match Pin::new(&mut this.io).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    activity.received();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => {
                activity.reader.register(cx.waker());
                if activity.is_evicted() {
                    return Poll::Ready(Ok(()));
                }
                let Some(deadline) = activity.deadline() else {
                    return Poll::Pending;
                };
                if this.armed != Some(deadline) {
                    this.timer.as_mut().reset(deadline);
                    this.armed = Some(deadline);
                }
                match this.timer.as_mut().poll(cx) {
                    Poll::Ready(()) => Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        "the connection's header or idle deadline passed",
                    ))),
                    Poll::Pending => Poll::Pending,
                }
            }
        }
    }
}

impl<IO: AsyncWrite + Unpin> AsyncWrite for Tracked<IO> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for Tracked<TcpStream> {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// Says at most once a second that connections are being refused.
struct RefusalLog {
    /// When it was last said.
    last: Option<Instant>,
    /// Refusals since then.
    unsaid: u64,
}

impl RefusalLog {
    fn refused(&mut self, what: &str, connections: &Connections) {
        metrics::counter!("farm_connections_refused_total", "listener" => what.to_string())
            .increment(1);
        self.unsaid += 1;
        if self
            .last
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
        {
            tracing::warn!(
                listener = what,
                refused = self.unsaid,
                budget = connections.max(),
                "connection budget in use by busy connections: refusing new ones (raise the descriptor limit or --max-connections)"
            );
            self.last = Some(Instant::now());
            self.unsaid = 0;
        }
    }
}

/// Accepts a connection, riding out a full descriptor table.
async fn accept(listener: &TcpListener) -> (TcpStream, std::net::SocketAddr) {
    loop {
        match listener.accept().await {
            Ok(c) => return c,
            Err(e) => {
                tracing::warn!(error = %e, "accept failed; retrying in 100 ms");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

async fn stopped(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// The JSON 503 a refused REST connection gets before it is closed.
fn refusal_response(budget: usize) -> Vec<u8> {
    let body = serde_json::json!({
        "error": format!("this coordinator has all {budget} of its connections in use by requests in progress; retry shortly")
    })
    .to_string();
    format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Writes the 503 to a refused connection and closes it, reading what the
/// client already sent first so that the close does not reset the answer
/// away.
async fn refuse<IO: AsyncRead + AsyncWrite + Unpin>(mut io: IO, response: Vec<u8>) {
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        io.write_all(&response).await?;
        io.flush().await?;
        io.shutdown().await?;
        let mut sink = [0u8; 4096];
        let mut drained = 0;
        while drained < 1 << 16 {
            match tokio::io::AsyncReadExt::read(&mut io, &mut sink).await? {
                0 => break,
                n => drained += n,
            }
        }
        Ok::<(), io::Error>(())
    })
    .await;
}

/// Serves the REST router on `listener` (over TLS with `tls`) until
/// `shutdown` turns true, then lets open connections finish their request.
pub async fn serve_http(
    listener: TcpListener,
    tls: Option<TlsAcceptor>,
    router: Router,
    connections: Connections,
    shutdown: watch::Receiver<bool>,
) -> io::Result<()> {
    let refusals = Arc::new(Semaphore::new(MAX_REFUSALS_IN_FLIGHT));
    let mut log = RefusalLog {
        last: None,
        unsaid: 0,
    };
    let mut tasks = JoinSet::new();
    let stop = stopped(shutdown.clone());
    tokio::pin!(stop);
    loop {
        let (tcp, _peer) = tokio::select! {
            c = accept(&listener) => c,
            _ = &mut stop => break,
        };
        while tasks.try_join_next().is_some() {}
        // No Nagle: a response would otherwise wait for the client's
        // delayed ACK.
        let _ = tcp.set_nodelay(true);
        let Some(slot) = connections.admit(Protocol::Http) else {
            log.refused("http", &connections);
            if let Ok(permit) = refusals.clone().try_acquire_owned() {
                let (tls, response) = (tls.clone(), refusal_response(connections.max()));
                tasks.spawn(async move {
                    match tls {
                        None => refuse(tcp, response).await,
                        Some(acceptor) => {
                            if let Ok(Ok(s)) =
                                tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await
                            {
                                refuse(s, response).await;
                            }
                        }
                    }
                    drop(permit);
                });
            }
            continue;
        };
        let io = Tracked::new(tcp, slot);
        let (router, tls, shutdown) = (router.clone(), tls.clone(), shutdown.clone());
        tasks.spawn(async move {
            let activity = io.activity();
            match tls {
                None => serve_connection(io, activity, router, shutdown).await,
                Some(acceptor) => {
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(io)).await {
                        Ok(Ok(s)) => serve_connection(s, activity, router, shutdown).await,
                        Ok(Err(e)) => tracing::debug!(error = %e, "TLS handshake failed"),
                        Err(_) => tracing::debug!("TLS handshake timed out"),
                    }
                }
            }
        });
    }
    while tasks.join_next().await.is_some() {}
    Ok(())
}

/// One HTTP/1.1 connection: hyper with our head limits, every request
/// counted busy until its response body is sent.
async fn serve_connection<IO>(
    io: IO,
    activity: Arc<Activity>,
    router: Router,
    shutdown: watch::Receiver<bool>,
) where
    IO: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let service = TowerToHyperService::new(router);
    let service = hyper::service::service_fn(move |request: Request<Incoming>| {
        let in_flight = activity.begin_request();
        let response = hyper::service::Service::call(&service, request);
        async move {
            let response = match response.await {
                Ok(r) => r,
                Err(never) => match never {},
            };
            Ok::<_, Infallible>(response.map(|body| {
                // The request stays busy until hyper drops its body.
                Body::new(body.map_frame(move |frame| {
                    let _ = &in_flight;
                    frame
                }))
            }))
        }
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .max_buf_size(HEADER_BUFFER_BYTES)
        .max_headers(HEADER_FIELDS_PARSED)
        // Ours are in `Tracked`: hyper's would also end idle connections
        // at the header deadline.
        .header_read_timeout(None);
    let conn = builder.serve_connection(TokioIo::new(io), service);
    tokio::pin!(conn);
    let stop = stopped(shutdown);
    tokio::pin!(stop);
    tokio::select! {
        r = conn.as_mut() => {
            if let Err(e) = r {
                tracing::debug!(error = %e, "HTTP connection ended");
            }
        }
        _ = &mut stop => {
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        }
    }
}

/// The gRPC listener's connections as tonic takes them: each in the
/// budget (closed with a log line when it is full) and tracked for its
/// header and idle deadlines.
pub fn grpc_incoming(
    listener: TcpListener,
    connections: Connections,
) -> impl futures_util::Stream<Item = io::Result<Tracked<TcpStream>>> + Send + 'static {
    async_stream::stream! {
        let mut log = RefusalLog { last: None, unsaid: 0 };
        loop {
            let (tcp, _peer) = accept(&listener).await;
            let _ = tcp.set_nodelay(true);
            match connections.admit(Protocol::Grpc) {
                Some(slot) => yield Ok(Tracked::new(tcp, slot)),
                None => {
                    log.refused("grpc", &connections);
                    drop(tcp);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(max: usize) -> ConnectionLimits {
        ConnectionLimits {
            header_timeout: Duration::from_secs(1),
            idle_timeout: Duration::from_secs(2),
            max_connections: Some(max),
        }
    }

    #[test]
    fn the_budget_stays_below_the_descriptor_limit() {
        let limit = descriptor_limit();
        assert!((connection_budget(None) as u64) < limit);
        assert!((connection_budget(Some(usize::MAX)) as u64) < limit);
        assert_eq!(connection_budget(Some(3)), 3);
    }

    #[tokio::test]
    async fn a_full_budget_evicts_the_longest_idle_rest_connection_and_only_that() {
        let c = Connections::new(limits(2));
        let a = c.admit(Protocol::Http).unwrap();
        let b = c.admit(Protocol::Http).unwrap();
        // Neither has finished a request: nothing to evict.
        let busy = a.activity.begin_request();
        assert!(c.admit(Protocol::Http).is_none());
        drop(b.activity.begin_request());
        let third = c.admit(Protocol::Grpc).unwrap();
        assert!(b.activity.is_evicted() && !a.activity.is_evicted());
        drop(b);
        assert_eq!(c.open(), 2);
        drop((busy, third));
    }

    #[tokio::test]
    async fn deadlines_follow_the_phase() {
        let c = Connections::new(limits(4));
        let s = c.admit(Protocol::Http).unwrap();
        let a = &s.activity;
        let opened = a.deadline().unwrap();
        let busy = a.begin_request();
        assert!(a.deadline().is_none());
        drop(busy);
        let idle = a.deadline().unwrap();
        assert!(idle >= opened + Duration::from_millis(900));
        a.received();
        assert!(a.deadline().unwrap() < idle);
    }
}
