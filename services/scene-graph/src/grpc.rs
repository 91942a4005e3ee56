//! The scene-graph service over gRPC: validate, convert, call [`GraphService`], convert
//! back. Health, reflection, size limits and graceful shutdown as every SageNav server.

use std::sync::Arc;
use std::time::Duration;

use domain::{Category, FloorScan, ServiceError};
use proto::scenegraph as pb;
use proto::scenegraph::scene_graph_server::{SceneGraph as SceneGraphRpc, SceneGraphServer};
use tonic::{Request, Response, Status};

use crate::graph::{Edge, Level, Node, Relation};
use crate::perception::{NoiseConfig, ObjectDetection};
use crate::service::GraphService;
use crate::subgraph::{Subgraph, SubgraphConfig};

/// Largest request decoded: an observation with its scan is well under this.
pub const MAX_REQUEST_BYTES: usize = 4 * 1024 * 1024;
pub const MAX_RESPONSE_BYTES: usize = 64 * 1024 * 1024;

fn status(e: crate::error::GraphError) -> Status {
    sim::grpc::to_status(ServiceError::from(e))
}

fn invalid(field: impl Into<String>, msg: impl Into<String>) -> Status {
    sim::grpc::to_status(ServiceError::invalid(field, msg))
}

/// A node on the wire.
pub fn node_to_wire(n: &Node, min_obs: u32) -> pb::Node {
    pb::Node {
        id: n.id,
        level: match n.level {
            Level::Object => pb::Level::Object,
            Level::Group => pb::Level::Group,
            Level::Room => pb::Level::Room,
        } as i32,
        position: n.position.to_vec(),
        label: n.label.clone(),
        summary: n.summary.clone().unwrap_or_default(),
        summary_stale: n.summary_stale,
        embedding: n.embedding.clone(),
        parent: n.parent.unwrap_or(0),
        category: n.category.map(|c| c.name().to_string()).unwrap_or_default(),
        observations: n.observations,
        confirmed: n.is_confirmed(min_obs),
        category_embedding: false,
    }
}

/// An edge on the wire.
pub fn edge_to_wire(e: &Edge) -> pb::Edge {
    pb::Edge {
        from: e.from,
        to: e.to,
        relation: match e.relation {
            Relation::Near => pb::Relation::Near,
            Relation::ChildOf => pb::Relation::ChildOf,
            Relation::ParentOf => pb::Relation::ParentOf,
        } as i32,
        distance: e.distance,
    }
}

fn detection_from_wire(i: usize, d: pb::Detection) -> Result<ObjectDetection, Status> {
    let f = |name: &str| format!("detections[{i}].{name}");
    let category: Category = d.category.parse().map_err(|_| invalid(f("category"), format!("unknown category {:?}", d.category)))?;
    let centroid: [f32; 3] = d.centroid.try_into().map_err(|_| invalid(f("centroid"), "expected x, y, z"))?;
    let extent: [f32; 4] = if d.extent.is_empty() {
        [centroid[0], centroid[2], centroid[0], centroid[2]]
    } else {
        d.extent.try_into().map_err(|_| invalid(f("extent"), "expected x0, z0, x1, z1"))?
    };
    let bbox: [u16; 4] = match d.bbox.len() {
        0 => [0; 4],
        4 => [d.bbox[0] as u16, d.bbox[1] as u16, d.bbox[2] as u16, d.bbox[3] as u16],
        _ => return Err(invalid(f("bbox"), "expected 4 values")),
    };
    Ok(ObjectDetection { category, centroid, extent, bbox, confidence: d.confidence, pixels: d.pixels, instance: None })
}

