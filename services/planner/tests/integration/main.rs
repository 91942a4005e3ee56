//! Planner integration tests, one binary.

mod plan;
mod tspp;
