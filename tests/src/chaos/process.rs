//! The farm's real processes as the bench runs them: a coordinator it can
//! SIGKILL and restart on the same data directory and ports, and workers it
//! can SIGKILL, SIGSTOP/SIGCONT and SIGTERM.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

use crate::Api;

/// The environment variable that makes the `chaos` binary act as the
/// coordinator or a worker (see `tests/src/bin/chaos.rs`).
pub const ROLE_ENV: &str = "FARM_CHAOS_ROLE";

/// How to start one of the farm's binaries.
#[derive(Clone, Debug)]
pub struct Program {
    /// The executable.
    pub path: PathBuf,
    /// `Some(role)`: the bench's own executable, told by [`ROLE_ENV`] which
    /// binary to be; `None`: a real coordinator or worker binary.
    pub role: Option<&'static str>,
}

impl Program {
    fn command(&self, log: &Path) -> Result<Command> {
        let mut c = Command::new(&self.path);
        if let Some(role) = self.role {
            c.env(ROLE_ENV, role);
        }
        // Warnings (retries, expired leases) go to the schedule's log, which
        // is kept when the schedule fails.
        let log = File::options()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("opening {}", log.display()))?;
        c.env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stderr(log)
            .kill_on_drop(true);
        Ok(c)
    }
}

/// A signal the bench sends by pid.
#[derive(Clone, Copy, Debug)]
pub enum Signal {
    Stop,
    Cont,
    Term,
}

/// Sends `signal` to `pid` (with kill(1): no unsafe code for three signals).
pub async fn signal(pid: u32, signal: Signal) -> Result<()> {
    let name = match signal {
        Signal::Stop => "-STOP",
        Signal::Cont => "-CONT",
        Signal::Term => "-TERM",
    };
    let status = Command::new("kill")
        .args([name, &pid.to_string()])
        .status()
        .await?;
    if !status.success() {
        bail!("kill {name} {pid} failed: {status}");
    }
    Ok(())
}

/// The coordinator process of one schedule.
pub struct Coordinator {
    program: Program,
    /// The store, kept across restarts.
    data_dir: PathBuf,
    /// Its stderr.
    log: PathBuf,
    /// `--lease-timeout-ms`.
    lease_timeout_ms: u64,
    /// The running process; `None` while killed.
    child: Option<Child>,
    /// REST address, the same across restarts.
    pub http: String,
    /// gRPC `host:port`, the same across restarts (the proxy's target).
    pub grpc: String,
}

impl Coordinator {
    /// Starts a coordinator on fresh ports.
    pub async fn start(
        program: Program,
        data_dir: &Path,
        log: &Path,
        lease_timeout_ms: u64,
    ) -> Result<Self> {
        let mut c = Self {
            program,
            data_dir: data_dir.to_path_buf(),
            log: log.to_path_buf(),
            lease_timeout_ms,
            child: None,
            http: "127.0.0.1:0".into(),
            grpc: "127.0.0.1:0".into(),
        };
        c.spawn().await?;
        Ok(c)
    }

    pub fn api(&self) -> Api {
        Api::new(&format!("http://{}", self.http))
    }

    /// SIGKILL, and reap.
    pub async fn kill(&mut self) -> Result<()> {
        if let Some(mut child) = self.child.take() {
            child.kill().await?;
        }
        Ok(())
    }

    /// Starts it again on the same data directory and ports. A port just
    /// freed by the kill is normally free at once (tokio binds with
    /// SO_REUSEADDR); a few retries cover the rare case where it is not.
    pub async fn restart(&mut self) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            match self.spawn().await {
                Ok(()) => return Ok(()),
                Err(e) if Instant::now() < deadline => {
                    note(&self.log, &format!("restart failed, retrying: {e:#}"));
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
                Err(e) => return Err(e),
            }
        }
    }

    async fn spawn(&mut self) -> Result<()> {
        let mut child = self
            .program
            .command(&self.log)?
            .args([
                "--http",
                &self.http,
                "--grpc",
                &self.grpc,
                "--data-dir",
                self.data_dir.to_str().context("data dir is not UTF-8")?,
                "--lease-timeout-ms",
                &self.lease_timeout_ms.to_string(),
            ])
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", self.program.path.display()))?;
        let stdout = child.stdout.take().context("no stdout")?;
        let mut lines = BufReader::new(stdout).lines();
        let line = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
            .await
            .context("the coordinator did not listen within 60 s")??
            .ok_or_else(|| anyhow!("the coordinator exited before listening"))?;
        let field = |name: &str| -> Result<String> {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(name))
                .map(str::to_string)
                .ok_or_else(|| anyhow!("unexpected line {line:?}"))
        };
        self.http = field("http=")?;
        self.grpc = field("grpc=")?;
        // Keep draining stdout so the child never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        self.child = Some(child);
        self.api().wait_healthy().await
    }

    /// Whether it exited by itself (a crash the bench did not cause).
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.as_mut()?.try_wait().ok().flatten()
    }
}

/// Appends a line of the bench's own to a schedule's log.
pub fn note(log: &Path, line: &str) {
    use std::io::Write;
    if let Ok(mut f) = File::options().append(true).create(true).open(log) {
        let _ = writeln!(f, "chaos: {line}");
    }
}

/// A worker process.
pub struct Worker {
    pub child: Child,
    /// Its `--name`, for the log.
    pub name: String,
}

impl Worker {
    /// Starts a one-thread worker of the coordinator at `grpc_url`.
    pub fn start(program: &Program, grpc_url: &str, name: &str, log: &Path) -> Result<Self> {
        let child = program
            .command(log)?
            .args(["--coordinator", grpc_url, "--threads", "1", "--name", name])
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", program.path.display()))?;
        Ok(Self {
            child,
            name: name.to_string(),
        })
    }

    pub fn pid(&self) -> Result<u32> {
        self.child.id().context("the worker has exited")
    }

    /// Whether it exited, and how.
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }
}
