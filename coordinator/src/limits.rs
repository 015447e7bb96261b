//! Limits that protect the coordinator from its callers: request heads and
//! bodies (sizes and deadlines), how many REST requests run at once in all
//! and per tenant, and how fast each tenant may submit jobs. Connection
//! deadlines and the connection budget are enforced in `serve`; gRPC message
//! sizes where the gRPC server is built (`run`).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::auth::Tenant;
use crate::error::ApiError;

/// The service limits of one coordinator, all configurable.
#[derive(Clone, Debug)]
pub struct ServiceLimits {
    /// Largest JSON request body: a job request is a few hundred bytes, so
    /// anything near this is a mistake or an attack.
    pub max_request_bytes: usize,
    /// REST requests handled at once; more get 429 at once instead of
    /// queueing unboundedly in memory. Counted once a request's body has
    /// arrived, so slow senders hold none.
    pub max_concurrent_requests: usize,
    /// REST requests one tenant may have in handlers at once: its share of
    /// `max_concurrent_requests`, so one tenant cannot take them all.
    pub max_concurrent_requests_per_tenant: usize,
    /// Largest request head (request line and header fields) the REST API
    /// reads; more gets a JSON 431.
    pub max_header_bytes: usize,
    /// Most header fields in a REST request; more gets a JSON 431.
    pub max_header_count: usize,
    /// A REST request's body must have arrived within this of its head
    /// (408 otherwise); a gRPC call must end within this plus the longest
    /// lease long-poll.
    pub body_timeout: Duration,
    /// Connection deadlines and the connection budget (`serve`).
    pub connections: crate::serve::ConnectionLimits,
    /// Jobs a tenant may submit per second, sustained; `None`: unlimited.
    pub submit_rate: Option<f64>,
    /// Jobs a tenant may submit in a burst above the sustained rate.
    pub submit_burst: u32,
    /// Largest gRPC message either side sends or accepts (a tile's sums).
    pub grpc_max_message_bytes: usize,
}

impl Default for ServiceLimits {
    fn default() -> Self {
        Self {
            max_request_bytes: 1 << 20,
            max_concurrent_requests: 256,
            max_concurrent_requests_per_tenant: 64,
            max_header_bytes: 64 << 10,
            max_header_count: 128,
            body_timeout: Duration::from_secs(60),
            connections: crate::serve::ConnectionLimits {
                header_timeout: Duration::from_secs(10),
                idle_timeout: Duration::from_secs(60),
                max_connections: Some(4096),
            },
            submit_rate: None,
            submit_burst: 10,
            grpc_max_message_bytes: farm_proto::MAX_MESSAGE_BYTES,
        }
    }
}

/// The REST admission of one request, after authentication: its body read
/// in full under a deadline and a size limit, then a permit of its tenant
/// and one of the coordinator taken (429 when either is used up) and held
/// until the handler returns. Reading first means a client that dribbles
/// its body holds no permit, only its connection, which `serve` bounds.
#[derive(Clone)]
pub struct Admission {
    /// The coordinator's permits.
    global: Arc<Semaphore>,
    /// Permits of each tenant.
    per_tenant: usize,
    /// Each tenant's semaphore, made at its first request (tenants are
    /// the configured ones, so this stays small).
    tenants: Arc<Mutex<HashMap<Tenant, Arc<Semaphore>>>>,
    /// Body deadline.
    body_timeout: Duration,
    /// Body size limit of JSON routes.
    request_bytes: usize,
    /// Routes (method, template) whose bodies are scene uploads, and their
    /// limit.
    uploads: (&'static [(Method, &'static str)], usize),
}

