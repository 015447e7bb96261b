//! The REST API under `/api/v1` (axum), its OpenAPI document, health and
//! Prometheus metrics.

use std::convert::Infallible;
use std::sync::OnceLock;

use axum::extract::rejection::{BytesRejection, JsonRejection};
use axum::extract::{DefaultBodyLimit, FromRequest, Path, Query, Request, State};
use axum::http::{StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bytes::Bytes;
use farm_core::output::{exr, png};
use futures_util::Stream;
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use tokio::sync::{broadcast, watch};
use utoipa::OpenApi;

use crate::api::{
    CreateJobRequest, ErrorBody, ExtendRequest, JobStateView, JobView, SceneCreated, TaskView,
    WorkerView,
};
use crate::error::{ApiError, FarmError};
use crate::job::JobId;
use crate::scheduler::{ExtendTo, Scheduler};

/// Largest JSON request body.
pub const MAX_JSON_BYTES: usize = 1 << 20;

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
}

/// The process-wide Prometheus recorder. Installed once: several
/// coordinators in one process (tests) share it.
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new().build_recorder();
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
        healthz
    ),
    components(schemas(
        CreateJobRequest,
        ExtendRequest,
        JobView,
        JobStateView,
        WorkerView,
        TaskView,
        SceneCreated,
        ErrorBody
    ))
)]
struct ApiDoc;

pub fn router(state: AppState) -> Router {
    let scene_limit = state.max_scene_bytes;
    let api = Router::new()
        .route(
            "/scenes",
            post(upload_scene).layer(DefaultBodyLimit::max(scene_limit)),
        )
        .route("/scenes/{hash}", get(get_scene))
        .route("/jobs", post(create_job).get(list_jobs))
        .route("/jobs/{id}", get(get_job).delete(delete_job))
        .route("/jobs/{id}/extend", post(extend_job))
        .route("/jobs/{id}/cancel", post(cancel_job))
        .route("/jobs/{id}/image.exr", get(image_exr))
        .route("/jobs/{id}/image.png", get(image_png))
        .route("/jobs/{id}/events", get(job_events))
        .route("/workers", get(list_workers))
        .route("/healthz", get(healthz))
        .route("/openapi.json", get(openapi));
    Router::new()
        .nest("/api/v1", api)
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(MAX_JSON_BYTES))
        .with_state(state)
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

fn job_id(id: &str) -> Result<JobId, ApiError> {
    id.parse()
        .map_err(|_| FarmError::UnknownJob(id.to_string()).into())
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
    request_body(content = Vec<u8>, description = "one scene file (our JSON, glTF, GLB, OBJ, USDA, USDC) or a zip/usdz bundle holding the scene first and the files it references", content_type = "application/octet-stream"),
    responses((status = 201, body = SceneCreated), (status = 422, body = ErrorBody), (status = 413, body = ErrorBody)))]
async fn upload_scene(
    State(app): State<AppState>,
    query: Result<Query<UploadQuery>, axum::extract::rejection::QueryRejection>,
    ApiBytes(body): ApiBytes,
) -> Result<(StatusCode, Json<SceneCreated>), ApiError> {
    let name = match query {
        Ok(Query(q)) => q.name,
        Err(e) => return Err(ApiError::request(StatusCode::BAD_REQUEST, e.body_text())),
    };
    let hash = app
        .scheduler
        .put_scene(body.to_vec(), name, app.scene_limits)
        .await?;
    Ok((StatusCode::CREATED, Json(SceneCreated { hash })))
}

#[utoipa::path(get, path = "/api/v1/scenes/{hash}", params(("hash" = String, Path)),
    responses((status = 200, description = "the scene description"), (status = 404, body = ErrorBody)))]
