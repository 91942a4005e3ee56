//! The evaluation loop: runs an agent over a list of episodes through the task and
//! reports the paper's summaries. Everything outside `timing` is a pure function of
//! the inputs; wall-clock figures live only in `timing`.

use std::time::Instant;

use domain::{Episode, Simulator};
use serde::Serialize;
use serde_json::{json, Value};

use crate::agents::{Agent, Trace};
use crate::store::{EpisodeRecord, Status, Store};
use crate::metrics::{Bucket, EpisodeMetrics, Summary};
use crate::task::{Task, TaskError};

/// What identifies an evaluation run in its report.
#[derive(Debug, Clone, Serialize)]
pub struct EvalOptions {
    pub benchmark: String,
    pub split: String,
    pub seed: u64,
    pub zero_shot: bool,
    pub commit: String,
    pub episodes_version: String,
    pub noise: String,
    /// For learned agents: the checkpoint (path, SHA-256), variant and planner.
    pub policy: Option<Value>,
}

/// The result of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalReport {
    pub options: EvalOptions,
    pub agent: String,
    pub metrics: Vec<EpisodeMetrics>,
    pub wall_s: f64,
    pub step_latency_ms: Vec<f64>,
    /// Per episode, milliseconds from opening its simulator session to its first step:
    /// the agent's [`Agent::begin`], with the first observation. A resumed episode's is
    /// the one stored when it ran (none if it ran before setups were stored).
    pub setup_ms: Vec<f64>,
    /// Per episode, the planning agent's plans and which one each step used.
    pub traces: Vec<Option<Trace>>,
    /// Per episode, its target.
    pub targets: Vec<domain::Category>,
    /// Episodes taken from the database, finished by an earlier run of this configuration.
    pub resumed: usize,
    /// The run's key in the database, if one was used.
    pub run: Option<String>,
}

/// The `q` quantile (nearest rank) of an ascending slice; 0 when empty.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

impl EvalReport {
    pub fn summary(&self, bucket: Bucket) -> Summary {
        Summary::of(&self.metrics, bucket)
    }

    /// The report as the CLI's `--json` prints it.
    pub fn to_json(&self) -> Value {
        let mut lat = self.step_latency_ms.clone();
        lat.sort_by(f64::total_cmp);
        let mut setup = self.setup_ms.clone();
        setup.sort_by(f64::total_cmp);
        let steps: u64 = self.metrics.iter().map(|m| m.steps as u64).sum();
        let n = self.metrics.len().max(1) as f64;
        let plans = self.traces.iter().flatten().map(|t| t.plans.len()).sum::<usize>() as f64;
        let llm = self.traces.iter().flatten().flat_map(|t| &t.plans).map(|p| p.llm_invocations as u64).sum::<u64>() as f64;
        let summary_llm = self.traces.iter().flatten().flat_map(|t| &t.plans).map(|p| p.summary_invocations as u64).sum::<u64>() as f64;
        let failed = self.traces.iter().flatten().flat_map(|t| &t.plans).filter(|p| p.error.is_some()).count();
        let round = |v: f64| (v * 1000.0).round() / 1000.0;
        let mut per_category = serde_json::Map::new();
        for &c in domain::Category::targets() {
            let ms: Vec<EpisodeMetrics> = self.metrics.iter().zip(&self.targets).filter(|(_, t)| **t == c).map(|(m, _)| m.clone()).collect();
            if !ms.is_empty() {
                let s = Summary::of(&ms, Bucket::All);
                per_category.insert(c.name().into(), json!({ "episodes": s.episodes, "sr": s.sr, "sr_ci95": s.sr_ci95, "spl": s.spl }));
            }
        }
        json!({
            "benchmark": self.options.benchmark,
            "split": self.options.split,
            "agent": self.agent,
            "episodes": self.metrics.len(),
            "seed": self.options.seed,
            "zero_shot": self.options.zero_shot,
            "all": self.summary(Bucket::All),
            "long": self.summary(Bucket::Long),
            "long_m": self.summary(Bucket::LongM),
            "per_category": per_category,
            "failure_modes": crate::failure::FailureMode::ALL.iter().map(|f| (f.name().to_string(), json!(self.metrics.iter().filter(|m| m.failure == Some(*f)).count()))).collect::<serde_json::Map<_, _>>(),
            "planner_requests_per_episode": round(plans / n),
            "llm_invocations_per_episode": round(llm / n),
            "summary_invocations_per_episode": round(summary_llm / n),
            "failed_plans": failed,
            "run": self.run,
            "provenance": {
                "commit": self.options.commit,
                "episodes_version": self.options.episodes_version,
                "noise": self.options.noise,
                "policy": self.options.policy,
            },
            "timing": {
                "wall_s": (self.wall_s * 1000.0).round() / 1000.0,
                "resumed_episodes": self.resumed,
                "steps": steps,
                "steps_per_sec": if self.wall_s > 0.0 { (steps as f64 / self.wall_s).round() } else { 0.0 },
                "step_latency_ms": { "p50": percentile(&lat, 0.5), "p99": percentile(&lat, 0.99) },
                "setup_ms": { "p50": percentile(&setup, 0.5), "p99": percentile(&setup, 0.99), "episodes": setup.len() },
            },
        })
    }

