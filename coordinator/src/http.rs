//! The REST API under `/api/v1` (axum), its OpenAPI document, health,
//! readiness and Prometheus metrics.
//!
//! Everything under `/api/v1` except `healthz` and `openapi.json` goes
//! through the tenant's bearer token (`auth`), then its admission (`limits`:
//! the body read under a deadline, then a permit of the tenant's and of the
//! coordinator's); `/healthz`, `/readyz` and `/metrics` stay reachable for
//! probes and scrapers (`/metrics` may have a token of its own). Every
//! request's head is bounded first, and every error answer is JSON, the
//! framework's own included.
//!
//! [`ROUTES`] says which statuses each operation can answer; the OpenAPI
//! document adds those of the middleware ([`MIDDLEWARE_STATUSES`]) to every
//! operation, and the e2e suite holds the served document to both.

use std::convert::Infallible;
use std::sync::OnceLock;
use std::time::Instant;

use axum::extract::rejection::{BytesRejection, JsonRejection};
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Path, Query, Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bytes::Bytes;
use futures_util::Stream;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use tokio::sync::{broadcast, watch};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};
use utoipa::{Modify, OpenApi};

use crate::api::{
    CreateJobRequest, ErrorBody, ExtendBody, ExtendRequest, JobStateView, JobView, SceneCreated,
    SceneFile, TaskView, WorkerView,
};
use crate::auth::{self, Access, Tenant};
use crate::error::{ApiError, FarmError};
use crate::images;
use crate::job::JobId;
use crate::limits::{self, ServiceLimits, SubmitLimiter};
use crate::scheduler::{ExtendTo, FarmStats, Scheduler};

#[derive(Clone)]
pub struct AppState {
    /// Answers every request.
    pub scheduler: Scheduler,
    /// Renders `/metrics`.
    pub metrics: PrometheusHandle,
    /// Flips to true on shutdown, ending event streams.
    pub shutdown: watch::Receiver<bool>,
    /// Limits the job-submission API enforces.
    pub max_scene_bytes: usize,
    /// What an uploaded scene may ask of the farm.
    pub scene_limits: farm_core::import::ImportLimits,
    /// Who may call what.
    pub access: Access,
    /// Body size, concurrency and submission-rate limits.
    pub limits: ServiceLimits,
    /// Each tenant's job-submission budget.
    pub submissions: SubmitLimiter,
}

impl AppState {
    /// `id` as a job of `tenant`: another tenant's job is a 404, like a
    /// missing one.
    fn job_of(&self, tenant: &Tenant, id: &str) -> Result<JobId, ApiError> {
        let job = id
            .parse()
            .map_err(|_| FarmError::UnknownJob(id.to_string()))?;
        Ok(self.scheduler.owned(tenant, job)?)
    }
}

/// Buckets of the request-latency histogram, in seconds: from a cached
/// JSON answer to a large EXR download.
const LATENCY_BUCKETS: [f64; 12] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];

/// The process-wide Prometheus recorder. Installed once: several
/// coordinators in one process (tests) share it.
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new()
                .set_buckets_for_metric(
                    Matcher::Full("farm_http_request_duration_seconds".into()),
                    &LATENCY_BUCKETS,
                )
                .expect("the bucket list is not empty")
                .build_recorder();
            let handle = recorder.handle();
            if metrics::set_global_recorder(recorder).is_err() {
                tracing::warn!("a metrics recorder was already installed; /metrics stays empty");
            }
            handle
        })
        .clone()
}

#[derive(OpenApi)]
#[openapi(
    info(title = "Render farm coordinator", version = "1"),
    paths(
        upload_scene,
        get_scene,
        delete_scene,
        create_job,
        list_jobs,
        get_job,
        extend_job,
        cancel_job,
        delete_job,
        image_exr,
        image_png,
        job_events,
        list_workers,
        healthz,
        readyz
    ),
    modifiers(&Documented),
    components(schemas(
        CreateJobRequest,
        ExtendBody,
        JobView,
        JobStateView,
        WorkerView,
        TaskView,
        SceneCreated,
        ErrorBody
    ))
)]
struct ApiDoc;

