//! Unseen-target prior accuracy (issue #4): for every (test scene, target present in it)
//! pair, build the scene's explored graph with the target hidden — no detection of the
//! target's instances, and none labelled with the target, is integrated — plan for the
//! target, and ask whether φ's argmax cluster c* lies in a room of a type where that
//! target occurs (DESIGN.md §3's table).
//!
//! A scene is rendered once; each target replays its recorded detections with the
//! target's removed, so hiding costs integration time, not rendering time.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use domain::{Category, FloorScan, Pose, ServiceError};
use planner::{PlanRequest, Planner};
use scenegraph::{Embedder, GraphConfig, Level, ObjectDetection, Perceiver, SceneGraph, SubgraphConfig};
use serde::Serialize;
use sim::{Scene, SimulatorService};

use crate::explore::lattice;

/// One observation of a systematic exploration, as the graph receives it.
pub struct Recorded {
    pub pose: Pose,
    pub detections: Vec<ObjectDetection>,
    pub scan: FloorScan,
}

/// Renders a scene's exploration lattice once and keeps what perception produced.
pub fn record(sim: &SimulatorService, scene: &Scene, perceiver: &mut Perceiver, stride: i32) -> Result<Vec<Recorded>, ServiceError> {
    let options = domain::ObserveOptions { resolution: 64, frame: false };
    lattice(scene, stride)
        .into_iter()
        .map(|state| {
            let (features, _) = sim.observe_state(scene, state, options)?;
            let pose = scene.world.grid.pose(state);
            let detections = perceiver.detect(&features, &pose);
            Ok(Recorded { pose, detections, scan: features.scan.clone() })
        })
        .collect()
}

/// The graph of `recorded` with every trace of `hidden` (if any) removed.
pub fn hidden_graph(recorded: &[Recorded], scene: &Scene, hidden: Option<Category>, encoder: Arc<dyn Embedder>) -> Result<SceneGraph, ServiceError> {
    let spec = &scene.world.spec;
    let mut graph = SceneGraph::new(GraphConfig::default(), encoder);
    for r in recorded {
        let keep: Vec<ObjectDetection> = r
            .detections
            .iter()
            .filter(|d| hidden.is_none_or(|t| d.category != t && d.instance.and_then(|i| spec.object(i)).is_none_or(|o| o.category != t)))
            .cloned()
            .collect();
        graph.integrate(&r.pose, &keep, &r.scan).map_err(|e| ServiceError::Internal(e.to_string()))?;
    }
    graph.refresh_rooms();
    Ok(graph)
}

/// One case's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct PriorCase {
    pub scene: String,
    pub target: Category,
    /// Groups φ was computed over.
    pub clusters: usize,
    /// The argmax cluster's id and the room type its centroid lies in.
    pub chosen: Option<u64>,
    pub room_type: Option<domain::RoomType>,
    pub correct: bool,
    pub backend: String,
    /// Why the heuristic answered part of the plan, if it did.
    pub fallback: Option<String>,
    pub llm_invocations: u32,
    pub cache_hits: u32,
    pub latency_ms: f64,
}

/// Plans for `target` over `graph` and scores φ's argmax against the scene's rooms.
pub fn evaluate_case(planner: &Planner, graph: &mut SceneGraph, scene: &Scene, target: Category, encoder: &dyn Embedder) -> Result<PriorCase, ServiceError> {
    let spec = &scene.world.spec;
    let sub = graph.subgraph(target.name(), &SubgraphConfig::default()).map_err(|e| ServiceError::Internal(e.to_string()))?;
    let q = encoder.embed(target.name()).map_err(|e| ServiceError::Internal(e.to_string()))?;
    let visited = BTreeSet::new();
    let (ax, az) = spec.bounds.center();
    let req = PlanRequest { target, target_embedding: &q, subgraph: &sub, agent: [ax, 0.0, az], visited: &visited };
    let (plan, acct) = planner.plan(&req);
    let positions: BTreeMap<u64, [f32; 3]> = sub.nodes.iter().filter(|n| n.node.level == Level::Group).map(|n| (n.node.id, n.node.position)).collect();
    let chosen = plan.prior.iter().max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0))).map(|(&id, _)| id);
    let room_type = chosen.and_then(|id| positions.get(&id)).and_then(|p| spec.room_at(p[0], p[2])).map(|r| spec.rooms[r].room_type);
    Ok(PriorCase {
        scene: spec.name.clone(),
        target,
        clusters: plan.prior.len(),
        chosen,
        room_type,
        correct: room_type.is_some_and(|t| t.targets().contains(&target)),
        backend: plan.backend,
        fallback: acct.fallback.clone(),
        llm_invocations: acct.llm_invocations,
        cache_hits: acct.cache_hits,
        latency_ms: acct.latency_ms,
    })
}

/// The targets placed in a scene, in category order.
pub fn targets_in(scene: &Scene) -> Vec<Category> {
    let set: BTreeSet<Category> = scene.world.spec.objects.iter().map(|o| o.category).filter(|c| c.is_target()).collect();
    set.into_iter().collect()
}

/// Wilson score interval at 95% for `k` successes of `n`.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p, z) = (n as f64, k as f64 / n as f64, 1.96f64);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

#[cfg(test)]
mod tests {
    use super::wilson95;

    #[test]
    fn wilson_interval_brackets_the_rate() {
        let [lo, hi] = wilson95(80, 100);
        assert!(lo < 0.8 && 0.8 < hi);
        assert!((lo - 0.711).abs() < 0.01 && (hi - 0.867).abs() < 0.01, "{lo} {hi}");
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
    }
}
