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

/// The shipped iTHOR checkpoint (`models/policy/ithor-full`), for the tests that need a
/// policy that navigates.
pub fn shipped_ithor_policy() -> std::sync::Arc<policy::Policy> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/policy/ithor-full");
    std::sync::Arc::new(policy::checkpoint::load(&dir, &candle::Device::Cpu).unwrap().policy)
}

/// The policy at small widths (and no dropout) for the tests that train or run one.
pub fn small_policy(embed_dim: usize) -> policy::PolicyConfig {
    policy::PolicyConfig { embed_dim, hidden: 32, e_w_dim: 16, fusion_width: 32, fused_dim: 16, lstm_dim: 32, dropout: 0.0, ..Default::default() }
}
