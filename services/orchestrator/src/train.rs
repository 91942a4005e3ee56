//! Training the policy, stage one: imitation of the shortest-path expert with DAgger.
//!
//! Each episode runs the whole control loop as at test time ([`crate::navigator`]): observe → detect →
//! integrate into a graph built online → plan (the heuristic planner, so training never
//! waits on an LLM; on the navigator's triggers, with the evaluation's default latency in
//! steps) → policy step. At every visited state the expert's action is recorded. The
//! action taken is the expert's with probability β (halving every `beta_half_life` episodes), else the
//! policy's own, so later iterations learn to recover from the policy's mistakes. The
//! loss is the cross-entropy against the expert over whole episodes, back-propagated
//! through the LSTM, on minibatches drawn from every episode collected so far (DAgger's
//! dataset aggregation) while a collector thread keeps playing. Stage two, [`a3c`], fine-tunes with asynchronous workers.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use candle::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use domain::{Action, CellStats, Episode, ObserveOptions, ServiceError};
use planner::Planner;
use policy::{semantic_map, GraphInput, Memory, Policy, Recurrent, StopEvidence, StopGate, WaypointInput, Without};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scenegraph::{Embedder, NoiseConfig};
use serde::{Deserialize, Serialize};
use sim::oracle::transition;
use sim::SimulatorService;

use crate::adam::Adam;
use crate::navigator::{Inputs, Navigator};
use crate::planning::Timing;

/// One recorded step: what the policy saw (the visual cells, kept compact and expanded
/// into F_v when trained on) and what the expert did.
pub struct StepRecord {
    pub cells: Vec<CellStats>,
    pub reach: Vec<f32>,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
    pub memory: Memory,
    pub expert: usize,
    /// The action the rollout chose here (the expert's or the policy's), before a
    /// premature Done is overridden by the expert's.
    pub chosen: usize,
    /// The network's own greedy action here, before any rule or gate.
    pub greedy: usize,
    /// The actions as short as the expert's ([`EpisodeEnv::equally_short`]; the waypoint
    /// teacher's measure, the expert's action alone for the other teachers).
    pub equally_short: [bool; 6],
    /// Whether the target was in the agent's graph yet.
    pub target_seen: bool,
}

/// One recorded episode: the target's embedding and the steps.
pub struct EpisodeRecord {
    pub goal: Arc<[f32]>,
    pub steps: Vec<StepRecord>,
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

/// The parts every training episode runs on: the simulator, the text encoder and the
/// (heuristic or cached) planner.
#[derive(Clone, Copy)]
pub struct Harness<'a> {
    pub sim: &'a SimulatorService,
    pub encoder: &'a Arc<dyn Embedder>,
    pub planner: &'a Planner,
    /// The variant's switches (H-GP and unseen-target reasoning act on the inputs).
    pub without: Without,
    /// The navigator's exploration ([`crate::Navigator::with_exploration`]).
    pub explore: bool,
}

/// Who labels the states DAgger visits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The shortest-path expert everywhere. It knows where the target is before the
    /// agent has seen it, so its first turns cannot be predicted from what the agent sees.
    /// The default: the committed checkpoints were trained with it.
    #[default]
    Oracle,
    /// A teacher the agent can follow from its own inputs: until the target is in the
    /// agent's scene graph, turn in place (one full turn at most); once it is, or once
    /// the turn is done, the shortest path; Done where the task counts success.
    Scan,
    /// A teacher that follows the plan the agent is given: until the target is in the
    /// agent's scene graph, the shortest path to the active waypoint (which the policy
    /// sees, in its own frame), turning in place while there is none; once the target is
    /// in the graph, the shortest path to it; Done where the task counts success. Its
    /// labels follow from the agent's inputs everywhere, not only for the first turn.
    /// Without H-GP (`--without hgp`) there is no waypoint, so it scans as `Scan` does.
    Waypoint,
    /// The waypoint teacher over the agent's own map instead of the true one: the
    /// shortest path to the active waypoint through the space the agent has seen (as
    /// the world's geometry allows there) and open floor wherever it has not looked
    /// ([`crate::map_path`]). Until the target is seen, its labels depend only on what
    /// the agent has observed; after that it is the waypoint teacher.
    Map,
}

impl std::str::FromStr for Teacher {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "oracle" => Ok(Teacher::Oracle),
            "scan" => Ok(Teacher::Scan),
            "waypoint" => Ok(Teacher::Waypoint),
            "map" => Ok(Teacher::Map),
            other => Err(format!("--teacher takes oracle, scan, waypoint or map, got {other:?}")),
        }
    }
}

/// Which validation score picks the weights an imitation run keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Select {
    /// Success rate (the committed checkpoints were kept so). With a few dozen
    /// validation episodes it often ties, and the first of the tied is kept.
    #[default]
    Sr,
    /// Step SPL, which also counts how direct the successes were.
    Spl,
}

impl Select {
    /// Whether a validation scoring `new` beats the best so far.
    pub fn better(self, new: ValScore, best: Option<ValScore>) -> bool {
        let Some(best) = best else { return true };
        match self {
            Select::Sr => new.sr > best.sr,
            Select::Spl => new.spl > best.spl,
        }
    }
}

impl std::str::FromStr for Select {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sr" => Ok(Select::Sr),
            "spl" => Ok(Select::Spl),
            other => Err(format!("--select takes sr or spl, got {other:?}")),
        }
    }
}

/// A validation's success rate and step SPL, as fractions.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ValScore {
    pub sr: f32,
    pub spl: f32,
}

impl ValScore {
    /// The score of `outcomes`, the episodes of `episodes` in order.
    pub fn of(episodes: &[Episode], outcomes: &[Outcome]) -> ValScore {
        let n = outcomes.len().max(1) as f32;
        let spl: f32 = episodes.iter().zip(outcomes).map(|(ep, o)| crate::metrics::EpisodeMetrics::new(ep, o.success, o.steps, 0.0, 0.0).spl).sum();
        ValScore { sr: outcomes.iter().filter(|o| o.success).count() as f32 / n, spl: spl / n }
    }
}

/// Turns in place (45° each) that make one full look around.
pub const SCAN_TURNS: u32 = 8;

/// What the policy sees at one step.
pub struct Seen {
    pub visual: Vec<f32>,
    /// The observation's cells and reach F_v was built from.
    pub cells: Vec<CellStats>,
    pub reach: Vec<f32>,
    /// What the stop gate weighs.
    pub stop: StopEvidence,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
    pub memory: Memory,
    /// The teacher's action here (Done in a success state).
    pub expert: Action,
    /// The shortest-path expert's action here.
    pub oracle: Action,
    /// Whether the target is in the agent's graph yet (at this step or before).
    pub target_seen: bool,
}

/// One episode's world as the control loop drives it: the simulator's state, the
/// [`Navigator`] (perception, graph, plan), and the task's reward and termination
/// (DESIGN.md §7).
pub struct EpisodeEnv<'a> {
    sim: &'a SimulatorService,
    planner: &'a Planner,
    ep: &'a Episode,
    scene: Arc<sim::Scene>,
    field: Arc<sim::oracle::DistanceField>,
    s: sim::State,
    nav: Navigator,
    teacher: Teacher,
    /// The target has been in the graph; turns taken while it had not.
    seen: bool,
    turns_unseen: u32,
    /// The waypoint teacher's distances to the active waypoint, kept while it stays.
    toward: Option<([f32; 3], sim::oracle::DistanceField)>,
    pub t: u32,
    pub done: bool,
    pub success: bool,
}

