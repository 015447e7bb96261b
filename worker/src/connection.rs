//! How a worker reaches its coordinator: the gRPC channel (with explicit
//! message-size limits) and the worker token presented on every call.

use std::time::Duration;

use farm_proto::FarmClient;
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use crate::{WorkerConfig, WorkerError};

/// The client type every call of the worker goes through.
pub type Client = FarmClient<InterceptedService<Channel, PresentToken>>;

/// Adds `authorization: Bearer <worker token>` to every call.
#[derive(Clone)]
pub struct PresentToken {
    /// The header value; `None` on a farm without a worker token.
    header: Option<AsciiMetadataValue>,
}

impl Interceptor for PresentToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(h) = &self.header {
            request.metadata_mut().insert("authorization", h.clone());
        }
        Ok(request)
    }
}

/// A lazily connecting client of the configured coordinator.
pub fn client(config: &WorkerConfig) -> Result<Client, WorkerError> {
    let endpoint = Endpoint::from_shared(config.coordinator.clone())
        .map_err(|e| WorkerError::Endpoint(config.coordinator.clone(), e.to_string()))?
        .connect_timeout(Duration::from_secs(3))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20));
    let header = config
        .token
        .as_deref()
        .map(|t| MetadataValue::try_from(format!("Bearer {t}")))
        .transpose()
        .map_err(|_| WorkerError::Token)?;
    Ok(
        FarmClient::with_interceptor(endpoint.connect_lazy(), PresentToken { header })
            .max_decoding_message_size(config.max_message_bytes)
            .max_encoding_message_size(config.max_message_bytes),
    )
}
