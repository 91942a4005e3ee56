//! The planning loop off the control loop: in evaluation a plan asked for at step t is
//! used from step t + k exactly; with a worker, a slow or dead planner changes plans,
//! never whether or when the loop steps.

use std::sync::Arc;
use std::time::Duration;

use domain::{Benchmark, Split};
use orchestrator::planning::{Down, Slow};
use orchestrator::{evaluate, load_episodes, stratified_subset, PlanSource, PlanWorker, SageNavAgent, Timing, Trace, Trigger, DEFAULT_SEED};
use sim::SimulatorService;

use crate::eval::options;

struct Setup {
    sim: SimulatorService,
    enc: Arc<dyn scenegraph::Embedder>,
    planner: Arc<planner::Planner>,
    net: Arc<policy::Policy>,
}

fn setup() -> Setup {
    let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
    let cfg = crate::small_policy(enc.dim());
    let net = Arc::new(policy::fresh(cfg, &candle::Device::Cpu, 0).unwrap().0);
    Setup { sim: SimulatorService::default(), enc, planner, net }
}

async fn run(s: &Setup, timing: Timing, n: usize) -> (Vec<u32>, Vec<Trace>) {
    let (metrics, traces) = run_metrics(s, timing, n).await;
    (metrics.iter().map(|m| m.steps).collect(), traces)
}

async fn run_metrics(s: &Setup, timing: Timing, n: usize) -> (Vec<orchestrator::EpisodeMetrics>, Vec<Trace>) {
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), n);
    let mut agent = SageNavAgent::new(s.net.clone(), s.enc.clone(), s.planner.clone(), timing, Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED);
    let r = evaluate(&s.sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    assert_eq!(r.metrics.len(), n, "every episode finished");
    (r.metrics, r.traces.into_iter().map(Option::unwrap).collect())
}

#[tokio::test]
async fn a_plan_asked_for_at_step_t_is_used_from_step_t_plus_k() {
    let s = setup();
    const K: u32 = 3;
    let (steps, traces) = run(&s, Timing::Steps(K), 3).await;
    assert!(steps.iter().any(|&n| n > K + 1), "some episode outlives the first plan's latency: {steps:?}");
    for (n, t) in steps.iter().zip(&traces) {
        assert_eq!(t.step_plans.len(), *n as usize, "one entry per step");
        assert_eq!((t.plans[0].trigger, t.plans[0].requested_at), (Trigger::Start, 0));
        for p in &t.plans {
            assert!(p.error.is_none(), "the heuristic planner does not fail");
            if let Some(at) = p.applied_at {
                assert_eq!(at, p.requested_at + K, "plan {} used k steps after it was asked for", p.id);
                assert_eq!(t.step_plans[at as usize], Some(p.id), "step {at} uses plan {}", p.id);
            }
        }
        // Until the first plan lands the policy steps on the target alone.
        assert!(t.step_plans.iter().take(K as usize).all(Option::is_none));
        // One plan in flight at a time.
        for w in t.plans.windows(2) {
            assert!(w[1].requested_at >= w[0].applied_at.unwrap_or(u32::MAX), "plan {} asked for before plan {} landed", w[1].id, w[0].id);
        }
    }
    let again = run(&s, Timing::Steps(K), 3).await;
    let strip = |ts: &[Trace]| -> Vec<(Vec<Option<u32>>, Vec<(u32, Option<u32>, usize)>)> {
        ts.iter().map(|t| (t.step_plans.clone(), t.plans.iter().map(|p| (p.requested_at, p.applied_at, p.waypoints)).collect())).collect()
    };
    assert_eq!(strip(&traces), strip(&again.1), "same inputs, same plans at the same steps");
    assert_eq!(steps, again.0);
}

