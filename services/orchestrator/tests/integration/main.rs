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

/// The policy at small widths (and no dropout) for the tests that train or run one.
pub fn small_policy(embed_dim: usize) -> policy::PolicyConfig {
    policy::PolicyConfig { embed_dim, hidden: 32, e_w_dim: 16, fusion_width: 32, fused_dim: 16, lstm_dim: 32, dropout: 0.0, ..Default::default() }
}
