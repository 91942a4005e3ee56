//! The policy service over real gRPC on loopback: sessions keep their recurrent state,
//! ActBatch equals Act one by one, and bad input is an error naming the field that
//! leaves every session as it was.

use std::sync::Arc;
use std::time::Duration;

use candle::Device;
use policy::grpc::PolicyGrpc;
use proto::policy as pb;
use proto::policy::policy_client::PolicyClient;
use tonic::Code;

use domain::{Category, CellStats};
use policy::{Memory, WaypointInput};
use scenegraph::Embedder;

use super::{graph, pattern, small};

fn input(c: &policy::PolicyConfig, seed: f32) -> pb::PolicyInput {
    let g = graph(c, seed);
    pb::PolicyInput {
        visual: pattern(policy::CELLS * c.visual_dim(), seed),
        nodes: g.nodes.iter().map(|n| pb::GraphNode { level: n.level as i32 + 1, x: n.x.clone(), ..Default::default() }).collect(),
        edges: g.edges.iter().map(|&(f, t, r)| pb::GraphEdge { from: f as u32, to: t as u32, relation: r.index() as i32 + 1 }).collect(),
        waypoint: pattern(c.node_dim(), seed + 3.0),
        last: Some(pb::LastAction { action: (seed as u32) % 6, no_effect: seed as u32 % 2 == 0 }),
        ego_map: vec![(seed as u8) & 7; policy::EGO_CELLS],
        cells: None,
    }
}

/// A text encoder for the tests: a fixed unit vector per name.
struct Words(usize);

impl scenegraph::Embedder for Words {
    fn embed(&self, text: &str) -> scenegraph::Result<Arc<[f32]>> {
        let v = pattern(self.0, text.bytes().map(f32::from).sum::<f32>() * 0.01);
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        Ok(v.iter().map(|x| x / n).collect())
    }
    fn dim(&self) -> usize {
        self.0
    }
}

/// An observation's cells: walls and floor everywhere, other categories in some cells.
fn cells(seed: usize, others: &[Category]) -> Vec<CellStats> {
    (0..policy::CELLS)
        .map(|i| {
            let mut coverage = vec![(Category::Wall, 0.3 + 0.01 * (i % 7) as f32), (Category::Floor, 0.2)];
            if (i + seed) % 3 == 0 {
                coverage.push((others[(i + seed) % others.len()], 0.25 + 0.03 * (i % 5) as f32));
            }
            CellStats { coverage, depth_mean: 1.0 + 0.1 * (i % 4) as f32, depth_min: 0.5 + 0.05 * (i % 3) as f32 }
        })
        .collect()
}

#[tokio::test]
async fn cells_give_the_clients_f_v_bit_for_bit_and_each_vector_goes_once_per_session() {
    let (mut client, c, _stop) = start(Duration::from_secs(300)).await;
    let words = Words(c.embed_dim);
    let goal = words.embed("Microwave").unwrap();
    let table = policy::GoalTable::new(&words, &goal);
    let reach: Vec<f32> = (0..policy::CELLS).map(|i| if i % 11 == 0 { 0.5 } else { 0.0 }).collect();
    // Three steps; the second sees nothing new, the third adds a toaster.
    let steps = [cells(0, &[Category::Microwave]), cells(1, &[Category::Microwave]), cells(2, &[Category::Microwave, Category::Toaster])];
    let base = input(&c, 0.0);
    let dense_session = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let cells_session = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let mut sent: Vec<Category> = Vec::new();
    for (k, step) in steps.iter().enumerate() {
        let visual = policy::semantic_map(step, &reach, &words, &goal).unwrap();
        let dense = client.act(pb::ActRequest { session_id: dense_session, input: Some(pb::PolicyInput { visual, ..base.clone() }), sample: false }).await.unwrap().into_inner();
        let mut added: Vec<(Category, Arc<[f32]>, f32)> = Vec::new();
        for &(cat, _) in step.iter().flat_map(|cell| &cell.coverage) {
            if !sent.contains(&cat) && !added.iter().any(|(k, ..)| *k == cat) {
                let (e, r) = policy::CategoryTable::entry(&table, cat).unwrap();
                added.push((cat, e, r));
            }
        }
        let names: Vec<&str> = added.iter().map(|(cat, ..)| cat.name()).collect();
        assert_eq!(names, [&["Wall", "Floor", "Microwave"][..], &[], &["Toaster"]][k], "step {k}");
        sent.extend(added.iter().map(|(cat, ..)| *cat));
        let wire = pb::PolicyInput { visual: Vec::new(), cells: policy::grpc::input_to_wire_cells(step, &reach, &added, &graph(&c, 0.0), &[], &WaypointInput { x: Vec::new() }, Memory::default()).cells, ..base.clone() };
        let compact = client.act(pb::ActRequest { session_id: cells_session, input: Some(wire), sample: false }).await.unwrap().into_inner();
        assert_eq!((compact.probabilities, compact.value), (dense.probabilities, dense.value), "step {k}: the server's F_v is not the client's");
    }
    // A step that fails keeps none of its vectors: a microwave without its vector fails
    // after Wall's was sent with it, and Wall then still has none.
    let fresh = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let step = cells(0, &[Category::Microwave]);
    let wall = policy::CategoryTable::entry(&table, Category::Wall).unwrap();
    let floor = policy::CategoryTable::entry(&table, Category::Floor).unwrap();
    let with_vectors = |vs: &[(Category, (Arc<[f32]>, f32))]| {
        let added: Vec<_> = vs.iter().map(|(cat, (e, r))| (*cat, e.clone(), *r)).collect();
        let cells = policy::grpc::input_to_wire_cells(&step, &reach, &added, &graph(&c, 0.0), &[], &WaypointInput { x: Vec::new() }, Memory::default()).cells;
        pb::ActRequest { session_id: fresh, input: Some(pb::PolicyInput { visual: Vec::new(), cells, ..base.clone() }), sample: false }
    };
    let e = client.act(with_vectors(&[(Category::Wall, wall.clone()), (Category::Floor, floor.clone())])).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("input.cells.cells[0].coverage[2].category") && e.message().contains("Microwave has no vector"), "{}", e.message());
    let e = client.act(with_vectors(&[(Category::Floor, floor.clone()), (Category::Microwave, policy::CategoryTable::entry(&table, Category::Microwave).unwrap())])).await.unwrap_err();
    assert!(e.message().contains("input.cells.cells[0].coverage[0].category") && e.message().contains("Wall has no vector"), "{}", e.message());
}

