//! The simulator over gRPC: a server that validates, converts and calls
//! [`SimulatorService`], and a client that implements the same [`Simulator`] trait, so
//! the episode runner has one code path for both transports.

use std::net::SocketAddr;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use async_trait::async_trait;
use domain::{
    Action, Benchmark, Category, CellStats, Detection, Features, Frame, Observation, ObserveOptions, PathInfo, Pose,
    Result, RoomType, SceneInfo, ServiceError, SessionId, Simulator, StepResult,
};
use proto::sim as pb;
use proto::sim::simulator_client::SimulatorClient as RawClient;
use proto::sim::simulator_server::{Simulator as SimulatorRpc, SimulatorServer};
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Response, Status};

use crate::service::SimulatorService;

/// Largest request the server decodes (requests are small; this bounds abuse).
pub const MAX_REQUEST_BYTES: usize = 64 * 1024;
/// Largest response the server encodes (a 1024² frame is ≈ 14 MB).
pub const MAX_RESPONSE_BYTES: usize = 32 * 1024 * 1024;
/// Server-side limit on any one call.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(30);

/// Maps every service error onto its gRPC status.
pub fn to_status(e: ServiceError) -> Status {
    match e {
        ServiceError::InvalidArgument { .. } => Status::invalid_argument(e.to_string()),
        ServiceError::NotFound { .. } => Status::not_found(e.to_string()),
        ServiceError::FailedPrecondition(_) => Status::failed_precondition(e.to_string()),
        ServiceError::Unavailable(_) => Status::unavailable(e.to_string()),
        ServiceError::DeadlineExceeded(_) => Status::deadline_exceeded(e.to_string()),
        ServiceError::Internal(m) => {
            tracing::error!(error = %m, "internal error");
            Status::internal("internal error")
        }
    }
}

/// Maps a gRPC status back onto a service error.
pub fn from_status(s: Status) -> ServiceError {
    let msg = s.message().to_string();
    match s.code() {
        Code::InvalidArgument => {
            // The server's message reads "invalid argument `field`: …".
            let field = msg.split('`').nth(1).unwrap_or("request").to_string();
            ServiceError::InvalidArgument { field, message: msg }
        }
        Code::NotFound => ServiceError::NotFound { kind: "resource", name: msg },
        Code::FailedPrecondition => ServiceError::FailedPrecondition(msg),
        Code::Unavailable | Code::Cancelled | Code::Unknown => ServiceError::Unavailable(msg),
        Code::DeadlineExceeded => ServiceError::DeadlineExceeded(msg),
        _ => ServiceError::Internal(format!("{:?}: {msg}", s.code())),
    }
}

/// A client's view of a status, naming the server (`what at addr: …`) when the call
/// failed to reach it or to finish in time: the errors an operator must trace to a
/// replica. Other errors are the server's own answer and stay as they are.
pub fn from_status_at(s: Status, what: &str, addr: &str) -> ServiceError {
    match from_status(s) {
        ServiceError::Unavailable(m) => ServiceError::Unavailable(format!("{what} at {addr}: {m}")),
        ServiceError::DeadlineExceeded(m) => ServiceError::DeadlineExceeded(format!("{what} at {addr}: {m}")),
        other => other,
    }
}

// ------------------------------------------------------------- conversions

pub fn pose_from_wire(p: Option<pb::Pose>, field: &str) -> Result<Pose> {
    let p = p.ok_or_else(|| ServiceError::invalid(field, "missing"))?;
    let yaw = u16::try_from(p.yaw).map_err(|_| ServiceError::invalid(format!("{field}.yaw"), format!("{} is not one of 0, 45, …, 315", p.yaw)))?;
    let pitch = i16::try_from(p.pitch).map_err(|_| ServiceError::invalid(format!("{field}.pitch"), format!("{} is not one of -30, 0, 30, 60", p.pitch)))?;
    let pose = Pose { x: p.x, z: p.z, yaw, pitch };
    pose.validate().map_err(|e| match e {
        ServiceError::InvalidArgument { field: f, message } => ServiceError::InvalidArgument { field: f.replacen("pose", field, 1), message },
        other => other,
    })?;
    Ok(pose)
}

pub fn pose_to_wire(p: Pose) -> pb::Pose {
    pb::Pose { x: p.x, z: p.z, yaw: p.yaw as i32, pitch: p.pitch as i32 }
}

