//! Planner integration tests, one binary.

mod gguf;
mod plan;
mod tspp;
