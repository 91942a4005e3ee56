//! `sagenav up`: the whole system in one process with embedded defaults — simulator,
//! scene graph, planner (the embedded LLM unless told otherwise), the policy from its
//! checkpoint, the episode runner and the dashboard — running benchmark episodes
//! continuously until stopped. Models are fetched on first use.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, ServiceError, Split};
use orchestrator::runner::{AgentFactory, Autopilot, Runner};
use orchestrator::{Agent, OracleAgent, PlanWorker, RandomAgent, SageNavAgent, Store, Timing};
use scenegraph::{Embedder, NoiseConfig, TextEncoder};
use serde_json::json;

use crate::commands::{shutdown_signal, COMMIT};

#[derive(Args)]
pub struct UpArgs {
    /// Where the dashboard and the REST API listen.
    #[arg(long, default_value = "127.0.0.1:8080", env = "SAGENAV__HTTP__ADDR")]
    pub http: SocketAddr,
    /// The SQLite database episodes are written to.
    #[arg(long, default_value = "results/sagenav.sqlite", env = "SAGENAV__STORE__PATH")]
    pub db: PathBuf,
    /// Benchmark whose episodes run continuously.
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    #[arg(long, default_value = "val")]
    pub split: Split,
    /// Agent the continuous episodes use: sage-nav, random or oracle.
    #[arg(long, default_value = "sage-nav", env = "SAGENAV__UP__AGENT")]
    pub agent: String,
    /// Run no episodes of its own; only those posted to the API.
    #[arg(long, env = "SAGENAV__UP__IDLE")]
    pub idle: bool,
    /// Episode worker threads.
    #[arg(long, default_value_t = 1, env = "SAGENAV__UP__WORKERS")]
    pub workers: usize,
    /// Policy checkpoint (default: the benchmark's full model under models/policy/).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[command(flatten)]
    pub planner: crate::plan_cmd::BackendArgs,
    /// Services over gRPC. While the planner server is down or late, plans come from
    /// the in-process heuristic, marked `heuristic-fallback`.
    #[command(flatten)]
    pub remote: crate::commands::RemoteArgs,
    /// Deadline of each call to a planner or policy server, in milliseconds.
    #[arg(long, default_value_t = 10_000, env = "SAGENAV__REMOTE__DEADLINE_MS")]
    pub remote_deadline_ms: u64,
}

/// Where the sage-nav agent's policy runs.
enum PolicySite {
    Local(Arc<policy::Policy>),
    Remote(Arc<orchestrator::balance::Replicas>),
    Missing,
}

