//! Farm overhead: samples/s of a job through `--local-workers 1` (one worker
//! with all cores, real gRPC on loopback, durable merges) against the local
//! renderer on the same number of threads.
//!
//! Ignored by default (a measurement); run with
//! `cargo test -p farm-tests --test e2e overhead:: -- --ignored --nocapture`.
//! `FARM_OVERHEAD_SIZE` (default 256) and `FARM_OVERHEAD_SPP` (default 32)
//! set the cornell-box render; the figures are 512² at 64 spp and
//! 256² at 256 spp. `FARM_OVERHEAD_ROUNDS` (default 3) alternating rounds
//! of each; the best of each is the figure.

use std::time::Instant;

use anyhow::Result;
use farm_core::render::{ImageJob, render_image};
use farm_core::scene::{Scene, SceneDesc};
use farm_tests::{InProcessCoordinator, Render};

/// CPU seconds (user + system) this process has used, from /proc (Linux):
/// wall time on a shared machine is noisy, CPU time per sample is not.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields overall, in clock ticks (100 per second on Linux).
    let rest = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|f| f.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// One render's (wall seconds, CPU seconds).
type Round = (f64, f64);

fn env_u32(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "benchmark; run explicitly with --ignored --nocapture"]
async fn farm_overhead_against_local_render() -> Result<()> {
    let size = env_u32("FARM_OVERHEAD_SIZE", 256);
    let spp = env_u32("FARM_OVERHEAD_SPP", 32);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let render = Render {
        scene: "cornell-box",
        width: size,
        height: size,
        spp,
        pass_spp: 32.min(spp),
        tile_size: 64,
        max_depth: 8,
        seed: 1,
    };
    let samples = size as f64 * size as f64 * spp as f64;

    // Rounds alternate local and farm renders, so both meet the same
    // moments of a shared machine; the best round of each is the figure
    // (the least disturbed), the median is printed beside it.
    let rounds = env_u32("FARM_OVERHEAD_ROUNDS", 3).max(1);
    let scene = Scene::build(&SceneDesc::builtin(render.scene).unwrap())?;
    let scene = std::sync::Arc::new(scene);
    let pool = std::sync::Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?,
    );
    let farm = InProcessCoordinator::start(|c| {
        c.local_workers = 1;
        c.local_worker_threads = threads;
    })
    .await?;
    let api = farm.api();
    // Let the local worker register before the clock starts.
    while api.workers().await?.as_array().unwrap().is_empty() {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let (mut local, mut farmed) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let (r, scene, pool) = (render.clone(), scene.clone(), pool.clone());
        local.push(
            tokio::task::spawn_blocking(move || -> (f64, f64) {
                let job = ImageJob {
                    spp: r.spp,
                    pass_spp: r.pass_spp,
                    tile_size: r.tile_size,
                };
                let (t, cpu) = (Instant::now(), cpu_seconds());
                pool.install(|| render_image(&scene, &r.settings(), &job, &|_, _| {}));
                (t.elapsed().as_secs_f64(), cpu_seconds() - cpu)
            })
            .await?,
        );
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let id = api.submit_render(&render).await?;
        api.wait_done(&id).await?;
        farmed.push((t.elapsed().as_secs_f64(), cpu_seconds() - cpu));
    }
    let best =
        |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| v.iter().map(f).fold(f64::INFINITY, f64::min);
    let median = |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| {
        let mut x: Vec<f64> = v.iter().map(f).collect();
        x.sort_by(f64::total_cmp);
        x[x.len() / 2]
    };
    let wall: fn(&Round) -> f64 = |r| r.0;
    let cpu: fn(&Round) -> f64 = |r| r.1;
    let (local_s, farm_s) = (best(&local, wall), best(&farmed, wall));
    println!(
        "overhead: cornell-box {size}x{size} {spp} spp, {threads} threads, best of {rounds} alternating rounds: local {:.0} samples/s ({local_s:.2} s), farm --local-workers 1 {:.0} samples/s ({farm_s:.2} s) = {:.1} % of local (median rounds: {:.1} %)",
        samples / local_s,
        samples / farm_s,
        100.0 * local_s / farm_s,
        100.0 * median(&local, wall) / median(&farmed, wall),
    );
    let (local_cpu, farm_cpu) = (best(&local, cpu), best(&farmed, cpu));
    println!(
        "  per CPU second (robust on a shared machine): local {:.0} samples/cpu-s, farm {:.0} samples/cpu-s = {:.1} % of local",
        samples / local_cpu,
        samples / farm_cpu,
        100.0 * local_cpu / farm_cpu
    );
    farm.stop().await
}