#[tokio::test]
async fn a_dead_planner_changes_plans_not_the_loop() {
    let s = setup();
    let (steps, traces) = run(&s, Timing::Async(PlanWorker::spawn(Arc::new(Down))), 3).await;
    let (normal, _) = run(&s, Timing::Steps(0), 3).await;
    assert_eq!(steps.len(), normal.len());
    for t in &traces {
        assert!(t.step_plans.iter().all(Option::is_none), "no plan ever arrived, so no step used one");
        assert!(t.plans.iter().all(|p| p.applied_at.is_none() && p.error.as_deref().is_some_and(|e| e.contains("down"))), "{:?}", t.plans);
    }
    // Without waypoints the loop keeps asking, once per deadlock window, not every step.
    for (n, t) in steps.iter().zip(&traces) {
        let most = 1 + (*n).saturating_sub(1) as usize / orchestrator::navigator::DEADLOCK_STEPS as usize;
        assert!(t.plans.len() <= most + 1, "{} requests in {n} steps", t.plans.len());
    }
}

#[tokio::test]
async fn a_slow_planner_is_not_waited_for() {
    let s = setup();
    let slow: Arc<dyn PlanSource> = Arc::new(Slow(s.planner.clone(), Duration::from_millis(1500)));
    let (_, traces) = run(&s, Timing::Async(PlanWorker::spawn(slow)), 2).await;
    for t in &traces {
        assert_eq!(t.step_plans.first(), Some(&None), "step 0 went on without its plan");
        for p in t.plans.iter().filter(|p| p.applied_at.is_some()) {
            assert!(p.applied_at > Some(p.requested_at), "a 1.5 s plan cannot land on the step that asked for it");
            assert!(p.latency_ms >= 0.0 && p.error.is_none());
        }
    }
}

/// An episode's first observation is made when the agent is begun, before the first
/// step, and that step uses it: every step observes once, none twice.
#[tokio::test]
async fn the_first_observation_is_made_before_the_first_step_and_used_by_it() {
    use orchestrator::Agent;
    let s = setup();
    let lookups = |sim: &SimulatorService| {
        let c = sim.cache_stats();
        c.hits + c.misses
    };
    let ep = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 1).remove(0);
    let mut agent = SageNavAgent::new(s.net.clone(), s.enc.clone(), s.planner.clone(), Timing::Steps(0), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED);
    agent.reset(&ep);
    let mut task = orchestrator::Task::start(&s.sim, ep.clone()).await.unwrap();
    let before = lookups(&s.sim);
    agent.begin(&s.sim, task.session(), &ep).await.unwrap();
    assert_eq!(lookups(&s.sim), before + 1, "begin observes once");
    let action = agent.act(&s.sim, task.session(), &ep).await.unwrap();
    assert_eq!(lookups(&s.sim), before + 1, "the first step used begin's observation");
    task.step(action).await.unwrap();
    if !task.is_over() {
        agent.act(&s.sim, task.session(), &ep).await.unwrap();
        assert_eq!(lookups(&s.sim), before + 2, "the second step observes for itself");
    }
    // Through evaluate: one observation per step, and a setup time per episode.
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 3);
    let before = lookups(&s.sim);
    let r = evaluate(&s.sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    let steps: u32 = r.metrics.iter().map(|m| m.steps).sum();
    assert_eq!(lookups(&s.sim) - before, steps as u64);
    assert_eq!((r.setup_ms.len(), r.step_latency_ms.len()), (3, steps as usize));
}