/// Object nodes sent as their category and position give the server the x the client
/// built, bit for bit; groups and rooms still go whole. A node's vector may come with the
/// step (a toaster seen only in the graph) or from an earlier one.
#[tokio::test]
async fn object_nodes_sent_by_category_give_the_clients_x_bit_for_bit() {
    let (mut client, c, _stop) = start(Duration::from_secs(300)).await;
    let words = Words(c.embed_dim);
    let goal = words.embed("Microwave").unwrap();
    let table = policy::GoalTable::new(&words, &goal);
    let reach = vec![0.0; policy::CELLS];
    let base = input(&c, 0.0);
    let dense_session = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let ref_session = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let objects = [Category::Microwave, Category::Toaster, Category::Microwave];
    let mut sent: Vec<Category> = Vec::new();
    for k in 0..3 {
        // The graph seen from a pose that moves: objects are [e_c; ψ(p)], the rest patterned.
        let mut g = graph(&c, k as f32);
        g.objects = vec![None; g.nodes.len()];
        for (i, &cat) in objects.iter().enumerate() {
            let p = [0.3 * i as f32 - 0.2 * k as f32, 0.9, 1.5 + 0.4 * k as f32];
            let mut x = words.embed(cat.name()).unwrap().to_vec();
            x.extend_from_slice(&policy::position_code(p));
            g.nodes[i].x = x;
            g.objects[i] = Some((cat, p));
        }
        let step = cells(k, &[Category::Microwave]);
        let visual = policy::semantic_map(&step, &reach, &words, &goal).unwrap();
        let dense = pb::PolicyInput { visual, ..policy::grpc::input_to_wire(&[], &g, &WaypointInput { x: base.waypoint.clone() }, Memory::default()) };
        let dense = client.act(pb::ActRequest { session_id: dense_session, input: Some(dense), sample: false }).await.unwrap().into_inner();
        let mut added: Vec<(Category, Arc<[f32]>, f32)> = Vec::new();
        for cat in step.iter().flat_map(|cell| cell.coverage.iter().map(|(c, _)| *c)).chain(objects) {
            if !sent.contains(&cat) && !added.iter().any(|(k, ..)| *k == cat) {
                let (e, r) = policy::CategoryTable::entry(&table, cat).unwrap();
                added.push((cat, e, r));
            }
        }
        sent.extend(added.iter().map(|(cat, ..)| *cat));
        let by_category = [true, true, true, false, false, false];
        let wire = policy::grpc::input_to_wire_cells(&step, &reach, &added, &g, &by_category, &WaypointInput { x: base.waypoint.clone() }, Memory::default());
        let sent_whole: Vec<bool> = wire.nodes.iter().map(|n| n.category.is_empty() && n.x.len() == c.node_dim()).collect();
        assert_eq!(sent_whole, [false, false, false, true, true, true], "step {k}: only the groups and the room go whole");
        let compact = client.act(pb::ActRequest { session_id: ref_session, input: Some(wire), sample: false }).await.unwrap().into_inner();
        assert_eq!((compact.probabilities, compact.value), (dense.probabilities, dense.value), "step {k}: the server's graph is not the client's");
    }
}

