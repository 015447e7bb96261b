//! Limits that protect the coordinator from its callers: how many REST
//! requests run at once, and how fast each tenant may submit jobs. Body and
//! gRPC message sizes are set where the servers are built (`http`, `run`).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tokio::sync::Semaphore;

use crate::auth::Tenant;
use crate::error::ApiError;

/// The service limits of one coordinator, all configurable.
#[derive(Clone, Debug)]
pub struct ServiceLimits {
    /// Largest JSON request body: a job request is a few hundred bytes, so
    /// anything near this is a mistake or an attack.
    pub max_request_bytes: usize,
    /// REST requests handled at once; more get 429 at once instead of
    /// queueing unboundedly in memory.
    pub max_concurrent_requests: usize,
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
            submit_rate: None,
            submit_burst: 10,
            grpc_max_message_bytes: farm_proto::MAX_MESSAGE_BYTES,
        }
    }
}

/// Middleware: at most the semaphore's permits of requests in a handler at
/// once; one more is refused with 429 rather than queued.
pub async fn concurrency(
    State(permits): State<Arc<Semaphore>>,
    request: Request,
    next: Next,
) -> Response {
    let Ok(_permit) = permits.try_acquire() else {
        metrics::counter!("farm_http_refused_total", "reason" => "concurrency").increment(1);
        return too_many(
            "too many concurrent requests to this coordinator; retry shortly",
            Duration::from_secs(1),
        );
    };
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
