//! Harness for the end-to-end tests in `tests/tests/`: real coordinators and
//! workers, in-process (their libraries' `run` on loopback sockets bound to
//! port 0) or as child processes (for SIGKILL), driven over real HTTP and gRPC.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use farm_coordinator::{Config, Listeners};
use farm_core::output::exr::{self, ExrMetadata};
use farm_core::render::{ImageJob, render_image};
use farm_core::scene::{Scene, SceneDesc, content_hash};
use farm_core::{IntegratorKind, RenderSettings};
use serde_json::{Value, json};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub mod chaos;
pub mod fleet;

/// The registration a hand-driven test worker sends: one thread, version
/// "test", this build's renderer (the tests that drive the protocol
/// themselves use it).
pub fn hand_worker(name: &str) -> farm_proto::v1::RegisterRequest {
    farm_proto::v1::RegisterRequest {
        name: name.into(),
        threads: 1,
        version: "test".into(),
        renderer: farm_core::RENDERER.into(),
    }
}

/// Registers a hand-driven worker named `name` over a plain channel — the
/// real protocol over a real socket — and returns its worker id.
pub async fn register_by_hand(
    client: &mut farm_proto::FarmClient<tonic::transport::Channel>,
    name: &str,
) -> Result<String> {
    Ok(client
        .register(hand_worker(name))
        .await?
        .into_inner()
        .worker_id)
}

/// Generous: the machine has two cores shared with other builds.
pub const JOB_TIMEOUT: Duration = Duration::from_secs(180);

/// A coordinator running inside the test process.
pub struct InProcessCoordinator {
    /// Base URL of the REST API, e.g. `http://127.0.0.1:41234`.
    pub http: String,
    /// gRPC URL for workers.
    pub grpc: String,
    /// Its data directory.
    pub data_dir: PathBuf,
    /// Completes `run`'s shutdown future.
    stop: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<Result<(), farm_coordinator::CoordinatorError>>>,
    /// Keeps a temporary data directory alive.
    _dir: Option<tempfile::TempDir>,
}

impl InProcessCoordinator {
    /// Starts a coordinator on a fresh temporary data directory; `tweak`
    /// adjusts its configuration (lease timeouts, limits, local workers).
    pub async fn start(tweak: impl FnOnce(&mut Config)) -> Result<Self> {
        let dir = tempfile::tempdir()?;
        let mut c = Self::start_in(dir.path(), tweak).await?;
        c._dir = Some(dir);
        Ok(c)
    }

    pub async fn start_in(data_dir: &Path, tweak: impl FnOnce(&mut Config)) -> Result<Self> {
        let mut config = Config::new(data_dir);
        tweak(&mut config);
        let listeners = Listeners::bind("127.0.0.1:0", "127.0.0.1:0").await?;
        let http = format!("http://{}", listeners.http_addr()?);
        let grpc = format!("http://{}", listeners.grpc_addr()?);
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(farm_coordinator::run(config, listeners, async {
            let _ = stopped.await;
        }));
        let c = Self {
            http,
            grpc,
            data_dir: data_dir.to_path_buf(),
            stop: Some(stop),
            handle: Some(handle),
            _dir: None,
        };
        c.api().wait_healthy().await?;
        Ok(c)
    }

    pub fn api(&self) -> Api {
        Api::new(&self.http)
    }

    /// Shuts down cleanly and waits for it.
    pub async fn stop(mut self) -> Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            h.await??;
        }
        Ok(())
    }
}

/// A worker running inside the test process.
pub struct InProcessWorker {
    stop: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<Result<(), farm_worker::WorkerError>>>,
}

impl InProcessWorker {
    pub fn start(grpc: &str, threads: usize, name: &str) -> Self {
        let mut config = farm_worker::WorkerConfig::new(grpc);
        config.threads = threads;
        config.name = name.to_string();
        config.lease_wait = Duration::from_secs(2);
        config.backoff_cap = Duration::from_millis(500);
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(farm_worker::run(config, async {
            let _ = stopped.await;
        }));
        Self {
            stop: Some(stop),
            handle: Some(handle),
        }
    }

