//! Scene-graph integration tests, one binary.

mod encoder;
mod graph_math;
mod fixtures;
mod grpc;
