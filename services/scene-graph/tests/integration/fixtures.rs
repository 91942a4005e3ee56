//! Small graphs with embeddings chosen by hand, so expected values can be computed by hand.

use std::collections::HashMap;
use std::sync::Arc;

use domain::{Category, FloorScan, Pose};
use scenegraph::{Embedder, GraphConfig, ObjectDetection, Result, SceneGraph};

/// A fixed table of 2-D unit embeddings.
pub struct Table(pub HashMap<String, Vec<f32>>);

impl Embedder for Table {
    fn embed(&self, text: &str) -> Result<Arc<[f32]>> {
        Ok(self.0.get(text).cloned().unwrap_or_else(|| vec![0.0, 0.0]).into())
    }
    fn dim(&self) -> usize {
        2
    }
}

pub fn table() -> Arc<dyn Embedder> {
    let mut m = HashMap::new();
    m.insert("Toaster".to_string(), vec![1.0, 0.0]);
    m.insert("Microwave".to_string(), vec![0.6, 0.8]);
    m.insert("Bed".to_string(), vec![0.0, 1.0]);
    m.insert("Chair".to_string(), vec![0.8, 0.6]);
    m.insert("ArmChair".to_string(), vec![0.8, 0.6]);
    m.insert("kitchen".to_string(), vec![1.0, 0.0]);
    Arc::new(Table(m))
}

pub fn graph() -> SceneGraph {
    // τ = 0.55 so the hand examples sit either side of it.
    SceneGraph::new(GraphConfig { min_observations: 1, merge_threshold: 0.55, ..GraphConfig::default() }, table())
}

pub fn det(category: Category, x: f32, y: f32, z: f32) -> ObjectDetection {
    ObjectDetection { category, centroid: [x, y, z], extent: [x - 0.1, z - 0.1, x + 0.1, z + 0.1], bbox: [0, 0, 1, 1], confidence: 0.9, pixels: 40, instance: None }
}

pub fn pose() -> Pose {
    Pose { x: 0.0, z: -1.0, yaw: 0, pitch: 0 }
}

pub fn integrate(g: &mut SceneGraph, dets: &[ObjectDetection]) {
    g.integrate(&pose(), dets, &FloorScan::default()).unwrap();
}
