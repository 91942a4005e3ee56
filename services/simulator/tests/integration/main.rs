//! Simulator integration tests, one binary (see STYLE.md).

mod bad_input;
mod generation;
mod grpc;
mod kinematics;
mod oracle;
mod render;
mod visibility;
