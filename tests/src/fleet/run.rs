//! One fleet run: the coordinator, N simulated workers registered and
//! long-polling, one job submitted through the REST API, measured from its
//! submission to its last merged pass.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};
use tokio::sync::watch;

use super::coordinator::{Coordinator, Target, Usage};
use super::report::{JobShape, Measured, Report};
use super::worker::{self, Tally, WorkerSpec};

/// What to simulate.
#[derive(Clone, Debug)]
pub struct FleetConfig {
    pub workers: usize,
    /// Pixel samples per second of each worker.
    pub samples_per_second: f64,
    pub scene: String,
    pub width: u32,
    pub height: u32,
    pub spp: u32,
    /// `None`: the farm's default.
    pub tile_size: Option<u32>,
    /// `None`: the farm's default.
    pub pass_spp: Option<u32>,
    pub seed: u64,
    /// How long a worker's lease long-poll may wait (the real worker's: 5 s).
    pub lease_wait: Duration,
    /// The job must be done this long after its submission.
    pub timeout: Duration,
}

impl FleetConfig {
    /// `workers` at `samples_per_second` each, rendering the job of
    /// `docs/scaling.md`'s table: cornell-box, 1920×1080, 1,024 spp, the
    /// farm's tiles and passes.
    pub fn new(workers: usize, samples_per_second: f64) -> Self {
        Self {
            workers,
            samples_per_second,
            scene: "cornell-box".into(),
            width: 1920,
            height: 1080,
            spp: 1024,
            tile_size: None,
            pass_spp: None,
            seed: 1,
            lease_wait: Duration::from_secs(5),
            timeout: Duration::from_secs(600),
        }
    }

    fn job_body(&self) -> Value {
        let mut body = json!({
            "scene": self.scene,
            "width": self.width,
            "height": self.height,
            "spp": self.spp,
            "seed": self.seed,
            "name": format!("fleet of {}", self.workers),
        });
        if let Some(t) = self.tile_size {
            body["tile_size"] = t.into();
        }
        if let Some(p) = self.pass_spp {
            body["pass_spp"] = p.into();
        }
        body
    }
}

/// Runs the fleet against `target` and reports what it measured.
pub async fn run(config: &FleetConfig, target: &Target) -> Result<Report> {
    if config.workers == 0 || config.samples_per_second <= 0.0 {
        bail!("a fleet needs at least one worker and a positive rate");
    }
    let coordinator = Coordinator::start(target).await?;
    let api = coordinator.api();
    let (stop, stopped) = watch::channel(false);
    let registered = Arc::new(AtomicUsize::new(0));
    let workers: Vec<_> = (0..config.workers)
        .map(|index| {
            let spec = WorkerSpec {
                index,
                grpc: coordinator.grpc.clone(),
                samples_per_second: config.samples_per_second,
                lease_wait: config.lease_wait,
            };
            tokio::spawn(worker::run(spec, registered.clone(), stopped.clone()))
        })
        .collect();

    // Every worker registered and long-polling before the clock starts, as
    // a standing fleet would be when a job arrives.
    let deadline = Instant::now() + Duration::from_secs(120);
    while registered.load(Ordering::SeqCst) < config.workers {
        if Instant::now() > deadline || workers.iter().any(|w| w.is_finished()) {
            let _ = stop.send(true);
            let tallies = join(workers).await;
            let errors: Vec<_> = tallies.iter().flat_map(|t| &t.errors).take(5).collect();
            bail!(
                "only {} of {} workers registered: {errors:?}",
                registered.load(Ordering::SeqCst),
                config.workers
            );
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let before = (coordinator.usage(), Usage::own()?);
    let submitted = Instant::now();
    let job = api.submit(&config.job_body()).await?;
    let id = job["id"].as_str().context("job without an id")?.to_string();
    let done = wait_done(&api, &id, config.timeout).await;
    let after = (coordinator.usage(), Usage::own()?);
    let _ = stop.send(true);
    let tallies = join(workers).await;
    let view = done?;

    let ms = |key: &str| {
        view[key]
            .as_u64()
            .with_context(|| format!("job without {key}"))
    };
    let wall = Duration::from_millis(ms("finished_at_ms")?.saturating_sub(ms("created_at_ms")?));
    let field = |key: &str| view[key].as_u64().unwrap_or(0);
    let shape = JobShape {
        width: field("width") as u32,
        height: field("height") as u32,
        spp: field("spp") as u32,
        tile_size: field("tile_size") as u32,
        pass_spp: field("pass_spp") as u32,
        tasks: field("tasks_total"),
    };
    let coordinator_usage = match (before.0, after.0) {
        (Some(a), Some(b)) => Some((a, b)),
        _ => None,
    };
    Ok(Report::new(&Measured {
        config,
        job: shape,
        wall,
        submitted,
        coordinator: coordinator_usage,
        simulator: (before.1, after.1),
        tallies: &tallies,
    }))
}

/// Polls the job until it is done; fails if it failed, was cancelled, or
/// outlived `timeout`.
async fn wait_done(api: &crate::Api, id: &str, timeout: Duration) -> Result<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        let j = api.job(id).await?;
        match j["state"].as_str() {
            Some("done") => return Ok(j),
            Some("failed" | "cancelled") => bail!("job {id} ended as {}: {j}", j["state"]),
            _ => {}
        }
        if Instant::now() > deadline {
            bail!(
                "job {id} not done within {timeout:?}: {} of {} tasks",
                j["tasks_done"],
                j["tasks_total"]
            );
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// The workers' tallies once they have stopped (a worker that does not
/// stop within 30 s, or panicked, contributes nothing).
async fn join(workers: Vec<tokio::task::JoinHandle<Tally>>) -> Vec<Tally> {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let mut tallies = Vec::with_capacity(workers.len());
    for w in workers {
        let abort = w.abort_handle();
        match tokio::time::timeout_at(deadline, w).await {
            Ok(Ok(t)) => tallies.push(t),
            Ok(Err(_)) => {}
            Err(_) => abort.abort(),
        }
    }
    tallies
}
