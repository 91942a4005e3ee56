//! Clients of the planner, policy and scene-graph services, so that the control loop
//! runs the same code over gRPC as in process: [`RemotePlanner`] is a [`PlanSource`],
//! [`RemotePolicy`] drives a policy server's sessions, and [`RemoteGraph`] builds an
//! episode's graph on a scene-graph server. Every call has a deadline.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use domain::{Category, CellStats, ServiceError};
use planner::{Accounting, Plan, PlanRequest};
use policy::{CategoryTable, GraphInput, Memory, WaypointInput};
use proto::planner::planner_client::PlannerClient;
use proto::policy as ppb;
use proto::policy::policy_client::PolicyClient;
use proto::scenegraph as gpb;
use proto::scenegraph::scene_graph_client::SceneGraphClient;
use tonic::transport::{Channel, Endpoint};

use crate::balance::Replicas;
use crate::planning::PlanSource;

fn endpoint(addr: &str, what: &str) -> Result<Endpoint, ServiceError> {
    let uri = addr.replacen("grpc://", "http://", 1);
    Ok(Endpoint::from_shared(uri)
        .map_err(|e| ServiceError::invalid(what, format!("{addr:?}: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true))
}

/// The planner service as a plan source. It owns a small runtime, so that it can be
/// called from the planning thread or from inside another runtime alike.
pub struct RemotePlanner {
    /// Always `Some` until dropped.
    rt: Option<tokio::runtime::Runtime>,
    client: Mutex<PlannerClient<Channel>>,
    addr: String,
    deadline: Duration,
    /// The scene graph's confirmation threshold, sent with each subgraph.
    min_observations: u32,
}

impl RemotePlanner {
    /// Connects lazily to `grpc://host:port`; `deadline` bounds each plan.
    pub fn connect(addr: &str, deadline: Duration) -> Result<RemotePlanner, ServiceError> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).thread_name("sagenav-planner-client").enable_all().build().map_err(|e| ServiceError::Internal(e.to_string()))?;
        let ep = endpoint(addr, "planner")?;
        let channel = {
            let _g = rt.enter();
            ep.connect_lazy()
        };
        let client = PlannerClient::new(channel).max_decoding_message_size(16 << 20).max_encoding_message_size(16 << 20);
        Ok(RemotePlanner { rt: Some(rt), client: Mutex::new(client), addr: addr.to_string(), deadline, min_observations: scenegraph::GraphConfig::default().min_observations })
    }
}

impl PlanSource for RemotePlanner {
    fn plan(&self, req: &PlanRequest<'_>) -> Result<(Plan, Accounting), ServiceError> {
        let wire = proto::planner::PlanRequest {
            episode_id: domain::trace::current().map(|t| t.to_string()).unwrap_or_default(),
            target: req.target.name().into(),
            subgraph: Some(scenegraph::grpc::subgraph_to_wire(req.subgraph, self.min_observations)),
            visited: req.visited.iter().copied().collect(),
            agent_position: req.agent.to_vec(),
        };
        let mut client = self.client.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let request = sim::grpc::traced(wire, self.deadline);
        // A thread of its own, so that blocking on the call is legal even inside a runtime.
        let rt = self.rt.as_ref().expect("runtime until dropped");
        let call = sim::grpc::bounded(self.deadline, "planner", &self.addr, client.plan(request));
        let reply = std::thread::scope(|s| s.spawn(|| rt.block_on(call)).join()).map_err(|_| ServiceError::Internal("the planner call panicked".into()))?;
        planner::grpc::plan_from_wire(reply?)
    }
}

impl Drop for RemotePlanner {
    fn drop(&mut self) {
        // Without blocking, so that the planner may be dropped inside async code.
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// A policy server's client: one session per episode, its recurrent state on the server.
pub struct RemotePolicy {
    /// Empty until a replica is picked (see [`RemotePolicy::balanced`]).
    addr: String,
    replicas: Option<Arc<Replicas>>,
    deadline: Duration,
    client: Option<PolicyClient<Channel>>,
    session: Option<u64>,
    /// The vectors the session has been sent, by category ([`RemotePolicy::act_cells`]).
    sent: HashMap<Category, Arc<[f32]>>,
}

impl RemotePolicy {
    /// Connects on first use (in the runtime of the caller that first acts).
    pub fn new(addr: &str, deadline: Duration) -> RemotePolicy {
        RemotePolicy { addr: addr.to_string(), replicas: None, deadline, client: None, session: None, sent: HashMap::new() }
    }

    /// Picks its replica when it first acts, so that making an agent (to check a
    /// request, say) does not take a turn of the rotation.
    pub fn balanced(replicas: Arc<Replicas>, deadline: Duration) -> RemotePolicy {
        RemotePolicy { addr: String::new(), replicas: Some(replicas), deadline, client: None, session: None, sent: HashMap::new() }
    }

    fn req<T>(&self, msg: T) -> tonic::Request<T> {
        sim::grpc::traced(msg, self.deadline)
    }

    /// The server's address; empty while a balanced client has not acted yet.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// One call, bounded by the deadline as a whole (see [`sim::grpc::bounded`]).
    async fn call<T>(&self, call: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>) -> Result<T, ServiceError> {
        sim::grpc::bounded(self.deadline, "policy", &self.addr, call).await
    }

    async fn client(&mut self) -> Result<PolicyClient<Channel>, ServiceError> {
        if let (true, Some(r)) = (self.addr.is_empty(), &self.replicas) {
            self.addr = format!("http://{}", r.pick()?);
        }
        if self.client.is_none() {
            let channel = endpoint(&self.addr, "policy")?.connect().await.map_err(|e| ServiceError::Unavailable(format!("policy at {}: {e}", self.addr)))?;
            self.client = Some(PolicyClient::new(channel).max_decoding_message_size(16 << 20).max_encoding_message_size(16 << 20));
        }
        Ok(self.client.clone().expect("connected"))
    }

    /// The server's variant and checkpoint digest.
    pub async fn info(&mut self) -> Result<ppb::InfoResponse, ServiceError> {
        let mut c = self.client().await?;
        self.call(c.info(self.req(ppb::InfoRequest {}))).await
    }

    /// Ends the current episode's session, if any.
    pub async fn close(&mut self) -> Result<(), ServiceError> {
        if let Some(id) = self.session.take() {
            let mut c = self.client().await?;
            self.call(c.close_session(self.req(ppb::CloseSessionRequest { session_id: id }))).await?;
        }
        Ok(())
    }

    /// Opens the episode's session, unless it is open; returns its id.
    pub async fn open(&mut self) -> Result<u64, ServiceError> {
        if let Some(id) = self.session {
            return Ok(id);
        }
        let mut c = self.client().await?;
        let id = self.call(c.open_session(self.req(ppb::OpenSessionRequest {}))).await?.session_id;
        self.session = Some(id);
        self.sent.clear();
        Ok(id)
    }

    /// The server's action for this session's next step and its probabilities; opens the
    /// episode's session first if it is not open.
    pub async fn act(&mut self, input: ppb::PolicyInput, sample: bool) -> Result<(usize, Vec<f32>), ServiceError> {
        let id = self.open().await?;
        let mut c = self.client().await?;
        let r = self.call(c.act(self.req(ppb::ActRequest { session_id: id, input: Some(input), sample }))).await?;
        Ok((r.action as usize, r.probabilities))
    }

    /// [`RemotePolicy::act`] with F_v sent as the cells it is built from (2.0 kB at the
    /// median of a step, against 76 kB dense): each category's vector (from `table`)
    /// goes once per session, and counts as sent once a step that carried it succeeds.
    /// An object node whose f is, bit for bit, its category's vector in `table` goes as
    /// its category and position.
    pub async fn act_cells(&mut self, cells: &[CellStats], reach: &[f32], table: &dyn CategoryTable, graph: &GraphInput, waypoint: &WaypointInput, memory: Memory, sample: bool) -> Result<(usize, Vec<f32>), ServiceError> {
        self.open().await?;
        // The vectors this step sends: those of categories the session has not been sent.
        let mut added: Vec<(Category, Arc<[f32]>, f32)> = Vec::new();
        let entry = |c: Category| table.entry(c).map_err(|e| ServiceError::Internal(e.to_string()));
        for &(c, _) in cells.iter().flat_map(|cell| &cell.coverage) {
            if !self.sent.contains_key(&c) && !added.iter().any(|(k, ..)| *k == c) {
                let (e, r) = entry(c)?;
                added.push((c, e, r));
            }
        }
        let mut by_category = vec![false; graph.nodes.len()];
        for ((node, known), by) in graph.nodes.iter().zip(&graph.objects).zip(&mut by_category) {
            let Some((c, _)) = known else { continue };
            let same = |e: &[f32]| node.x.len() >= e.len() && e.iter().zip(&node.x).all(|(a, b)| a.to_bits() == b.to_bits());
            *by = match (self.sent.get(c), added.iter().find(|(k, ..)| k == c)) {
                (Some(e), _) | (None, Some((_, e, _))) => same(e),
                (None, None) => {
                    let (e, r) = entry(*c)?;
                    let same = same(&e);
                    if same {
                        added.push((*c, e, r));
                    }
                    same
                }
            };
        }
        let out = self.act(policy::grpc::input_to_wire_cells(cells, reach, &added, graph, &by_category, waypoint, memory), sample).await?;
        self.sent.extend(added.into_iter().map(|(c, e, _)| (c, e)));
        Ok(out)
    }
}

/// A scene-graph server's connection, shared by the episodes of one agent.
#[derive(Clone)]
pub struct GraphServer {
    /// The server in use; empty while a balanced client has made no graph yet.
    addr: String,
    replicas: Option<Arc<Replicas>>,
    deadline: Duration,
    client: Option<SceneGraphClient<Channel>>,
}

impl GraphServer {
    /// Connects on first use; `deadline` bounds each call.
    pub fn new(addr: &str, deadline: Duration) -> GraphServer {
        GraphServer { addr: addr.to_string(), replicas: None, deadline, client: None }
    }

    /// Each new graph goes to the next replica (a graph lives where it was made).
    pub fn balanced(replicas: Arc<Replicas>, deadline: Duration) -> GraphServer {
        GraphServer { addr: String::new(), replicas: Some(replicas), deadline, client: None }
    }

    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// One call, bounded by the deadline as a whole (see [`sim::grpc::bounded`]).
    async fn call<T>(&self, call: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>) -> Result<T, ServiceError> {
        sim::grpc::bounded(self.deadline, "scene graph", &self.addr, call).await
    }

    /// A new graph for one episode, its detector seeded with `seed` at `noise`.
    pub async fn create(&mut self, noise: &scenegraph::NoiseConfig, seed: u64) -> Result<RemoteGraph, ServiceError> {
        let name = noise.name().ok_or_else(|| ServiceError::invalid("noise", "a scene-graph server takes the off or default level only"))?;
        if let Some(r) = &self.replicas {
            let addr = format!("http://{}", r.pick()?);
            if addr != self.addr {
                self.addr = addr;
                self.client = None;
            }
        }
        if self.client.is_none() {
            let channel = endpoint(&self.addr, "scene graph")?.connect().await.map_err(|e| ServiceError::Unavailable(format!("scene graph at {}: {e}", self.addr)))?;
            self.client = Some(SceneGraphClient::new(channel).max_decoding_message_size(16 << 20).max_encoding_message_size(16 << 20));
        }
        let mut client = self.client.clone().expect("connected");
        let request = sim::grpc::traced(gpb::CreateGraphRequest { episode_id: domain::trace::current().map(|t| t.to_string()).unwrap_or_default(), noise: name.into(), seed }, self.deadline);
        let id = self.call(client.create_graph(request)).await?.graph_id;
        Ok(RemoteGraph { server: GraphServer { client: Some(client), ..self.clone() }, id, summaries: Vec::new(), vectors: HashMap::new(), closed: false })
    }
}

/// One episode's graph on a scene-graph server. The planner's summaries are sent with
/// the next step's call, in order, so the step after a plan sees them as in process.
pub struct RemoteGraph {
    server: GraphServer,
    id: u64,
    summaries: Vec<(u64, String)>,
    /// The category vectors this graph's replies have brought (`Node.category_embedding`):
    /// its objects of these categories come without their embedding.
    vectors: HashMap<Category, Vec<f32>>,
    closed: bool,
}

impl RemoteGraph {
    fn req<T>(&self, msg: T) -> tonic::Request<T> {
        sim::grpc::traced(msg, self.server.deadline)
    }

    /// Records a summary the planner wrote; it reaches the server at the next step.
    pub fn queue_summary(&mut self, node: u64, text: &str) {
        self.summaries.push((node, text.to_string()));
    }

    /// Integrates one observation (perception runs on the server), with the summaries
    /// queued since the last step, and returns the compact subgraph for `instruction`:
    /// one round trip.
    pub async fn step(&mut self, features: &domain::Features, pose: &domain::Pose, instruction: &str) -> Result<scenegraph::Subgraph, ServiceError> {
        if self.closed {
            return Err(ServiceError::invalid("graph", format!("graph {} was dropped", self.id)));
        }
        let mut c = self.server.client.clone().expect("a created graph has a client");
        // A summary of a node the graph has since merged away is skipped, as in process.
        let summaries = std::mem::take(&mut self.summaries).into_iter().map(|(node_id, summary)| gpb::NodeSummary { node_id, summary }).collect();
        let observation = gpb::integrate_request::Input::Observation(sim::grpc::features_to_wire(features));
        let known_categories = self.vectors.keys().map(|c| c.name().to_string()).collect();
        let request = gpb::IntegrateRequest { graph_id: self.id, pose: Some(sim::grpc::pose_to_wire(*pose)), input: Some(observation), instruction: instruction.into(), top_k: 0, summaries, known_categories };
        let reply = self.server.call(c.integrate(self.req(request))).await?;
        let mut wire = reply.subgraph.ok_or_else(|| ServiceError::invalid("subgraph", format!("the scene graph at {} sent no subgraph with the integration", self.server.addr)))?;
        // Fill in the vectors left out, and note the ones to keep once the reply checks.
        let mut learned = Vec::new();
        for (i, n) in wire.nodes.iter_mut().enumerate().filter_map(|(i, sn)| Some((i, sn.node.as_mut()?))) {
            if !n.category_embedding {
                continue;
            }
            let c = n.category.parse::<Category>().map_err(|_| ServiceError::invalid(format!("subgraph.nodes[{i}].node.category"), format!("unknown category {:?}", n.category)))?;
            match (n.embedding.is_empty(), self.vectors.get(&c)) {
                (true, Some(v)) => n.embedding = v.clone(),
                (true, None) => return Err(ServiceError::invalid(format!("subgraph.nodes[{i}].node.embedding"), format!("the scene graph at {} left out {}'s vector, which this graph's replies never brought", self.server.addr, c.name()))),
                (false, _) => learned.push((i, c)),
            }
        }
        let mut sub = scenegraph::grpc::subgraph_from_wire(wire, "subgraph")?;
        for (i, c) in learned {
            self.vectors.entry(c).or_insert_with(|| sub.nodes[i].node.embedding.clone());
        }
        sub.instruction = instruction.to_string();
        Ok(sub)
    }

    /// Drops the graph on the server (once: later calls do nothing).
    pub async fn close(&mut self) -> Result<(), ServiceError> {
        if std::mem::replace(&mut self.closed, true) {
            return Ok(());
        }
        let mut c = self.server.client.clone().expect("a created graph has a client");
        self.server.call(c.drop_graph(self.req(gpb::DropGraphRequest { graph_id: self.id }))).await?;
        Ok(())
    }
}
