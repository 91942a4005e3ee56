//! The planning loop, kept off the control loop (DESIGN §8).
//!
//! The control loop asks for a plan on a [`Trigger`] and goes on stepping with the plan
//! it has. How the answer comes back is the [`Timing`]:
//! - [`Timing::Steps`]`(k)`: the plan asked for at step t is computed at once and used
//!   from step t + k. Results are then a function of the inputs alone, whatever the
//!   planner's speed: this is what `eval` and training use.
//! - [`Timing::Async`]: a [`PlanWorker`] thread computes it while the loop keeps
//!   stepping; the loop polls without waiting and switches at the first step after the
//!   answer arrives. A slow or absent planner delays plans, never steps. `up` and
//!   `bench loop` use it.

use std::collections::BTreeSet;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use domain::{Category, ServiceError};
use planner::{Accounting, Plan, PlanRequest, Planner};
use scenegraph::Subgraph;
use serde::{Deserialize, Serialize};

/// Anything that turns a planning request into a plan: the in-process planner, or a
/// client of a remote one.
pub trait PlanSource: Send + Sync {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError>;
}

impl PlanSource for Planner {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        Ok(Planner::plan(self, req))
    }
}

impl<P: PlanSource + ?Sized> PlanSource for Arc<P> {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        P::plan(self, req)
    }
}

/// A planner made slow: every plan takes at least `delay` (for `bench loop`).
pub struct Slow<P>(pub P, pub Duration);

impl<P: PlanSource> PlanSource for Slow<P> {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        std::thread::sleep(self.1);
        self.0.plan(req)
    }
}

/// A planner that is down: every request fails.
pub struct Down;

impl PlanSource for Down {
    fn plan(&self, _req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        Err(ServiceError::Unavailable("the planner is down".into()))
    }
}

/// Why a plan was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// The episode's first step.
    Start,
    /// The active waypoint was reached.
    Reached,
    /// No progress toward the active waypoint for the deadlock window.
    Deadlock,
    /// A summary the last plan wrote drifted from its cluster.
    Stale,
}

/// How plans reach the control loop; see the module docs.
#[derive(Clone)]
pub enum Timing {
    Steps(u32),
    Async(PlanWorker),
}

impl Default for Timing {
    fn default() -> Self {
        Timing::Steps(DEFAULT_LATENCY_STEPS)
    }
}

/// The planner latency `eval` models by default, in control steps.
pub const DEFAULT_LATENCY_STEPS: u32 = 2;

/// A request with everything owned, so that it can cross to the worker.
pub struct PlanJob {
    pub target: Category,
    pub target_embedding: Arc<[f32]>,
    pub subgraph: Subgraph,
    pub agent: [f32; 3],
    pub visited: BTreeSet<u64>,
}

impl PlanJob {
    pub fn run(&self, source: &dyn PlanSource) -> Result<(Plan, Accounting), ServiceError> {
        source.plan(&PlanRequest { target: self.target, target_embedding: &self.target_embedding, subgraph: &self.subgraph, agent: self.agent, visited: &self.visited })
    }
}

type Reply = Result<(Plan, Accounting), ServiceError>;

/// A background planning thread shared by every episode that uses it. Requests queue in
/// order; each answer goes back on the channel its request came with. A request whose
/// asker has gone (its episode ended, or it no longer waits) is skipped, not computed:
/// a slow LLM must not spend the cores on plans nobody will read.
#[derive(Clone)]
pub struct PlanWorker {
    tx: mpsc::Sender<(PlanJob, std::sync::Weak<()>, mpsc::Sender<Reply>)>,
}

/// A submitted request: the answer arrives on `rx`; dropping the ticket withdraws it.
pub struct Ticket {
    pub rx: mpsc::Receiver<Reply>,
    _wanted: Arc<()>,
}

impl PlanWorker {
    /// Starts the thread; it ends when the last clone of the worker is dropped.
    pub fn spawn(source: Arc<dyn PlanSource>) -> Self {
        let (tx, rx) = mpsc::channel::<(PlanJob, std::sync::Weak<()>, mpsc::Sender<Reply>)>();
        std::thread::Builder::new()
            .name("sagenav-planner".into())
            .spawn(move || {
                for (job, wanted, reply) in rx {
                    if wanted.upgrade().is_some() {
                        let _ = reply.send(job.run(source.as_ref()));
                    }
                }
            })
            .expect("spawning the planner thread");
        PlanWorker { tx }
    }

    /// Queues a job; the answer arrives on the ticket's receiver.
    pub fn submit(&self, job: PlanJob) -> Ticket {
        let (tx, rx) = mpsc::channel();
        let wanted = Arc::new(());
        if let Err(mpsc::SendError((_, _, reply))) = self.tx.send((job, Arc::downgrade(&wanted), tx)) {
            let _ = reply.send(Err(ServiceError::Unavailable("the planner thread has stopped".into())));
        }
        Ticket { rx, _wanted: wanted }
    }
}

/// One plan of an episode: when it was asked for and why, when it was used, who made it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanRecord {
    /// 1-based, in request order.
    pub id: u32,
    pub trigger: Trigger,
    /// The control step it was asked for at (0-based).
    pub requested_at: u32,
    /// The step it was first used at; `None` if it never was (the episode ended, or it failed).
    pub applied_at: Option<u32>,
    /// `heuristic`, the LLM backend's name, or empty if it failed.
    pub backend: String,
    pub waypoints: usize,
    /// The waypoints in use (label, floor position), virtual ones included unless the
    /// variant drops them.
    #[serde(default)]
    pub planned: Vec<(String, [f32; 3])>,
    pub llm_invocations: u32,
    pub cache_hits: u32,
    pub latency_ms: f64,
    pub error: Option<String>,
}
