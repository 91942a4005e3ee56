//! Reference agents: `random` (uniform over the six actions, the paper's Random row) and
//! `oracle` (the simulator's shortest-path expert, which must score SR = SPL = 100), and
//! the learned `sage-nav` agent.

use std::sync::Arc;
use std::time::Instant;

use async_trait::async_trait;
use domain::{Action, Episode, ObserveOptions, Result, ServiceError, SessionId, Simulator};
use policy::{Policy, Recurrent, StopGate, Without};
use scenegraph::{Embedder, NoiseConfig};

use crate::navigator::Navigator;
use crate::planning::{PlanRecord, PlanSource, Timing};
use crate::remote::{GraphServer, RemotePolicy};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An agent chooses one action per step.
#[async_trait]
pub trait Agent: Send {
    /// Name as the CLI and the result JSON spell it.
    fn name(&self) -> &'static str;
    /// Called at the start of every episode.
    fn reset(&mut self, episode: &Episode);
    /// Prepares the episode on `session` before its first step, as a simulator's reset
    /// prepares a scene: what the agent sets up on servers and the episode's first
    /// observation. Runners call it after `reset` and time it apart from the steps. The
    /// default does nothing; an agent not begun prepares in its first `act`.
    async fn begin(&mut self, _sim: &dyn Simulator, _session: SessionId, _episode: &Episode) -> Result<()> {
        Ok(())
    }
    /// The next action. `session` lets privileged agents (the oracle) query the simulator.
    async fn act(&mut self, sim: &dyn Simulator, session: SessionId, episode: &Episode) -> Result<Action>;
    /// The current episode's plans and, per step, the plan it used (planning agents only).
    fn trace(&self) -> Option<Trace> {
        None
    }
    /// The plan the last step used (cheap: the live stream asks every step).
    fn current_plan(&self) -> Option<u32> {
        None
    }
    /// The policy server this agent's episode runs on, when it is remote.
    fn policy_addr(&self) -> Option<&str> {
        None
    }
    /// The scene-graph server this agent's episode builds its graph on, when it is remote.
    fn graph_addr(&self) -> Option<&str> {
        None
    }
    /// Ends the current episode: releases what it holds on servers (a policy session, a
    /// graph). Call after reading [`Agent::trace`]; the next episode starts with `reset`.
    async fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// What a planning agent did in its current episode.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Trace {
    pub plans: Vec<PlanRecord>,
    /// For each step, the id of the plan whose waypoint it used.
    pub step_plans: Vec<Option<u32>>,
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
        self.rng = episode_rng(self.seed, episode);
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

/// Where the policy network runs: here, or behind a policy server.
pub enum PolicyHandle {
    Local(Arc<Policy>),
    Remote(RemotePolicy),
}

/// SAGE-Nav: the learned policy driving every step, on inputs from the scene graph built
/// online and the planner's waypoints (`crate::navigator`). Greedy unless `sample`, or,
/// with an escape ([`SageNavAgent::with_escape`]), at a pose it keeps coming back to.
pub struct SageNavAgent {
    net: PolicyHandle,
    encoder: Arc<dyn Embedder>,
    planner: Arc<dyn PlanSource>,
    timing: Timing,
    without: Without,
    noise: NoiseConfig,
    sample: bool,
    /// When the policy's Done is taken ([`StopGate::Off`] unless [`SageNavAgent::with_stop_gate`]).
    stop_gate: StopGate,
    /// Done choices the gate turned into another action, over the agent's life.
    vetoed: u64,
    /// Done taken unasked where this gate backs it; never when [`StopGate::Off`]
    /// ([`SageNavAgent::with_eager_stop`]).
    eager_stop: StopGate,
    /// Dones taken that way, over the agent's life.
    eager: u64,
    /// Greedy, but an action drawn from the policy at a pose already stood in more than
    /// this many times this episode (0: never; [`SageNavAgent::with_escape`]).
    escape_after: u32,
    /// Frontier waypoints past the plan ([`SageNavAgent::with_exploration`]), and the
    /// rules they follow ([`SageNavAgent::with_frontiers`]).
    explore: bool,
    frontiers: crate::navigator::Frontiers,
    /// This episode's poses and how often the agent has stood in each.
    visits: Visits,
    /// The blocked-move memory, held turns and the turn cap, and what they remember.
    rules: MoveRules,
    /// Run each episode's navigator with [`Navigator::with_waypoint_give_up`].
    give_up_waypoints: bool,
    /// Run each episode's navigator with [`Navigator::with_retry`].
    retry_given_up: bool,
    seed: u64,
    rng: ChaCha8Rng,
    /// The episode's navigator and, for a local network, its recurrent state.
    episode: Option<(Navigator, Option<Recurrent>)>,
    step_plans: Vec<Option<u32>>,
    /// Build each episode's graph on this scene-graph server instead of in process.
    graph_server: Option<GraphServer>,
    /// Per-step stage times, kept when asked for ([`SageNavAgent::with_stage_times`]).
    stages: Option<Vec<StageTimes>>,
    /// The episode's first observation, made by [`Agent::begin`] for the first step.
    first: Option<domain::Observation>,
}

/// What the agent observes at every step.
const OBSERVE: ObserveOptions = ObserveOptions { resolution: 64, frame: false };

/// Where one step's time went, milliseconds: the observation, perception through to the
/// policy's inputs (detection, the graph, the subgraph, F_v), and the policy's action.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    pub observe_ms: f64,
    pub perceive_ms: f64,
    pub act_ms: f64,
}

