//! Orchestrator integration tests, one binary.

mod episodes;
mod explore;
mod eval;
mod planning;
mod store;
mod api;
mod task;
mod train;