/// One operation of the API as [`ROUTES`] lists it.
#[derive(Clone, Copy, Debug)]
pub struct RouteStatuses {
    /// Lower-case HTTP method, as OpenAPI spells it.
    pub method: &'static str,
    /// The path template, as OpenAPI spells it.
    pub path: &'static str,
    /// Behind `auth::require_tenant` and `limits::admit`.
    pub protected: bool,
    /// What its handler and extractors can answer (the middleware's are
    /// [`MIDDLEWARE_STATUSES`]).
    pub statuses: &'static [u16],
}

const fn route(
    method: &'static str,
    path: &'static str,
    protected: bool,
    statuses: &'static [u16],
) -> RouteStatuses {
    RouteStatuses {
        method,
        path,
        protected,
        statuses,
    }
}

/// Every operation and the statuses its handler can answer: 400 for a path
/// segment that is not UTF-8 or a malformed query or JSON, 404 for an id
/// the tenant does not own, 409 for a job state that forbids the action,
/// 415 for a JSON body without its content type, 422 for a request the
/// farm refuses, 429 for the submission rate, 503 while shutting down or
/// out of import slots.
pub const ROUTES: &[RouteStatuses] = &[
    route(
        "post",
        "/api/v1/scenes",
        true,
        &[201, 400, 403, 413, 422, 503, 507],
    ),
    route("get", "/api/v1/scenes/{hash}", true, &[200, 400, 404]),
    route(
        "delete",
        "/api/v1/scenes/{hash}",
        true,
        &[204, 400, 404, 409, 503, 507],
    ),
    route(
        "post",
        "/api/v1/jobs",
        true,
        &[201, 400, 403, 404, 415, 422, 429, 503, 507],
    ),
    route("get", "/api/v1/jobs", true, &[200]),
    route("get", "/api/v1/jobs/{id}", true, &[200, 400, 404]),
    route(
        "delete",
        "/api/v1/jobs/{id}",
        true,
        &[204, 400, 404, 503, 507],
    ),
    route(
        "post",
        "/api/v1/jobs/{id}/extend",
        true,
        &[200, 400, 403, 404, 409, 415, 422, 503, 507],
    ),
    route(
        "post",
        "/api/v1/jobs/{id}/cancel",
        true,
        &[200, 400, 404, 409, 503, 507],
    ),
    route(
        "get",
        "/api/v1/jobs/{id}/image.exr",
        true,
        &[200, 400, 404, 503],
    ),
    route(
        "get",
        "/api/v1/jobs/{id}/image.png",
        true,
        &[200, 400, 404, 422, 503],
    ),
    route("get", "/api/v1/jobs/{id}/events", true, &[200, 400, 404]),
    route("get", "/api/v1/workers", true, &[200]),
    route("get", "/api/v1/healthz", false, &[200]),
    route("get", "/readyz", false, &[200, 503]),
];

/// What the middleware and the connection layer can answer on any
/// operation (`(status, protected operations only)`): 401 without a known
/// token, 408 for a body slower than the body deadline, 413 for a body over
/// the limit, 429 when the tenant's or the coordinator's permits are in use
/// (`limits::admit`); 431 for an oversized head (`limits::limit_head`); 500
/// for a store failure; 503 when every connection is busy (`serve`).
pub const MIDDLEWARE_STATUSES: &[(u16, bool)] = &[
    (401, true),
    (408, true),
    (413, true),
    (429, true),
    (431, false),
    (500, false),
    (503, false),
];

/// Every status `method path` can answer; `None` for an unknown operation.
pub fn statuses_of(method: &str, path: &str) -> Option<Vec<u16>> {
    let r = ROUTES
        .iter()
        .find(|r| r.method == method && r.path == path)?;
    let mut all: Vec<u16> = r.statuses.to_vec();
    all.extend(
        MIDDLEWARE_STATUSES
            .iter()
            .filter(|(_, protected_only)| r.protected || !protected_only)
            .map(|(s, _)| *s),
    );
    all.sort_unstable();
    all.dedup();
    Some(all)
}

