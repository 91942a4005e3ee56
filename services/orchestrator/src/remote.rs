//! Clients of the planner and policy services, so that the control loop runs the same
//! code over gRPC as in process: [`RemotePlanner`] is a [`PlanSource`], and
//! [`RemotePolicy`] drives a policy server's sessions. Every call has a deadline.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use domain::ServiceError;
use planner::{Accounting, Plan, PlanRequest};
use proto::planner::planner_client::PlannerClient;
use proto::policy as ppb;
use proto::policy::policy_client::PolicyClient;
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
        let reply = std::thread::scope(|s| s.spawn(|| rt.block_on(client.plan(request))).join()).map_err(|_| ServiceError::Internal("the planner call panicked".into()))?;
        let reply = reply.map_err(|s| sim::grpc::from_status_at(s, "planner", &self.addr))?;
        planner::grpc::plan_from_wire(reply.into_inner())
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
}

impl RemotePolicy {
    /// Connects on first use (in the runtime of the caller that first acts).
    pub fn new(addr: &str, deadline: Duration) -> RemotePolicy {
        RemotePolicy { addr: addr.to_string(), replicas: None, deadline, client: None, session: None }
    }

    /// Picks its replica when it first acts, so that making an agent (to check a
    /// request, say) does not take a turn of the rotation.
    pub fn balanced(replicas: Arc<Replicas>, deadline: Duration) -> RemotePolicy {
        RemotePolicy { addr: String::new(), replicas: Some(replicas), deadline, client: None, session: None }
    }

    fn req<T>(&self, msg: T) -> tonic::Request<T> {
        sim::grpc::traced(msg, self.deadline)
    }

    /// The server's address; empty while a balanced client has not acted yet.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    fn err(&self, s: tonic::Status) -> ServiceError {
        sim::grpc::from_status_at(s, "policy", &self.addr)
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
        Ok(c.info(self.req(ppb::InfoRequest {})).await.map_err(|s| self.err(s))?.into_inner())
    }

    /// Ends the current episode's session, if any.
    pub async fn close(&mut self) -> Result<(), ServiceError> {
        if let Some(id) = self.session.take() {
            let mut c = self.client().await?;
            c.close_session(self.req(ppb::CloseSessionRequest { session_id: id })).await.map_err(|s| self.err(s))?;
        }
        Ok(())
    }

    /// One step: opens the episode's session on its first call; returns the action index.
    pub async fn act(&mut self, input: ppb::PolicyInput, sample: bool) -> Result<usize, ServiceError> {
        let mut c = self.client().await?;
        let id = match self.session {
            Some(id) => id,
            None => {
                let id = c.open_session(self.req(ppb::OpenSessionRequest {})).await.map_err(|s| self.err(s))?.into_inner().session_id;
                self.session = Some(id);
                id
            }
        };
        let r = c.act(self.req(ppb::ActRequest { session_id: id, input: Some(input), sample })).await.map_err(|s| self.err(s))?.into_inner();
        Ok(r.action as usize)
    }
}