/// One code path, two transports: the agent with the simulator, the scene graph (and
/// perception), the planner and the policy each behind a loopback gRPC server ends every
/// episode exactly as in process, and leaves no graph behind on the server.
#[tokio::test(flavor = "multi_thread", worker_threads = 3)]
async fn over_grpc_the_agent_acts_exactly_as_in_process() {
    use orchestrator::remote::{GraphServer, RemotePlanner, RemotePolicy};
    let s = setup();
    let (local_metrics, local) = run_metrics(&s, Timing::Steps(2), 2).await;
    let bind = || async { tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap() };
    let (ls, lp, lq, lg) = (bind().await, bind().await, bind().await, bind().await);
    let [sim_addr, planner_addr, policy_addr, graph_addr] = [&ls, &lp, &lq, &lg].map(|l| format!("http://{}", l.local_addr().unwrap()));
    tokio::spawn(sim::grpc::serve(ls, Arc::new(SimulatorService::default()), std::future::pending()));
    let graphs = Arc::new(scenegraph::GraphService::new(s.enc.clone(), scenegraph::GraphConfig::default()));
    tokio::spawn(scenegraph::grpc::serve(lg, graphs.clone(), scenegraph::GraphConfig::default().min_observations, std::future::pending()));
    tokio::spawn(planner::grpc::serve(lp, s.planner.clone(), std::future::pending()));
    tokio::spawn(policy::grpc::serve(lq, policy::grpc::PolicyGrpc::new(s.net.clone(), String::new(), Duration::from_secs(600)), std::future::pending()));
    let remote_sim = sim::grpc::SimulatorClient::connect(&sim_addr, Duration::from_secs(30)).await.unwrap();
    let remote_planner: Arc<dyn PlanSource> = Arc::new(RemotePlanner::connect(&planner_addr, Duration::from_secs(30)).unwrap());
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 2);
    let mut agent = SageNavAgent::with_policy(
        orchestrator::PolicyHandle::Remote(RemotePolicy::new(&policy_addr, Duration::from_secs(30))),
        s.enc.clone(),
        remote_planner,
        Timing::Steps(2),
        Default::default(),
        scenegraph::NoiseConfig::default_level(),
        false,
        DEFAULT_SEED,
    )
    .with_graph_server(GraphServer::new(&graph_addr, Duration::from_secs(30)));
    let r = evaluate(&remote_sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    assert_eq!(r.metrics, local_metrics, "the same episodes: steps, path, distance to success");
    assert!(graphs.with_graph(1, |g| g.nodes().count()).is_err() && graphs.with_graph(2, |g| g.nodes().count()).is_err(), "each episode's graph is dropped when it ends");
    assert_eq!(graphs.create(scenegraph::NoiseConfig::off(), 0), 3, "the server made one graph per episode, so the agent built them there");
    let remote: Vec<Trace> = r.traces.into_iter().map(Option::unwrap).collect();
    for (a, b) in local.iter().zip(&remote) {
        assert_eq!(a.step_plans, b.step_plans);
        let waypoints = |t: &Trace| t.plans.iter().map(|p| (p.requested_at, p.applied_at, p.planned.clone())).collect::<Vec<_>>();
        assert_eq!(waypoints(a), waypoints(b), "the remote planner planned the same waypoints");
    }
}

/// A scene-graph server that leaves out every object's vector, named known or not.
struct Forgetful(scenegraph::grpc::SceneGraphGrpc);

#[tonic::async_trait]
impl proto::scenegraph::scene_graph_server::SceneGraph for Forgetful {
    async fn create_graph(&self, r: tonic::Request<proto::scenegraph::CreateGraphRequest>) -> Result<tonic::Response<proto::scenegraph::CreateGraphResponse>, tonic::Status> {
        self.0.create_graph(r).await
    }
    async fn integrate(&self, r: tonic::Request<proto::scenegraph::IntegrateRequest>) -> Result<tonic::Response<proto::scenegraph::IntegrateResponse>, tonic::Status> {
        let mut reply = self.0.integrate(r).await?;
        for n in reply.get_mut().subgraph.iter_mut().flat_map(|s| s.nodes.iter_mut()).filter_map(|s| s.node.as_mut()) {
            if n.category_embedding {
                n.embedding.clear();
            }
        }
        Ok(reply)
    }
    async fn subgraph(&self, r: tonic::Request<proto::scenegraph::SubgraphRequest>) -> Result<tonic::Response<proto::scenegraph::SubgraphResponse>, tonic::Status> {
        self.0.subgraph(r).await
    }
    async fn snapshot(&self, r: tonic::Request<proto::scenegraph::SnapshotRequest>) -> Result<tonic::Response<proto::scenegraph::SnapshotResponse>, tonic::Status> {
        self.0.snapshot(r).await
    }
    async fn set_summary(&self, r: tonic::Request<proto::scenegraph::SetSummaryRequest>) -> Result<tonic::Response<proto::scenegraph::SetSummaryResponse>, tonic::Status> {
        self.0.set_summary(r).await
    }
    async fn drop_graph(&self, r: tonic::Request<proto::scenegraph::DropGraphRequest>) -> Result<tonic::Response<proto::scenegraph::DropGraphResponse>, tonic::Status> {
        self.0.drop_graph(r).await
    }
}

