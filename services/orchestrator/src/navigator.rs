//! The SAGE-Nav control loop's per-step perception and planning, shared by training and
//! evaluation: detect → integrate into the scene graph built online → compact subgraph
//! → the policy's inputs. Plans are asked for on the triggers of DESIGN §8 (episode
//! start, waypoint reached, no progress for [`DEADLOCK_STEPS`], a drifted summary), and
//! when a plan that came back with no waypoint has a new place to plan for
//! ([`Trigger::Grown`]). They arrive by the episode's [`Timing`]; the step never waits
//! for one.
//!
//! The graph lives in this process ([`GraphHandle::Local`]) or on a scene-graph server
//! ([`GraphHandle::Remote`], where perception runs too); everything after the subgraph
//! is one code path.

use std::collections::{BTreeSet, HashMap};
use std::sync::{mpsc, Arc};

use domain::{Action, CellStats, Category, Features, Pose, ServiceError};
use planner::{Accounting, Plan};
use policy::{semantic_map, target_reach, GoalTable, GraphInput, LastAction, Memory, SpatialMemory, StopEvidence, TargetReach, WaypointInput, Without};
use scenegraph::{Embedder, GraphConfig, Level, NoiseConfig, Perceiver, SceneGraph, Subgraph, SubgraphConfig};

use crate::planning::{PlanJob, PlanRecord, PlanSource, Ticket, Timing, Trigger};
use crate::remote::RemoteGraph;

/// A waypoint this close (metres, on the floor) counts as reached (DESIGN §8: 1.5 m).
pub const WAYPOINT_REACHED_M: f32 = 1.5;
/// Steps without progress toward the active waypoint (or without any waypoint) that
/// count as a deadlock and ask for a new plan.
pub const DEADLOCK_STEPS: u32 = 20;
/// Getting this much closer (metres) to the active waypoint counts as progress.
pub const PROGRESS_M: f32 = 0.25;
/// A frontier waypoint is at least this far (metres) from the agent when chosen.
pub const FRONTIER_MIN_M: f32 = 2.0;
/// Frontiers this close (metres) to one given up on are not chosen again; so are a
/// plan's waypoints this close to one given up on ([`Navigator::with_waypoint_give_up`]).
pub const FRONTIER_GIVEN_UP_M: f32 = 1.0;

/// The rules the exploration's frontiers follow ([`Navigator::with_frontiers`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Frontiers {
    /// Session 18's: the walk to a frontier stops at every cell where a wall was seen,
    /// and a frontier reached is dropped and may be chosen again.
    V1,
    /// Session 42's, the default: the walk crosses free floor where a wall was also
    /// seen (a door's cells: [`policy::SpatialMemory::frontier`]), and a frontier
    /// reached while it is still one is spent and not chosen again.
    #[default]
    V2,
}

impl Frontiers {
    /// The CLI's and the provenance's name: `1` or `2`.
    pub fn tag(self) -> u8 {
        match self {
            Frontiers::V1 => 1,
            Frontiers::V2 => 2,
        }
    }
}

impl std::str::FromStr for Frontiers {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "1" => Ok(Frontiers::V1),
            "2" => Ok(Frontiers::V2),
            other => Err(format!("--frontiers takes 1 or 2, got {other:?}")),
        }
    }
}

/// Distance on the floor (x, z) between two positions.
fn floor_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn internal(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(e.to_string())
}

/// The nodes of `sub` a plan can send the agent to: groups, rooms, and the target.
fn places(sub: &Subgraph, target: Category) -> impl Iterator<Item = u64> + '_ {
    sub.nodes.iter().filter(move |n| n.node.level != Level::Object || n.node.category == Some(target)).map(|n| n.node.id)
}

/// What the policy sees at one step.
pub struct Inputs {
    /// F_v, `CELLS × (dim + 5)` (`policy::semantic_map`); empty if the navigator does not
    /// build it ([`Navigator::with_dense_visual`]).
    pub visual: Vec<f32>,
    /// The observation's cells and reach F_v was built from (kept compact for training).
    pub cells: Vec<CellStats>,
    pub reach: Vec<f32>,
    /// What the stop gate weighs: the detections behind `reach`, and whether the way
    /// ahead is blocked.
    pub stop: StopEvidence,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
    /// The previous step's action, whether it moved the agent, and the agent's map.
    pub memory: Memory,
    /// The plan this step's waypoint came from (`None` before the first arrives).
    pub plan: Option<u32>,
    /// Whether the subgraph holds an object of the target's category (a teacher's cue;
    /// the policy sees the graph itself).
    pub target_seen: bool,
}