async fn get_scene(
    State(app): State<AppState>,
    Path(hash): Path<String>,
) -> Result<Response, ApiError> {
    let s = app.scheduler.clone();
    let bytes = tokio::task::spawn_blocking(move || s.scene(&hash))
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

#[utoipa::path(post, path = "/api/v1/jobs", request_body = CreateJobRequest,
    responses((status = 201, body = JobView), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
async fn create_job(
    State(app): State<AppState>,
    ApiJson(request): ApiJson<CreateJobRequest>,
) -> Result<(StatusCode, Json<JobView>), ApiError> {
    let spec = request.validate(&app.scheduler.config().limits)?;
    let view = app.scheduler.create_job(spec).await?;
    Ok((StatusCode::CREATED, Json(view)))
}

#[utoipa::path(get, path = "/api/v1/jobs", responses((status = 200, body = Vec<JobView>)))]
async fn list_jobs(State(app): State<AppState>) -> Json<Vec<JobView>> {
    Json(app.scheduler.jobs())
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", params(("id" = String, Path)),
    responses((status = 200, body = JobView), (status = 404, body = ErrorBody)))]
async fn get_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(app.scheduler.job(job_id(&id)?)?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/extend", params(("id" = String, Path)), request_body = ExtendRequest,
    responses((status = 200, body = JobView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
async fn extend_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiJson(request): ApiJson<ExtendRequest>,
) -> Result<Json<JobView>, ApiError> {
    let job = job_id(&id)?;
    let to = match (request.spp, request.add_spp, request.noise) {
        (Some(spp), None, None) => ExtendTo::Total(spp),
        (None, Some(add), None) => ExtendTo::Add(add),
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

#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", params(("id" = String, Path)),
    responses((status = 200, body = JobView), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)))]
async fn cancel_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(app.scheduler.cancel(job_id(&id)?).await?))
}

#[utoipa::path(delete, path = "/api/v1/jobs/{id}", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = ErrorBody)))]
async fn delete_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    app.scheduler.delete(job_id(&id)?).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/image.exr", params(("id" = String, Path)),
    responses((status = 200, description = "OpenEXR: beauty, variance and sample-count layers", content_type = "image/x-exr"), (status = 404, body = ErrorBody)))]
async fn image_exr(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let (image, record) = app.scheduler.image(job_id(&id)?)?;
    let bytes = tokio::task::spawn_blocking(move || {
        let meta = exr::ExrMetadata {
            spp: image.min_samples(),
            seed: record.settings.seed,
            integrator: record.settings.integrator.name().to_string(),
            max_depth: record.settings.max_depth,
            scene_hash: record.scene_hash.clone(),
        };
        exr::encode(&image, &meta)
    })
    .await
    .map_err(|e| ApiError::request(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(|e| {
        ApiError::request(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("EXR encoding failed: {e}"),
        )
    })?;
    Ok(([(header::CONTENT_TYPE, "image/x-exr")], bytes).into_response())
}

#[derive(Deserialize)]
struct PngQuery {
    /// Exposure in stops (default 0).
    exposure: Option<f32>,
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/image.png", params(("id" = String, Path), ("exposure" = Option<f32>, Query)),
    responses((status = 200, description = "tonemapped sRGB preview", content_type = "image/png"), (status = 404, body = ErrorBody)))]
async fn image_png(
    State(app): State<AppState>,
    Path(id): Path<String>,
    query: Result<Query<PngQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let exposure = match query {
        Ok(Query(q)) => q.exposure.unwrap_or(0.0),
        Err(e) => return Err(ApiError::request(StatusCode::BAD_REQUEST, e.body_text())),
    };
    if !exposure.is_finite() {
        return Err(FarmError::Invalid("exposure must be a finite number".into()).into());
    }
    let (image, _) = app.scheduler.image(job_id(&id)?)?;
    let bytes = tokio::task::spawn_blocking(move || png::encode(&image, exposure))
        .await
        .map_err(|e| ApiError::request(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(|e| {
            ApiError::request(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("PNG encoding failed: {e}"),
            )
        })?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}/events", params(("id" = String, Path)),
    responses((status = 200, description = "server-sent events: one JobView per change, named by the job state", content_type = "text/event-stream"), (status = 404, body = ErrorBody)))]
async fn job_events(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let job = job_id(&id)?;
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

#[utoipa::path(get, path = "/api/v1/workers", responses((status = 200, body = Vec<WorkerView>)))]
async fn list_workers(State(app): State<AppState>) -> Json<Vec<WorkerView>> {
    Json(app.scheduler.workers())
}

#[utoipa::path(get, path = "/api/v1/healthz", responses((status = 200, description = "serving")))]
async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}

async fn metrics(State(app): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        app.metrics.render(),
    )
        .into_response()
}
