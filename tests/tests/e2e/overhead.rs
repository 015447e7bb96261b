//! Farm overhead: samples/s of a job through `--local-workers 1` (one worker
//! with all cores, real gRPC on loopback, durable merges) against the local
//! renderer on the same number of threads.
//!
//! Ignored by default (a measurement); run with
//! `cargo test -p farm-tests --test e2e overhead:: -- --ignored --nocapture`.
//! `FARM_OVERHEAD_SIZE` (default 256) and `FARM_OVERHEAD_SPP` (default 32)
//! set the cornell-box render; the figure is 512 and 256.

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

    let local = {
        let r = render.clone();
        tokio::task::spawn_blocking(move || -> Result<(f64, f64)> {
            let scene = Scene::build(&SceneDesc::builtin(r.scene).unwrap())?;
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()?;
            let job = ImageJob {
                spp: r.spp,
                pass_spp: r.pass_spp,
                tile_size: r.tile_size,
            };
            let (t, cpu) = (Instant::now(), cpu_seconds());
            pool.install(|| render_image(&scene, &r.settings(), &job, &|_, _| {}));
            Ok((t.elapsed().as_secs_f64(), cpu_seconds() - cpu))
        })
        .await??
    };
    let (local, local_cpu) = local;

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
    let (t, cpu) = (Instant::now(), cpu_seconds());
    let id = api.submit_render(&render).await?;
    api.wait_done(&id).await?;
    let farm_s = t.elapsed().as_secs_f64();
    let farm_cpu = cpu_seconds() - cpu;
    println!(
        "overhead: cornell-box {size}x{size} {spp} spp, {threads} threads: local {:.0} samples/s ({local:.2} s), farm --local-workers 1 {:.0} samples/s ({farm_s:.2} s) = {:.1} % of local",
        samples / local,
        samples / farm_s,
        100.0 * local / farm_s
    );
    println!(
        "  per CPU second (robust on a shared machine): local {:.0} samples/cpu-s, farm {:.0} samples/cpu-s = {:.1} % of local",
        samples / local_cpu,
        samples / farm_cpu,
        100.0 * local_cpu / farm_cpu
    );
    farm.stop().await
}
