//! TLS for both servers: the REST API through a rustls listener for axum,
//! gRPC through tonic's rustls, optionally asking workers for a client
//! certificate signed by a given CA (mutual TLS).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use thiserror::Error;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;

/// Certificate files of a coordinator that serves TLS.
#[derive(Clone, Debug)]
pub struct TlsFiles {
    /// PEM certificate chain of the coordinator, leaf first.
    pub cert: PathBuf,
    /// PEM private key of that certificate.
    pub key: PathBuf,
    /// PEM CA certificate(s) workers' client certificates must chain to;
    /// `None`: workers need no certificate (the worker token still applies).
    pub client_ca: Option<PathBuf>,
}

#[derive(Debug, Error)]
pub enum TlsError {
    #[error("cannot read {path}: {message}")]
    File { path: String, message: String },
    #[error("{path} holds no PEM certificate")]
    NoCertificate { path: String },
    #[error("{path} holds no PEM private key (PKCS#8, PKCS#1 or SEC1)")]
    NoKey { path: String },
    #[error("the certificate and key do not make a TLS configuration: {0}")]
    Config(String),
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|e| TlsError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// The PEM texts of the files, read and checked once at start-up so a bad
/// file stops the coordinator with its name rather than failing handshakes.
#[derive(Clone)]
pub struct TlsMaterial {
    /// Certificate chain, PEM.
    cert_pem: Vec<u8>,
    /// Private key, PEM.
    key_pem: Vec<u8>,
    /// Client CA for workers, PEM.
    client_ca_pem: Option<Vec<u8>>,
}

impl TlsMaterial {
    pub fn load(files: &TlsFiles) -> Result<TlsMaterial, TlsError> {
        let m = TlsMaterial {
            cert_pem: read(&files.cert)?,
            key_pem: read(&files.key)?,
            client_ca_pem: files.client_ca.as_deref().map(read).transpose()?,
        };
        let certs = m.certificates(&files.cert)?;
        let key = PrivateKeyDer::from_pem_slice(&m.key_pem).map_err(|_| TlsError::NoKey {
            path: files.key.display().to_string(),
        })?;
        if let (Some(pem), Some(path)) = (&m.client_ca_pem, &files.client_ca)
            && CertificateDer::pem_slice_iter(pem).next().is_none()
        {
            return Err(TlsError::NoCertificate {
                path: path.display().to_string(),
            });
        }
        // Build once to report a key that does not match its certificate.
        server_config(certs, key)?;
        Ok(m)
    }

    fn certificates(&self, path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
        let certs: Vec<_> = CertificateDer::pem_slice_iter(&self.cert_pem)
            .filter_map(Result::ok)
            .collect();
        if certs.is_empty() {
            return Err(TlsError::NoCertificate {
                path: path.display().to_string(),
            });
        }
        Ok(certs)
    }

    /// The acceptor of the REST listener (no client certificates: users
    /// authenticate with bearer tokens).
    pub fn http_acceptor(&self) -> Result<TlsAcceptor, TlsError> {
        let certs = self.certificates(Path::new("the certificate file"))?;
        let key = PrivateKeyDer::from_pem_slice(&self.key_pem).map_err(|_| TlsError::NoKey {
            path: "the key file".into(),
        })?;
        let mut config = server_config(certs, key)?;
        // The REST server speaks HTTP/1.1 only (axum without `http2`): a
        // client offering h2 as well must be told to use HTTP/1.1.
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(TlsAcceptor::from(Arc::new(config)))
    }

    /// tonic's TLS configuration of the gRPC server.
    pub fn grpc_config(&self) -> tonic::transport::ServerTlsConfig {
        let identity = tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem);
        let config = tonic::transport::ServerTlsConfig::new().identity(identity);
        match &self.client_ca_pem {
            Some(ca) => config.client_ca_root(tonic::transport::Certificate::from_pem(ca)),
            None => config,
        }
    }
}

fn server_config(
    certs: Vec<CertificateDer<'static>>,
    key: PrivateKeyDer<'static>,
) -> Result<rustls::ServerConfig, TlsError> {
    // The process default provider: ring, the only one this workspace builds.
    rustls::ServerConfig::builder()
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| TlsError::Config(e.to_string()))
}

/// Longest a client may take to finish its TLS handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// An axum listener that hands out connections after their TLS handshake.
/// Handshakes run in their own tasks, so a slow or silent client delays
/// nobody else's connection.
pub struct TlsListener {
    /// Connections whose handshake completed.
    ready: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    /// The TCP address (for logs).
    local: SocketAddr,
    /// The accept loop; stopped with the listener.
    accept_loop: tokio::task::JoinHandle<()>,
}

impl TlsListener {
    pub fn new(tcp: TcpListener, acceptor: TlsAcceptor) -> std::io::Result<TlsListener> {
        let local = tcp.local_addr()?;
        let (tx, ready) = mpsc::channel(64);
        let accept_loop = tokio::spawn(async move {
            loop {
                let (stream, peer) = match tcp.accept().await {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of file descriptors and the like: wait, retry.
                        tracing::warn!(error = %e, "accept failed");
                        tokio::time::sleep(Duration::from_millis(100)).await;
                        continue;
                    }
                };
                let (acceptor, tx) = (acceptor.clone(), tx.clone());
                tokio::spawn(async move {
                    match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(stream)).await {
                        Ok(Ok(tls)) => {
                            let _ = tx.send((tls, peer)).await;
                        }
                        Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                        Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                    }
                });
            }
        });
        Ok(TlsListener {
            ready,
            local,
            accept_loop,
        })
    }
}

impl Drop for TlsListener {
    fn drop(&mut self) {
        self.accept_loop.abort();
    }
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.ready.recv().await {
            Some(c) => c,
            // The accept loop only ends when the listener is dropped.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> std::io::Result<Self::Addr> {
        Ok(self.local)
    }
}