fn action_from_wire(a: i32) -> Result<Action> {
    match pb::Action::try_from(a) {
        Ok(pb::Action::MoveAhead) => Ok(Action::MoveAhead),
        Ok(pb::Action::RotateLeft) => Ok(Action::RotateLeft),
        Ok(pb::Action::RotateRight) => Ok(Action::RotateRight),
        Ok(pb::Action::LookUp) => Ok(Action::LookUp),
        Ok(pb::Action::LookDown) => Ok(Action::LookDown),
        Ok(pb::Action::Done) => Ok(Action::Done),
        Ok(pb::Action::Unspecified) | Err(_) => Err(ServiceError::invalid("action", format!("{a} is not a valid action"))),
    }
}

fn action_to_wire(a: Action) -> pb::Action {
    match a {
        Action::MoveAhead => pb::Action::MoveAhead,
        Action::RotateLeft => pb::Action::RotateLeft,
        Action::RotateRight => pb::Action::RotateRight,
        Action::LookUp => pb::Action::LookUp,
        Action::LookDown => pb::Action::LookDown,
        Action::Done => pb::Action::Done,
    }
}

pub fn features_to_wire(f: &Features) -> pb::Features {
    pb::Features {
        resolution: f.resolution,
        visible: f.visible.clone(),
        detections: f
            .detections
            .iter()
            .map(|d| pb::Detection {
                instance: d.instance,
                category: d.category.name().to_string(),
                pixels: d.pixels,
                bbox: d.bbox.iter().map(|&v| v as u32).collect(),
                centroid: d.centroid.to_vec(),
                depth_mean: d.depth_mean,
                extent: d.extent.to_vec(),
            })
            .collect(),
        cells: f.cells.iter().map(cell_to_wire).collect(),
        scan_floor: f.scan.floor.iter().flatten().copied().collect(),
        scan_walls: f.scan.walls.iter().flatten().copied().collect(),
    }
}

/// One cell of an observation's 7×7 grid on the wire.
pub fn cell_to_wire(c: &CellStats) -> pb::CellStats {
    pb::CellStats {
        coverage: c.coverage.iter().map(|(cat, fr)| pb::CategoryCoverage { category: cat.name().to_string(), fraction: *fr }).collect(),
        depth_mean: c.depth_mean,
        depth_min: c.depth_min,
    }
}

/// One cell from the wire, checked: an unknown category or a number that is not finite
/// is an error naming its field (`{field}.coverage[1].category`). `field` is called only
/// to name one, so a good cell costs no formatting.
pub fn cell_from_wire(field: impl Fn() -> String, c: pb::CellStats) -> Result<CellStats> {
    let finite = |v: f32, name: &dyn Fn() -> String| if v.is_finite() { Ok(v) } else { Err(ServiceError::invalid(format!("{}.{}", field(), name()), "must be finite")) };
    let mut coverage = Vec::with_capacity(c.coverage.len());
    for (j, cv) in c.coverage.into_iter().enumerate() {
        let category = cv.category.parse::<Category>().map_err(|_| ServiceError::invalid(format!("{}.coverage[{j}].category", field()), format!("unknown category {:?}", cv.category)))?;
        coverage.push((category, finite(cv.fraction, &|| format!("coverage[{j}].fraction"))?));
    }
    Ok(CellStats { coverage, depth_mean: finite(c.depth_mean, &|| "depth_mean".into())?, depth_min: finite(c.depth_min, &|| "depth_min".into())? })
}

