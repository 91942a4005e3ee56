//! Reference agents: `random` (uniform over the six actions, the paper's Random row) and
//! `oracle` (the simulator's shortest-path expert, which must score SR = SPL = 100).

use async_trait::async_trait;
use domain::{Action, Episode, Result, SessionId, Simulator};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An agent chooses one action per step.
#[async_trait]
pub trait Agent: Send {
    /// Name as the CLI and the result JSON spell it.
    fn name(&self) -> &'static str;
    /// Called at the start of every episode.
    fn reset(&mut self, episode: &Episode);
    /// The next action. `session` lets privileged agents (the oracle) query the simulator.
    async fn act(&mut self, sim: &dyn Simulator, session: SessionId, episode: &Episode) -> Result<Action>;
}

/// Uniformly random actions, reseeded per episode from the run seed and the episode id.
pub struct RandomAgent {
    seed: u64,
    rng: ChaCha8Rng,
}

impl RandomAgent {
    pub fn new(seed: u64) -> Self {
        RandomAgent { seed, rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

#[async_trait]
impl Agent for RandomAgent {
    fn name(&self) -> &'static str {
        "random"
    }
    fn reset(&mut self, episode: &Episode) {
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ sim::fnv1a(episode.id.as_bytes()));
    }
    async fn act(&mut self, _sim: &dyn Simulator, _session: SessionId, _episode: &Episode) -> Result<Action> {
        Ok(Action::ALL[self.rng.random_range(0..Action::ALL.len())])
    }
}

/// Follows the shortest-path expert; Done once a target is visible (or if none is reachable).
#[derive(Default)]
pub struct OracleAgent;

#[async_trait]
impl Agent for OracleAgent {
    fn name(&self) -> &'static str {
        "oracle"
    }
    fn reset(&mut self, _episode: &Episode) {}
    async fn act(&mut self, sim: &dyn Simulator, session: SessionId, episode: &Episode) -> Result<Action> {
        Ok(sim.shortest_path(session, episode.target).await?.next_action.unwrap_or(Action::Done))
    }
}