pub fn up(a: UpArgs) -> anyhow::Result<()> {
    // Models on first use: MiniLM always, the GGUF only for the embedded backend.
    let cache = models::cache_dir();
    for spec in models::ALL {
        models::fetch(&cache, spec).with_context(|| format!("fetching {}", spec.name))?;
    }
    if a.planner.backend == "embedded" && a.remote.planner_addr.is_none() {
        for spec in models::ALL_SPLIT {
            models::fetch_split(&cache, spec).with_context(|| format!("fetching {}", spec.name))?;
        }
    }
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_warm().context("loading MiniLM")?);
    let deadline = std::time::Duration::from_millis(a.remote_deadline_ms);
    let dir = a.checkpoint.clone().unwrap_or_else(|| policy::checkpoint::default_dir(a.benchmark.name(), policy::Without::default(), false));
    // The policy: required when the continuous episodes are sage-nav's; otherwise
    // posted sage-nav episodes fail with the reason.
    // `explore`: whether the checkpoint was trained with exploration, which the
    // navigator follows, as in `eval`.
    let (site, checkpoint, sha256, explore) = match &a.remote.policy_addr {
        Some(addr) => {
            let replicas = Arc::new(orchestrator::balance::Replicas::new(addr, "policy_addr")?);
            // The served checkpoint's digest and training, from its Info. A server not
            // up yet is no error: each episode finds a replica when it starts.
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            match rt.block_on(orchestrator::remote::RemotePolicy::new(addr, deadline).info()) {
                Ok(info) => (PolicySite::Remote(replicas), addr.clone(), info.checkpoint_sha256, info.explore),
                Err(e) => {
                    tracing::warn!(%addr, "policy Info: {e}; episodes run without exploration and without the checkpoint's digest");
                    (PolicySite::Remote(replicas), addr.clone(), String::new(), false)
                }
            }
        }
        None => match policy::checkpoint::load(&dir, &candle::Device::Cpu) {
            Ok(ck) => {
                let explore = ck.policy.config.explore;
                (PolicySite::Local(Arc::new(ck.policy)), dir.display().to_string(), ck.sha256, explore)
            }
            Err(e) if a.agent != "sage-nav" => {
                tracing::warn!("{e}: sage-nav episodes are unavailable");
                (PolicySite::Missing, String::new(), String::new(), false)
            }
            Err(e) => return Err(anyhow::Error::new(e).context("the sage-nav agent needs a policy checkpoint (train one with `sagenav train --benchmark ithor`, or run `up --agent oracle`)")),
        },
    };
    let graphs = a.remote.scene_graph_addr.as_deref().map(|g| orchestrator::balance::Replicas::new(g, "scene_graph_addr").map(Arc::new)).transpose()?;
    let heuristic = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
    // The configured planner: a server (with the heuristic standing in while it is
    // down), or in process.
    let (backend, configured): (String, Arc<dyn orchestrator::PlanSource>) = match &a.remote.planner_addr {
        Some(addr) => {
            let remote = orchestrator::remote::RemotePlanner::connect(addr, deadline)?;
            ("remote".into(), Arc::new(orchestrator::planning::Fallback::new(remote, heuristic.clone())))
        }
        None => (a.planner.backend.clone(), Arc::new(a.planner.planner(enc.clone())?)),
    };
    // One planning thread per backend, shared by every episode: plans never hold up steps.
    let heuristic: Arc<dyn orchestrator::PlanSource> = heuristic;
    let workers = [(backend.clone(), PlanWorker::spawn(configured.clone()), configured), ("heuristic".to_string(), PlanWorker::spawn(heuristic.clone()), heuristic)];
    let factory: AgentFactory = {
        let enc = enc.clone();
        let served = backend.clone();
        Arc::new(move |agent: &str, planner: &str| -> Result<Box<dyn Agent>, ServiceError> {
            match agent {
                "random" => Ok(Box::new(RandomAgent::new(orchestrator::DEFAULT_SEED))),
                "oracle" => Ok(Box::new(OracleAgent)),
                "sage-nav" => {
                    let (_, worker, p) = workers
                        .iter()
                        .find(|w| w.0 == planner)
                        .ok_or_else(|| ServiceError::invalid("planner", format!("{planner:?} is not served here (this process has {served:?} and \"heuristic\")")))?;
                    let timing = Timing::Async(worker.clone());
                    let noise = NoiseConfig::default_level();
                    let seed = orchestrator::DEFAULT_SEED;
                    let without = policy::Without::default();
                    let agent = match &site {
                        PolicySite::Local(net) => SageNavAgent::new(net.clone(), enc.clone(), p.clone(), timing, net.config.without, noise, false, seed).with_default_navigation().with_exploration(explore),
                        // One replica per episode (its recurrent state lives there), picked
                        // when the episode first acts. Refused now if none is up.
                        PolicySite::Remote(r) => {
                            r.resolve()?;
                            let handle = orchestrator::PolicyHandle::Remote(orchestrator::remote::RemotePolicy::balanced(r.clone(), deadline));
                            SageNavAgent::with_policy(handle, enc.clone(), p.clone(), timing, without, noise, false, seed).with_default_navigation().with_exploration(explore)
                        }
                        PolicySite::Missing => return Err(ServiceError::invalid("agent", "sage-nav needs a policy checkpoint, and this process has none")),
                    };
                    // A graph lives on the replica that made it: one per episode, in turn.
                    let agent = match &graphs {
                        Some(r) => {
                            r.resolve()?;
                            agent.with_graph_server(orchestrator::remote::GraphServer::balanced(r.clone(), deadline))
                        }
                        None => agent,
                    };
                    Ok(Box::new(agent))
                }
                other => Err(ServiceError::invalid("agent", format!("{other:?} is not one of sage-nav, random, oracle"))),
            }
        })
    };
    let store = Arc::new(Store::open(&a.db)?);
    let stale = store.recover_interrupted()?;
    if stale > 0 {
        tracing::warn!("{stale} episodes left unfinished by an earlier run were marked failed");
    }
    let sim = Arc::new(sim::SimulatorService::default());
    let mut provenance = json!({ "commit": COMMIT, "checkpoint": checkpoint, "sha256": sha256, "noise": "default", "timing": "async" });
    // As `eval` records it: only when on.
    if explore {
        provenance["explore"] = true.into();
        provenance["frontiers"] = orchestrator::navigator::Frontiers::default().tag().into();
    }
    if orchestrator::DEFAULT_BLOCKED_MEMORY {
        provenance["blocked_memory"] = true.into();
    }
    if orchestrator::DEFAULT_HOLD_TURNS {
        provenance["hold_turns"] = true.into();
    }
    provenance["eager_stop"] = orchestrator::DEFAULT_EAGER_STOP.tag().into();
    if orchestrator::DEFAULT_TURN_CAP > 0 {
        provenance["turn_cap"] = orchestrator::DEFAULT_TURN_CAP.into();
    }
    if orchestrator::DEFAULT_WAYPOINT_GIVE_UP {
        provenance["give_up_waypoints"] = true.into();
    }
    if orchestrator::DEFAULT_RETRY_GIVEN_UP {
        provenance["retry_given_up"] = true.into();
    }
    let remote_sim = a.remote.sim.as_deref().map(|s| orchestrator::balance::Replicas::new(s, "sim")).transpose()?;
    let runner = Runner::with_remote_sim(store, sim.clone(), remote_sim, factory, provenance);
    runner.check_agent(&a.agent, &backend)?;
    if !a.idle {
        let episodes = orchestrator::load_episodes(sim.scenes_store(), a.benchmark, a.split, orchestrator::DEFAULT_SEED)?;
        runner.set_autopilot(Some(Autopilot { benchmark: a.benchmark.to_string(), split: a.split.to_string(), episodes, agent: a.agent.clone(), planner: backend.clone(), next: 0 }));
    }
    runner.spawn_workers(a.workers);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.http).await.with_context(|| format!("binding --http {}", a.http))?;
        let addr = listener.local_addr()?;
        let sim_at = a.remote.sim.as_deref().unwrap_or("in process");
        let graph_at = a.remote.scene_graph_addr.as_deref().unwrap_or("in process");
        eprintln!("sagenav up: dashboard at http://{addr}/ (simulator {sim_at}, scene graph {graph_at}, planner {}, policy {checkpoint}, database {})", a.remote.planner_addr.as_deref().unwrap_or(&a.planner.backend), a.db.display());
        axum::serve(listener, orchestrator::api::router(runner)).with_graceful_shutdown(shutdown_signal()).await?;
        eprintln!("sagenav up: stopped");
        anyhow::Ok(())
    })
}
