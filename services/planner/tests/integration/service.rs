//! The planner over real gRPC on loopback: plans come back with their trace, and every
//! malformed request is INVALID_ARGUMENT naming its field.

use std::sync::Arc;

use planner::{LlmCache, Planner, PlannerConfig};
use proto::planner as pb;
use proto::planner::planner_client::PlannerClient;
use scenegraph::Embedder;
use tonic::Code;

async fn serve() -> (PlannerClient<tonic::transport::Channel>, Arc<dyn Embedder>) {
    let enc: Arc<dyn Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Arc::new(Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default()));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(planner::grpc::serve(listener, planner, std::future::pending()));
    let client = loop {
        if let Ok(c) = PlannerClient::connect(format!("http://{addr}")).await {
            break c;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    };
    (client, enc)
}

fn request(enc: &Arc<dyn Embedder>) -> pb::PlanRequest {
    pb::PlanRequest {
        episode_id: "test-1".into(),
        target: "AlarmClock".into(),
        subgraph: Some(scenegraph::grpc::subgraph_to_wire(&crate::plan::labelled_subgraph(enc), 1)),
        visited: vec![],
        agent_position: vec![0.0, 0.0, 0.0],
    }
}

#[tokio::test]
async fn plans_arrive_with_their_trace() {
    let (mut c, enc) = serve().await;
    let r = c.plan(request(&enc)).await.unwrap().into_inner();
    assert_eq!(r.backend, "heuristic");
    assert!(r.waypoints.iter().any(|w| w.is_virtual && w.node_id == 0));
    assert!(r.waypoints.iter().filter(|w| !w.is_virtual).all(|w| [1, 2, 3, 4].contains(&w.node_id)), "grounded to objects");
    let total: f32 = r.prior.values().sum();
    assert!((total - 1.0).abs() < 1e-4 && r.prior.keys().all(|k| [10, 20].contains(k)));
    let mut visited = request(&enc);
    visited.visited = vec![10, 20];
    let r = c.plan(visited).await.unwrap().into_inner();
    assert!(r.waypoints.is_empty(), "nothing left to visit: {:?}", r.waypoints);
    let s = c.summarize(pb::SummarizeRequest { member_labels: vec!["Toaster".into(), "Sink".into()] }).await.unwrap().into_inner();
    assert_eq!((s.summary.as_str(), s.backend.as_str()), ("sink and toaster area", "heuristic"));
}

#[tokio::test]
async fn malformed_requests_name_their_field() {
    let (mut c, enc) = serve().await;
    let cases: Vec<(&str, Box<dyn Fn(&mut pb::PlanRequest)>)> = vec![
        ("target", Box::new(|r| r.target = "Unicorn".into())),
        ("agent_position", Box::new(|r| r.agent_position = vec![f32::NAN, 0.0, 0.0])),
        ("agent_position", Box::new(|r| r.agent_position = vec![1.0])),
        ("subgraph", Box::new(|r| r.subgraph = None)),
        ("subgraph.nodes[0].node.position", Box::new(|r| r.subgraph.as_mut().unwrap().nodes[0].node.as_mut().unwrap().position = vec![1.0, 2.0])),
        ("subgraph.nodes[1].node.id", Box::new(|r| r.subgraph.as_mut().unwrap().nodes[1].node.as_mut().unwrap().id = 10)),
        ("subgraph.nodes[2].node.category", Box::new(|r| r.subgraph.as_mut().unwrap().nodes[2].node.as_mut().unwrap().category = "Dragon".into())),
        ("subgraph.nodes[3].node", Box::new(|r| r.subgraph.as_mut().unwrap().nodes[3].node.as_mut().unwrap().embedding[0] = f32::INFINITY)),
    ];
    for (field, mutate) in cases {
        let mut r = request(&enc);
        mutate(&mut r);
        let e = c.plan(r).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().contains(field), "{field}: {}", e.message());
    }
    let e = c.summarize(pb::SummarizeRequest { member_labels: vec![] }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("member_labels"));
}
