//! From observations alone the graph recovers an apartment's rooms: exploring
//! systematically with noise off, its top-level clusters are pure, cover the rooms, and
//! hold about one node per object seen.

use std::sync::Arc;

use orchestrator::explore::explore;
use scenegraph::evaluate::score_rooms;
use scenegraph::{GraphConfig, NoiseConfig, Perceiver, SceneGraph, TextEncoder};
use sim::SimulatorService;

#[test]
fn an_explored_apartment_s_rooms_are_recovered() {
    let enc = Arc::new(TextEncoder::load_default().expect("MiniLM (run `sagenav models fetch`)"));
    let sim = SimulatorService::default();
    let scene = sim.scenes_store().get("FloorPlan_Val2_1").unwrap();
    let mut graph = SceneGraph::new(GraphConfig::default(), enc);
    let mut perceiver = Perceiver::new(NoiseConfig::off(), 1);
    let ex = explore(&sim, &scene, &mut perceiver, &mut graph, 2).unwrap();
    let spec = &scene.world.spec;
    let seen = ex.seen.iter().copied().filter(|&i| spec.object(i).is_some_and(|o| !o.category.is_structure())).collect();
    let s = score_rooms(&mut graph, |i| spec.object(i).map(|o| o.room), &seen);
    assert_eq!(s.rooms_found, spec.rooms.len(), "{s:?}");
    assert!(s.purity >= 0.85 && s.coverage >= 0.85, "{s:?}");
    assert!((s.node_count_ratio - 1.0).abs() <= 0.05, "{s:?}");
}