pub fn features_from_wire(f: pb::Features) -> Result<Features> {
    let detections = f
        .detections
        .into_iter()
        .map(|d| {
            let bbox: [u16; 4] = d.bbox.iter().map(|&v| v as u16).collect::<Vec<_>>().try_into().map_err(|_| ServiceError::invalid("features.detections.bbox", "expected 4 values"))?;
            let centroid: [f32; 3] = d.centroid.try_into().map_err(|_| ServiceError::invalid("features.detections.centroid", "expected 3 values"))?;
            let extent: [f32; 4] = d.extent.try_into().map_err(|_| ServiceError::invalid("features.detections.extent", "expected 4 values"))?;
            Ok(Detection { instance: d.instance, category: d.category.parse()?, pixels: d.pixels, bbox, centroid, depth_mean: d.depth_mean, extent })
        })
        .collect::<Result<Vec<_>>>()?;
    let cells = f.cells.into_iter().enumerate().map(|(i, c)| cell_from_wire(|| format!("features.cells[{i}]"), c)).collect::<Result<Vec<_>>>()?;
    let pairs = |v: Vec<f32>, field: &str| -> Result<Vec<[f32; 2]>> {
        if v.len() % 2 != 0 {
            return Err(ServiceError::invalid(field, "odd number of coordinates"));
        }
        Ok(v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
    };
    let scan = domain::FloorScan { floor: pairs(f.scan_floor, "features.scan_floor")?, walls: pairs(f.scan_walls, "features.scan_walls")? };
    Ok(Features { resolution: f.resolution, visible: f.visible, detections, cells, scan })
}

fn frame_to_wire(f: &Frame) -> pb::Frame {
    pb::Frame {
        width: f.width,
        height: f.height,
        depth: f.depth.iter().flat_map(|v| v.to_le_bytes()).collect(),
        instance: f.instance.iter().flat_map(|v| v.to_le_bytes()).collect(),
        category: f.category.iter().flat_map(|v| v.to_le_bytes()).collect(),
        rgb: f.rgb.clone(),
    }
}

fn frame_from_wire(f: pb::Frame) -> Result<Frame> {
    let n = (f.width * f.height) as usize;
    if f.depth.len() != n * 4 || f.instance.len() != n * 4 || f.category.len() != n * 2 || f.rgb.len() != n * 3 {
        return Err(ServiceError::invalid("frame", "buffer sizes do not match width × height"));
    }
    Ok(Frame {
        width: f.width,
        height: f.height,
        depth: f.depth.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        instance: f.instance.chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        category: f.category.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect(),
        rgb: f.rgb,
    })
}

fn parse_target(s: &str) -> Result<Category> {
    s.parse::<Category>().map_err(|_| ServiceError::invalid("target", format!("unknown category {s:?}")))
}

// ------------------------------------------------------------------ server

/// The tonic service wrapping an in-process simulator.
#[derive(Clone)]
pub struct SimulatorGrpc {
    inner: Arc<SimulatorService>,
}

impl SimulatorGrpc {
    pub fn new(inner: Arc<SimulatorService>) -> Self {
        SimulatorGrpc { inner }
    }

    /// One observation on the wire; `resolution` 0 means the default.
    async fn observe_wire(&self, session: SessionId, resolution: u32, include_frame: bool) -> Result<pb::ObserveResponse, Status> {
        let resolution = if resolution == 0 { ObserveOptions::default().resolution } else { resolution };
        // Rendering is CPU work (≈0.4 ms at 64², ≈100 ms at 1024²): keep it off the executor.
        let inner = self.inner.clone();
        let options = ObserveOptions { resolution, frame: include_frame };
        let obs = tokio::task::spawn_blocking(move || inner.observe_session(session, options))
            .await
            .map_err(|e| to_status(ServiceError::Internal(format!("observe task: {e}"))))?
            .map_err(to_status)?;
        Ok(pb::ObserveResponse { pose: Some(pose_to_wire(obs.pose)), features: Some(features_to_wire(&obs.features)), frame: obs.frame.as_ref().map(frame_to_wire) })
    }
}

#[tonic::async_trait]
impl SimulatorRpc for SimulatorGrpc {
    async fn list_scenes(&self, _r: Request<pb::ListScenesRequest>) -> Result<Response<pb::ListScenesResponse>, Status> {
        let scenes = self.inner.scenes().await.map_err(to_status)?;
        Ok(Response::new(pb::ListScenesResponse {
            scenes: scenes
                .into_iter()
                .map(|s| pb::SceneInfo {
                    name: s.name,
                    benchmark: s.benchmark.name().to_string(),
                    rooms: s.rooms.iter().map(|r| r.name().to_string()).collect(),
                    size_x: s.size[0],
                    size_z: s.size[1],
                })
                .collect(),
        }))
    }

    async fn open_session(&self, r: Request<pb::OpenSessionRequest>) -> Result<Response<pb::OpenSessionResponse>, Status> {
        let r = r.into_inner();
        let pose = pose_from_wire(r.pose, "pose").map_err(to_status)?;
        let id = self.inner.open(&r.scene, pose).await.map_err(to_status)?;
        tracing::info!(session = id, scene = %r.scene, "session opened");
        Ok(Response::new(pb::OpenSessionResponse { session_id: id }))
    }

    async fn reset(&self, r: Request<pb::ResetRequest>) -> Result<Response<pb::ResetResponse>, Status> {
        let r = r.into_inner();
        let pose = pose_from_wire(r.pose, "pose").map_err(to_status)?;
        self.inner.reset(r.session_id, &r.scene, pose).await.map_err(to_status)?;
        Ok(Response::new(pb::ResetResponse {}))
    }

    async fn step(&self, r: Request<pb::StepRequest>) -> Result<Response<pb::StepResponse>, Status> {
        let r = r.into_inner();
        let action = action_from_wire(r.action).map_err(to_status)?;
        let s = self.inner.step(r.session_id, action).await.map_err(to_status)?;
        // The step has happened: an observation that fails is left out, not the step's error.
        let observation = match r.observe {
            Some(o) => match self.observe_wire(r.session_id, o.resolution, o.include_frame).await {
                Ok(obs) => Some(obs),
                Err(e) => {
                    tracing::warn!(session = r.session_id, error = %e.message(), "the observation after a step failed");
                    None
                }
            },
            None => None,
        };
        Ok(Response::new(pb::StepResponse { pose: Some(pose_to_wire(s.pose)), action_succeeded: s.action_succeeded, observation }))
    }

    async fn observe(&self, r: Request<pb::ObserveRequest>) -> Result<Response<pb::ObserveResponse>, Status> {
        let r = r.into_inner();
        Ok(Response::new(self.observe_wire(r.session_id, r.resolution, r.include_frame).await?))
    }

    async fn shortest_path(&self, r: Request<pb::ShortestPathRequest>) -> Result<Response<pb::ShortestPathResponse>, Status> {
        let r = r.into_inner();
        let target = parse_target(&r.target).map_err(to_status)?;
        let p = self.inner.shortest_path(r.session_id, target).await.map_err(to_status)?;
        Ok(Response::new(pb::ShortestPathResponse {
            reachable: p.optimal_actions.is_some(),
            optimal_actions: p.optimal_actions.unwrap_or(0),
            geodesic_m: p.geodesic_m.unwrap_or(0.0),
            next_action: p.next_action.map(action_to_wire).unwrap_or(pb::Action::Unspecified) as i32,
        }))
    }

    async fn close_session(&self, r: Request<pb::CloseSessionRequest>) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let id = r.into_inner().session_id;
        self.inner.close(id).await.map_err(to_status)?;
        tracing::info!(session = id, "session closed");
        Ok(Response::new(pb::CloseSessionResponse {}))
    }
}