impl SageNavAgent {
    /// `timing` says how plans reach the loop: in steps (deterministic) or from a worker;
    /// `planner` answers them in steps mode.
    #[allow(clippy::too_many_arguments)]
    pub fn new(net: Arc<Policy>, encoder: Arc<dyn Embedder>, planner: Arc<dyn PlanSource>, timing: Timing, without: Without, noise: NoiseConfig, sample: bool, seed: u64) -> Self {
        Self::with_policy(PolicyHandle::Local(net), encoder, planner, timing, without, noise, sample, seed)
    }

    #[allow(clippy::too_many_arguments)]
    pub fn with_policy(net: PolicyHandle, encoder: Arc<dyn Embedder>, planner: Arc<dyn PlanSource>, timing: Timing, without: Without, noise: NoiseConfig, sample: bool, seed: u64) -> Self {
        SageNavAgent { net, encoder, planner, timing, without, noise, sample, stop_gate: StopGate::Off, vetoed: 0, eager_stop: StopGate::Off, eager: 0, escape_after: 0, explore: false, frontiers: Default::default(), visits: Default::default(), rules: MoveRules::default(), give_up_waypoints: false, retry_given_up: false, seed, rng: ChaCha8Rng::seed_from_u64(seed), episode: None, step_plans: Vec::new(), graph_server: None, stages: None, first: None }
    }

    /// Makes the episode's navigator (its graph on the graph server, if one is set) and
    /// the local network's initial state, unless the episode already has them.
    async fn prepare(&mut self, episode: &Episode) -> Result<()> {
        if self.episode.is_some() {
            return Ok(());
        }
        let seed = sim::fnv1a(episode.id.as_bytes());
        let mut nav = Navigator::new(self.encoder.clone(), episode.target, self.noise.clone(), seed, self.without, self.timing.clone())?.with_exploration(self.explore).with_frontiers(self.frontiers).with_waypoint_give_up(self.give_up_waypoints).with_retry(self.retry_given_up);
        // A policy server builds F_v from the cells it is sent.
        nav = nav.with_dense_visual(matches!(self.net, PolicyHandle::Local(_)));
        if let Some(server) = &mut self.graph_server {
            nav = nav.with_remote_graph(server.create(&self.noise, seed).await?);
        }
        let state = match &self.net {
            PolicyHandle::Local(net) => Some(net.initial_state().map_err(internal)?),
            PolicyHandle::Remote(_) => None,
        };
        self.episode = Some((nav, state));
        Ok(())
    }

    /// Runs every episode's navigator with its exploration ([`Navigator::with_exploration`]).
    pub fn with_exploration(mut self, on: bool) -> Self {
        self.explore = on;
        self
    }

    /// The rules every episode's frontiers follow ([`Navigator::with_frontiers`]; the
    /// default is [`crate::navigator::Frontiers::V2`]).
    pub fn with_frontiers(mut self, frontiers: crate::navigator::Frontiers) -> Self {
        self.frontiers = frontiers;
        self
    }

    /// Keeps every step's [`StageTimes`], across episodes (for benchmarks).
    pub fn with_stage_times(mut self) -> Self {
        self.stages = Some(Vec::new());
        self
    }

    /// Takes the policy's Done only when `gate` says the agent's perception backs it.
    pub fn with_stop_gate(mut self, gate: StopGate) -> Self {
        self.stop_gate = gate;
        self
    }

