//! The scene-graph service over real loopback gRPC: graphs per episode, integration of
//! observations (perception server-side) and of detection batches, subgraphs, snapshots
//! with revisions, summaries, and clear errors that change nothing.

use std::sync::{Arc, OnceLock};

use proto::scenegraph as pb;
use proto::scenegraph::scene_graph_client::SceneGraphClient;
use scenegraph::{Embedder, GraphConfig, GraphService, TextEncoder};
use tokio::sync::oneshot;

fn encoder() -> Arc<TextEncoder> {
    static E: OnceLock<Arc<TextEncoder>> = OnceLock::new();
    E.get_or_init(|| Arc::new(TextEncoder::load_default().expect("MiniLM (run `sagenav models fetch`)"))).clone()
}

async fn start() -> (SceneGraphClient<tonic::transport::Channel>, oneshot::Sender<()>, tokio::task::JoinHandle<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let service = Arc::new(GraphService::new(encoder(), GraphConfig::default()));
    let (tx, rx) = oneshot::channel();
    let handle = tokio::spawn(async move {
        scenegraph::grpc::serve(listener, service, 2, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    let client = SceneGraphClient::connect(format!("http://{addr}")).await.unwrap();
    (client, tx, handle)
}

fn det(category: &str, x: f32, y: f32, z: f32) -> pb::Detection {
    pb::Detection { category: category.into(), centroid: vec![x, y, z], extent: vec![x - 0.1, z - 0.1, x + 0.1, z + 0.1], confidence: 0.9, bbox: vec![], pixels: 40 }
}

fn batch(dets: Vec<pb::Detection>) -> Option<pb::integrate_request::Input> {
    Some(pb::integrate_request::Input::Detections(pb::DetectionBatch { detections: dets, scan_floor: vec![], scan_walls: vec![] }))
}

fn summary(node_id: u64, text: &str) -> pb::NodeSummary {
    pb::NodeSummary { node_id, summary: text.into() }
}

fn pose() -> Option<proto::sim::Pose> {
    Some(proto::sim::Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_graph_lives_from_create_to_drop() {
    let (mut c, stop, handle) = start().await;
    let id = c.create_graph(pb::CreateGraphRequest { episode_id: "e1".into(), noise: "off".into(), seed: 1 }).await.unwrap().into_inner().graph_id;
    // Seen twice, so both objects are confirmed.
    for _ in 0..2 {
        let r = c.integrate(pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Toaster", 1.0, 0.9, 2.0), det("Bed", 4.0, 0.5, 4.0)]), ..Default::default() }).await.unwrap().into_inner();
        assert!(r.revision > 0);
    }
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    let objects: Vec<&pb::Node> = snap.nodes.iter().filter(|n| n.level == pb::Level::Object as i32).collect();
    assert_eq!(objects.len(), 2);
    assert!(objects.iter().all(|n| n.confirmed && n.observations == 2 && n.parent != 0));
    assert!(snap.edges.iter().any(|e| e.relation == pb::Relation::ChildOf as i32));
    let sub = c.subgraph(pb::SubgraphRequest { graph_id: id, instruction: "Microwave".into(), top_k: 2 }).await.unwrap().into_inner();
    assert_eq!(sub.nodes.len(), 2);
    assert!(sub.nodes[0].score >= sub.nodes[1].score);
    let group = snap.nodes.iter().find(|n| n.level == pb::Level::Group as i32).unwrap().id;
    c.set_summary(pb::SetSummaryRequest { graph_id: id, node_id: group, summary: "kitchen counter".into() }).await.unwrap();
    let snap2 = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    let g = snap2.nodes.iter().find(|n| n.id == group).unwrap();
    assert!(g.summary == "kitchen counter" && !g.summary_stale);
    c.drop_graph(pb::DropGraphRequest { graph_id: id }).await.unwrap();
    let e = c.integrate(pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Toaster", 1.0, 0.9, 2.0)]), ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound, "detections for a dropped graph");
    stop.send(()).unwrap();
    handle.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn observations_run_perception_on_the_server() {
    let (mut c, stop, handle) = start().await;
    let sim = sim::SimulatorService::default();
    let scene = sim.scenes_store().get("FloorPlan26").unwrap();
    let id = c.create_graph(pb::CreateGraphRequest { episode_id: "e2".into(), noise: "default".into(), seed: 3 }).await.unwrap().into_inner().graph_id;
    let mut revision = 0;
    for s in orchestrator_free_lattice(&scene) {
        let (f, _) = sim.observe_state(&scene, s, domain::ObserveOptions { resolution: 64, frame: false }).unwrap();
        let p = scene.world.grid.pose(s);
        let req = pb::IntegrateRequest {
            graph_id: id,
            pose: Some(sim::grpc::pose_to_wire(p)),
            input: Some(pb::integrate_request::Input::Observation(sim::grpc::features_to_wire(&f))),
            ..Default::default()
        };
        let r = c.integrate(req).await.unwrap().into_inner();
        assert!(r.revision >= revision);
        assert!(r.subgraph.is_none(), "no instruction, no subgraph");
        revision = r.revision;
    }
    // With an instruction, the integration answers with the subgraph as Subgraph would.
    let (f, _) = sim.observe_state(&scene, sim::State { cell: 0, yaw: 0, pitch: 1 }, domain::ObserveOptions { resolution: 64, frame: false }).unwrap();
    let p = scene.world.grid.pose(sim::State { cell: 0, yaw: 0, pitch: 1 });
    let req = pb::IntegrateRequest {
        graph_id: id,
        pose: Some(sim::grpc::pose_to_wire(p)),
        input: Some(pb::integrate_request::Input::Observation(sim::grpc::features_to_wire(&f))),
        instruction: "Toaster".into(),
        ..Default::default()
    };
    let joint = c.integrate(req).await.unwrap().into_inner().subgraph.expect("a subgraph with the instruction");
    let alone = c.subgraph(pb::SubgraphRequest { graph_id: id, instruction: "Toaster".into(), top_k: 0 }).await.unwrap().into_inner();
    assert!(!joint.nodes.is_empty());
    assert_eq!(joint, alone);
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    assert!(snap.nodes.iter().filter(|n| n.level == pb::Level::Object as i32 && n.confirmed).count() > 15);
    assert_eq!(snap.nodes.iter().filter(|n| n.level == pb::Level::Room as i32).count(), 1, "one kitchen");
    stop.send(()).unwrap();
    handle.await.unwrap();
}

/// Objects are marked as carrying their category's vector; once the client names the
/// category known, they come without it, and filled in from the first reply they are the
/// subgraph whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn objects_come_without_the_vector_the_client_holds() {
    let (mut c, stop, handle) = start().await;
    let id = c.create_graph(pb::CreateGraphRequest { episode_id: "e4".into(), noise: "off".into(), seed: 1 }).await.unwrap().into_inner().graph_id;
    let step = |known: &[&str]| pb::IntegrateRequest {
        graph_id: id,
        pose: pose(),
        input: batch(vec![det("Toaster", 1.0, 0.9, 2.0), det("Toaster", 3.0, 0.9, 1.0), det("Bed", 4.0, 0.5, 4.0)]),
        instruction: "Toaster".into(),
        known_categories: known.iter().map(|k| k.to_string()).collect(),
        ..Default::default()
    };
    let nodes = |r: pb::IntegrateResponse| r.subgraph.unwrap().nodes.into_iter().map(|s| s.node.unwrap()).collect::<Vec<_>>();
    // Seen once before, so that the objects are confirmed and in the subgraph.
    c.integrate(pb::IntegrateRequest { instruction: String::new(), ..step(&[]) }).await.unwrap();
    let first = nodes(c.integrate(step(&[])).await.unwrap().into_inner());
    for n in &first {
        let object = n.level == pb::Level::Object as i32;
        assert_eq!(n.category_embedding, object, "{}: only objects carry their category's vector", n.label);
        assert_eq!(n.embedding.len(), 384);
        if object {
            assert_eq!(n.embedding, encoder().embed(&n.category).unwrap().to_vec(), "{}", n.label);
        }
    }
    assert_eq!(first.iter().filter(|n| n.category == "Toaster").count(), 2);
    let toaster = first.iter().find(|n| n.category == "Toaster").unwrap().embedding.clone();
    // The same observation again, the toaster's vector held: the toasters come without it.
    let second = nodes(c.integrate(step(&["Toaster"])).await.unwrap().into_inner());
    assert!(second.iter().filter(|n| n.category == "Toaster").all(|n| n.category_embedding && n.embedding.is_empty()));
    assert!(second.iter().filter(|n| n.category != "Toaster").all(|n| n.embedding.len() == 384), "the bed, the groups and the room go whole");
    let mut filled = second.clone();
    filled.iter_mut().filter(|n| n.embedding.is_empty()).for_each(|n| n.embedding = toaster.clone());
    let whole = c.subgraph(pb::SubgraphRequest { graph_id: id, instruction: "Toaster".into(), top_k: 0 }).await.unwrap().into_inner();
    assert_eq!(filled, whole.nodes.into_iter().map(|s| s.node.unwrap()).collect::<Vec<_>>());
    stop.send(()).unwrap();
    handle.await.unwrap();
}

/// A plan's summaries ride with the next integration: recorded before it, as SetSummary
/// records them, except those of an object or of a node that is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn summaries_sent_with_an_integration_are_recorded_before_it() {
    let (mut c, stop, handle) = start().await;
    let id = c.create_graph(pb::CreateGraphRequest { episode_id: "e3".into(), noise: "off".into(), seed: 1 }).await.unwrap().into_inner().graph_id;
    c.integrate(pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Toaster", 1.0, 0.9, 2.0)]), ..Default::default() }).await.unwrap();
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    let group = snap.nodes.iter().find(|n| n.level == pb::Level::Group as i32).unwrap().id;
    let object = snap.nodes.iter().find(|n| n.level == pb::Level::Object as i32).unwrap().id;
    let gone = snap.nodes.iter().map(|n| n.id).max().unwrap() + 100;
    let req = pb::IntegrateRequest {
        graph_id: id,
        pose: pose(),
        input: batch(vec![det("Toaster", 1.0, 0.9, 2.0)]),
        instruction: "Toaster".into(),
        summaries: vec![summary(gone, "merged away"), summary(group, "kitchen counter"), summary(object, "objects have none")],
        ..Default::default()
    };
    let r = c.integrate(req).await.unwrap().into_inner();
    assert_eq!(r.summaries_recorded, 1);
    // Recorded before the integration: the subgraph it answers with already carries it.
    let in_reply = r.subgraph.unwrap().nodes.into_iter().filter_map(|s| s.node).find(|n| n.id == group).expect("the group in the subgraph");
    assert!(in_reply.summary == "kitchen counter" && !in_reply.summary_stale);
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    assert_eq!(snap.nodes.iter().filter(|n| !n.summary.is_empty()).map(|n| n.id).collect::<Vec<_>>(), vec![group]);
    stop.send(()).unwrap();
    handle.await.unwrap();
}

/// Every fourth free cell, eight headings at pitch 0.
fn orchestrator_free_lattice(scene: &sim::Scene) -> Vec<sim::State> {
    (0..scene.world.grid.cells.len() as u32).step_by(4).flat_map(|c| (0..8).map(move |y| sim::State { cell: c, yaw: y, pitch: 1 })).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_naming_the_field_and_changes_nothing() {
    let (mut c, stop, handle) = start().await;
    let id = c.create_graph(pb::CreateGraphRequest::default()).await.unwrap().into_inner().graph_id;
    let rev = c.integrate(pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Toaster", 1.0, 0.9, 2.0)]), ..Default::default() }).await.unwrap().into_inner().revision;
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    let group = snap.nodes.iter().find(|n| n.level == pb::Level::Group as i32).unwrap().id;
    let cases: Vec<(pb::IntegrateRequest, &str)> = vec![
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Toaster", 1.0, 0.9, 2.0), det("Toaster", f32::NAN, 0.9, 2.0)]), ..Default::default() }, "`detections[1].centroid`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Hovercraft", 1.0, 0.9, 2.0)]), ..Default::default() }, "`detections[0].category`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![pb::Detection { centroid: vec![1.0], ..det("Bed", 0.0, 0.0, 0.0) }]), ..Default::default() }, "`detections[0].centroid`"),
        (pb::IntegrateRequest { graph_id: id, pose: None, input: batch(vec![]), ..Default::default() }, "`pose`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: None, ..Default::default() }, "`input`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Bed", 4.0, 0.5, 4.0)]), instruction: "x".repeat(513), ..Default::default() }, "`instruction`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Bed", 4.0, 0.5, 4.0)]), summaries: vec![summary(group, "a"), summary(group, &"x".repeat(257))], ..Default::default() }, "`summaries[1].summary`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Bed", 4.0, 0.5, 4.0)]), known_categories: vec!["Toaster".into(), "Unicorn".into()], ..Default::default() }, "`known_categories[1]`"),
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: Some(pb::integrate_request::Input::Observation(proto::sim::Features { cells: vec![proto::sim::CellStats::default(), proto::sim::CellStats { depth_min: f32::NAN, ..Default::default() }], ..Default::default() })), ..Default::default() }, "`features.cells[1].depth_min`"),
        // A valid summary does not make a bad integration half happen.
        (pb::IntegrateRequest { graph_id: id, pose: pose(), input: batch(vec![det("Hovercraft", 1.0, 0.9, 2.0)]), summaries: vec![summary(group, "counter")], ..Default::default() }, "`detections[0].category`"),
    ];
    for (req, field) in cases {
        let e = c.integrate(req).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{}", e.message());
        assert!(e.message().contains(field), "{} lacks {field}", e.message());
    }
    let snap = c.snapshot(pb::SnapshotRequest { graph_id: id }).await.unwrap().into_inner().graph.unwrap();
    assert_eq!(snap.revision, rev, "no rejected request changed the graph");
    assert_eq!(snap.nodes.iter().filter(|n| n.level == pb::Level::Object as i32).count(), 1);
    assert!(snap.nodes.iter().all(|n| n.summary.is_empty()), "no rejected request recorded a summary");
    let e = c.create_graph(pb::CreateGraphRequest { noise: "loud".into(), ..Default::default() }).await.unwrap_err();
    assert!(e.code() == tonic::Code::InvalidArgument && e.message().contains("`noise`"));
    let e = c.subgraph(pb::SubgraphRequest { graph_id: 999, instruction: "Sink".into(), top_k: 0 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    stop.send(()).unwrap();
    handle.await.unwrap();
}

/// A graph nobody touches for the idle timeout is dropped when the next one is made (its
/// client died mid-episode); a graph still in use is kept, whatever its age.
#[test]
fn idle_graphs_are_dropped_and_used_ones_kept() {
    use std::time::Duration;
    let service = GraphService::with_idle_timeout(encoder(), GraphConfig::default(), Duration::from_secs(1));
    let noise = scenegraph::NoiseConfig::off();
    let (used, abandoned) = (service.create(noise, 1), service.create(noise, 2));
    std::thread::sleep(Duration::from_millis(700));
    service.subgraph(used, "Toaster", &scenegraph::SubgraphConfig::default()).unwrap(); // a touch
    std::thread::sleep(Duration::from_millis(700));
    let fresh = service.create(noise, 3);
    assert_eq!(service.len(), 2, "the abandoned graph went");
    assert!(matches!(service.with_graph(abandoned, |_| ()), Err(scenegraph::GraphError::GraphNotFound(id)) if id == abandoned));
    assert!(service.with_graph(used, |_| ()).is_ok() && service.with_graph(fresh, |_| ()).is_ok());
}