/// The routes whose bodies are scene uploads (the rest are JSON requests).
static UPLOAD_ROUTES: [(Method, &str); 1] = [(Method::POST, "/api/v1/scenes")];

/// The document's security scheme, applied to the protected operations,
/// and the middleware's statuses added to every operation.
struct Documented;

impl Modify for Documented {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::schema::{AdditionalProperties, Schema};
        use utoipa::openapi::{RefOr, ResponseBuilder, content::ContentBuilder};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "the tenant's token (--tokens-file / FARM_TOKENS); a farm without tokens is open",
                    ))
                    .build(),
            ),
        );
        // The server refuses unknown fields in an extend body, as in every
        // other: say so in each alternative (utoipa reads serde's
        // `deny_unknown_fields` on structs only).
        if let Some(RefOr::T(Schema::OneOf(one_of))) = components.schemas.get_mut("ExtendRequest") {
            for item in &mut one_of.items {
                if let RefOr::T(Schema::Object(o)) = item {
                    o.additional_properties = Some(Box::new(AdditionalProperties::FreeForm(false)));
                }
            }
        }
        for (path, item) in openapi.paths.paths.iter_mut() {
            let operations = [
                ("get", item.get.as_mut()),
                ("post", item.post.as_mut()),
                ("delete", item.delete.as_mut()),
            ];
            for (method, op) in operations {
                let Some(op) = op else { continue };
                let Some(r) = ROUTES.iter().find(|r| r.method == method && r.path == path) else {
                    continue;
                };
                if r.protected {
                    op.security = Some(vec![SecurityRequirement::new(
                        "bearer",
                        Vec::<String>::new(),
                    )]);
                }
                for (status, protected_only) in MIDDLEWARE_STATUSES {
                    if *protected_only && !r.protected {
                        continue;
                    }
                    let key = status.to_string();
                    if op.responses.responses.contains_key(&key) {
                        continue;
                    }
                    let reason = StatusCode::from_u16(*status)
                        .ok()
                        .and_then(|s| s.canonical_reason())
                        .unwrap_or("error");
                    let response = ResponseBuilder::new()
                        .description(format!("{reason}: the `error` field says why"))
                        .content(
                            "application/json",
                            ContentBuilder::new()
                                .schema(Some(RefOr::Ref(utoipa::openapi::Ref::from_schema_name(
                                    "ErrorBody",
                                ))))
                                .build(),
                        )
                        .build();
                    op.responses.responses.insert(key, RefOr::T(response));
                }
            }
        }
    }
}

pub fn router(state: AppState) -> Router {
    let scene_limit = state.max_scene_bytes;
    let admission = limits::Admission::new(&state.limits, &UPLOAD_ROUTES, scene_limit);
    let head = limits::HeadLimits {
        max_bytes: state.limits.max_header_bytes,
        max_fields: state.limits.max_header_count,
    };
    let protected = Router::new()
        .route(
            "/scenes",
            post(upload_scene).layer(DefaultBodyLimit::max(scene_limit)),
        )
        .route("/scenes/{hash}", get(get_scene).delete(delete_scene))
        .route("/jobs", post(create_job).get(list_jobs))
        .route("/jobs/{id}", get(get_job).delete(delete_job))
        .route("/jobs/{id}/extend", post(extend_job))
        .route("/jobs/{id}/cancel", post(cancel_job))
        .route("/jobs/{id}/image.exr", get(image_exr))
        .route("/jobs/{id}/image.png", get(image_png))
        .route("/jobs/{id}/events", get(job_events))
        .route("/workers", get(list_workers))
        // Inside out: the tenant is known before its body is read.
        .route_layer(middleware::from_fn_with_state(admission, limits::admit))
        .route_layer(middleware::from_fn_with_state(
            state.access.tenants.clone(),
            auth::require_tenant,
        ));
    let api = protected
        .route("/healthz", get(healthz))
        .route("/openapi.json", get(openapi));
    let metrics_route =
        Router::new()
            .route("/metrics", get(metrics))
            .route_layer(middleware::from_fn_with_state(
                state.access.metrics_token.clone(),
                auth::require_metrics_token,
            ));
    Router::new()
        .nest("/api/v1", api)
        .merge(metrics_route)
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        // A route layer sees the matched route template.
        .route_layer(middleware::from_fn(record_latency))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.limits.max_request_bytes))
        .layer(middleware::from_fn_with_state(head, limits::limit_head))
        .layer(middleware::from_fn(json_errors))
        .with_state(state)
}