    /// Says Done as soon as `gate` backs it, whatever the policy chose: the policy
    /// sometimes walks on with the target already seen within reach. The policy's own
    /// Done still goes through the stop gate. [`StopGate::Off`] (the default) turns it
    /// off: only the policy says Done.
    pub fn with_eager_stop(mut self, gate: StopGate) -> Self {
        self.eager_stop = gate;
        self
    }

    /// How many Dones [`SageNavAgent::with_eager_stop`] took that the policy did not choose.
    pub fn eager_dones(&self) -> u64 {
        self.eager
    }

    /// Breaks the greedy policy's cycles: at a pose the agent has already stood in more
    /// than `after` times this episode, the action is drawn from the policy's
    /// probabilities (through the stop gate) instead of taken greedily. The draws come
    /// from the episode's seeded generator, so results stay deterministic. 0 turns it off.
    pub fn with_escape(mut self, after: u32) -> Self {
        self.escape_after = after;
        self
    }

    /// Remembers, per episode, each cell and heading from which a MoveAhead had no effect
    /// and never takes MoveAhead there again: the policy's next choice among the other
    /// actions is taken instead. The world is static, so that move would fail again.
    pub fn with_blocked_memory(mut self, on: bool) -> Self {
        self.rules.blocked_memory = on;
        self
    }

    /// Never undoes the previous step's turn: right after a RotateLeft the policy's
    /// RotateRight is replaced by its next choice, and the other way round. A greedy
    /// policy otherwise dithers between two headings, two steps at a time.
    pub fn with_held_turns(mut self, on: bool) -> Self {
        self.rules.hold_turns = on;
        self
    }

    /// Caps the turns taken in place: once the agent has turned `cap` times in one stay at
    /// a cell, its turns are replaced by the policy's next choice, which moves it on,
    /// unless a MoveAhead from there is known to fail ([`SageNavAgent::with_blocked_memory`]).
    /// Seven turns of 45° have faced every heading; a greedy policy that has lost its way
    /// otherwise spins in place until the step budget runs out. 0 turns it off.
    pub fn with_turn_cap(mut self, cap: u32) -> Self {
        self.rules.turn_cap = cap;
        self
    }

    /// Gives up on waypoints that bring no progress ([`Navigator::with_waypoint_give_up`]).
    pub fn with_waypoint_give_up(mut self, on: bool) -> Self {
        self.give_up_waypoints = on;
        self
    }

    /// Tries given-up places again once nothing is left ([`Navigator::with_retry`]).
    pub fn with_retry_given_up(mut self, on: bool) -> Self {
        self.retry_given_up = on;
        self
    }

    /// How many steps [`SageNavAgent::with_turn_cap`] has forbidden turning at.
    pub fn capped_turns(&self) -> u64 {
        self.rules.capped
    }

    /// The navigation `up`, `bench loop` and `eval`'s defaults use: the stop gate
    /// [`StopGate::REACH`], the escape after [`DEFAULT_ESCAPE_AFTER`] visits, the
    /// blocked-move memory, held turns, the eager stop, the turn cap, the waypoint
    /// give-up and the retry of what was given up as their defaults say.
    pub fn with_default_navigation(self) -> Self {
        self.with_stop_gate(StopGate::REACH).with_escape(DEFAULT_ESCAPE_AFTER).with_blocked_memory(DEFAULT_BLOCKED_MEMORY).with_held_turns(DEFAULT_HOLD_TURNS).with_eager_stop(DEFAULT_EAGER_STOP).with_turn_cap(DEFAULT_TURN_CAP).with_waypoint_give_up(DEFAULT_WAYPOINT_GIVE_UP).with_retry_given_up(DEFAULT_RETRY_GIVEN_UP)
    }

    /// How many times the stop gate has turned a Done into another action.
    pub fn vetoed_dones(&self) -> u64 {
        self.vetoed
    }

    /// The stage times kept so far (empty unless [`SageNavAgent::with_stage_times`]).
    pub fn stage_times(&self) -> &[StageTimes] {
        self.stages.as_deref().unwrap_or(&[])
    }

    /// Builds every episode's scene graph on `server` (perception runs there too).
    pub fn with_graph_server(mut self, server: GraphServer) -> Self {
        self.graph_server = Some(server);
        self
    }
}

/// The escape the CLI, `up` and `bench loop` use ([`SageNavAgent::with_escape`]): a draw
/// at a pose stood in more than this many times. Chosen on iTHOR val (README, *Results*).
pub const DEFAULT_ESCAPE_AFTER: u32 = 3;

