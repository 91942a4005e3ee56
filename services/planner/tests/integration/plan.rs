//! The graph-score planner: a seen target is planned first; an unseen one spawns a
//! virtual node at the centroid of the most compatible cluster (φ sums to 1); groups are
//! grounded to their most relevant object; visited groups are never planned again.

use std::collections::BTreeSet;

use domain::Category;
use planner::{heuristic_plan, similarity_prior, PlanRequest, PlannerConfig};
use scenegraph::{Level, Node, ScoredNode, Subgraph};

fn node(id: u64, level: Level, pos: [f32; 3], f: Vec<f32>, cat: Option<Category>, parent: Option<u64>, children: Vec<u64>) -> ScoredNode {
    let mut n: Node = serde_json::from_value(serde_json::json!({
        "id": id, "level": level, "position": pos, "embedding": f, "label": cat.map(|c| c.name()).unwrap_or("group"),
        "summary": null, "summary_stale": true, "parent": parent, "children": children, "category": cat,
        "observations": 3, "extent": [0.0, 0.0, 0.0, 0.0], "seen_from": [0.0, 0.0], "instance": null, "votes": {}
    }))
    .unwrap();
    n.embedding = n.embedding.clone();
    ScoredNode { node: n, relevance: 0.0, score: 0.0 }
}

/// A kitchen-ish group (Toaster-like embedding) at (1, 0, 1) and a bedroom-ish one at (5, 0, 5).
fn subgraph(with_target: bool) -> Subgraph {
    let mut nodes = vec![
        node(10, Level::Group, [1.0, 0.9, 1.0], vec![0.9, 0.1], None, None, vec![1, 2]),
        node(20, Level::Group, [5.0, 0.5, 5.0], vec![0.1, 0.9], None, None, vec![3]),
        node(1, Level::Object, [1.2, 0.9, 1.0], vec![0.8, 0.2], Some(Category::CoffeeMachine), Some(10), vec![]),
        node(2, Level::Object, [0.8, 0.9, 1.0], vec![0.2, 0.8], Some(Category::Sink), Some(10), vec![]),
        node(3, Level::Object, [5.0, 0.5, 5.0], vec![0.0, 1.0], Some(Category::Bed), Some(20), vec![]),
    ];
    if with_target {
        nodes.push(node(4, Level::Object, [6.0, 0.9, 1.0], vec![1.0, 0.0], Some(Category::Toaster), Some(10), vec![]));
    }
    Subgraph { instruction: "Toaster".into(), revision: 1, nodes, edges: vec![] }
}

#[test]
fn an_unseen_target_spawns_a_virtual_node_at_the_most_compatible_cluster() {
    let sub = subgraph(false);
    let visited = BTreeSet::new();
    let req = PlanRequest { target: Category::Toaster, target_embedding: &[1.0, 0.0], subgraph: &sub, agent: [3.0, 0.0, 3.0], visited: &visited };
    let plan = heuristic_plan(&req, &PlannerConfig::default());
    assert!((plan.prior.values().sum::<f32>() - 1.0).abs() < 1e-5);
    assert!(plan.prior[&10] > plan.prior[&20]);
    let v = plan.waypoints.iter().find(|w| w.is_virtual).expect("a virtual node");
    assert_eq!(v.position, [1.0, 0.9, 1.0], "at p(c*)");
    // The virtual node outranks its own cluster, so it comes first; the kitchen group is
    // grounded to its coffee machine (more Toaster-like than the sink).
    assert!(plan.waypoints[0].is_virtual, "{:?}", plan.waypoints);
    assert!(plan.waypoints.iter().any(|w| w.node == Some(1)));
    assert!(!plan.waypoints.iter().any(|w| w.node == Some(2)));
    assert_eq!((plan.backend.as_str(), plan.llm_invocations), ("heuristic", 0));
}

