//! gRPC contract between coordinator and workers (`farm.v1`).
//!
//! The messages and the `Farm` service are generated from
//! `proto/farm/v1/farm.proto` at build time; see that file for the meaning of
//! every field.

#![allow(clippy::all, missing_docs)]

/// Version 1 of the farm protocol.
pub mod v1 {
    tonic::include_proto!("farm.v1");
}

pub use v1::farm_client::FarmClient;
pub use v1::farm_server::{Farm, FarmServer};

/// Largest message either side sends or accepts: a 256×256 tile of sums is
/// 4.5 MB; leave headroom for bigger tiles.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;
