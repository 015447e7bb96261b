//! TLS end to end with certificates generated for each test (rcgen): HTTPS
//! for users, gRPC over TLS with client certificates for workers (mTLS).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use farm_coordinator::{Config, Listeners, TenantTokens, TlsFiles, Token};
use farm_proto::{FarmClient, v1};
use farm_tests::{InProcessWorker, Render, assert_same_image, hand_worker};
use farm_worker::connection::WorkerTls;
use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, ServerName};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

const TENANT: &str = "studio-token-0123456789";
const WORKERS: &str = "worker-token-0123456789";

/// A CA, a server certificate for 127.0.0.1, a worker certificate from the
/// same CA and one from a CA the coordinator does not trust (that CA too);
/// as PEM files.
struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn new() -> Result<Pki> {
        let dir = tempfile::tempdir()?;
        let ca = authority("farm test CA")?;
        let rogue = authority("somebody else's CA")?;
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text);
        write("ca.pem", &ca.pem())?;
        write("rogue-ca.pem", &rogue.pem())?;
        let (cert, key) = leaf(&ca, "127.0.0.1", ExtendedKeyUsagePurpose::ServerAuth)?;
        write("server.pem", &cert)?;
        write("server.key", &key)?;
        let (cert, key) = leaf(&ca, "worker-1", ExtendedKeyUsagePurpose::ClientAuth)?;
        write("worker.pem", &cert)?;
        write("worker.key", &key)?;
        let (cert, key) = leaf(&rogue, "worker-2", ExtendedKeyUsagePurpose::ClientAuth)?;
        write("rogue.pem", &cert)?;
        write("rogue.key", &key)?;
        Ok(Pki { dir })
    }
}

fn authority(name: &str) -> Result<CertifiedIssuer<'static, KeyPair>> {
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    params.distinguished_name.push(DnType::CommonName, name);
    Ok(CertifiedIssuer::self_signed(params, KeyPair::generate()?)?)
}

fn leaf(
    ca: &CertifiedIssuer<'static, KeyPair>,
    name: &str,
    usage: ExtendedKeyUsagePurpose,
) -> Result<(String, String)> {
    let key = KeyPair::generate()?;
    let mut params = CertificateParams::new(vec![name.to_string()])?;
    params.distinguished_name.push(DnType::CommonName, name);
    params.extended_key_usages = vec![usage];
    let cert = params.signed_by(&key, ca)?;
    Ok((cert.pem(), key.serialize_pem()))
}

/// A coordinator serving TLS, started with the library's `run`.
struct TlsFarm {
    /// `127.0.0.1:port` of HTTPS and of gRPC.
    http: String,
    grpc: String,
    stop: Option<oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<Result<(), farm_coordinator::CoordinatorError>>,
    _data: tempfile::TempDir,
}

