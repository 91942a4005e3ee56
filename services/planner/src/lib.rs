//! Global planning over the compact subgraph (SAGE-Nav §IV-B.3–4, DESIGN.md §5):
//! cluster summaries and the unseen-target prior from a language model (embedded Gemma 3,
//! any OpenAI-compatible server, or none), Greedy-TSPP with the hierarchical coherence
//! weight W and its exact optimum for small instances, and top-down grounding.

pub mod cache;
pub mod grpc;
pub mod llm;
pub mod plan;
pub mod planner;
pub mod priority;
pub mod tspp;

pub use cache::LlmCache;
pub use plan::{heuristic_plan, plan_with, similarity_prior, Plan, PlanRequest, PlannerConfig, Priors, Waypoint};
pub use planner::{Accounting, Planner};
pub use tspp::{exact, greedy, path_weight, weight, Candidate, TsppConfig};
