//! Per-episode graphs behind one service: create, integrate, query, summarise, drop.
//! Each graph has its own lock, so episodes never wait on each other. A graph nobody
//! has touched for the idle timeout is dropped when the next graph is made, so the
//! graphs of clients that died mid-episode do not pile up.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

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

/// A graph and when it was last used (milliseconds since the service started).
struct Entry {
    slot: Mutex<Slot>,
    used_ms: AtomicU64,
}

/// Graphs untouched this long are dropped by default.
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_secs(300);

/// The scene-graph service.
pub struct GraphService {
    embedder: Arc<dyn Embedder>,
    config: GraphConfig,
    graphs: Mutex<HashMap<u64, Arc<Entry>>>,
    next_id: AtomicU64,
    started: Instant,
    idle_timeout: Duration,
}

impl GraphService {
    pub fn new(embedder: Arc<dyn Embedder>, config: GraphConfig) -> Self {
        Self::with_idle_timeout(embedder, config, DEFAULT_IDLE_TIMEOUT)
    }

    pub fn with_idle_timeout(embedder: Arc<dyn Embedder>, config: GraphConfig, idle_timeout: Duration) -> Self {
        GraphService { embedder, config, graphs: Mutex::new(HashMap::new()), next_id: AtomicU64::new(1), started: Instant::now(), idle_timeout }
    }

    fn now_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    /// Runs `f` on graph `id`'s slot under its lock, marking the graph used.
    fn with_slot<T>(&self, id: u64, f: impl FnOnce(&mut Slot) -> T) -> Result<T> {
        let e = self.graphs.lock().expect("graphs lock").get(&id).cloned().ok_or(GraphError::GraphNotFound(id))?;
        e.used_ms.store(self.now_ms(), Ordering::Relaxed);
        let mut s = e.slot.lock().expect("graph lock");
        Ok(f(&mut s))
    }

    /// The text encoder every graph of the service embeds with.
    pub fn embedder(&self) -> &Arc<dyn Embedder> {
        &self.embedder
    }

    /// Graphs held now.
    pub fn len(&self) -> usize {
        self.graphs.lock().expect("graphs lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A new empty graph; `noise` applies to observations integrated through perception.
    /// Graphs idle longer than the timeout are dropped first.
    pub fn create(&self, noise: NoiseConfig, seed: u64) -> u64 {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let slot = Slot { graph: SceneGraph::new(self.config, self.embedder.clone()), perceiver: Perceiver::new(noise, seed) };
        let now = self.now_ms();
        let idle = self.idle_timeout.as_millis() as u64;
        let mut graphs = self.graphs.lock().expect("graphs lock");
        let before = graphs.len();
        graphs.retain(|_, e| now.saturating_sub(e.used_ms.load(Ordering::Relaxed)) <= idle);
        if graphs.len() < before {
            tracing::info!(evicted = before - graphs.len(), idle_s = self.idle_timeout.as_secs_f64(), "idle graphs dropped");
        }
        graphs.insert(id, Arc::new(Entry { slot: Mutex::new(slot), used_ms: AtomicU64::new(now) }));
        id
    }

    /// Runs perception on an observation and integrates the result.
    pub fn integrate_observation(&self, id: u64, pose: &Pose, features: &Features) -> Result<IntegrateReport> {
        self.with_slot(id, |s| {
            let dets = s.perceiver.detect(features, pose);
            s.graph.integrate(pose, &dets, &features.scan)
        })?
    }

    /// Integrates detections made elsewhere.
    pub fn integrate_detections(&self, id: u64, pose: &Pose, dets: &[ObjectDetection], scan: &FloorScan) -> Result<IntegrateReport> {
        self.with_slot(id, |s| s.graph.integrate(pose, dets, scan))?
    }

    pub fn subgraph(&self, id: u64, instruction: &str, cfg: &SubgraphConfig) -> Result<Subgraph> {
        self.with_slot(id, |s| s.graph.subgraph(instruction, cfg))?
    }

    /// Calls `f` with the (room-refreshed) graph.
    pub fn with_graph<T>(&self, id: u64, f: impl FnOnce(&SceneGraph) -> T) -> Result<T> {
        self.with_slot(id, |s| {
            s.graph.refresh_rooms();
            f(&s.graph)
        })
    }

    pub fn set_summary(&self, id: u64, node: u64, summary: &str) -> Result<()> {
        self.with_slot(id, |s| s.graph.set_summary(node, summary))?
    }

    /// Records a plan's summaries, skipping those whose node is gone or is an object (as
    /// the orchestrator does in process); returns how many were recorded.
    pub fn record_summaries(&self, id: u64, summaries: &[(u64, &str)]) -> Result<u32> {
        self.with_slot(id, |s| summaries.iter().filter(|(node, text)| s.graph.set_summary(*node, text).is_ok()).count() as u32)
    }

    pub fn drop_graph(&self, id: u64) -> Result<()> {
        self.graphs.lock().expect("graphs lock").remove(&id).map(|_| ()).ok_or(GraphError::GraphNotFound(id))
    }
}