    /// A table in the paper's layout: SR, SPL, DTS for ALL, L≥5 and L≥5m.
    pub fn to_table(&self) -> String {
        let (a, l, m) = (self.summary(Bucket::All), self.summary(Bucket::Long), self.summary(Bucket::LongM));
        let mut s = String::new();
        s.push_str(&format!(
            "{} {} — {} episodes, agent {}{}\n\n",
            self.options.benchmark,
            self.options.split,
            self.metrics.len(),
            self.agent,
            if self.options.zero_shot { " (zero-shot: unseen targets)" } else { "" }
        ));
        s.push_str("| Method | ALL SR(%) | ALL SPL(%) | ALL DTS(m) | L≥5 SR(%) | L≥5 SPL(%) | L≥5 DTS(m) | L≥5m SR(%) | L≥5m SPL(%) | L≥5m DTS(m) |\n");
        s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        s.push_str(&format!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            self.agent, a.sr, a.spl, a.dts, l.sr, l.spl, l.dts, m.sr, m.spl, m.dts
        ));
        s.push_str(&format!(
            "\nmetric SPL {:.2}%; mean optimal steps {:.2}, mean steps {:.2}; L≥5: {} episodes, L≥5m: {}\n",
            a.spl_metric, a.optimal_steps_mean, a.steps_mean, l.episodes, m.episodes
        ));
        s
    }
}

impl EvalOptions {
    /// What identifies a run in the database: everything that decides its results.
    /// The commit is provenance, not identity, so a rebuilt binary resumes a run; so is
    /// where the checkpoint lies (its SHA-256 is the identity), so a run resumes from
    /// another clone or through a policy server serving the same weights.
    pub fn run_config(&self, agent: &str) -> Value {
        let mut v = serde_json::to_value(self).expect("serializable");
        if let Some(o) = v.as_object_mut() {
            o.remove("commit");
            if let Some(p) = o.get_mut("policy").and_then(Value::as_object_mut) {
                p.remove("checkpoint");
            }
            o.insert("agent".into(), agent.into());
        }
        v
    }
}

/// Runs `agent` over `episodes`; `progress(done, total)` after each episode.
pub async fn evaluate(
    sim: &dyn Simulator,
    agent: &mut dyn Agent,
    episodes: &[Episode],
    options: EvalOptions,
    progress: impl FnMut(usize, usize),
) -> Result<EvalReport, TaskError> {
    evaluate_stored(sim, agent, episodes, options, None, progress).await
}

/// [`evaluate`], writing each finished episode to `store` as it ends and skipping the
/// episodes an earlier run of the same configuration finished.
pub async fn evaluate_stored(
    sim: &dyn Simulator,
    agent: &mut dyn Agent,
    episodes: &[Episode],
    options: EvalOptions,
    store: Option<&Store>,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalReport, TaskError> {
    let started = Instant::now();
    let run = store.map(|s| s.ensure_run(&options.run_config(agent.name()))).transpose()?;
    let mut finished = match (store, &run) {
        (Some(s), Some(r)) => s.finished(r)?,
        _ => Default::default(),
    };
    let planner = options.policy.as_ref().and_then(|p| p["planner"].as_str()).unwrap_or("none").to_string();
    let provenance = serde_json::json!({ "commit": options.commit, "episodes_version": options.episodes_version, "noise": options.noise, "policy": options.policy });
    let mut metrics = Vec::with_capacity(episodes.len());
    let mut lat = Vec::new();
    let mut setup_ms = Vec::new();
    let mut traces = Vec::with_capacity(episodes.len());
    let mut resumed = 0;
    // The scenes, generated here as the simulator generates them, tell the failure modes.
    let scenes = sim::SceneStore::new();
    for (k, ep) in episodes.iter().enumerate() {
        if let Some(done) = finished.remove(&ep.id) {
            // Its latencies as measured when it ran: a resumed run reports every step's.
            lat.extend(done.step_ms);
            setup_ms.extend(done.setup_ms);
            metrics.push(done.metrics);
            traces.push(done.trace);
            resumed += 1;
            progress(k + 1, episodes.len());
            continue;
        }
        agent.reset(ep);
        let t = Instant::now();
        let mut task = Task::start(sim, ep.clone()).await?;
        agent.begin(sim, task.session(), ep).await?;
        let setup = t.elapsed().as_secs_f64() * 1000.0;
        setup_ms.push(setup);
        let mut step_ms = Vec::new();
        while !task.is_over() {
            let t = Instant::now();
            let action = agent.act(sim, task.session(), ep).await?;
            task.step(action).await?;
            step_ms.push(t.elapsed().as_secs_f64() * 1000.0);
        }
        let (mut m, actions, poses) = task.finish().await?;
        m.failure = crate::failure::classify(&*scenes.get(&ep.scene)?, ep, &actions, &poses, m.success);
        let trace = agent.trace();
        if let Err(e) = agent.finish().await {
            tracing::warn!("episode {}: releasing its server state: {e}", ep.id);
        }
        if let Some(s) = store {
            s.insert(&EpisodeRecord {
                id: None,
                run: run.clone(),
                benchmark: options.benchmark.clone(),
                split: options.split.clone(),
                agent: agent.name().to_string(),
                planner: planner.clone(),
                status: Status::Done,
                episode: ep.clone(),
                metrics: Some(m.clone()),
                actions,
                poses,
                trace: trace.clone(),
                step_ms: step_ms.clone(),
                setup_ms: Some(setup),
                provenance: provenance.clone(),
                error: None,
            })?;
        }
        lat.extend(step_ms);
        metrics.push(m);
        traces.push(trace);
        progress(k + 1, episodes.len());
    }
    Ok(EvalReport { options, agent: agent.name().to_string(), metrics, wall_s: started.elapsed().as_secs_f64(), step_latency_ms: lat, setup_ms, traces, targets: episodes.iter().map(|e| e.target).collect(), resumed, run })
}