impl EpisodeEnv<'_> {
    /// The target's embedding.
    pub fn goal(&self) -> Arc<[f32]> {
        self.nav.goal()
    }

    /// The agent's state in the simulator.
    pub fn state(&self) -> sim::State {
        self.s
    }

    /// The episode's scene (its world and grid).
    pub fn scene(&self) -> &Arc<sim::Scene> {
        &self.scene
    }

    /// The agent's pose on the grid.
    pub fn pose(&self) -> domain::Pose {
        self.scene.world.grid.pose(self.s)
    }

    /// The navigator's active waypoint (what the waypoint teacher heads for).
    pub fn waypoint(&self) -> Option<[f32; 3]> {
        self.nav.waypoint()
    }
}

/// The reward's distance coefficient λ.
pub const REWARD_LAMBDA: f32 = 0.1;

impl<'a> EpisodeEnv<'a> {
    pub fn new(h: Harness<'a>, ep: &'a Episode) -> Result<Self, ServiceError> {
        let scene = h.sim.scenes_store().get(&ep.scene)?;
        let field = scene.field(ep.target);
        let s = scene.state(&ep.start)?;
        let nav = Navigator::new(h.encoder.clone(), ep.target, NoiseConfig::default_level(), sim::fnv1a(ep.id.as_bytes()), h.without, Timing::default())?.with_exploration(h.explore);
        Ok(EpisodeEnv { sim: h.sim, planner: h.planner, ep, scene, field, s, nav, teacher: Teacher::Oracle, seen: false, turns_unseen: 0, toward: None, t: 0, done: false, success: false })
    }

    /// Runs the navigator as evaluation's defaults do: waypoints that bring no progress
    /// given up on, and tried again once nothing is left
    /// ([`crate::agents::DEFAULT_WAYPOINT_GIVE_UP`], [`crate::agents::DEFAULT_RETRY_GIVEN_UP`]).
    pub fn with_default_navigation(mut self) -> Self {
        self.nav = self.nav.with_waypoint_give_up(crate::agents::DEFAULT_WAYPOINT_GIVE_UP).with_retry(crate::agents::DEFAULT_RETRY_GIVEN_UP);
        self
    }

    /// Runs the navigator's frontiers with `frontiers` ([`Navigator::with_frontiers`]).
    pub fn with_frontiers(mut self, frontiers: crate::navigator::Frontiers) -> Self {
        self.nav = self.nav.with_frontiers(frontiers);
        self
    }

    /// Labels with `teacher` (the oracle by default).
    pub fn with_teacher(mut self, teacher: Teacher) -> Self {
        self.teacher = teacher;
        self
    }

    /// Observes, updates the graph and the plan, and returns the policy's inputs.
    pub fn observe(&mut self) -> Result<Seen, ServiceError> {
        let world = &self.scene.world;
        let (features, _) = self.sim.observe_state(&self.scene, self.s, ObserveOptions { resolution: 64, frame: false })?;
        let pose = world.grid.pose(self.s);
        let Inputs { visual, cells, reach, stop, graph, waypoint, memory, target_seen, .. } = self.nav.perceive(self.planner, &features, &pose)?;
        self.seen |= target_seen;
        let oracle = self.field.expert(world, self.s).unwrap_or(Action::Done);
        let expert = match self.teacher {
            Teacher::Oracle => oracle,
            Teacher::Scan if oracle == Action::Done || self.seen || self.turns_unseen >= SCAN_TURNS => oracle,
            Teacher::Scan => Action::RotateLeft,
            Teacher::Waypoint | Teacher::Map if oracle == Action::Done || self.seen => oracle,
            // Without H-GP there is never a waypoint: the teacher scans, as `Scan` does.
            Teacher::Waypoint | Teacher::Map if self.nav.without().hgp && self.turns_unseen >= SCAN_TURNS => oracle,
            Teacher::Waypoint => self.toward_waypoint(),
            Teacher::Map => self.toward_waypoint_on_map(),
        };
        Ok(Seen { visual, cells, reach, stop, graph, waypoint, memory, expert, oracle, target_seen: self.seen })
    }

    /// The shortest path's next action to the navigator's active waypoint; a left turn
    /// while there is none or it cannot be reached.
    fn toward_waypoint(&mut self) -> Action {
        let Some(p) = self.nav.waypoint() else { return Action::RotateLeft };
        if self.toward.as_ref().is_none_or(|(q, _)| *q != p) {
            let field = sim::oracle::DistanceField::to_point(&self.scene.world, p[0], p[2], crate::navigator::WAYPOINT_REACHED_M);
            self.toward = Some((p, field));
        }
        let (_, field) = self.toward.as_ref().expect("set above");
        match field.expert(&self.scene.world, self.s) {
            Some(Action::Done) | None => Action::RotateLeft,
            Some(a) => a,
        }
    }

    /// The actions as short as the waypoint teacher's label `expert` for the state
    /// [`Self::observe`] just saw (indices into [`Action::ALL`]): every action that takes
    /// one step off the distance the label follows (to the target once it is seen, to the
    /// waypoint before), and either turn where the label is a turn with no direction (no
    /// waypoint, or none that can be reached).
    pub fn equally_short(&self, expert: Action) -> [bool; 6] {
        let mut ok = [false; 6];
        ok[expert.index()] = true;
        let world = &self.scene.world;
        let one_off = |field: &sim::oracle::DistanceField, ok: &mut [bool; 6]| match field.distance(self.s) {
            Some(0) => ok[Action::Done.index()] = true,
            Some(d) => {
                for a in &Action::ALL[..5] {
                    ok[a.index()] |= field.distance(transition(world, self.s, *a).0) == Some(d - 1);
                }
            }
            None => {}
        };
        let oracle = self.field.distance(self.s) == Some(0);
        let toward = self.nav.waypoint().and_then(|p| self.toward.as_ref().filter(|(q, f)| *q == p && f.distance(self.s).is_some_and(|d| d > 0)));
        match toward {
            _ if self.seen || oracle => one_off(&self.field, &mut ok),
            Some((_, field)) => one_off(field, &mut ok),
            None if matches!(expert, Action::RotateLeft | Action::RotateRight) => {
                ok[Action::RotateLeft.index()] = true;
                ok[Action::RotateRight.index()] = true;
            }
            None => {}
        }
        ok
    }

    /// The two waypoint teachers' labels for the state [`Self::observe`] just saw, over
    /// the true map and over the agent's own, while they head for a waypoint (before
    /// the target is seen, with a waypoint to head for); `None` otherwise.
    pub fn waypoint_labels(&mut self) -> Option<(Action, Action)> {
        let heading = !self.seen && self.nav.waypoint().is_some() && self.field.distance(self.s) != Some(0);
        heading.then(|| (self.toward_waypoint(), self.toward_waypoint_on_map()))
    }

    /// The next action of the shortest path to the navigator's active waypoint over the
    /// agent's own map ([`crate::map_path::first_action`]); a left turn while there is
    /// none or it cannot be reached.
    fn toward_waypoint_on_map(&self) -> Action {
        let Some(p) = self.nav.waypoint() else { return Action::RotateLeft };
        crate::map_path::first_action(&self.scene.world, self.nav.memory(), self.s, (p[0], p[2]), crate::navigator::WAYPOINT_REACHED_M).unwrap_or(Action::RotateLeft)
    }