impl Admission {
    pub fn new(
        limits: &ServiceLimits,
        uploads: &'static [(Method, &'static str)],
        upload_bytes: usize,
    ) -> Self {
        Self {
            global: Arc::new(Semaphore::new(limits.max_concurrent_requests.max(1))),
            per_tenant: limits.max_concurrent_requests_per_tenant.max(1),
            tenants: Arc::default(),
            body_timeout: limits.body_timeout,
            request_bytes: limits.max_request_bytes,
            uploads: (uploads, upload_bytes),
        }
    }

    fn body_limit(&self, method: &Method, route: Option<&MatchedPath>) -> usize {
        let (uploads, bytes) = self.uploads;
        let is_upload = route.is_some_and(|r| {
            uploads
                .iter()
                .any(|(m, path)| m == method && *path == r.as_str())
        });
        if is_upload { bytes } else { self.request_bytes }
    }

    fn tenant_permit(&self, tenant: &Tenant) -> Option<OwnedSemaphorePermit> {
        let semaphore = self
            .tenants
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(tenant.clone())
            .or_insert_with(|| Arc::new(Semaphore::new(self.per_tenant)))
            .clone();
        semaphore.try_acquire_owned().ok()
    }
}

/// Middleware: [`Admission`] of every authenticated REST request.
pub async fn admit(State(admission): State<Admission>, request: Request, next: Next) -> Response {
    let limit = admission.body_limit(request.method(), request.extensions().get::<MatchedPath>());
    let tenant = request
        .extensions()
        .get::<Tenant>()
        .cloned()
        .unwrap_or_default();
    let (parts, body) = request.into_parts();
    let bytes = match tokio::time::timeout(
        admission.body_timeout,
        axum::body::to_bytes(body, limit),
    )
    .await
    {
        Ok(Ok(bytes)) => bytes,
        Ok(Err(e)) => return body_error(&e, limit),
        Err(_) => {
            metrics::counter!("farm_http_refused_total", "reason" => "body_timeout").increment(1);
            return ApiError::request(
                StatusCode::REQUEST_TIMEOUT,
                format!(
                    "the request body did not arrive within {} s of its headers: send it at the speed of a healthy link",
                    admission.body_timeout.as_secs_f64()
                ),
            )
            .into_response();
        }
    };
    let Some(_tenant_permit) = admission.tenant_permit(&tenant) else {
        metrics::counter!("farm_http_refused_total", "reason" => "tenant_concurrency").increment(1);
        return too_many(
            &format!(
                "tenant `{tenant}` already has {} requests in progress, the most one tenant may have at once; retry when some have finished",
                admission.per_tenant
            ),
            Duration::from_secs(1),
        );
    };
    let Ok(_permit) = admission.global.clone().try_acquire_owned() else {
        metrics::counter!("farm_http_refused_total", "reason" => "concurrency").increment(1);
        return too_many(
            "too many concurrent requests to this coordinator; retry shortly",
            Duration::from_secs(1),
        );
    };
    next.run(Request::from_parts(parts, Body::from(bytes)))
        .await
}

/// A body that could not be read: over its limit (413) or broken off (400).
fn body_error(e: &axum::Error, limit: usize) -> Response {
    let too_large =
        std::error::Error::source(e).is_some_and(|s| s.is::<http_body_util::LengthLimitError>());
    if too_large {
        ApiError::request(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("request body too large: this endpoint takes at most {limit} bytes"),
        )
        .into_response()
    } else {
        ApiError::request(
            StatusCode::BAD_REQUEST,
            format!("the request body could not be read: {e}"),
        )
        .into_response()
    }
}

/// Limits on a REST request's head, checked before anything else: the
/// connection layer lets hyper buffer far larger heads than this so that
/// the answer to one is this JSON 431, not hyper's empty one.
#[derive(Clone, Copy, Debug)]
pub struct HeadLimits {
    /// Largest request line plus header fields, in bytes.
    pub max_bytes: usize,
    /// Most header fields.
    pub max_fields: usize,
}