fn pairs(v: Vec<f32>, field: &str) -> Result<Vec<[f32; 2]>, Status> {
    if v.len() % 2 != 0 {
        return Err(invalid(field, "odd number of coordinates"));
    }
    Ok(v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}

/// The subgraph settings a request asks for; an instruction over 512 bytes is refused.
fn subgraph_config(instruction: &str, top_k: u32) -> Result<SubgraphConfig, Status> {
    if instruction.len() > 512 {
        return Err(invalid("instruction", "longer than 512 bytes"));
    }
    let mut cfg = SubgraphConfig::default();
    if top_k > 0 {
        cfg.top_k = top_k.min(1024) as usize;
    }
    Ok(cfg)
}

/// The tonic service.
pub struct SceneGraphGrpc {
    inner: Arc<GraphService>,
    min_obs: u32,
}

impl SceneGraphGrpc {
    pub fn new(inner: Arc<GraphService>, min_obs: u32) -> Self {
        SceneGraphGrpc { inner, min_obs }
    }

    /// Marks the objects whose embedding is, bit for bit, their category's vector, and
    /// leaves out the embeddings of those whose category the client holds (`known`).
    fn by_category<'a>(&self, nodes: impl Iterator<Item = &'a mut pb::Node>, known: &[Category]) -> crate::Result<()> {
        for n in nodes.filter(|n| n.level == pb::Level::Object as i32) {
            let Ok(c) = n.category.parse::<Category>() else { continue };
            let e = self.inner.embedder().embed(c.name())?;
            if e.len() == n.embedding.len() && e.iter().zip(&n.embedding).all(|(a, b)| a.to_bits() == b.to_bits()) {
                n.category_embedding = true;
                if known.contains(&c) {
                    n.embedding = Vec::new();
                }
            }
        }
        Ok(())
    }
}

#[tonic::async_trait]
impl SceneGraphRpc for SceneGraphGrpc {
    async fn create_graph(&self, r: Request<pb::CreateGraphRequest>) -> Result<Response<pb::CreateGraphResponse>, Status> {
        let r = r.into_inner();
        let name = if r.noise.is_empty() { "off" } else { r.noise.as_str() };
        let noise = NoiseConfig::named(name).ok_or_else(|| invalid("noise", format!("{name:?} is not off or default")))?;
        let id = self.inner.create(noise, r.seed);
        tracing::info!(graph = id, noise = name, "graph created");
        Ok(Response::new(pb::CreateGraphResponse { graph_id: id }))
    }

    async fn integrate(&self, r: Request<pb::IntegrateRequest>) -> Result<Response<pb::IntegrateResponse>, Status> {
        let r = r.into_inner();
        // Everything is checked before anything is recorded, so a bad request changes nothing.
        let cfg = subgraph_config(&r.instruction, r.top_k)?;
        let pose = sim::grpc::pose_from_wire(r.pose, "pose").map_err(sim::grpc::to_status)?;
        for (i, s) in r.summaries.iter().enumerate() {
            if s.summary.len() > MAX_SUMMARY_BYTES {
                return Err(invalid(format!("summaries[{i}].summary"), format!("{} bytes, at most {MAX_SUMMARY_BYTES}", s.summary.len())));
            }
        }
        enum Input {
            Observation(domain::Features),
            Detections(Vec<ObjectDetection>, FloorScan),
        }
        let input = match r.input {
            Some(pb::integrate_request::Input::Observation(f)) => Input::Observation(sim::grpc::features_from_wire(f).map_err(sim::grpc::to_status)?),
            Some(pb::integrate_request::Input::Detections(b)) => {
                let dets = b.detections.into_iter().enumerate().map(|(i, d)| detection_from_wire(i, d)).collect::<Result<Vec<_>, _>>()?;
                let scan = FloorScan { floor: pairs(b.scan_floor, "detections.scan_floor")?, walls: pairs(b.scan_walls, "detections.scan_walls")? };
                Input::Detections(dets, scan)
            }
            None => return Err(invalid("input", "set observation or detections")),
        };
        if r.known_categories.len() > Category::ALL.len() {
            return Err(invalid("known_categories", format!("{} categories, there are {}", r.known_categories.len(), Category::ALL.len())));
        }
        let known = r.known_categories.iter().enumerate().map(|(i, c)| c.parse::<Category>().map_err(|_| invalid(format!("known_categories[{i}]"), format!("unknown category {c:?}")))).collect::<Result<Vec<_>, _>>()?;
        let summaries: Vec<(u64, &str)> = r.summaries.iter().map(|s| (s.node_id, s.summary.as_str())).collect();
        let summaries_recorded = self.inner.record_summaries(r.graph_id, &summaries).map_err(status)?;
        let report = match &input {
            Input::Observation(features) => self.inner.integrate_observation(r.graph_id, &pose, features),
            Input::Detections(dets, scan) => self.inner.integrate_detections(r.graph_id, &pose, dets, scan),
        }
        .map_err(status)?;
        let subgraph = match r.instruction.is_empty() {
            true => None,
            false => {
                let mut wire = subgraph_to_wire(&self.inner.subgraph(r.graph_id, &r.instruction, &cfg).map_err(status)?, self.min_obs);
                self.by_category(wire.nodes.iter_mut().filter_map(|sn| sn.node.as_mut()), &known).map_err(status)?;
                Some(wire)
            }
        };
        Ok(Response::new(pb::IntegrateResponse { revision: report.revision, created: report.created, updated: report.updated, subgraph, summaries_recorded }))
    }

