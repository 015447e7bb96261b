//! gRPC contract between coordinator and workers (farm.v1). Not yet written: see issue 3.