impl TlsFarm {
    async fn start(pki: &Pki, client_ca: bool) -> Result<TlsFarm> {
        let data = tempfile::tempdir()?;
        let mut config = Config::new(data.path());
        config.access.tenants = TenantTokens::parse(&format!("studio:{TENANT}"))?;
        config.access.worker_token = Some(Token::new(WORKERS)?);
        config.tls = Some(TlsFiles {
            cert: pki.path("server.pem"),
            key: pki.path("server.key"),
            client_ca: client_ca.then(|| pki.path("ca.pem")),
        });
        let listeners = Listeners::bind("127.0.0.1:0", "127.0.0.1:0").await?;
        let http = listeners.http_addr()?.to_string();
        let grpc = listeners.grpc_addr()?.to_string();
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(farm_coordinator::run(config, listeners, async {
            let _ = stopped.await;
        }));
        let farm = TlsFarm {
            http,
            grpc,
            stop: Some(stop),
            handle,
            _data: data,
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        while https(&farm.http, &pki.path("ca.pem"), "GET", "/healthz", None)
            .await
            .is_err()
        {
            ensure!(
                Instant::now() < deadline,
                "the TLS coordinator did not come up"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Ok(farm)
    }

    async fn stop(mut self) -> Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.handle.await??;
        Ok(())
    }
}

/// One HTTP/1.1 request over TLS, trusting only `ca`; (status, body).
async fn https(
    addr: &str,
    ca: &Path,
    method: &str,
    path: &str,
    body: Option<&Value>,
) -> Result<(u16, Vec<u8>)> {
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_file_iter(ca)? {
        roots.add(cert?)?;
    }
    let mut config = rustls::ClientConfig::builder()
        .with_root_certificates(roots)
        .with_no_client_auth();
    // Offer what curl and browsers offer; the server must pick HTTP/1.1.
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(addr).await?;
    let host = addr.split(':').next().context("host")?.to_string();
    let mut tls = connector.connect(ServerName::try_from(host)?, tcp).await?;
    ensure!(
        tls.get_ref().1.alpn_protocol() == Some(b"http/1.1"),
        "the server did not choose HTTP/1.1"
    );
    let body = body
        .map(serde_json::to_vec)
        .transpose()?
        .unwrap_or_default();
    let head = format!(
        "{method} {path} HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {TENANT}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    tls.write_all(head.as_bytes()).await?;
    tls.write_all(&body).await?;
    let mut answer = Vec::new();
    // A peer may close without close_notify; what arrived is the answer.
    if let Err(e) = tls.read_to_end(&mut answer).await
        && answer.is_empty()
    {
        return Err(e.into());
    }
    let split = answer
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .context("no end of headers")?;
    let status_line = String::from_utf8_lossy(&answer[..split]).to_string();
    let status = status_line
        .split_whitespace()
        .nth(1)
        .context("status")?
        .parse()?;
    Ok((status, answer[split + 4..].to_vec()))
}

async fn json(
    farm: &TlsFarm,
    pki: &Pki,
    method: &str,
    path: &str,
    body: Option<&Value>,
) -> Result<(u16, Value)> {
    let (status, bytes) = https(&farm.http, &pki.path("ca.pem"), method, path, body).await?;
    Ok((status, serde_json::from_slice(&bytes)?))
}

fn worker_tls(pki: &Pki, cert: Option<&str>) -> WorkerTls {
    WorkerTls {
        ca: pki.path("ca.pem"),
        identity: cert.map(|c| (pki.path(&format!("{c}.pem")), pki.path(&format!("{c}.key")))),
        domain: None,
    }
}

#[tokio::test]
async fn a_job_renders_over_tls_with_worker_client_certificates_and_the_same_bits() -> Result<()> {
    let pki = Pki::new()?;
    let farm = TlsFarm::start(&pki, true).await?;
    let render = Render::small();
    let (status, job) = json(
        &farm,
        &pki,
        "POST",
        "/api/v1/jobs",
        Some(&render.job_body()),
    )
    .await?;
    ensure!(status == 201, "submit over HTTPS: {status} {job}");
    let id = job["id"].as_str().context("id")?.to_string();
    let worker =
        InProcessWorker::start_with(&format!("https://{}", farm.grpc), 2, "tls-worker", |c| {
            c.token = Some(WORKERS.into());
            c.tls = Some(worker_tls(&pki, Some("worker")));
        });
    let deadline = Instant::now() + farm_tests::JOB_TIMEOUT;
    loop {
        let (_, job) = json(&farm, &pki, "GET", &format!("/api/v1/jobs/{id}"), None).await?;
        if job["state"] == "done" {
            break;
        }
        ensure!(job["state"] != "failed", "{job}");
        ensure!(Instant::now() < deadline, "the job did not finish over TLS");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (status, exr) = https(
        &farm.http,
        &pki.path("ca.pem"),
        "GET",
        &format!("/api/v1/jobs/{id}/image.exr"),
        None,
    )
    .await?;
    ensure!(status == 200);
    assert_same_image(&exr, &render.local_exr().await?)?;
    worker.stop().await?;
    farm.stop().await
}

/// Runs a worker until it stops by itself; its error.
async fn worker_error(farm: &TlsFarm, tls: WorkerTls) -> Result<String> {
    let mut config = farm_worker::WorkerConfig::new(format!("https://{}", farm.grpc));
    config.token = Some(WORKERS.into());
    config.threads = 1;
    config.tls = Some(tls);
    let outcome = tokio::time::timeout(
        Duration::from_secs(60),
        farm_worker::run(config, std::future::pending()),
    )
    .await
    .context("the worker kept retrying instead of stopping")?;
    match outcome {
        Ok(()) => bail!("the worker stopped without an error"),
        Err(e) => Ok(e.to_string()),
    }
}

#[tokio::test]
async fn a_worker_whose_certificates_cannot_work_stops_with_what_to_fix() -> Result<()> {
    let pki = Pki::new()?;
    let farm = TlsFarm::start(&pki, true).await?;
    // It trusts the wrong CA: the coordinator's certificate is refused.
    let mut wrong_ca = worker_tls(&pki, Some("worker"));
    wrong_ca.ca = pki.path("rogue-ca.pem");
    let error = worker_error(&farm, wrong_ca).await?;
    ensure!(error.contains("--tls-ca"), "{error}");
    // The certificate is for another name than the one it dials.
    let mut wrong_name = worker_tls(&pki, Some("worker"));
    wrong_name.domain = Some("coordinator.example".into());
    let error = worker_error(&farm, wrong_name).await?;
    ensure!(error.contains("--tls-domain"), "{error}");
    // Its own certificate is from a CA the coordinator does not trust.
    let error = worker_error(&farm, worker_tls(&pki, Some("rogue"))).await?;
    ensure!(error.contains("client certificate"), "{error}");
    // Nobody got registered.
    let (_, workers) = json(&farm, &pki, "GET", "/api/v1/workers", None).await?;
    assert_eq!(workers, serde_json::json!([]));
    farm.stop().await
}

async fn register_over_tls(farm: &TlsFarm, tls: ClientTlsConfig) -> Result<String> {
    let channel = Endpoint::from_shared(format!("https://{}", farm.grpc))?
        .tls_config(tls)?
        .connect()
        .await?;
    let mut request = tonic::Request::new(hand_worker("probe"));
    request
        .metadata_mut()
        .insert("authorization", format!("Bearer {WORKERS}").parse()?);
    Ok(FarmClient::new(channel)
        .register(request)
        .await?
        .into_inner()
        .worker_id)
}

#[tokio::test]
async fn workers_without_a_certificate_from_the_farms_ca_are_refused() -> Result<()> {
    let pki = Pki::new()?;
    let farm = TlsFarm::start(&pki, true).await?;
    let read = |name: &str| std::fs::read(pki.path(name)).unwrap();
    let trusting = || ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read("ca.pem")));
    // No client certificate at all, then one signed by another CA.
    assert!(register_over_tls(&farm, trusting()).await.is_err());
    let rogue = trusting().identity(Identity::from_pem(read("rogue.pem"), read("rogue.key")));
    assert!(register_over_tls(&farm, rogue).await.is_err());
    // Plaintext gRPC to the TLS port gets nowhere either.
    let mut plain = FarmClient::connect(format!("http://{}", farm.grpc)).await?;
    assert!(
        plain
            .register(v1::RegisterRequest::default())
            .await
            .is_err()
    );
    // Nobody got registered; the farm's own certificate works.
    let (_, workers) = json(&farm, &pki, "GET", "/api/v1/workers", None).await?;
    assert_eq!(workers, serde_json::json!([]));
    let ok = trusting().identity(Identity::from_pem(read("worker.pem"), read("worker.key")));
    assert!(!register_over_tls(&farm, ok).await?.is_empty());
    farm.stop().await
}

#[tokio::test]
async fn without_a_client_ca_a_worker_needs_only_the_servers_ca_and_the_token() -> Result<()> {
    let pki = Pki::new()?;
    let farm = TlsFarm::start(&pki, false).await?;
    let ca = Certificate::from_pem(std::fs::read(pki.path("ca.pem"))?);
    assert!(
        !register_over_tls(&farm, ClientTlsConfig::new().ca_certificate(ca))
            .await?
            .is_empty()
    );
    // Plain HTTP to the HTTPS port is not served.
    let plain = reqwest::Client::new()
        .get(format!("http://{}/healthz", farm.http))
        .timeout(Duration::from_secs(10))
        .send()
        .await;
    assert!(plain.is_err() || !plain.unwrap().status().is_success());
    farm.stop().await
}

#[tokio::test]
async fn unreadable_or_mismatched_certificates_stop_the_coordinator_with_the_file_named()
-> Result<()> {
    let pki = Pki::new()?;
    for (cert, key, expect) in [
        ("missing.pem", "server.key", "missing.pem"),
        ("server.key", "server.key", "holds no PEM certificate"),
        ("server.pem", "server.pem", "holds no PEM private key"),
        (
            "worker.pem",
            "server.key",
            "do not make a TLS configuration",
        ),
    ] {
        let data = tempfile::tempdir()?;
        let mut config = Config::new(data.path());
        config.tls = Some(TlsFiles {
            cert: pki.path(cert),
            key: pki.path(key),
            client_ca: None,
        });
        let listeners = Listeners::bind("127.0.0.1:0", "127.0.0.1:0").await?;
        let Err(e) = farm_coordinator::run(config, listeners, std::future::pending()).await else {
            bail!("{cert}/{key}: the coordinator started");
        };
        assert!(e.to_string().contains(expect), "{cert}/{key}: {e}");
    }
    Ok(())
}