/// Middleware: every error answer is JSON (`{"error": ...}`). The handlers'
/// already are; this converts the framework's own, whose bodies are plain
/// text or empty (a path segment that is not UTF-8, a query that does not
/// parse), keeping their status and headers (`Allow`, `Retry-After`).
async fn json_errors(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return response;
    }
    let (parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, 64 << 10)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let message = if text.is_empty() {
        status.canonical_reason().unwrap_or("error").to_string()
    } else {
        text
    };
    let mut converted = ApiError::request(status, message).into_response();
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            converted.headers_mut().insert(name, value.clone());
        }
    }
    converted
}

/// Middleware: every request's latency, by route template and status.
async fn record_latency(request: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = request.method().as_str().to_string();
    // The template (`/api/v1/jobs/{id}`), not the path: one series per route.
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let response = next.run(request).await;
    metrics::histogram!(
        "farm_http_request_duration_seconds",
        "method" => method,
        "route" => route,
        "status" => response.status().as_u16().to_string()
    )
    .record(started.elapsed().as_secs_f64());
    response
}

/// JSON body whose every rejection becomes a JSON error with the right status.
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(ApiJson(v)),
            Err(rejection) => Err(json_rejection(rejection)),
        }
    }
}

fn json_rejection(r: JsonRejection) -> ApiError {
    let status = r.status();
    let message = match &r {
        JsonRejection::JsonSyntaxError(_) => format!("malformed JSON: {}", r.body_text()),
        JsonRejection::JsonDataError(_) => format!("invalid request: {}", r.body_text()),
        JsonRejection::MissingJsonContentType(_) => {
            "send the body as JSON with `Content-Type: application/json`".to_string()
        }
        JsonRejection::BytesRejection(b) => return bytes_rejection_message(status, b),
        _ => r.body_text(),
    };
    ApiError::request(status, message)
}

fn bytes_rejection_message(status: StatusCode, r: &BytesRejection) -> ApiError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::request(
            status,
            "request body too large: see the size limits of the coordinator",
        )
    } else {
        ApiError::request(status, r.body_text())
    }
}

/// Raw body with JSON rejections.
pub struct ApiBytes(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for ApiBytes {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Bytes::from_request(req, state).await {
            Ok(b) => Ok(ApiBytes(b)),
            Err(r) => Err(bytes_rejection_message(r.status(), &r)),
        }
    }
}

async fn not_found() -> ApiError {
    ApiError::request(
        StatusCode::NOT_FOUND,
        "no such endpoint: see /api/v1/openapi.json for the API",
    )
}

async fn method_not_allowed() -> ApiError {
    ApiError::request(
        StatusCode::METHOD_NOT_ALLOWED,
        "method not allowed on this endpoint: see /api/v1/openapi.json for the API",
    )
}

#[derive(Deserialize)]
struct UploadQuery {
    /// The uploaded file's name, used only to label errors (the format is
    /// told from the content).
    name: Option<String>,
}