/// The span each SageNav server runs a call in: its method and the caller's trace id
/// (`-` when the caller sent none). Servers' log lines inside a call carry both.
pub fn call_span(req: &tonic::codegen::http::Request<()>) -> tracing::Span {
    let trace = req.headers().get(domain::trace::HEADER).and_then(|v| v.to_str().ok()).unwrap_or("-");
    let method = req.uri().path().rsplit('/').next().unwrap_or("");
    tracing::info_span!("rpc", method = %method, trace_id = %trace)
}

/// Awaits `call` for at most `deadline` in all, its response's body included. The
/// `grpc-timeout` header [`traced`] sets bounds only the wait for a response's headers,
/// on either side: a connection cut after them would leave the body awaited for good,
/// and an episode on a replica cut off from the network would hang.
pub async fn bounded<T>(
    deadline: Duration,
    what: &str,
    addr: &str,
    call: impl std::future::Future<Output = std::result::Result<Response<T>, Status>>,
) -> Result<T> {
    match tokio::time::timeout(deadline, call).await {
        Ok(reply) => reply.map(Response::into_inner).map_err(|s| from_status_at(s, what, addr)),
        Err(_) => Err(ServiceError::DeadlineExceeded(format!("{what} at {addr}: no reply within {deadline:?}"))),
    }
}

/// A request carrying the calling thread's trace id (see [`domain::trace`]).
pub fn traced<T>(msg: T, deadline: Duration) -> Request<T> {
    let mut r = Request::new(msg);
    r.set_timeout(deadline);
    if let Some(id) = domain::trace::current() {
        if let Ok(v) = id.parse() {
            r.metadata_mut().insert(domain::trace::HEADER, v);
        }
    }
    r
}

