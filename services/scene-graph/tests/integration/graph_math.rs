//! The graph's rules against hand-computed values: the merge score S_ij, online averaging
//! of groups, data association, edges, summary drift, and the S(v) ranking.

use std::collections::BTreeMap;

use domain::{Category, FloorScan};
use scenegraph::{boosted, relevance, Edge, GraphError, Level, Relation, SubgraphConfig};

use crate::fixtures::{det, graph, integrate, pose};

#[test]
fn the_merge_rule_joins_close_similar_objects_and_separates_the_rest() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0)]);
    let group = g.nodes().find(|n| n.level == Level::Group).unwrap().clone();
    // S = 0.4·exp(−0.5²/2) + 0.6·cos([1,0],[0.6,0.8]) = 0.4·0.88250 + 0.6·0.6 = 0.71300
    let s = g.merge_score([0.5, 0.9, 0.0], &[0.6, 0.8], &group);
    assert!((s - 0.71300).abs() < 1e-4, "{s}");
    integrate(&mut g, &[det(Category::Microwave, 0.5, 0.9, 0.0)]);
    assert_eq!(g.count(Level::Group), 1, "S = 0.713 ≥ 0.55 merges");
    // The group is now at (0.25, 0.9, 0) with f = [0.8, 0.4]. A bed at (1.0, 0.5, 0):
    // d² = 0.75² + 0.4² = 0.7225; S = 0.4·exp(−0.36125) + 0.6·0.4/√0.8 = 0.27870 + 0.26833 = 0.54703 < 0.55.
    let group = g.nodes().find(|n| n.level == Level::Group).unwrap().clone();
    let s = g.merge_score([1.0, 0.5, 0.0], &[0.0, 1.0], &group);
    assert!((s - 0.54703).abs() < 1e-4, "{s}");
    integrate(&mut g, &[det(Category::Bed, 1.0, 0.5, 0.0)]);
    assert_eq!(g.count(Level::Group), 2, "the bed founds its own group");
}

#[test]
fn groups_are_the_online_average_of_their_members() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0)]);
    integrate(&mut g, &[det(Category::Microwave, 0.6, 0.9, 0.2)]);
    let group = g.nodes().find(|n| n.level == Level::Group).unwrap().clone();
    assert_eq!(group.children.len(), 2);
    let close = |a: [f32; 3], b: [f32; 3]| (0..3).all(|k| (a[k] - b[k]).abs() < 1e-5);
    assert!(close(group.position, [0.3, 0.9, 0.1]), "{:?}", group.position);
    assert!((group.embedding[0] - 0.8).abs() < 1e-6 && (group.embedding[1] - 0.4).abs() < 1e-6);
    // Re-observing the microwave at (0.8, 0.9, 0.2) moves it to the mean (0.7, 0.9, 0.2),
    // and the group to the mean of its members, (0.35, 0.9, 0.1).
    integrate(&mut g, &[det(Category::Microwave, 0.8, 0.9, 0.2)]);
    let group = g.nodes().find(|n| n.level == Level::Group).unwrap().clone();
    assert!(close(group.position, [0.35, 0.9, 0.1]), "{:?}", group.position);
}

#[test]
fn a_re_observed_object_updates_its_node_and_two_chairs_a_metre_apart_stay_two() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Chair, 1.0, 0.45, 1.0), det(Category::Chair, 2.0, 0.45, 1.0)]);
    assert_eq!(g.count(Level::Object), 2);
    integrate(&mut g, &[det(Category::Chair, 1.15, 0.45, 1.1)]);
    assert_eq!(g.count(Level::Object), 2, "0.18 m away: the same chair");
    let first = g.nodes().find(|n| n.level == Level::Object && n.position[0] < 1.5).unwrap();
    assert_eq!(first.observations, 2);
    assert!((first.position[0] - 1.075).abs() < 1e-5);
    // Another category at the same spot is another object.
    integrate(&mut g, &[det(Category::Toaster, 1.0, 0.45, 1.0)]);
    assert_eq!(g.count(Level::Object), 3);
}

#[test]
fn edges_link_near_objects_and_every_parent_both_ways() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0), det(Category::Microwave, 1.2, 0.9, 0.0), det(Category::Bed, 4.0, 0.5, 0.0)]);
    let edges = g.edges();
    let id = |c: &str| g.nodes().find(|n| n.label == c).unwrap().id;
    let near = |a, b| edges.iter().find(|e: &&Edge| e.relation == Relation::Near && e.from == a && e.to == b).map(|e| e.distance);
    assert!((near(id("Toaster"), id("Microwave")).unwrap() - 1.2).abs() < 1e-5);
    assert!(near(id("Microwave"), id("Toaster")).is_some(), "spatial edges are symmetric");
    assert!(near(id("Toaster"), id("Bed")).is_none(), "4 m is beyond the 1.5 m object edge distance");
    for n in g.nodes().filter(|n| n.level == Level::Object) {
        let p = n.parent.unwrap();
        assert!(edges.iter().any(|e| e.relation == Relation::ChildOf && e.from == n.id && e.to == p));
        assert!(edges.iter().any(|e| e.relation == Relation::ParentOf && e.from == p && e.to == n.id));
    }
}

