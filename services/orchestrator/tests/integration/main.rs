//! Orchestrator integration tests, one binary.

mod episodes;
mod eval;
mod task;
