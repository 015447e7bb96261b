//! The farm's end-to-end tests, one module per contract. They are one test
//! binary rather than one per file because each binary links the whole
//! coordinator, worker, tokio and tonic: ten binaries cost CI about three
//! minutes of compiling and linking on 2 cores. `observability.rs` stays a
//! binary of its own: the Prometheus recorder is process-wide, and its
//! assertions on gauges must not see other tests' coordinators.
//!
//! Run one contract with `cargo test -p farm-tests --test e2e <module>::`.

mod capacity;
mod chaos_smoke;
mod farm;
mod faults;
mod fleet_smoke;
mod hostile_imports;
mod hygiene;
mod limits;
mod manifests;
mod openapi;
mod overhead;
mod quotas;
mod resources;
mod scene_upload;
mod security;
mod tls;
mod validation;