/// A reply that leaves out an object's vector the client was never sent is an error
/// naming the node, not a node without an embedding.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_subgraph_without_a_vector_the_client_never_had_is_an_error_naming_the_node() {
    use proto::scenegraph::scene_graph_server::SceneGraphServer;
    let s = setup();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let graphs = Arc::new(scenegraph::GraphService::new(s.enc.clone(), scenegraph::GraphConfig::default()));
    let service = Forgetful(scenegraph::grpc::SceneGraphGrpc::new(graphs, scenegraph::GraphConfig::default().min_observations));
    tokio::spawn(tonic::transport::Server::builder().add_service(SceneGraphServer::new(service)).serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)));
    let mut graph = orchestrator::remote::GraphServer::new(&addr, Duration::from_secs(30)).create(&scenegraph::NoiseConfig::off(), 0).await.unwrap();
    let scene = s.sim.scenes_store().get("FloorPlan26").unwrap();
    let state = sim::State { cell: 0, yaw: 0, pitch: 1 };
    let (features, _) = s.sim.observe_state(&scene, state, domain::ObserveOptions { resolution: 64, frame: false }).unwrap();
    let pose = scene.world.grid.pose(state);
    // The objects are confirmed, and in the subgraph, from their second sighting on.
    let mut error = None;
    for _ in 0..3 {
        match graph.step(&features, &pose, "Toaster").await {
            Ok(sub) => assert!(sub.nodes.iter().all(|n| n.node.level != scenegraph::Level::Object), "an object reached the client without its vector"),
            Err(e) => {
                error = Some(e.to_string());
                break;
            }
        }
    }
    let error = error.expect("the objects' replies were refused");
    assert!(error.contains("subgraph.nodes[") && error.contains("node.embedding") && error.contains("never brought"), "{error}");
}

/// A job for Toaster over an empty graph.
/// The policy's, the scene graph's and the planner's clients, like the simulator's, end
/// a call at its deadline when the connection is cut after the response's headers
/// (`sim::fault`), naming the server; they do not wait for the body for good.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_call_cut_mid_response_ends_at_its_deadline() {
    use orchestrator::remote::{GraphServer, RemotePlanner, RemotePolicy};
    let s = setup();
    let bind = || async { tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap() };
    let (lq, lg) = (bind().await, bind().await);
    let (policy_at, graph_at) = (lq.local_addr().unwrap(), lg.local_addr().unwrap());
    tokio::spawn(policy::grpc::serve(lq, policy::grpc::PolicyGrpc::new(s.net.clone(), String::new(), Duration::from_secs(600)), std::future::pending()));
    let graphs = Arc::new(scenegraph::GraphService::new(s.enc.clone(), scenegraph::GraphConfig::default()));
    tokio::spawn(scenegraph::grpc::serve(lg, graphs, scenegraph::GraphConfig::default().min_observations, std::future::pending()));
    let deadline = Duration::from_millis(500);
    let guard = Duration::from_secs(30);
    let named = |e: domain::ServiceError, server: &str| {
        assert!(matches!(e, domain::ServiceError::DeadlineExceeded(_)) && e.to_string().contains(server), "{e}");
    };
    let cut = sim::fault::cut_after_response_headers(policy_at).await.unwrap();
    let mut p = RemotePolicy::new(&format!("http://{cut}"), deadline);
    let e = tokio::time::timeout(guard, p.info()).await.expect("the policy call outlived its deadline by 30 s").unwrap_err();
    named(e, &format!("policy at http://{cut}"));
    let cut = sim::fault::cut_after_response_headers(graph_at).await.unwrap();
    let mut g = GraphServer::new(&format!("http://{cut}"), deadline);
    let e = tokio::time::timeout(guard, g.create(&scenegraph::NoiseConfig::default_level(), 1)).await.expect("the graph call outlived its deadline by 30 s").err().expect("no graph through a cut connection");
    named(e, &format!("scene graph at http://{cut}"));
    // Uncut, both answer.
    assert!(RemotePolicy::new(&format!("http://{policy_at}"), deadline).info().await.is_ok());
    assert!(GraphServer::new(&format!("http://{graph_at}"), deadline).create(&scenegraph::NoiseConfig::default_level(), 1).await.is_ok());
    // The planner's client blocks on a runtime of its own: the same, off the test's thread.
    let lp = bind().await;
    let planner_at = lp.local_addr().unwrap();
    tokio::spawn(planner::grpc::serve(lp, s.planner.clone(), std::future::pending()));
    let plan_through = |addr: std::net::SocketAddr| {
        tokio::task::spawn_blocking(move || empty_job().run(&RemotePlanner::connect(&format!("http://{addr}"), deadline).unwrap()).map(|_| ()))
    };
    assert!(plan_through(planner_at).await.unwrap().is_ok(), "an empty graph's plan, uncut");
    let cut = sim::fault::cut_after_response_headers(planner_at).await.unwrap();
    let e = tokio::time::timeout(guard, plan_through(cut)).await.expect("the plan call outlived its deadline by 30 s").unwrap().unwrap_err();
    named(e, &format!("planner at http://{cut}"));
}