/// Whether the CLI, `up` and `bench loop` keep the blocked-move memory
/// ([`SageNavAgent::with_blocked_memory`]). Chosen on iTHOR val (README, *Results*).
pub const DEFAULT_BLOCKED_MEMORY: bool = true;

/// Whether the CLI, `up` and `bench loop` hold turns ([`SageNavAgent::with_held_turns`]).
/// Chosen on iTHOR val, together with the blocked-move memory (README, *Results*).
pub const DEFAULT_HOLD_TURNS: bool = true;

/// The eager stop the CLI, `up` and `bench loop` use ([`SageNavAgent::with_eager_stop`]):
/// the stop gate's test, half a grid step nearer than the gate's own 1.375 m. Chosen on iTHOR
/// and RoboTHOR val over 1.0–1.5 m and reach 0.3–0.7 (README, *Results*): at 1.375 m it
/// stops short of deep objects (a fridge) that the policy walks one step closer to.
pub const DEFAULT_EAGER_STOP: StopGate = StopGate::Reach { min_reach: StopGate::DEFAULT_MIN_REACH, within_m: 1.25 };

/// The turn cap the CLI, `up` and `bench loop` use ([`SageNavAgent::with_turn_cap`]):
/// seven turns, by which every heading has been faced. Chosen on RoboTHOR val over 4–12
/// and checked on iTHOR val (README, *Results*).
pub const DEFAULT_TURN_CAP: u32 = 7;

/// Whether the CLI, `up` and `bench loop` try given-up places again once nothing is
/// left to head for ([`SageNavAgent::with_retry_given_up`]). Chosen on RoboTHOR val and
/// checked on iTHOR val (README, *Results*).
pub const DEFAULT_RETRY_GIVEN_UP: bool = true;

/// Whether the CLI, `up` and `bench loop` give up on waypoints that bring no progress
/// ([`SageNavAgent::with_waypoint_give_up`]). Chosen on RoboTHOR val and checked on iTHOR
/// val (README, *Results*).
pub const DEFAULT_WAYPOINT_GIVE_UP: bool = true;

/// The rules on moves the agent applies before it chooses, and what they remember of
/// the episode: the blocked-move memory ([`SageNavAgent::with_blocked_memory`]), held
/// turns ([`SageNavAgent::with_held_turns`]) and the turn cap
/// ([`SageNavAgent::with_turn_cap`]). Evaluation removes the actions they forbid from
/// the policy's probabilities; A3C's rollouts can sample under the same rules
/// ([`crate::train::A3cConfig::rules`]). All off by default.
#[derive(Debug, Clone, Default)]
pub struct MoveRules {
    /// Never repeat a MoveAhead that had no effect.
    pub blocked_memory: bool,
    /// Never turn straight back.
    pub hold_turns: bool,
    /// Turns allowed in one stay at a cell while the move ahead is not known to be
    /// blocked (0: any number).
    pub turn_cap: u32,
    /// This episode's cells and headings from which a MoveAhead had no effect.
    blocked: std::collections::HashSet<(i32, i32, u16)>,
    /// This episode's previous action and the cell and heading it was taken from.
    last: Option<(usize, (i32, i32, u16))>,
    /// The cell the agent has stood in since its last move, and the turns taken there.
    stay: Option<((i32, i32), u32)>,
    /// Steps at which the cap forbade turning, over the rules' life.
    capped: u64,
}

impl MoveRules {
    /// The rules as the CLI, `up` and `bench loop` use them.
    pub fn defaults() -> Self {
        MoveRules { blocked_memory: DEFAULT_BLOCKED_MEMORY, hold_turns: DEFAULT_HOLD_TURNS, turn_cap: DEFAULT_TURN_CAP, ..Default::default() }
    }

    /// Forgets the episode (the switches stay).
    pub fn reset(&mut self) {
        self.blocked.clear();
        self.last = None;
        self.stay = None;
    }

