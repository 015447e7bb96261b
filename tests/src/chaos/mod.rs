//! The seeded chaos bench (`cargo run --release -p farm-tests --bin chaos`):
//! real coordinator and worker processes, a proxy that cuts their
//! connections, worker SIGKILL, SIGSTOP and SIGTERM, coordinator SIGKILL and
//! restart; every job's EXR compared bit for bit with a local render. See
//! `docs/chaos.md`.

pub mod process;
pub mod proxy;
pub mod report;
pub mod run;
pub mod schedule;
