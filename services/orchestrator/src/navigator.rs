//! The SAGE-Nav control loop's per-step perception and planning, shared by training and
//! evaluation: detect → integrate into the scene graph built online → compact subgraph
//! → plan (every [`REPLAN_EVERY`] steps, or when the waypoint is reached) → the policy's
//! inputs. The planner is called at most once per replan and its answer is used until
//! the next one, so the policy never waits on reasoning between replans.

use std::collections::BTreeSet;
use std::sync::Arc;

use domain::{CellStats, Category, Features, Pose, ServiceError};
use planner::{PlanRequest, Planner};
use policy::{semantic_map, GraphInput, WaypointInput, Without};
use scenegraph::{Embedder, GraphConfig, NoiseConfig, Perceiver, SceneGraph, SubgraphConfig};

/// Steps between replans.
pub const REPLAN_EVERY: u32 = 20;
/// A waypoint this close (metres, on the floor) counts as reached.
pub const WAYPOINT_REACHED_M: f32 = 1.0;

fn internal(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(e.to_string())
}

/// What the policy sees at one step.
pub struct Inputs {
    /// F_v, `CELLS × (dim + 4)`.
    pub visual: Vec<f32>,
    /// The observation's cells F_v was built from (kept compact for training).
    pub cells: Vec<CellStats>,
    pub graph: GraphInput,
    pub waypoint: WaypointInput,
}

/// Per-episode perception, graph and plan state.
pub struct Navigator {
    encoder: Arc<dyn Embedder>,
    graph: SceneGraph,
    perceiver: Perceiver,
    target: Category,
    q: Arc<[f32]>,
    without: Without,
    waypoints: Vec<(Vec<f32>, [f32; 3])>,
    since_plan: Option<u32>,
    /// Planner calls so far.
    pub plans: u32,
}

impl Navigator {
    /// `seed` seeds the detector's noise (use the episode id's hash for reproducibility).
    pub fn new(encoder: Arc<dyn Embedder>, target: Category, noise: NoiseConfig, seed: u64, without: Without) -> Result<Self, ServiceError> {
        let q = encoder.embed(target.name()).map_err(internal)?;
        Ok(Navigator {
            graph: SceneGraph::new(GraphConfig::default(), encoder.clone()),
            encoder,
            perceiver: Perceiver::new(noise, seed),
            target,
            q,
            without,
            waypoints: Vec::new(),
            since_plan: None,
            plans: 0,
        })
    }

    /// The target's embedding.
    pub fn goal(&self) -> Arc<[f32]> {
        self.q.clone()
    }

    /// Integrates one observation and returns the policy's inputs for this step.
    pub fn perceive(&mut self, planner: &Planner, features: &Features, pose: &Pose) -> Result<Inputs, ServiceError> {
        let dets = self.perceiver.detect(features, pose);
        self.graph.integrate(pose, &dets, &features.scan).map_err(internal)?;
        let sub = self.graph.subgraph(self.target.name(), &SubgraphConfig::default()).map_err(internal)?;
        let here = [pose.x, 0.0, pose.z];
        self.waypoints.retain(|(_, p)| ((p[0] - here[0]).powi(2) + (p[2] - here[2]).powi(2)).sqrt() > WAYPOINT_REACHED_M);
        if !self.without.hgp && (self.waypoints.is_empty() || self.since_plan.is_none_or(|t| t >= REPLAN_EVERY)) {
            let visited = BTreeSet::new();
            let (plan, _) = planner.plan(&PlanRequest { target: self.target, target_embedding: &self.q, subgraph: &sub, agent: here, visited: &visited });
            let emb = |id: Option<u64>| id.and_then(|id| sub.nodes.iter().find(|n| n.node.id == id)).map(|n| n.node.embedding.clone());
            self.waypoints = plan
                .waypoints
                .iter()
                .filter(|w| !(self.without.unseen && w.is_virtual))
                .map(|w| (if w.is_virtual { self.q.to_vec() } else { emb(w.node).unwrap_or_else(|| self.q.to_vec()) }, w.position))
                .collect();
            self.since_plan = Some(0);
            self.plans += 1;
        }
        if let Some(t) = self.since_plan.as_mut() {
            *t += 1;
        }
        let waypoint = match self.waypoints.first() {
            Some((e, p)) if !self.without.hgp => WaypointInput::new(e, pose, *p),
            _ => WaypointInput::target_only(&self.q),
        };
        Ok(Inputs {
            visual: semantic_map(&features.cells, self.encoder.as_ref(), &self.q).map_err(internal)?,
            cells: features.cells.clone(),
            graph: GraphInput::from_subgraph(&sub, pose, self.encoder.dim()),
            waypoint,
        })
    }
}