fn empty_job() -> orchestrator::planning::PlanJob {
    orchestrator::planning::PlanJob {
        target: domain::Category::Toaster,
        target_embedding: Arc::from(vec![0.0f32; 4]),
        subgraph: scenegraph::Subgraph { instruction: "Toaster".into(), revision: 0, nodes: vec![], edges: vec![] },
        agent: [0.0; 3],
        visited: Default::default(),
    }
}

/// A planner that counts its calls and fails each after 200 ms.
struct Counting(Arc<std::sync::atomic::AtomicUsize>);

impl PlanSource for Counting {
    fn plan(&self, _req: &planner::PlanRequest<'_>) -> Result<(planner::Plan, planner::Accounting), domain::ServiceError> {
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(200));
        Err(domain::ServiceError::Unavailable("counted".into()))
    }
}

/// A request nobody waits for any more is not computed: a slow planner's queue drains
/// without spending the cores on finished episodes.
#[test]
fn a_withdrawn_request_is_skipped() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let calls = Arc::new(AtomicUsize::new(0));
    let worker = PlanWorker::spawn(Arc::new(Counting(calls.clone())));
    let kept = worker.submit(empty_job());
    for _ in 0..5 {
        drop(worker.submit(empty_job())); // withdrawn at once
    }
    let last = worker.submit(empty_job());
    assert!(kept.rx.recv_timeout(Duration::from_secs(5)).unwrap().is_err());
    assert!(last.rx.recv_timeout(Duration::from_secs(5)).unwrap().is_err(), "the last request, still wanted, is answered");
    assert_eq!(calls.load(Ordering::SeqCst), 2, "only the two wanted requests ran");
}

#[test]
fn idle_returns_once_the_queue_before_it_is_done() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let calls = Arc::new(AtomicUsize::new(0));
    let worker = PlanWorker::spawn(Arc::new(Counting(calls.clone())));
    let tickets: Vec<_> = (0..3).map(|_| worker.submit(empty_job())).collect();
    worker.idle();
    assert_eq!(calls.load(Ordering::SeqCst), 3, "every job queued before idle() has started");
    for t in &tickets {
        assert!(t.rx.try_recv().is_ok(), "each answer is already there: idle() waited for it");
    }
}

/// A planner that fails its first `n` plans, then works; it counts its calls.
struct Flaky {
    inner: Arc<planner::Planner>,
    fail_first: usize,
    calls: std::sync::atomic::AtomicUsize,
}

impl PlanSource for Flaky {
    fn plan(&self, req: &planner::PlanRequest<'_>) -> Result<(planner::Plan, planner::Accounting), domain::ServiceError> {
        let k = self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if k < self.fail_first {
            return Err(domain::ServiceError::Unavailable("planner at grpc://planner:50053: connection refused".into()));
        }
        let (mut p, a) = PlanSource::plan(self.inner.as_ref(), req)?;
        p.backend = "remote".into();
        Ok((p, a))
    }
}

