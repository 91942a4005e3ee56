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

    /// [`PlanSource::plan`], given up (`None`) once `cancelled()` says so. A source that
    /// cannot stop part-way checks once, before it starts.
    fn plan_unless(&self, req: &PlanRequest<'_>, cancelled: &dyn Fn() -> bool) -> Option<Result<(Plan, Accounting), ServiceError>> {
        (!cancelled()).then(|| self.plan(req))
    }
}

impl PlanSource for Planner {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        Ok(Planner::plan(self, req))
    }
    fn plan_unless(&self, req: &PlanRequest<'_>, cancelled: &dyn Fn() -> bool) -> Option<Result<(Plan, Accounting), ServiceError>> {
        Planner::plan_unless(self, req, cancelled).map(Ok)
    }
}

impl<P: PlanSource + ?Sized> PlanSource for Arc<P> {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        P::plan(self, req)
    }
    fn plan_unless(&self, req: &PlanRequest<'_>, cancelled: &dyn Fn() -> bool) -> Option<Result<(Plan, Accounting), ServiceError>> {
        P::plan_unless(self, req, cancelled)
    }
}

/// A planner made slow: every plan takes at least `delay` (for `bench loop`).
pub struct Slow<P>(pub P, pub Duration);

impl<P: PlanSource> PlanSource for Slow<P> {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        std::thread::sleep(self.1);
        self.0.plan(req)
    }
    fn plan_unless(&self, req: &PlanRequest<'_>, cancelled: &dyn Fn() -> bool) -> Option<Result<(Plan, Accounting), ServiceError>> {
        std::thread::sleep(self.1);
        self.0.plan_unless(req, cancelled)
    }
}

/// A planner that is down: every request fails.
pub struct Down;

impl PlanSource for Down {
    fn plan(&self, _req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        Err(ServiceError::Unavailable("the planner is down".into()))
    }
}

/// A planner service with a local planner behind it. When the service fails (down,
/// unreachable, past its deadline) the plan comes from the fallback, its backend marked
/// `…-fallback`; after a failure the service is skipped for [`FALLBACK_HOLD`], so that a
/// dead service costs one deadline per hold, not one per plan.
pub struct Fallback<P, F> {
    primary: P,
    fallback: F,
    /// While `Some(t)` and before `t`, go straight to the fallback.
    hold_until: std::sync::Mutex<Option<std::time::Instant>>,
    hold: Duration,
}

/// How long a failed primary is left alone before it is tried again.
pub const FALLBACK_HOLD: Duration = Duration::from_secs(3);

impl<P, F> Fallback<P, F> {
    pub fn new(primary: P, fallback: F) -> Self {
        Fallback { primary, fallback, hold_until: std::sync::Mutex::new(None), hold: FALLBACK_HOLD }
    }

    /// Leaves a failed primary alone for `hold` instead of [`FALLBACK_HOLD`].
    pub fn hold(mut self, hold: Duration) -> Self {
        self.hold = hold;
        self
    }
}

impl<P: PlanSource, F: PlanSource> PlanSource for Fallback<P, F> {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        let held = self.hold_until.lock().unwrap_or_else(|p| p.into_inner()).is_some_and(|t| std::time::Instant::now() < t);
        if !held {
            match self.primary.plan(req) {
                Ok(p) => {
                    if self.hold_until.lock().unwrap_or_else(|p| p.into_inner()).take().is_some() {
                        tracing::info!(target: "sagenav::planning", "the planner is back");
                    }
                    return Ok(p);
                }
                Err(e) => {
                    let mut hold = self.hold_until.lock().unwrap_or_else(|p| p.into_inner());
                    if hold.is_none() {
                        tracing::warn!(target: "sagenav::planning", "planning with the fallback: {e}");
                    }
                    *hold = Some(std::time::Instant::now() + self.hold);
                }
            }
        }
        let (mut plan, acc) = self.fallback.plan(req)?;
        plan.backend = format!("{}-fallback", plan.backend);
        Ok((plan, acc))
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
    /// The last plan came back with no waypoint, and the graph now holds a place (a
    /// group, a room or the target) it was not asked on.
    Grown,
    /// The graph now holds an object of the target's category that the last plan was
    /// not asked on: a plan puts a seen target first, so it is asked at once rather
    /// than when the current waypoint is reached.
    Sighted,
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
        source.plan(&self.request())
    }

    /// [`Self::run`], given up once `cancelled()` says so.
    pub fn run_unless(&self, source: &dyn PlanSource, cancelled: &dyn Fn() -> bool) -> Option<Result<(Plan, Accounting), ServiceError>> {
        source.plan_unless(&self.request(), cancelled)
    }

    fn request(&self) -> PlanRequest<'_> {
        PlanRequest { target: self.target, target_embedding: &self.target_embedding, subgraph: &self.subgraph, agent: self.agent, visited: &self.visited }
    }
}