    /// At `pose`, before choosing: notes whether the last MoveAhead left the agent where
    /// it was, and returns the actions (indices into [`Action::ALL`]) the rules forbid
    /// here, in the order they are removed. They never forbid Done or the looks.
    pub fn forbidden(&mut self, pose: &domain::Pose) -> Vec<usize> {
        let here = move_key(pose);
        if self.last == Some((MOVE_AHEAD, here)) {
            self.blocked.insert(here);
        }
        let blocked = self.blocked.contains(&here);
        let mut out = Vec::new();
        if self.blocked_memory && blocked {
            out.push(MOVE_AHEAD);
        }
        if let Some(undo) = self.last.and_then(|(a, _)| undo_of(a)).filter(|_| self.hold_turns) {
            out.push(undo);
        }
        if self.turn_cap > 0 && self.turns_at(here) >= self.turn_cap && !blocked {
            out.extend([ROTATE_LEFT, ROTATE_RIGHT]);
            self.capped += 1;
        }
        out
    }

    /// Turns taken in the current stay, if the agent is still in `here`'s cell.
    fn turns_at(&self, here: (i32, i32, u16)) -> u32 {
        match self.stay {
            Some(((i, j), turns)) if (i, j) == (here.0, here.1) => turns,
            _ => 0,
        }
    }

    /// Records that action `action` was taken at `pose`.
    pub fn took(&mut self, action: usize, pose: &domain::Pose) {
        let here = move_key(pose);
        let turned = matches!(action, ROTATE_LEFT | ROTATE_RIGHT);
        self.stay = Some(((here.0, here.1), self.turns_at(here) + u32::from(turned)));
        self.last = Some((action, here));
    }
}

/// Where a MoveAhead starts from: the cell and the heading (the pitch does not change it).
fn move_key(p: &domain::Pose) -> (i32, i32, u16) {
    let (i, j) = p.grid();
    (i, j, p.yaw)
}

/// A grid pose as a key: the cell (0.25 m) and the heading.
fn pose_key(p: &domain::Pose) -> (i32, i32, u16, i16) {
    let (i, j) = p.grid();
    (i, j, p.yaw, p.pitch)
}

/// An agent's draws for one episode, from its seed and the episode (so an episode's
/// draws do not depend on the ones run before it).
pub(crate) fn episode_rng(seed: u64, episode: &Episode) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ sim::fnv1a(episode.id.as_bytes()))
}

/// The poses of one episode and how often each has been stood in: where the escape
/// ([`SageNavAgent::with_escape`]) draws.
#[derive(Debug, Default)]
pub(crate) struct Visits(std::collections::HashMap<(i32, i32, u16, i16), u32>);

impl Visits {
    /// Counts a step at `pose`; whether the pose has now been stood in more than `after`
    /// times (never, with `after` 0).
    pub(crate) fn trapped(&mut self, pose: &domain::Pose, after: u32) -> bool {
        let stood = self.0.entry(pose_key(pose)).or_insert(0);
        *stood += 1;
        after > 0 && *stood > after
    }

    pub(crate) fn clear(&mut self) {
        self.0.clear();
    }
}

const MOVE_AHEAD: usize = 0;
const ROTATE_LEFT: usize = 1;
const ROTATE_RIGHT: usize = 2;
const _: () = assert!(matches!(Action::ALL[MOVE_AHEAD], Action::MoveAhead) && matches!(Action::ALL[ROTATE_LEFT], Action::RotateLeft) && matches!(Action::ALL[ROTATE_RIGHT], Action::RotateRight));

/// The turn that would undo action `a`, if `a` is a turn.
fn undo_of(a: usize) -> Option<usize> {
    match a {
        ROTATE_LEFT => Some(ROTATE_RIGHT),
        ROTATE_RIGHT => Some(ROTATE_LEFT),
        _ => None,
    }
}

/// Removes action `a` from `probs` and rescales the rest to sum to one (left as it is
/// if nothing else has any probability).
pub(crate) fn forbid(probs: &mut [f32], a: usize) {
    let rest: f32 = probs.iter().enumerate().filter(|&(i, _)| i != a).map(|(_, p)| p).sum();
    if rest > 0.0 {
        probs[a] = 0.0;
        probs.iter_mut().for_each(|p| *p /= rest);
    }
}

fn internal(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(e.to_string())
}