/// The reflection service every SageNav server registers: the whole v1 contract.
pub fn reflection_service() -> tonic_reflection::server::v1::ServerReflectionServer<impl tonic_reflection::server::v1::ServerReflection> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("the embedded descriptor set is valid")
}

/// Serves the simulator, with health and reflection, on an already bound listener until
/// `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: Arc<SimulatorService>,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<SimulatorServer<SimulatorGrpc>>().await;
    let reflection = reflection_service();
    let sim = SimulatorServer::new(SimulatorGrpc::new(service))
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(MAX_RESPONSE_BYTES);
    tonic::transport::Server::builder()
        .timeout(CALL_TIMEOUT)
        .tcp_nodelay(true)
        .trace_fn(call_span)
        .add_service(health_service)
        .add_service(reflection)
        .add_service(sim)
        .serve_with_incoming_shutdown(incoming(listener), shutdown)
        .await
}

/// A listener's connections with Nagle's algorithm off, for every server here. Without
/// it a small response waits for the peer's delayed ACK: about 40 ms per call on
/// loopback, measured by `bench loop`.
pub fn incoming(listener: tokio::net::TcpListener) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use tokio_stream::StreamExt;
    TcpListenerStream::new(listener).map(|s| {
        let s = s?;
        s.set_nodelay(true)?;
        Ok(s)
    })
}

// ------------------------------------------------------------------ client

/// A remote simulator; every call carries a deadline.
///
/// **One round trip per control step saved.** Once a session has been observed, each
/// `step` asks the server for the observation after the action too, with the options of
/// that session's last `observe`, and keeps it; the next `observe` with the same
/// options returns it without a call. The world is static and an observation a
/// function of the pose, so it is the observation a separate call would return.
/// `reset` and `close` drop what is kept.
#[derive(Clone)]
pub struct SimulatorClient {
    inner: RawClient<Channel>,
    deadline: Duration,
    /// Where it is, for the errors that are about reaching it.
    addr: Arc<str>,
    ahead: Arc<Mutex<Ahead>>,
}

/// Per session: the options of its last observation, and an observation a step brought.
#[derive(Default)]
struct Ahead {
    options: HashMap<SessionId, ObserveOptions>,
    ready: HashMap<SessionId, (ObserveOptions, Observation)>,
}

/// Sessions [`Ahead`] keeps something for at most. A session left open by a client that
/// went away would otherwise hold its entries for good; past this many, everything kept
/// is dropped, and each session's next observe makes its call again.
const AHEAD_SESSIONS: usize = 4096;

impl Ahead {
    fn forget(&mut self, session: SessionId) {
        self.options.remove(&session);
        self.ready.remove(&session);
    }

    /// Records `options` as `session`'s, clearing everything first if too many
    /// sessions are kept.
    fn remember(&mut self, session: SessionId, options: ObserveOptions) {
        if self.options.len() >= AHEAD_SESSIONS && !self.options.contains_key(&session) {
            self.options.clear();
            self.ready.clear();
        }
        self.options.insert(session, options);
    }
}

impl SimulatorClient {
    /// Connects to `grpc://host:port` (or `http://…`).
    pub async fn connect(addr: &str, deadline: Duration) -> Result<SimulatorClient> {
        let uri = addr.replacen("grpc://", "http://", 1);
        let endpoint = Endpoint::from_shared(uri.clone())
            .map_err(|e| ServiceError::invalid("addr", format!("{addr:?}: {e}")))?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true);
        let channel = endpoint.connect().await.map_err(|e| ServiceError::Unavailable(format!("simulator at {addr}: {e}")))?;
        let inner = RawClient::new(channel).max_decoding_message_size(MAX_RESPONSE_BYTES);
        Ok(SimulatorClient { inner, deadline, addr: addr.into(), ahead: Arc::default() })
    }

    /// Connects to a server listening on `addr`.
    pub async fn connect_addr(addr: SocketAddr) -> Result<SimulatorClient> {
        Self::connect(&format!("http://{addr}"), Duration::from_secs(30)).await
    }

    /// One call, bounded by the deadline as a whole (see [`bounded`]).
    async fn call<T>(&self, call: impl std::future::Future<Output = std::result::Result<Response<T>, Status>>) -> Result<T> {
        bounded(self.deadline, "simulator", &self.addr, call).await
    }

    fn req<T>(&self, msg: T) -> Request<T> {
        traced(msg, self.deadline)
    }

    fn ahead(&self) -> std::sync::MutexGuard<'_, Ahead> {
        self.ahead.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn observation_from_wire(r: pb::ObserveResponse) -> Result<Observation> {
    Ok(Observation {
        pose: pose_from_wire(r.pose, "pose")?,
        features: Arc::new(features_from_wire(r.features.ok_or_else(|| ServiceError::invalid("features", "missing"))?)?),
        frame: r.frame.map(frame_from_wire).transpose()?,
    })
}

