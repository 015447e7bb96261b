//! The worker: pulls tasks over gRPC and renders them with farm-core. Not yet written: see issue 3.
