//! Orchestrator integration tests, one binary.

mod episodes;
mod explore;
mod eval;
mod task;
mod train;
