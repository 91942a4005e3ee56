//! The object-goal navigation task (SAGE-Nav §III): an episode over a simulator session
//! that ends when the agent issues Done (success iff a target instance is visible) or
//! when T_max actions have been taken. Steps after the end are refused.

use domain::{Action, Episode, Pose, ServiceError, SessionId, Simulator};

use crate::metrics::EpisodeMetrics;

/// Why a task step was refused or failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TaskError {
    /// The episode has ended; no more actions are accepted.
    #[error("episode {episode} is over ({reason}); no further actions are accepted")]
    EpisodeOver { episode: String, reason: &'static str },
    #[error(transparent)]
    Service(#[from] ServiceError),
    /// Writing or reading the episode database failed (the message names the file).
    #[error("{0}")]
    Store(String),
}

impl From<crate::store::StoreError> for TaskError {
    fn from(e: crate::store::StoreError) -> Self {
        TaskError::Store(e.to_string())
    }
}

impl From<TaskError> for ServiceError {
    fn from(e: TaskError) -> Self {
        match e {
            TaskError::EpisodeOver { .. } => ServiceError::FailedPrecondition(e.to_string()),
            TaskError::Service(s) => s,
            TaskError::Store(e) => ServiceError::Internal(e),
        }
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// The agent issued Done; `success` is the visibility test at that moment.
    Done { success: bool },
    /// T_max actions were taken without Done.
    Timeout,
}

/// A running episode.
pub struct Task<'a> {
    sim: &'a dyn Simulator,
    session: SessionId,
    episode: Episode,
    pose: Pose,
    actions: Vec<Action>,
    trajectory: Vec<Pose>,
    path_m: f32,
    end: Option<Termination>,
}

impl<'a> Task<'a> {
    /// Opens a simulator session at the episode's start pose.
    pub async fn start(sim: &'a dyn Simulator, episode: Episode) -> Result<Task<'a>, TaskError> {
        let session = sim.open(&episode.scene, episode.start).await?;
        let pose = episode.start;
        Ok(Task { sim, session, pose, actions: vec![], trajectory: vec![pose], path_m: 0.0, end: None, episode })
    }

    pub fn episode(&self) -> &Episode {
        &self.episode
    }
    pub fn session(&self) -> SessionId {
        self.session
    }
    pub fn pose(&self) -> Pose {
        self.pose
    }
    pub fn steps(&self) -> u32 {
        self.actions.len() as u32
    }
    pub fn termination(&self) -> Option<Termination> {
        self.end
    }
    pub fn is_over(&self) -> bool {
        self.end.is_some()
    }

    /// Takes one action. Done ends the episode; so does the T_max-th action.
    pub async fn step(&mut self, action: Action) -> Result<(), TaskError> {
        if let Some(end) = self.end {
            let reason = match end {
                Termination::Done { .. } => "the agent issued Done",
                Termination::Timeout => "T_max was reached",
            };
            return Err(TaskError::EpisodeOver { episode: self.episode.id.clone(), reason });
        }
        self.actions.push(action);
        if action == Action::Done {
            let path = self.sim.shortest_path(self.session, self.episode.target).await?;
            self.end = Some(Termination::Done { success: path.in_success_state() });
            self.trajectory.push(self.pose); // Done does not move: one pose per action still
            return Ok(());
        }
        let r = self.sim.step(self.session, action).await?;
        let (dx, dz) = (r.pose.x - self.pose.x, r.pose.z - self.pose.z);
        self.path_m += (dx * dx + dz * dz).sqrt();
        self.pose = r.pose;
        self.trajectory.push(r.pose);
        if self.steps() >= self.episode.t_max {
            self.end = Some(Termination::Timeout);
        }
        Ok(())
    }

    /// Closes the session and scores the episode. An unfinished episode counts as a failure.
    pub async fn finish(self) -> Result<(EpisodeMetrics, Vec<Action>, Vec<Pose>), TaskError> {
        let success = matches!(self.end, Some(Termination::Done { success: true }));
        let final_m = if success {
            0.0
        } else {
            self.sim.shortest_path(self.session, self.episode.target).await?.geodesic_m.unwrap_or(f32::INFINITY)
        };
        self.sim.close(self.session).await?;
        let m = EpisodeMetrics::new(&self.episode, success, self.actions.len() as u32, self.path_m, final_m);
        Ok((m, self.actions, self.trajectory))
    }
}
