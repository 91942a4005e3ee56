//! The episode runner behind `sagenav up` and `POST /api/episodes`: worker threads take
//! queued episodes, run them through the task step by step, publish each step to live
//! subscribers, and write the finished episode to the store. When the queue is empty
//! and an autopilot is set, the workers run the next episode of a benchmark list, so
//! the dashboard always has something running.

use std::collections::{HashSet, VecDeque};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use domain::{Action, Episode, Pose, ServiceError};
use serde::Serialize;
use serde_json::Value;
use sim::SimulatorService;
use tokio::sync::broadcast;

use crate::agents::Agent;
use crate::balance::Replicas;
use crate::store::{EpisodeRecord, Status, Store};
use crate::task::Task;

/// Makes an agent by name (`random`, `oracle`, `sage-nav`) for a planner backend.
pub type AgentFactory = Arc<dyn Fn(&str, &str) -> Result<Box<dyn Agent>, ServiceError> + Send + Sync>;

/// One step of a running episode, as the live stream sends it.
#[derive(Debug, Clone, Serialize)]
pub struct LiveStep {
    pub id: i64,
    pub step: u32,
    pub action: Action,
    pub pose: Pose,
    pub plan: Option<u32>,
    pub ms: f64,
    /// Set on the episode's last message.
    pub status: Option<Status>,
    pub success: Option<bool>,
}

/// An episode waiting for a worker.
#[derive(Debug, Clone)]
pub struct Job {
    pub id: i64,
    pub benchmark: String,
    pub split: String,
    pub episode: Episode,
    pub agent: String,
    pub planner: String,
}

/// Benchmark episodes to run, in a cycle, whenever nothing is queued.
pub struct Autopilot {
    pub benchmark: String,
    pub split: String,
    pub episodes: Vec<Episode>,
    pub agent: String,
    pub planner: String,
    pub next: usize,
}

/// Counters `/metrics` reports.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Stats {
    pub episodes_done: u64,
    pub episodes_failed: u64,
    pub episodes_cancelled: u64,
    pub successes: u64,
    pub steps: u64,
    pub plans: u64,
    pub plans_failed: u64,
    pub llm_invocations: u64,
    /// The latest step latencies (ms), at most [`LATENCY_WINDOW`].
    #[serde(skip)]
    pub recent_ms: VecDeque<f64>,
}

pub const LATENCY_WINDOW: usize = 4096;

/// Every call to a remote simulator has this deadline, so that a replica cut off from
/// the network fails its episodes clearly instead of hanging them.
pub const REMOTE_DEADLINE: std::time::Duration = std::time::Duration::from_secs(10);

impl Stats {
    /// p50 and p99 over the recent window.
    pub fn latency(&self) -> (f64, f64) {
        let mut v: Vec<f64> = self.recent_ms.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        (crate::eval::percentile(&v, 0.5), crate::eval::percentile(&v, 0.99))
    }
}

