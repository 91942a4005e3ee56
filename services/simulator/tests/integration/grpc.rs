//! The simulator over real loopback gRPC behaves like the in-process one: same
//! observations, per-client sessions, INVALID_ARGUMENT naming the field for bad input,
//! health and reflection served, graceful shutdown.

use std::sync::Arc;

use domain::{Action, Category, ObserveOptions, Pose, ServiceError, Simulator};
use proto::sim as pb;
use sim::grpc::{serve, SimulatorClient};
use sim::SimulatorService;
use tokio::sync::oneshot;

struct Server {
    addr: std::net::SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<()>,
    service: Arc<SimulatorService>,
}

async fn start() -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let service = Arc::new(SimulatorService::default());
    let (tx, rx) = oneshot::channel();
    let svc = service.clone();
    let handle = tokio::spawn(async move {
        serve(listener, svc, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    Server { addr, stop: Some(tx), handle, service }
}

impl Server {
    async fn shutdown(mut self) {
        self.stop.take().unwrap().send(()).unwrap();
        self.handle.await.unwrap();
    }
}

fn start_pose(service: &SimulatorService, scene: &str) -> Pose {
    let s = service.scenes_store().get(scene).unwrap();
    s.world.grid.pose(sim::State { cell: (s.world.grid.cells.len() / 3) as u32, yaw: 1, pitch: 1 })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_episode_matches_the_in_process_one() {
    let server = start().await;
    let client = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let local = SimulatorService::default();
    let pose = start_pose(&local, "FloorPlan27");
    let (r, l) = (client.open("FloorPlan27", pose).await.unwrap(), local.open("FloorPlan27", pose).await.unwrap());
    for a in [Action::MoveAhead, Action::RotateRight, Action::MoveAhead, Action::LookDown, Action::MoveAhead] {
        assert_eq!(client.step(r, a).await.unwrap(), local.step(l, a).await.unwrap());
    }
    let opts = ObserveOptions { resolution: 32, frame: true };
    let (ro, lo) = (client.observe(r, opts).await.unwrap(), local.observe(l, opts).await.unwrap());
    assert_eq!(ro.pose, lo.pose);
    assert_eq!(*ro.features, *lo.features);
    assert_eq!(ro.frame, lo.frame);
    assert_eq!(client.shortest_path(r, Category::Fridge).await.unwrap(), local.shortest_path(l, Category::Fridge).await.unwrap());
    client.close(r).await.unwrap();
    let scenes = client.scenes().await.unwrap();
    assert_eq!(scenes.len(), 209);
    let apt = scenes.iter().find(|s| s.name == "FloorPlan_Val2_3").unwrap();
    assert!(apt.rooms.len() >= 3 && apt.benchmark == domain::Benchmark::Robothor);
    assert_eq!(scenes, local.scenes().await.unwrap());
    server.shutdown().await;
}

/// A loop that observes every step gets, from the observation each step carries, what
/// the in-process simulator observes; a changed option, a reset and the raw wire agree.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_observing_loop_gets_each_observation_with_its_step() {
    let server = start().await;
    let client = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let local = SimulatorService::default();
    let pose = start_pose(&local, "FloorPlan27");
    let (r, l) = (client.open("FloorPlan27", pose).await.unwrap(), local.open("FloorPlan27", pose).await.unwrap());
    let small = ObserveOptions { resolution: 32, frame: false };
    for (i, a) in [Action::MoveAhead, Action::RotateRight, Action::MoveAhead, Action::RotateLeft, Action::LookDown, Action::MoveAhead].into_iter().enumerate() {
        // Every third step asks for a frame too, so the kept observation (rendered
        // without one) must not be what it gets.
        let opts = if i % 3 == 2 { ObserveOptions { resolution: 48, frame: true } } else { small };
        let (ro, lo) = (client.observe(r, opts).await.unwrap(), local.observe(l, opts).await.unwrap());
        assert_eq!((ro.pose, &*ro.features, &ro.frame), (lo.pose, &*lo.features, &lo.frame), "step {i}");
        assert_eq!(client.step(r, a).await.unwrap(), local.step(l, a).await.unwrap());
    }
    // A reset drops what the last step brought: the pose observed is the reset's.
    client.reset(r, "FloorPlan27", pose).await.unwrap();
    local.reset(l, "FloorPlan27", pose).await.unwrap();
    let (ro, lo) = (client.observe(r, small).await.unwrap(), local.observe(l, small).await.unwrap());
    assert_eq!((ro.pose, &*ro.features), (lo.pose, &*lo.features));
    assert_eq!(ro.pose, pose);

    // On the wire: a step asked to observe returns what Observe returns after it.
    let mut raw = pb::simulator_client::SimulatorClient::connect(format!("http://{}", server.addr)).await.unwrap();
    let id = raw.open_session(pb::OpenSessionRequest { scene: "FloorPlan27".into(), pose: Some(sim::grpc::pose_to_wire(pose)) }).await.unwrap().into_inner().session_id;
    let observe = Some(pb::ObserveOptions { resolution: 32, include_frame: false });
    let stepped = raw.step(pb::StepRequest { session_id: id, action: pb::Action::MoveAhead as i32, observe }).await.unwrap().into_inner();
    let carried = stepped.observation.expect("the step's observation");
    let asked = raw.observe(pb::ObserveRequest { session_id: id, resolution: 32, include_frame: false }).await.unwrap().into_inner();
    assert_eq!(carried, asked);
    assert_eq!(carried.pose, stepped.pose);
    // Not asked for, none comes back.
    let plain = raw.step(pb::StepRequest { session_id: id, action: pb::Action::RotateLeft as i32, observe: None }).await.unwrap().into_inner();
    assert!(plain.observation.is_none());
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_clients_have_independent_sessions() {
    let server = start().await;
    let pose = start_pose(&server.service, "FloorPlan210");
    let a = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let b = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let (sa, sb) = (a.open("FloorPlan210", pose).await.unwrap(), b.open("FloorPlan210", pose).await.unwrap());
    assert_ne!(sa, sb);
    let (ra, rb) = tokio::join!(
        async {
            for _ in 0..4 {
                a.step(sa, Action::RotateLeft).await.unwrap();
            }
            a.observe(sa, ObserveOptions::default()).await.unwrap().pose
        },
        async { b.observe(sb, ObserveOptions::default()).await.unwrap().pose }
    );
    assert_eq!(ra.yaw, (pose.yaw + 360 - 180) % 360);
    assert_eq!(rb, pose, "b's session is untouched by a's actions");
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_requests_get_invalid_argument_naming_the_field() {
    let server = start().await;
    let mut raw = pb::simulator_client::SimulatorClient::connect(format!("http://{}", server.addr)).await.unwrap();
    let nan = pb::OpenSessionRequest { scene: "FloorPlan1".into(), pose: Some(pb::Pose { x: f32::NAN, z: 1.0, yaw: 0, pitch: 0 }) };
    let e = raw.open_session(nan).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("`pose.x`"), "{}", e.message());

    let e = raw.open_session(pb::OpenSessionRequest { scene: "FloorPlan1".into(), pose: None }).await.unwrap_err();
    assert!(e.code() == tonic::Code::InvalidArgument && e.message().contains("`pose`"), "{}", e.message());

    let e = raw.open_session(pb::OpenSessionRequest { scene: "Atlantis".into(), pose: Some(pb::Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 }) }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);

    let pose = start_pose(&server.service, "FloorPlan1");
    let id = raw.open_session(pb::OpenSessionRequest { scene: "FloorPlan1".into(), pose: Some(pb::Pose { x: pose.x, z: pose.z, yaw: 0, pitch: 0 }) }).await.unwrap().into_inner().session_id;
    for bad in [0, 42, -1] {
        let e = raw.step(pb::StepRequest { session_id: id, action: bad, observe: None }).await.unwrap_err();
        assert!(e.code() == tonic::Code::InvalidArgument && e.message().contains("`action`"), "{}", e.message());
    }
    let e = raw.shortest_path(pb::ShortestPathRequest { session_id: id, target: "Unicorn".into() }).await.unwrap_err();
    assert!(e.code() == tonic::Code::InvalidArgument && e.message().contains("`target`"));
    // An oversized request is refused without reaching the service.
    let huge = pb::ShortestPathRequest { session_id: id, target: "x".repeat(200_000) };
    assert_eq!(raw.shortest_path(huge).await.unwrap_err().code(), tonic::Code::OutOfRange);

    // Errors map back into the domain on the typed client.
    let client = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let e = client.open("FloorPlan1", Pose { x: 0.3, z: 1.0, yaw: 0, pitch: 0 }).await.unwrap_err();
    assert!(matches!(e, ServiceError::InvalidArgument { ref field, .. } if field == "pose.x"), "{e:?}");
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_are_served() {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    use tonic_reflection::pb::v1::{server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest, server_reflection_response::MessageResponse, ServerReflectionRequest};

    let server = start().await;
    let url = format!("http://{}", server.addr);
    let channel = tonic::transport::Endpoint::from_shared(url).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    let status = health.check(HealthCheckRequest { service: "sagenav.sim.v1.Simulator".into() }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);

    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut stream = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let resp = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else { panic!("unexpected reflection reply") };
    assert!(list.service.iter().any(|s| s.name == "sagenav.sim.v1.Simulator"), "{:?}", list.service);
    server.shutdown().await;
}

/// A log sink the test can read back.
#[derive(Clone, Default)]
struct Captured(Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The caller's trace id reaches the server: its log lines for the call carry it.
/// (A current-thread runtime, so that the server's tasks log through this thread's
/// subscriber.)
#[tokio::test(flavor = "current_thread")]
async fn the_callers_trace_id_is_in_the_servers_log_lines() {
    let sink = Captured::default();
    let writer = sink.clone();
    let subscriber = tracing_subscriber::fmt().with_writer(move || writer.clone()).with_ansi(false).finish();
    let _default = tracing::subscriber::set_default(subscriber);
    let server = start().await;
    let client = SimulatorClient::connect_addr(server.addr).await.unwrap();
    let pose = start_pose(&server.service, "FloorPlan1");
    let traced = {
        let _t = domain::trace::enter(Some("ep-4242".into()));
        let s = client.open("FloorPlan1", pose).await.unwrap();
        client.close(s).await.unwrap();
        s
    };
    let untraced = client.open("FloorPlan1", pose).await.unwrap();
    server.shutdown().await;
    let logs = String::from_utf8(sink.0.lock().unwrap().clone()).unwrap();
    let line = |all: &[&str]| logs.lines().find(|l| all.iter().all(|n| l.contains(n))).unwrap_or_else(|| panic!("no line with {all:?} in:\n{logs}")).to_string();
    let opened = line(&["session opened", &format!("session={traced} ")]);
    assert!(opened.contains("trace_id=ep-4242") && opened.contains("OpenSession"), "{opened}");
    let closed = line(&["session closed", &format!("session={traced}")]);
    assert!(closed.contains("trace_id=ep-4242") && closed.contains("CloseSession"), "{closed}");
    let other = line(&["session opened", &format!("session={untraced} ")]);
    assert!(other.contains("trace_id=-"), "a call without a trace id says so: {other}");
}

/// The `grpc-timeout` header bounds only the wait for a response's headers. A cut
/// after them must still end the call at its deadline, with an error naming the
/// simulator, rather than leave its body awaited for good (an episode on a replica cut
/// off from the network would hang).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_cut_mid_response_ends_the_call_at_its_deadline() {
    let server = start().await;
    let proxy = sim::fault::cut_after_response_headers(server.addr).await.unwrap();
    let client = SimulatorClient::connect(&format!("http://{proxy}"), std::time::Duration::from_millis(500)).await.unwrap();
    let out = tokio::time::timeout(std::time::Duration::from_secs(30), client.scenes())
        .await
        .expect("the call still waits for its body 30 s after its 0.5 s deadline");
    let e = out.unwrap_err();
    assert!(matches!(e, ServiceError::DeadlineExceeded(_)), "{e}");
    assert!(e.to_string().contains(&format!("simulator at http://{proxy}")), "{e}");
    // The server itself is unaffected: a direct client still gets the scenes.
    let direct = SimulatorClient::connect_addr(server.addr).await.unwrap();
    assert!(!direct.scenes().await.unwrap().is_empty());
}
