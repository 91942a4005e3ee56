//! The planner over gRPC: validate, convert, plan on the server's own planning threads
//! (an embedded LLM is CPU-bound; they run at the planner's lower priority,
//! [`crate::priority`]), convert back. Health, reflection, size limits, deadlines and graceful
//! shutdown as every SageNav server.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use domain::{Category, ServiceError};
use proto::planner as pb;
use proto::planner::planner_server::{Planner as PlannerRpc, PlannerServer};
use tonic::{Request, Response, Status};

use crate::planner::{Accounting, Planner};
use crate::PlanRequest;

/// A subgraph of 4,096 nodes with 384-D embeddings is about 6.5 MB.
pub const MAX_REQUEST_BYTES: usize = 8 * 1024 * 1024;
/// Longest a plan may take before the server gives up on it (clients may ask for less).
pub const PLAN_DEADLINE: Duration = Duration::from_secs(60);

fn invalid(field: impl Into<String>, msg: impl Into<String>) -> Status {
    sim::grpc::to_status(ServiceError::invalid(field, msg))
}

/// The service.
pub struct PlannerGrpc {
    planner: Arc<Planner>,
    threads: PlanThreads,
}

impl PlannerGrpc {
    pub fn new(planner: Arc<Planner>) -> Self {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        PlannerGrpc { planner, threads: PlanThreads::spawn(n) }
    }
}

type Job = Box<dyn FnOnce() + Send>;

/// The threads plans and summaries are computed on, one per core, each lowered to the
/// planner's priority when it starts. Not the runtime's blocking pool: in one process
/// with the simulator (`sagenav up`), a pooled thread lowered for a plan could later
/// render an observation the control loop waits for.
struct PlanThreads {
    tx: std::sync::mpsc::Sender<Job>,
}

impl PlanThreads {
    fn spawn(n: usize) -> Self {
        let (tx, rx) = std::sync::mpsc::channel::<Job>();
        let rx = Arc::new(std::sync::Mutex::new(rx));
        for i in 0..n {
            let rx = rx.clone();
            std::thread::Builder::new()
                .name(format!("sagenav-plan-{i}"))
                .spawn(move || {
                    crate::priority::yield_to_loop();
                    loop {
                        // The lock is held only while waiting for a job, not while running one.
                        let job = rx.lock().expect("plan queue lock").recv();
                        match job {
                            // A job that panics drops its reply (the caller gets an
                            // error); the thread goes on serving.
                            Ok(job) => drop(std::panic::catch_unwind(std::panic::AssertUnwindSafe(job))),
                            Err(_) => break,
                        }
                    }
                })
                .expect("spawning a planning thread");
        }
        PlanThreads { tx }
    }

    /// Runs `f` on a planning thread and waits for it without blocking the runtime.
    async fn run<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Result<T, Status> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.tx
            .send(Box::new(move || {
                let _ = tx.send(f());
            }))
            .map_err(|_| Status::unavailable("the planning threads have stopped"))?;
        rx.await.map_err(|_| Status::internal("the planning thread failed"))
    }
}

#[tonic::async_trait]
impl PlannerRpc for PlannerGrpc {
    async fn plan(&self, r: Request<pb::PlanRequest>) -> Result<Response<pb::PlanResponse>, Status> {
        let r = r.into_inner();
        let target: Category = r.target.parse().map_err(|_| invalid("target", format!("unknown category {:?}", r.target)))?;
        let sub = r.subgraph.ok_or_else(|| invalid("subgraph", "missing"))?;
        let sub = scenegraph::grpc::subgraph_from_wire(sub, "subgraph").map_err(sim::grpc::to_status)?;
        let agent: [f32; 3] = r.agent_position.as_slice().try_into().map_err(|_| invalid("agent_position", "must have 3 components"))?;
        if agent.iter().any(|v| !v.is_finite()) {
            return Err(invalid("agent_position", "must be finite"));
        }
        let visited: BTreeSet<u64> = r.visited.into_iter().collect();
        let planner = self.planner.clone();
        let episode = r.episode_id;
        // Set when this handler is dropped: the caller went away or its deadline passed.
        // The plan then stops at its next LLM call instead of computing for nobody.
        let gone = Arc::new(AtomicBool::new(false));
        let _on_drop = SetOnDrop(gone.clone());
        let (plan, acct) = self.threads.run(move || {
            let _span = tracing::info_span!("plan", episode = %episode, target = %target).entered();
            let q = planner.encoder().embed(target.name()).map_err(|e| Status::internal(format!("embedding the target: {e}")))?;
            let req = PlanRequest { target, target_embedding: &q, subgraph: &sub, agent, visited: &visited };
            planner.plan_unless(&req, &|| gone.load(Ordering::Relaxed)).ok_or_else(|| {
                tracing::info!("plan abandoned: the caller is gone");
                Status::cancelled("the caller went away")
            })
        })
        .await??;
        tracing::info!(target = %target, backend = %plan.backend, waypoints = plan.waypoints.len(), llm_invocations = plan.llm_invocations, "planned");
        Ok(Response::new(plan_to_wire(&plan, &acct)))
    }

