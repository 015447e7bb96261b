//! Errors of the coordinator and their one mapping to each front end: to a
//! `tonic::Status` for workers, to a JSON HTTP response for users.

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use thiserror::Error;

use crate::store::StoreError;

/// What the scheduler refuses, and why. Shared by gRPC and REST.
#[derive(Debug, Error)]
pub enum FarmError {
    #[error("unknown job {0}")]
    UnknownJob(String),
    #[error(
        "unknown scene `{0}`: upload it with POST /api/v1/scenes and use the returned hash, or use a built-in name (cornell-box, cornell-seed, furnace)"
    )]
    UnknownScene(String),
    /// A request that parses but asks for something the farm will not do.
    #[error("{0}")]
    Invalid(String),
    /// The request is fine but the job's state does not allow it.
    #[error("{0}")]
    Conflict(String),
    /// The tenant holds all its quota allows (the message names the quota
    /// and its use): it must free some first. HTTP 403.
    #[error("{0}")]
    QuotaExceeded(String),
    #[error("unknown worker {0}: register again")]
    UnknownWorker(String),
    #[error(
        "unknown lease {0}: it was issued by an earlier run of the coordinator or never issued"
    )]
    UnknownLease(String),
    /// The lease exists but no longer entitles its holder to submit.
    #[error("{0}")]
    StaleLease(String),
    /// The result's content contradicts its lease.
    #[error("{0}")]
    MalformedResult(String),
    #[error("worker {worker} is quarantined after {strikes} malformed results")]
    Quarantined { worker: String, strikes: u32 },
    /// An upload over a size limit (the message names it): HTTP 413.
    #[error("{0}")]
    TooLarge(String),
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("the coordinator is shutting down; retry shortly")]
    ShuttingDown,
    /// Too much of a bounded resource is in use right now (the message
    /// says which): retry later. HTTP 503.
    #[error("{0}")]
    Busy(String),
    /// A worker that renders with another build of the core than this
    /// coordinator's: its samples would not match the farm's bits.
    #[error(
        "this worker renders with `{worker}` but the farm merges `{farm}`: another build of the renderer may not give the same bits, so its results cannot join this farm's images; run workers of the coordinator's release"
    )]
    WrongRenderer { worker: String, farm: String },
}

impl From<FarmError> for tonic::Status {
    fn from(e: FarmError) -> Self {
        let msg = e.to_string();
        match e {
            FarmError::UnknownJob(_)
            | FarmError::UnknownScene(_)
            | FarmError::UnknownWorker(_)
            | FarmError::UnknownLease(_) => tonic::Status::not_found(msg),
            FarmError::Invalid(_) | FarmError::MalformedResult(_) => {
                tonic::Status::invalid_argument(msg)
            }
            FarmError::Conflict(_) | FarmError::StaleLease(_) | FarmError::WrongRenderer { .. } => {
                tonic::Status::failed_precondition(msg)
            }
            FarmError::Quarantined { .. } => tonic::Status::permission_denied(msg),
            FarmError::TooLarge(_) | FarmError::QuotaExceeded(_) => {
                tonic::Status::resource_exhausted(msg)
            }
            // Not stored, so not acknowledged: the worker retries later.
            FarmError::Store(StoreError::Full(_) | StoreError::Reopening) => {
                tonic::Status::unavailable(msg)
            }
            FarmError::Store(_) => tonic::Status::internal(msg),
            FarmError::ShuttingDown | FarmError::Busy(_) => tonic::Status::unavailable(msg),
        }
    }
}

/// `Retry-After` of a 503: the memory, import slots or store a refused
/// request waited for are usually free again within a second or two.
const RETRY_AFTER_SECONDS: &str = "2";

/// An HTTP request that failed: a scheduler refusal or a request axum could
/// not even parse (bad JSON, body too large, bad path).
#[derive(Debug, Error)]
pub enum ApiError {
    #[error(transparent)]
    Farm(#[from] FarmError),
    #[error("{message}")]
    Request { status: StatusCode, message: String },
}

impl ApiError {
    pub fn request(status: StatusCode, message: impl Into<String>) -> Self {
        ApiError::Request {
            status,
            message: message.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = match &self {
            ApiError::Request { status, .. } => *status,
            ApiError::Farm(e) => match e {
                FarmError::UnknownJob(_) | FarmError::UnknownScene(_) => StatusCode::NOT_FOUND,
                FarmError::Invalid(_) => StatusCode::UNPROCESSABLE_ENTITY,
                FarmError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
                FarmError::Conflict(_) => StatusCode::CONFLICT,
                FarmError::QuotaExceeded(_) => StatusCode::FORBIDDEN,
                FarmError::ShuttingDown | FarmError::Busy(_) => StatusCode::SERVICE_UNAVAILABLE,
                FarmError::Store(StoreError::Full(_)) => StatusCode::INSUFFICIENT_STORAGE,
                FarmError::Store(StoreError::Reopening) => StatusCode::SERVICE_UNAVAILABLE,
                FarmError::UnknownWorker(_)
                | FarmError::UnknownLease(_)
                | FarmError::StaleLease(_)
                | FarmError::MalformedResult(_)
                | FarmError::Quarantined { .. }
                | FarmError::WrongRenderer { .. }
                | FarmError::Store(_) => StatusCode::INTERNAL_SERVER_ERROR,
            },
        };
        if status.is_server_error() {
            tracing::error!(error = %self, "request failed");
        }
        let mut response = (
            status,
            Json(serde_json::json!({ "error": self.to_string() })),
        )
            .into_response();
        // A refusal for want of a resource that frees by itself: say when
        // to come back.
        if status == StatusCode::SERVICE_UNAVAILABLE {
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from_static(RETRY_AFTER_SECONDS),
            );
        }
        response
    }
}

/// Why the coordinator could not start or stopped abnormally.
#[derive(Debug, Error)]
pub enum CoordinatorError {
    #[error(transparent)]
    Farm(#[from] FarmError),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("gRPC server: {0}")]
    Grpc(#[from] tonic::transport::Error),
    #[error("TLS: {0}")]
    Tls(#[from] crate::tls::TlsError),
    /// Options that contradict each other.
    #[error("{0}")]
    Config(String),
}
