//! The gRPC service workers talk to (`farm.v1.Farm`), a thin layer over the
//! scheduler.

use std::pin::Pin;
use std::time::Duration;

use farm_proto::v1::{self, FailureKind};
use futures_util::Stream;
use tonic::{Request, Response, Status};

use crate::error::FarmError;
use crate::scheduler::{ResultSubmission, Scheduler, SumsEncoding};

/// Bytes per scene chunk.
const CHUNK: usize = 1 << 20;

pub struct FarmService {
    /// Where every call is answered.
    scheduler: Scheduler,
}

impl FarmService {
    pub fn new(scheduler: Scheduler) -> Self {
        Self { scheduler }
    }
}

type SceneStream = Pin<Box<dyn Stream<Item = Result<v1::SceneChunk, Status>> + Send>>;

#[tonic::async_trait]
impl farm_proto::Farm for FarmService {
    async fn register(
        &self,
        request: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterResponse>, Status> {
        let r = request.into_inner();
        if r.renderer != farm_core::RENDERER {
            let e = FarmError::WrongRenderer {
                worker: r.renderer,
                farm: farm_core::RENDERER.to_string(),
            };
            tracing::warn!(name = %r.name, version = %r.version, "worker refused: {e}");
            return Err(e.into());
        }
        let worker_id = self.scheduler.register(r.name.clone(), r.threads);
        tracing::info!(%worker_id, name = %r.name, threads = r.threads, version = %r.version, renderer = %r.renderer, "worker registered");
        let lease = self.scheduler.config().lease_timeout;
        Ok(Response::new(v1::RegisterResponse {
            worker_id,
            heartbeat_interval_ms: (lease.as_millis() / 4).max(50) as u32,
            lease_timeout_ms: lease.as_millis() as u32,
        }))
    }

    async fn lease(
        &self,
        request: Request<v1::LeaseRequest>,
    ) -> Result<Response<v1::LeaseResponse>, Status> {
        let r = request.into_inner();
        let task = self
            .scheduler
            .lease(&r.worker_id, Duration::from_millis(r.wait_ms as u64))
            .await?;
        Ok(Response::new(v1::LeaseResponse { task }))
    }

    async fn heartbeat(
        &self,
        request: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        let r = request.into_inner();
        let abandon_lease_ids = self.scheduler.heartbeat(&r.worker_id, &r.lease_ids)?;
        Ok(Response::new(v1::HeartbeatResponse {
            abandon_lease_ids,
            lease_timeout_ms: self.scheduler.config().lease_timeout.as_millis() as u32,
        }))
    }

    async fn submit_result(
        &self,
        request: Request<v1::ResultRequest>,
    ) -> Result<Response<v1::ResultResponse>, Status> {
        let r = request.into_inner();
        let lease_id = r.lease_id.clone();
        let encoding = match v1::SumsEncoding::try_from(r.sums_encoding) {
            Ok(v1::SumsEncoding::Fixed) => SumsEncoding::Fixed,
            Ok(v1::SumsEncoding::Packed) => SumsEncoding::Packed,
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "sums_encoding {} is not one this coordinator knows (0 fixed, 1 packed)",
                    r.sums_encoding
                )));
            }
        };
        let merged = self
            .scheduler
            .submit_result(ResultSubmission {
                worker_id: r.worker_id,
                lease_id: r.lease_id,
                tile: r.tile,
                samples: r.samples,
                sums: r.sums,
                encoding,
                rays: r.rays,
                render_ms: r.render_ms,
            })
            .await
            .inspect_err(|e| tracing::warn!(lease = %lease_id, error = %e, "result refused"))?;
        Ok(Response::new(v1::ResultResponse { merged }))
    }

    async fn report_failure(
        &self,
        request: Request<v1::FailureRequest>,
    ) -> Result<Response<v1::FailureResponse>, Status> {
        let r = request.into_inner();
        let failed = match FailureKind::try_from(r.kind) {
            Ok(FailureKind::Failed) => true,
            Ok(FailureKind::Abandoned) => false,
            _ => {
                return Err(FarmError::Invalid(format!(
                    "failure kind {} is not FAILED or ABANDONED",
                    r.kind
                ))
                .into());
            }
        };
        tracing::info!(lease = %r.lease_id, failed, message = %r.message, "task given up by worker");
        self.scheduler
            .report_failure(&r.worker_id, &r.lease_id, failed, &r.message)
            .await?;
        Ok(Response::new(v1::FailureResponse {}))
    }

    type FetchSceneStream = SceneStream;

    async fn fetch_scene(
        &self,
        request: Request<v1::FetchSceneRequest>,
    ) -> Result<Response<Self::FetchSceneStream>, Status> {
        let hash = request.into_inner().hash;
        let scheduler = self.scheduler.clone();
        let bytes = match scheduler.served_scene(&hash) {
            Some(bytes) => bytes,
            // A store read: off the runtime.
            None => tokio::task::spawn_blocking(move || scheduler.scene(&hash))
                .await
                .map_err(|e| Status::internal(e.to_string()))??,
        };
        let total_size = bytes.len() as u64;
        let chunks: Vec<Result<v1::SceneChunk, Status>> = if bytes.is_empty() {
            vec![Ok(v1::SceneChunk {
                total_size,
                data: Vec::new(),
            })]
        } else {
            bytes
                .chunks(CHUNK)
                .map(|c| {
                    Ok(v1::SceneChunk {
                        total_size,
                        data: c.to_vec(),
                    })
                })
                .collect()
        };
        Ok(Response::new(Box::pin(futures_util::stream::iter(chunks))))
    }
}