#[utoipa::path(post, path = "/api/v1/scenes",
    params(("name" = Option<String>, Query, description = "file name, for error messages")),
    request_body(content = inline(SceneFile), description = "one scene file (our JSON, glTF, GLB, OBJ, USDA, USDC) or a zip/usdz bundle holding the scene first and the files it references", content_type = "application/octet-stream"),
    responses(
        (status = 201, description = "stored (or already stored): name the scene by `hash` in jobs", body = SceneCreated),
        (status = 400, description = "a query parameter does not parse", body = ErrorBody),
        (status = 403, description = "a scene quota of the tenant is full", body = ErrorBody),
        (status = 413, description = "the upload, or what it decompresses to, is over a limit", body = ErrorBody),
        (status = 422, description = "the scene does not load: the message says where", body = ErrorBody),
        (status = 503, description = "every import slot is busy, or the coordinator is stopping: retry", body = ErrorBody),
        (status = 507, description = "the store's disk is full: nothing was stored", body = ErrorBody)))]
async fn upload_scene(
    State(app): State<AppState>,
    tenant: Tenant,
    query: Result<Query<UploadQuery>, axum::extract::rejection::QueryRejection>,
    ApiBytes(body): ApiBytes,
) -> Result<(StatusCode, Json<SceneCreated>), ApiError> {
    let name = match query {
        Ok(Query(q)) => q.name,
        Err(e) => return Err(ApiError::request(StatusCode::BAD_REQUEST, e.body_text())),
    };
    let hash = app
        .scheduler
        .put_scene(&tenant, body.to_vec(), name, app.scene_limits)
        .await?;
    Ok((StatusCode::CREATED, Json(SceneCreated { hash })))
}

#[utoipa::path(get, path = "/api/v1/scenes/{hash}", params(("hash" = String, Path, description = "the scene's SHA-256, as uploading returned it")),
    responses(
        (status = 200, description = "the scene's bytes as uploaded", content_type = "application/octet-stream", body = inline(SceneFile)),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "no scene of this tenant has this hash", body = ErrorBody)))]
async fn get_scene(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(hash): Path<String>,
) -> Result<Response, ApiError> {
    let s = app.scheduler.clone();
    let bytes = tokio::task::spawn_blocking(move || s.scene_of(&tenant, &hash))
        .await
        .map_err(|e| ApiError::request(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    let content_type = match farm_core::import::SceneFormat::detect(&bytes) {
        Some(farm_core::import::SceneFormat::Json | farm_core::import::SceneFormat::Gltf) => {
            "application/json"
        }
        Some(farm_core::import::SceneFormat::Zip) => "application/zip",
        _ => "application/octet-stream",
    };
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

#[utoipa::path(delete, path = "/api/v1/scenes/{hash}", params(("hash" = String, Path, description = "the scene's SHA-256, as its upload returned it")),
    responses(
        (status = 204, description = "the scene is no longer the caller's (its bytes are deleted once no tenant owns it and no job uses it)"),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "no such scene of the caller's", body = ErrorBody),
        (status = 409, description = "a job of the caller uses the scene (delete the job first), or the scene is a built-in", body = ErrorBody),
        (status = 503, description = "the coordinator is shutting down", body = ErrorBody),
        (status = 507, description = "the store's disk is full: the scene is unchanged", body = ErrorBody)))]
async fn delete_scene(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(hash): Path<String>,
) -> Result<StatusCode, ApiError> {
    app.scheduler.delete_scene(&tenant, &hash).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/api/v1/jobs", request_body = CreateJobRequest,
    responses(
        (status = 201, description = "the job, queued", body = JobView),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 403, description = "a job quota of the tenant is full", body = ErrorBody),
        (status = 404, description = "no such scene", body = ErrorBody),
        (status = 415, description = "the body is not sent as `application/json`", body = ErrorBody),
        (status = 422, description = "the request asks for something this farm will not render: the message names the field", body = ErrorBody),
        (status = 429, description = "the tenant submits faster than its rate; `Retry-After` says when to retry", body = ErrorBody),
        (status = 503, description = "the coordinator is stopping", body = ErrorBody),
        (status = 507, description = "the store's disk is full: no job was created", body = ErrorBody)))]
