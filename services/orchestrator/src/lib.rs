//! The task and the harness around the services: success and termination, the paper's
//! metrics, reference agents, fixed episode lists and the evaluation loop.
//!
//! Following habitat-lab's split, the simulator knows nothing of rewards or success; the
//! [`Task`] owns both, and agents are separate from either.

pub mod adam;
pub mod agents;
pub mod api;
pub mod balance;
pub mod episodes;
pub mod explore;
pub mod failure;
pub mod map_path;
pub mod eval;
pub mod metrics;
pub mod navigator;
pub mod planning;
pub mod prior;
pub mod remote;
pub mod runner;
pub mod store;
pub mod task;
pub mod train;

pub use agents::{Agent, MoveRules, OracleAgent, PolicyHandle, RandomAgent, SageNavAgent, Trace, DEFAULT_BLOCKED_MEMORY, DEFAULT_EAGER_STOP, DEFAULT_ESCAPE_AFTER, DEFAULT_HOLD_TURNS, DEFAULT_RETRY_GIVEN_UP, DEFAULT_TURN_CAP, DEFAULT_WAYPOINT_GIVE_UP};
pub use episodes::{generate_episodes, load_episodes, stratified_subset, DEFAULT_SEED, EPISODES_VERSION};
pub use eval::{evaluate, evaluate_stored, EvalOptions, EvalReport};
pub use store::{Store, StoreError};
pub use planning::{PlanRecord, PlanSource, PlanWorker, Timing, Trigger};
pub use metrics::{Bucket, EpisodeMetrics, Summary};
pub use task::{Task, TaskError};
