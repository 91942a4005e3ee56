//! The in-process simulator: sessions over shared scenes, and a bounded LRU cache of
//! observation features keyed by (scene, state, resolution). Frames are never cached —
//! a frame for every state of every scene would not fit in memory; features do.

use std::collections::HashMap;
use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use async_trait::async_trait;
use domain::{
    Action, Benchmark, Category, Features, Frame, Observation, ObserveOptions, PathInfo, Result, SceneInfo, ServiceError,
    SessionId, Simulator, StepResult,
};
use lru::LruCache;

use crate::oracle::transition;
use crate::store::{Scene, SceneStore};
use crate::world::State;
use crate::{all_scenes, render};

/// Simulator settings.
#[derive(Debug, Clone)]
pub struct SimulatorConfig {
    /// Observation-feature cache entries; 0 disables the cache. Default 65,536 (≈150 MB).
    pub cache_capacity: usize,
    /// Most sessions open at once; the least recently used idle one is evicted past it. Default 4,096.
    pub max_sessions: usize,
    /// Sessions idle longer than this are closed. Default 10 minutes.
    pub session_idle: Duration,
}

impl Default for SimulatorConfig {
    fn default() -> Self {
        Self { cache_capacity: 65_536, max_sessions: 4_096, session_idle: Duration::from_secs(600) }
    }
}

/// Largest resolution an observation may ask for.
pub const MAX_RESOLUTION: u32 = 1024;

struct Session {
    scene: Arc<Scene>,
    state: State,
    last_used: Instant,
}

/// Cache counters, for benchmarks and metrics.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    pub hits: u64,
    pub misses: u64,
}

/// The simulator service, usable directly or behind the gRPC server.
pub struct SimulatorService {
    store: SceneStore,
    sessions: Mutex<HashMap<SessionId, Session>>,
    next_id: AtomicU64,
    cache: Option<Mutex<LruCache<(u32, u32, u32), Arc<Features>>>>,
    hits: AtomicU64,
    misses: AtomicU64,
    config: SimulatorConfig,
    /// The catalogue, generated on first request.
    catalogue: std::sync::OnceLock<Vec<SceneInfo>>,
}

impl Default for SimulatorService {
    fn default() -> Self {
        Self::new(SimulatorConfig::default())
    }
}

impl SimulatorService {
    pub fn new(config: SimulatorConfig) -> Self {
        let cache = NonZeroUsize::new(config.cache_capacity).map(|n| Mutex::new(LruCache::new(n)));
        SimulatorService {
            store: SceneStore::new(),
            sessions: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(1),
            cache,
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
            config,
            catalogue: std::sync::OnceLock::new(),
        }
    }

    /// The shared scene store.
    pub fn scenes_store(&self) -> &SceneStore {
        &self.store
    }

    pub fn cache_stats(&self) -> CacheStats {
        CacheStats { hits: self.hits.load(Ordering::Relaxed), misses: self.misses.load(Ordering::Relaxed) }
    }

    fn with_session<T>(&self, id: SessionId, f: impl FnOnce(&mut Session) -> Result<T>) -> Result<T> {
        let mut sessions = self.sessions.lock().expect("session lock");
        let s = sessions.get_mut(&id).ok_or_else(|| ServiceError::NotFound { kind: "session", name: id.to_string() })?;
        s.last_used = Instant::now();
        f(s)
    }

    /// Opens a session (sync form of [`Simulator::open`]).
    pub fn open_session(&self, scene: &str, pose: domain::Pose) -> Result<SessionId> {
        let scene = self.store.get(scene)?;
        let state = scene.state(&pose)?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let mut sessions = self.sessions.lock().expect("session lock");
        let now = Instant::now();
        sessions.retain(|_, s| now.duration_since(s.last_used) < self.config.session_idle);
        if sessions.len() >= self.config.max_sessions {
            if let Some((&oldest, _)) = sessions.iter().min_by_key(|(_, s)| s.last_used) {
                sessions.remove(&oldest);
            }
        }
        sessions.insert(id, Session { scene, state, last_used: now });
        Ok(id)
    }