/// A plan asked for and not yet in use, with the embeddings of the nodes of the
/// subgraph it was asked on (its waypoints' embeddings are looked up there).
enum Pending {
    /// Computed; usable from step `ready_at`.
    Ready { id: u32, ready_at: u32, reply: Result<(Plan, Accounting), ServiceError>, nodes: HashMap<u64, Vec<f32>> },
    /// On the worker.
    Waiting { id: u32, ticket: Ticket, nodes: HashMap<u64, Vec<f32>> },
}

/// The frontier being explored: where, the closest the agent has come, and the steps
/// since it last came closer.
#[derive(Debug, Clone, Copy)]
struct Frontier {
    at: [f32; 3],
    best: f32,
    stalled: u32,
}

/// One of the active plan's waypoints.
#[derive(Debug, Clone)]
struct Waypoint {
    embedding: Vec<f32>,
    at: [f32; 3],
    /// The group it grounds, for a region's waypoint.
    group: Option<u64>,
    /// Whether it is a seen target's (never given up on).
    target: bool,
}

/// Where the episode's scene graph is built.
pub enum GraphHandle {
    /// In this process: the detector and the graph.
    Local { graph: Box<SceneGraph>, perceiver: Perceiver },
    /// On a scene-graph server, which runs the detector with the episode's noise and seed.
    Remote(RemoteGraph),
}

/// Per-episode perception, graph and plan state.
pub struct Navigator {
    encoder: Arc<dyn Embedder>,
    graph: GraphHandle,
    target: Category,
    q: Arc<[f32]>,
    without: Without,
    timing: Timing,
    step: u32,
    /// The active plan's id and its remaining waypoints.
    active: Option<u32>,
    waypoints: Vec<Waypoint>,
    /// [`Navigator::with_waypoint_give_up`], and the waypoints given up on.
    give_up: bool,
    given_up_waypoints: Vec<[f32; 3]>,
    /// [`Navigator::with_exploration`]: groups whose waypoint was reached, and the
    /// frontier being explored (with its own progress count) and those given up on.
    explore: bool,
    visited: BTreeSet<u64>,
    frontier: Option<Frontier>,
    given_up: Vec<[f32; 3]>,
    /// [`Navigator::with_frontiers`], and the frontiers reached (within
    /// [`WAYPOINT_REACHED_M`]) while still frontiers: standing there did not reveal what
    /// lies beyond, so with [`Frontiers::V2`] they are not chosen again.
    frontiers: Frontiers,
    spent: Vec<[f32; 3]>,
    /// [`Navigator::with_retry`]: once nothing is left to head for, what was given up is
    /// tried again.
    retry: bool,
    pending: Option<Pending>,
    /// The places (groups, rooms, the target) of the subgraph the last plan was asked on.
    asked_on: BTreeSet<u64>,
    /// Closest distance to the active waypoint so far, and steps since it last improved.
    best: f32,
    stalled: u32,
    history: Vec<PlanRecord>,
    /// The action taken after the last [`Self::inputs`] ([`Self::took`]) and the pose it
    /// was taken from: the next step's [`LastAction`].
    took: Option<(usize, Pose)>,
    last_pose: Option<Pose>,
    /// The agent's own map: free floor and walls its scans saw, where it stood, the
    /// moves that failed.
    memory: SpatialMemory,
    /// Whether [`Inputs::visual`] is built ([`Self::with_dense_visual`]).
    dense_visual: bool,
}

impl Navigator {
    /// `seed` seeds the detector's noise (use the episode id's hash for reproducibility).
    pub fn new(encoder: Arc<dyn Embedder>, target: Category, noise: NoiseConfig, seed: u64, without: Without, timing: Timing) -> Result<Self, ServiceError> {
        let q = encoder.embed(target.name()).map_err(internal)?;
        Ok(Navigator {
            graph: GraphHandle::Local { graph: Box::new(SceneGraph::new(GraphConfig::default(), encoder.clone())), perceiver: Perceiver::new(noise, seed) },
            encoder,
            target,
            q,
            without,
            timing,
            step: 0,
            active: None,
            waypoints: Vec::new(),
            give_up: false,
            given_up_waypoints: Vec::new(),
            explore: false,
            visited: BTreeSet::new(),
            frontier: None,
            given_up: Vec::new(),
            frontiers: Frontiers::default(),
            spent: Vec::new(),
            retry: false,
            pending: None,
            asked_on: BTreeSet::new(),
            best: f32::INFINITY,
            stalled: 0,
            history: Vec::new(),
            took: None,
            last_pose: None,
            memory: SpatialMemory::new(),
            dense_visual: true,
        })
    }