#[tokio::test]
async fn a_failed_planner_service_is_stood_in_for_by_the_fallback_and_held_off() {
    let s = setup();
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 2);
    let plans_with = |hold: Duration| {
        let flaky = Arc::new(Flaky { inner: s.planner.clone(), fail_first: 1, calls: Default::default() });
        let source: Arc<dyn PlanSource> = Arc::new(orchestrator::planning::Fallback::new(flaky.clone(), s.planner.clone()).hold(hold));
        let mut agent = SageNavAgent::new(s.net.clone(), s.enc.clone(), source, Timing::Steps(0), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED);
        let eps = eps.clone();
        let sim = &s.sim;
        async move {
            let r = evaluate(sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
            let plans: Vec<orchestrator::PlanRecord> = r.traces.into_iter().flatten().flat_map(|t| t.plans).collect();
            (plans, flaky.calls.load(std::sync::atomic::Ordering::SeqCst))
        }
    };
    // Held off for longer than the run: the first plan failed over, the service is not
    // asked again, and every plan is the fallback's.
    let (plans, calls) = plans_with(Duration::from_secs(3600)).await;
    assert!(plans.len() > 1, "{} plans", plans.len());
    assert!(plans.iter().all(|p| p.error.is_none()), "a fallback plan is a plan, not a failure");
    assert!(plans.iter().all(|p| p.backend == "heuristic-fallback"), "{:?}", plans.iter().map(|p| &p.backend).collect::<Vec<_>>());
    assert_eq!(calls, 1, "held off after its failure");
    // Without a hold the service is asked again at the next plan, and its plans are used.
    let (plans, calls) = plans_with(Duration::ZERO).await;
    assert_eq!(plans[0].backend, "heuristic-fallback");
    assert!(plans[1..].iter().all(|p| p.backend == "remote"), "the service's plans resume: {:?}", plans.iter().map(|p| &p.backend).collect::<Vec<_>>());
    assert_eq!(calls, plans.len(), "asked once per plan");
}

/// A planner whose every plan makes one (reported) LLM call; it counts them.
struct Billed {
    inner: Arc<planner::Planner>,
    calls: std::sync::atomic::AtomicU32,
}

impl PlanSource for Billed {
    fn plan(&self, req: &planner::PlanRequest<'_>) -> Result<(planner::Plan, planner::Accounting), domain::ServiceError> {
        self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let (p, mut a) = PlanSource::plan(self.inner.as_ref(), req)?;
        a.llm_invocations = 1;
        Ok((p, a))
    }
}

/// In evaluation a plan's calls are made when it is asked for, so they are counted
/// then: a plan the episode ends before using still has its calls on record.
#[tokio::test]
async fn every_call_a_plan_made_is_counted_even_if_the_plan_is_never_used() {
    let s = setup();
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 3);
    for k in [2, 10_000] {
        let billed = Arc::new(Billed { inner: s.planner.clone(), calls: Default::default() });
        let mut agent = SageNavAgent::new(s.net.clone(), s.enc.clone(), billed.clone(), Timing::Steps(k), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED);
        let r = evaluate(&s.sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
        let plans: Vec<_> = r.traces.iter().flatten().flat_map(|t| &t.plans).collect();
        let recorded: u32 = plans.iter().map(|p| p.llm_invocations).sum();
        assert_eq!(recorded, billed.calls.load(std::sync::atomic::Ordering::SeqCst), "k = {k}");
        if k == 10_000 {
            assert!(!plans.is_empty() && plans.iter().all(|p| p.applied_at.is_none()), "no plan arrives");
            assert!(recorded > 0);
        }
    }
}

/// A planner whose first plan comes back with no waypoint; its later plans are the
/// real planner's.
struct EmptyFirst {
    inner: Arc<planner::Planner>,
    calls: std::sync::atomic::AtomicU32,
}

impl PlanSource for EmptyFirst {
    fn plan(&self, req: &planner::PlanRequest<'_>) -> Result<(planner::Plan, planner::Accounting), domain::ServiceError> {
        let (mut p, a) = PlanSource::plan(self.inner.as_ref(), req)?;
        if self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst) == 0 {
            p.waypoints.clear();
            p.regions.clear();
        }
        Ok((p, a))
    }
}

