//! The policy over gRPC: one checkpoint per server, sessions holding each episode's
//! recurrent state, `Act` for one session and `ActBatch` for many in one batched
//! inference. Idle sessions are evicted; health, reflection, size limits and graceful
//! shutdown as every SageNav server.

use std::borrow::Cow;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use domain::{Action, Category, CellStats, ServiceError};
use proto::policy as pb;
use proto::policy::policy_server::{Policy as PolicyRpc, PolicyServer};
use proto::scenegraph as sgpb;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use scenegraph::{Level, Relation};
use tonic::{Request, Response, Status};

use crate::input::{semantic_map_with, CategoryTable, EgoMap, GraphInput, GraphNode, LastAction, Memory, WaypointInput, CELLS, EGO_CELLS};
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
    /// The category vectors its client has sent ([`Visual::Cells`]), with their relevance:
    /// at most one per category of the simulator's list.
    categories: HashMap<Category, (Arc<[f32]>, f32)>,
}

impl Session {
    fn new(state: Recurrent, id: u64) -> Self {
        Session { state, rng: ChaCha8Rng::seed_from_u64(id), last_used: Instant::now(), categories: HashMap::new() }
    }
}

/// The service: the network, what it was loaded from, the sessions, and the thread
/// that runs every inference.
pub struct PolicyGrpc {
    net: Arc<Policy>,
    sha256: String,
    idle: Duration,
    sessions: Arc<Mutex<HashMap<u64, Session>>>,
    next_id: AtomicU64,
    jobs: std::sync::mpsc::Sender<Job>,
}

/// One call's validated requests and where its responses go.
struct Job {
    reqs: Vec<(u64, bool, WireInput)>,
    reply: tokio::sync::oneshot::Sender<Result<Vec<pb::ActResponse>, Status>>,
}

impl PolicyGrpc {
    /// Starts the inference thread; it ends when the service is dropped.
    pub fn new(net: Arc<Policy>, sha256: String, idle: Duration) -> Self {
        let sessions = Arc::new(Mutex::new(HashMap::new()));
        let (jobs, queue) = std::sync::mpsc::channel();
        let (n, s) = (net.clone(), sessions.clone());
        std::thread::Builder::new().name("policy-infer".into()).spawn(move || infer(&n, &s, &queue)).expect("spawning the policy's inference thread");
        PolicyGrpc { net, sha256, idle, sessions, next_id: AtomicU64::new(1), jobs }
    }