async fn start(idle: Duration) -> (PolicyClient<tonic::transport::Channel>, policy::PolicyConfig, tokio::sync::oneshot::Sender<()>) {
    let c = small();
    let (net, _vm) = policy::fresh(c.clone(), &Device::Cpu, 0).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(policy::grpc::serve(listener, PolicyGrpc::new(Arc::new(net), "abc".into(), idle), async { let _ = rx.await; }));
    let client = loop {
        if let Ok(c) = PolicyClient::connect(format!("http://{addr}")).await {
            break c;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    (client, c, tx)
}

#[tokio::test]
async fn sessions_carry_state_and_a_batch_equals_single_acts() {
    let (mut client, c, _stop) = start(Duration::from_secs(300)).await;
    let info = client.info(pb::InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.variant.as_str(), info.visual_dim as usize, info.node_dim as usize, info.actions.len()), ("full", c.visual_dim(), c.node_dim(), 6));
    assert_eq!(info.last_action, c.last_action);
    assert_eq!(info.ego_map, c.ego_map);
    let mut ids = Vec::new();
    for _ in 0..4 {
        ids.push(client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id);
    }
    let act = |id: u64, seed: f32| pb::ActRequest { session_id: id, input: Some(input(&c, seed)), sample: false };
    // Sessions 0 and 1 take two single steps; 2 and 3 the same steps as batches.
    let mut single = Vec::new();
    for (k, &id) in ids[..2].iter().enumerate() {
        client.act(act(id, k as f32)).await.unwrap();
        single.push(client.act(act(id, 10.0 + k as f32)).await.unwrap().into_inner());
    }
    client.act_batch(pb::ActBatchRequest { requests: vec![act(ids[2], 0.0), act(ids[3], 1.0)] }).await.unwrap();
    let batch = client.act_batch(pb::ActBatchRequest { requests: vec![act(ids[2], 10.0), act(ids[3], 11.0)] }).await.unwrap().into_inner().responses;
    for (a, b) in single.iter().zip(&batch) {
        assert!((a.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert_eq!(a.action, b.action);
        assert_eq!(a.action_name, ["MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown", "Done"][a.action as usize]);
        for (x, y) in a.probabilities.iter().zip(&b.probabilities) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }
    // The second step depends on the first: a fresh session given only the second input differs.
    let fresh = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let alone = client.act(act(fresh, 10.0)).await.unwrap().into_inner();
    assert!(alone.probabilities.iter().zip(&single[0].probabilities).any(|(x, y)| (x - y).abs() > 1e-6), "the session kept no state");
    client.close_session(pb::CloseSessionRequest { session_id: fresh }).await.unwrap();
    assert_eq!(client.act(act(fresh, 0.0)).await.unwrap_err().code(), Code::NotFound);
}

#[tokio::test]
async fn bad_input_names_the_field_and_loses_no_session() {
    let (mut client, c, _stop) = start(Duration::from_secs(300)).await;
    let id = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let other = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    let with = |f: &dyn Fn(&mut pb::PolicyInput)| {
        let mut i = input(&c, 0.0);
        f(&mut i);
        pb::ActRequest { session_id: id, input: Some(i), sample: false }
    };
    let cases: Vec<(pb::ActRequest, &str)> = vec![
        (with(&|i| i.visual.pop().map(|_| ()).unwrap()), "input.visual"),
        (with(&|i| i.visual[7] = f32::NAN), "input.visual[7]"),
        (with(&|i| i.waypoint.push(0.0)), "input.waypoint"),
        (with(&|i| i.nodes[2].x.truncate(3)), "input.nodes[2].x"),
        (with(&|i| i.nodes[1].level = 0), "input.nodes[1].level"),
        (with(&|i| i.edges[0].to = 99), "input.edges[0].to"),
        (with(&|i| i.edges[3].relation = 9), "input.edges[3].relation"),
        (with(&|i| i.last = Some(pb::LastAction { action: 6, no_effect: false })), "input.last.action"),
        (pb::ActRequest { session_id: id, input: None, sample: false }, "input"),
        (with(&|i| i.cells = Some(pb::VisualCells::default())), "input.visual"),
    ];
    // F_v sent as cells, each field wrong in turn.
    let cell = |category: &str| proto::sim::CellStats { coverage: vec![proto::sim::CategoryCoverage { category: category.into(), fraction: 0.5 }], depth_mean: 1.0, depth_min: 0.5 };
    let vector = |category: &str, len: usize, relevance: f32| pb::CategoryVector { category: category.into(), embedding: vec![0.1; len], relevance };
    let good = pb::VisualCells { cells: vec![cell("Wall"), cell("Floor")], reach: vec![0.0; policy::CELLS], categories: vec![vector("Wall", c.embed_dim, 0.0), vector("Floor", c.embed_dim, 0.0)] };
    let with_cells = |f: &dyn Fn(&mut pb::VisualCells)| {
        let mut v = good.clone();
        f(&mut v);
        with(&|i| {
            i.visual.clear();
            i.cells = Some(v.clone());
        })
    };
    let cases = cases.into_iter().chain([
        (with_cells(&|v| v.cells[1].coverage[0].category = "Unicorn".into()), "input.cells.cells[1].coverage[0].category"),
        (with_cells(&|v| v.cells[0].coverage[0].fraction = f32::NAN), "input.cells.cells[0].coverage[0].fraction"),
        (with_cells(&|v| v.cells[1].depth_min = f32::INFINITY), "input.cells.cells[1].depth_min"),
        (with_cells(&|v| v.cells = vec![cell("Wall"); policy::CELLS + 1]), "input.cells.cells"),
        (with_cells(&|v| v.reach.pop().map(|_| ()).unwrap()), "input.cells.reach"),
        (with_cells(&|v| v.categories[1].embedding.pop().map(|_| ()).unwrap()), "input.cells.categories[1].embedding"),
        (with_cells(&|v| v.categories[0].relevance = f32::NAN), "input.cells.categories[0].relevance"),
        (with_cells(&|v| v.categories[0].category = "Wal".into()), "input.cells.categories[0].category"),
        (with_cells(&|v| v.categories.truncate(1)), "input.cells.cells[1].coverage[0].category"),
    ]);
    // A node sent by category, each field wrong in turn.
    let by_category = |category: &str, x: usize, position: Vec<f32>| {
        let mut r = with_cells(&|_| ());
        r.input.as_mut().unwrap().nodes[1] = pb::GraphNode { level: 1, x: vec![0.5; x], category: category.into(), position };
        r
    };
    let cases = cases.into_iter().chain([
        (by_category("Unicorn", 0, vec![0.0; 3]), "input.nodes[1].category"),
        (by_category("Wall", c.node_dim(), vec![0.0; 3]), "input.nodes[1].x"),
        (by_category("Wall", 0, vec![0.0; 2]), "input.nodes[1].position"),
        (by_category("Wall", 0, vec![0.0, f32::NAN, 0.0]), "input.nodes[1].position[1]"),
        (by_category("Toaster", 0, vec![0.0; 3]), "input.nodes[1].category"),
    ]);
    for (req, field) in cases {
        let e = client.act(req).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().contains(field), "{field} not named in {:?}", e.message());
    }
    // A batch with an unknown session fails as a whole and the known one survives.
    let ok = pb::ActRequest { session_id: other, input: Some(input(&c, 0.0)), sample: false };
    let e = client.act_batch(pb::ActBatchRequest { requests: vec![ok.clone(), pb::ActRequest { session_id: 12345, ..ok.clone() }] }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("requests[1].session_id"), "{}", e.message());
    let e = client.act_batch(pb::ActBatchRequest { requests: vec![ok.clone(), ok.clone()] }).await.unwrap_err();
    assert!(e.message().contains("appears twice"), "{}", e.message());
    client.act(ok).await.expect("the session outlived the failed batches");
    client.act(with(&|_| ())).await.expect("the session outlived the bad requests");
    let mut i = input(&c, 0.0);
    i.visual.clear();
    i.cells = Some(good);
    client.act(pb::ActRequest { session_id: id, input: Some(i), sample: false }).await.expect("the good cells act");
}

#[tokio::test]
async fn idle_sessions_are_evicted() {
    let (mut client, c, _stop) = start(Duration::from_millis(200)).await;
    let id = client.open_session(pb::OpenSessionRequest {}).await.unwrap().into_inner().session_id;
    assert_eq!(client.info(pb::InfoRequest {}).await.unwrap().into_inner().open_sessions, 1);
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert_eq!(client.info(pb::InfoRequest {}).await.unwrap().into_inner().open_sessions, 0);
    let e = client.act(pb::ActRequest { session_id: id, input: Some(input(&c, 0.0)), sample: false }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("evicted"), "{}", e.message());
}
