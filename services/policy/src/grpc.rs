//! The policy over gRPC: one checkpoint per server, sessions holding each episode's
//! recurrent state, `Act` for one session and `ActBatch` for many in one batched
//! inference. Idle sessions are evicted; health, reflection, size limits and graceful
//! shutdown as every SageNav server.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use domain::{Action, ServiceError};
use proto::policy as pb;
use proto::policy::policy_server::{Policy as PolicyRpc, PolicyServer};
use proto::scenegraph as sgpb;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scenegraph::{Level, Relation};
use tonic::{Request, Response, Status};

use crate::input::{GraphInput, GraphNode, LastAction, WaypointInput, CELLS};
use crate::model::{Policy, Recurrent, StepInput};

/// A batch of 64 requests with 32-node graphs is about 5 MB.
pub const MAX_REQUEST_BYTES: usize = 16 * 1024 * 1024;
/// Requests per `ActBatch`.
pub const MAX_BATCH: usize = 256;
/// Open sessions per server.
pub const MAX_SESSIONS: usize = 4096;
/// Nodes per request's graph.
pub const MAX_NODES: usize = 4096;

fn invalid(field: impl Into<String>, msg: impl Into<String>) -> Status {
    sim::grpc::to_status(ServiceError::invalid(field, msg))
}

struct Session {
    state: Recurrent,
    rng: ChaCha8Rng,
    last_used: Instant,
}

/// The service: the network, what it was loaded from, and the sessions.
pub struct PolicyGrpc {
    net: Arc<Policy>,
    sha256: String,
    idle: Duration,
    sessions: Arc<Mutex<HashMap<u64, Session>>>,
    next_id: AtomicU64,
}

impl PolicyGrpc {
    pub fn new(net: Arc<Policy>, sha256: String, idle: Duration) -> Self {
        PolicyGrpc { net, sha256, idle, sessions: Arc::new(Mutex::new(HashMap::new())), next_id: AtomicU64::new(1) }
    }

    fn evict_idle(&self, sessions: &mut HashMap<u64, Session>) {
        let idle = self.idle;
        let before = sessions.len();
        sessions.retain(|_, s| s.last_used.elapsed() < idle);
        if sessions.len() < before {
            tracing::info!(evicted = before - sessions.len(), "evicted idle policy sessions");
        }
    }
}

fn level_from_wire(field: &str, v: i32) -> Result<Level, Status> {
    match sgpb::Level::try_from(v) {
        Ok(sgpb::Level::Object) => Ok(Level::Object),
        Ok(sgpb::Level::Group) => Ok(Level::Group),
        Ok(sgpb::Level::Room) => Ok(Level::Room),
        _ => Err(invalid(field, format!("level must be OBJECT, GROUP or ROOM, got {v}"))),
    }
}

fn relation_from_wire(field: &str, v: i32) -> Result<Relation, Status> {
    match sgpb::Relation::try_from(v) {
        Ok(sgpb::Relation::Near) => Ok(Relation::Near),
        Ok(sgpb::Relation::ChildOf) => Ok(Relation::ChildOf),
        Ok(sgpb::Relation::ParentOf) => Ok(Relation::ParentOf),
        _ => Err(invalid(field, format!("relation must be NEAR, CHILD_OF or PARENT_OF, got {v}"))),
    }
}

fn finite(field: &str, xs: &[f32], len: usize) -> Result<(), Status> {
    if xs.len() != len {
        return Err(invalid(field, format!("has {} values, expected {len}", xs.len())));
    }
    if let Some(i) = xs.iter().position(|x| !x.is_finite()) {
        return Err(invalid(format!("{field}[{i}]"), "must be finite"));
    }
    Ok(())
}