pub struct Runner {
    pub store: Arc<Store>,
    /// The in-process simulator: scenes for maps, frames and failure tags, and the
    /// episodes' stepping unless `remote_sim` is set.
    pub sim: Arc<SimulatorService>,
    /// Simulator servers episodes step on instead, one replica per episode.
    remote_sim: Option<Replicas>,
    factory: AgentFactory,
    pub live: broadcast::Sender<LiveStep>,
    queue: Mutex<VecDeque<Job>>,
    wake: Condvar,
    running: Mutex<HashSet<i64>>,
    cancelled: Mutex<HashSet<i64>>,
    autopilot: Mutex<Option<Autopilot>>,
    pub stats: Mutex<Stats>,
    /// Provenance written with every episode (commit, checkpoint, noise).
    provenance: Value,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Runner {
    pub fn new(store: Arc<Store>, sim: Arc<SimulatorService>, factory: AgentFactory, provenance: Value) -> Arc<Runner> {
        Self::with_remote_sim(store, sim, None, factory, provenance)
    }

    /// As [`Runner::new`], with episodes stepping on the simulator servers `remote_sim`
    /// names (the local one still draws maps and frames: the worlds are the same).
    pub fn with_remote_sim(store: Arc<Store>, sim: Arc<SimulatorService>, remote_sim: Option<Replicas>, factory: AgentFactory, provenance: Value) -> Arc<Runner> {
        Arc::new(Runner {
            store,
            sim,
            remote_sim,
            factory,
            live: broadcast::channel(1024).0,
            queue: Mutex::new(VecDeque::new()),
            wake: Condvar::new(),
            running: Mutex::new(HashSet::new()),
            cancelled: Mutex::new(HashSet::new()),
            autopilot: Mutex::new(None),
            stats: Mutex::new(Stats::default()),
            provenance,
        })
    }

    pub fn set_autopilot(&self, a: Option<Autopilot>) {
        *lock(&self.autopilot) = a;
        self.wake.notify_all();
    }

    /// Checks that an agent can be made (so a bad request fails at once, not in a worker).
    pub fn check_agent(&self, agent: &str, planner: &str) -> Result<(), ServiceError> {
        (self.factory)(agent, planner).map(drop)
    }

    /// Queues an episode: it is stored as `queued` at once and its id returned.
    pub fn submit(&self, benchmark: &str, split: &str, episode: Episode, agent: &str, planner: &str) -> Result<i64, ServiceError> {
        let rec = self.record(benchmark, split, &episode, agent, planner, Status::Queued);
        let id = self.store.create(&rec).map_err(|e| ServiceError::Internal(e.to_string()))?;
        lock(&self.queue).push_back(Job { id, benchmark: benchmark.into(), split: split.into(), episode, agent: agent.into(), planner: planner.into() });
        self.wake.notify_one();
        Ok(id)
    }

    /// Asks a queued or running episode to stop; false if it is neither.
    pub fn cancel(&self, id: i64) -> bool {
        let queued = lock(&self.queue).iter().any(|j| j.id == id);
        let running = lock(&self.running).contains(&id);
        if queued || running {
            lock(&self.cancelled).insert(id);
        }
        queued || running
    }

    /// Episodes queued and running now.
    pub fn load(&self) -> (usize, usize) {
        (lock(&self.queue).len(), lock(&self.running).len())
    }

    fn record(&self, benchmark: &str, split: &str, episode: &Episode, agent: &str, planner: &str, status: Status) -> EpisodeRecord {
        EpisodeRecord {
            id: None,
            run: None,
            benchmark: benchmark.into(),
            split: split.into(),
            agent: agent.into(),
            planner: planner.into(),
            status,
            episode: episode.clone(),
            metrics: None,
            actions: Vec::new(),
            poses: Vec::new(),
            trace: None,
            step_ms: Vec::new(),
            setup_ms: None,
            provenance: self.provenance.clone(),
            error: None,
        }
    }

    /// The next job: the queue's head, else the autopilot's next episode, else wait.
    fn next_job(&self) -> Job {
        let mut q = lock(&self.queue);
        loop {
            if let Some(j) = q.pop_front() {
                return j;
            }
            let auto = lock(&self.autopilot).as_mut().filter(|a| !a.episodes.is_empty()).map(|a| {
                let ep = a.episodes[a.next % a.episodes.len()].clone();
                a.next += 1;
                (a.benchmark.clone(), a.split.clone(), ep, a.agent.clone(), a.planner.clone())
            });
            if let Some((b, s, ep, agent, planner)) = auto {
                drop(q);
                match self.store.create(&self.record(&b, &s, &ep, &agent, &planner, Status::Queued)) {
                    Ok(id) => return Job { id, benchmark: b, split: s, episode: ep, agent, planner },
                    Err(e) => tracing::error!(target: "sagenav::runner", "storing an autopilot episode: {e}"),
                }
                q = lock(&self.queue);
                continue;
            }
            q = self.wake.wait(q).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Starts `n` worker threads, each with its own single-threaded runtime.
    pub fn spawn_workers(self: &Arc<Self>, n: usize) {
        for k in 0..n.max(1) {
            let me = self.clone();
            std::thread::Builder::new()
                .name(format!("sagenav-episodes-{k}"))
                .spawn(move || {
                    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a worker runtime");
                    loop {
                        let job = me.next_job();
                        // Every call the episode makes carries its trace id.
                        let _trace = domain::trace::enter(Some(format!("ep-{}", job.id).into()));
                        rt.block_on(me.run_job(job));
                    }
                })
                .expect("spawning an episode worker");
        }
    }

    /// Runs one job to its end and stores it; every outcome is written, errors included.
    pub async fn run_job(&self, job: Job) {
        let id = job.id;
        if lock(&self.cancelled).remove(&id) {
            self.finish(&job, Status::Cancelled, None, None);
            return;
        }
        lock(&self.running).insert(id);
        let _ = self.store.set_status(id, Status::Running);
        let span = tracing::info_span!("episode", trace_id = %format!("ep-{id}"), scene = %job.episode.scene, target = %job.episode.target);
        // Where the episode ran (the replicas it was given), kept whatever the outcome.
        let mut placement = serde_json::Map::new();
        let outcome = tracing::Instrument::instrument(self.drive(&job, &mut placement), span).await;
        lock(&self.running).remove(&id);
        let cancelled = lock(&self.cancelled).remove(&id);
        let (status, rec, error) = match outcome {
            Ok(rec) => (if cancelled { Status::Cancelled } else { Status::Done }, Some(rec), None),
            Err(e) => {
                tracing::warn!(target: "sagenav::runner", "episode {id} failed: {e}");
                (Status::Failed, None, Some(e.to_string()))
            }
        };
        let mut rec = rec.unwrap_or_else(|| self.record(&job.benchmark, &job.split, &job.episode, &job.agent, &job.planner, status));
        if let Value::Object(p) = &mut rec.provenance {
            p.extend(placement);
        }
        self.finish(&job, status, Some(rec), error);
    }

    async fn drive(&self, job: &Job, placement: &mut serde_json::Map<String, Value>) -> Result<EpisodeRecord, ServiceError> {
        let remote = match &self.remote_sim {
            Some(r) => {
                let addr = r.pick()?;
                placement.insert("simulator".into(), Value::String(addr.to_string()));
                Some(sim::grpc::SimulatorClient::connect(&format!("http://{addr}"), REMOTE_DEADLINE).await?)
            }
            None => None,
        };
        let sim: &dyn domain::Simulator = match &remote {
            Some(c) => c,
            None => self.sim.as_ref(),
        };
        let mut agent = (self.factory)(&job.agent, &job.planner)?;
        let out = self.episode(sim, agent.as_mut(), job).await;
        // A remote policy picks its replica when it first acts: record it either way.
        if let Some(a) = agent.policy_addr() {
            placement.insert("policy".into(), Value::String(a.trim_start_matches("http://").to_string()));
        }
        if let Some(a) = agent.graph_addr() {
            placement.insert("scene_graph".into(), Value::String(a.trim_start_matches("http://").to_string()));
        }
        // Sessions and graphs on servers end with the episode, whatever its outcome.
        if let Err(e) = agent.finish().await {
            tracing::warn!(target: "sagenav::runner", "episode {}: releasing its server state: {e}", job.id);
        }
        out
    }

    async fn episode(&self, sim: &dyn domain::Simulator, agent: &mut dyn Agent, job: &Job) -> Result<EpisodeRecord, ServiceError> {
        agent.reset(&job.episode);
        let t = Instant::now();
        let mut task = Task::start(sim, job.episode.clone()).await?;
        agent.begin(sim, task.session(), &job.episode).await?;
        let setup_ms = t.elapsed().as_secs_f64() * 1000.0;
        let mut step_ms = Vec::new();
        while !task.is_over() && !lock(&self.cancelled).contains(&job.id) {
            let t = Instant::now();
            let action = agent.act(sim, task.session(), &job.episode).await?;
            task.step(action).await?;
            let ms = t.elapsed().as_secs_f64() * 1000.0;
            step_ms.push(ms);
            {
                let mut s = lock(&self.stats);
                s.steps += 1;
                s.recent_ms.push_back(ms);
                if s.recent_ms.len() > LATENCY_WINDOW {
                    s.recent_ms.pop_front();
                }
            }
            let plan = agent.current_plan();
            let _ = self.live.send(LiveStep { id: job.id, step: task.steps(), action, pose: task.pose(), plan, ms, status: None, success: None });
        }
        let (mut metrics, actions, poses) = task.finish().await?;
        metrics.failure = crate::failure::classify(&*self.sim.scenes_store().get(&job.episode.scene)?, &job.episode, &actions, &poses, metrics.success);
        let trace = agent.trace();
        let mut rec = self.record(&job.benchmark, &job.split, &job.episode, &job.agent, &job.planner, Status::Done);
        rec.metrics = Some(metrics);
        rec.actions = actions;
        rec.poses = poses;
        rec.trace = trace;
        rec.step_ms = step_ms;
        rec.setup_ms = Some(setup_ms);
        Ok(rec)
    }

    fn finish(&self, job: &Job, status: Status, rec: Option<EpisodeRecord>, error: Option<String>) {
        let mut rec = rec.unwrap_or_else(|| self.record(&job.benchmark, &job.split, &job.episode, &job.agent, &job.planner, status));
        rec.status = status;
        rec.error = error;
        let success = rec.metrics.as_ref().map(|m| m.success);
        {
            let mut s = lock(&self.stats);
            match status {
                Status::Done => s.episodes_done += 1,
                Status::Failed => s.episodes_failed += 1,
                _ => s.episodes_cancelled += 1,
            }
            s.successes += u64::from(status == Status::Done && success == Some(true));
            if let Some(t) = &rec.trace {
                s.plans += t.plans.len() as u64;
                s.plans_failed += t.plans.iter().filter(|p| p.error.is_some()).count() as u64;
                s.llm_invocations += t.plans.iter().map(|p| p.llm_invocations as u64).sum::<u64>();
            }
        }
        if let Err(e) = self.store.complete(job.id, &rec) {
            tracing::error!(target: "sagenav::runner", "storing episode {}: {e}", job.id);
        }
        let last = rec.poses.last().copied().unwrap_or(job.episode.start);
        let _ = self.live.send(LiveStep { id: job.id, step: rec.actions.len() as u32, action: rec.actions.last().copied().unwrap_or(Action::Done), pose: last, plan: None, ms: 0.0, status: Some(status), success });
    }
}
