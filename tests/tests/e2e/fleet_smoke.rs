//! The fleet simulator in the suite: a tiny fleet against a real coordinator
//! process finishes its job with every sample, and its report adds up.

use std::time::Duration;

use anyhow::Result;
use farm_tests::fleet::coordinator::{Launch, Target};
use farm_tests::fleet::run::{FleetConfig, run};

/// 8 workers at 2 M samples/s on a 128×96 image of 64 spp in 32² tiles of
/// 16-spp passes: 12 tiles × 4 passes = 48 tasks, 0.4 s of ideal work.
fn tiny_fleet() -> FleetConfig {
    FleetConfig {
        width: 128,
        height: 96,
        spp: 64,
        tile_size: Some(32),
        pass_spp: Some(16),
        timeout: Duration::from_secs(60),
        ..FleetConfig::new(8, 2.0e6)
    }
}

fn coordinator() -> Target {
    Target::Spawn(Launch {
        program: env!("CARGO_BIN_EXE_farm-test-coordinator").into(),
        role: None,
        args: Vec::new(),
        cpus: None,
        store_in: None,
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tiny_fleet_finishes_its_job_and_reports_sane_figures() -> Result<()> {
    let config = tiny_fleet();
    let r = run(&config, &coordinator()).await?;
    let report = r.text();

    assert_eq!(r.workers, 8);
    assert_eq!(r.tasks, 48, "{report}");
    assert_eq!(r.total_samples, 128 * 96 * 64);
    assert_eq!(
        r.samples_merged, r.total_samples,
        "every sample merged exactly once: {report}"
    );
    assert!(
        (1..=r.tasks).contains(&r.results_merged),
        "a merged result covers one or more tasks: {report}"
    );
    assert_eq!(
        r.refused, 0,
        "the coordinator accepted every result: {report}"
    );
    assert!(
        r.results >= r.results_merged && r.leases >= r.results,
        "{report}"
    );

    assert!(
        r.busy_fraction > 0.0 && r.busy_fraction <= 1.0,
        "busy fraction in (0, 1]: {report}"
    );
    let ideal = (128 * 96 * 64) as f64 / (8.0 * 2.0e6);
    assert!((r.ideal_s - ideal).abs() < 1e-9, "{report}");
    assert!(
        r.wall_s >= r.ideal_s,
        "no fleet beats its ideal time: {report}"
    );

    // Each result is packed: at least a width byte and a 4-byte count a
    // pixel, sent at least once, and less than the fixed encoding's 68.
    assert!(
        r.wire_bytes_per_pixel >= 5.0 && r.wire_bytes_per_pixel < 68.0,
        "{report}"
    );
    assert!(
        r.ingress_mb_per_s > 0.0 && r.results_per_s > 0.0,
        "{report}"
    );
    assert!(r.lease_p99_ms >= r.lease_p50_ms && r.submit_p99_ms >= r.submit_p50_ms);
    assert!(
        (1..=8).contains(&r.scene_fetches),
        "a scene fetch per worker that worked, no more: {report}"
    );

    let cpu = r
        .coordinator_cpu_percent
        .expect("a spawned coordinator's pid is known");
    assert!(cpu > 0.0, "the coordinator worked: {report}");
    let rss = r.coordinator_rss_mb.expect("and its memory");
    assert!(rss > 1.0 && rss < 4096.0, "{report}");

    let json = r.json();
    for key in [
        "workers",
        "busy_fraction",
        "results_per_s",
        "leases_per_s",
        "ingress_mb_per_s",
        "coordinator_cpu_percent",
        "coordinator_rss_mb",
        "lease_p99_ms",
        "submit_p99_ms",
        "wall_s",
        "ideal_s",
    ] {
        assert!(json[key].is_number(), "{key} in {json}");
    }
    Ok(())
}