    /// Takes an action; returns the reward
    /// `5·[Done in success] + 0.01·[MoveAhead moved] + max(λ·Δd, 0) − 0.01·[not a success end]`.
    pub fn step(&mut self, action: Action) -> f32 {
        self.t += 1;
        self.nav.took(action);
        if !self.seen && matches!(action, Action::RotateLeft | Action::RotateRight) {
            self.turns_unseen += 1;
        }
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
/// policy still sees every step); with `beta = 0` the policy's greedy action does,
/// through `gate` as the evaluation's agent takes it.
#[allow(clippy::too_many_arguments)]
pub fn run_episode(
    h: Harness<'_>,
    net: &Policy,
    ep: &Episode,
    teacher: Teacher,
    beta: f32,
    gate: StopGate,
    rng: &mut ChaCha8Rng,
    record: Option<&mut EpisodeRecord>,
) -> Result<Outcome, ServiceError> {
    run_episode_as(h, net, ep, teacher, beta, Rollout::Gate(gate), rng, record)
}

/// How [`run_episode_as`] takes the policy's own actions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Rollout {
    /// The greedy action through this stop gate, and the navigator's training defaults.
    Gate(StopGate),
    /// As evaluation's default navigation does, but greedy everywhere: the navigator
    /// gives waypoints up and tries them again ([`EpisodeEnv::with_default_navigation`]),
    /// and the greedy action is taken among those [`allowed_actions`] lets through (the
    /// blocked-move memory, held turns, the turn cap, the stop gate and the eager stop).
    /// The escape's draws are left out. The rules see the expert's steps too.
    Evaluation,
    /// [`Rollout::Evaluation`] with evaluation's escape as well
    /// ([`crate::agents::SageNavAgent::with_escape`]): at a pose stood in more than
    /// `after` times (0: never) the action is drawn, with the draws the evaluated agent
    /// of this `seed` makes in the same episode. Training's validation under `--val-escape`.
    Escaping { after: u32, seed: u64 },
}

/// [`run_episode`], with the policy's actions taken as `rollout` says.
#[allow(clippy::too_many_arguments)]
pub fn run_episode_as(
    h: Harness<'_>,
    net: &Policy,
    ep: &Episode,
    teacher: Teacher,
    beta: f32,
    rollout: Rollout,
    rng: &mut ChaCha8Rng,
    mut record: Option<&mut EpisodeRecord>,
) -> Result<Outcome, ServiceError> {
    let mut env = EpisodeEnv::new(h, ep)?.with_teacher(teacher);
    // Under the rules, the stop gate is the one `allowed_actions` applies.
    let (gate, mut rules) = match rollout {
        Rollout::Gate(gate) => (gate, None),
        Rollout::Evaluation | Rollout::Escaping { .. } => (StopGate::REACH, Some(crate::agents::MoveRules::defaults())),
    };
    // The escape's visit counts and its draws, seeded per episode as the agent's are.
    let mut escape = match rollout {
        Rollout::Escaping { after, seed } => Some((after, crate::agents::Visits::default(), crate::agents::episode_rng(seed, ep))),
        _ => None,
    };
    if rules.is_some() {
        env = env.with_default_navigation();
    }
    if let Some(r) = record.as_deref_mut() {
        r.goal = env.goal();
    }
    let mut state: Recurrent = net.initial_state().map_err(internal)?;
    while !env.done {
        let seen = env.observe()?;
        let out = net.step((&seen.visual, &seen.graph, &seen.waypoint, seen.memory), &state, false).map_err(internal)?;
        state = out.state;
        let pose = env.pose();
        let allowed = rules.as_mut().map(|r| allowed_actions(r, &pose, &seen.stop));
        // As the agent does: a draw at every step where the escape holds, whoever acts.
        let u = escape.as_mut().and_then(|(after, visits, draws)| visits.trapped(&pose, *after).then(|| draws.random::<f32>()));
        let probs = policy::probabilities(&out.logits).map_err(internal)?;
        let greedy = policy::stop::pick(&probs, None);
        let mut action = if rng.random::<f32>() < beta {
            seen.expert
        } else {
            Action::ALL[match (&allowed, u) {
                (Some(ok), None) => policy::stop::pick(&masked(&probs, ok), None),
                (Some(ok), Some(u)) => escaped_choice(&probs, ok, &seen.stop, u),
                (None, _) => gate.choose(&probs, &seen.stop, None).action,
            }]
        };
        // While recording, a premature Done is labelled and overridden by the expert's
        // action instead of ending the episode: otherwise the data would hold few states
        // past the expert's typical episode length, and the policy learns to stop by the clock.
        let chosen = action.index();
        if record.is_some() && action == Action::Done && seen.expert != Action::Done {
            action = seen.expert;
        }
        let expert = seen.expert.index();
        if let Some(r) = record.as_deref_mut() {
            let equally_short = if teacher == Teacher::Waypoint {
                env.equally_short(seen.expert)
            } else {
                std::array::from_fn(|a| a == expert)
            };
            r.steps.push(StepRecord { cells: seen.cells, reach: seen.reach, graph: seen.graph, waypoint: seen.waypoint, memory: seen.memory, expert, chosen, greedy, equally_short, target_seen: seen.target_seen });
        }
        if let Some(r) = rules.as_mut() {
            r.took(action.index(), &pose);
        }
        env.step(action);
    }
    Ok(Outcome { episode: ep.id.clone(), success: env.success, steps: env.t })
}

/// A drawn action under evaluation's rules, drawn as the evaluated agent draws it: from
/// the probabilities without the moves the rules forbid, through the stop gate, whose
/// veto of a drawn Done draws again among the rest; the eager stop's Done overrides it.
fn escaped_choice(probs: &[f32], allowed: &[bool; policy::ACTIONS], stop: &StopEvidence, u: f32) -> usize {
    if crate::agents::DEFAULT_EAGER_STOP.allows_done(stop) {
        return policy::stop::DONE;
    }
    let mut moves = *allowed;
    moves[policy::stop::DONE] = true;
    StopGate::REACH.choose(&masked(probs, &moves), stop, Some(u)).action
}

/// Summed cross-entropy of the policy against the expert over one episode's steps,
/// unrolled through the LSTM from its initial state.
pub fn episode_loss_sum(net: &Policy, encoder: &dyn Embedder, ep: &EpisodeRecord) -> candle::Result<Tensor> {
    Ok(window_loss_sum(net, encoder, ep, 0..ep.steps.len(), &net.initial_state()?)?.0)
}

/// Summed cross-entropy over the steps `range` of an episode, unrolled from `state`, and
/// the state after them.
pub fn window_loss_sum(net: &Policy, encoder: &dyn Embedder, ep: &EpisodeRecord, range: std::ops::Range<usize>, state: &Recurrent) -> candle::Result<(Tensor, Recurrent)> {
    let steps = &ep.steps[range];
    let visuals = steps.iter().map(|r| semantic_map(&r.cells, &r.reach, encoder, &ep.goal).map_err(candle::Error::wrap)).collect::<candle::Result<Vec<_>>>()?;
    // The encoders over every step at once; only the LSTM runs step by step.
    let inputs: Vec<_> = steps.iter().zip(&visuals).map(|(r, v)| (v.as_slice(), &r.graph, &r.waypoint, r.memory)).collect();
    let x = net.features_batch(&inputs, true)?;
    let (logits, _, end) = net.unroll(&x, state)?;
    let targets: Vec<u32> = steps.iter().map(|r| r.expert as u32).collect();
    let loss = (candle_nn::loss::cross_entropy(&logits, &Tensor::new(targets.as_slice(), &Device::Cpu)?)? * steps.len() as f64)?;
    Ok((loss, end))
}

/// Adds `more` into `acc`, variable by variable.
fn add_grads(acc: &mut candle::backprop::GradStore, more: &candle::backprop::GradStore, vars: &[candle::Var]) -> candle::Result<()> {
    for v in vars {
        if let Some(g) = more.get(v.as_tensor()) {
            let sum = match acc.get(v.as_tensor()) {
                Some(a) => (a + g)?,
                None => g.clone(),
            };
            acc.insert(v.as_tensor(), sum);
        }
    }
    Ok(())
}

/// The gradient of the mean per-step cross-entropy over `batch`, by truncated
/// backpropagation through time: each episode is cut into windows of at most `unroll`
/// steps, each window starts from the exact state the previous one ended in (detached)
/// and is backpropagated on its own, so memory holds one window's graph, not a whole
/// batch of 500-step episodes (several GB on RoboTHOR). Returns the gradients and the
/// summed loss.
pub fn batch_gradients(net: &Policy, encoder: &dyn Embedder, batch: &[Arc<EpisodeRecord>], unroll: usize, vars: &[candle::Var]) -> candle::Result<Option<(candle::backprop::GradStore, f64)>> {
    let n: usize = batch.iter().map(|e| e.steps.len()).sum();
    let (mut grads, mut loss_sum) = (None::<candle::backprop::GradStore>, 0.0f64);
    for e in batch {
        let mut state = net.initial_state()?;
        let mut start = 0;
        while start < e.steps.len() {
            let end = (start + unroll.max(1)).min(e.steps.len());
            let (l, next) = window_loss_sum(net, encoder, e, start..end, &state)?;
            state = next.detach();
            loss_sum += l.to_scalar::<f32>()? as f64;
            let g = (l / n as f64)?.backward()?;
            match grads.as_mut() {
                Some(acc) => add_grads(acc, &g, vars)?,
                None => grads = Some(g),
            }
            start = end;
        }
    }
    Ok(grads.map(|g| (g, loss_sum)))
}

/// Window of truncated backpropagation through time: every iTHOR episode (at most 200
/// steps, in living rooms) fits in one, so iTHOR trains on whole episodes as before;
/// RoboTHOR's 500 take three.
pub const DEFAULT_UNROLL: usize = 200;

/// Settings of the imitation stage.
#[derive(Debug, Clone, Serialize)]
pub struct DaggerConfig {
    /// Stop after collecting this many episodes …
    pub max_episodes: usize,
    /// … or after this many seconds of wall clock, whichever comes first.
    pub seconds: f64,
    /// β (the chance the expert's action is taken) halves every this many episodes.
    pub beta_half_life: f64,
    pub lr: f64,
    /// Episodes per gradient step, drawn uniformly from the aggregated dataset.
    pub batch_episodes: usize,
    /// The dataset keeps at most this many steps (oldest episodes dropped first).
    pub buffer_steps: usize,
    /// Truncated backpropagation through time: episodes are trained in windows of at
    /// most this many steps (see [`batch_gradients`]).
    pub unroll_steps: usize,
    /// Validate the policy alone on the validation episodes every this many collected episodes.
    pub validate_every: usize,
    /// Steps trained on per step collected: the collector waits when it runs ahead.
    pub replay: f64,
    /// Learner threads, each computing gradients on its own minibatch and applying
    /// them to the shared weights under the optimizer's lock.
    pub learners: usize,
    pub teacher: Teacher,
    /// How the policy's own rollouts and validation take its Done (as `eval --stop-gate`).
    pub stop_gate: StopGate,
    /// The policy's own rollouts and validation run under evaluation's navigation
    /// ([`Rollout::Evaluation`]) instead of through `stop_gate` alone.
    pub rules: bool,
    /// Which validation score picks the weights kept.
    pub select: Select,
    /// With `rules`, validation also escapes as evaluation does after this many visits
    /// to a pose ([`Rollout::Escaping`], its draws seeded as `eval`'s default seed's);
    /// 0 leaves the escape out, as every committed checkpoint was validated.
    pub val_escape: u32,
    pub seed: u64,
}

impl DaggerConfig {
    /// How the policy's own actions are taken in rollouts and validation.
    pub fn rollout(&self) -> Rollout {
        if self.rules { Rollout::Evaluation } else { Rollout::Gate(self.stop_gate) }
    }