/// An empty plan is asked again once the graph holds a new place, not a deadlock window
/// later; a plan with waypoints never triggers that.
#[tokio::test]
async fn an_empty_plan_is_asked_again_when_the_graph_gains_a_place() {
    let s = setup();
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 3);
    const K: u32 = 2;
    let mut early = 0;
    for ep in &eps {
        let source = Arc::new(EmptyFirst { inner: s.planner.clone(), calls: Default::default() });
        let mut agent = SageNavAgent::new(s.net.clone(), s.enc.clone(), source, Timing::Steps(K), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED);
        let r = evaluate(&s.sim, &mut agent, std::slice::from_ref(ep), options(Benchmark::Ithor), |_, _| {}).await.unwrap();
        let plans = &r.traces[0].as_ref().unwrap().plans;
        assert_eq!((plans[0].trigger, plans[0].waypoints, plans[0].applied_at), (Trigger::Start, 0, Some(K)), "{:?}", plans[0]);
        for (before, p) in plans.iter().zip(&plans[1..]).filter(|(_, p)| p.trigger == Trigger::Grown) {
            assert_eq!(before.waypoints, 0, "only an empty plan is asked again on a new place: {before:?} then {p:?}");
            assert!(before.applied_at.is_some_and(|at| at <= p.requested_at), "{before:?} then {p:?}");
        }
        if plans.get(1).is_some_and(|p| p.trigger == Trigger::Grown && p.requested_at < orchestrator::navigator::DEADLOCK_STEPS) {
            early += 1;
        }
    }
    assert!(early > 0, "some episode re-planned on a new place before a deadlock window");
}