type Reply = Result<(Plan, Accounting), ServiceError>;

/// A background planning thread shared by every episode that uses it. Requests queue in
/// order; each answer goes back on the channel its request came with. A request whose
/// asker has gone (its episode ended, or it no longer waits) is skipped, not computed:
/// a slow LLM must not spend the cores on plans nobody will read.
#[derive(Clone)]
pub struct PlanWorker {
    tx: mpsc::Sender<Queued>,
}

/// What the worker's queue holds: a job with its asker's liveness, reply channel and
/// trace id, or a marker answered once everything queued before it is done.
enum Queued {
    Job(PlanJob, std::sync::Weak<()>, mpsc::Sender<Reply>, Option<Arc<str>>),
    Idle(mpsc::Sender<()>),
}

/// A submitted request: the answer arrives on `rx`; dropping the ticket withdraws it.
pub struct Ticket {
    pub rx: mpsc::Receiver<Reply>,
    _wanted: Arc<()>,
}

impl PlanWorker {
    /// Starts the thread; it ends when the last clone of the worker is dropped.
    pub fn spawn(source: Arc<dyn PlanSource>) -> Self {
        let (tx, rx) = mpsc::channel::<Queued>();
        std::thread::Builder::new()
            .name("sagenav-planner".into())
            .spawn(move || {
                planner::priority::yield_to_loop();
                for queued in rx {
                    let (job, wanted, reply, trace) = match queued {
                        Queued::Job(job, wanted, reply, trace) => (job, wanted, reply, trace),
                        Queued::Idle(done) => {
                            let _ = done.send(());
                            continue;
                        }
                    };
                    let _trace = domain::trace::enter(trace);
                    // Skipped if withdrawn while queued; abandoned if withdrawn mid-plan.
                    if let Some(answer) = job.run_unless(source.as_ref(), &|| wanted.strong_count() == 0) {
                        let _ = reply.send(answer);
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
        if let Err(mpsc::SendError(Queued::Job(_, _, reply, _))) = self.tx.send(Queued::Job(job, Arc::downgrade(&wanted), tx, domain::trace::current())) {
            let _ = reply.send(Err(ServiceError::Unavailable("the planner thread has stopped".into())));
        }
        Ticket { rx, _wanted: wanted }
    }

    /// Blocks until every job queued before this call is done, skipped or abandoned
    /// (at once if the thread has stopped). `bench loop` calls it between conditions, so
    /// that one condition's plans are not computed in the next one's time.
    pub fn idle(&self) {
        let (tx, rx) = mpsc::channel();
        if self.tx.send(Queued::Idle(tx)).is_ok() {
            let _ = rx.recv();
        }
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
    /// LLM calls the plan made. In evaluation they are counted when it is computed,
    /// used or not; a live plan still computing when its episode ends is not counted.
    pub llm_invocations: u32,
    /// Of those, the calls that wrote summaries (the rest scored the prior).
    #[serde(default)]
    pub summary_invocations: u32,
    pub cache_hits: u32,
    pub latency_ms: f64,
    pub error: Option<String>,
}