    /// Observes from a session's current pose (the sync form of [`Simulator::observe`],
    /// for callers that run it off the async executor).
    pub fn observe_session(&self, session: SessionId, options: ObserveOptions) -> Result<Observation> {
        let (scene, state) = self.with_session(session, |s| Ok((s.scene.clone(), s.state)))?;
        let (features, frame) = self.observe_state(&scene, state, options)?;
        Ok(Observation { pose: scene.world.grid.pose(state), features, frame })
    }

    /// Features (and optionally the frame) of `state` in `scene`.
    pub fn observe_state(&self, scene: &Scene, state: State, options: ObserveOptions) -> Result<(Arc<Features>, Option<Frame>)> {
        if options.resolution == 0 || options.resolution > MAX_RESOLUTION {
            return Err(ServiceError::invalid("resolution", format!("{} is outside 1..={MAX_RESOLUTION}", options.resolution)));
        }
        let key = (scene.key, state.index() as u32, options.resolution);
        if !options.frame {
            if let Some(cache) = &self.cache {
                if let Some(f) = cache.lock().expect("cache lock").get(&key) {
                    self.hits.fetch_add(1, Ordering::Relaxed);
                    return Ok((f.clone(), None));
                }
            }
        }
        self.misses.fetch_add(1, Ordering::Relaxed);
        let pose = scene.world.grid.pose(state);
        let frame = render::render(&scene.world, &pose, options.resolution);
        let features = Arc::new(render::features(&scene.world, &frame, &pose, scene.visibility().visible(state.index())));
        if let Some(cache) = &self.cache {
            cache.lock().expect("cache lock").put(key, features.clone());
        }
        Ok((features, options.frame.then_some(frame)))
    }
}

#[async_trait]
impl Simulator for SimulatorService {
    async fn scenes(&self) -> Result<Vec<SceneInfo>> {
        if let Some(list) = self.catalogue.get() {
            return Ok(list.clone());
        }
        let mut out = Vec::new();
        for b in [Benchmark::Ithor, Benchmark::Robothor] {
            for name in all_scenes(b) {
                // Generating a layout takes about a millisecond; the oracle tables stay lazy.
                let spec = crate::generate(&name)?;
                out.push(SceneInfo {
                    name: name.clone(),
                    benchmark: b,
                    rooms: spec.rooms.iter().map(|r| r.room_type).collect(),
                    size: [spec.bounds.width(), spec.bounds.depth()],
                });
            }
        }
        Ok(self.catalogue.get_or_init(|| out).clone())
    }

    async fn open(&self, scene: &str, pose: domain::Pose) -> Result<SessionId> {
        self.open_session(scene, pose)
    }

    async fn reset(&self, session: SessionId, scene: &str, pose: domain::Pose) -> Result<()> {
        let scene = self.store.get(scene)?;
        let state = scene.state(&pose)?;
        self.with_session(session, |s| {
            s.scene = scene;
            s.state = state;
            Ok(())
        })
    }

    async fn step(&self, session: SessionId, action: Action) -> Result<StepResult> {
        self.with_session(session, |s| {
            let (next, ok) = transition(&s.scene.world, s.state, action);
            s.state = next;
            Ok(StepResult { pose: s.scene.world.grid.pose(next), action_succeeded: ok })
        })
    }

    async fn observe(&self, session: SessionId, options: ObserveOptions) -> Result<Observation> {
        self.observe_session(session, options)
    }

    async fn shortest_path(&self, session: SessionId, target: Category) -> Result<PathInfo> {
        if !target.is_target() {
            return Err(ServiceError::invalid("target", format!("{target} is not one of the 22 target categories")));
        }
        let (scene, state) = self.with_session(session, |s| Ok((s.scene.clone(), s.state)))?;
        let field = scene.field(target);
        let metres = field.metres[state.cell as usize];
        Ok(PathInfo {
            optimal_actions: field.distance(state),
            geodesic_m: metres.is_finite().then_some(metres),
            next_action: field.expert(&scene.world, state),
        })
    }

    async fn close(&self, session: SessionId) -> Result<()> {
        self.sessions
            .lock()
            .expect("session lock")
            .remove(&session)
            .map(|_| ())
            .ok_or_else(|| ServiceError::NotFound { kind: "session", name: session.to_string() })
    }
}