/// Middleware: [`HeadLimits`].
pub async fn limit_head(
    State(limits): State<HeadLimits>,
    request: Request,
    next: Next,
) -> Response {
    let headers = request.headers();
    let bytes = request.method().as_str().len()
        + request.uri().to_string().len()
        + headers
            .iter()
            .map(|(name, value)| name.as_str().len() + value.len() + 4)
            .sum::<usize>();
    if bytes > limits.max_bytes || headers.len() > limits.max_fields {
        metrics::counter!("farm_http_refused_total", "reason" => "header_size").increment(1);
        return ApiError::request(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            format!(
                "the request head has {bytes} bytes in {} header fields; this coordinator reads at most {} bytes in {} fields",
                headers.len(),
                limits.max_bytes,
                limits.max_fields
            ),
        )
        .into_response();
    }
    next.run(request).await
}

/// A 429 with a `Retry-After` header.
pub fn too_many(message: &str, retry_after: Duration) -> Response {
    let mut r = ApiError::request(StatusCode::TOO_MANY_REQUESTS, message).into_response();
    let secs = retry_after.as_secs_f64().ceil().max(1.0) as u64;
    r.headers_mut().insert(
        header::RETRY_AFTER,
        HeaderValue::from_str(&secs.to_string()).expect("digits are a header value"),
    );
    r
}

/// Per-tenant token buckets for job submission.
#[derive(Clone)]
pub struct SubmitLimiter {
    /// Refill per second and capacity; `None`: no limit.
    rate: Option<(f64, f64)>,
    /// Each tenant's bucket: (tokens, last refill).
    buckets: Arc<Mutex<HashMap<Tenant, (f64, Instant)>>>,
}

impl SubmitLimiter {
    pub fn new(rate: Option<f64>, burst: u32) -> Self {
        Self {
            rate: rate
                .filter(|r| r.is_finite() && *r > 0.0)
                .map(|r| (r, burst.max(1) as f64)),
            buckets: Arc::default(),
        }
    }

    /// Takes one submission from `tenant`'s bucket at `now`, or says how
    /// long until one is available.
    pub fn check(&self, tenant: &Tenant, now: Instant) -> Result<(), Duration> {
        let Some((rate, burst)) = self.rate else {
            return Ok(());
        };
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let (tokens, last) = buckets.entry(tenant.clone()).or_insert((burst, now));
        let refill = now.saturating_duration_since(*last).as_secs_f64() * rate;
        *tokens = (*tokens + refill).min(burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - *tokens) / rate))
        }
    }

    /// The sustained rate, for messages.
    pub fn rate(&self) -> Option<f64> {
        self.rate.map(|(r, _)| r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tenant_gets_its_burst_then_the_sustained_rate() {
        let limiter = SubmitLimiter::new(Some(2.0), 3);
        let alice = Tenant::new("alice").unwrap();
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(limiter.check(&alice, t0).is_ok());
        }
        let wait = limiter.check(&alice, t0).unwrap_err();
        assert!((wait.as_secs_f64() - 0.5).abs() < 1e-6, "{wait:?}");
        assert!(
            limiter
                .check(&alice, t0 + Duration::from_millis(500))
                .is_ok()
        );
        assert!(
            limiter
                .check(&alice, t0 + Duration::from_millis(500))
                .is_err()
        );
    }

    #[test]
    fn tenants_do_not_share_a_bucket() {
        let limiter = SubmitLimiter::new(Some(1.0), 1);
        let t0 = Instant::now();
        assert!(limiter.check(&Tenant::new("a").unwrap(), t0).is_ok());
        assert!(limiter.check(&Tenant::new("a").unwrap(), t0).is_err());
        assert!(limiter.check(&Tenant::new("b").unwrap(), t0).is_ok());
    }

    #[test]
    fn no_rate_means_no_limit() {
        let limiter = SubmitLimiter::new(None, 1);
        let t0 = Instant::now();
        for _ in 0..1000 {
            assert!(limiter.check(&Tenant::default(), t0).is_ok());
        }
    }
}