async fn create_job(
    State(app): State<AppState>,
    tenant: Tenant,
    ApiJson(request): ApiJson<CreateJobRequest>,
) -> Result<(StatusCode, Json<JobView>), Response> {
    // Validation first: a request that is refused anyway (400/422) must not
    // spend the tenant's submission budget.
    let spec = request
        .validate(tenant.clone(), &app.scheduler.config().limits)
        .map_err(|e| ApiError::from(e).into_response())?;
    if let Err(wait) = app.submissions.check(&tenant, Instant::now()) {
        metrics::counter!("farm_http_refused_total", "reason" => "submit_rate").increment(1);
        return Err(limits::too_many(
            &format!(
                "tenant `{tenant}` submits jobs faster than this farm allows ({} a second, bursts of {}); retry in {:.1} s",
                app.submissions.rate().unwrap_or_default(),
                app.limits.submit_burst,
                wait.as_secs_f64()
            ),
            wait,
        ));
    }
    let view = app
        .scheduler
        .create_job(spec)
        .await
        .map_err(|e| ApiError::from(e).into_response())?;
    Ok((StatusCode::CREATED, Json(view)))
}

#[utoipa::path(get, path = "/api/v1/jobs", responses((status = 200, description = "the tenant's jobs", body = Vec<JobView>)))]
async fn list_jobs(State(app): State<AppState>, tenant: Tenant) -> Json<Vec<JobView>> {
    Json(app.scheduler.jobs(&tenant))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 200, description = "the job", body = JobView),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody)))]
async fn get_job(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(app.scheduler.job(app.job_of(&tenant, &id)?)?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/extend", params(("id" = String, Path, description = "the job's id")), request_body = ExtendBody,
    responses(
        (status = 200, description = "the job with its new target", body = JobView),
        (status = 400, description = "the path is not valid UTF-8 or the body is not JSON", body = ErrorBody),
        (status = 403, description = "the job would be active again and the tenant's active-job quota is full", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody),
        (status = 409, description = "the job failed or was cancelled", body = ErrorBody),
        (status = 415, description = "the body is not sent as `application/json`", body = ErrorBody),
        (status = 422, description = "not exactly one field, or a target the farm will not render: the message says which", body = ErrorBody),
        (status = 503, description = "the coordinator is stopping", body = ErrorBody),
        (status = 507, description = "the store's disk is full: the job is unchanged", body = ErrorBody)))]
async fn extend_job(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    ApiJson(request): ApiJson<ExtendRequest>,
) -> Result<Json<JobView>, ApiError> {
    let job = app.job_of(&tenant, &id)?;
    let limits = app.scheduler.config().limits;
    let to = match (request.spp, request.add_spp, request.noise) {
        (Some(spp), None, None) => {
            ExtendTo::Total(crate::api::bounded("spp", &spp, 1, limits.max_spp as u64)? as u64)
        }
        (None, Some(add), None) => {
            ExtendTo::Add(crate::api::bounded("add_spp", &add, 1, limits.max_spp as u64)? as u64)
        }
        (None, None, Some(noise)) => ExtendTo::Noise(noise),
        _ => {
            return Err(FarmError::Invalid(
                "give exactly one of `spp` (new total), `add_spp` (samples to add) or `noise` (target relative standard error)".into(),
            )
            .into());
        }
    };
    Ok(Json(app.scheduler.extend(job, to).await?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 200, description = "the job, cancelled", body = JobView),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody),
        (status = 409, description = "the job has already ended", body = ErrorBody),
        (status = 503, description = "the coordinator is stopping", body = ErrorBody),
        (status = 507, description = "the store's disk is full: the job is unchanged", body = ErrorBody)))]
async fn cancel_job(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(app.scheduler.cancel(app.job_of(&tenant, &id)?).await?))
}

#[utoipa::path(delete, path = "/api/v1/jobs/{id}", params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 204, description = "deleted with its image"),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody),
        (status = 503, description = "the coordinator is stopping", body = ErrorBody),
        (status = 507, description = "the store's disk is full: the job is unchanged", body = ErrorBody)))]