    /// How validation takes the policy's actions: as [`DaggerConfig::rollout`], with the
    /// escape under `val_escape`.
    pub fn validation(&self) -> Rollout {
        match self.rollout() {
            Rollout::Evaluation if self.val_escape > 0 => Rollout::Escaping { after: self.val_escape, seed: crate::DEFAULT_SEED },
            r => r,
        }
    }
}

impl Default for DaggerConfig {
    fn default() -> Self {
        DaggerConfig { max_episodes: 2000, seconds: 3600.0, beta_half_life: 150.0, lr: 1e-3, batch_episodes: 4, buffer_steps: 60_000, unroll_steps: DEFAULT_UNROLL, validate_every: 200, replay: 2.0, learners: 2, teacher: Teacher::Oracle, stop_gate: StopGate::Off, rules: false, select: Select::Sr, val_escape: 0, seed: 1 }
    }
}

/// A progress report, written after every validation and at the end.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DaggerReport {
    pub seconds: f64,
    pub episodes: usize,
    pub steps_collected: usize,
    pub updates: usize,
    pub beta: f32,
    /// Mean per-step cross-entropy of the updates since the last report.
    pub mean_loss: f32,
    /// Success of the episodes collected since the last report (β-mixed actions).
    pub rollout_success: f32,
    /// Success of the policy alone on the validation episodes …
    pub val_sr: f32,
    /// … and its step SPL (absent from runs made before it was reported).
    #[serde(default)]
    pub val_spl: f32,
    pub rollout_steps_per_s: f64,
    pub train_steps_per_s: f64,
}

/// Where an imitation run stands. Saved with its tensors at every validation, so a run
/// that is stopped resumes there ([`save_resume`], [`load_resume`]).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Progress {
    /// Episodes and steps collected so far.
    pub episodes: usize,
    pub steps_collected: usize,
    /// Optimizer updates, and the steps they trained on.
    pub updates: usize,
    pub trained_steps: usize,
    /// Wall clock spent so far, over every run of it (the budget counts it all).
    pub seconds: f64,
    /// The best validation's SR and step SPL so far (its weights are saved as
    /// `best.*`); the SPL is absent from states saved before it was reported.
    pub best_val_sr: Option<f32>,
    #[serde(default)]
    pub best_val_spl: Option<f32>,
    pub reports: Vec<DaggerReport>,
    /// The collector's generator position (a `u128`, in decimal): β's draws go on
    /// where they stopped.
    pub rng_word_pos: String,
    /// The episode counts at which the run was resumed.
    pub resumed_at: Vec<usize>,
    /// Saves so far; names the tensor file.
    pub saves: usize,
    /// Imitation finished: the weights saved are the best ones, restored.
    pub finished: bool,
}

/// What a resumed run starts from: its progress and its tensors, `weights.*` (the
/// current weights), `best.*` (the best validation's) and `m.*`, `v.*` (Adam's moments).
pub struct Resume {
    pub progress: Progress,
    pub tensors: HashMap<String, Tensor>,
}

impl Resume {
    /// The tensors saved under `prefix.`, with the prefix stripped.
    pub fn part(&self, prefix: &str) -> HashMap<String, Tensor> {
        let p = format!("{prefix}.");
        self.tensors.iter().filter_map(|(k, t)| Some((k.strip_prefix(&p)?.to_string(), t.clone()))).collect()
    }
}

/// Sets every variable of `vars` from `tensors` by name; all must be there, shaped alike.
pub fn set_weights(vars: &candle_nn::VarMap, tensors: &HashMap<String, Tensor>) -> candle::Result<()> {
    let data = vars.data().lock().expect("varmap lock");
    for (name, v) in data.iter() {
        let t = tensors.get(name).ok_or_else(|| candle::Error::Msg(format!("resume state has no weight {name}")))?;
        if t.shape() != v.shape() {
            return Err(candle::Error::Msg(format!("resume state's {name} has shape {:?}, the network's {:?}", t.shape(), v.shape())));
        }
        v.set(&t.to_dtype(v.dtype())?)?;
    }
    Ok(())
}

