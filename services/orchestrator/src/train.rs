//! Training the policy, stage one: imitation of the shortest-path expert with DAgger.
//!
//! Each episode runs the whole control loop as at test time: observe → detect →
//! integrate into a graph built online → plan (the heuristic planner, so training never
//! waits on an LLM; replanned every [`REPLAN_EVERY`] steps and when the waypoint is
//! reached) → policy step. At every visited state the expert's action is recorded. The
//! action taken is the expert's with probability β (decaying per iteration), else the
//! policy's own, so later iterations learn to recover from the policy's mistakes. The
//! loss is the cross-entropy against the expert over whole episodes, back-propagated
//! through the LSTM. DAgger's dataset aggregation is not implemented yet: each update
//! uses the latest episode only. Stage two, [`a3c`], fine-tunes with asynchronous workers.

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

/// The parts every training episode runs on: the simulator, the text encoder and the
/// (heuristic or cached) planner.
#[derive(Clone, Copy)]
pub struct Harness<'a> {
    pub sim: &'a SimulatorService,
    pub encoder: &'a Arc<dyn Embedder>,
    pub planner: &'a Planner,
}

/// What the policy sees at one step.
pub struct Seen {
    pub visual: Vec<f32>,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
    /// The expert's action here (Done in a success state).
    pub expert: Action,
}

/// One episode's world as the control loop drives it: observe → detect → integrate →
/// plan (heuristic; every [`REPLAN_EVERY`] steps or when the waypoint is reached), and
/// the task's reward and termination (DESIGN.md §7).
pub struct EpisodeEnv<'a> {
    sim: &'a SimulatorService,
    encoder: &'a Arc<dyn Embedder>,
    planner: &'a Planner,
    ep: &'a Episode,
    scene: Arc<sim::Scene>,
    field: Arc<sim::oracle::DistanceField>,
    s: sim::State,
    graph: SceneGraph,
    perceiver: Perceiver,
    q: Arc<[f32]>,
    waypoints: Vec<(Vec<f32>, [f32; 3])>,
    last_plan: Option<u32>,
    pub t: u32,
    pub done: bool,
    pub success: bool,
}

/// The reward's distance coefficient λ.
pub const REWARD_LAMBDA: f32 = 0.1;

impl<'a> EpisodeEnv<'a> {
    pub fn new(h: Harness<'a>, ep: &'a Episode) -> Result<Self, ServiceError> {
        let Harness { sim, encoder, planner } = h;
        let scene = sim.scenes_store().get(&ep.scene)?;
        let field = scene.field(ep.target);
        let s = scene.state(&ep.start)?;
        let q = encoder.embed(ep.target.name()).map_err(internal)?;
        Ok(EpisodeEnv {
            sim,
            encoder,
            planner,
            ep,
            scene,
            field,
            s,
            graph: SceneGraph::new(GraphConfig::default(), encoder.clone()),
            perceiver: Perceiver::new(NoiseConfig::off(), sim::fnv1a(ep.id.as_bytes())),
            q,
            waypoints: Vec::new(),
            last_plan: None,
            t: 0,
            done: false,
            success: false,
        })
    }

    /// Observes, updates the graph and the plan, and returns the policy's inputs.
    pub fn observe(&mut self) -> Result<Seen, ServiceError> {
        let world = &self.scene.world;
        let (features, _) = self.sim.observe_state(&self.scene, self.s, ObserveOptions { resolution: 64, frame: false })?;
        let pose = world.grid.pose(self.s);
        let dets = self.perceiver.detect(&features, &pose);
        self.graph.integrate(&pose, &dets, &features.scan).map_err(internal)?;
        let sub = self.graph.subgraph(self.ep.target.name(), &SubgraphConfig::default()).map_err(internal)?;
        let here = [pose.x, 0.0, pose.z];
        self.waypoints.retain(|(_, p)| ((p[0] - here[0]).powi(2) + (p[2] - here[2]).powi(2)).sqrt() > WAYPOINT_REACHED_M);
        if self.waypoints.is_empty() || self.last_plan.is_none_or(|p| self.t - p >= REPLAN_EVERY) {
            let visited = BTreeSet::new();
            let (plan, _) = self.planner.plan(&PlanRequest { target: self.ep.target, target_embedding: &self.q, subgraph: &sub, agent: here, visited: &visited });
            let emb = |id: Option<u64>| id.and_then(|id| sub.nodes.iter().find(|n| n.node.id == id)).map(|n| n.node.embedding.clone());
            self.waypoints = plan.waypoints.iter().map(|w| (if w.is_virtual { self.q.to_vec() } else { emb(w.node).unwrap_or_else(|| self.q.to_vec()) }, w.position)).collect();
            self.last_plan = Some(self.t);
        }
        let waypoint = match self.waypoints.first() {
            Some((e, p)) => WaypointInput::new(e, &pose, *p),
            None => WaypointInput::target_only(&self.q),
        };
        Ok(Seen {
            visual: semantic_map(&features, self.encoder.as_ref()).map_err(internal)?,
            graph: GraphInput::from_subgraph(&sub, &pose, self.encoder.dim()),
            waypoint,
            expert: self.field.expert(world, self.s).unwrap_or(Action::Done),
        })
    }