    /// Runs `reqs` on the inference thread.
    async fn run(&self, reqs: Vec<(u64, bool, WireInput)>) -> Result<Vec<pb::ActResponse>, Status> {
        let (reply, answer) = tokio::sync::oneshot::channel();
        self.jobs.send(Job { reqs, reply }).map_err(|_| Status::unavailable("the policy's inference thread has stopped"))?;
        answer.await.map_err(|_| Status::internal("the policy's inference thread dropped a request"))?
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
    // A branch-free scan first (it vectorizes); the index only when something is wrong.
    if xs.iter().fold(false, |bad, x| bad | !x.is_finite()) {
        let i = xs.iter().position(|x| !x.is_finite()).unwrap_or(0);
        return Err(invalid(format!("{field}[{i}]"), "must be finite"));
    }
    Ok(())
}

/// One request's inputs, validated; errors name the field (`prefix` locates the request).
pub fn input_from_wire(prefix: &str, w: Option<pb::PolicyInput>, net: &Policy) -> Result<WireInput, Status> {
    let c = &net.config;
    let w = w.ok_or_else(|| invalid(format!("{prefix}input"), "missing"))?;
    let visual = match w.cells {
        Some(_) if !w.visual.is_empty() => return Err(invalid(format!("{prefix}input.visual"), "send visual or cells, not both")),
        Some(cells) => cells_from_wire(&format!("{prefix}input.cells"), cells, c.embed_dim)?,
        None => {
            finite(&format!("{prefix}input.visual"), &w.visual, CELLS * c.visual_dim())?;
            Visual::Dense(w.visual)
        }
    };
    finite(&format!("{prefix}input.waypoint"), &w.waypoint, c.node_dim())?;
    if w.nodes.len() > MAX_NODES {
        return Err(invalid(format!("{prefix}input.nodes"), format!("{} nodes, at most {MAX_NODES}", w.nodes.len())));
    }
    let mut nodes = Vec::with_capacity(w.nodes.len());
    let mut refs = Vec::new();
    for (i, n) in w.nodes.into_iter().enumerate() {
        let f = format!("{prefix}input.nodes[{i}]");
        let level = level_from_wire(&format!("{f}.level"), n.level)?;
        if n.category.is_empty() {
            finite(&format!("{f}.x"), &n.x, c.node_dim())?;
        } else {
            if !n.x.is_empty() {
                return Err(invalid(format!("{f}.x"), "send x or category and position, not both"));
            }
            let category = n.category.parse::<Category>().map_err(|_| invalid(format!("{f}.category"), format!("unknown category {:?}", n.category)))?;
            finite(&format!("{f}.position"), &n.position, 3)?;
            refs.push((i, category, [n.position[0], n.position[1], n.position[2]]));
        }
        nodes.push(GraphNode { level, x: n.x });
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
    let mut map = EgoMap::default();
    if c.ego_map {
        if w.ego_map.len() != EGO_CELLS {
            return Err(invalid(format!("{prefix}input.ego_map"), format!("has {} bytes, expected {EGO_CELLS} (this network reads the ego map)", w.ego_map.len())));
        }
        map.0.copy_from_slice(&w.ego_map);
    }
    let graph = WireGraph { field: format!("{prefix}input.nodes"), graph: GraphInput { nodes, edges, objects: Vec::new() }, refs };
    Ok((visual, graph, WaypointInput { x: w.waypoint }, Memory { last, map }))
}

/// The graph as a request carries it: nodes sent by category have no x until the
/// session's vectors fill it in ([`WireGraph::resolve`]).
#[derive(Debug, Clone, PartialEq)]
pub struct WireGraph {
    /// Names the nodes in errors.
    pub field: String,
    pub graph: GraphInput,
    /// The nodes sent by category: index, category, egocentric position.
    pub refs: Vec<(usize, Category, [f32; 3])>,
}

impl From<GraphInput> for WireGraph {
    fn from(graph: GraphInput) -> Self {
        WireGraph { field: "input.nodes".into(), graph, refs: Vec::new() }
    }
}

impl WireGraph {
    /// The graph with every node's x, `[f; ψ(p)]` with f from `table` for the nodes sent
    /// by category.
    fn resolve<'a>(&'a self, table: &SessionTable<'_>) -> Result<Cow<'a, GraphInput>, Status> {
        if self.refs.is_empty() {
            return Ok(Cow::Borrowed(&self.graph));
        }
        let mut graph = self.graph.clone();
        for &(i, c, p) in &self.refs {
            let (e, _) = table.get(c).ok_or_else(|| invalid(format!("{}[{i}].category", self.field), format!("{} has no vector in this session: send it once in input.cells.categories", c.name())))?;
            graph.nodes[i].x = crate::input::node_input(&e, p);
        }
        Ok(Cow::Owned(graph))
    }
}

/// F_v as a request carries it.
#[derive(Debug, Clone, PartialEq)]
pub enum Visual {
    /// Ready-made, `CELLS × visual_dim`.
    Dense(Vec<f32>),
    /// The cells to build it from, with the category vectors this step adds to the
    /// session's; `field` names them in errors.
    Cells { field: String, cells: Vec<CellStats>, reach: Vec<f32>, categories: Vec<(Category, Arc<[f32]>, f32)> },
}

/// The categories F_v may mix at one step: the step's own vectors, then the session's.
struct SessionTable<'a> {
    added: &'a [(Category, Arc<[f32]>, f32)],
    kept: &'a HashMap<Category, (Arc<[f32]>, f32)>,
    dim: usize,
}

impl SessionTable<'_> {
    fn get(&self, c: Category) -> Option<(Arc<[f32]>, f32)> {
        match self.added.iter().rev().find(|(k, ..)| *k == c) {
            Some((_, e, r)) => Some((e.clone(), *r)),
            None => self.kept.get(&c).cloned(),
        }
    }
}