#[test]
fn a_seen_target_is_planned_first_and_visited_groups_are_skipped() {
    let sub = subgraph(true);
    let visited: BTreeSet<u64> = [20].into();
    let req = PlanRequest { target: Category::Toaster, target_embedding: &[1.0, 0.0], subgraph: &sub, agent: [3.0, 0.0, 3.0], visited: &visited };
    let plan = heuristic_plan(&req, &PlannerConfig::default());
    assert_eq!(plan.waypoints[0].node, Some(4));
    assert!(plan.prior.is_empty() && !plan.waypoints.iter().any(|w| w.is_virtual));
    assert_eq!(plan.regions, vec![Some(10)], "the visited bedroom group is not planned");
}

#[test]
fn the_similarity_prior_is_a_softmax() {
    let p = similarity_prior(&[(1, 0.5), (2, 0.4)], 0.1);
    // e^0 / (e^0 + e^-1) = 0.731.
    assert!((p[&1] - 0.731_058_6).abs() < 1e-5 && (p[&2] - 0.268_941_4).abs() < 1e-5);
}

/// A kitchen group (toaster, sink) and a bedroom group (bed, pillow) with real MiniLM
/// embeddings and THOR labels, as the scene graph writes them.
pub fn labelled_subgraph(enc: &std::sync::Arc<dyn scenegraph::Embedder>) -> Subgraph {
    let e = |s: &str| enc.embed(s).unwrap().to_vec();
    let mean = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x + y) / 2.0).collect::<Vec<f32>>();
    let mut k = node(10, Level::Group, [1.0, 0.9, 1.0], mean(&e("Toaster"), &e("Sink")), None, None, vec![1, 2]);
    k.node.label = "Sink, Toaster".into();
    let mut b = node(20, Level::Group, [5.0, 0.5, 5.0], mean(&e("Bed"), &e("Pillow")), None, None, vec![3, 4]);
    b.node.label = "Bed, Pillow".into();
    let nodes = vec![
        k,
        b,
        node(1, Level::Object, [1.2, 0.9, 1.0], e("Toaster"), Some(Category::Toaster), Some(10), vec![]),
        node(2, Level::Object, [0.8, 0.9, 1.0], e("Sink"), Some(Category::Sink), Some(10), vec![]),
        node(3, Level::Object, [5.0, 0.5, 5.0], e("Bed"), Some(Category::Bed), Some(20), vec![]),
        node(4, Level::Object, [5.2, 0.5, 5.0], e("Pillow"), Some(Category::Pillow), Some(20), vec![]),
    ];
    Subgraph { instruction: "AlarmClock".into(), revision: 1, nodes, edges: vec![] }
}

/// A plan whose caller has gone stops at the next check and returns nothing; one that is
/// never cancelled equals `plan`. The checks come before each summary and the prior.
#[test]
fn a_cancelled_plan_stops_at_its_next_check() {
    use std::cell::Cell;
    let enc: std::sync::Arc<dyn scenegraph::Embedder> = std::sync::Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let p = planner::Planner::new(None, enc.clone(), std::sync::Arc::new(planner::LlmCache::memory()), PlannerConfig::default());
    let sub = labelled_subgraph(&enc);
    let q = enc.embed("AlarmClock").unwrap();
    let visited = BTreeSet::new();
    let req = PlanRequest { target: Category::AlarmClock, target_embedding: &q, subgraph: &sub, agent: [0.0; 3], visited: &visited };
    let checks = Cell::new(0);
    let counted = || {
        checks.set(checks.get() + 1);
        false
    };
    let whole = p.plan_unless(&req, &counted).expect("not cancelled");
    assert_eq!(checks.get(), 3, "one check per group (2) and one before the prior");
    assert_eq!(whole.0.waypoints, p.plan(&req).0.waypoints);
    for stop_at in 1..=3 {
        checks.set(0);
        let cancel = || {
            checks.set(checks.get() + 1);
            checks.get() >= stop_at
        };
        assert!(p.plan_unless(&req, &cancel).is_none(), "cancelled at check {stop_at}");
        assert_eq!(checks.get(), stop_at, "nothing is asked after the cancellation");
    }
}
