//! The chaos bench's own code (`tests/src/chaos`, `docs/chaos.md`) on three
//! short schedules of seed 1, so that CI runs its proxy, its faults and its
//! checks: real coordinator and worker processes, no job lost, every image
//! the local render's bits.

use std::time::Duration;

use anyhow::Result;
use farm_tests::chaos::process::Program;
use farm_tests::chaos::report::Report;
use farm_tests::chaos::run::Bench;
use farm_tests::chaos::schedule::Schedule;

/// The bench binary: with `FARM_CHAOS_ROLE` it is the coordinator or a worker.
const CHAOS: &str = env!("CARGO_BIN_EXE_chaos");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_chaos_schedules_lose_no_job_and_match_the_local_render() -> Result<()> {
    let program = |role| Program {
        path: CHAOS.into(),
        role: Some(role),
    };
    let bench = Bench::new(
        program("coordinator"),
        program("worker"),
        Duration::from_secs(120),
    );
    let mut report = Report::new(1);
    // Seconds each; between them SIGTERM, SIGSTOP, a coordinator restart
    // and connection cuts.
    for index in [1, 5, 7] {
        let outcome = bench.run(&Schedule::generate(1, index)).await?;
        assert!(
            outcome.passed(),
            "schedule {index} lost or got wrong: {outcome:?}"
        );
        report.add(&outcome);
    }
    assert_eq!(report.schedules, 3);
    assert!(
        report.faults.values().sum::<u64>() > 0,
        "faults fired: {:?}",
        report.faults
    );
    assert!(report.passed(), "{}", report.text());
    Ok(())
}