async fn delete_job(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    app.scheduler.delete(app.job_of(&tenant, &id)?).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/image.exr", params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 200, description = "OpenEXR: beauty, variance and sample-count layers, streamed as encoded", content_type = "image/x-exr", body = inline(SceneFile)),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody),
        (status = 503, description = "the memory budget cannot hold the encode now; retry after `Retry-After`", body = ErrorBody)))]
async fn image_exr(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = app.job_of(&tenant, &id)?;
    Ok(images::download(&app.scheduler, job, images::Format::Exr).await?)
}

#[derive(Deserialize)]
struct PngQuery {
    /// Exposure in stops (default 0); f64, so a value past f32's range is
    /// reported as given.
    exposure: Option<f64>,
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/image.png", params(("id" = String, Path, description = "the job's id"), ("exposure" = Option<f64>, Query, minimum = -64, maximum = 64, description = "exposure in stops, -64 to 64 (default 0)")),
    responses(
        (status = 200, description = "tonemapped sRGB preview, streamed as encoded", content_type = "image/png", body = inline(SceneFile)),
        (status = 400, description = "the path is not valid UTF-8 or `exposure` is not a number", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody),
        (status = 422, description = "`exposure` is outside -64 to 64 stops", body = ErrorBody),
        (status = 503, description = "the memory budget cannot hold the encode now; retry after `Retry-After`", body = ErrorBody)))]
async fn image_png(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    query: Result<Query<PngQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let exposure = match query {
        Ok(Query(q)) => q.exposure.unwrap_or(0.0),
        Err(e) => return Err(ApiError::request(StatusCode::BAD_REQUEST, e.body_text())),
    };
    // 2^±64 already maps every finite radiance to black or white.
    if !(-64.0..=64.0).contains(&exposure) {
        return Err(FarmError::Invalid(format!(
            "exposure must be between -64 and 64 stops, got {exposure}"
        ))
        .into());
    }
    let job = app.job_of(&tenant, &id)?;
    let exposure = exposure as f32;
    Ok(images::download(&app.scheduler, job, images::Format::Png { exposure }).await?)
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/events", params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 200, description = "server-sent events: one JobView per change, named by the job state", content_type = "text/event-stream"),
        (status = 400, description = "the path is not valid UTF-8", body = ErrorBody),
        (status = 404, description = "the tenant has no such job", body = ErrorBody)))]
async fn job_events(
    State(app): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let job = app.job_of(&tenant, &id)?;
    let mut rx = app.scheduler.subscribe();
    let first = app.scheduler.job(job)?;
    let scheduler = app.scheduler.clone();
    let mut shutdown = app.shutdown.clone();
    let stream = async_stream::stream! {
        let terminal = first.state.is_terminal();
        yield Ok(view_event(&first));
        if terminal {
            return;
        }
        loop {
            tokio::select! {
                r = rx.recv() => match r {
                    Ok(id) if id != job => continue,
                    Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                _ = shutdown.changed() => break,
            }
            match scheduler.job(job) {
                Ok(view) => {
                    let terminal = view.state.is_terminal();
                    yield Ok(view_event(&view));
                    if terminal {
                        break;
                    }
                }
                Err(_) => {
                    yield Ok(Event::default().event("deleted").data(format!("{{\"id\":\"{job}\"}}")));
                    break;
                }
            }
        }
    };
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

fn view_event(view: &JobView) -> Event {
    let name = serde_json::to_value(view.state)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_else(|| "progress".into());
    Event::default()
        .event(name)
        .data(serde_json::to_string(view).expect("views serialise"))
}

#[utoipa::path(get, path = "/api/v1/workers",
    responses(
        (status = 200, description = "every worker; only the caller's tasks are shown, other tenants' are counted", body = Vec<WorkerView>),
        (status = 401, description = "missing or unknown bearer token", body = ErrorBody),
        (status = 429, description = "too many concurrent requests", body = ErrorBody)))]
async fn list_workers(State(app): State<AppState>, tenant: Tenant) -> Json<Vec<WorkerView>> {
    // Without tokens the one tenant is the operator, who sees every task.
    let viewer = (!app.access.tenants.is_empty()).then_some(&tenant);
    Json(app.scheduler.workers(viewer))
}