    pub async fn stop(mut self) -> Result<()> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            h.await??;
        }
        Ok(())
    }
}

/// A binary of this package run as a child process (killed on drop).
pub struct ChildProcess {
    pub child: tokio::process::Child,
    /// For the coordinator: the addresses it printed.
    pub http: String,
    pub grpc: String,
}

impl ChildProcess {
    /// Starts the coordinator binary and waits for its listening line.
    pub async fn coordinator(bin: &str, args: &[&str]) -> Result<Self> {
        let mut child = tokio::process::Command::new(bin)
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {bin}"))?;
        let stdout = child.stdout.take().context("no stdout")?;
        let mut lines = BufReader::new(stdout).lines();
        let line = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
            .await
            .context("coordinator did not start within 60 s")??
            .context("coordinator exited before listening")?;
        let field = |name: &str| -> Result<String> {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(name))
                .map(|a| format!("http://{a}"))
                .ok_or_else(|| anyhow!("unexpected line {line:?}"))
        };
        let (http, grpc) = (field("http=")?, field("grpc=")?);
        // Keep draining stdout so the child never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        let p = Self { child, http, grpc };
        Api::new(&p.http).wait_healthy().await?;
        Ok(p)
    }

    /// Starts the worker binary.
    pub fn worker(bin: &str, grpc: &str, threads: usize, name: &str) -> Result<Self> {
        let child = tokio::process::Command::new(bin)
            .args([
                "--coordinator",
                grpc,
                "--threads",
                &threads.to_string(),
                "--name",
                name,
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {bin}"))?;
        Ok(Self {
            child,
            http: String::new(),
            grpc: grpc.to_string(),
        })
    }

    /// SIGKILL, and reap.
    pub async fn kill(mut self) -> Result<()> {
        self.child.kill().await?;
        Ok(())
    }
}

/// A REST client of one coordinator.
#[derive(Clone)]
pub struct Api {
    /// Base URL.
    pub base: String,
    client: reqwest::Client,
}

impl Api {
    pub fn new(base: &str) -> Self {
        Self {
            base: base.to_string(),
            client: reqwest::Client::builder()
                .timeout(Duration::from_secs(60))
                .build()
                .expect("client builds"),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn client(&self) -> &reqwest::Client {
        &self.client
    }

    pub async fn wait_healthy(&self) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Ok(r) = self.client.get(self.url("/healthz")).send().await
                && r.status().is_success()
            {
                return Ok(());
            }
            if Instant::now() > deadline {
                bail!("{} did not become healthy", self.base);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// `POST /api/v1/jobs`, expecting 201.
    /// Submits `render` and returns the new job's id.
    pub async fn submit_render(&self, render: &Render) -> Result<String> {
        let job = self.submit(&render.job_body()).await?;
        job["id"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| anyhow::anyhow!("job without an id: {job}"))
    }

    pub async fn submit(&self, body: &Value) -> Result<Value> {
        let r = self
            .client
            .post(self.url("/api/v1/jobs"))
            .json(body)
            .send()
            .await?;
        let status = r.status();
        let v: Value = r.json().await?;
        if status.as_u16() != 201 {
            bail!("submit returned {status}: {v}");
        }
        Ok(v)
    }

    pub async fn job(&self, id: &str) -> Result<Value> {
        let r = self
            .client
            .get(self.url(&format!("/api/v1/jobs/{id}")))
            .send()
            .await?
            .error_for_status()?;
        Ok(r.json().await?)
    }

    pub async fn workers(&self) -> Result<Value> {
        Ok(self
            .client
            .get(self.url("/api/v1/workers"))
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?)
    }

    /// Waits until `n` workers have registered.
    pub async fn wait_workers(&self, n: usize) -> Result<()> {
        let deadline = Instant::now() + JOB_TIMEOUT;
        while self.workers().await?.as_array().map_or(0, Vec::len) < n {
            if Instant::now() > deadline {
                bail!("{n} workers did not register");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Ok(())
    }

    pub async fn extend(&self, id: &str, body: &Value) -> Result<Value> {
        Ok(self
            .client
            .post(self.url(&format!("/api/v1/jobs/{id}/extend")))
            .json(body)
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?)
    }

    /// Polls until the job is done; fails fast if it failed or was cancelled.
    pub async fn wait_done(&self, id: &str) -> Result<Value> {
        self.wait_for(id, |j| j["state"] == "done").await
    }

    /// Polls the job (riding out a coordinator that is restarting) until `pred`.
    pub async fn wait_for(&self, id: &str, pred: impl Fn(&Value) -> bool) -> Result<Value> {
        let deadline = Instant::now() + JOB_TIMEOUT;
        loop {
            if let Ok(j) = self.job(id).await {
                if pred(&j) {
                    return Ok(j);
                }
                if j["state"] == "failed" || j["state"] == "cancelled" {
                    bail!("job {id} ended as {}: {}", j["state"], j);
                }
            }
            if Instant::now() > deadline {
                bail!("job {id} did not get there within {JOB_TIMEOUT:?}");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    pub async fn exr(&self, id: &str) -> Result<Vec<u8>> {
        Ok(self
            .client
            .get(self.url(&format!("/api/v1/jobs/{id}/image.exr")))
            .send()
            .await?
            .error_for_status()?
            .bytes()
            .await?
            .to_vec())
    }

    /// A Prometheus counter's value (0 when absent).
    pub async fn metric(&self, name: &str) -> Result<f64> {
        let text = self
            .client
            .get(self.url("/metrics"))
            .send()
            .await?
            .text()
            .await?;
        Ok(text
            .lines()
            .filter(|l| l.starts_with(name) && !l.starts_with('#'))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum())
    }
}

/// What a test renders: the request body of a job and the same settings for
/// the local renderer.
#[derive(Clone, Debug)]
pub struct Render {
    pub scene: &'static str,
    pub width: u32,
    pub height: u32,
    pub spp: u32,
    pub pass_spp: u32,
    pub tile_size: u32,
    pub max_depth: u32,
    pub seed: u64,
}

impl Render {
    /// A small cornell-box render: seconds, not minutes, on two cores.
    pub fn small() -> Self {
        Self {
            scene: "cornell-box",
            width: 32,
            height: 32,
            spp: 32,
            pass_spp: 8,
            tile_size: 16,
            max_depth: 6,
            seed: 7,
        }
    }

    pub fn job_body(&self) -> Value {
        json!({
            "scene": self.scene,
            "width": self.width,
            "height": self.height,
            "spp": self.spp,
            "pass_spp": self.pass_spp,
            "tile_size": self.tile_size,
            "max_depth": self.max_depth,
            "seed": self.seed,
            "integrator": "path",
        })
    }

    pub fn settings(&self) -> RenderSettings {
        let mut s = RenderSettings::new(self.width, self.height);
        s.max_depth = self.max_depth;
        s.seed = self.seed;
        s.integrator = IntegratorKind::Path;
        s
    }

    /// The EXR the local renderer (core alone, no farm) produces for these
    /// settings, encoded with the metadata the coordinator writes.
    pub async fn local_exr(&self) -> Result<Vec<u8>> {
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let desc = SceneDesc::builtin(me.scene).context("builtin scene")?;
            let hash = content_hash(&desc.to_json());
            let scene = Scene::build(&desc)?;
            let settings = me.settings();
            let job = ImageJob {
                spp: me.spp,
                pass_spp: me.pass_spp,
                tile_size: me.tile_size,
            };
            // Its own small pool, so it does not take every core from the
            // farm under test in a parallel test.
            let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build()?;
            let (sums, _) = pool.install(|| render_image(&scene, &settings, &job, &|_, _| {}));
            let meta = ExrMetadata {
                spp: me.spp,
                seed: me.seed,
                integrator: settings.integrator.name().to_string(),
                max_depth: me.max_depth,
                scene_hash: hash,
                renderers: vec![farm_core::RENDERER.to_string()],
            };
            Ok(exr::encode(&sums, &meta)?)
        })
        .await?
    }
}

/// Asserts two EXR files hold the same pixels (beauty, variance, sample
/// counts), bit for bit, and the same render metadata.
pub fn assert_same_image(farm: &[u8], local: &[u8]) -> Result<()> {
    let a = exr::decode(farm)?;
    let b = exr::decode(local)?;
    if (a.width, a.height) != (b.width, b.height) {
        bail!(
            "sizes differ: {}x{} vs {}x{}",
            a.width,
            a.height,
            b.width,
            b.height
        );
    }
    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
    if let Some(i) = bits(&a.rgb)
        .iter()
        .zip(bits(&b.rgb))
        .position(|(x, y)| *x != y)
    {
        bail!(
            "pixel data differ first at channel value {i}: {} vs {}",
            a.rgb[i],
            b.rgb[i]
        );
    }
    if a.samples != b.samples {
        bail!("sample counts differ");
    }
    if a.variance.as_deref().map(bits) != b.variance.as_deref().map(bits) {
        bail!("variance layers differ");
    }
    // Not the raw bytes: the exr crate keeps custom header attributes in a
    // HashMap, so their order in the file varies between encodes.
    if a.attributes != b.attributes {
        bail!("metadata differ: {:?} vs {:?}", a.attributes, b.attributes);
    }
    Ok(())
}

impl Api {
    /// A client that presents `token` as `Authorization: Bearer` on every request.
    pub fn with_token(base: &str, token: &str) -> Self {
        let mut headers = reqwest::header::HeaderMap::new();
        let value = reqwest::header::HeaderValue::from_str(&format!("Bearer {token}"))
            .expect("test tokens are header-safe");
        headers.insert(reqwest::header::AUTHORIZATION, value);
        Self {
            base: base.to_string(),
            client: reqwest::Client::builder()
                .timeout(Duration::from_secs(60))
                .default_headers(headers)
                .build()
                .expect("client builds"),
        }
    }

    /// The `/metrics` text as served.
    pub async fn metrics_text(&self) -> Result<String> {
        let r = self.client.get(self.url("/metrics")).send().await?;
        let status = r.status();
        let text = r.text().await?;
        if !status.is_success() {
            bail!("/metrics returned {status}: {text}");
        }
        Ok(text)
    }
}

/// The value of the sample `series` (metric name with its labels exactly as
/// the exporter prints them, e.g. `farm_jobs{state="done"}`) in a Prometheus
/// text page; `None` when absent.
pub fn metric_value(text: &str, series: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let (name, value) = l.rsplit_once(' ')?;
        (name == series).then(|| value.parse().ok())?
    })
}

impl InProcessWorker {
    /// Starts a worker with a configuration adjusted by `tweak` (token,
    /// message size) on top of [`start`](Self::start)'s test settings.
    pub fn start_with(
        grpc: &str,
        threads: usize,
        name: &str,
        tweak: impl FnOnce(&mut farm_worker::WorkerConfig),
    ) -> Self {
        let mut config = farm_worker::WorkerConfig::new(grpc);
        config.threads = threads;
        config.name = name.to_string();
        config.lease_wait = Duration::from_secs(2);
        config.backoff_cap = Duration::from_millis(500);
        tweak(&mut config);
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(farm_worker::run(config, async {
            let _ = stopped.await;
        }));
        Self {
            stop: Some(stop),
            handle: Some(handle),
        }
    }

    /// Waits for the worker to end by itself (e.g. refused credentials).
    pub async fn join(mut self) -> Result<Result<(), farm_worker::WorkerError>> {
        let h = self.handle.take().context("already joined")?;
        Ok(h.await?)
    }
}
