//! Orchestrator integration tests, one binary.

mod episodes;
mod explore;
mod eval;
mod planning;
mod store;
mod api;
mod failure;
mod task;
mod train;