fn tensors_of(vars: &candle_nn::VarMap, prefix: &str, out: &mut HashMap<String, Tensor>) -> candle::Result<()> {
    for (name, v) in vars.data().lock().expect("varmap lock").iter() {
        out.insert(format!("{prefix}.{name}"), v.as_tensor().copy()?);
    }
    Ok(())
}

/// The resume state's files in a checkpoint directory: `resume.json` names the tensor
/// file it goes with, written first, so a run killed mid-save leaves the last whole state.
pub const RESUME_FILE: &str = "resume.json";

/// Writes `state` into `dir` with `args`, the options the run was started with.
pub fn save_resume(dir: &Path, args: &serde_json::Value, state: &Resume) -> Result<(), ServiceError> {
    let io = |what: &str, e: &dyn std::fmt::Display| ServiceError::Internal(format!("saving the resume state in {}: {what}: {e}", dir.display()));
    std::fs::create_dir_all(dir).map_err(|e| io("creating the directory", &e))?;
    let name = format!("resume-{}.safetensors", state.progress.saves);
    candle::safetensors::save(&state.tensors, dir.join(&name)).map_err(|e| io(&name, &e))?;
    let doc = serde_json::json!({ "args": args, "progress": state.progress, "tensors": name });
    let tmp = dir.join("resume.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(&doc).map_err(|e| io("resume.json", &e))?).map_err(|e| io("resume.json", &e))?;
    std::fs::rename(&tmp, dir.join(RESUME_FILE)).map_err(|e| io("resume.json", &e))?;
    for old in resume_tensor_files(dir).into_iter().filter(|f| f.file_name().is_some_and(|n| *n != *name)) {
        std::fs::remove_file(&old).map_err(|e| io("removing an older tensor file", &e))?;
    }
    Ok(())
}

fn resume_tensor_files(dir: &Path) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("resume-") && n.ends_with(".safetensors"))).collect()
}

/// Reads the resume state in `dir`: the run's options and where it stood.
pub fn load_resume(dir: &Path) -> Result<(serde_json::Value, Resume), ServiceError> {
    let bad = |e: &dyn std::fmt::Display| ServiceError::InvalidArgument { field: "--resume".into(), message: format!("{}: {e}", dir.display()) };
    let text = std::fs::read_to_string(dir.join(RESUME_FILE)).map_err(|e| bad(&format!("{RESUME_FILE}: {e} (no interrupted run here)")))?;
    let doc: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(&format!("{RESUME_FILE}: {e}")))?;
    let progress: Progress = serde_json::from_value(doc["progress"].clone()).map_err(|e| bad(&format!("{RESUME_FILE} field \"progress\": {e}")))?;
    let name = doc["tensors"].as_str().ok_or_else(|| bad(&format!("{RESUME_FILE} field \"tensors\" is missing")))?;
    let tensors = candle::safetensors::load(dir.join(name), &Device::Cpu).map_err(|e| bad(&format!("{name}: {e}")))?;
    Ok((doc["args"].clone(), Resume { progress, tensors }))
}