/// A target the graph gains is planned for at once, not when the current waypoint is
/// reached: the plan asked then heads to it. Driven by the shipped iTHOR checkpoint,
/// whose episodes walk between waypoints long enough to see targets on the way.
#[tokio::test]
async fn a_newly_seen_target_is_planned_for_at_once() {
    let s = setup();
    let net = crate::shipped_ithor_policy();
    let eps = stratified_subset(&load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 20);
    let mut agent = SageNavAgent::new(net, s.enc.clone(), s.planner.clone(), Timing::Steps(2), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED)
        .with_stop_gate(policy::StopGate::REACH)
        .with_blocked_memory(true)
        .with_held_turns(true);
    let r = evaluate(&s.sim, &mut agent, &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    let mut sighted = 0;
    for (ep, t) in eps.iter().zip(&r.traces) {
        let plans = &t.as_ref().unwrap().plans;
        for p in plans.iter().filter(|p| p.trigger == Trigger::Sighted) {
            sighted += 1;
            if p.applied_at.is_some() {
                assert_eq!(p.planned.first().map(|w| w.0.as_str()), Some(ep.target.name()), "a plan asked on a sighting heads to the target: {p:?}");
            }
        }
    }
    assert!(sighted > 0, "some episode re-planned on a sighting");
}

/// A planner that names one place in every plan, as each replan names a waypoint that
/// lies behind a wall.
struct Pinned {
    inner: Arc<planner::Planner>,
    at: [f32; 3],
}

impl PlanSource for Pinned {
    fn plan(&self, req: &planner::PlanRequest<'_>) -> Result<(planner::Plan, planner::Accounting), domain::ServiceError> {
        let (mut p, a) = PlanSource::plan(self.inner.as_ref(), req)?;
        p.waypoints = vec![planner::Waypoint { node: None, position: self.at, label: "pinned".into(), is_virtual: true }];
        p.regions = vec![None];
        Ok((p, a))
    }
}

/// An agent that comes no closer to its waypoint for a deadlock window gives that
/// waypoint up, and the plans asked afterwards, which name it again, leave it out;
/// without the give-up it keeps the waypoint for good. The agent stands still, 3 m
/// from the waypoint, so no step brings progress.
#[tokio::test]
async fn a_waypoint_that_brings_no_progress_is_given_up_and_not_planned_again() {
    use domain::Simulator;
    use orchestrator::navigator::{Navigator, DEADLOCK_STEPS};
    let s = setup();
    let ep = load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap().remove(0);
    let session = s.sim.open(&ep.scene, ep.start).await.unwrap();
    let obs = s.sim.observe(session, domain::ObserveOptions { resolution: 64, frame: false }).await.unwrap();
    let at = [obs.pose.x + 3.0, 0.0, obs.pose.z];
    let source = Pinned { inner: s.planner.clone(), at };
    let steps = 4 * DEADLOCK_STEPS as usize;
    for give_up in [false, true] {
        let mut nav = Navigator::new(s.enc.clone(), ep.target, scenegraph::NoiseConfig::off(), 0, Default::default(), Timing::Steps(0)).unwrap().with_waypoint_give_up(give_up);
        let held: Vec<bool> = (0..steps)
            .map(|_| {
                nav.perceive(&source, &obs.features, &obs.pose).unwrap();
                nav.waypoint() == Some(at)
            })
            .collect();
        let plans = nav.history();
        if !give_up {
            assert!(held.iter().all(|&h| h), "without the give-up the waypoint is kept: {held:?}");
            continue;
        }
        // Applied at step 0, its progress measured from step 1: it goes a deadlock window
        // later at the earliest (another trigger, a sighting say, restarts the count).
        let gone = held.iter().position(|&h| !h).expect("the waypoint is given up");
        assert!(gone > DEADLOCK_STEPS as usize && held[gone..].iter().all(|&h| !h), "held, then given up for good: {held:?}");
        let after: Vec<_> = plans.iter().filter(|p| p.requested_at >= gone as u32).collect();
        assert!(after.len() >= 2 && after[0].trigger == Trigger::Deadlock, "{plans:?}");
        for p in after {
            assert_eq!((p.planned.len(), p.waypoints), (1, 0), "a later plan names the waypoint and it is left out: {p:?}");
        }
    }
    s.sim.close(session).await.unwrap();
}

/// Once the target is unseen, the plan's only waypoint has been given up and every
/// frontier of the agent's map is one given up on, the agent has nowhere to head for;
/// with the retry, what was given up is tried again. The agent stands still, 3 m from
/// the waypoint, so nothing it heads for brings progress.
#[tokio::test]
async fn what_was_given_up_is_tried_again_once_nothing_is_left() {
    use domain::Simulator;
    use orchestrator::navigator::{Navigator, DEADLOCK_STEPS};
    let s = setup();
    let nav = |ep: &domain::Episode, retry: bool| Navigator::new(s.enc.clone(), ep.target, scenegraph::NoiseConfig::off(), 0, Default::default(), Timing::Steps(0)).unwrap().with_exploration(true).with_waypoint_give_up(true).with_retry(retry);
    // An episode whose start does not show the target (the frontier is for unseen targets).
    let mut found = None;
    for ep in load_episodes(s.sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap() {
        let session = s.sim.open(&ep.scene, ep.start).await.unwrap();
        let obs = s.sim.observe(session, domain::ObserveOptions { resolution: 64, frame: false }).await.unwrap();
        s.sim.close(session).await.unwrap();
        let at = [obs.pose.x + 3.0, 0.0, obs.pose.z];
        if !nav(&ep, false).perceive(&Pinned { inner: s.planner.clone(), at }, &obs.features, &obs.pose).unwrap().target_seen {
            found = Some((ep, obs, at));
            break;
        }
    }
    let (ep, obs, at) = found.expect("a val episode that starts with the target out of view");
    let source = Pinned { inner: s.planner.clone(), at };
    let steps = 40 * DEADLOCK_STEPS as usize;
    for retry in [false, true] {
        let mut nav = nav(&ep, retry);
        let ways: Vec<Option<[f32; 3]>> = (0..steps)
            .map(|_| {
                nav.perceive(&source, &obs.features, &obs.pose).unwrap();
                nav.waypoint()
            })
            .collect();
        // Each step as 'w' (the waypoint), 'f' (a frontier) or '-' (nowhere), for messages.
        let seen: String = ways.iter().map(|w| if *w == Some(at) { 'w' } else if w.is_some() { 'f' } else { '-' }).collect();
        let given_up = ways.iter().position(|w| *w != Some(at)).expect("the waypoint is given up");
        assert!(ways[given_up..].iter().any(|w| w.is_some()), "a frontier takes over: {seen}");
        if !retry {
            let left = ways.iter().rposition(|w| w.is_some()).unwrap();
            assert!(left + DEADLOCK_STEPS as usize <= steps && ways[given_up..].iter().all(|&w| w != Some(at)), "everything is given up for good, and nothing is left: {seen}");
            continue;
        }
        assert!(ways.iter().all(|w| w.is_some()), "with the retry there is always somewhere to head for: {seen}");
        assert!(ways[given_up..].contains(&Some(at)), "the given-up waypoint is tried again: {seen}");
    }
}
