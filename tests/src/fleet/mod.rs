//! The fleet simulator (`cargo run --release -p farm-tests --bin fleet`):
//! N simulated workers, tasks of one process, against a real coordinator
//! process over real gRPC, to measure how far one coordinator scales. Each
//! worker speaks the real worker's protocol; its "render" is a wait of
//! samples ÷ rate and its sums a closed-form pure function of (seed, pixel,
//! sample range), so the coordinator's validation, merge, audits and
//! commits all run for real. See `docs/scaling.md`.

pub mod coordinator;
pub mod report;
pub mod run;
pub mod sums;
pub mod worker;