/// Removes the resume state from `dir` (the run it belonged to has finished).
pub fn clear_resume(dir: &Path) -> std::io::Result<()> {
    for f in resume_tensor_files(dir) {
        std::fs::remove_file(f)?;
    }
    match std::fs::remove_file(dir.join(RESUME_FILE)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

/// Copies every variable of `from` into the same-named variable of `to`.
fn copy_weights(from: &candle_nn::VarMap, to: &candle_nn::VarMap) -> candle::Result<()> {
    let src = from.data().lock().expect("varmap lock");
    let dst = to.data().lock().expect("varmap lock");
    for (name, v) in src.iter() {
        let d = dst.get(name).ok_or_else(|| candle::Error::Msg(format!("no variable {name} to copy into")))?;
        d.set(&v.as_tensor().copy()?)?;
    }
    Ok(())
}

/// An independent copy of the network with the current weights, frozen (its encoder's
/// weights stacked once) for running only.
fn frozen_copy(net: &Policy, vars: &candle_nn::VarMap) -> candle::Result<(Policy, candle_nn::VarMap)> {
    let (mut copy, copy_vars) = policy::fresh(net.config.clone(), net.device(), 0)?;
    copy_weights(vars, &copy_vars)?;
    copy.freeze()?;
    Ok((copy, copy_vars))
}

/// The aggregated dataset.
#[derive(Default)]
struct Dataset {
    episodes: std::collections::VecDeque<Arc<EpisodeRecord>>,
    steps: usize,
}

/// Accumulators between two reports.
#[derive(Default)]
struct Window {
    loss_sum: f64,
    loss_steps: usize,
    train_s: f64,
    rollout_steps: usize,
    rollout_s: f64,
    rollout_episodes: usize,
    rollout_successes: usize,
}

/// DAgger with dataset aggregation. A collector plays episodes (the expert's
/// action with probability β, else the policy's greedy one; the expert's label is
/// recorded at every state) into a bounded dataset of whole episodes, while learner
/// threads take gradient steps on minibatches drawn from all of it, `replay` steps
/// trained per step collected. Every
/// `validate_every` episodes the collector measures the policy alone on `val`; the
/// weights with the best validation (by `cfg.select`) are restored at the end. `on_report` sees each
/// report as it is made; `save` gets the run's state after every validation and at the
/// end (`finished`), and `resume` starts from such a state: the weights, Adam's moments,
/// the counts (so β and the budget go on), the best validation and the reports. The
/// aggregated dataset is not part of it (about 30 KB a step): a resumed run refills it.
#[allow(clippy::too_many_arguments)]
pub fn dagger(
    h: Harness<'_>,
    net: &Policy,
    vars: &candle_nn::VarMap,
    episodes: &[Episode],
    val: &[Episode],
    cfg: &DaggerConfig,
    resume: Option<Resume>,
    on_report: impl Fn(&DaggerReport) + Sync,
    save: impl Fn(&Resume) -> Result<(), ServiceError> + Sync,
) -> Result<Vec<DaggerReport>, ServiceError> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::Mutex;
    let mut adam = Adam::new(vars, ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() }).map_err(internal)?;
    let mut start = Progress::default();
    let mut best_start = None;
    if let Some(r) = &resume {
        set_weights(vars, &r.part("weights")).map_err(internal)?;
        start = r.progress.clone();
        if start.finished {
            return Ok(start.reports);
        }
        adam.restore(&r.tensors, start.updates).map_err(internal)?;
        if let Some(sr) = start.best_val_sr {
            let (_, best_vars) = policy::fresh(net.config.clone(), net.device(), 0).map_err(internal)?;
            set_weights(&best_vars, &r.part("best")).map_err(internal)?;
            best_start = Some((ValScore { sr, spl: start.best_val_spl.unwrap_or(0.0) }, best_vars));
        }
        start.resumed_at.push(start.episodes);
    }
    let opt = Mutex::new(adam);
    let trained = AtomicUsize::new(start.trained_steps);
    let data = Mutex::new(Dataset::default());
    let window = Mutex::new(Window::default());
    let stop = AtomicBool::new(false);
    // Set by a learner that failed, so the collector does not wait for it.
    let learner_failed = AtomicBool::new(false);
    let updates = AtomicUsize::new(start.updates);
    let reports = Mutex::new(start.reports.clone());
    let best: Mutex<Option<(ValScore, candle_nn::VarMap)>> = Mutex::new(best_start);
    let saves = AtomicUsize::new(start.saves);
    let t0 = Instant::now();
    // The budget and the reports count the time of every run of this one.
    let elapsed = || start.seconds + t0.elapsed().as_secs_f64();
    let report = |episodes: usize, steps: usize, beta: f32, val: ValScore| {
        let mut w = window.lock().expect("window lock");
        let r = DaggerReport {
            seconds: elapsed(),
            episodes,
            steps_collected: steps,
            updates: updates.load(Ordering::Relaxed),
            beta,
            mean_loss: (w.loss_sum / w.loss_steps.max(1) as f64) as f32,
            rollout_success: w.rollout_successes as f32 / w.rollout_episodes.max(1) as f32,
            val_sr: val.sr,
            val_spl: val.spl,
            rollout_steps_per_s: w.rollout_steps as f64 / w.rollout_s.max(1e-9),
            train_steps_per_s: w.loss_steps as f64 / w.train_s.max(1e-9),
        };
        *w = Window::default();
        on_report(&r);
        reports.lock().expect("reports lock").push(r);
    };
    // The run's state, taken under the optimizer's lock so weights and moments agree.
    let snapshot = |episodes: usize, steps: usize, rng_word_pos: u128, finished: bool| -> Result<(), ServiceError> {
        let mut tensors = HashMap::new();
        let (updates, trained) = {
            let o = opt.lock().expect("optimizer lock");
            tensors_of(vars, "weights", &mut tensors).map_err(internal)?;
            tensors.extend(o.state().map_err(internal)?);
            (o.steps(), trained.load(Ordering::Relaxed))
        };
        let best_val = match best.lock().expect("best lock").as_ref() {
            Some((score, w)) => {
                tensors_of(w, "best", &mut tensors).map_err(internal)?;
                Some(*score)
            }
            None => None,
        };
        let progress = Progress {
            episodes,
            steps_collected: steps,
            updates,
            trained_steps: trained,
            seconds: elapsed(),
            best_val_sr: best_val.map(|v| v.sr),
            best_val_spl: best_val.map(|v| v.spl),
            reports: reports.lock().expect("reports lock").clone(),
            rng_word_pos: rng_word_pos.to_string(),
            resumed_at: start.resumed_at.clone(),
            saves: saves.fetch_add(1, Ordering::Relaxed) + 1,
            finished,
        };
        save(&Resume { progress, tensors })
    };
    // Validation runs on a frozen copy taken under the optimizer's lock, so the weights
    // validated (and kept, if best) are one consistent set while the learners go on.
    let validate = || -> Result<ValScore, ServiceError> {
        let (copy, copy_vars) = {
            let _updates_paused = opt.lock().expect("optimizer lock");
            frozen_copy(net, vars).map_err(internal)?
        };
        let outcomes = evaluate_policy_as(h, &copy, val, cfg.validation(), cfg.seed)?;
        let score = ValScore::of(val, &outcomes);
        let mut b = best.lock().expect("best lock");
        if cfg.select.better(score, b.as_ref().map(|(s, _)| *s)) {
            *b = Some((score, copy_vars));
        }
        Ok(score)
    };
    let collector = || -> Result<u128, ServiceError> {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let word_pos: u128 = start.rng_word_pos.parse().unwrap_or(0);
        rng.set_word_pos(word_pos);
        // Each episode is rolled out by the weights as they stand at its start, copied
        // into this network and frozen. The live network restacked HSGE's weights at
        // every step: 18 % of a training run's time.
        let (mut rollout, rollout_vars) = policy::fresh(net.config.clone(), net.device(), 0).map_err(internal)?;
        let (mut n, mut steps) = (start.episodes, start.steps_collected);
        let beta = |n: usize| 0.5f64.powf(n as f64 / cfg.beta_half_life.max(1e-9)) as f32;
        while n < cfg.max_episodes && elapsed() < cfg.seconds && !learner_failed.load(Ordering::Relaxed) {
            // Let the learners catch up (the first minibatch, of this run, is collected freely).
            let warmup = start.episodes + cfg.batch_episodes;
            if n > warmup && steps as f64 * cfg.replay > trained.load(Ordering::Relaxed) as f64 {
                std::thread::sleep(std::time::Duration::from_millis(20));
                continue;
            }
            let ep = &episodes[n % episodes.len()];
            let mut rec = EpisodeRecord { goal: Arc::from(Vec::new()), steps: Vec::new() };
            let t = Instant::now();
            {
                let _updates_paused = opt.lock().expect("optimizer lock");
                copy_weights(vars, &rollout_vars).map_err(internal)?;
            }
            rollout.freeze().map_err(internal)?;
            let o = run_episode_as(h, &rollout, ep, cfg.teacher, beta(n), cfg.rollout(), &mut rng, Some(&mut rec))?;
            {
                let mut w = window.lock().expect("window lock");
                w.rollout_s += t.elapsed().as_secs_f64();
                w.rollout_steps += rec.steps.len();
                w.rollout_episodes += 1;
                w.rollout_successes += usize::from(o.success);
            }
            n += 1;
            steps += rec.steps.len();
            {
                let mut d = data.lock().expect("dataset lock");
                d.steps += rec.steps.len();
                d.episodes.push_back(Arc::new(rec));
                while d.steps > cfg.buffer_steps && d.episodes.len() > 1 {
                    let old = d.episodes.pop_front().expect("non-empty");
                    d.steps -= old.steps.len();
                }
            }
            if cfg.validate_every > 0 && n % cfg.validate_every == 0 {
                let score = validate()?;
                report(n, steps, beta(n), score);
                snapshot(n, steps, rng.get_word_pos(), false)?;
            }
        }
        let score = validate()?;
        report(n, steps, beta(n), score);
        Ok(rng.get_word_pos())
    };
    let all_vars = vars.all_vars();
    let learner = |id: u64| -> Result<(), ServiceError> {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed ^ id.wrapping_mul(7919) ^ (start.episodes as u64).wrapping_mul(0x9e37_79b9));
        while !stop.load(Ordering::Relaxed) {
            let batch: Vec<Arc<EpisodeRecord>> = {
                let d = data.lock().expect("dataset lock");
                if d.episodes.len() < cfg.batch_episodes.max(1) {
                    Vec::new()
                } else {
                    (0..cfg.batch_episodes.max(1)).map(|_| d.episodes[rng.random_range(0..d.episodes.len())].clone()).collect()
                }
            };
            if batch.is_empty() {
                std::thread::sleep(std::time::Duration::from_millis(20));
                continue;
            }
            let t = Instant::now();
            let n: usize = batch.iter().map(|e| e.steps.len()).sum();
            let Some((grads, loss_sum)) = batch_gradients(net, h.encoder.as_ref(), &batch, cfg.unroll_steps, &all_vars).map_err(internal)? else { continue };
            opt.lock().expect("optimizer lock").step(&grads).map_err(internal)?;
            updates.fetch_add(1, Ordering::Relaxed);
            trained.fetch_add(n, Ordering::Relaxed);
            let mut w = window.lock().expect("window lock");
            w.loss_sum += loss_sum;
            w.loss_steps += n;
            w.train_s += t.elapsed().as_secs_f64();
        }
        Ok(())
    };
    let (c, l) = std::thread::scope(|scope| {
        let learner = &learner;
        let (learner_failed, stop) = (&learner_failed, &stop);
        let ls: Vec<_> = (0..cfg.learners.max(1) as u64)
            .map(|i| {
                scope.spawn(move || {
                    let r = learner(i);
                    if r.is_err() {
                        learner_failed.store(true, Ordering::Relaxed);
                    }
                    r
                })
            })
            .collect();
        let c = collector();
        stop.store(true, Ordering::Relaxed);
        (c, ls.into_iter().map(|l| l.join().expect("learner thread")).collect::<Result<Vec<()>, _>>())
    });
    let word_pos = c?;
    l?;
    if let Some((_, weights)) = best.lock().expect("best lock").as_ref() {
        copy_weights(weights, vars).map_err(internal)?;
    }
    let last = reports.lock().expect("reports lock").last().map(|r| (r.episodes, r.steps_collected)).unwrap_or_default();
    snapshot(last.0, last.1, word_pos, true)?;
    Ok(reports.into_inner().expect("reports lock"))
}