#[test]
fn a_summary_goes_stale_only_on_semantic_drift() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0)]);
    let gid = g.nodes().find(|n| n.level == Level::Group).unwrap().id;
    assert!(g.node(gid).unwrap().summary_stale, "no summary yet");
    g.set_summary(gid, "kitchen counter").unwrap();
    assert!(!g.node(gid).unwrap().summary_stale);
    // A second toaster leaves the mean embedding where it was: still fresh.
    integrate(&mut g, &[det(Category::Toaster, 0.6, 0.9, 0.0)]);
    assert!(!g.node(gid).unwrap().summary_stale);
    // A microwave turns the mean to [0.867, 0.267]: 1 − cos = 0.044 > 0.02, stale.
    integrate(&mut g, &[det(Category::Microwave, 0.3, 0.9, 0.3)]);
    assert_eq!(g.node(gid).unwrap().children.len(), 3);
    assert!(g.node(gid).unwrap().summary_stale);
}

#[test]
fn the_subgraph_score_boosts_nodes_with_relevant_neighbours() {
    // Hand example: a–b–c in a line, s_a = 0.9, s_b = 0.2, s_c = 0.5 (no ancestors).
    let mut sims = BTreeMap::new();
    sims.insert(1, 0.9);
    sims.insert(2, 0.2);
    sims.insert(3, 0.5);
    let g = graph();
    let rel = relevance(&g, &sims, 0.3);
    assert_eq!(rel, sims, "no ancestors, no gain");
    let e = |a, b| Edge { from: a, to: b, relation: Relation::Near, distance: 1.0 };
    let s = boosted(&rel, &[e(1, 2), e(2, 3)], 0.5);
    // S(a) = (1 + 0.5·0.2)·0.9 = 0.99; S(b) = (1 + 0.5·0.7)·0.2 = 0.27; S(c) = (1 + 0.5·0.2)·0.5 = 0.55.
    assert!((s[&1] - 0.99).abs() < 1e-6 && (s[&2] - 0.27).abs() < 1e-6 && (s[&3] - 0.55).abs() < 1e-6, "{s:?}");
}

#[test]
fn the_compact_subgraph_ranks_the_instruction_s_nodes_first() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0), det(Category::Bed, 5.0, 0.5, 5.0)]);
    let sub = g.subgraph("kitchen", &SubgraphConfig { top_k: 2, ..SubgraphConfig::default() }).unwrap();
    assert_eq!(sub.nodes.len(), 2);
    assert_eq!(sub.nodes[0].node.label, "Toaster", "{:?}", sub.nodes.iter().map(|n| (&n.node.label, n.score)).collect::<Vec<_>>());
    assert!(sub.nodes[0].score >= sub.nodes[1].score);
    assert!(sub.edges.iter().all(|e| sub.nodes.iter().any(|n| n.node.id == e.from) && sub.nodes.iter().any(|n| n.node.id == e.to)), "induced");
}

#[test]
fn bad_input_names_the_field_and_leaves_the_graph_unchanged() {
    let mut g = graph();
    integrate(&mut g, &[det(Category::Toaster, 0.0, 0.9, 0.0)]);
    let (rev, len) = (g.revision(), g.len());
    let mut nan = det(Category::Bed, 1.0, 0.5, 1.0);
    nan.centroid[1] = f32::NAN;
    let err = g.integrate(&pose(), &[det(Category::Chair, 2.0, 0.4, 2.0), nan], &FloorScan::default()).unwrap_err();
    assert!(matches!(&err, GraphError::InvalidArgument { field, .. } if field == "detections[1].centroid"), "{err}");
    let mut conf = det(Category::Bed, 1.0, 0.5, 1.0);
    conf.confidence = 1.5;
    assert!(matches!(g.integrate(&pose(), &[conf], &FloorScan::default()).unwrap_err(), GraphError::InvalidArgument { field, .. } if field == "detections[0].confidence"));
    let scan = FloorScan { floor: vec![[f32::INFINITY, 0.0]], walls: vec![] };
    assert!(matches!(g.integrate(&pose(), &[], &scan).unwrap_err(), GraphError::InvalidArgument { field, .. } if field == "scan"));
    assert_eq!((g.revision(), g.len()), (rev, len), "nothing was applied");
    assert!(matches!(g.subgraph("  ", &SubgraphConfig::default()).unwrap_err(), GraphError::InvalidArgument { field, .. } if field == "instruction"));
    assert!(matches!(g.set_summary(999, "x").unwrap_err(), GraphError::NodeNotFound(999)));
}