    async fn subgraph(&self, r: Request<pb::SubgraphRequest>) -> Result<Response<pb::SubgraphResponse>, Status> {
        let r = r.into_inner();
        let cfg = subgraph_config(&r.instruction, r.top_k)?;
        let sub = self.inner.subgraph(r.graph_id, &r.instruction, &cfg).map_err(status)?;
        let mut wire = subgraph_to_wire(&sub, self.min_obs);
        self.by_category(wire.nodes.iter_mut().filter_map(|sn| sn.node.as_mut()), &[]).map_err(status)?;
        Ok(Response::new(wire))
    }

    async fn snapshot(&self, r: Request<pb::SnapshotRequest>) -> Result<Response<pb::SnapshotResponse>, Status> {
        let min = self.min_obs;
        let mut graph = self
            .inner
            .with_graph(r.into_inner().graph_id, |g| pb::Graph {
                revision: g.revision(),
                nodes: g.nodes().map(|n| node_to_wire(n, min)).collect(),
                edges: g.edges().iter().map(edge_to_wire).collect(),
            })
            .map_err(status)?;
        self.by_category(graph.nodes.iter_mut(), &[]).map_err(status)?;
        Ok(Response::new(pb::SnapshotResponse { graph: Some(graph) }))
    }

    async fn set_summary(&self, r: Request<pb::SetSummaryRequest>) -> Result<Response<pb::SetSummaryResponse>, Status> {
        let r = r.into_inner();
        if r.summary.len() > MAX_SUMMARY_BYTES {
            return Err(invalid("summary", format!("{} bytes, at most {MAX_SUMMARY_BYTES}", r.summary.len())));
        }
        self.inner.set_summary(r.graph_id, r.node_id, &r.summary).map_err(status)?;
        Ok(Response::new(pb::SetSummaryResponse {}))
    }

    async fn drop_graph(&self, r: Request<pb::DropGraphRequest>) -> Result<Response<pb::DropGraphResponse>, Status> {
        let id = r.into_inner().graph_id;
        self.inner.drop_graph(id).map_err(status)?;
        tracing::info!(graph = id, "graph dropped");
        Ok(Response::new(pb::DropGraphResponse {}))
    }
}

/// Longest summary accepted, in bytes.
pub const MAX_SUMMARY_BYTES: usize = 256;

/// A subgraph on the wire.
pub fn subgraph_to_wire(sub: &Subgraph, min_obs: u32) -> pb::SubgraphResponse {
    pb::SubgraphResponse {
        revision: sub.revision,
        nodes: sub.nodes.iter().map(|n| pb::ScoredNode { node: Some(node_to_wire(&n.node, min_obs)), relevance: n.relevance, score: n.score }).collect(),
        edges: sub.edges.iter().map(edge_to_wire).collect(),
    }
}

/// Largest subgraph accepted from the wire, in nodes.
pub const MAX_SUBGRAPH_NODES: usize = 4096;