    async fn summarize(&self, r: Request<pb::SummarizeRequest>) -> Result<Response<pb::SummarizeResponse>, Status> {
        let r = r.into_inner();
        if r.member_labels.is_empty() {
            return Err(invalid("member_labels", "empty"));
        }
        if r.member_labels.len() > 256 {
            return Err(invalid("member_labels", "more than 256 labels"));
        }
        let m = crate::planner::normalize_members(r.member_labels.iter().map(String::as_str));
        if m.is_empty() {
            return Err(invalid("member_labels", "no label has a letter or digit"));
        }
        let planner = self.planner.clone();
        let (summary, acct) = self
            .threads
            .run(move || {
                let mut acct = Accounting::default();
                (planner.summarize_members(&m, &mut acct), acct)
            })
            .await?;
        let backend = if acct.fallback.is_some() { "heuristic" } else { self.planner.backend_name() };
        Ok(Response::new(pb::SummarizeResponse { summary, backend: backend.into(), cache_hit: acct.cache_hits > 0 }))
    }
}

/// Sets its flag when dropped.
struct SetOnDrop(Arc<AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A plan on the wire.
pub fn plan_to_wire(plan: &crate::Plan, acct: &Accounting) -> pb::PlanResponse {
    pb::PlanResponse {
        waypoints: plan
            .waypoints
            .iter()
            .map(|w| pb::Waypoint { node_id: w.node.unwrap_or(0), position: w.position.to_vec(), label: w.label.clone(), is_virtual: w.is_virtual })
            .collect(),
        backend: plan.backend.clone(),
        llm_invocations: acct.llm_invocations,
        cache_hits: acct.cache_hits,
        latency_ms: acct.latency_ms,
        fallback: acct.fallback.clone().unwrap_or_default(),
        summaries: plan.summaries.iter().map(|(k, v)| (*k, v.clone())).collect(),
        prior: plan.prior.iter().map(|(k, v)| (*k, *v)).collect(),
        regions: plan.regions.iter().map(|r| r.unwrap_or(0)).collect(),
        invalid_replies: acct.invalid_replies,
        summary_invocations: acct.summary_invocations,
    }
}

/// Serves the planner with health and reflection until `shutdown` resolves.
pub async fn serve(listener: tokio::net::TcpListener, planner: Arc<Planner>, shutdown: impl std::future::Future<Output = ()> + Send) -> Result<(), tonic::transport::Error> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<PlannerServer<PlannerGrpc>>().await;
    let reflection = sim::grpc::reflection_service();
    let svc = PlannerServer::new(PlannerGrpc::new(planner)).max_decoding_message_size(MAX_REQUEST_BYTES);
    tonic::transport::Server::builder()
        .timeout(PLAN_DEADLINE)
        .tcp_nodelay(true)
        .trace_fn(sim::grpc::call_span)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(svc)
        .serve_with_incoming_shutdown(sim::grpc::incoming(listener), shutdown)
        .await
}

/// A plan off the wire (a client's view of [`plan_to_wire`]).
pub fn plan_from_wire(r: pb::PlanResponse) -> Result<(crate::Plan, Accounting), ServiceError> {
    let mut waypoints = Vec::with_capacity(r.waypoints.len());
    for (i, w) in r.waypoints.into_iter().enumerate() {
        let position: [f32; 3] = w.position.as_slice().try_into().map_err(|_| ServiceError::invalid(format!("waypoints[{i}].position"), "must have 3 components"))?;
        if position.iter().any(|v| !v.is_finite()) {
            return Err(ServiceError::invalid(format!("waypoints[{i}].position"), "must be finite"));
        }
        waypoints.push(crate::Waypoint { node: (!w.is_virtual && w.node_id != 0).then_some(w.node_id), position, label: w.label, is_virtual: w.is_virtual });
    }
    if r.summary_invocations > r.llm_invocations {
        return Err(ServiceError::invalid("summary_invocations", format!("{} summary calls among {} calls in all", r.summary_invocations, r.llm_invocations)));
    }
    let acct = Accounting {
        llm_invocations: r.llm_invocations,
        summary_invocations: r.summary_invocations,
        cache_hits: r.cache_hits,
        invalid_replies: r.invalid_replies,
        fallback: (!r.fallback.is_empty()).then_some(r.fallback),
        llm_answers: 0,
        latency_ms: r.latency_ms,
    };
    let plan = crate::Plan {
        waypoints,
        regions: r.regions.into_iter().map(|g| (g != 0).then_some(g)).collect(),
        prior: r.prior.into_iter().collect(),
        backend: r.backend,
        llm_invocations: r.llm_invocations,
        summaries: r.summaries.into_iter().collect(),
    };
    Ok((plan, acct))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reply_off_the_wire_keeps_its_call_counts_and_refuses_impossible_ones() {
        let ok = pb::PlanResponse { backend: "embedded".into(), llm_invocations: 3, summary_invocations: 2, ..Default::default() };
        let (_, acct) = plan_from_wire(ok.clone()).unwrap();
        assert_eq!((acct.llm_invocations, acct.summary_invocations), (3, 2));
        let bad = pb::PlanResponse { summary_invocations: 4, ..ok };
        let e = plan_from_wire(bad).unwrap_err().to_string();
        assert!(e.contains("summary_invocations"), "{e}");
    }
}
