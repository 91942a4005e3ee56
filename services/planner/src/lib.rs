//! Global planning over the compact subgraph (SAGE-Nav §IV-B.3–4, DESIGN.md §5):
//! Greedy-TSPP with the hierarchical coherence weight W, its exact optimum for small
//! instances, top-down grounding into waypoints, and unseen-target reasoning.
//!
//! This crate holds the graph-score planner (the "w/o LLM Reasoning" ablation and the
//! fallback). The LLM backends are issue #4's remaining work.

pub mod llm;
pub mod plan;
pub mod tspp;

pub use plan::{heuristic_plan, similarity_prior, Plan, PlanRequest, PlannerConfig, Waypoint};
pub use tspp::{exact, greedy, path_weight, weight, Candidate, TsppConfig};