/// Serving, and which renderer the farm merges (`farm_core::RENDERER`):
/// workers of another build are refused, so this is what to deploy them as.
#[utoipa::path(get, path = "/api/v1/healthz", responses((status = 200, description = "serving; `renderer` names the core build workers must run")))]
async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok", "renderer": farm_core::RENDERER }))
}

#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "store open, accepting work"), (status = 503, description = "stopping, or the store does not answer", body = ErrorBody)))]
async fn readyz(State(app): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    if *app.shutdown.borrow() {
        return Err(FarmError::ShuttingDown.into());
    }
    let s = app.scheduler.clone();
    tokio::task::spawn_blocking(move || s.check_store())
        .await
        .map_err(|e| ApiError::request(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(|e| {
            ApiError::request(
                StatusCode::SERVICE_UNAVAILABLE,
                format!("the store does not answer: {e}"),
            )
        })?;
    Ok(Json(serde_json::json!({ "status": "ready" })))
}

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

async fn metrics(State(app): State<AppState>) -> Response {
    let stats = app.scheduler.stats();
    publish_stats(&stats);
    let mut text = app.metrics.render();
    if !text.is_empty() && !text.ends_with('\n') {
        text.push('\n');
    }
    write_worker_rates(&mut text, &stats.workers);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}

/// `farm_worker_samples_per_second{worker}`, written from the scheduler's
/// workers at each scrape rather than kept in the recorder: a recorder
/// series would outlive its worker (autoscaled workers come and go, each
/// with a new name). Workers sharing a name are summed.
fn write_worker_rates(text: &mut String, workers: &[(String, f64)]) {
    use std::fmt::Write;
    let mut by_name = std::collections::BTreeMap::<&str, f64>::new();
    for (name, rate) in workers {
        *by_name.entry(name).or_default() += rate;
    }
    text.push_str("# TYPE farm_worker_samples_per_second gauge\n");
    for (name, rate) in by_name {
        // The exposition format's label escapes: backslash, quote, newline.
        let label = name
            .replace('\\', "\\\\")
            .replace('"', "\\\"")
            .replace('\n', "\\n");
        let _ = writeln!(
            text,
            "farm_worker_samples_per_second{{worker=\"{label}\"}} {rate}"
        );
    }
}

/// Sets the gauges that are read from the scheduler rather than counted, so
/// a scrape sees the farm as it is now.
fn publish_stats(stats: &FarmStats) {
    metrics::gauge!("farm_queue_depth").set(stats.queued_tasks as f64);
    metrics::gauge!("farm_queue_samples").set(stats.queued_samples as f64);
    metrics::gauge!("farm_tasks_leased").set(stats.leased_tasks as f64);
    for (state, n) in stats.jobs_by_state.iter().copied() {
        metrics::gauge!("farm_jobs", "state" => state.name()).set(n as f64);
    }
    metrics::gauge!("farm_results_merged_per_second").set(stats.results_per_second);
    metrics::gauge!("farm_workers").set(stats.workers.len() as f64);
    let total: f64 = stats.workers.iter().map(|(_, rate)| rate).sum();
    metrics::gauge!("farm_samples_per_second").set(total);
    metrics::gauge!("farm_store_bytes").set(stats.store_bytes as f64);
}

#[cfg(test)]
mod tests {
    use super::write_worker_rates;

    #[test]
    fn worker_rates_escape_their_names_and_sum_workers_sharing_one() {
        let mut text = String::new();
        let workers = [
            ("a\"b\\c\nd".to_string(), 1.5),
            ("pod-1".to_string(), 2.0),
            ("pod-1".to_string(), 0.25),
        ];
        write_worker_rates(&mut text, &workers);
        assert_eq!(
            text,
            "# TYPE farm_worker_samples_per_second gauge\n\
             farm_worker_samples_per_second{worker=\"a\\\"b\\\\c\\nd\"} 1.5\n\
             farm_worker_samples_per_second{worker=\"pod-1\"} 2.25\n"
        );
    }
}