/// A subgraph from the wire, validated: every error names its field
/// (`subgraph.nodes[3].position`). Children are rebuilt from the parent links.
pub fn subgraph_from_wire(w: pb::SubgraphResponse, field: &str) -> Result<Subgraph, ServiceError> {
    if w.nodes.len() > MAX_SUBGRAPH_NODES {
        return Err(ServiceError::invalid(format!("{field}.nodes"), format!("{} nodes, at most {MAX_SUBGRAPH_NODES}", w.nodes.len())));
    }
    let mut nodes = Vec::with_capacity(w.nodes.len());
    let mut ids = std::collections::BTreeSet::new();
    for (i, sn) in w.nodes.into_iter().enumerate() {
        let f = |s: &str| format!("{field}.nodes[{i}].{s}");
        let n = sn.node.ok_or_else(|| ServiceError::invalid(f("node"), "missing"))?;
        if n.id == 0 || !ids.insert(n.id) {
            return Err(ServiceError::invalid(f("node.id"), format!("{} is zero or repeated", n.id)));
        }
        let level = match pb::Level::try_from(n.level) {
            Ok(pb::Level::Object) => Level::Object,
            Ok(pb::Level::Group) => Level::Group,
            Ok(pb::Level::Room) => Level::Room,
            _ => return Err(ServiceError::invalid(f("node.level"), format!("{} is not object, group or room", n.level))),
        };
        let position: [f32; 3] = n.position.as_slice().try_into().map_err(|_| ServiceError::invalid(f("node.position"), "must have 3 components"))?;
        if position.iter().chain(&n.embedding).any(|v| !v.is_finite()) || !sn.relevance.is_finite() || !sn.score.is_finite() {
            return Err(ServiceError::invalid(f("node"), "position, embedding, relevance and score must be finite"));
        }
        if n.label.len() > 1024 || n.summary.len() > MAX_SUMMARY_BYTES {
            return Err(ServiceError::invalid(f("node.label"), format!("label over 1024 or summary over {MAX_SUMMARY_BYTES} bytes")));
        }
        let category = if n.category.is_empty() { None } else { Some(n.category.parse::<Category>().map_err(|_| ServiceError::invalid(f("node.category"), format!("unknown category {:?}", n.category)))?) };
        let node = Node {
            id: n.id,
            level,
            position,
            embedding: n.embedding,
            label: n.label,
            summary: (!n.summary.is_empty()).then_some(n.summary),
            summary_stale: n.summary_stale,
            parent: (n.parent != 0).then_some(n.parent),
            children: Vec::new(),
            category,
            observations: n.observations,
            extent: [position[0], position[2], position[0], position[2]],
            seen_from: [position[0], position[2]],
            instance: None,
            votes: Default::default(),
            summary_ref: None,
        };
        nodes.push(crate::subgraph::ScoredNode { node, relevance: sn.relevance, score: sn.score });
    }
    let parents: Vec<(u64, u64)> = nodes.iter().filter_map(|n| n.node.parent.map(|p| (p, n.node.id))).collect();
    for (p, c) in parents {
        if let Some(pn) = nodes.iter_mut().find(|n| n.node.id == p) {
            pn.node.children.push(c);
        }
    }
    let mut edges = Vec::with_capacity(w.edges.len());
    for (i, e) in w.edges.into_iter().enumerate() {
        let relation = match pb::Relation::try_from(e.relation) {
            Ok(pb::Relation::Near) => Relation::Near,
            Ok(pb::Relation::ChildOf) => Relation::ChildOf,
            Ok(pb::Relation::ParentOf) => Relation::ParentOf,
            _ => return Err(ServiceError::invalid(format!("{field}.edges[{i}].relation"), format!("{} is unknown", e.relation))),
        };
        if !ids.contains(&e.from) || !ids.contains(&e.to) {
            return Err(ServiceError::invalid(format!("{field}.edges[{i}]"), "an end is not a node of the subgraph"));
        }
        edges.push(Edge { from: e.from, to: e.to, relation, distance: e.distance });
    }
    Ok(Subgraph { instruction: String::new(), revision: w.revision, nodes, edges })
}

/// Serves the scene-graph service with health and reflection until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Arc<GraphService>,
    min_obs: u32,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SceneGraphServer<SceneGraphGrpc>>().await;
    let reflection = sim::grpc::reflection_service();
    let svc = SceneGraphServer::new(SceneGraphGrpc::new(service, min_obs))
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(MAX_RESPONSE_BYTES);
    tonic::transport::Server::builder()
        .timeout(Duration::from_secs(30))
        .tcp_nodelay(true)
        .trace_fn(sim::grpc::call_span)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(svc)
        .serve_with_incoming_shutdown(sim::grpc::incoming(listener), shutdown)
        .await
}