    /// Takes an action; returns the reward
    /// `5·[Done in success] + 0.01·[MoveAhead moved] + max(λ·Δd, 0) − 0.01·[not a success end]`.
    pub fn step(&mut self, action: Action) -> f32 {
        self.t += 1;
        if action == Action::Done {
            self.done = true;
            self.success = self.field.distance(self.s) == Some(0);
            return if self.success { 5.0 } else { -0.01 };
        }
        let before = self.field.metres[self.s.cell as usize];
        let (next, moved) = transition(&self.scene.world, self.s, action);
        self.s = next;
        let after = self.field.metres[self.s.cell as usize];
        let progress = if before.is_finite() && after.is_finite() { (REWARD_LAMBDA * (before - after)).max(0.0) } else { 0.0 };
        let fwd = if action == Action::MoveAhead && moved { 0.01 } else { 0.0 };
        if self.t >= self.ep.t_max {
            self.done = true;
        }
        fwd + progress - 0.01
    }
}

/// Runs the control loop for one episode. With `beta = 1` the expert drives (and the
/// policy still sees every step); with `beta = 0` the policy's greedy action does.
pub fn run_episode(
    h: Harness<'_>,
    net: &Policy,
    ep: &Episode,
    beta: f32,
    rng: &mut ChaCha8Rng,
    mut record: Option<&mut Vec<StepRecord>>,
) -> Result<Outcome, ServiceError> {
    let mut env = EpisodeEnv::new(h, ep)?;
    let mut state: Recurrent = net.initial_state().map_err(internal)?;
    while !env.done {
        let seen = env.observe()?;
        let out = net.step(&seen.visual, &seen.graph, &seen.waypoint, &state, false).map_err(internal)?;
        state = out.state;
        let action = if rng.random::<f32>() < beta { seen.expert } else { Action::ALL[policy::argmax(&out.logits).map_err(internal)?] };
        let expert = action_index(seen.expert);
        if let Some(r) = record.as_deref_mut() {
            r.push(StepRecord { visual: seen.visual, graph: seen.graph, waypoint: seen.waypoint, expert });
        }
        env.step(action);
    }
    Ok(Outcome { episode: ep.id.clone(), success: env.success, steps: env.t })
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
    h: Harness<'_>,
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
            let o = run_episode(h, net, ep, beta, &mut rng, Some(&mut rec))?;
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
pub fn evaluate_policy(h: Harness<'_>, net: &Policy, episodes: &[Episode], seed: u64) -> Result<Vec<Outcome>, ServiceError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    episodes.iter().map(|ep| run_episode(h, net, ep, 0.0, &mut rng, None)).collect()
}

/// Settings of the A3C stage (DESIGN.md §7).
#[derive(Debug, Clone, Serialize)]
pub struct A3cConfig {
    pub workers: usize,
    /// Steps per update (n-step returns, truncated back-propagation).
    pub rollout: usize,
    pub gamma: f32,
    pub value_weight: f32,
    pub entropy_weight: f32,
    pub lr: f64,
    /// Stop after this many seconds of wall clock.
    pub seconds: f64,
    pub seed: u64,
}

impl Default for A3cConfig {
    fn default() -> Self {
        A3cConfig { workers: 2, rollout: 20, gamma: 0.99, value_weight: 0.5, entropy_weight: 0.01, lr: 1e-4, seconds: 60.0, seed: 1 }
    }
}

/// What an A3C run did.
#[derive(Debug, Clone, Serialize, Default)]
pub struct A3cReport {
    pub episodes: usize,
    pub steps: usize,
    pub updates: usize,
    pub successes: usize,
    pub mean_return: f32,
    pub steps_per_s: f64,
    pub seconds: f64,
}

/// Samples an action index from logits.
fn sample(probs: &[f32], rng: &mut ChaCha8Rng) -> usize {
    let u: f32 = rng.random();
    let mut acc = 0.0;
    for (i, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len() - 1
}

/// One n-step segment's loss: policy gradient with the advantage, value regression to
/// the n-step return, minus the entropy bonus.
fn segment_loss(cfg: &A3cConfig, logits: &[Tensor], values: &[Tensor], actions: &[usize], rewards: &[f32], bootstrap: f32) -> candle::Result<Tensor> {
    let n = rewards.len();
    let mut returns = vec![0f32; n];
    let mut r = bootstrap;
    for t in (0..n).rev() {
        r = rewards[t] + cfg.gamma * r;
        returns[t] = r;
    }
    let logits = Tensor::cat(logits, 0)?; // (n, 6)
    let values = Tensor::cat(values, 0)?.flatten_all()?; // (n,)
    let logp = candle_nn::ops::log_softmax(&logits, 1)?;
    let probs = logp.exp()?;
    let idx = Tensor::new(actions.iter().map(|&a| a as u32).collect::<Vec<_>>().as_slice(), &Device::Cpu)?.unsqueeze(1)?;
    let chosen = logp.gather(&idx, 1)?.flatten_all()?;
    let ret = Tensor::new(returns.as_slice(), &Device::Cpu)?;
    let adv = (&ret - &values)?;
    let policy_loss = (chosen * adv.detach())?.neg()?.mean_all()?;
    let value_loss = (adv.sqr()?.mean_all()? * 0.5)?;
    let entropy = (probs * &logp)?.sum_keepdim(1)?.neg()?.mean_all()?;
    policy_loss + (value_loss * cfg.value_weight as f64)? - (entropy * cfg.entropy_weight as f64)?
}

/// A3C: `workers` threads share the network and one Adam; each plays episodes, and every
/// `rollout` steps (or at the episode's end) computes its segment's gradient and applies
/// it under the optimizer's lock. Stops after `cfg.seconds`.
pub fn a3c(
    h: Harness<'_>,
    net: &Policy,
    vars: &candle_nn::VarMap,
    episodes: &[Episode],
    cfg: &A3cConfig,
) -> Result<A3cReport, ServiceError> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let opt = Mutex::new(AdamW::new(vars.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() }).map_err(internal)?);
    let next = AtomicUsize::new(0);
    let report = Mutex::new((A3cReport::default(), 0f32));
    let t0 = Instant::now();
    let first_error: Mutex<Option<ServiceError>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for w in 0..cfg.workers.max(1) {
            let (opt, next, report, first_error) = (&opt, &next, &report, &first_error);
            scope.spawn(move || {
                let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(w as u64 * 7919));
                let mut run = || -> Result<(), ServiceError> {
                    while t0.elapsed().as_secs_f64() < cfg.seconds {
                        let ep = &episodes[next.fetch_add(1, Ordering::Relaxed) % episodes.len()];
                        let mut env = EpisodeEnv::new(h, ep)?;
                        let mut state = net.initial_state().map_err(internal)?;
                        let mut ret = 0.0f32;
                        while !env.done {
                            let (mut logits, mut values, mut actions, mut rewards) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                            while !env.done && rewards.len() < cfg.rollout {
                                let seen = env.observe()?;
                                let out = net.step(&seen.visual, &seen.graph, &seen.waypoint, &state, true).map_err(internal)?;
                                let probs: Vec<f32> = candle_nn::ops::softmax(&out.logits, 1).and_then(|p| p.flatten_all()?.to_vec1()).map_err(internal)?;
                                let a = sample(&probs, &mut rng);
                                let r = env.step(Action::ALL[a]);
                                ret += r;
                                logits.push(out.logits);
                                values.push(out.value);
                                actions.push(a);
                                rewards.push(r);
                                state = out.state;
                            }
                            let bootstrap = if env.done {
                                0.0
                            } else {
                                let seen = env.observe()?;
                                let out = net.step(&seen.visual, &seen.graph, &seen.waypoint, &state, false).map_err(internal)?;
                                out.value.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(internal)?[0]
                            };
                            let loss = segment_loss(cfg, &logits, &values, &actions, &rewards, bootstrap).map_err(internal)?;
                            let grads = loss.backward().map_err(internal)?;
                            opt.lock().expect("optimizer lock").step(&grads).map_err(internal)?;
                            // Truncated back-propagation: carry the state's values, not its graph.
                            state = Recurrent { layers: state.layers.map(|l| candle_nn::rnn::LSTMState { h: l.h.detach(), c: l.c.detach() }) };
                            let mut r = report.lock().expect("report lock");
                            r.0.updates += 1;
                            r.0.steps += rewards.len();
                        }
                        let mut r = report.lock().expect("report lock");
                        r.0.episodes += 1;
                        r.0.successes += usize::from(env.success);
                        r.1 += ret;
                    }
                    Ok(())
                };
                if let Err(e) = run() {
                    first_error.lock().expect("error lock").get_or_insert(e);
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().expect("error lock") {
        return Err(e);
    }
    let (mut rep, ret_sum) = report.into_inner().expect("report lock");
    rep.seconds = t0.elapsed().as_secs_f64();
    rep.mean_return = ret_sum / rep.episodes.max(1) as f32;
    rep.steps_per_s = rep.steps as f64 / rep.seconds.max(1e-9);
    Ok(rep)
}