/// Success rate of the policy alone (β = 0, greedy, through `gate`) over `episodes`.
pub fn evaluate_policy(h: Harness<'_>, net: &Policy, episodes: &[Episode], gate: StopGate, seed: u64) -> Result<Vec<Outcome>, ServiceError> {
    evaluate_policy_as(h, net, episodes, Rollout::Gate(gate), seed)
}

/// [`evaluate_policy`], with the policy's actions taken as `rollout` says.
pub fn evaluate_policy_as(h: Harness<'_>, net: &Policy, episodes: &[Episode], rollout: Rollout, seed: u64) -> Result<Vec<Outcome>, ServiceError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    episodes.iter().map(|ep| run_episode_as(h, net, ep, Teacher::Oracle, 0.0, rollout, &mut rng, None)).collect()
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
    /// Sample under evaluation's navigation rules ([`allowed_actions`]) and run the
    /// navigator as evaluation does, instead of sampling the raw policy: the policy
    /// gradient is then that of the masked policy, whose forbidden actions have no
    /// probability, so it learns in the conditions it is evaluated in.
    pub rules: bool,
}

impl Default for A3cConfig {
    fn default() -> Self {
        A3cConfig { workers: 2, rollout: 20, gamma: 0.99, value_weight: 0.5, entropy_weight: 0.01, lr: 1e-4, seconds: 60.0, seed: 1, rules: false }
    }
}

/// Seconds between [`a3c`]'s progress reports.
pub const PROGRESS_EVERY_S: f64 = 60.0;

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

/// The actions evaluation's default navigation lets the policy take at one step
/// (`SageNavAgent::with_default_navigation`, greedy or drawn alike): none that `rules`
/// forbid, Done only where the stop gate [`StopGate::REACH`] backs it, and only Done
/// where the eager stop ([`crate::agents::DEFAULT_EAGER_STOP`]) does. The escape changes
/// only whether evaluation draws, so it has no part here.
pub fn allowed_actions(rules: &mut crate::agents::MoveRules, pose: &domain::Pose, stop: &StopEvidence) -> [bool; policy::ACTIONS] {
    // The rules see every step, the eager stop's too, as the agent's do.
    let forbidden = rules.forbidden(pose);
    let mut ok = [true; policy::ACTIONS];
    if crate::agents::DEFAULT_EAGER_STOP.allows_done(stop) {
        ok = [false; policy::ACTIONS];
        ok[policy::stop::DONE] = true;
        return ok;
    }
    for a in forbidden {
        ok[a] = false;
    }
    if !StopGate::REACH.allows_done(stop) {
        ok[policy::stop::DONE] = false;
    }
    ok
}

/// `probs` with the actions `allowed` does not allow removed and the rest rescaled, as
/// the agent removes them (`agents::forbid`).
pub fn masked(probs: &[f32], allowed: &[bool]) -> Vec<f32> {
    let mut p = probs.to_vec();
    for a in (0..allowed.len()).filter(|&a| !allowed[a]) {
        crate::agents::forbid(&mut p, a);
    }
    p
}