/// One request's inputs, validated; errors name the field (`prefix` locates the request).
pub fn input_from_wire(prefix: &str, w: Option<pb::PolicyInput>, net: &Policy) -> Result<WireInput, Status> {
    let c = &net.config;
    let w = w.ok_or_else(|| invalid(format!("{prefix}input"), "missing"))?;
    finite(&format!("{prefix}input.visual"), &w.visual, CELLS * c.visual_dim())?;
    finite(&format!("{prefix}input.waypoint"), &w.waypoint, c.node_dim())?;
    if w.nodes.len() > MAX_NODES {
        return Err(invalid(format!("{prefix}input.nodes"), format!("{} nodes, at most {MAX_NODES}", w.nodes.len())));
    }
    let mut nodes = Vec::with_capacity(w.nodes.len());
    for (i, n) in w.nodes.into_iter().enumerate() {
        let f = format!("{prefix}input.nodes[{i}]");
        finite(&format!("{f}.x"), &n.x, c.node_dim())?;
        nodes.push(GraphNode { level: level_from_wire(&format!("{f}.level"), n.level)?, x: n.x });
    }
    let mut edges = Vec::with_capacity(w.edges.len());
    for (i, e) in w.edges.into_iter().enumerate() {
        let f = format!("{prefix}input.edges[{i}]");
        for (name, v) in [("from", e.from), ("to", e.to)] {
            if v as usize >= nodes.len() {
                return Err(invalid(format!("{f}.{name}"), format!("node index {v} out of range (have {})", nodes.len())));
            }
        }
        edges.push((e.from as usize, e.to as usize, relation_from_wire(&format!("{f}.relation"), e.relation)?));
    }
    let last = match w.last {
        None => LastAction::default(),
        Some(l) if l.action as usize >= Action::ALL.len() => {
            return Err(invalid(format!("{prefix}input.last.action"), format!("action index {} out of range (have {})", l.action, Action::ALL.len())));
        }
        Some(l) => LastAction { action: Some(l.action as usize), no_effect: l.no_effect },
    };
    Ok((w.visual, GraphInput { nodes, edges }, WaypointInput { x: w.waypoint }, last))
}

/// One request's validated inputs, owned: F_v, the graph, the waypoint, the last action.
pub type WireInput = (Vec<f32>, GraphInput, WaypointInput, LastAction);

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(format!("policy step failed: {e}"))
}

/// Runs one batch of validated requests: takes the sessions' states, steps, puts the
/// new states back (a session missing at either end is an error naming it).
fn act_batch(
    net: &Policy,
    sessions: &Mutex<HashMap<u64, Session>>,
    reqs: Vec<(u64, bool, WireInput)>,
) -> Result<Vec<pb::ActResponse>, Status> {
    let mut taken = Vec::with_capacity(reqs.len());
    {
        let mut s = sessions.lock().expect("sessions lock");
        for (i, (id, ..)) in reqs.iter().enumerate() {
            if taken.iter().any(|(j, _): &(u64, Session)| j == id) {
                // Put back what was taken before failing, so nothing is lost.
                for (j, sess) in taken.drain(..) {
                    s.insert(j, sess);
                }
                return Err(invalid(format!("requests[{i}].session_id"), format!("session {id} appears twice in one batch")));
            }
            match s.remove(id) {
                Some(sess) => taken.push((*id, sess)),
                None => {
                    for (j, sess) in taken.drain(..) {
                        s.insert(j, sess);
                    }
                    return Err(Status::not_found(format!("requests[{i}].session_id: no session {id} (closed, evicted after idling, or never opened)")));
                }
            }
        }
    }
    let inputs: Vec<StepInput<'_>> = reqs.iter().map(|(_, _, (v, g, w, l))| (v.as_slice(), g, w, *l)).collect();
    let states: Vec<&Recurrent> = taken.iter().map(|(_, s)| &s.state).collect();
    let outs = net.step_batch(&inputs, &states);
    let mut s = sessions.lock().expect("sessions lock");
    let outs = match outs {
        Ok(o) => o,
        Err(e) => {
            for (j, sess) in taken {
                s.insert(j, sess);
            }
            return Err(internal(e));
        }
    };
    let mut responses = Vec::with_capacity(outs.len());
    for ((id, mut sess), (out, (_, sample, _))) in taken.into_iter().zip(outs.into_iter().zip(reqs.iter())) {
        let probs = crate::model::probabilities(&out.logits).map_err(internal)?;
        let value = out.value.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(internal)?[0];
        let action = crate::stop::pick(&probs, sample.then(|| sess.rng.random()));
        sess.state = out.state;
        sess.last_used = Instant::now();
        s.insert(id, sess);
        responses.push(pb::ActResponse { action: action as u32, action_name: Action::ALL[action].name().to_string(), probabilities: probs, value });
    }
    Ok(responses)
}

#[tonic::async_trait]
impl PolicyRpc for PolicyGrpc {
    async fn info(&self, _r: Request<pb::InfoRequest>) -> Result<Response<pb::InfoResponse>, Status> {
        let c = &self.net.config;
        let open = {
            let mut s = self.sessions.lock().expect("sessions lock");
            self.evict_idle(&mut s);
            s.len()
        };
        Ok(Response::new(pb::InfoResponse {
            variant: c.without.tag(),
            checkpoint_sha256: self.sha256.clone(),
            visual_dim: c.visual_dim() as u32,
            cells: CELLS as u32,
            node_dim: c.node_dim() as u32,
            open_sessions: open as u32,
            idle_timeout_s: self.idle.as_secs() as u32,
            actions: Action::ALL.iter().map(|a| a.name().to_string()).collect(),
            last_action: self.net.config.last_action,
        }))
    }

