//! The coordinator under measurement: a real process, started by the
//! simulator (its own executable in the coordinator role, or another
//! binary) or already running elsewhere, and its CPU time and memory read
//! from `/proc`.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

use crate::Api;

/// The environment variable that makes the `fleet` binary act as the
/// coordinator (see `tests/src/bin/fleet.rs`).
pub const ROLE_ENV: &str = "FARM_FLEET_ROLE";

/// Which coordinator to measure.
#[derive(Clone, Debug)]
pub enum Target {
    /// Start one on fresh loopback ports and a temporary store.
    Spawn(Launch),
    /// Use a running one. Its CPU and memory are reported only when its
    /// pid is given.
    Connect {
        http: String,
        grpc: String,
        pid: Option<u32>,
    },
}

/// How to start a coordinator process.
#[derive(Clone, Debug)]
pub struct Launch {
    /// The executable.
    pub program: PathBuf,
    /// `Some(role)`: the simulator's own executable, told by [`ROLE_ENV`]
    /// to be the coordinator; `None`: a coordinator binary.
    pub role: Option<&'static str>,
    /// Further coordinator flags (`--audit-fraction 0`, …).
    pub args: Vec<String>,
    /// Run it under `taskset -c CPUS` (e.g. `0`), so that it and the
    /// simulator do not compete for the same core.
    pub cpus: Option<String>,
    /// Where its temporary store goes (default: the system's temporary
    /// directory); e.g. `/dev/shm`, to take the disk out of the measurement.
    pub store_in: Option<PathBuf>,
}

/// A coordinator the simulator talks to; a spawned one is killed on drop.
pub struct Coordinator {
    /// Base URL of the REST API.
    pub http: String,
    /// gRPC URL for workers.
    pub grpc: String,
    /// Its process, when known.
    pub pid: Option<u32>,
    _child: Option<Child>,
    _dir: Option<tempfile::TempDir>,
}

impl Coordinator {
    pub async fn start(target: &Target) -> Result<Self> {
        match target {
            Target::Spawn(launch) => Self::spawn(launch).await,
            Target::Connect { http, grpc, pid } => {
                let c = Self {
                    http: http.clone(),
                    grpc: grpc.clone(),
                    pid: *pid,
                    _child: None,
                    _dir: None,
                };
                c.api().wait_healthy().await?;
                Ok(c)
            }
        }
    }

    pub fn api(&self) -> Api {
        Api::new(&self.http)
    }

    async fn spawn(launch: &Launch) -> Result<Self> {
        let dir = match &launch.store_in {
            Some(parent) => tempfile::tempdir_in(parent)?,
            None => tempfile::tempdir()?,
        };
        let data = dir.path().join("store");
        let data = data.to_str().context("temporary directory is not UTF-8")?;
        let mut command = match &launch.cpus {
            // taskset execs the program: the pid stays the coordinator's.
            Some(cpus) => {
                let mut c = Command::new("taskset");
                c.args(["-c", cpus]).arg(&launch.program);
                c
            }
            None => Command::new(&launch.program),
        };
        if let Some(role) = launch.role {
            command.env(ROLE_ENV, role);
        }
        let log = std::fs::File::create(dir.path().join("coordinator.log"))?;
        let mut child = command
            .args([
                "--http",
                "127.0.0.1:0",
                "--grpc",
                "127.0.0.1:0",
                "--data-dir",
                data,
            ])
            .args(&launch.args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting {}", launch.program.display()))?;
        let pid = child.id();
        let stdout = child.stdout.take().context("no stdout")?;
        let mut lines = BufReader::new(stdout).lines();
        let line = tokio::time::timeout(Duration::from_secs(60), lines.next_line())
            .await
            .context("the coordinator did not listen within 60 s")??;
        let Some(line) = line else {
            let log = std::fs::read_to_string(dir.path().join("coordinator.log"))?;
            bail!("the coordinator exited before listening: {log}");
        };
        let field = |name: &str| -> Result<String> {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(name))
                .map(|a| format!("http://{a}"))
                .ok_or_else(|| anyhow!("unexpected line {line:?}"))
        };
        let (http, grpc) = (field("http=")?, field("grpc=")?);
        // Keep draining stdout so the child never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        let c = Self {
            http,
            grpc,
            pid,
            _child: Some(child),
            _dir: Some(dir),
        };
        c.api().wait_healthy().await?;
        Ok(c)
    }

    /// Its CPU time and memory now; `None` without a pid.
    pub fn usage(&self) -> Option<Usage> {
        Usage::of(&Path::new("/proc").join(self.pid?.to_string())).ok()
    }
}

/// A process's CPU time so far and its memory, from `/proc/<pid>/stat` and
/// `/proc/<pid>/status`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Usage {
    /// User + system CPU time.
    pub cpu: Duration,
    /// Resident set now, bytes.
    pub rss: u64,
    /// Peak resident set since the process started (`VmHWM`), bytes.
    pub peak_rss: u64,
    /// Bytes it has caused to be written to storage (`write_bytes` of
    /// `/proc/<pid>/io`; 0 where unreadable).
    pub written: u64,
}

impl Usage {
    /// This process's own.
    pub fn own() -> Result<Self> {
        Self::of(Path::new("/proc/self"))
    }

    fn of(proc: &Path) -> Result<Self> {
        let stat = std::fs::read_to_string(proc.join("stat"))?;
        // The command name (field 2) may hold spaces; fields after its
        // closing parenthesis are plain. utime and stime are fields 14, 15.
        let rest = stat
            .rsplit_once(')')
            .map(|(_, r)| r)
            .context("malformed stat")?;
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let ticks = |i: usize| -> Result<u64> {
            fields
                .get(i)
                .and_then(|v| v.parse().ok())
                .context("malformed stat")
        };
        // Field 14 is the 12th after the parenthesis (state is field 3).
        let cpu_ticks = ticks(11)? + ticks(12)?;
        let status = std::fs::read_to_string(proc.join("status"))?;
        let kib = |key: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
                .map_or(0, |k| k * 1024)
        };
        let written = std::fs::read_to_string(proc.join("io"))
            .ok()
            .and_then(|io| {
                io.lines()
                    .find_map(|l| l.strip_prefix("write_bytes:"))
                    .and_then(|v| v.trim().parse().ok())
            })
            .unwrap_or(0);
        Ok(Self {
            cpu: Duration::from_secs_f64(cpu_ticks as f64 / clock_ticks() as f64),
            rss: kib("VmRSS:"),
            peak_rss: kib("VmHWM:"),
            written,
        })
    }
}

/// `sysconf(_SC_CLK_TCK)`, via getconf (no unsafe code for one number);
/// 100 on every Linux this runs on.
fn clock_ticks() -> u64 {
    static TICKS: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *TICKS.get_or_init(|| {
        std::process::Command::new("getconf")
            .arg("CLK_TCK")
            .output()
            .ok()
            .and_then(|o| String::from_utf8(o.stdout).ok())
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(100)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_has_used_some_memory() {
        let u = Usage::own().unwrap();
        assert!(u.rss > 0 && u.peak_rss >= u.rss, "{u:?}");
    }
}
