//! The simulator service's interface, implemented in-process by `sim::SimulatorService`
//! and remotely by `sim::grpc::SimulatorClient`.

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use crate::{Action, Benchmark, Category, Observation, ObserveOptions, Pose, Result, RoomType};

/// A simulator session: one agent in one scene. Sessions never share state.
pub type SessionId = u64;

/// A scene the simulator can load.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneInfo {
    pub name: String,
    pub benchmark: Benchmark,
    /// Types of its rooms (one for iTHOR scenes).
    pub rooms: Vec<RoomType>,
    /// Floor extent in metres along x and z.
    pub size: [f32; 2],
}

/// The result of one action.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    pub pose: Pose,
    /// False when the action was a no-op (a blocked move, a look beyond the pitch range).
    pub action_succeeded: bool,
}

/// Shortest-path oracle answer from a session's current pose to a target category.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathInfo {
    /// Fewest actions to a success state (Done excluded); `None` if unreachable.
    pub optimal_actions: Option<u32>,
    /// Geodesic metres to the nearest success position; `None` if unreachable.
    pub geodesic_m: Option<f32>,
    /// The expert's next action (Done when already in a success state).
    pub next_action: Option<Action>,
}

impl PathInfo {
    /// Whether the current state is a success state (a target instance is visible).
    pub fn in_success_state(&self) -> bool {
        self.optimal_actions == Some(0)
    }
}

/// The simulator: THOR-like worlds, kinematics, observations and oracles.
/// It knows nothing of rewards, success or episode termination.
#[async_trait]
pub trait Simulator: Send + Sync {
    /// Every scene this simulator can load.
    async fn scenes(&self) -> Result<Vec<SceneInfo>>;
    /// Opens a session with the agent at `pose` in `scene`.
    async fn open(&self, scene: &str, pose: Pose) -> Result<SessionId>;
    /// Moves an existing session to `scene` at `pose`.
    async fn reset(&self, session: SessionId, scene: &str, pose: Pose) -> Result<()>;
    /// Applies one action. `Done` is accepted as a no-op: termination is the task's business.
    async fn step(&self, session: SessionId, action: Action) -> Result<StepResult>;
    /// Observes from the session's current pose.
    async fn observe(&self, session: SessionId, options: ObserveOptions) -> Result<Observation>;
    /// Shortest-path oracle from the session's current pose to `target`.
    async fn shortest_path(&self, session: SessionId, target: Category) -> Result<PathInfo>;
    /// Ends a session; its id is invalid afterwards.
    async fn close(&self, session: SessionId) -> Result<()>;
}