    async fn open_session(&self, _r: Request<pb::OpenSessionRequest>) -> Result<Response<pb::OpenSessionResponse>, Status> {
        let state = self.net.initial_state().map_err(internal)?;
        let mut s = self.sessions.lock().expect("sessions lock");
        self.evict_idle(&mut s);
        if s.len() >= MAX_SESSIONS {
            return Err(Status::resource_exhausted(format!("{MAX_SESSIONS} sessions are open; close some or wait {} s for idle ones to be evicted", self.idle.as_secs())));
        }
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        s.insert(id, Session { state, rng: ChaCha8Rng::seed_from_u64(id), last_used: Instant::now() });
        tracing::info!(session = id, open = s.len(), "session opened");
        Ok(Response::new(pb::OpenSessionResponse { session_id: id }))
    }

    async fn act(&self, r: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let r = r.into_inner();
        let input = input_from_wire("", r.input, &self.net)?;
        let (net, sessions) = (self.net.clone(), self.sessions.clone());
        let mut out = tokio::task::spawn_blocking(move || act_batch(&net, &sessions, vec![(r.session_id, r.sample, input)]))
            .await
            .map_err(|e| Status::internal(format!("policy task failed: {e}")))??;
        Ok(Response::new(out.remove(0)))
    }

    async fn act_batch(&self, r: Request<pb::ActBatchRequest>) -> Result<Response<pb::ActBatchResponse>, Status> {
        let r = r.into_inner();
        if r.requests.len() > MAX_BATCH {
            return Err(invalid("requests", format!("{} requests, at most {MAX_BATCH}", r.requests.len())));
        }
        let mut reqs = Vec::with_capacity(r.requests.len());
        for (i, q) in r.requests.into_iter().enumerate() {
            reqs.push((q.session_id, q.sample, input_from_wire(&format!("requests[{i}]."), q.input, &self.net)?));
        }
        let (net, sessions) = (self.net.clone(), self.sessions.clone());
        let responses = tokio::task::spawn_blocking(move || act_batch(&net, &sessions, reqs))
            .await
            .map_err(|e| Status::internal(format!("policy task failed: {e}")))??;
        Ok(Response::new(pb::ActBatchResponse { responses }))
    }

    async fn close_session(&self, r: Request<pb::CloseSessionRequest>) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let id = r.into_inner().session_id;
        match self.sessions.lock().expect("sessions lock").remove(&id) {
            Some(_) => {
                tracing::info!(session = id, "session closed");
                Ok(Response::new(pb::CloseSessionResponse {}))
            }
            None => Err(Status::not_found(format!("session_id: no session {id}"))),
        }
    }
}

/// Serves `service` on `listener` until `shutdown` resolves.
pub async fn serve(listener: tokio::net::TcpListener, service: PolicyGrpc, shutdown: impl std::future::Future<Output = ()> + Send) -> Result<(), tonic::transport::Error> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PolicyServer<PolicyGrpc>>().await;
    let svc = PolicyServer::new(service).max_decoding_message_size(MAX_REQUEST_BYTES);
    tonic::transport::Server::builder()
        .timeout(Duration::from_secs(30))
        .tcp_nodelay(true)
        .trace_fn(sim::grpc::call_span)
        .add_service(health_service)
        .add_service(sim::grpc::reflection_service())
        .add_service(svc)
        .serve_with_incoming_shutdown(sim::grpc::incoming(listener), shutdown)
        .await
}

fn level_to_wire(l: Level) -> i32 {
    match l {
        Level::Object => sgpb::Level::Object as i32,
        Level::Group => sgpb::Level::Group as i32,
        Level::Room => sgpb::Level::Room as i32,
    }
}

fn relation_to_wire(r: Relation) -> i32 {
    match r {
        Relation::Near => sgpb::Relation::Near as i32,
        Relation::ChildOf => sgpb::Relation::ChildOf as i32,
        Relation::ParentOf => sgpb::Relation::ParentOf as i32,
    }
}

/// The policy's inputs as the wire carries them.
pub fn input_to_wire(visual: &[f32], graph: &GraphInput, waypoint: &WaypointInput, last: LastAction) -> pb::PolicyInput {
    pb::PolicyInput {
        visual: visual.to_vec(),
        nodes: graph.nodes.iter().map(|n| pb::GraphNode { level: level_to_wire(n.level), x: n.x.clone() }).collect(),
        edges: graph.edges.iter().map(|&(f, t, r)| pb::GraphEdge { from: f as u32, to: t as u32, relation: relation_to_wire(r) }).collect(),
        waypoint: waypoint.x.clone(),
        last: last.action.map(|a| pb::LastAction { action: a as u32, no_effect: last.no_effect }),
    }
}