    /// Whether to build F_v itself ([`Inputs::visual`]; on by default). A policy server
    /// sent the cells builds it there ([`crate::remote::RemotePolicy::act_cells`]).
    pub fn with_dense_visual(mut self, on: bool) -> Self {
        self.dense_visual = on;
        self
    }

    /// The categories' embeddings and their relevance to this episode's target, as F_v
    /// mixes them.
    pub fn goal_table(&self) -> GoalTable<'_> {
        GoalTable::new(self.encoder.as_ref(), &self.q)
    }

    /// Builds the episode's graph on a scene-graph server instead of in this process.
    pub fn with_remote_graph(mut self, remote: RemoteGraph) -> Self {
        self.graph = GraphHandle::Remote(remote);
        self
    }

    /// Explores past the plan: a group whose waypoint the agent reached is not planned
    /// again, and while the target is not in the graph and the plan has no waypoint
    /// left, the waypoint is the nearest frontier of the agent's own map
    /// ([`SpatialMemory::frontier`]), with the target's embedding as a virtual waypoint
    /// has. A frontier is kept until it is reached, stops being one, or brings no
    /// progress for [`DEADLOCK_STEPS`] (then it is given up). Without it the plan's
    /// seen groups are planned again and again, and once they are reached the policy has
    /// no waypoint to head for: in a multi-room scene the rooms not yet seen are never
    /// proposed.
    pub fn with_exploration(mut self, on: bool) -> Self {
        self.explore = on;
        self
    }

    /// The rules the frontiers follow ([`Frontiers`]; the default is
    /// [`Frontiers::V2`]). On 100 RoboTHOR val episodes the waypoint teacher, driving,
    /// succeeded in 74 with `V1` and 97 with `V2` (README *Results*, session 42).
    pub fn with_frontiers(mut self, frontiers: Frontiers) -> Self {
        self.frontiers = frontiers;
        self
    }

    /// Gives up on a waypoint that brings no progress: once [`DEADLOCK_STEPS`] pass
    /// without the agent coming [`PROGRESS_M`] closer to the active waypoint, that
    /// waypoint is dropped and remembered, the next one (or the exploration's frontier)
    /// takes over, and later plans' waypoints within [`FRONTIER_GIVEN_UP_M`] of it are
    /// left out. A plan that keeps the same first waypoint (within that distance) keeps
    /// its progress count, so replanning on a stale summary does not hide a deadlock. A
    /// seen target's waypoint is never given up. Without it a waypoint behind a wall
    /// holds the agent in a pocket: every replan names it again and restarts the count.
    pub fn with_waypoint_give_up(mut self, on: bool) -> Self {
        self.give_up = on;
        self
    }

    /// Tries again what was given up once nothing is left to head for: when the target
    /// is unseen, the plan has no waypoint and every frontier of the agent's map is one
    /// given up on (or within [`FRONTIER_GIVEN_UP_M`] of one), the given-up frontiers and
    /// plan waypoints are forgotten, so the nearest frontier is chosen again and the next
    /// plan's waypoints are kept. Without it the agent has nowhere to go for the rest of
    /// the episode, and the policy, with no waypoint, turns in place.
    pub fn with_retry(mut self, on: bool) -> Self {
        self.retry = on;
        self
    }

    /// The target's embedding.
    pub fn goal(&self) -> Arc<[f32]> {
        self.q.clone()
    }

    pub fn target(&self) -> Category {
        self.target
    }

    /// The scene-graph server's graph, when the graph is remote.
    pub fn remote_graph(&mut self) -> Option<&mut RemoteGraph> {
        match &mut self.graph {
            GraphHandle::Remote(r) => Some(r),
            GraphHandle::Local { .. } => None,
        }
    }

    /// The modules this navigator runs without.
    pub fn without(&self) -> Without {
        self.without
    }

    /// The agent's own map so far.
    pub fn memory(&self) -> &SpatialMemory {
        &self.memory
    }

    /// The active waypoint's position: the plan's next, or the frontier being explored.
    pub fn waypoint(&self) -> Option<[f32; 3]> {
        if self.without.hgp {
            return None;
        }
        self.waypoints.first().map(|w| w.at).or(self.frontier.map(|f| f.at))
    }

    /// Every plan asked for so far.
    pub fn history(&self) -> &[PlanRecord] {
        &self.history
    }

    /// Integrates one observation into the local graph and returns the policy's inputs
    /// for this step. `planner` is used only with [`Timing::Steps`]; an async worker has
    /// its own. A remote graph is stepped by [`RemoteGraph::step`], then [`Self::inputs`].
    pub fn perceive(&mut self, planner: &dyn PlanSource, features: &Features, pose: &Pose) -> Result<Inputs, ServiceError> {
        let GraphHandle::Local { graph, perceiver } = &mut self.graph else {
            return Err(internal("a remote scene graph is stepped with RemoteGraph::step, then Navigator::inputs"));
        };
        let dets = perceiver.detect(features, pose);
        graph.integrate(pose, &dets, &features.scan).map_err(internal)?;
        let sub = graph.subgraph(self.target.name(), &SubgraphConfig::default()).map_err(internal)?;
        self.inputs(planner, features, pose, sub)
    }

    /// The policy's inputs for this step, from the observation and the graph's current
    /// subgraph for the target; asks for and takes in plans on the way.
    pub fn inputs(&mut self, planner: &dyn PlanSource, features: &Features, pose: &Pose, sub: Subgraph) -> Result<Inputs, ServiceError> {
        if !self.without.hgp {
            let here = [pose.x, 0.0, pose.z];
            if let Some(trigger) = self.trigger(here, &sub) {
                if self.pending.is_none() {
                    self.request(trigger, planner, sub.clone(), here);
                }
            }
            self.poll();
        }
        self.step += 1;
        let last = self.last_action(pose);
        self.last_pose = Some(*pose);
        self.memory.observe(pose, &features.scan, last.no_effect && last.action == Some(Action::MoveAhead.index()));
        let memory = Memory { last, map: self.memory.crop(pose) };
        let target_seen = sub.nodes.iter().any(|n| n.node.category == Some(self.target));
        if self.explore {
            self.explore_frontier(pose, target_seen);
        }
        let waypoint = match (self.waypoints.first(), self.frontier) {
            _ if self.without.hgp => WaypointInput::target_only(&self.q),
            (Some(w), _) => WaypointInput::new(&w.embedding, pose, w.at),
            (None, Some(f)) => WaypointInput::new(&self.q, pose, f.at),
            (None, None) => WaypointInput::target_only(&self.q),
        };
        let TargetReach { cells: reach, sightings } = target_reach(&features.detections, features.resolution, pose, self.encoder.as_ref(), &self.q).map_err(internal)?;
        Ok(Inputs {
            target_seen,
            visual: if self.dense_visual { semantic_map(&features.cells, &reach, self.encoder.as_ref(), &self.q).map_err(internal)? } else { Vec::new() },
            cells: features.cells.clone(),
            reach,
            stop: StopEvidence::new(sightings, &memory.map),
            graph: GraphInput::from_subgraph(&sub, pose, self.encoder.dim()),
            waypoint,
            memory,
            plan: self.active,
        })
    }

    /// Keeps, drops or chooses the frontier for this step ([`Self::with_exploration`]).
    fn explore_frontier(&mut self, pose: &Pose, target_seen: bool) {
        if self.without.hgp || target_seen || !self.waypoints.is_empty() {
            self.frontier = None;
            return;
        }
        let dist = |p: [f32; 3]| floor_distance(p, [pose.x, 0.0, pose.z]);
        if let Some(f) = &mut self.frontier {
            let d = dist(f.at);
            let open = self.memory.is_frontier(f.at[0], f.at[2]);
            if d <= WAYPOINT_REACHED_M || !open {
                if open && self.frontiers == Frontiers::V2 {
                    self.spent.push(f.at);
                }
                self.frontier = None;
            } else if d < f.best - PROGRESS_M {
                (f.best, f.stalled) = (d, 0);
            } else {
                f.stalled += 1;
                if f.stalled >= DEADLOCK_STEPS {
                    self.given_up.push(f.at);
                    self.frontier = None;
                }
            }
        }
        if self.frontier.is_none() {
            self.frontier = self.nearest_frontier(pose);
        }
        let given_up = !self.given_up.is_empty() || !self.given_up_waypoints.is_empty();
        if self.frontier.is_none() && self.retry && given_up {
            self.given_up.clear();
            self.given_up_waypoints.clear();
            self.frontier = self.nearest_frontier(pose);
        }
    }

    /// The nearest frontier not given up on ([`SpatialMemory::frontier`]).
    fn nearest_frontier(&self, pose: &Pose) -> Option<Frontier> {
        let skip = |x: f32, z: f32| self.given_up.iter().chain(&self.spent).any(|&g| floor_distance(g, [x, 0.0, z]) < FRONTIER_GIVEN_UP_M);
        self.memory.frontier(pose, FRONTIER_MIN_M, self.frontiers == Frontiers::V2, skip).map(|(x, z)| {
            let at = [x, 0.0, z];
            Frontier { at, best: floor_distance(at, [pose.x, 0.0, pose.z]), stalled: 0 }
        })
    }

    /// Records the action chosen from this step's inputs: the next step's inputs say
    /// what it was and whether it changed the pose.
    pub fn took(&mut self, action: Action) {
        if let Some(pose) = self.last_pose {
            self.took = Some((action.index(), pose));
        }
    }

    /// The last action, seen from `pose`: it had no effect if the pose is the one it was
    /// taken from (poses lie on the simulator's grid, so equality is exact).
    fn last_action(&self, pose: &Pose) -> LastAction {
        match self.took {
            Some((a, from)) => LastAction { action: Some(a), no_effect: from == *pose },
            None => LastAction::default(),
        }
    }

    /// Drops reached waypoints and tracks progress; says whether to ask for a plan.
    fn trigger(&mut self, here: [f32; 3], sub: &Subgraph) -> Option<Trigger> {
        if self.step == 0 {
            return Some(Trigger::Start);
        }
        let dist = |p: &[f32; 3]| floor_distance(*p, here);
        let before = self.waypoints.len();
        let (explore, visited) = (self.explore, &mut self.visited);
        self.waypoints.retain(|w| {
            let keep = dist(&w.at) > WAYPOINT_REACHED_M;
            if !keep && explore {
                visited.extend(w.group);
            }
            keep
        });
        if self.waypoints.len() < before {
            self.best = f32::INFINITY;
            self.stalled = 0;
            return Some(Trigger::Reached);
        }
        // A plan that came back empty is asked again as soon as the graph holds a place
        // it was not asked on, not a deadlock window later. A failed plan is not: a
        // planner that is down is asked once per window.
        let empty = self.waypoints.is_empty() && self.pending.is_none() && self.history.last().is_some_and(|r| r.applied_at.is_some());
        if empty && places(sub, self.target).any(|id| !self.asked_on.contains(&id)) {
            self.best = f32::INFINITY;
            self.stalled = 0;
            return Some(Trigger::Grown);
        }
        // A newly seen target is planned for at once (the plan puts it first).
        let sighted = sub.nodes.iter().any(|n| n.node.level == Level::Object && n.node.category == Some(self.target) && !self.asked_on.contains(&n.node.id));
        if sighted && self.pending.is_none() {
            self.best = f32::INFINITY;
            self.stalled = 0;
            return Some(Trigger::Sighted);
        }
        match self.waypoints.first() {
            Some(w) if dist(&w.at) < self.best - PROGRESS_M => {
                self.best = dist(&w.at);
                self.stalled = 0;
            }
            _ => self.stalled += 1,
        }
        if self.stalled >= DEADLOCK_STEPS {
            self.best = f32::INFINITY;
            self.stalled = 0;
            if self.give_up && self.waypoints.first().is_some_and(|w| !w.target) {
                let w = self.waypoints.remove(0);
                self.given_up_waypoints.push(w.at);
            }
            return Some(Trigger::Deadlock);
        }
        let stale = sub.nodes.iter().any(|n| n.node.level != Level::Object && n.node.summary.is_some() && n.node.summary_stale);
        stale.then_some(Trigger::Stale)
    }

    fn request(&mut self, trigger: Trigger, planner: &dyn PlanSource, subgraph: Subgraph, agent: [f32; 3]) {
        let id = self.history.len() as u32 + 1;
        self.asked_on = places(&subgraph, self.target).collect();
        self.history.push(PlanRecord {
            id,
            trigger,
            requested_at: self.step,
            applied_at: None,
            backend: String::new(),
            waypoints: 0,
            planned: Vec::new(),
            llm_invocations: 0,
            summary_invocations: 0,
            cache_hits: 0,
            latency_ms: 0.0,
            error: None,
        });
        let nodes = subgraph.nodes.iter().map(|n| (n.node.id, n.node.embedding.clone())).collect();
        let visited = if self.explore { self.visited.clone() } else { BTreeSet::new() };
        let job = PlanJob { target: self.target, target_embedding: self.q.clone(), subgraph, agent, visited };
        self.pending = Some(match &self.timing {
            Timing::Steps(k) => {
                let reply = job.run(planner);
                // The calls are made now; they count even if the episode ends before the
                // plan would have arrived.
                if let Ok((_, acct)) = &reply {
                    let rec = &mut self.history[id as usize - 1];
                    (rec.llm_invocations, rec.summary_invocations, rec.cache_hits, rec.latency_ms) = (acct.llm_invocations, acct.summary_invocations, acct.cache_hits, acct.latency_ms);
                }
                Pending::Ready { id, ready_at: self.step + k, reply, nodes }
            }
            Timing::Async(worker) => Pending::Waiting { id, ticket: worker.submit(job), nodes },
        });
    }

    /// Puts an arrived plan in use; a failed one leaves the current plan in place.
    fn poll(&mut self) {
        let (id, reply, nodes) = match self.pending.take() {
            Some(Pending::Ready { id, ready_at, reply, nodes }) if ready_at <= self.step => (id, reply, nodes),
            Some(Pending::Waiting { id, ticket, nodes }) => match ticket.rx.try_recv() {
                Ok(reply) => (id, reply, nodes),
                Err(mpsc::TryRecvError::Empty) => {
                    self.pending = Some(Pending::Waiting { id, ticket, nodes });
                    return;
                }
                Err(mpsc::TryRecvError::Disconnected) => (id, Err(ServiceError::Unavailable("the planner dropped the request".into())), nodes),
            },
            other => {
                self.pending = other;
                return;
            }
        };
        let rec = &mut self.history[id as usize - 1];
        match reply {
            Err(e) => rec.error = Some(e.to_string()),
            Ok((plan, acct)) => {
                rec.applied_at = Some(self.step);
                rec.backend = plan.backend.clone();
                rec.llm_invocations = acct.llm_invocations;
                rec.summary_invocations = acct.summary_invocations;
                rec.cache_hits = acct.cache_hits;
                rec.latency_ms = acct.latency_ms;
                // The LLM's summaries go back into the graph, which then says when they go stale.
                for (&group, text) in &plan.summaries {
                    match &mut self.graph {
                        GraphHandle::Local { graph, .. } => {
                            let _ = graph.set_summary(group, text);
                        }
                        GraphHandle::Remote(r) => r.queue_summary(group, text),
                    }
                }
                let emb = |node: Option<u64>| node.and_then(|id| nodes.get(&id)).cloned();
                // The waypoints are a seen target's (if any), then one per region in order.
                let first_region = plan.waypoints.len().saturating_sub(plan.regions.len());
                let group = |i: usize| i.checked_sub(first_region).and_then(|r| plan.regions.get(r).copied().flatten());
                let given_up = |w: &planner::Waypoint, target: bool| !target && self.given_up_waypoints.iter().any(|&g| floor_distance(g, w.position) < FRONTIER_GIVEN_UP_M);
                let before = self.waypoints.first().map(|w| w.at);
                self.waypoints = plan
                    .waypoints
                    .iter()
                    .enumerate()
                    .filter(|(i, w)| !(self.without.unseen && w.is_virtual) && !given_up(w, *i < first_region))
                    .map(|(i, w)| Waypoint { embedding: if w.is_virtual { self.q.to_vec() } else { emb(w.node).unwrap_or_else(|| self.q.to_vec()) }, at: w.position, group: group(i), target: i < first_region })
                    .collect();
                let kept = self.give_up && before.zip(self.waypoints.first().map(|w| w.at)).is_some_and(|(a, b)| floor_distance(a, b) < FRONTIER_GIVEN_UP_M);
                rec.waypoints = self.waypoints.len();
                rec.planned = plan.waypoints.iter().filter(|w| !(self.without.unseen && w.is_virtual)).map(|w| (w.label.clone(), w.position)).collect();
                self.active = Some(id);
                if !kept {
                    self.best = f32::INFINITY;
                    self.stalled = 0;
                }
            }
        }
    }
}