/// One n-step segment's loss: policy gradient with the advantage, value regression to
/// the n-step return, minus the entropy bonus. With `allowed` (one row per step), the
/// policy is the masked one: forbidden actions' logits sit at −10⁹, so they have no
/// probability, no entropy and no gradient, and a step where only one action was
/// allowed (the eager stop) teaches the policy head nothing.
fn segment_loss(cfg: &A3cConfig, logits: &[Tensor], values: &[Tensor], actions: &[usize], rewards: &[f32], allowed: &[[bool; policy::ACTIONS]], bootstrap: f32) -> candle::Result<Tensor> {
    let n = rewards.len();
    let mut returns = vec![0f32; n];
    let mut r = bootstrap;
    for t in (0..n).rev() {
        r = rewards[t] + cfg.gamma * r;
        returns[t] = r;
    }
    let mut logits = Tensor::cat(logits, 0)?; // (n, 6)
    if !allowed.is_empty() {
        let bias: Vec<f32> = allowed.iter().flatten().map(|&ok| if ok { 0.0 } else { -1e9 }).collect();
        logits = logits.broadcast_add(&Tensor::from_vec(bias, (allowed.len(), policy::ACTIONS), &Device::Cpu)?)?;
    }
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
/// it under the optimizer's lock. Stops after `cfg.seconds`. `progress` hears the run so
/// far about once a minute, from whichever worker finishes an episode after the minute.
pub fn a3c(
    h: Harness<'_>,
    net: &Policy,
    vars: &candle_nn::VarMap,
    episodes: &[Episode],
    cfg: &A3cConfig,
    progress: &(dyn Fn(&A3cReport) + Sync),
) -> Result<A3cReport, ServiceError> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let opt = Mutex::new(AdamW::new(vars.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() }).map_err(internal)?);
    let next = AtomicUsize::new(0);
    // The report so far, the returns' sum and when progress was last told.
    let report = Mutex::new((A3cReport::default(), 0f32, 0f64));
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
                        let mut rules = cfg.rules.then(crate::agents::MoveRules::defaults);
                        if rules.is_some() {
                            env = env.with_default_navigation();
                        }
                        let mut state = net.initial_state().map_err(internal)?;
                        let mut ret = 0.0f32;
                        while !env.done {
                            let (mut logits, mut values, mut actions, mut rewards, mut allowed) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
                            while !env.done && rewards.len() < cfg.rollout {
                                let seen = env.observe()?;
                                let out = net.step((&seen.visual, &seen.graph, &seen.waypoint, seen.memory), &state, true).map_err(internal)?;
                                let probs = policy::probabilities(&out.logits).map_err(internal)?;
                                let a = match &mut rules {
                                    None => policy::sample_index(&probs, rng.random()),
                                    Some(rules) => {
                                        let pose = env.pose();
                                        let ok = allowed_actions(rules, &pose, &seen.stop);
                                        let a = policy::sample_index(&masked(&probs, &ok), rng.random());
                                        rules.took(a, &pose);
                                        allowed.push(ok);
                                        a
                                    }
                                };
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
                                let out = net.step((&seen.visual, &seen.graph, &seen.waypoint, seen.memory), &state, false).map_err(internal)?;
                                out.value.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(internal)?[0]
                            };
                            let loss = segment_loss(cfg, &logits, &values, &actions, &rewards, &allowed, bootstrap).map_err(internal)?;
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
                        let now = t0.elapsed().as_secs_f64();
                        if now - r.2 >= PROGRESS_EVERY_S {
                            r.2 = now;
                            progress(&A3cReport { seconds: now, mean_return: r.1 / r.0.episodes as f32, steps_per_s: r.0.steps as f64 / now.max(1e-9), ..r.0.clone() });
                        }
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
    let (mut rep, ret_sum, _) = report.into_inner().expect("report lock");
    rep.seconds = t0.elapsed().as_secs_f64();
    rep.mean_return = ret_sum / rep.episodes.max(1) as f32;
    rep.steps_per_s = rep.steps as f64 / rep.seconds.max(1e-9);
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::MoveRules;
    use policy::{Sighting, ACTIONS};

    const MOVE: usize = 0;
    const LEFT: usize = 1;
    const DONE: usize = policy::stop::DONE;

    fn pose(x: f32, z: f32, yaw: u16) -> domain::Pose {
        domain::Pose { x, z, yaw, pitch: 0 }
    }

    fn nothing_seen() -> StopEvidence {
        StopEvidence { sightings: Vec::new(), blocked_ahead: false }
    }

    fn allowed_indices(ok: &[bool; ACTIONS]) -> Vec<usize> {
        (0..ACTIONS).filter(|&i| ok[i]).collect()
    }

    #[test]
    fn the_rules_forbid_a_failed_move_the_undoing_turn_and_turning_past_the_cap() {
        let mut r = MoveRules::defaults();
        let here = pose(1.0, 1.0, 90);
        // Nothing seen: Done is not backed, everything else is allowed.
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &here, &nothing_seen())), vec![0, 1, 2, 3, 4]);
        r.took(MOVE, &here);
        // The move left the agent where it was: not again from this cell and heading.
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &here, &nothing_seen())), vec![1, 2, 3, 4]);
        r.took(LEFT, &here);
        let turned = pose(1.0, 1.0, 45);
        // Right after a left turn, no right turn; the move is allowed at the new heading.
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &turned, &nothing_seen())), vec![0, 1, 3, 4]);
        // Seven turns in one cell: no more turning while the way ahead is not known blocked.
        let mut r = MoveRules::defaults();
        let mut yaw = 0u16;
        for _ in 0..crate::agents::DEFAULT_TURN_CAP {
            allowed_actions(&mut r, &pose(2.0, 2.0, yaw), &nothing_seen());
            r.took(LEFT, &pose(2.0, 2.0, yaw));
            yaw = (yaw + 315) % 360;
        }
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &pose(2.0, 2.0, yaw), &nothing_seen())), vec![0, 3, 4]);
        // Moving on to another cell starts a new stay.
        r.took(MOVE, &pose(2.0, 2.0, yaw));
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &pose(2.25, 2.0, yaw), &nothing_seen())), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn done_is_allowed_where_the_gate_backs_it_and_forced_where_the_eager_stop_does() {
        let mut r = MoveRules::defaults();
        let at = |d: f32| StopEvidence { sightings: vec![Sighting { relevance: 1.0, distance_m: d }], blocked_ahead: false };
        // Within the gate's 1.375 m but beyond the eager stop's 1.25 m: Done is one choice.
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &pose(0.0, 0.0, 0), &at(1.3))), vec![0, 1, 2, 3, 4, 5]);
        // Within the eager stop's reach: Done only.
        assert_eq!(allowed_indices(&allowed_actions(&mut r, &pose(0.0, 0.0, 0), &at(1.0))), vec![DONE]);
        // Too far: no Done.
        assert!(!allowed_actions(&mut r, &pose(0.0, 0.0, 0), &at(2.0))[DONE]);
    }

    #[test]
    fn masking_removes_forbidden_actions_and_rescales_the_rest() {
        let p = [0.4, 0.3, 0.1, 0.1, 0.05, 0.05];
        let mut ok = [true; ACTIONS];
        ok[MOVE] = false;
        ok[DONE] = false;
        let m = masked(&p, &ok);
        assert_eq!(m[MOVE], 0.0);
        assert_eq!(m[DONE], 0.0);
        assert!((m.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((m[LEFT] - 0.3 / 0.55).abs() < 1e-6);
        // Every draw lands on an allowed action.
        for k in 0..1000 {
            let a = policy::sample_index(&m, k as f32 / 1000.0);
            assert!(ok[a], "draw {k} chose {a}");
        }
    }

    #[test]
    fn the_masked_loss_gives_forbidden_actions_and_forced_steps_no_policy_gradient() {
        let cfg = A3cConfig { value_weight: 0.0, ..Default::default() };
        let logits = candle::Var::from_tensor(&Tensor::new(&[[0.5f32, -0.2, 0.1, 0.0, 0.3, -0.4], [0.2, 0.1, -0.3, 0.4, 0.0, 0.6]], &Device::Cpu).unwrap()).unwrap();
        let rows: Vec<Tensor> = (0..2).map(|i| logits.as_tensor().narrow(0, i, 1).unwrap()).collect();
        let values = vec![Tensor::new(&[[0.1f32]], &Device::Cpu).unwrap(), Tensor::new(&[[0.2f32]], &Device::Cpu).unwrap()];
        let mut first = [true; ACTIONS];
        first[MOVE] = false;
        let mut forced = [false; ACTIONS];
        forced[DONE] = true;
        let grad = |allowed: &[[bool; ACTIONS]]| -> Vec<Vec<f32>> {
            let loss = segment_loss(&cfg, &rows, &values, &[LEFT, DONE], &[0.5, 1.0], allowed, 0.0).unwrap();
            let g = loss.backward().unwrap();
            g.get(logits.as_tensor()).unwrap().to_vec2().unwrap()
        };
        let plain = grad(&[]);
        assert!(plain[0][MOVE].abs() > 1e-4 && plain[1].iter().any(|g| g.abs() > 1e-4), "{plain:?}");
        let with_rules = grad(&[first, forced]);
        assert_eq!(with_rules[0][MOVE], 0.0, "a forbidden action gets no gradient: {with_rules:?}");
        assert!(with_rules[0][LEFT].abs() > 1e-4, "the allowed ones still learn: {with_rules:?}");
        assert!(with_rules[1].iter().all(|g| g.abs() < 1e-7), "a forced Done teaches the policy nothing: {with_rules:?}");
    }

    /// Two validations over the same two episodes: the first succeeds once, directly;
    /// the second twice, the long way round. SR prefers the second, SPL the first.
    #[test]
    fn the_validation_score_and_the_selection_by_sr_or_spl() {
        let ep = |id: &str, optimal: u32| Episode {
            id: id.into(),
            scene: "FloorPlan1".into(),
            room_type: domain::RoomType::Kitchen,
            target: domain::Category::Toaster,
            start: pose(1.0, 1.0, 0),
            t_max: 100,
            optimal_actions: optimal,
            geodesic_m: 1.0,
            unseen: false,
        };
        let eps = [ep("a", 9), ep("b", 4)];
        let out = |id: &str, success: bool, steps: u32| Outcome { episode: id.into(), success, steps };
        // l = optimal + 1 (Done): a's l is 10, b's 5.
        let direct = ValScore::of(&eps, &[out("a", true, 10), out("b", false, 100)]);
        let long_way = ValScore::of(&eps, &[out("a", true, 40), out("b", true, 20)]);
        assert_eq!(direct, ValScore { sr: 0.5, spl: 0.5 });
        assert_eq!(long_way, ValScore { sr: 1.0, spl: (0.25 + 0.25) / 2.0 });
        assert!(Select::Sr.better(long_way, Some(direct)) && !Select::Sr.better(direct, Some(long_way)));
        assert!(Select::Spl.better(direct, Some(long_way)) && !Select::Spl.better(long_way, Some(direct)));
        // A tie keeps the first; the first validation is always kept.
        assert!(!Select::Sr.better(direct, Some(direct)) && !Select::Spl.better(direct, Some(direct)));
        assert!(Select::Spl.better(ValScore::default(), None));
        assert_eq!("spl".parse::<Select>(), Ok(Select::Spl));
        assert!("SPL%".parse::<Select>().unwrap_err().contains("--select"));
    }
}