impl CategoryTable for SessionTable<'_> {
    fn entry(&self, c: Category) -> scenegraph::Result<(Arc<[f32]>, f32)> {
        self.get(c).ok_or_else(|| scenegraph::GraphError::invalid("categories", format!("no vector for {}", c.name())))
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

impl Visual {
    /// F_v, built with the step's and the session's vectors (`table`) where it comes as
    /// cells.
    fn resolve<'a>(&'a self, table: &SessionTable<'_>) -> Result<Cow<'a, [f32]>, Status> {
        match self {
            Visual::Dense(v) => Ok(Cow::Borrowed(v)),
            Visual::Cells { field, cells, reach, .. } => {
                semantic_map_with(cells, reach, table).map(Cow::Owned).map_err(|e| {
                    // The table fails only on a category without a vector: name where it is.
                    let missing = cells.iter().enumerate().flat_map(|(i, cell)| cell.coverage.iter().enumerate().map(move |(j, (c, _))| (i, j, *c))).find(|(.., c)| table.get(*c).is_none());
                    match missing {
                        Some((i, j, c)) => invalid(format!("{field}.cells[{i}].coverage[{j}].category"), format!("{} has no vector in this session: send it once in {field}.categories", c.name())),
                        None => internal(e),
                    }
                })
            }
        }
    }

    /// The vectors to keep in the session once the step succeeds.
    fn added(&self) -> &[(Category, Arc<[f32]>, f32)] {
        match self {
            Visual::Cells { categories, .. } => categories,
            Visual::Dense(_) => &[],
        }
    }
}

fn cells_from_wire(field: &str, w: pb::VisualCells, embed_dim: usize) -> Result<Visual, Status> {
    if w.cells.len() > CELLS {
        return Err(invalid(format!("{field}.cells"), format!("{} cells, at most {CELLS}", w.cells.len())));
    }
    let category = |f: String, name: &str| name.parse::<Category>().map_err(|_| invalid(f, format!("unknown category {name:?}")));
    let number = |f: String, v: f32| if v.is_finite() { Ok(v) } else { Err(invalid(f, "must be finite")) };
    let cells = w.cells.into_iter().enumerate().map(|(i, c)| sim::grpc::cell_from_wire(|| format!("{field}.cells[{i}]"), c).map_err(sim::grpc::to_status)).collect::<Result<Vec<_>, Status>>()?;
    if !w.reach.is_empty() {
        finite(&format!("{field}.reach"), &w.reach, CELLS)?;
    }
    let mut categories = Vec::with_capacity(w.categories.len());
    for (i, v) in w.categories.into_iter().enumerate() {
        let f = format!("{field}.categories[{i}]");
        finite(&format!("{f}.embedding"), &v.embedding, embed_dim)?;
        categories.push((category(format!("{f}.category"), &v.category)?, Arc::from(v.embedding), number(format!("{f}.relevance"), v.relevance)?));
    }
    Ok(Visual::Cells { field: field.to_string(), cells, reach: w.reach, categories })
}

/// One request's validated inputs, owned: F_v, the graph, the waypoint, the memory.
pub type WireInput = (Visual, WireGraph, WaypointInput, Memory);

fn internal(e: impl std::fmt::Display) -> Status {
    Status::internal(format!("policy step failed: {e}"))
}

/// Runs one batch of validated requests: takes the sessions' states, steps, puts the
/// new states back (a session missing at either end is an error naming it).
fn act_batch(
    net: &Policy,
    sessions: &Mutex<HashMap<u64, Session>>,
    reqs: &[(u64, bool, WireInput)],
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
    let resolved = reqs
        .iter()
        .zip(&taken)
        .map(|((_, _, (v, g, ..)), (_, sess))| {
            let table = SessionTable { added: v.added(), kept: &sess.categories, dim: net.config.embed_dim };
            Ok((v.resolve(&table)?, g.resolve(&table)?))
        })
        .collect::<Result<Vec<_>, Status>>();
    let outs = resolved.and_then(|resolved| {
        let inputs: Vec<StepInput<'_>> = reqs.iter().zip(&resolved).map(|((_, _, (_, _, w, l)), (v, g))| (v.as_ref(), g.as_ref(), w, *l)).collect();
        let states: Vec<&Recurrent> = taken.iter().map(|(_, s)| &s.state).collect();
        net.step_batch(&inputs, &states).map_err(internal)
    });
    // Every answer is read before a session is touched, so a failure loses none.
    let outs = outs.and_then(|outs| {
        outs.into_iter()
            .map(|out| {
                let probs = crate::model::probabilities(&out.logits).map_err(internal)?;
                let value = out.value.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(internal)?[0];
                Ok((out, probs, value))
            })
            .collect::<Result<Vec<_>, Status>>()
    });
    let mut s = sessions.lock().expect("sessions lock");
    let outs = match outs {
        Ok(o) => o,
        Err(e) => {
            for (j, sess) in taken {
                s.insert(j, sess);
            }
            return Err(e);
        }
    };
    let mut responses = Vec::with_capacity(outs.len());
    for ((id, mut sess), ((out, probs, value), (_, sample, (visual, ..)))) in taken.into_iter().zip(outs.into_iter().zip(reqs.iter())) {
        let action = crate::stop::pick(&probs, sample.then(|| sess.rng.random()));
        sess.state = out.state;
        sess.last_used = Instant::now();
        sess.categories.extend(visual.added().iter().map(|(c, e, r)| (*c, (e.clone(), *r))));
        s.insert(id, sess);
        responses.push(pb::ActResponse { action: action as u32, action_name: Action::ALL[action].name().to_string(), probabilities: probs, value });
    }
    Ok(responses)
}

/// The inference thread (SEED-RL's central inference): the network stays hot on one
/// thread, and calls that arrive while it computes are run together as one batch.
/// Calls are merged only while their sessions are disjoint and the batch stays within
/// [`MAX_BATCH`]; a merged batch that fails is run again call by call, so one client's
/// bad session cannot fail another's step.
fn infer(net: &Policy, sessions: &Mutex<HashMap<u64, Session>>, queue: &std::sync::mpsc::Receiver<Job>) {
    let mut held: Option<Job> = None;
    loop {
        let Some(first) = held.take().or_else(|| queue.recv().ok()) else { return };
        let (group, next) = gather(first, queue);
        held = next;
        run_group(net, sessions, group);
    }
}

/// `first` and the calls queued behind it that may join its batch; the call that may
/// not (it starts the next batch).
fn gather(first: Job, queue: &std::sync::mpsc::Receiver<Job>) -> (Vec<Job>, Option<Job>) {
    let mut size = first.reqs.len();
    let mut group = vec![first];
    while let Ok(j) = queue.try_recv() {
        let clash = j.reqs.iter().any(|(id, ..)| group.iter().any(|g| g.reqs.iter().any(|(other, ..)| other == id)));
        if clash || size + j.reqs.len() > MAX_BATCH {
            return (group, Some(j));
        }
        size += j.reqs.len();
        group.push(j);
    }
    (group, None)
}

/// Runs a group of calls as one batch and answers each with its own responses.
fn run_group(net: &Policy, sessions: &Mutex<HashMap<u64, Session>>, group: Vec<Job>) {
    let counts: Vec<usize> = group.iter().map(|j| j.reqs.len()).collect();
    let mut merged = Vec::with_capacity(counts.iter().sum());
    let mut replies = Vec::with_capacity(group.len());
    for j in group {
        merged.extend(j.reqs);
        replies.push(j.reply);
    }
    match act_batch(net, sessions, &merged) {
        Ok(mut all) => {
            for (reply, n) in replies.into_iter().zip(counts) {
                let rest = all.split_off(n);
                let _ = reply.send(Ok(std::mem::replace(&mut all, rest)));
            }
        }
        Err(e) if replies.len() == 1 => {
            let _ = replies.pop().expect("one call").send(Err(e));
        }
        Err(_) => {
            let mut at = 0;
            for (reply, n) in replies.into_iter().zip(counts) {
                let _ = reply.send(act_batch(net, sessions, &merged[at..at + n]));
                at += n;
            }
        }
    }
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
            ego_map: self.net.config.ego_map,
            explore: self.net.config.explore,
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
        s.insert(id, Session::new(state, id));
        tracing::info!(session = id, open = s.len(), "session opened");
        Ok(Response::new(pb::OpenSessionResponse { session_id: id }))
    }

    async fn act(&self, r: Request<pb::ActRequest>) -> Result<Response<pb::ActResponse>, Status> {
        let r = r.into_inner();
        let input = input_from_wire("", r.input, &self.net)?;
        let mut out = self.run(vec![(r.session_id, r.sample, input)]).await?;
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
        let responses = self.run(reqs).await?;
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
pub fn input_to_wire(visual: &[f32], graph: &GraphInput, waypoint: &WaypointInput, memory: Memory) -> pb::PolicyInput {
    let last = memory.last;
    pb::PolicyInput {
        visual: visual.to_vec(),
        nodes: graph.nodes.iter().map(|n| pb::GraphNode { level: level_to_wire(n.level), x: n.x.clone(), ..Default::default() }).collect(),
        edges: graph.edges.iter().map(|&(f, t, r)| pb::GraphEdge { from: f as u32, to: t as u32, relation: relation_to_wire(r) }).collect(),
        waypoint: waypoint.x.clone(),
        last: last.action.map(|a| pb::LastAction { action: a as u32, no_effect: last.no_effect }),
        ego_map: memory.map.0.to_vec(),
        cells: None,
    }
}

/// The policy's inputs as the wire carries them, with F_v as its cells: `categories`
/// are the vectors the session has not been sent yet ([`pb::VisualCells`]). Node `i`
/// goes by category where `by_category[i]` is set and `graph.objects[i]` known: the
/// caller vouches that the node's f is that category's vector, sent to the session
/// before or in `categories`.
pub fn input_to_wire_cells(cells: &[CellStats], reach: &[f32], categories: &[(Category, Arc<[f32]>, f32)], graph: &GraphInput, by_category: &[bool], waypoint: &WaypointInput, memory: Memory) -> pb::PolicyInput {
    let cells = pb::VisualCells {
        cells: cells.iter().map(sim::grpc::cell_to_wire).collect(),
        reach: reach.to_vec(),
        categories: categories.iter().map(|(c, e, r)| pb::CategoryVector { category: c.name().to_string(), embedding: e.to_vec(), relevance: *r }).collect(),
    };
    let mut input = input_to_wire(&[], graph, waypoint, memory);
    for (i, node) in input.nodes.iter_mut().enumerate() {
        if let (Some(true), Some(Some((c, p)))) = (by_category.get(i), graph.objects.get(i)) {
            *node = pb::GraphNode { level: node.level, x: Vec::new(), category: c.name().to_string(), position: p.to_vec() };
        }
    }
    pb::PolicyInput { cells: Some(cells), ..input }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{fresh, PolicyConfig};
    use candle::Device;

    fn wave(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 * 0.37 + seed) * 1.7).sin()).collect()
    }

    /// An input whose graph has `nodes` nodes (different sizes exercise the padding).
    fn input(c: &PolicyConfig, seed: f32, nodes: usize) -> WireInput {
        let levels = [Level::Object, Level::Group, Level::Room];
        let graph = GraphInput {
            nodes: (0..nodes).map(|i| GraphNode { level: levels[i % 3], x: wave(c.node_dim(), seed + i as f32) }).collect(),
            edges: (1..nodes).map(|i| (i, i - 1, Relation::Near)).collect(),
            objects: Vec::new(),
        };
        (Visual::Dense(wave(CELLS * c.visual_dim(), seed)), graph.into(), WaypointInput { x: wave(c.node_dim(), seed + 0.5) }, Memory { last: LastAction { action: Some(seed as usize % 6), no_effect: false }, map: EgoMap::default() })
    }

    fn sessions(net: &Policy, ids: &[u64]) -> Mutex<HashMap<u64, Session>> {
        Mutex::new(ids.iter().map(|&id| (id, Session::new(net.initial_state().unwrap(), id))).collect())
    }

    type Answer = tokio::sync::oneshot::Receiver<Result<Vec<pb::ActResponse>, Status>>;

    fn job(reqs: Vec<(u64, bool, WireInput)>) -> (Job, Answer) {
        let (reply, answer) = tokio::sync::oneshot::channel();
        (Job { reqs, reply }, answer)
    }

    #[test]
    fn calls_queued_together_run_as_one_batch_and_get_the_answers_they_would_alone() {
        let c = PolicyConfig { embed_dim: 16, hidden: 24, e_w_dim: 12, fusion_width: 20, fused_dim: 10, lstm_dim: 18, dropout: 0.0, last_action: true, ..PolicyConfig::default() };
        let (net, _vm) = fresh(c.clone(), &Device::Cpu, 0).unwrap();
        let steps = [(1, input(&c, 0.0, 3)), (2, input(&c, 1.0, 5)), (3, input(&c, 2.0, 8)), (1, input(&c, 3.0, 4))];
        // Alone: each call on its own, in order.
        let alone_sessions = sessions(&net, &[1, 2, 3]);
        let alone: Vec<pb::ActResponse> = steps.iter().map(|(id, x)| act_batch(&net, &alone_sessions, &[(*id, false, x.clone())]).unwrap().remove(0)).collect();
        // Queued: the same calls, and one for a session that does not exist, all waiting
        // before the inference thread looks.
        let queued = sessions(&net, &[1, 2, 3]);
        let (tx, rx) = std::sync::mpsc::channel();
        let mut answers = Vec::new();
        for (id, x) in steps.iter().cloned() {
            let (j, a) = job(vec![(id, false, x)]);
            tx.send(j).unwrap();
            answers.push(a);
        }
        let (j, bad) = job(vec![(99, false, input(&c, 4.0, 2))]);
        tx.send(j).unwrap();
        let (first, next) = gather(rx.recv().unwrap(), &rx);
        // Session 1's second step may not join the batch that holds its first.
        assert_eq!(first.iter().map(|j| j.reqs[0].0).collect::<Vec<_>>(), vec![1, 2, 3]);
        run_group(&net, &queued, first);
        let (second, rest) = gather(next.expect("session 1's second step was held back"), &rx);
        assert!(rest.is_none());
        assert_eq!(second.iter().map(|j| j.reqs[0].0).collect::<Vec<_>>(), vec![1, 99]);
        // The group with the unknown session fails as a batch and is run call by call.
        run_group(&net, &queued, second);
        for (k, (a, want)) in answers.into_iter().zip(&alone).enumerate() {
            let got = a.blocking_recv().unwrap().unwrap_or_else(|e| panic!("call {k}: {e}")).remove(0);
            assert_eq!(got.action, want.action, "call {k}");
            for (x, y) in got.probabilities.iter().zip(&want.probabilities) {
                assert!((x - y).abs() < 1e-5, "call {k}: {x} vs {y}");
            }
        }
        assert_eq!(bad.blocking_recv().unwrap().unwrap_err().code(), tonic::Code::NotFound);
        assert_eq!(queued.lock().unwrap().len(), 3, "a session was lost");
    }

    #[test]
    fn a_network_that_reads_the_ego_map_takes_it_from_the_wire_and_refuses_a_wrong_length_by_name() {
        let c = PolicyConfig { embed_dim: 16, hidden: 24, e_w_dim: 12, fusion_width: 20, fused_dim: 10, lstm_dim: 18, dropout: 0.0, last_action: true, ego_map: true, ..PolicyConfig::default() };
        let (net, _vm) = fresh(c.clone(), &Device::Cpu, 0).unwrap();
        let (_, g, w, mut memory) = input(&c, 0.5, 3);
        memory.map.0[7] = 0b1001_1011;
        let wire = input_to_wire(&wave(CELLS * c.visual_dim(), 0.5), &g.graph, &w, memory);
        assert_eq!(wire.ego_map.len(), EGO_CELLS);
        assert_eq!(input_from_wire("", Some(wire.clone()), &net).unwrap().3, memory, "the memory round-trips");
        for len in [0, EGO_CELLS - 1, EGO_CELLS + 1] {
            let bad = pb::PolicyInput { ego_map: vec![0; len], ..wire.clone() };
            let e = input_from_wire("requests[2].", Some(bad), &net).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().contains("requests[2].input.ego_map") && e.message().contains(&format!("has {len} bytes")), "{}", e.message());
        }
        // A network that does not read it ignores what is sent.
        let (plain, _vm) = fresh(PolicyConfig { ego_map: false, ..c }, &Device::Cpu, 0).unwrap();
        assert_eq!(input_from_wire("", Some(pb::PolicyInput { ego_map: vec![1; 3], ..wire }), &plain).unwrap().3.map, EgoMap::default());
    }
}
