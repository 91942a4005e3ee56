//! Training the policy, stage one: imitation of the shortest-path expert with DAgger.
//!
//! Each episode runs the whole control loop as at test time: observe → detect →
//! integrate into a graph built online → plan (the heuristic planner, so training never
//! waits on an LLM; replanned every [`REPLAN_EVERY`] steps and when the waypoint is
//! reached) → policy step. At every visited state the expert's action is recorded. The
//! action taken is the expert's with probability β (decaying per iteration), else the
//! policy's own, so later iterations learn to recover from the policy's mistakes. The
//! loss is the cross-entropy against the expert over whole episodes, back-propagated
//! through the LSTM. A3C fine-tuning (stage two) is not implemented yet.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Instant;

use candle::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use domain::{Action, Episode, ObserveOptions, ServiceError};
use planner::{PlanRequest, Planner};
use policy::{semantic_map, GraphInput, Policy, Recurrent, WaypointInput};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scenegraph::{Embedder, GraphConfig, NoiseConfig, Perceiver, SceneGraph, SubgraphConfig};
use serde::Serialize;
use sim::oracle::transition;
use sim::SimulatorService;

/// Steps between replans.
pub const REPLAN_EVERY: u32 = 20;
/// A waypoint this close (metres, on the floor) counts as reached.
pub const WAYPOINT_REACHED_M: f32 = 1.0;

/// One recorded step: what the policy saw and what the expert did.
pub struct StepRecord {
    pub visual: Vec<f32>,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
    pub expert: usize,
}

/// One episode's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub episode: String,
    pub success: bool,
    pub steps: u32,
}

fn internal(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(e.to_string())
}

fn action_index(a: Action) -> usize {
    Action::ALL.iter().position(|&b| b == a).expect("action in ALL")
}

/// Runs the control loop for one episode. With `beta = 1` the expert drives (and the
/// policy still sees every step); with `beta = 0` the policy's greedy action does.
pub fn run_episode(
    sim: &SimulatorService,
    encoder: &Arc<dyn Embedder>,
    planner: &Planner,
    net: &Policy,
    ep: &Episode,
    beta: f32,
    rng: &mut ChaCha8Rng,
    record: Option<&mut Vec<StepRecord>>,
) -> Result<Outcome, ServiceError> {
    let scene = sim.scenes_store().get(&ep.scene)?;
    let world = &scene.world;
    let field = scene.field(ep.target);
    let mut s = scene.state(&ep.start)?;
    let mut graph = SceneGraph::new(GraphConfig::default(), encoder.clone());
    let mut perceiver = Perceiver::new(NoiseConfig::off(), sim::fnv1a(ep.id.as_bytes()));
    let options = ObserveOptions { resolution: 64, frame: false };
    let q = encoder.embed(ep.target.name()).map_err(internal)?;
    let dim = encoder.dim();
    let mut state: Recurrent = net.initial_state().map_err(internal)?;
    let mut waypoints: Vec<(Vec<f32>, [f32; 3])> = Vec::new();
    let mut last_plan: Option<u32> = None;
    let mut records = record;
    let visited = BTreeSet::new();
    for t in 0..ep.t_max {
        let (features, _) = sim.observe_state(&scene, s, options)?;
        let pose = world.grid.pose(s);
        let dets = perceiver.detect(&features, &pose);
        graph.integrate(&pose, &dets, &features.scan).map_err(internal)?;
        let sub = graph.subgraph(ep.target.name(), &SubgraphConfig::default()).map_err(internal)?;
        // Drop reached waypoints; replan when none is left or the plan is old.
        let here = [pose.x, 0.0, pose.z];
        waypoints.retain(|(_, p)| ((p[0] - here[0]).powi(2) + (p[2] - here[2]).powi(2)).sqrt() > WAYPOINT_REACHED_M);
        if waypoints.is_empty() || last_plan.is_none_or(|p| t - p >= REPLAN_EVERY) {
            let (plan, _) = planner.plan(&PlanRequest { target: ep.target, target_embedding: &q, subgraph: &sub, agent: here, visited: &visited });
            let emb = |id: Option<u64>| id.and_then(|id| sub.nodes.iter().find(|n| n.node.id == id)).map(|n| n.node.embedding.clone());
            waypoints = plan.waypoints.iter().map(|w| (if w.is_virtual { q.to_vec() } else { emb(w.node).unwrap_or_else(|| q.to_vec()) }, w.position)).collect();
            last_plan = Some(t);
        }
        let waypoint = match waypoints.first() {
            Some((e, p)) => WaypointInput::new(e, &pose, *p),
            None => WaypointInput::target_only(&q),
        };
        let visual = semantic_map(&features, encoder.as_ref()).map_err(internal)?;
        let gi = GraphInput::from_subgraph(&sub, &pose, dim);
        let out = net.step(&visual, &gi, &waypoint, &state, false).map_err(internal)?;
        state = out.state;
        let expert = field.expert(world, s).unwrap_or(Action::Done);
        let action = if rng.random::<f32>() < beta { expert } else { Action::ALL[policy::argmax(&out.logits).map_err(internal)?] };
        if let Some(r) = records.as_deref_mut() {
            r.push(StepRecord { visual, graph: gi, waypoint, expert: action_index(expert) });
        }
        if action == Action::Done {
            return Ok(Outcome { episode: ep.id.clone(), success: field.distance(s) == Some(0), steps: t + 1 });
        }
        s = transition(world, s, action).0;
    }
    Ok(Outcome { episode: ep.id.clone(), success: false, steps: ep.t_max })
}

