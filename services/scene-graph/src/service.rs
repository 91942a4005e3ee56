//! Per-episode graphs behind one service: create, integrate, query, summarise, drop.
//! Each graph has its own lock, so episodes never wait on each other.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use domain::{Features, FloorScan, Pose};

use crate::embed::Embedder;
use crate::error::{GraphError, Result};
use crate::graph::{GraphConfig, IntegrateReport, SceneGraph};
use crate::perception::{NoiseConfig, ObjectDetection, Perceiver};
use crate::subgraph::{Subgraph, SubgraphConfig};

struct Slot {
    graph: SceneGraph,
    perceiver: Perceiver,
}

/// The scene-graph service.
pub struct GraphService {
    embedder: Arc<dyn Embedder>,
    config: GraphConfig,
    graphs: Mutex<HashMap<u64, Arc<Mutex<Slot>>>>,
    next_id: AtomicU64,
}

impl GraphService {
    pub fn new(embedder: Arc<dyn Embedder>, config: GraphConfig) -> Self {
        GraphService { embedder, config, graphs: Mutex::new(HashMap::new()), next_id: AtomicU64::new(1) }
    }

    fn slot(&self, id: u64) -> Result<Arc<Mutex<Slot>>> {
        self.graphs.lock().expect("graphs lock").get(&id).cloned().ok_or(GraphError::GraphNotFound(id))
    }

    /// A new empty graph; `noise` applies to observations integrated through perception.
    pub fn create(&self, noise: NoiseConfig, seed: u64) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let slot = Slot { graph: SceneGraph::new(self.config, self.embedder.clone()), perceiver: Perceiver::new(noise, seed) };
        self.graphs.lock().expect("graphs lock").insert(id, Arc::new(Mutex::new(slot)));
        id
    }

    /// Runs perception on an observation and integrates the result.
    pub fn integrate_observation(&self, id: u64, pose: &Pose, features: &Features) -> Result<IntegrateReport> {
        let slot = self.slot(id)?;
        let mut s = slot.lock().expect("graph lock");
        let dets = s.perceiver.detect(features, pose);
        s.graph.integrate(pose, &dets, &features.scan)
    }

    /// Integrates detections made elsewhere.
    pub fn integrate_detections(&self, id: u64, pose: &Pose, dets: &[ObjectDetection], scan: &FloorScan) -> Result<IntegrateReport> {
        let slot = self.slot(id)?;
        let mut s = slot.lock().expect("graph lock");
        s.graph.integrate(pose, dets, scan)
    }

    pub fn subgraph(&self, id: u64, instruction: &str, cfg: &SubgraphConfig) -> Result<Subgraph> {
        let slot = self.slot(id)?;
        let mut s = slot.lock().expect("graph lock");
        s.graph.subgraph(instruction, cfg)
    }

    /// Calls `f` with the (room-refreshed) graph.
    pub fn with_graph<T>(&self, id: u64, f: impl FnOnce(&SceneGraph) -> T) -> Result<T> {
        let slot = self.slot(id)?;
        let mut s = slot.lock().expect("graph lock");
        s.graph.refresh_rooms();
        Ok(f(&s.graph))
    }

    pub fn set_summary(&self, id: u64, node: u64, summary: &str) -> Result<()> {
        let slot = self.slot(id)?;
        let mut s = slot.lock().expect("graph lock");
        s.graph.set_summary(node, summary)
    }

    pub fn drop_graph(&self, id: u64) -> Result<()> {
        self.graphs.lock().expect("graphs lock").remove(&id).map(|_| ()).ok_or(GraphError::GraphNotFound(id))
    }
}