#[async_trait]
impl Simulator for SimulatorClient {
    async fn scenes(&self) -> Result<Vec<SceneInfo>> {
        let r = self.call(self.inner.clone().list_scenes(self.req(pb::ListScenesRequest {}))).await?;
        r.scenes
            .into_iter()
            .map(|s| {
                let rooms = s
                    .rooms
                    .iter()
                    .map(|r| {
                        RoomType::ALL.into_iter().find(|t| t.name() == r).ok_or_else(|| ServiceError::invalid("scenes.rooms", format!("unknown room type {r:?}")))
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(SceneInfo { name: s.name, benchmark: s.benchmark.parse::<Benchmark>()?, rooms, size: [s.size_x, s.size_z] })
            })
            .collect()
    }

    async fn open(&self, scene: &str, pose: Pose) -> Result<SessionId> {
        let r = self.call(self.inner.clone().open_session(self.req(pb::OpenSessionRequest { scene: scene.to_string(), pose: Some(pose_to_wire(pose)) }))).await?;
        Ok(r.session_id)
    }

    async fn reset(&self, session: SessionId, scene: &str, pose: Pose) -> Result<()> {
        self.ahead().forget(session);
        self.call(self.inner.clone().reset(self.req(pb::ResetRequest { session_id: session, scene: scene.to_string(), pose: Some(pose_to_wire(pose)) }))).await?;
        Ok(())
    }

    async fn step(&self, session: SessionId, action: Action) -> Result<StepResult> {
        let want = {
            let mut ahead = self.ahead();
            ahead.ready.remove(&session);
            ahead.options.get(&session).copied()
        };
        let observe = want.map(|o| pb::ObserveOptions { resolution: o.resolution, include_frame: o.frame });
        let r = self.call(self.inner.clone().step(self.req(pb::StepRequest { session_id: session, action: action_to_wire(action) as i32, observe }))).await?;
        let step = StepResult { pose: pose_from_wire(r.pose, "pose")?, action_succeeded: r.action_succeeded };
        if let (Some(options), Some(obs)) = (want, r.observation) {
            // One that does not parse is dropped: the next observe asks for it again.
            if let Ok(obs) = observation_from_wire(obs) {
                self.ahead().ready.insert(session, (options, obs));
            }
        }
        Ok(step)
    }

    async fn observe(&self, session: SessionId, options: ObserveOptions) -> Result<Observation> {
        {
            let mut ahead = self.ahead();
            if let Some((o, obs)) = ahead.ready.remove(&session) {
                if o == options {
                    return Ok(obs);
                }
            }
            ahead.remember(session, options);
        }
        let request = self.req(pb::ObserveRequest { session_id: session, resolution: options.resolution, include_frame: options.frame });
        let r = self.call(self.inner.clone().observe(request)).await?;
        observation_from_wire(r)
    }

    async fn shortest_path(&self, session: SessionId, target: Category) -> Result<PathInfo> {
        let r = self.call(self.inner.clone().shortest_path(self.req(pb::ShortestPathRequest { session_id: session, target: target.name().to_string() }))).await?;
        if !r.reachable {
            return Ok(PathInfo { optimal_actions: None, geodesic_m: None, next_action: None });
        }
        Ok(PathInfo {
            optimal_actions: Some(r.optimal_actions),
            geodesic_m: Some(r.geodesic_m),
            next_action: action_from_wire(r.next_action).ok(),
        })
    }

    async fn close(&self, session: SessionId) -> Result<()> {
        self.ahead().forget(session);
        self.call(self.inner.clone().close_session(self.req(pb::CloseSessionRequest { session_id: session }))).await?;
        Ok(())
    }
}