/// Cross-entropy of the policy against the expert over one episode's steps, unrolled
/// through the LSTM from its initial state.
pub fn episode_loss(net: &Policy, steps: &[StepRecord]) -> candle::Result<Tensor> {
    let mut state = net.initial_state()?;
    let mut logits = Vec::with_capacity(steps.len());
    for r in steps {
        let out = net.step(&r.visual, &r.graph, &r.waypoint, &state, true)?;
        state = out.state;
        logits.push(out.logits);
    }
    let logits = Tensor::cat(&logits, 0)?;
    let targets: Vec<u32> = steps.iter().map(|r| r.expert as u32).collect();
    candle_nn::loss::cross_entropy(&logits, &Tensor::new(targets.as_slice(), &Device::Cpu)?)
}

/// Settings of the imitation stage.
#[derive(Debug, Clone, Serialize)]
pub struct DaggerConfig {
    pub iterations: usize,
    pub episodes_per_iteration: usize,
    /// β at iteration i is `beta0 · decay^i`.
    pub beta0: f32,
    pub decay: f32,
    pub lr: f64,
    pub seed: u64,
}

/// What one iteration measured.
#[derive(Debug, Clone, Serialize)]
pub struct IterationReport {
    pub iteration: usize,
    pub beta: f32,
    pub steps: usize,
    pub mean_loss: f32,
    pub rollout_steps_per_s: f64,
    pub train_steps_per_s: f64,
    /// Success rate of this iteration's episodes (expert and policy actions mixed by β).
    pub rollout_success: f32,
}

/// DAgger over `episodes` (cycled), calling `progress` after each iteration.
pub fn dagger(
    sim: &SimulatorService,
    encoder: &Arc<dyn Embedder>,
    planner: &Planner,
    net: &Policy,
    vars: &candle_nn::VarMap,
    episodes: &[Episode],
    cfg: &DaggerConfig,
    mut progress: impl FnMut(&IterationReport),
) -> Result<Vec<IterationReport>, ServiceError> {
    let mut opt = AdamW::new(vars.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() }).map_err(internal)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut reports = Vec::new();
    let mut next = 0usize;
    for it in 0..cfg.iterations {
        let beta = cfg.beta0 * cfg.decay.powi(it as i32);
        let (mut steps, mut loss_sum, mut successes) = (0usize, 0.0f32, 0usize);
        let (mut rollout_s, mut train_s) = (0.0f64, 0.0f64);
        for _ in 0..cfg.episodes_per_iteration {
            let ep = &episodes[next % episodes.len()];
            next += 1;
            let mut rec = Vec::new();
            let t0 = Instant::now();
            let o = run_episode(sim, encoder, planner, net, ep, beta, &mut rng, Some(&mut rec))?;
            rollout_s += t0.elapsed().as_secs_f64();
            successes += usize::from(o.success);
            let t1 = Instant::now();
            let loss = episode_loss(net, &rec).map_err(internal)?;
            opt.backward_step(&loss).map_err(internal)?;
            train_s += t1.elapsed().as_secs_f64();
            loss_sum += loss.to_scalar::<f32>().map_err(internal)? * rec.len() as f32;
            steps += rec.len();
        }
        let r = IterationReport {
            iteration: it,
            beta,
            steps,
            mean_loss: loss_sum / steps.max(1) as f32,
            rollout_steps_per_s: steps as f64 / rollout_s.max(1e-9),
            train_steps_per_s: steps as f64 / train_s.max(1e-9),
            rollout_success: successes as f32 / cfg.episodes_per_iteration.max(1) as f32,
        };
        progress(&r);
        reports.push(r);
    }
    Ok(reports)
}

/// Success rate of the policy alone (β = 0) over `episodes`.
pub fn evaluate_policy(sim: &SimulatorService, encoder: &Arc<dyn Embedder>, planner: &Planner, net: &Policy, episodes: &[Episode], seed: u64) -> Result<Vec<Outcome>, ServiceError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    episodes.iter().map(|ep| run_episode(sim, encoder, planner, net, ep, 0.0, &mut rng, None)).collect()
}