#[async_trait]
impl Agent for SageNavAgent {
    fn name(&self) -> &'static str {
        "sage-nav"
    }
    fn reset(&mut self, episode: &Episode) {
        self.rng = episode_rng(self.seed, episode);
        // An episode not finished leaves its session and graph to the servers' idle eviction.
        self.episode = None;
        self.first = None;
        self.step_plans.clear();
        self.visits.clear();
        self.rules.reset();
    }
    async fn begin(&mut self, sim: &dyn Simulator, session: SessionId, episode: &Episode) -> Result<()> {
        self.prepare(episode).await?;
        if let PolicyHandle::Remote(r) = &mut self.net {
            r.open().await?;
        }
        self.first = Some(sim.observe(session, OBSERVE).await?);
        Ok(())
    }
    async fn act(&mut self, sim: &dyn Simulator, session: SessionId, episode: &Episode) -> Result<Action> {
        let t0 = Instant::now();
        let obs = match self.first.take() {
            Some(obs) => obs,
            None => sim.observe(session, OBSERVE).await?,
        };
        let t1 = Instant::now();
        let forbidden = self.rules.forbidden(&obs.pose);
        self.prepare(episode).await?;
        let (nav, state) = self.episode.as_mut().expect("episode state");
        let target = nav.target().name();
        let inputs = match nav.remote_graph() {
            Some(g) => {
                let sub = g.step(&obs.features, &obs.pose, target).await?;
                nav.inputs(self.planner.as_ref(), &obs.features, &obs.pose, sub)?
            }
            None => nav.perceive(self.planner.as_ref(), &obs.features, &obs.pose)?,
        };
        self.step_plans.push(inputs.plan);
        let t2 = Instant::now();
        let trapped = self.visits.trapped(&obs.pose, self.escape_after);
        let sample = self.sample || trapped;
        let u = sample.then(|| self.rng.random::<f32>());
        let mut probs = match (&mut self.net, state) {
            (PolicyHandle::Local(net), Some(state)) => {
                let out = net.step((&inputs.visual, &inputs.graph, &inputs.waypoint, inputs.memory), state, false).map_err(internal)?;
                *state = out.state;
                policy::probabilities(&out.logits).map_err(internal)?
            }
            (PolicyHandle::Remote(r), _) => {
                // The action is chosen here from the server's probabilities, with this
                // agent's own draw, so a remote policy acts exactly as a local one.
                let (_, probs) = r.act_cells(&inputs.cells, &inputs.reach, &nav.goal_table(), &inputs.graph, &inputs.waypoint, inputs.memory, false).await?;
                if probs.len() != Action::ALL.len() {
                    return Err(ServiceError::invalid("probabilities", format!("the policy server sent {} probabilities for {} actions", probs.len(), Action::ALL.len())));
                }
                probs
            }
            (PolicyHandle::Local(_), None) => return Err(internal("a local policy without its state")),
        };
        for &a in &forbidden {
            forbid(&mut probs, a);
        }
        let choice = self.stop_gate.choose(&probs, &inputs.stop, u);
        self.vetoed += choice.vetoed as u64;
        let eager = self.eager_stop != StopGate::Off && choice.action != policy::stop::DONE && self.eager_stop.allows_done(&inputs.stop);
        self.eager += eager as u64;
        let i = if eager { policy::stop::DONE } else { choice.action };
        self.rules.took(i, &obs.pose);
        if let Some(stages) = &mut self.stages {
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1000.0;
            stages.push(StageTimes { observe_ms: ms(t0, t1), perceive_ms: ms(t1, t2), act_ms: ms(t2, Instant::now()) });
        }
        let action = Action::ALL.get(i).copied().ok_or_else(|| ServiceError::invalid("action", format!("the policy chose action {i} of {}", Action::ALL.len())))?;
        if let Some((nav, _)) = self.episode.as_mut() {
            nav.took(action);
        }
        Ok(action)
    }
    fn current_plan(&self) -> Option<u32> {
        self.step_plans.last().copied().flatten()
    }
    fn policy_addr(&self) -> Option<&str> {
        match &self.net {
            PolicyHandle::Remote(r) => Some(r.addr()).filter(|a| !a.is_empty()),
            PolicyHandle::Local(_) => None,
        }
    }
    fn graph_addr(&self) -> Option<&str> {
        self.graph_server.as_ref().map(|g| g.addr()).filter(|a| !a.is_empty())
    }
    async fn finish(&mut self) -> Result<()> {
        if let PolicyHandle::Remote(r) = &mut self.net {
            r.close().await?;
        }
        if let Some(g) = self.episode.as_mut().and_then(|(nav, _)| nav.remote_graph()) {
            g.close().await?;
        }
        Ok(())
    }
    fn trace(&self) -> Option<Trace> {
        let plans = self.episode.as_ref().map(|(nav, _)| nav.history().to_vec()).unwrap_or_default();
        Some(Trace { plans, step_plans: self.step_plans.clone() })
    }
}
