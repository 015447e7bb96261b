//! How a worker reaches its coordinator: the gRPC channel (TLS when asked
//! for, with explicit message-size limits) and the worker token presented
//! on every call.

use std::path::PathBuf;
use std::time::Duration;

use farm_proto::FarmClient;
use tonic::Status;
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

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

/// TLS settings of a worker.
#[derive(Clone, Debug)]
pub struct WorkerTls {
    /// PEM CA certificate(s) the coordinator's certificate must chain to.
    pub ca: PathBuf,
    /// PEM client certificate and key, for a coordinator that asks workers
    /// for one (mutual TLS).
    pub identity: Option<(PathBuf, PathBuf)>,
    /// Name to check the coordinator's certificate against, when it is not
    /// the host of the coordinator URL.
    pub domain: Option<String>,
}

fn read(path: &PathBuf) -> Result<Vec<u8>, WorkerError> {
    std::fs::read(path)
        .map_err(|e| WorkerError::Tls(format!("cannot read {}: {e}", path.display())))
}

impl WorkerTls {
    fn client_config(&self) -> Result<ClientTlsConfig, WorkerError> {
        let mut c = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(&self.ca)?));
        if let Some((cert, key)) = &self.identity {
            c = c.identity(Identity::from_pem(read(cert)?, read(key)?));
        }
        if let Some(d) = &self.domain {
            c = c.domain_name(d.clone());
        }
        Ok(c)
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
    let endpoint = match &config.tls {
        Some(tls) => endpoint
            .tls_config(tls.client_config()?)
            .map_err(|e| WorkerError::Tls(e.to_string()))?,
        None if config.coordinator.starts_with("https://") => {
            return Err(WorkerError::Tls(
                "an https:// coordinator needs --tls-ca (the CA that signed its certificate)"
                    .into(),
            ));
        }
        None => endpoint,
    };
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

/// What is wrong with the certificates, when `status` failed on them: the
/// coordinator's certificate is not trusted by `--tls-ca` (or not valid for
/// its name, or expired), or the coordinator refused this worker's client
/// certificate. `None` for every other failure, which may pass.
pub fn certificate_problem(status: &Status) -> Option<String> {
    let mut next: Option<&(dyn std::error::Error + 'static)> = Some(status);
    while let Some(e) = next {
        // An io::Error hands out its inner error only through `get_ref`.
        let inner = e
            .downcast_ref::<std::io::Error>()
            .and_then(|io| io.get_ref());
        let tls = inner.and_then(|i| i.downcast_ref::<rustls::Error>());
        if let Some(rustls::Error::InvalidCertificate(why)) = tls {
            return Some(format!(
                "the coordinator's certificate is not accepted ({why:?}): check that \
                 --tls-ca holds the CA that signed it and that --tls-domain (or the \
                 address's host) is a name it was issued for"
            ));
        } else if let Some(alert) = inner
            .map(|i| i.to_string())
            .and_then(|m| m.strip_prefix(ALERT).map(str::to_owned))
        {
            // The peer's alert reaches us as text: tokio-rustls turns a
            // received alert into an io::Error carrying its message only.
            if CERTIFICATE_ALERTS.contains(&alert.as_str()) {
                return Some(format!(
                    "the coordinator refused this worker's client certificate ({alert}): \
                     give --tls-cert/--tls-key a certificate signed by the CA it trusts"
                ));
            }
        }
        next = e.source();
    }
    None
}

/// How rustls words an alert it received (`rustls::Error::AlertReceived`).
const ALERT: &str = "received fatal alert: ";

/// The alerts a TLS server sends for a client certificate it rejects
/// (RFC 8446 §6.2), as rustls names them.
const CERTIFICATE_ALERTS: [&str; 7] = [
    "BadCertificate",
    "UnknownCA",
    "CertificateRequired",
    "CertificateExpired",
    "CertificateRevoked",
    "CertificateUnknown",
    "UnsupportedCertificate",
];
